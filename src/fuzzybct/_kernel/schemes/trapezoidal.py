"""The drift-implicit trapezoidal rule solved to convergence, Ito.

``X_1 = X_0 + h/2 [f(t_0, X_0) + f(t_1^-, X_1)] + noise_scale g(t_0, X_0) dW``, Newton per follower block
and block Gauss-Seidel over neighbours to the tolerance of
:mod:`fuzzybct._kernel.schemes.theta` (which documents the solver, the error estimate and
the failure codes).  Strong order 0.5 and weak order 1 for multiplicative noise, strong
order 1 for additive noise, order 2 without noise; A-stable, not L-stable (very stiff modes are
carried with amplification near -1 rather than damped: large steps are checked against the
convergence study).
"""

from __future__ import annotations

import numba as nb

from ..registry import Scheme, register
from .theta import theta_core, theta_workspace_rows

__all__ = ["tr_step", "tr_workspace", "TRAPEZOIDAL"]


@nb.njit(cache=True, error_model="numpy")
def tr_step(m, t, h, s, f, g, dW, active, ws, s_new, err, info, count):
    """One trapezoidal step of every lane (``f``, ``g`` at ``(t, s)``)."""
    theta_core(0.5, 1.0, m, t, h, s, f, g, dW, active, ws, s_new, err, info, count)


def tr_workspace(ns, rmax, R, L, lmax):
    """Workspace shape ``(rows, L)`` (room for up to ``ns`` blocks)."""
    return (theta_workspace_rows(ns, rmax, lmax, ns), L)


TRAPEZOIDAL = register(Scheme(name="trapezoidal", step=tr_step, workspace=tr_workspace,
                                 strong_order=0.5, weak_order=1.0, calculus="ito",
                                 implicit=True, embedded=True))
