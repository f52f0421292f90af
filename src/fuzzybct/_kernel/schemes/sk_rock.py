"""SK-ROCK: an explicit stabilised (Runge-Kutta-Chebyshev) scheme for stiff Ito SDEs.

Abdulle, Almuslimani and Vilmart (2018), "Optimal explicit stabilized integrator of weak
order one for stiff and ergodic stochastic differential equations", SIAM/ASA J.
Uncertainty Quantification 6(2), 937-964.  With ``s`` stages, damping ``eta = 0.05``,
``omega_0 = 1 + eta / s^2`` and ``omega_1 = T_s(omega_0) / T_s'(omega_0)`` (``T_j`` the
Chebyshev polynomials of the first kind)::

    Q   = noise_scale g(t, X) dW
    K_0 = X
    K_1 = X + mu_1 h f(t, X + nu_1 Q) + kappa_1 Q
    K_j = mu_j h f(t + c_{j-1} h, K_{j-1}) + nu_j K_{j-1} + kappa_j K_{j-2},  j = 2 .. s
    X'  = K_s

with ``mu_1 = omega_1 / omega_0``, ``nu_1 = s omega_1 / 2``, ``kappa_1 = s omega_1 /
omega_0`` and, for ``j >= 2``, ``mu_j = 2 omega_1 T_{j-1} / T_j``, ``nu_j = 2 omega_0 T_{j-1}
/ T_j``, ``kappa_j = -T_{j-2} / T_j`` (all at ``omega_0``); ``c_j`` are the stage times
(``c_j = mu_j + nu_j c_{j-1} + kappa_j c_{j-2}``, ``c_s = 1``).

Orders (Ito): strong 0.5 (1 with additive noise), weak 1; deterministic order 1.  Its
mean-square stability domain covers ``h lambda`` in ``[-L_s, 0]`` with
``L_s = (1 + omega_0) / omega_1`` (about ``1.93 s^2``; :func:`stability_interval`), so
``s`` stages reach ``s^2`` times further along the negative real axis than ``s`` Euler
steps of the same cost.  It is explicit: ``s`` right-hand-side evaluations a step, no
Jacobian, no Newton iteration, and it runs in the vectorised lane loop of
:mod:`fuzzybct._kernel.loop` at the explicit kernel's speed per evaluation.

The number of stages is ``m.stages`` (``[simulation] stages``), fixed for a run; it must
cover the stiffness that the loop meets (``dt |lambda_max| <= L_s``), which
``docs/results/stiff_convergence.md`` measured for the built-in scenarios.
"""

from __future__ import annotations

import numba
import numpy as np

from ..registry import Scheme, register
from ..rhs import rhs_eval
from ..status import INFO_AGENT_STRIDE, INFO_FUNNEL, INFO_STATUS_OFFSET
from .euler_maruyama import add_noise

__all__ = ["skrock_step", "skrock_workspace", "skrock_coefficients", "stability_interval",
           "ETA", "SK_ROCK"]

ETA = 0.05
"""Damping of the Chebyshev polynomial (the published choice)."""


@numba.njit(cache=True, error_model="numpy", _nrt=False)
def skrock_coefficients(S, eta):
    """``(omega_0, omega_1)`` of the damped Chebyshev polynomial of degree `S`."""
    w0 = 1.0 + eta / (S * S)
    tm2 = 1.0
    tm1 = w0
    dm2 = 0.0
    dm1 = 1.0
    for _ in range(2, S + 1):
        tj = 2.0 * w0 * tm1 - tm2
        dj = 2.0 * tm1 + 2.0 * w0 * dm1 - dm2
        tm2 = tm1
        tm1 = tj
        dm2 = dm1
        dm1 = dj
    return w0, tm1 / dm1


def stability_interval(stages: int, eta: float = ETA) -> float:
    """``L_s``: the scheme is stable for real ``h lambda`` in ``[-L_s, 0]``.

    Parameters
    ----------
    stages : int
    eta : float

    Returns
    -------
    float
        ``(1 + omega_0) / omega_1``, about ``(2 - 4 eta / 3) stages^2``.
    """
    w0, w1 = skrock_coefficients(int(stages), float(eta))
    return (1.0 + w0) / w1


@numba.njit(cache=True, error_model="numpy", _nrt=False, inline="always")
def _stage_status(m, st, out, info, L):
    """A stage's evaluation status into ``info`` (first event wins), ``st`` cleared."""
    arow = out[2 * m.N + 2 * m.M + 1]
    for l in range(L):
        code = st[l]
        agent = np.int64(arow[l]) if m.problem == 0 else -1
        new = INFO_FUNNEL if code == 1 else INFO_STATUS_OFFSET + code + INFO_AGENT_STRIDE * (
            agent + 1)
        info[l] = new if (code != 0 and info[l] == 0) else info[l]
        st[l] = 0


