"""The fixed-step time loop over blocks of lanes (contract sections 1, 2, 4).

``run_chunk`` advances every block of ``L`` lanes by up to ``nsteps`` steps
(``run_chunk_threaded`` splits the blocks over Python threads); per step one
evaluation of the right-hand side at ``(t, s)`` (recorded by-products, running statistics,
status), one call of the scheme's ``step`` (:func:`scheme_step`, resolved at compile time
from the scheme's token, so that each scheme compiles a kernel of its own), the
divergence check, and a masked commit.  A lane that stops is masked (its
``active`` flag cleared), never branched on inside the lane loops; a block
whose lanes have all stopped leaves the loop.
"""

from __future__ import annotations

import numba
import numpy as np
from numba.extending import overload

from .brownian import DEPTH, increments, walker_init
from .rhs import rhs_eval, scratch, tmp_rows
from .rng import grid_normals
from .schemes.euler_maruyama import em_step
from .schemes.sk_rock import SK_ROCK_ID, skrock_step
from .status import DIVERGED, FUNNEL_EXIT, INFO_FUNNEL, INFO_STATUS_OFFSET, info_status

__all__ = ["run_chunk", "run_chunk_threaded", "scheme_step", "scheme_token", "init_filters",
           "empty_chunk_args", "rhs_once", "DIVERGENCE_LIMIT", "INIT_FILTERS"]

DIVERGENCE_LIMIT = 1e12

INIT_FILTERS = -1
"""The ``noise_mode`` of a :func:`run_chunk` call that applies R10 to the states instead
of advancing them (:func:`init_filters`)."""


SCHEME_DTYPES = {0: np.int8, SK_ROCK_ID: np.int16}
"""The dtype of each explicit scheme's token (:func:`scheme_token`)."""


def scheme_token(sid):
    """The kernel's handle of registered scheme `sid`: an empty array whose dtype names
    the scheme (:data:`SCHEME_DTYPES`; an id without a step gets int32).

    The time loop dispatches on its type (:func:`scheme_step`), so each scheme compiles
    a kernel of its own that holds only its step: explicit EM's kernel does not carry
    SK-ROCK's stages, which would add about 7 s to its first compile.  (A literal id,
    ``numba.literally``, does the same but costs about 1.3 s of typing in every new
    process before the cached kernel is found.)
    """
    return np.zeros(0, dtype=SCHEME_DTYPES.get(int(sid), np.int32))


def scheme_step(token, m, t, h, s, f, g, dW, active, ws, s_new, err, info, count, out, st,
                tmp, xb, fb, gb):
    """The step of the scheme named by `token` (:func:`scheme_token`), chosen when the
    kernel is compiled (a numba overload, inlined).

    A multi-stage explicit scheme also gets the loop's evaluation scratch (``out``, ``st``
    and the scratch of :func:`rhs_eval`), free once the evaluation at ``(t, s)`` has been
    recorded; the contract's schemes ignore it.  A token without a step makes every lane
    report a divergence.
    """
    raise NotImplementedError("compiled only (numba overload)")


@overload(scheme_step, inline="always")
def _scheme_step_ov(token, m, t, h, s, f, g, dW, active, ws, s_new, err, info, count, out,
                    st, tmp, xb, fb, gb):
    kind = str(getattr(token, "dtype", ""))
    if kind == "int8":
        def impl(token, m, t, h, s, f, g, dW, active, ws, s_new, err, info, count, out, st,
                 tmp, xb, fb, gb):
            em_step(m, t, h, s, f, g, dW, active, ws, s_new, err, info, count)
    elif kind == "int16":
        def impl(token, m, t, h, s, f, g, dW, active, ws, s_new, err, info, count, out, st,
                 tmp, xb, fb, gb):
            skrock_step(m, t, h, s, f, g, dW, active, ws, s_new, err, info, count, out, st,
                        tmp, xb, fb, gb)
    else:
        def impl(token, m, t, h, s, f, g, dW, active, ws, s_new, err, info, count, out, st,
                 tmp, xb, fb, gb):
            for l in range(info.shape[0]):
                info[l] = INFO_STATUS_OFFSET + DIVERGED
    return impl


