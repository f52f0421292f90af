"""Agent dynamics (eq. (9)) and the leader signal over a block of lanes.

Built-in models have fixed ids (``BUILTIN_IDS``) and lane versions written here
(they vectorise: the sines of the numerical and chain models are
:func:`~fuzzybct._kernel.fastmath.fsin`, with libm for arguments beyond its range).  A user's
model (id >= ``N_BUILTIN``) is called lane by lane with the scalar contract of
:mod:`fuzzybct.agents`: ``dynamics(x, p, f, g)``.

This file is the only part of the kernel that names user code.  For a scenario
with user functions, :mod:`fuzzybct._kernel.compile` writes a copy of the kernel
package into the user cache directory whose ``models.py`` imports those
functions in ``user_dynamics`` / ``leader_user`` (so that numba's on-disk cache
works for them as for the built-ins).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from fuzzybct.agents import chain_dynamics, numerical_dynamics, vehicle_dynamics

from .fastmath import FSIN_LIMIT, fsin

# <user-imports>
# </user-imports>

__all__ = ["BUILTIN_IDS", "N_BUILTIN", "dynamics_lanes", "leader_user", "user_dynamics"]

BUILTIN_IDS = {"numerical": 0, "vehicle": 1, "chain": 2}
N_BUILTIN = 3
_OPTS = dict(cache=True, error_model="numpy")


@numba.njit(**_OPTS)
def leader_user(t):
    """The user's leader ``(y_r(t), ydot_r(t))``; none in this build."""
    return 0.0, 0.0


@numba.njit(**_OPTS)
def user_dynamics(k, x, p, f, g):
    """Call user model ``k`` (``k = id - N_BUILTIN``); none in this build."""
    return None


@numba.njit(cache=True, error_model="numpy", _nrt=False)
def dynamics_lanes(mid, x, p, f, g, xb, fb, gb):
    """Evaluate model `mid` on every lane: ``x (n, L)`` -> ``f (n, L)``, ``g (n, rmax, L)``.

    ``xb (n,)``, ``fb (n,)``, ``gb (n, rmax)`` are scratch for the scalar contract.
    """
    n = x.shape[0]
    L = x.shape[1]
    if mid == 1:  # vehicle (eq. 43, R14)
        a = -(p[1] / p[0])
        c = p[2] * p[3]
        s = p[4] / p[0]
        x1 = x[1]
        f0 = f[0]
        f1 = f[1]
        g0 = g[0, 0]
        g1 = g[1, 0]
        for l in range(L):
            f0[l] = 0.0
            f1[l] = a * x1[l] - c
            g0[l] = 0.0
            g1[l] = s
    elif mid == 0:  # numerical example (Section VI)
        # the vectorisable sine; arguments beyond its range (and non-finite ones) are
        # evaluated again with libm in a pass of their own (libm's sin in this loop kept it
        # scalar: a quarter of an explicit `numerical` step)
        nfar = 0
        for l in range(L):
            x0 = x[0, l]
            x1 = x[1, l]
            a0 = p[4] * x0
            a1 = p[4] * x0 * x1
            f[0, l] = p[0] * x0
            f[1, l] = p[1] * x0 * x1
            g[0, 0, l] = p[2] * fsin(a0)
            g[1, 0, l] = p[3] * fsin(a1)
            nfar += 0 if (abs(a0) < FSIN_LIMIT) & (abs(a1) < FSIN_LIMIT) else 1
        if nfar > 0:
            for l in range(L):
                a0 = p[4] * x[0, l]
                a1 = p[4] * x[0, l] * x[1, l]
                if not (abs(a0) < FSIN_LIMIT and abs(a1) < FSIN_LIMIT):
                    g[0, 0, l] = p[2] * math.sin(a0)
                    g[1, 0, l] = p[3] * math.sin(a1)
    elif mid == 2:  # generic chain (the sines as in the numerical example)
        nfar = 0
        for j in range(n):
            for l in range(L):
                xj = x[j, l]
                x0 = x[0, l]
                f[j, l] = p[0] * fsin(xj) + p[1] * x0 * xj
                g[j, 0, l] = p[2] * fsin(x0)
                nfar += 0 if (abs(xj) < FSIN_LIMIT) & (abs(x0) < FSIN_LIMIT) else 1
        if nfar > 0:
            for j in range(n):
                for l in range(L):
                    xj = x[j, l]
                    x0 = x[0, l]
                    if not (abs(xj) < FSIN_LIMIT and abs(x0) < FSIN_LIMIT):
                        f[j, l] = p[0] * math.sin(xj) + p[1] * x0 * xj
                        g[j, 0, l] = p[2] * math.sin(x0)
    else:
        r = gb.shape[1]
        for l in range(L):
            for j in range(n):
                xb[j] = x[j, l]
                fb[j] = 0.0
                for rr in range(r):
                    gb[j, rr] = 0.0
            user_dynamics(mid - N_BUILTIN, xb, p, fb, gb)
            for j in range(n):
                f[j, l] = fb[j]
                for rr in range(r):
                    g[j, rr, l] = gb[j, rr]
