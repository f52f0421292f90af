"""Strict-feedback stochastic follower agents (eq. (9)).

Follower ``i`` of order ``n >= 2`` with ``M`` actuators evolves in the Ito
sense as::

    dx_j = (x_{j+1} + f_j(xbar_j)) dt + g_j(xbar_j) dW      j = 1 .. n-1
    dx_n = (sum_h l_h omega_h + f_n(xbar_n)) dt + g_n(xbar_n) dW
    y    = x_1

with ``W`` an ``r``-dimensional standard Brownian motion of its own (R12).

Contract for user-defined dynamics
----------------------------------
The closed loop runs inside a numba-compiled kernel, so the unknown functions
``f`` and ``g`` of an agent are given as **one numba ``@njit`` function** with
the signature::

    dynamics(x, p, f, g) -> None

1. ``x`` is the agent's state ``[x_1, ..., x_n]`` (float64, length ``n``).
   Read it, never write it.
2. ``p`` is the agent's parameter vector (float64, 1-D, length as declared in
   :class:`AgentModel`); it is how a scenario file sets constants.
3. ``f`` (length ``n``) receives the drift terms ``f_j`` of eq. (9) *without*
   the chain term ``x_{j+1}`` and without the input term ``sum_h l_h omega_h``:
   the kernel adds those itself.
4. ``g`` (shape ``(n, r)``) receives the diffusion rows ``g_j``; the kernel
   multiplies them by the noise scale and by the Brownian increments.
5. ``f_j`` and ``g_j`` may depend on ``x_1 .. x_j`` only (strict feedback);
   this is not checked, but the controller's fuzzy approximators only see
   ``xbar_j``.
6. The function must not allocate, print or raise; it is called millions of
   times per path.

Write such a function in a module of your own and name it in the scenario
file as ``model = "mypackage.mymodule:my_dynamics"`` together with ``order``,
``noise_dim`` and ``params``.  A plain Python function is compiled with
``numba.njit`` on load.

The controller never sees ``f``, ``g`` or the values of ``l_h``: only the signs
of ``l_h`` (Assumption 3).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Callable

import numba
import fuzzybct._numba_cache  # noqa: F401,E402 - before any cached function (stamps)
import numpy as np

from fuzzybct.errors import ScenarioError

__all__ = [
    "AgentModel",
    "numerical_dynamics",
    "vehicle_dynamics",
    "chain_dynamics",
    "BUILTIN_MODELS",
    "builtin_model",
    "load_dynamics",
]


@numba.njit(cache=True)
def numerical_dynamics(x, p, f, g):
    """Agent of the paper's numerical example (Section VI).

    ``f_1 = p0 x_1``, ``f_2 = p1 x_1 x_2``, ``g_1 = p2 sin(p4 x_1)``,
    ``g_2 = p3 sin(p4 x_1 x_2)``; printed values ``p = [0.2, 0.2, 0.2, 0.2, 6]``.

    Parameters
    ----------
    x : ndarray, shape (2,)
        State ``[x_1, x_2]``.
    p : ndarray, shape (5,)
        ``[a_1, a_2, s_1, s_2, omega]``.
    f : ndarray, shape (2,)
        Output: drift terms.
    g : ndarray, shape (2, 1)
        Output: diffusion rows (one scalar Brownian motion, R12).
    """
    f[0] = p[0] * x[0]
    f[1] = p[1] * x[0] * x[1]
    g[0, 0] = p[2] * np.sin(p[4] * x[0])
    g[1, 0] = p[3] * np.sin(p[4] * x[0] * x[1])


@numba.njit(cache=True)
def vehicle_dynamics(x, p, f, g):
    """Vehicle of eq. (43) in state form (R14).

    ``f_1 = 0``, ``f_2 = -(w/m) x_2 - kappa grav``, ``g_1 = 0``, ``g_2 = S/m``;
    the input gain ``l_h = 1/m`` is set through :attr:`AgentModel.input_gains`.

    Parameters
    ----------
    x : ndarray, shape (2,)
        State ``[q, qdot]``.
    p : ndarray, shape (5,)
        ``[m, w, kappa, grav, S]``; printed ``[0.5, 0.5, 0.02, 10, 0.1]``.
    f : ndarray, shape (2,)
        Output: drift terms.
    g : ndarray, shape (2, 1)
        Output: diffusion rows.
    """
    f[0] = 0.0
    f[1] = -(p[1] / p[0]) * x[1] - p[2] * p[3]
    g[0, 0] = 0.0
    g[1, 0] = p[4] / p[0]


@numba.njit(cache=True)
def chain_dynamics(x, p, f, g):
    """A generic strict-feedback chain of any order ``n >= 2``.

    ``f_j = p0 sin(x_j) + p1 x_1 x_j``, ``g_j = p2 sin(x_1)`` for every row;
    used to show that the scheme runs for any order.

    Parameters
    ----------
    x : ndarray, shape (n,)
        State.
    p : ndarray, shape (3,)
        ``[a, b, s]``.
    f : ndarray, shape (n,)
        Output: drift terms.
    g : ndarray, shape (n, 1)
        Output: diffusion rows.
    """
    for j in range(x.shape[0]):
        f[j] = p[0] * np.sin(x[j]) + p[1] * x[0] * x[j]
        g[j, 0] = p[2] * np.sin(x[0])


@dataclass(frozen=True)
class _Builtin:
    dynamics: Callable
    order: int | None  # None: any order >= 2
    params: tuple[float, ...]
    param_names: tuple[str, ...]
    input_gains: tuple[float, ...]
    noise_dim: int = 1
    additive_noise: bool = False  # g independent of the state (the adaptive loop may reject on err)


BUILTIN_MODELS: dict[str, _Builtin] = {
    "numerical": _Builtin(numerical_dynamics, 2, (0.2, 0.2, 0.2, 0.2, 6.0),
                          ("a1", "a2", "s1", "s2", "omega"), (1.0, 2.0)),
    "vehicle": _Builtin(vehicle_dynamics, 2, (0.5, 0.5, 0.02, 10.0, 0.1),
                        ("m", "w", "kappa", "grav", "S"), (2.0, 2.0), additive_noise=True),
    "chain": _Builtin(chain_dynamics, None, (0.1, 0.05, 0.05),
                      ("a", "b", "s"), (1.0, 2.0)),
}


@dataclass(frozen=True)
class AgentModel:
    """One follower: its order, actuators, input gains and dynamics (eq. (9)).

    Parameters
    ----------
    name : str
        Model name (built-in name or ``"module:function"``).
    dynamics : callable
        numba-compiled ``dynamics(x, p, f, g)`` (see the module contract).
    order : int
        ``n_i >= 2``.
    input_gains : tuple of float
        ``l_ih``, one per actuator, non-zero (Assumption 3: their signs are
        known to the controller, their values are not).
    params : tuple of float
        Parameter vector passed to `dynamics`.
    noise_dim : int
        ``r``, the dimension of the agent's Brownian motion.
    additive_noise : bool
        Whether the diffusion ``g`` is independent of the state (then the adaptive steps
        of the implicit schemes may be rejected on their error estimate with the noise
        on, :mod:`fuzzybct._kernel.loop_adaptive`).
    x0 : tuple of float
        Initial state, length `order`.
    field_prefix : str
        Prefix of the field names in error messages (``"agents"``).

    Raises
    ------
    ScenarioError
        If the order is below 2, a gain is zero or non-finite, or `x0` has
        the wrong length.
    """

    name: str
    dynamics: Callable
    order: int
    input_gains: tuple[float, ...]
    params: tuple[float, ...] = ()
    noise_dim: int = 1
    x0: tuple[float, ...] = field(default=())
    additive_noise: bool = False
    field_prefix: str = "agents"

    def __post_init__(self):
        pre = self.field_prefix
        if int(self.order) != self.order or self.order < 2:
            raise ScenarioError("the order n_i must be an integer >= 2 (eq. (9))",
                                field=f"{pre}.order", value=self.order)
        if len(self.input_gains) < 1:
            raise ScenarioError("an agent needs at least one actuator (M >= 1)",
                                field=f"{pre}.input_gains", value=list(self.input_gains))
        for h, l in enumerate(self.input_gains):
            if not np.isfinite(l) or l == 0:
                raise ScenarioError(
                    f"input gain l_{h + 1} must be finite and non-zero: its sign must be "
                    "known (Assumption 3)", field=f"{pre}.input_gains", value=l)
        if self.noise_dim < 1:
            raise ScenarioError("noise_dim r must be >= 1", field=f"{pre}.noise_dim",
                                value=self.noise_dim)
        if len(self.x0) != self.order:
            raise ScenarioError(
                f"initial state must have length {self.order} (the agent's order)",
                field=f"{pre}.x0", value=list(self.x0))
        for v in (*self.x0, *self.params):
            if not np.isfinite(v):
                raise ScenarioError("values must be finite", field=pre, value=v)

    @property
    def n_actuators(self) -> int:
        """Number of actuators ``M``."""
        return len(self.input_gains)

    @property
    def input_signs(self) -> np.ndarray:
        """``sgn(l_ih)``: all the controller knows of the gains (Assumption 3)."""
        return np.sign(np.asarray(self.input_gains, dtype=float))

    def drift_diffusion(self, x) -> tuple[np.ndarray, np.ndarray]:
        """Evaluate ``f`` and ``g`` of eq. (9) at state `x` (for tests and plots).

        Parameters
        ----------
        x : array_like, shape (order,)

        Returns
        -------
        f : ndarray, shape (order,)
        g : ndarray, shape (order, noise_dim)
        """
        x = np.ascontiguousarray(x, dtype=float)
        f = np.zeros(self.order)
        g = np.zeros((self.order, self.noise_dim))
        self.dynamics(x, np.asarray(self.params, dtype=float), f, g)
        return f, g


def load_dynamics(spec: str, field_name: str = "agents.model") -> Callable:
    """Import a user's dynamics given as ``"module:function"`` and compile it.

    Parameters
    ----------
    spec : str
        ``"package.module:function"``.
    field_name : str
        Field named in the error message.

    Returns
    -------
    callable
        A numba dispatcher.

    Raises
    ------
    ScenarioError
        If the module or function cannot be imported.
    """
    return _import_njit(spec, field_name)


def _import_njit(spec: str, field_name: str) -> Callable:
    if ":" not in spec:
        raise ScenarioError("expected 'module:function'", field=field_name, value=spec)
    mod_name, _, fn_name = spec.partition(":")
    try:
        module = importlib.import_module(mod_name)
    except Exception as exc:  # noqa: BLE001 - any import failure is the user's
        raise ScenarioError(f"cannot import module {mod_name!r} ({type(exc).__name__}: {exc})",
                            field=field_name, value=spec) from None
    fn = getattr(module, fn_name, None)
    if fn is None or not callable(fn):
        raise ScenarioError(f"module {mod_name!r} has no function {fn_name!r}",
                            field=field_name, value=spec)
    if not isinstance(fn, numba.core.registry.CPUDispatcher):
        fn = numba.njit(fn)
    return fn


def builtin_model(name: str) -> _Builtin:
    """Return the description of a built-in model (``numerical``, ``vehicle``, ``chain``).

    Parameters
    ----------
    name : str
        The model's name.

    Returns
    -------
    _Builtin
        Its dynamics function, order, default parameters and input gains.

    Raises
    ------
    ScenarioError
        If `name` is not a built-in model.
    """
    try:
        return BUILTIN_MODELS[name]
    except KeyError:
        raise ScenarioError(f"unknown model; built-in models are {sorted(BUILTIN_MODELS)} "
                            "or give 'module:function'", field="agents.model",
                            value=name) from None