@numba.njit(cache=True, error_model="numpy", _nrt=False)
def _advance(m, token, b, s, act, status, stop_time, stop_agent, sat, stats, count, k0, nsteps,
             n_total, dt, dW, rec_stride, rec_s, rec_o, f, g, out, s_new, err, info, st, t, h,
             dWb, ws, bad, tmp, xb, fb, gb, noise_mode, kb, tb, widx, wval, wdep, kt,
             substeps):
    """The steps of one block (no allocation: compiled without reference counting)."""
    ns = s.shape[0]
    L = s.shape[1]
    N = m.N
    M = m.M
    R = max(m.R, 1)
    p0 = b * L
    ts = m.ts_settle
    nrec_out = 2 * N + 2 * M
    gscale = np.sqrt(dt / substeps)  # noise_mode 2: the increment of a sum of substeps normals
    s_home = s  # the caller's states: `s` and `s_new` trade buffers on clean steps (below)
    for kk in range(nsteps):
        nact = 0
        for l in range(L):
            nact += act[l]
        if nact == 0:
            break
        k = k0 + kk
        for l in range(L):
            t[l] = k * dt
            h[l] = dt
            st[l] = 0
        rhs_eval(m, t, s, f, g, out, st, tmp, xb, fb, gb)
        count[0] += 1
        if kk % rec_stride == 0:
            r_i = kk // rec_stride
            for l in range(L):
                if act[l]:
                    p = p0 + l
                    for a in range(ns):
                        rec_s[p, r_i, a] = s[a, l]
                    for a in range(nrec_out):
                        rec_o[p, r_i, a] = out[a, l]
        # status from the evaluation at (t, s): the lane stops at t
        agent_row = out[2 * N + 2 * M + 1]
        sat_row = out[2 * N + 2 * M]
        for l in range(L):
            hit = act[l] == 1 and st[l] != 0
            status[l] = st[l] if hit else status[l]
            stop_time[l] = t[l] if hit else stop_time[l]
            stop_agent[l] = numba.int64(agent_row[l]) if hit else stop_agent[l]
            act[l] = 0 if hit else act[l]
            sat[l] += 1 if (act[l] == 1 and sat_row[l] != 0.0) else 0
        # running statistics (per agent): max|z| after T_s, max|u|, IAE on [0, T_s), max|x|
        after = k * dt >= ts  # every lane is at t = k dt
        for i in range(N):
            zr = out[i]
            s0 = stats[0, i]
            s1 = stats[1, i]
            s2 = stats[2, i]
            s3 = stats[3, i]
            if after:
                for l in range(L):
                    az = abs(zr[l])
                    s0[l] = az if (act[l] == 1 and az > s0[l]) else s0[l]
            else:
                for l in range(L):
                    s2[l] = s2[l] + abs(zr[l]) * dt if act[l] == 1 else s2[l]
            _running_max(out, 2 * N + m.aoff[i], 2 * N + m.aoff[i + 1], act, s1)
            _running_max(s, m.boff[i], m.boff[i] + m.order[i], act, s3)
        if k >= n_total:
            break  # the last point only records t = horizon
        # this step's increments (lanes = paths p0 .. p0 + L - 1)
        if noise_mode == 1:  # the paths' virtual Brownian trees, on the grid k dt
            for l in range(L):
                tb[l] = (k + 1) * dt
            increments(kb, t, tb, act, widx, wval, wdep, dWb[:R])
        elif noise_mode == 2:  # counter-based normals on the grid (rng.grid_normals)
            grid_normals(kt[0], kt[1], k, substeps, gscale, dWb)  # R rounded up to even rows
        else:  # external increments
            for l in range(L):
                p = p0 + l
                for r in range(R):
                    dWb[r, l] = dW[p, kk, r]
        scheme_step(token, m, t, h, s, f, g, dWb, act, ws, s_new, err, info, count, out, st,
                    tmp, xb, fb, gb)
        _diverged_rows(s_new, bad)
        nclean = 0
        for l in range(L):
            on = act[l] == 1
            inf = info[l]
            code = DIVERGED
            code = info_status(inf) if inf >= INFO_STATUS_OFFSET else code
            code = FUNNEL_EXIT if inf == INFO_FUNNEL else code
            stop = on and (bad[l] != 0.0 or inf != 0)
            status[l] = code if stop else status[l]
            stop_time[l] = t[l] + h[l] if (stop and inf == 0) else (
                t[l] if stop else stop_time[l])
            nclean += 1 if (on and inf == 0) else 0
        if nclean == L:
            # every lane takes its new state: trade the buffers instead of copying
            s, s_new = s_new, s
        else:
            # both values loaded before the select: `sr[l] = snr[l] if ... else sr[l]`
            # loads `snr[l]` on one branch only, which LLVM may not hoist (it cannot
            # prove the load safe), so it kept a branch per lane and row and the loop
            # scalar; a block with stopped or unused lanes (the last block of 1000
            # paths) took this path at every step.  (`st` is free once the scheme has
            # stepped.)
            for l in range(L):
                st[l] = 1 if (act[l] == 1) & (info[l] == 0) else 0
            for a in range(ns):
                sr = s[a]
                snr = s_new[a]
                for l in range(L):
                    new = snr[l]
                    old = sr[l]
                    sr[l] = new if st[l] != 0 else old
        for l in range(L):
            act[l] = 0 if (act[l] == 1 and (bad[l] != 0.0 or info[l] != 0)) else act[l]
    if s is not s_home:  # an odd number of trades: the states are in the other buffer
        for a in range(ns):
            sr = s_home[a]
            snr = s[a]
            for l in range(L):
                sr[l] = snr[l]


