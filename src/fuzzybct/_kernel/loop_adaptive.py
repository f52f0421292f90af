"""Time loop with per-lane adaptive (or fixed) steps on the virtual Brownian tree.

Every lane (path) has its own time ``t`` and step ``h``; a block of lanes advances
together, lanes that have stopped are masked.  One pass of the loop:

1. the drift and diffusion at each lane's ``(t, s)`` (also the by-products: ``z``), the
   status of that accepted state, the running ``max |z_i1|`` over ``t >= T_s``;
2. each lane's proposed step: the controller's ``h`` (adaptive) or the rest of the grid
   step ``k dt`` (fixed), cut so that it ends exactly on the next breakpoint (fault
   onset or end, ``T_s``, the horizon) and never crosses it;
3. the Brownian increments ``W(t + h) - W(t)`` of each lane's own path and noise column
   from the tree (:mod:`fuzzybct._kernel.brownian`): a fixed run at ``dt``, one at
   ``dt / 2**k`` and an adaptive run read the same path;
4. the scheme's step, then per lane:

   - ``info = 0`` and (fixed, or ``err <= 1``): accepted; a non-finite state or
     ``|x| > DIVERGENCE_LIMIT`` stops the lane as ``DIVERGED`` at ``t + h`` (only
     accepted steps can diverge);
   - ``info = 1`` (a stage left the funnel) or ``2`` (the implicit solve did not
     converge): rejected, ``h /= 4`` (fixed runs too: the grid step is split into
     substeps); below ``dt_min`` the lane stops as ``FUNNEL_EXIT`` (at ``t + h``: the
     crossing is located to within ``dt_min``) or ``STEP_UNDERFLOW`` (at ``t``);
   - ``err > 1`` (adaptive, noise off): rejected, ``h`` from
     :func:`~fuzzybct._kernel.stepsize.reject_factor`; below ``dt_min``: ``STEP_UNDERFLOW``;
   - with noise on, ``err`` never rejects a step: it only sets the next step (PI, or the
     rejection factor when ``err > 1``).  The reason: ``err`` depends on the step's own
     increment ``dW`` (through ``(g_1 - g_0) dW``), and rejecting on it makes the
     partition depend on the path's future: the rejected (large) increments are replaced
     by refined ones whose squares sum to less, so the quadratic variation the scheme sees
     falls below ``t`` and the Ito correction is lost.  Measured on geometric Brownian
     motion (``tests/test_adaptive.py``): with rejection on ``err`` the error stayed at
     0.13 for ``rtol`` from 1e-1 to 1e-4 (3000 steps) while fixed steps converged; steps
     chosen from the past only are stopping times and converge (Lamba, Mattingly and
     Stuart, IMA J. Numer. Anal. 27, 2007, make the same point for adaptive EM).
     Rejections for the funnel edge and for unsolved steps remain (they are rare and
     needed);
   - ``info >= 10``: the status ``info - 10`` at ``t``.

Explicit Euler-Maruyama has no error estimate: it is run with fixed steps only, and its
funnel exits are seen at the next evaluation (not located).

Scheme ids of this loop: ``0`` Euler-Maruyama, ``1`` backward Euler, ``2`` trapezoidal
(:data:`METHOD_IDS`).
"""

from __future__ import annotations

import time

import numba as nb
import numpy as np

from .brownian import DEPTH, T_TREE, increments, walker_init
from .schemes.problems import network_rhs
from .schemes.theta import theta_core, theta_workspace_rows
from .status import DIVERGED, FUNNEL_EXIT, INFO_FUNNEL, INFO_STATUS_OFFSET, STEP_UNDERFLOW
from .stepsize import FMAX, breakpoints, pi_factor, reject_factor

__all__ = ["METHOD_IDS", "run_lanes", "simulate_lanes", "DIVERGENCE_LIMIT"]

METHOD_IDS = {"euler-maruyama": 0, "backward-euler": 1, "trapezoidal": 2}
DIVERGENCE_LIMIT = 1e12


@nb.njit(cache=True, error_model="numpy")
def _em(m, t, h, s, f, g, dW, active, ws, s_new, err, info, count):
    ns, L = s.shape
    for a in range(ns):
        for l in range(L):
            s_new[a, l] = s[a, l] + h[l] * f[a, l]
    for i in range(m.N):
        o = m.boff[i]
        r0 = m.noff[i]
        for j in range(m.order[i]):
            for rr in range(m.noff[i + 1] - r0):
                for l in range(L):
                    s_new[o + j, l] += m.noise_scale * g[o + j, rr, l] * dW[r0 + rr, l]
    for l in range(L):
        err[l] = 0.0
        info[l] = 0