@numba.njit(cache=True, error_model="numpy", _nrt=False)
def skrock_step(m, t, h, s, f, g, dW, active, ws, s_new, err, info, count, out, st, tmp, xb,
                fb, gb):
    """One SK-ROCK step of every lane with ``m.stages`` stages (module docstring).

    The contract's step (section 4 of :mod:`fuzzybct._kernel`) plus the loop's evaluation
    scratch: ``out``, ``st`` (the by-products and status of :func:`rhs_eval`, free again
    once the loop has recorded the evaluation at ``(t, s)``), ``tmp``, ``xb``, ``fb``,
    ``gb``.  ``f`` and ``g`` are overwritten by the stage evaluations after ``Q`` is
    formed (the loop evaluates both afresh at the next step).  ``info`` is 1 where a
    stage left the funnel, ``10 + code`` (with the agent) for a non-finite leader or
    dynamics in a stage; ``err`` is used as the stage times and left 0 (no estimate).
    """
    ns = s.shape[0]
    L = s.shape[1]
    S = max(m.stages, 1)
    w0, w1 = skrock_coefficients(S, ETA)
    mu1 = w1 / w0
    nu1 = S * w1 / 2.0
    kap1 = S * w1 / w0
    Q = ws[0:ns]
    A = ws[ns:2 * ns]
    B = ws[2 * ns:3 * ns]
    C = ws[3 * ns:4 * ns]
    for a in range(ns):
        qa = Q[a]
        for l in range(L):
            qa[l] = 0.0
    add_noise(m, g, dW, A[0], Q)  # A is free until stage 1 writes K_1
    for l in range(L):
        info[l] = 0
        st[l] = 0
    for a in range(ns):  # the first stage's argument X + nu_1 Q, in C
        sa = s[a]
        qa = Q[a]
        ca = C[a]
        for l in range(L):
            ca[l] = sa[l] + nu1 * qa[l]
    # stage j evaluates f at K_{j-1} (stage 1: at X + nu_1 Q) and writes K_j into buffer
    # j % 3 of (C, A, B); K_0 = s.  One call site of the right-hand side: each one is
    # another copy of it in the compiled kernel (about 4 s of the first compile).
    bjm1 = 1.0 / w0
    bjm2 = 1.0
    tm2 = 1.0
    tm1 = w0
    cm1 = 0.0  # stage time of the evaluation (c_0 = 0 for stage 1)
    cm2 = 0.0
    for j in range(1, S + 1):
        r1 = (j - 1) % 3
        r2 = (j - 2) % 3
        r0 = j % 3
        K2 = s if j <= 2 else (A if r2 == 1 else (B if r2 == 2 else C))
        K0 = A if r0 == 1 else (B if r0 == 2 else C)
        # the recurrence's coefficients (stage 1 uses mu_1 and kappa_1 only)
        tj = 2.0 * w0 * tm1 - tm2
        bj = 1.0 / tj
        mu = mu1 if j == 1 else 2.0 * w1 * bj / bjm1
        nu = 2.0 * w0 * bj / bjm1
        kap = -bj / bjm2
        for l in range(L):
            err[l] = t[l] + cm1 * h[l]
        K1 = C if j == 1 else (A if r1 == 1 else (B if r1 == 2 else C))  # K_{j-1}
        rhs_eval(m, err, K1, f, g, out, st, tmp, xb, fb, gb)
        _stage_status(m, st, out, info, L)
        for a in range(ns):
            k1 = K1[a]
            k2 = K2[a]
            k0 = K0[a]
            fa = f[a]
            qa = Q[a]
            if j == 1:  # K_1 = X + mu_1 h f + kappa_1 Q
                for l in range(L):
                    k0[l] = s[a, l] + mu * h[l] * fa[l] + kap1 * qa[l]
            else:
                for l in range(L):
                    k0[l] = mu * h[l] * fa[l] + nu * k1[l] + kap * k2[l]
        cj = mu if j == 1 else mu + nu * cm1 + kap * cm2
        cm2 = cm1
        cm1 = cj
        if j > 1:  # T_1 = omega_0 and b_1 = 1 / omega_0 are the initial values
            bjm2 = bjm1
            bjm1 = bj
            tm2 = tm1
            tm1 = tj
    rs = S % 3
    KS = A if rs == 1 else (B if rs == 2 else C)
    for a in range(ns):
        ks = KS[a]
        sn = s_new[a]
        for l in range(L):
            sn[l] = ks[l]
    for l in range(L):
        err[l] = 0.0
    count[0] += S


def skrock_workspace(ns, rmax, R, L, lmax):
    """Workspace shape: ``Q`` and three stage buffers of the state's shape."""
    return (4 * ns, L)


SK_ROCK = register(Scheme(name="sk-rock", step=skrock_step, workspace=skrock_workspace,
                          strong_order=0.5, weak_order=1.0, calculus="ito", implicit=False,
                          embedded=False))

SK_ROCK_ID = SK_ROCK.id
"""Its id in the fixed dispatch of :func:`fuzzybct._kernel.loop.scheme_step`."""