@numba.njit(cache=True, error_model="numpy", _nrt=False, inline="always")
def _running_max(rows, a0, a1, act, acc):
    """``acc[l] <- max(acc[l], |rows[a, l]|)`` over rows ``a0 .. a1 - 1`` for the active
    lanes, the rows taken in order (NaN never replaces a value), two rows a pass: the
    same selects in the same order as a pass a row, with half the loads and stores of
    ``acc``."""
    L = acc.shape[0]
    a = a0
    while a + 2 <= a1:
        r0 = rows[a]
        r1 = rows[a + 1]
        for l in range(L):
            c = acc[l]
            x0 = abs(r0[l])
            c = x0 if x0 > c else c
            x1 = abs(r1[l])
            c = x1 if x1 > c else c
            acc[l] = c if act[l] == 1 else acc[l]
        a += 2
    if a < a1:
        r0 = rows[a]
        for l in range(L):
            x0 = abs(r0[l])
            acc[l] = x0 if (act[l] == 1 and x0 > acc[l]) else acc[l]


@numba.njit(cache=True, error_model="numpy", _nrt=False, inline="always")
def _diverged_rows(s_new, bad):
    """``bad[l] = 1`` where a row of lane ``l`` is non-finite or beyond
    ``DIVERGENCE_LIMIT``, else 0: eight rows a pass over the lanes (a pass a row loaded
    and stored ``bad`` once a row, a measured few per cent of an explicit step)."""
    ns, L = s_new.shape
    for l in range(L):
        bad[l] = 0.0
    lim = DIVERGENCE_LIMIT
    a = 0
    while a + 8 <= ns:
        r0, r1, r2, r3 = s_new[a], s_new[a + 1], s_new[a + 2], s_new[a + 3]
        r4, r5, r6, r7 = s_new[a + 4], s_new[a + 5], s_new[a + 6], s_new[a + 7]
        for l in range(L):
            ok = ((abs(r0[l]) < lim) & (abs(r1[l]) < lim) & (abs(r2[l]) < lim)
                  & (abs(r3[l]) < lim) & (abs(r4[l]) < lim) & (abs(r5[l]) < lim)
                  & (abs(r6[l]) < lim) & (abs(r7[l]) < lim))
            bad[l] = bad[l] if ok else 1.0
        a += 8
    for a2 in range(a, ns):
        sr = s_new[a2]
        for l in range(L):
            bad[l] = bad[l] if abs(sr[l]) < lim else 1.0