@nb.njit(cache=True, error_model="numpy")
def run_lanes(sid, m, keys, s, t_end, bps, adaptive, reject_on_err, dt, h0, dt_min, dt_max, k_err,
              ts_settle, zmax, status, stop_time, count, nacc, nrej):
    """Advance the lanes of one block from ``t = 0`` to `t_end` (see the module docstring).

    Parameters
    ----------
    sid : int
        :data:`METHOD_IDS`.
    m : KernelModel or LinearModel
    keys : ndarray of uint64, shape (L, 2)
        The lanes' path keys.
    s : ndarray, shape (ns, L)
        Initial state, advanced in place (the state at the lane's stop time).
    t_end : float
    bps : ndarray
        :func:`~fuzzybct._kernel.stepsize.breakpoints` (sorted, ending ``t_end, inf``).
    adaptive : bool
    reject_on_err : bool
        Adaptive runs: whether ``err > 1`` rejects the step (only without noise, see the
        module docstring); otherwise ``err`` sets the next step only.
    dt : float
        Fixed step (``adaptive`` false).
    h0, dt_min, dt_max : float
        First adaptive step, bounds.
    k_err : float
        Order in ``h`` of the error estimate (the controller's exponent).
    ts_settle : float
        ``T_s``: ``zmax`` is taken over ``t >= T_s``.
    zmax : ndarray, shape (N, L)
        Running ``max |z_i1|`` (start at -1).
    status, stop_time : ndarray, shape (L,)
    count : ndarray of int64, shape (4,)
        ``[block rhs evaluations, jacobians, newton iterations, linear solves]`` (a
        network evaluation counts ``N`` block evaluations).
    nacc, nrej : ndarray of int64, shape (L,)
        Accepted and rejected steps per lane.
    """
    ns, L = s.shape
    N = m.N
    R = max(m.R, 1)
    lmax = 1
    for i in range(N):
        lmax = max(lmax, m.boff[i + 1] - m.boff[i])
    ws = np.zeros((theta_workspace_rows(ns, m.rmax, lmax, N), L))
    widx = np.zeros((DEPTH + 1, R, L), np.int64)
    wval = np.zeros((2, DEPTH + 1, R, L))
    wdep = np.zeros((R, L), np.int64)
    walker_init(keys, widx, wval, wdep)
    f = np.zeros((ns, L))
    g = np.zeros((ns, m.rmax, L))
    out = np.zeros((m.n_out, L))
    s_new = np.zeros((ns, L))
    dW = np.zeros((R, L))
    err = np.zeros(L)
    info = np.zeros(L, np.int64)
    st = np.zeros(L, np.int64)
    t = np.zeros(L)
    tb = np.zeros(L)
    hs = np.zeros(L)
    h = np.full(L, dt if not adaptive else h0)
    errp = np.ones(L)
    grow = np.ones(L, np.uint8)
    act = np.ones(L, np.uint8)
    bpi = np.zeros(L, np.int64)
    kg = np.ones(L, np.int64)          # fixed runs: index of the next grid time
    while True:
        for l in range(L):
            st[l] = 0
        network_rhs(m, t, s, f, g, out, st)
        count[0] += N
        nact = 0
        for l in range(L):
            if act[l] and st[l] != 0:
                status[l] = st[l]
                stop_time[l] = t[l]
                act[l] = 0
        for i in range(N):
            for l in range(L):
                az = abs(out[i, l])
                if act[l] and t[l] >= ts_settle and az > zmax[i, l]:
                    zmax[i, l] = az
        for l in range(L):
            if act[l] and t[l] >= t_end:
                act[l] = 0
            nact += act[l]
        if nact == 0:
            break
        for l in range(L):
            if not act[l]:
                tb[l] = t[l]
                hs[l] = 0.0
                continue
            while bps[bpi[l]] <= t[l]:
                bpi[l] += 1
            nb_ = bps[bpi[l]]
            if adaptive:
                hh = min(h[l], dt_max)
                end = t[l] + hh
                if end >= nb_ or t[l] + 1.05 * hh >= nb_:
                    end = nb_
            else:
                tg = min(kg[l] * dt, nb_)
                hh = min(h[l], tg - t[l])
                end = t[l] + hh
                if end >= tg or t[l] + 1.0000001 * hh >= tg:
                    end = tg
            tb[l] = end
            hs[l] = end - t[l]
        increments(keys, t, tb, act, widx, wval, wdep, dW)
        if sid == 0:
            _em(m, t, hs, s, f, g, dW, act, ws, s_new, err, info, count)
            count[0] += 0
        elif sid == 1:
            theta_core(1.0, 1.0, m, t, hs, s, f, g, dW, act, ws, s_new, err, info, count)
        else:
            theta_core(0.5, 1.0, m, t, hs, s, f, g, dW, act, ws, s_new, err, info, count)
        for l in range(L):
            if not act[l]:
                continue
            inf = info[l]
            e = err[l]
            if inf == 0 and ((not reject_on_err) or e <= 1.0):
                bad = False
                for a in range(ns):
                    v = s_new[a, l]
                    if not (abs(v) < DIVERGENCE_LIMIT):
                        bad = True
                    s[a, l] = v
                t[l] = tb[l]
                nacc[l] += 1
                if bad:
                    status[l] = DIVERGED
                    stop_time[l] = t[l]
                    act[l] = 0
                if adaptive:
                    fac = pi_factor(e, errp[l], k_err, FMAX if grow[l] else 1.0)
                    fac = fac if (reject_on_err or e <= 1.0) else reject_factor(e, k_err)
                    h[l] = min(dt_max, max(hs[l], h[l] if grow[l] else hs[l]) * fac)
                    errp[l] = max(e, 1e-4)
                    grow[l] = 1
                else:
                    h[l] = dt
                    while kg[l] * dt <= t[l]:
                        kg[l] += 1
            elif inf >= INFO_STATUS_OFFSET:
                status[l] = inf - INFO_STATUS_OFFSET
                stop_time[l] = t[l]
                act[l] = 0
            else:
                nrej[l] += 1
                if inf != 0:
                    hn = 0.25 * hs[l]
                else:
                    hn = hs[l] * reject_factor(e, k_err)
                grow[l] = 0
                h[l] = hn
                if hn < dt_min:
                    status[l] = FUNNEL_EXIT if inf == INFO_FUNNEL else STEP_UNDERFLOW
                    stop_time[l] = tb[l] if inf == INFO_FUNNEL else t[l]
                    act[l] = 0


