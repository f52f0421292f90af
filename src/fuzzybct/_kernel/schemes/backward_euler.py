"""Backward Euler (drift-implicit Euler-Maruyama) solved to convergence, Ito.

``X_1 = X_0 + h f(t_1^-, X_1) + noise_scale g(t_0, X_0) dW``, Newton per follower block
and block Gauss-Seidel over neighbours to the tolerance of
:mod:`fuzzybct._kernel.schemes.theta` (which documents the solver, the error estimate and
the failure codes).  Strong order 0.5 and weak order 1 for multiplicative noise, strong
order 1 for additive noise, order 1 without noise; L-stable (stiff modes are damped at
any step, including ones of the loop that should not be: check large steps against the
convergence study).
"""

from __future__ import annotations

import numba as nb

from ..registry import Scheme, register
from .theta import theta_core, theta_workspace_rows

__all__ = ["be_step", "be_workspace", "BACKWARD_EULER"]


@nb.njit(cache=True, error_model="numpy")
def be_step(m, t, h, s, f, g, dW, active, ws, s_new, err, info, count):
    """One backward Euler step of every lane (``f``, ``g`` at ``(t, s)``)."""
    theta_core(1.0, 1.0, m, t, h, s, f, g, dW, active, ws, s_new, err, info, count)


def be_workspace(ns, rmax, R, L, lmax):
    """Workspace shape ``(rows, L)`` (room for up to ``ns`` blocks)."""
    return (theta_workspace_rows(ns, rmax, lmax, ns), L)


BACKWARD_EULER = register(Scheme(name="backward-euler", step=be_step, workspace=be_workspace,
                                 strong_order=0.5, weak_order=1.0, calculus="ito",
                                 implicit=True, embedded=True))