@numba.njit(cache=True, error_model="numpy", nogil=True)
def run_chunk(m, token, S, active, status, stop_time, stop_agent, sat, stats, count, k0,
              nsteps, n_total, dt, dW, rec_stride, rec_s, rec_o, ws_rows, noise_mode, keys,
              substeps):
    """Advance every block of lanes by up to `nsteps` fixed steps from step `k0`, one block
    after the other, without the GIL (:func:`run_chunk_threaded` runs slices of the blocks
    in threads).

    Parameters
    ----------
    m : KernelModel
    token : ndarray
        :func:`scheme_token` of the registered scheme id.
    S : ndarray (nb, ns, L)
        States, lanes last; lane ``l`` of block ``b`` is path ``b L + l``.
    active : ndarray (nb, L) of int64
        1 while the lane advances.
    status, stop_time, stop_agent, sat : ndarray (nb, L)
        Contract section 2; ``sat`` counts steps with a clipped ratio.
    stats : ndarray (nb, 4, N, L)
        Running ``max|z|`` after ``T_s`` (-1: none yet), ``max|u|``, IAE on
        ``[0, T_s)``, ``max|x|``.
    count : ndarray (nb, 4) of int64
        ``[rhs evaluations, jacobians, newton iterations, linear solves]``.
    k0, nsteps, n_total : int
        First step, steps in this call, last step index (``horizon / dt``).
    dt : float
    dW : ndarray (nb L, nsteps, R)
        External Brownian increments of this chunk (``noise_mode`` 0).
    rec_stride : int
    rec_s, rec_o : ndarray (nb L, nrec, ns) and (nb L, nrec, 2N + 2M)
        Recorded states and by-products (left untouched for stopped lanes).
    ws_rows : int
        Rows of the scheme's ``(rows, L)`` workspace.
    noise_mode : int
        0: increments from `dW`; 1: drawn in the kernel from each path's virtual
        Brownian tree (:mod:`fuzzybct._kernel.brownian`, keys ``keys (nb L, 2)``
        uint64), ``W(t_{k+1}) - W(t_k)`` on the grid ``t_k = k dt``; 2: ``sqrt(dt)``
        times the counter-based normals of step ``k`` (:func:`fuzzybct._kernel.rng.grid_normals`,
        the same keys), each the normalised sum of `substeps` normals;
        ``INIT_FILTERS`` (-1): no steps, R10 on every block's states (:func:`init_filters`).
    substeps : int
        Normals per increment of ``noise_mode`` 2 (``brownian_substeps``).  Required, and
        passed as a plain int by every caller: an omitted argument (numba's ``omitted``
        type) or a literal would be another specialisation, a second compile of the whole
        kernel (about 10 s).
    """
    nb = S.shape[0]
    ns = S.shape[1]
    L = S.shape[2]
    N = m.N
    R = max(m.R, 1)
    nw = R if noise_mode == 1 else 1
    for b in range(nb):
        # The block's buffers are allocated here and `_advance` is called directly: every
        # compiled layer between the right-hand side and the function called from Python
        # re-optimises and re-emits all of the code it calls, so each layer less is a
        # shorter first compile (the threads are Python threads: see `run_chunk_threaded`).
        f = np.zeros((ns, L))
        g = np.zeros((ns, m.rmax, L))
        out = np.zeros((m.n_out, L))
        s_new = np.zeros((ns, L))
        err = np.zeros(L)
        info = np.zeros(L, np.int64)
        st = np.zeros(L, np.int64)
        t = np.zeros(L)
        h = np.zeros(L)
        dWb = np.zeros((R + (R & 1), L))  # even rows for `grid_normals`' pairs
        ws = np.zeros((max(ws_rows, 1), L))
        bad = np.zeros(L)
        tmp = np.zeros((tmp_rows(m), L))
        nmax = max(m.nmax, 1)
        xb = np.zeros(nmax)
        fb = np.zeros(nmax)
        gb = np.zeros((nmax, m.rmax))
        tb = np.zeros(L)
        widx = np.zeros((DEPTH + 1, nw, L), np.int64)
        wval = np.zeros((2, DEPTH + 1, nw, L))
        wdep = np.zeros((nw, L), np.int64)
        kb = keys[b * L:(b + 1) * L]
        kt = np.zeros((2, L), np.uint64)  # lane-contiguous key words (vectorise)
        for l in range(L):
            kt[0, l] = kb[l, 0]
            kt[1, l] = kb[l, 1]
        if noise_mode == INIT_FILTERS:
            _init_block(m, S[b], f, g, out, st, t, tmp, xb, fb, gb)
            continue
        if noise_mode == 1:
            walker_init(kb, widx, wval, wdep)
        _advance(m, token, b, S[b], active[b], status[b], stop_time[b], stop_agent[b], sat[b],
                 stats[b], count[b], k0, nsteps, n_total, dt, dW, rec_stride, rec_s, rec_o, f,
                 g, out, s_new, err, info, st, t, h, dWb, ws, bad, tmp, xb, fb, gb, noise_mode,
                 kb, tb, widx, wval, wdep, kt, substeps)