def simulate_lanes(m, keys, x0, horizon, method, *, adaptive, dt=None, h0=1e-6, dt_min=1e-10,
                   dt_max=None, lanes=16):
    """Run `method` on every path of `keys` from ``x0`` over ``[0, horizon]``.

    Parameters
    ----------
    m : KernelModel or LinearModel
        Tolerances from ``m.rtol``, ``m.atol``.
    keys : ndarray of uint64, shape (P, 2)
    x0 : ndarray, shape (ns,) or (ns, P)
    horizon : float
        At most ``T_TREE``.
    method : str
        A key of :data:`METHOD_IDS`.
    adaptive : bool
    dt : float, optional
        The fixed step (required when not adaptive).
    h0, dt_min, dt_max : float
    lanes : int
        Block size.

    Returns
    -------
    dict
        ``zmax (N, P)``, ``status (P,)``, ``stop_time (P,)``, ``x (ns, P)`` final state,
        ``count (4,)``, ``accepted``, ``rejected`` (P,), ``wall`` (s).
    """
    if method not in METHOD_IDS:
        raise ValueError(f"method = {method!r}: choose one of {list(METHOD_IDS)}")
    if not 0.0 < horizon <= T_TREE:
        raise ValueError(f"horizon = {horizon}: must lie in (0, {T_TREE}]")
    if not adaptive and not (dt and dt > 0):
        raise ValueError(f"dt = {dt}: a fixed-step run needs dt > 0")
    if adaptive and method == "euler-maruyama":
        raise ValueError("method = 'euler-maruyama': has no error estimate; run it with fixed steps")
    sid = METHOD_IDS[method]
    P = keys.shape[0]
    ns = int(m.boff[-1])
    X = np.array(x0, dtype=float)
    if X.ndim == 1:
        X = np.repeat(X[:, None], P, axis=1)
    bps = breakpoints(m, horizon)
    k_err = 2.0 if m.noise_scale == 0.0 else 1.0
    ts = float(getattr(m, "ts_settle", 0.0))
    N = int(m.N)
    zmax = -np.ones((N, P))
    status = np.zeros(P, np.int64)
    stop = np.full(P, np.nan)
    count = np.zeros(4, np.int64)
    nacc = np.zeros(P, np.int64)
    nrej = np.zeros(P, np.int64)
    t0 = time.perf_counter()
    for b0 in range(0, P, lanes):
        b1 = min(P, b0 + lanes)
        s = np.ascontiguousarray(X[:, b0:b1])
        z = np.ascontiguousarray(zmax[:, b0:b1])
        stb, spb = status[b0:b1].copy(), stop[b0:b1].copy()
        na, nr = nacc[b0:b1].copy(), nrej[b0:b1].copy()
        run_lanes(sid, m, np.ascontiguousarray(keys[b0:b1]), s, float(horizon), bps,
                  bool(adaptive), bool(adaptive and m.noise_scale == 0.0), float(dt or 0.0), float(h0), float(dt_min),
                  float(dt_max or horizon), k_err, ts, z, stb, spb, count, na, nr)
        X[:, b0:b1] = s
        zmax[:, b0:b1] = z
        status[b0:b1], stop[b0:b1], nacc[b0:b1], nrej[b0:b1] = stb, spb, na, nr
    return {"zmax": zmax, "status": status, "stop_time": stop, "x": X, "count": count,
            "accepted": nacc, "rejected": nrej, "wall": time.perf_counter() - t0}
