"""Explicit Euler-Maruyama over a block of lanes (contract section 4).

``X_{k+1} = X_k + f(t_k, X_k) h + noise_scale g(t_k, X_k) dW_k``: strong order
0.5 (1 for additive noise), weak order 1, Ito.  Explicit: stable for ``h`` below
about ``2 / |lambda_max|`` of the closed loop's Jacobian.
"""

from __future__ import annotations

import numba
import numpy as np

from ..registry import Scheme, register

__all__ = ["em_step", "em_workspace", "add_noise", "EULER_MARUYAMA"]


@numba.njit(cache=True, error_model="numpy", _nrt=False, inline="always")
def add_noise(m, g, dW, acc, out):
    """``out[a] += noise_scale sum_c g[a, c] dW[c]`` on each agent's plant rows ``a``, agent
    ``i`` reading its own columns ``dW[noff[i]:noff[i+1]]`` (``acc``: a scratch row)."""
    L = out.shape[1]
    ns_scale = m.noise_scale
    for i in range(m.N):
        r0 = m.noff[i]
        r = m.noff[i + 1] - r0
        o = m.boff[i]
        for j in range(m.order[i]):
            a = o + j
            sn = out[a]
            # one and two columns in one pass (the same sums, in the same order), more
            # through the accumulator row
            if r == 1:
                ga, dw = g[a, 0], dW[r0]
                for l in range(L):
                    sn[l] += ns_scale * (0.0 + ga[l] * dw[l])
                continue
            if r == 2:
                ga, dw, gb, dv = g[a, 0], dW[r0], g[a, 1], dW[r0 + 1]
                for l in range(L):
                    sn[l] += ns_scale * ((0.0 + ga[l] * dw[l]) + gb[l] * dv[l])
                continue
            for l in range(L):
                acc[l] = 0.0
            for rr in range(r):
                ga = g[a, rr]
                dw = dW[r0 + rr]
                for l in range(L):
                    acc[l] += ga[l] * dw[l]
            for l in range(L):
                sn[l] += ns_scale * acc[l]


@numba.njit(cache=True, error_model="numpy", _nrt=False)
def em_step(m, t, h, s, f, g, dW, active, ws, s_new, err, info, count):
    """One Euler-Maruyama step of every lane (masked lanes are computed too).

    ``f``, ``g`` are the drift and diffusion at ``(t, s)``, evaluated by the time
    loop (first same as last); noise enters the plant rows of each agent only
    (:func:`add_noise`).
    """
    ns = s.shape[0]
    L = s.shape[1]
    for a in range(ns):
        sa = s[a]
        fa = f[a]
        sn = s_new[a]
        for l in range(L):
            sn[l] = sa[l] + fa[l] * h[l]
    add_noise(m, g, dW, ws[0], s_new)
    for l in range(L):
        err[l] = 0.0
        info[l] = 0
    count[0] += 1


def em_workspace(ns, rmax, R, L, lmax):
    """Workspace shape: one accumulator row."""
    return (1, L)


EULER_MARUYAMA = register(Scheme(name="euler-maruyama", step=em_step, workspace=em_workspace,
                                 strong_order=0.5, weak_order=1.0, calculus="ito",
                                 implicit=False, embedded=False))
