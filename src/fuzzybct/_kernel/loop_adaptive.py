"""Time loop with per-lane adaptive (or fixed) steps on the virtual Brownian tree.

Every lane (path) has its own time ``t`` and step ``h``; a block of lanes advances
together, lanes that have stopped are masked.  One pass of the loop:

1. the drift and diffusion at each lane's ``(t, s)`` (also the by-products ``z``,
   ``e_star``, ``u``, ``omega``), the record of that accepted state when ``t`` is a
   record time (the same rows as the EM loop of :mod:`fuzzybct._kernel.loop`), its
   status, and the EM loop's running statistics over every accepted state: ``max |z_i1|``
   over ``t >= T_s``, ``max |u_ih|``, ``max |x_ij|``; the IAE of ``|z_i1|`` over
   ``[0, T_s)`` is the left-point sum with the accepted step lengths (EM: ``dt``);
2. each lane's proposed step: the controller's ``h`` (adaptive) or the rest of the grid
   step ``k dt`` (fixed), cut so that it ends exactly on the next breakpoint (fault
   onset or end, ``T_s``, a record time, the horizon) and never crosses it;
3. the Brownian increments ``W(t + h) - W(t)`` of each lane's own path and noise column
   from the tree (:mod:`fuzzybct._kernel.brownian`): a fixed run at ``dt``, one at
   ``dt / 2**k`` and an adaptive run read the same path;
4. the scheme's step, then per lane:

   - ``info = 0`` and (fixed, or ``err <= 1``): accepted; a non-finite state or
     ``|x| > DIVERGENCE_LIMIT`` stops the lane as ``DIVERGED`` at ``t + h`` (only
     accepted steps can diverge);
   - ``info = 1`` (a stage left the funnel) or ``2`` (the implicit solve did not
     converge): rejected, ``h /= 4`` (fixed runs too: the grid step is split into
     substeps); when that falls below ``dt_min`` the lane takes one explicit step over
     ``[t, t + h]`` (``h < 4 dt_min``): if the evaluation there has ``|z_i1| >= sigma``
     the lane stops as ``FUNNEL_EXIT`` at ``t + h`` (the crossing located to within
     ``4 dt_min``, with that state), else the step is undone and the lane stops as
     ``STEP_UNDERFLOW`` at ``t``;
   - ``err > 1`` (adaptive, and noise off or additive, ``reject_on_err``): rejected,
     ``h`` from :func:`~fuzzybct._kernel.stepsize.reject_factor`; below ``dt_min``:
     ``STEP_UNDERFLOW`` (an accepted step never sets a next step below ``dt_min``);
   - with multiplicative noise (a diffusion that depends on the state), ``err`` never
     rejects a step: it only sets the next step (PI, or the rejection factor when
     ``err > 1``).  The reason: ``err`` depends on the step's own increment ``dW``
     (through ``(g_1 - g_0) dW``), and rejecting on it makes the partition depend on the
     path's future: the rejected (large) increments are replaced by refined ones whose
     squares sum to less, so the quadratic variation the scheme sees falls below ``t``
     and the Ito correction is lost.  Measured on geometric Brownian motion
     (``tests/test_adaptive.py``): with rejection on ``err`` the error stayed at 0.13 for
     ``rtol`` from 1e-1 to 1e-4 (3000 steps) while fixed steps converged; steps chosen
     from the past only are stopping times and converge (Lamba, Mattingly and Stuart, IMA
     J. Numer. Anal. 27, 2007, make the same point for adaptive EM).  With additive noise
     there is no Ito correction to lose: the drift-implicit schemes are strong order 1
     there, and a step control that looks at the path's own increments on a Brownian tree
     converges for such schemes (Gaines and Lyons, SIAM J. Appl. Math. 57, 1997).
     Measured (``tests/test_adaptive.py``, Ornstein-Uhlenbeck on the tree): with
     rejection the pathwise error falls with ``rtol`` and ``E X_T^2`` keeps the fine
     reference's.  Without rejection a step whose error is far beyond the tolerance is
     accepted, which on ``vehicles`` at the printed noise flung calm paths to the funnel
     edge at loose tolerances (docs/results/stiff_convergence.md, section "Looser
     tolerances, and rejection with additive noise").  With the noise on, a step is
     never rejected on ``err`` below ``dt_min``: a step whose retry would fall below it
     is accepted as it is, as under the multiplicative rule (measured:
     `vehicles-cooperative` at the printed noise and rtol 1e-5 stopped at t = 0 with step
     underflow otherwise, after six rejections from 1e-6 s, where the rule without
     rejection ran).  Rejections for the funnel edge and for unsolved steps remain in
     every case (they are rare and needed);
   - ``info >= 10``: the status ``info - 10`` at ``t``.

A run may be split into calls of :func:`run_blocks` at breakpoints (the driver splits
at record times, for its progress bar and Ctrl-C): the loop's per-lane state travels
between calls, so the steps, and the results, do not depend on the split, nor on the
block size, the threads or the other lanes of a block.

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
from .schemes.euler_maruyama import em_step
from .schemes.problems import network_rhs
from .schemes.theta import theta_core, theta_workspace_rows
from .status import (DIVERGED, FUNNEL_EXIT, INFO_FUNNEL, INFO_STATUS_OFFSET, STEP_UNDERFLOW,
                     info_agent, info_status)
from .stepsize import FMAX, accepted_step, breakpoints, pi_factor, reject_factor

__all__ = ["METHOD_IDS", "run_blocks", "LaneRun", "simulate_lanes", "DIVERGENCE_LIMIT",
           "additive_noise"]

METHOD_IDS = {"euler-maruyama": 0, "backward-euler": 1, "trapezoidal": 2}
DIVERGENCE_LIMIT = 1e12


def additive_noise(m) -> bool:
    """Whether the diffusion of the linear test SDE `m` (``problem == 1``) is independent
    of the state (its ``lin_B`` zero).  The closed loop's is decided from the scenario,
    ``[agents] additive_noise`` (:func:`fuzzybct.simulation.rejects_on_error`, which
    :func:`fuzzybct.simulate` and the studies pass to :class:`LaneRun`); without it a
    closed-loop model is taken as multiplicative.

    Parameters
    ----------
    m : KernelModel or LinearModel

    Returns
    -------
    bool
    """
    return int(m.problem) == 1 and not bool(np.any(np.asarray(m.lin_B)))


@nb.njit(cache=True, error_model="numpy")
def _lane_block(sid, m, keys, s, t, h, errp, grow, act, bpi, kg, ri, fresh, t_stop, bps, rec_t,
                adaptive, reject_on_err, dt, dt_min, dt_max, k_err, ts_settle, aoff, M,
                status, stop_time, stop_agent, sat, stats, rec_s, rec_o, p0, count, nacc, nrej,
                ws):
    """Advance one block of lanes until each reaches `t_stop` or stops (module docstring).

    Every per-lane array is the block's slice (lanes last) and carries the loop's state
    from one call to the next (``t``, ``h``, ``errp``, ``grow``, ``act``, ``bpi``, ``kg``,
    ``ri``, ``fresh``, and the scheme's workspace ``ws``, which keeps each lane's last
    block Jacobians for its next Newton solve), so that a run split at breakpoints into
    several calls takes the same steps as one call.
    """
    ns, L = s.shape
    N = m.N
    R = max(m.R, 1)
    nrec = rec_t.shape[0]
    nro = 2 * N + 2 * M
    sat_row = nro
    agent_row = nro + 1
    em_count = np.zeros(4, np.int64)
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
    tb = np.zeros(L)
    hs = np.zeros(L)
    run = np.zeros(L, np.uint8)
    s_keep = np.zeros((ns, L))
    t_keep = np.zeros(L)
    while True:
        for l in range(L):
            st[l] = 0
        network_rhs(m, t, s, f, g, out, st)
        count[0] += N
        # the accepted state at t: record, status, saturation count (as the EM loop)
        for l in range(L):
            run[l] = 0
            if not act[l]:
                continue
            if fresh[l] == 2 and st[l] != FUNNEL_EXIT:
                # the explicit last step at the edge did not cross: back to the state
                # where the step fell below dt_min, which could not be resolved
                t[l] = t_keep[l]
                for a in range(ns):
                    s[a, l] = s_keep[a, l]
                status[l] = STEP_UNDERFLOW
                stop_time[l] = t[l]
                act[l] = 0
                continue
            while ri[l] < nrec and rec_t[ri[l]] < t[l]:
                ri[l] += 1           # never happens: record times are breakpoints
            if ri[l] < nrec and rec_t[ri[l]] == t[l]:
                p = p0 + l
                r_i = ri[l]
                for a in range(ns):
                    rec_s[p, r_i, a] = s[a, l]
                for a in range(nro):
                    rec_o[p, r_i, a] = out[a, l]
                ri[l] += 1
            if st[l] != 0:
                status[l] = st[l]
                stop_time[l] = t[l]
                stop_agent[l] = np.int64(out[agent_row, l])
                act[l] = 0
                continue
            if fresh[l]:
                sat[l] += 1 if out[sat_row, l] != 0.0 else 0
                fresh[l] = 0
            run[l] = 1 if t[l] < t_stop else 0
        # running statistics over the accepted states: max|z| after T_s, max|u|, max|x|
        for i in range(N):
            for l in range(L):
                if act[l]:
                    az = abs(out[i, l])
                    if t[l] >= ts_settle and az > stats[0, i, l]:
                        stats[0, i, l] = az
                    for a in range(aoff[i], aoff[i + 1]):
                        au = abs(out[2 * N + a, l])
                        if au > stats[1, i, l]:
                            stats[1, i, l] = au
                    o = m.boff[i]
                    for j in range(m.order[i]):
                        ax = abs(s[o + j, l])
                        if ax > stats[3, i, l]:
                            stats[3, i, l] = ax
        nrun = 0
        for l in range(L):
            nrun += run[l]
        if nrun == 0:
            break
        for l in range(L):
            if not run[l]:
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
        increments(keys, t, tb, run, widx, wval, wdep, dW)
        if sid == 0:
            # the registered step (it counts its evaluation in the lane kernel's
            # convention; this loop counts the network evaluation above itself)
            em_step(m, t, hs, s, f, g, dW, run, ws, s_new, err, info, em_count)
        elif sid == 1:
            theta_core(1.0, 1.0, m, t, hs, s, f, g, dW, run, ws, s_new, err, info, count)
        else:
            theta_core(0.5, 1.0, m, t, hs, s, f, g, dW, run, ws, s_new, err, info, count)
        for l in range(L):
            if not run[l]:
                continue
            inf = info[l]
            e = err[l]
            # with the noise on, a step that fails the error test only where no step of
            # at least dt_min could pass it is accepted (the multiplicative rule's
            # behaviour), not stopped: the estimate's noise-driven part may not fall
            # below the tolerance at dt_min (module docstring)
            floor = (reject_on_err and e > 1.0 and m.noise_scale != 0.0
                     and hs[l] * reject_factor(e, k_err) < dt_min)
            if inf == 0 and ((not reject_on_err) or e <= 1.0 or floor):
                if t[l] < ts_settle:  # IAE on [0, T_s): left point times the accepted step
                    for i in range(N):
                        stats[2, i, l] += abs(out[i, l]) * hs[l]
                bad = False
                for a in range(ns):
                    v = s_new[a, l]
                    if not (abs(v) < DIVERGENCE_LIMIT):
                        bad = True
                    s[a, l] = v
                t[l] = tb[l]
                nacc[l] += 1
                fresh[l] = 1
                if bad:
                    status[l] = DIVERGED
                    stop_time[l] = t[l]
                    act[l] = 0
                if adaptive:
                    fac = pi_factor(e, errp[l], k_err, FMAX if grow[l] else 1.0)
                    fac = fac if (reject_on_err or e <= 1.0) else reject_factor(e, k_err)
                    # never below dt_min after an accepted step: only a rejection may
                    # ask for less (and then the path stops)
                    h[l] = accepted_step(hs[l], h[l], fac, grow[l], dt_min, dt_max)
                    errp[l] = max(e, 1e-4)
                    grow[l] = 1
                else:
                    h[l] = dt
                    while kg[l] * dt <= t[l]:
                        kg[l] += 1
            elif inf >= INFO_STATUS_OFFSET:
                status[l] = info_status(inf)
                stop_agent[l] = info_agent(inf)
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
                if hn < dt_min and inf != 0:
                    # the funnel edge (a stage left it, or Newton failed against the
                    # barrier xi -> inf), located to within 4 dt_min: one explicit step
                    # over [t, t + hs]; if the next evaluation sees |z| >= sigma there the
                    # path left the funnel at t + hs (status FUNNEL_EXIT, as the EM loop's
                    # exit; z depends on the plant rows only, which are not stiff), else
                    # the step is restored and the path stops as STEP_UNDERFLOW at t
                    t_keep[l] = t[l]
                    for a in range(ns):
                        s_keep[a, l] = s[a, l]
                        s[a, l] += hs[l] * f[a, l]
                    for i in range(N):
                        o = m.boff[i]
                        r0 = m.noff[i]
                        for j in range(m.order[i]):
                            for rr in range(m.noff[i + 1] - r0):
                                s[o + j, l] += m.noise_scale * g[o + j, rr, l] * dW[r0 + rr, l]
                    t[l] = tb[l]
                    fresh[l] = 2
                elif hn < dt_min:
                    status[l] = STEP_UNDERFLOW
                    stop_time[l] = t[l]
                    act[l] = 0


@nb.njit(cache=True, parallel=True, error_model="numpy", nogil=True)
def run_blocks(sid, m, keys, S, T, H, ERRP, GROW, ACT, BPI, KG, RI, FRESH, t_stop, bps, rec_t,
               adaptive, reject_on_err, dt, dt_min, dt_max, k_err, ts_settle, aoff, M,
               status, stop_time, stop_agent, sat, stats, rec_s, rec_o, count, nacc, nrej, WS):
    """Advance every block of lanes until `t_stop` (``prange`` over blocks).

    Parameters
    ----------
    sid : int
        :data:`METHOD_IDS`.
    m : KernelModel or LinearModel
    keys : ndarray of uint64, shape (nb L, 2)
        The lanes' path keys (lane ``l`` of block ``b`` is path ``b L + l``).
    S : ndarray, shape (nb, ns, L)
        States, advanced in place (a stopped lane keeps its state at the stop).
    T, H, ERRP, GROW, ACT, BPI, KG, RI, FRESH : ndarray, shape (nb, L)
        The loop's per-lane state: time, proposed step, previous scaled error, growth
        allowed, active, next breakpoint, next grid index (fixed runs), next record,
        ``fresh`` (1: the state at ``T`` is new since the last evaluation).  Start with
        ``T = 0``, ``H = h0`` (or ``dt``), ``ERRP = GROW = KG = 1``, ``ACT = 1`` for real
        paths, ``BPI = RI = FRESH = 0`` (``FRESH = 1`` to count the first saturation).
    t_stop : float
        End of this call: a breakpoint (a record time or the horizon).
    bps : ndarray
        Every time a step must end on, sorted, ending ``horizon, inf``: the breakpoints of
        :func:`~fuzzybct._kernel.stepsize.breakpoints` and the record times.
    rec_t : ndarray
        Record times (``rec_s``/``rec_o`` get the accepted state when a lane's time equals
        one); empty for no recording.
    adaptive, reject_on_err : bool
    dt, dt_min, dt_max, k_err : float
    ts_settle : float
        ``T_s``.
    aoff : ndarray of int64, shape (N + 1,)
        Actuator offsets per agent (zeros for a problem without actuators).
    M : int
        Number of actuators.
    status, stop_time, stop_agent, sat : ndarray, shape (nb, L)
        Contract section 2; ``sat`` counts accepted states with a clipped ratio.
    stats : ndarray, shape (nb, 4, N, L)
        Running ``max|z|`` after ``T_s`` (start at -1), ``max|u|``, IAE on ``[0, T_s)``
        (left point times the accepted step), ``max|x|``.
    rec_s, rec_o : ndarray, shape (nb L, nrec, ns) and (nb L, nrec, 2N + 2M)
    count : ndarray of int64, shape (nb, 4)
        ``[block rhs evaluations, jacobians, newton iterations, linear solves]`` (a
        network evaluation counts ``N`` block evaluations).
    nacc, nrej : ndarray of int64, shape (nb, L)
        Accepted and rejected steps per lane.
    WS : ndarray, shape (nb, theta_workspace_rows(...), L)
        The scheme's workspace per block, kept between calls (the lanes' last block
        Jacobians are reused by their next Newton solve).
    """
    nblk = S.shape[0]
    L = S.shape[2]
    for b in nb.prange(nblk):
        _lane_block(sid, m, keys[b * L:(b + 1) * L], S[b], T[b], H[b], ERRP[b], GROW[b],
                    ACT[b], BPI[b], KG[b], RI[b], FRESH[b], t_stop, bps, rec_t, adaptive,
                    reject_on_err, dt, dt_min, dt_max, k_err, ts_settle, aoff, M, status[b],
                    stop_time[b], stop_agent[b], sat[b], stats[b], rec_s, rec_o, b * L,
                    count[b], nacc[b], nrej[b], WS[b])


class LaneRun:
    """The per-lane state of :func:`run_blocks` for `P` paths in blocks of `L` lanes.

    Parameters
    ----------
    m : KernelModel or LinearModel
    keys : ndarray of uint64, shape (P, 2)
    x0 : ndarray, shape (ns,) or (ns, P)
    horizon : float
    method : str
    adaptive : bool
    dt, h0, dt_min, dt_max : float
    lanes : int
    rec_t : ndarray, optional
        Record times (each is made a breakpoint).
    aoff, M : optional
        Actuator offsets and count (default: ``m.aoff``, ``m.M`` when `m` has them).
    reject_on_err : bool, optional
        Whether an adaptive step with ``err > 1`` is rejected; default: without noise or
        with the linear test SDE's additive noise (:func:`additive_noise`); a closed-loop
        run passes :func:`fuzzybct.simulation.rejects_on_error` (the module docstring
        says why not with multiplicative noise).
    """

    def __init__(self, m, keys, x0, horizon, method, *, adaptive, dt=None, h0=1e-6,
                 dt_min=1e-10, dt_max=None, lanes=16, rec_t=None, aoff=None, M=None,
                 reject_on_err=None):
        if method not in METHOD_IDS:
            raise ValueError(f"method = {method!r}: choose one of {list(METHOD_IDS)}")
        if not 0.0 < horizon <= T_TREE:
            raise ValueError(f"horizon = {horizon}: must lie in (0, {T_TREE}]")
        if not adaptive and not (dt and dt > 0):
            raise ValueError(f"dt = {dt}: a fixed-step run needs dt > 0")
        if adaptive and method == "euler-maruyama":
            raise ValueError("method = 'euler-maruyama': has no error estimate; run it with "
                             "fixed steps")
        self.m = m
        self.sid = METHOD_IDS[method]
        P = keys.shape[0]
        L = int(lanes)
        nb_ = -(-P // L)
        Pp = nb_ * L
        self.P, self.L, self.nb = P, L, nb_
        ns = int(m.boff[-1])
        N = int(m.N)
        self.aoff = (np.ascontiguousarray(m.aoff, dtype=np.int64) if aoff is None and
                     hasattr(m, "aoff") else np.zeros(N + 1, np.int64) if aoff is None
                     else np.ascontiguousarray(aoff, dtype=np.int64))
        self.M = int(getattr(m, "M", 0) if M is None else M)
        X = np.array(x0, dtype=float)
        if X.ndim == 1:
            X = np.repeat(X[:, None], P, axis=1)
        S = np.zeros((Pp, ns))
        S[:P] = X.T
        self.S = np.ascontiguousarray(S.reshape(nb_, L, ns).transpose(0, 2, 1))
        self.keys = np.zeros((Pp, 2), np.uint64)
        self.keys[:P] = keys
        self.rec_t = np.zeros(0) if rec_t is None else np.asarray(rec_t, dtype=float)
        bp = breakpoints(m, horizon)
        inner = set(float(v) for v in bp[:-2])
        inner |= {float(v) for v in self.rec_t if 0.0 < v < horizon}
        self.bps = np.array(sorted(inner) + [float(horizon), np.inf])
        self.horizon = float(horizon)
        self.adaptive = bool(adaptive)
        self.reject_on_err = bool(adaptive and (m.noise_scale == 0.0 or additive_noise(m))
                                  if reject_on_err is None else adaptive and reject_on_err)
        self.dt = float(dt or 0.0)
        self.dt_min = float(dt_min)
        self.dt_max = float(dt_max or horizon)
        self.k_err = 2.0 if m.noise_scale == 0.0 else 1.0
        self.ts = float(getattr(m, "ts_settle", 0.0))
        shape = (nb_, L)
        self.T = np.zeros(shape)
        self.H = np.full(shape, self.dt if not adaptive else float(h0))
        self.ERRP = np.ones(shape)
        self.GROW = np.ones(shape, np.uint8)
        self.ACT = np.zeros(shape, np.uint8)
        self.ACT.reshape(-1)[:P] = 1
        self.BPI = np.zeros(shape, np.int64)
        self.KG = np.ones(shape, np.int64)
        self.RI = np.zeros(shape, np.int64)
        self.FRESH = np.ones(shape, np.int64)
        self.status = np.zeros(shape, np.int64)
        self.stop_time = np.full(shape, np.nan)
        self.stop_agent = np.full(shape, -1, np.int64)
        self.sat = np.zeros(shape, np.int64)
        self.stats = np.zeros((nb_, 4, N, L))
        self.stats[:, 0] = -1.0
        nrec = self.rec_t.shape[0]
        self.rec_s = np.full((Pp if nrec else 0, nrec, ns), np.nan)
        self.rec_o = np.full((Pp if nrec else 0, nrec, 2 * N + 2 * self.M), np.nan)
        self.count = np.zeros((nb_, 4), np.int64)
        self.nacc = np.zeros(shape, np.int64)
        self.nrej = np.zeros(shape, np.int64)
        lmax = max(int(m.boff[i + 1] - m.boff[i]) for i in range(N))
        self.WS = np.zeros((nb_, theta_workspace_rows(ns, m.rmax, lmax, N), L))

    def advance(self, t_stop: float) -> None:
        """Run every lane to `t_stop` (a breakpoint: a record time or the horizon)."""
        run_blocks(self.sid, self.m, self.keys, self.S, self.T, self.H, self.ERRP, self.GROW,
                   self.ACT, self.BPI, self.KG, self.RI, self.FRESH, float(t_stop), self.bps,
                   self.rec_t, self.adaptive, self.reject_on_err, self.dt, self.dt_min,
                   self.dt_max, self.k_err, self.ts, self.aoff, self.M, self.status,
                   self.stop_time, self.stop_agent, self.sat, self.stats, self.rec_s,
                   self.rec_o, self.count, self.nacc, self.nrej, self.WS)

    def lanes_min_time(self) -> float:
        """The earliest time of a lane still running (the horizon when none is)."""
        t = self.T.reshape(-1)[:self.P]
        a = self.ACT.reshape(-1)[:self.P] == 1
        return float(t[a].min()) if a.any() else self.horizon

    def per_path(self, name):
        """A ``(nb, L)`` array as ``(P,)``."""
        return getattr(self, name).reshape(-1)[:self.P].copy()

    def state(self):
        """Final (or stop) states, ``(ns, P)``."""
        return self.S.transpose(1, 0, 2).reshape(self.S.shape[1], -1)[:, :self.P].copy()

    def stats_per_path(self):
        """``(P, 4, N)`` running statistics (``max|z|`` after ``T_s`` is -1 where none)."""
        nb_, k, N, L = self.stats.shape
        return self.stats.transpose(0, 3, 1, 2).reshape(nb_ * L, k, N)[:self.P].copy()


def simulate_lanes(m, keys, x0, horizon, method, *, adaptive, dt=None, h0=1e-6, dt_min=1e-10,
                   dt_max=None, lanes=16, reject_on_err=None):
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
    reject_on_err : bool, optional
        As in :class:`LaneRun`.

    Returns
    -------
    dict
        ``zmax (N, P)``, ``status (P,)``, ``stop_time (P,)``, ``x (ns, P)`` final state,
        ``count (4,)``, ``accepted``, ``rejected`` (P,), ``wall`` (s).
    """
    t0 = time.perf_counter()
    run = LaneRun(m, keys, x0, horizon, method, adaptive=adaptive, dt=dt, h0=h0, dt_min=dt_min,
                  dt_max=dt_max, lanes=lanes, reject_on_err=reject_on_err)
    run.advance(horizon)
    st = run.stats_per_path()
    return {"zmax": st[:, 0].T.copy(), "status": run.per_path("status"),
            "stop_time": run.per_path("stop_time"), "x": run.state(),
            "count": run.count.sum(axis=0), "accepted": run.per_path("nacc"),
            "rejected": run.per_path("nrej"), "wall": time.perf_counter() - t0}