def run_chunk_threaded(threads, m, sid, S, active, status, stop_time, stop_agent, sat, stats,
                       count, k0, nsteps, n_total, dt, dW, rec_stride, rec_s, rec_o, ws_rows,
                       noise_mode, keys, substeps=1):
    """:func:`run_chunk` with the blocks split into `threads` contiguous slices, each run by
    one Python thread (``run_chunk`` releases the GIL).

    The blocks are independent, so the result does not depend on `threads` (bit for bit).
    Threads from Python instead of ``numba.prange``: a ``parallel=True`` function adds two
    compiled layers (the generated gufunc and its launcher), each of which re-optimises
    and re-emits the whole kernel, about 10 s of the first compile; the slices are plain
    views (the per-path arrays are sliced by path ``b L + l``), so no new
    specialisation is compiled.  Arguments as :func:`run_chunk`, and ``threads`` (int).
    """
    nb = S.shape[0]
    L = S.shape[2]
    substeps = int(substeps)
    token = scheme_token(sid)
    workers = max(1, min(int(threads), nb))
    if workers == 1:
        run_chunk(m, token, S, active, status, stop_time, stop_agent, sat, stats, count, k0,
                  nsteps, n_total, dt, dW, rec_stride, rec_s, rec_o, ws_rows, noise_mode, keys,
                  substeps)
        return
    from concurrent.futures import ThreadPoolExecutor

    edges = [nb * w // workers for w in range(workers + 1)]

    def part(w):
        a, b = edges[w], edges[w + 1]
        pa, pb = a * L, b * L
        dw = dW if noise_mode != 0 else dW[pa:pb]
        run_chunk(m, token, S[a:b], active[a:b], status[a:b], stop_time[a:b], stop_agent[a:b],
                  sat[a:b], stats[a:b], count[a:b], k0, nsteps, n_total, dt, dw, rec_stride,
                  rec_s[pa:pb], rec_o[pa:pb], ws_rows, noise_mode, keys[pa:pb], substeps)

    with ThreadPoolExecutor(workers) as ex:
        for fut in [ex.submit(part, w) for w in range(workers)]:
            fut.result()  # re-raises an error of a thread


@numba.njit(cache=True, error_model="numpy", _nrt=False, inline="always")
def _init_block(m, s, f, g, out, st, t, tmp, xb, fb, gb):
    """R10 on one block ``s (ns, L)`` in place (:func:`init_filters`; ``t`` is 0)."""
    L = s.shape[1]
    for j in range(m.nmax - 1):
        # drift = (alpha - alphastar)/tau  =>  alpha = alphastar + tau * drift, repeated
        # until the drift is exactly 0: one pass leaves alphastar a rounding error off
        # alpha, and at t = 0 (eta = 0) that error alone would decide sgn(eta_1) in eq.
        # (17) after the first step (DESIGN.md section 4); the second pass lands on alpha.
        for _ in range(5):
            rhs_eval(m, t, s, f, g, out, st, tmp, xb, fb, gb)
            moved = False
            for i in range(m.N):
                n = m.order[i]
                if j < n - 1:
                    o = m.boff[i] + n + j
                    tj = m.tau[m.soff[i] + j]
                    for l in range(L):
                        if f[o, l] != 0.0:
                            moved = True
                        s[o, l] = s[o, l] + tj * f[o, l]
            if not moved:
                break


def empty_chunk_args(m, S, ws_rows, noise_mode):
    """The arguments of a :func:`run_chunk` call that advances nothing: the states `S
    (nb, ns, L)` and zero-filled arrays of the types of a real call (the same numba
    specialisation, so no second compile)."""
    nb, ns, L = S.shape
    N, M = m.N, m.M
    return (S, np.zeros((nb, L), np.int64), np.zeros((nb, L), np.int64), np.zeros((nb, L)),
            np.zeros((nb, L), np.int64), np.zeros((nb, L), np.int64), np.zeros((nb, 4, N, L)),
            np.zeros((nb, 4), np.int64), 0, 0, 0, 1.0, np.zeros((nb * L, 1, max(m.R, 1))), 1,
            np.zeros((nb * L, 1, ns)), np.zeros((nb * L, 1, 2 * N + 2 * M)), int(ws_rows),
            int(noise_mode), np.zeros((nb * L, 2), np.uint64), 1)


def init_filters(m, s, standalone=False):
    """R10: ``alphastar_j(0) = alpha_j(0)``, step by step (``alpha_j`` needs
    ``alphastar'_{j-1}``, which is 0 once ``alphastar_{j-1}(0) = alpha_{j-1}(0)``).

    ``s`` is ``(ns, L)`` float64, updated in place.  By default it runs inside
    :func:`run_chunk` (``noise_mode = INIT_FILTERS``), which an explicit run compiles
    anyway: a compiled function of its own re-emits the whole right-hand side once more
    (about 2 s of the first compile).  ``standalone=True`` runs it in a small compiled
    function of its own instead (for the implicit and adaptive loop, which does not need
    :func:`run_chunk`); both give the same bits.
    """
    if standalone:
        _init_filters_nb(m, s)
        return
    S = np.ascontiguousarray(s, dtype=np.float64)[None].copy()
    run_chunk(m, scheme_token(0), *empty_chunk_args(m, S, 1, INIT_FILTERS))
    s[...] = S[0]


@numba.njit(cache=True, error_model="numpy")
def _init_filters_nb(m, s):
    """:func:`init_filters` as a compiled function of its own (``standalone=True``)."""
    ns = s.shape[0]
    L = s.shape[1]
    f = np.zeros((ns, L))
    g = np.zeros((ns, m.rmax, L))
    out = np.zeros((m.n_out, L))
    st = np.zeros(L, np.int64)
    t = np.zeros(L)
    tmp, xb, fb, gb = scratch(m, L)
    _init_block(m, s, f, g, out, st, t, tmp, xb, fb, gb)


@numba.njit(cache=True, error_model="numpy")
def rhs_once(m, t, s, f, g, out, status):
    """One evaluation of the network at lane times `t` (for tests and tools)."""
    tmp, xb, fb, gb = scratch(m, s.shape[1])
    rhs_eval(m, t, s, f, g, out, status, tmp, xb, fb, gb)
