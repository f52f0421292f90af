"""Your own agent dynamics and leader signal, for ``custom_network.toml``.

A scenario file names them as ``"my_agents:third_order"`` and
``"my_agents:leader"``; the module is found next to the scenario file (or on
``PYTHONPATH``).  Both are compiled with numba: they must not allocate, print
or raise (the contract is in the docstring of :mod:`fuzzybct.agents`).
"""

import math

import numba


@numba.njit(cache=True)
def third_order(x, p, f, g):
    """A third-order strict-feedback follower (eq. (9) with n_i = 3).

    ``dx_1 = (x_2 + f_1) dt + g_1 dW``, ``dx_2 = (x_3 + f_2) dt + g_2 dW``,
    ``dx_3 = (sum_h l_h omega_h + f_3) dt + g_3 dW`` with

    * ``f_1 = p0 sin(x_1)``
    * ``f_2 = p1 x_1 x_2 / (1 + x_1^2)``
    * ``f_3 = -p2 x_3 + p0 x_1 x_2``
    * ``g_1 = 0`` (no noise on the output), ``g_2 = p3 sin(x_1)``,
      ``g_3 = p3 cos(x_1 x_2)``

    Each ``f_j``, ``g_j`` depends on ``x_1 .. x_j`` only (strict feedback).

    Parameters
    ----------
    x : ndarray, shape (3,)
        The state (read only).
    p : ndarray, shape (4,)
        ``[p0, p1, p2, p3]`` from ``agents.params``.
    f : ndarray, shape (3,)
        Receives the drift terms (without the chain term ``x_{j+1}`` and the input).
    g : ndarray, shape (3, 1)
        Receives the diffusion rows (one Brownian motion: ``agents.noise_dim = 1``).
    """
    f[0] = p[0] * math.sin(x[0])
    f[1] = p[1] * x[0] * x[1] / (1.0 + x[0] * x[0])
    f[2] = -p[2] * x[2] + p[0] * x[0] * x[1]
    g[0, 0] = 0.0
    g[1, 0] = p[3] * math.sin(x[0])
    g[2, 0] = p[3] * math.cos(x[0] * x[1])


@numba.njit(cache=True)
def leader(t):
    """The leader's output ``y_r = 0.5 sin(t) + 0.2 sin(2 t)`` and its derivative.

    Parameters
    ----------
    t : float
        Time [s].

    Returns
    -------
    (float, float)
        ``(y_r(t), dy_r/dt)``.
    """
    return (0.5 * math.sin(t) + 0.2 * math.sin(2.0 * t),
            0.5 * math.cos(t) + 0.4 * math.cos(2.0 * t))
