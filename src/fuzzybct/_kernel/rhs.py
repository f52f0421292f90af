"""Right-hand side of the closed loop over a block of lanes (contract section 3).

Agents, steps and state rows are outer loops; every innermost loop runs over the
``L`` lanes of the block on contiguous memory, with no per-lane branch (the
conditional expressions below compile to selects) and only the vectorisable
functions of :mod:`fuzzybct._kernel.fastmath`, so that LLVM vectorises it.
Per-lane work that does not vectorise (the performance function, the leader and
the fault segment at each lane's own time; libm ``sin`` of two built-in models;
user dynamics; the log-domain fallback of the fuzzy norms) is done once per lane
and agent or once per lane, outside those loops.

Equations: consensus error eq. (11); error transformation eqs. (12), (15);
virtual controls eqs. (22), (26), (28); intermediate control eq. (31); the
fault-tolerant law eq. (33); compensators eqs. (17), (23); command filters R10;
adaptive laws eq. (34); actuators eq. (10); plant eq. (9).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from fuzzybct.controller import (HALFGRID_LOG_LIMIT, KAPPA, horner9, adaptive_laws, command_filter,
                                 compensator_last, compensator_middle, fault_tolerant_law,
                                 virtual_control_middle)
from fuzzybct.fuzzy import basis_norm_sq_from_sums
from fuzzybct.performance import ftpf_eval

from .fastmath import fcbrt, fexp, ftan, ftanh
from .models import dynamics_lanes, leader_user
from .status import FUNNEL_EXIT, NONFINITE_DYNAMICS, NONFINITE_LEADER

__all__ = ["rhs_network", "rhs_block", "rhs_eval", "rhs_block_eval", "scratch", "N_TMP",
           "time_functions", "block_scratch", "rhs_block_cached", "rhs_block_reuse", "tmp_rows"]

_OPTS = dict(cache=True, error_model="numpy")
# no allocation in the evaluation functions: compiled without reference counting (numba's
# NRT), so that taking a row view inside the agent loops costs no atomic operations
_NOREF = dict(cache=True, error_model="numpy", _nrt=False)
_HALF_PI = 0.5 * math.pi

# scratch rows per block (tmp array of shape (N_TMP + 9 + 4, L))
(_SIG, _DSIG, _YR, _YDR, _SUMAY, _S1N, _S1N2, _MU, _XI, _XIQ, _ES, _DSUM, _ADOT, _SX1,
 _UBAR, _TANH, _ZBN, _ABAR, _INP, _N1, _N2, _T1, _EXIT, _SAT, _SEG, _UNIF) = range(26)
# _UNIF[0] is 1 when every lane has the same time (one fault segment for the block);
# row 34 holds the fuzzy bases' G per lane (rows 27-33, 35-37 are spare).
# _CTL: [0] = q, the first own plant row (0-based) that may differ from the last
# evaluation of this block that kept its state-only values (q = 0: evaluate everything;
# q = n_i: no plant row differs), [1] = 1 to keep the plant's raw values (see
# `rhs_block_reuse`).  Rows from N_TMP on (`tmp_rows`) hold the values that depend only on
# the plant rows: N11, N12, xi^(1/3) of step 1, the funnel-exit and saturation flags of
# eq. (12), (N_j1, N_j2) of steps 2 .. n_max, the plant's raw f (n_max rows) and g
# (n_max * r_max rows).
_CTL = 26
_GR = 34  # the fuzzy bases' G per lane (`_norms`' scratch row)
N_TMP = 25 + 9 + 4
_C11, _C12, _CXI, _CEX, _CSAT = N_TMP, N_TMP + 1, N_TMP + 2, N_TMP + 3, N_TMP + 4


@numba.njit(**_OPTS)
def _leader(kind, lp, t):
    if kind == 0:
        arg = lp[1] * t + lp[2]
        return lp[0] * math.sin(arg) + lp[3], lp[0] * lp[1] * math.cos(arg)
    if kind == 1:
        return lp[0], 0.0
    return leader_user(t)


@numba.njit(**_OPTS)
def _segment(bp, t):
    seg = 0
    while bp[seg + 1] <= t:
        seg += 1
    return seg


@numba.njit(**_NOREF)
def time_functions(m, t, tmp, status):
    """sigma, sigmadot, y_r, ydot_r and the fault segment at each lane's time.

    Done once when every lane has the same time (fixed steps), else per lane.
    A non-finite leader sets status 4 and is replaced by 0.
    """
    L = t.shape[0]
    same = True
    for l in range(1, L):
        if t[l] != t[0]:
            same = False
    nl = 1 if same else L
    for l in range(nl):
        sg, ds = ftpf_eval(m.perf_kind, m.perf_params, t[l])
        yr, ydr = _leader(m.leader_kind, m.leader_params, t[l])
        tmp[_SIG, l] = sg
        tmp[_DSIG, l] = ds
        tmp[_YR, l] = yr
        tmp[_YDR, l] = ydr
        tmp[_SEG, l] = _segment(m.bp, t[l])
    tmp[_UNIF, 0] = 1.0 if same else 0.0
    if same:
        for row in (_SIG, _DSIG, _YR, _YDR, _SEG):
            v = tmp[row, 0]
            r = tmp[row]
            for l in range(L):
                r[l] = v
    yr = tmp[_YR]
    ydr = tmp[_YDR]
    for l in range(L):
        bad = not (abs(yr[l]) < np.inf and abs(ydr[l]) < np.inf)
        status[l] = NONFINITE_LEADER if (bad and status[l] == 0) else status[l]
        yr[l] = 0.0 if bad else yr[l]
        ydr[l] = 0.0 if bad else ydr[l]


@numba.njit(**_NOREF)
def _norms(inv2w2, halfgrid, ntab, hmax, hpoly, c1, c2, s1, d, want1, want2, o1, o2, gr):
    """``||Phi_1||^2`` and ``||Phi_2||^2`` of eq. (8) on one input per lane (R5).

    Half-grid centres: one ``exp`` per lane and ``Q(G^2) / P(G)^2`` with the two
    degree-8 polynomials of :func:`fuzzybct._kernel.layout.halfgrid_polys` (Horner,
    vectorised; the same value as :func:`fuzzybct.controller.halfgrid_norm_sq` to a few
    ulps); lanes outside its range (and every lane when the centres are not on the
    half grid) take the log-domain evaluation of
    :func:`fuzzybct.fuzzy.basis_norm_sq_from_sums`.

    Its arguments are the model's fields it reads (``m.inv2w2``, ``m.halfgrid``,
    ``m.k1tab.shape[0]``, ``m.hmax``, ``m.hpoly``, ``m.c1``, ``m.c2``) and a scratch row
    `gr`, not the model: numba passes a namedtuple of arrays as every word of every
    array (about 300 words), pushed on the stack at each of the eight calls a step of
    ``vehicles`` makes (docs/kernel.md, "The fixed cost of a block-step").
    """
    L = s1.shape[0]
    use_grid = halfgrid == 1 and d < ntab
    nbad = 0
    if use_grid:
        for l in range(L):
            a = inv2w2 * s1[l]
            ok = abs(a) * hmax < HALFGRID_LOG_LIMIT
            nbad += 0 if ok else 1
            gr[l] = fexp(a if ok else 0.0)
        for which in range(2):
            if (which == 0 and not want1) or (which == 1 and not want2):
                continue
            out = o1 if which == 0 else o2
            pc = hpoly[which, d, 0]
            qc = hpoly[which, d, 1]
            for l in range(L):
                g = gr[l]
                out[l] = horner9(qc, g * g) / horner9(pc, g) ** 2
    if not use_grid or nbad > 0:
        for l in range(L):
            a = inv2w2 * s1[l]
            if use_grid and abs(a) * hmax < HALFGRID_LOG_LIMIT:
                continue
            if want1:
                o1[l] = basis_norm_sq_from_sums(s1[l], 0.0, d, c1, inv2w2)
            if want2:
                o2[l] = basis_norm_sq_from_sums(s1[l], 0.0, d, c2, inv2w2)


@numba.njit(**_NOREF)
def norms_of(m, s1, d, want1, want2, o1, o2, tmp):
    """:func:`_norms` with the fields read from model `m` and the scratch row of `tmp`
    that :func:`rhs_block_eval` gives it (for tests and checks; the kernel calls
    :func:`_norms` itself)."""
    _norms(m.inv2w2, m.halfgrid, m.k1tab.shape[0], m.hmax, m.hpoly, m.c1, m.c2, s1, d,
           want1, want2, o1, o2, tmp[_GR])


@numba.njit(cache=True, error_model="numpy", _nrt=False, inline="always")
def _copy_row(a, b):
    for l in range(a.shape[0]):
        b[l] = a[l]


@numba.njit(**_OPTS)
def tmp_rows(m):
    """Rows of the scratch ``tmp`` of :func:`rhs_block_eval` for model `m`: ``N_TMP`` and
    the state-only values (see ``_CTL``)."""
    nmax = max(m.nmax, 1)
    return N_TMP + 5 + 2 * (nmax - 1) + nmax * (1 + m.rmax)


@numba.njit(**_NOREF)
def rhs_block_eval(m, i0, i1, net, t, s, f, g, out, status, tmp, xb, fb, gb):
    """The blocks of agents ``i0 .. i1 - 1`` (:func:`_block_eval`, in turn).

    With `net` (the network evaluation, :func:`rhs_eval`) each agent's funnel flags
    ``tmp[_EXIT]`` are cleared before its block and turned into ``status`` 1 and the
    agent row of ``out`` after it; without it they are left to the caller
    (:func:`rhs_block_cached`, one block).  One call for all agents rather than one a
    block: numba passes the model as every word of every array it holds (about 300),
    pushed on the stack at each call, and with a call a block those pushes were a
    measured part of every block-step's fixed cost.
    """
    L = s.shape[1]
    N = m.N
    M = m.M
    ex_r = tmp[_EXIT]
    agent_row = out[2 * N + 2 * M + 1]
    for i in range(i0, i1):
        if net:
            for l in range(L):
                ex_r[l] = 0.0
        _block_eval(m, i, t, s, f, g, out, status, tmp, xb, fb, gb)
        if net:
            for l in range(L):
                hit = ex_r[l] != 0.0 and status[l] == 0
                status[l] = FUNNEL_EXIT if hit else status[l]
                agent_row[l] = i if hit else agent_row[l]


@numba.njit(cache=True, error_model="numpy", _nrt=False, inline="always")
def _block_eval(m, i, t, s, f, g, out, status, tmp, xb, fb, gb):
    """Agent `i`'s block of the drift ``f`` and diffusion ``g`` at ``(t, s)``, per lane.

    Contract section 3, with the scratch made explicit: ``tmp`` (``tmp_rows(m)``, L)
    holds the time functions of :func:`time_functions` (already evaluated at `t`) and
    the values that depend only on the plant rows, kept for :func:`rhs_block_reuse`
    (row ``_CTL``; 0 in it: everything is evaluated);
    ``xb``, ``fb``, ``gb`` are the scalar buffers of user dynamics.  `f` and `g`
    are the whole network's arrays (rows ``boff[i]:boff[i+1]`` are written).
    """
    L = s.shape[1]
    N = m.N
    o = m.boff[i]
    n = m.order[i]
    q = m.q[i]
    b = m.b[i]
    so = m.soff[i]
    sigma = tmp[_SIG]
    dsigma = tmp[_DSIG]
    yr = tmp[_YR]
    ydr = tmp[_YDR]
    sum_ay = tmp[_SUMAY]
    s1n = tmp[_S1N]
    s1n2 = tmp[_S1N2]
    # plant rows 0 .. q0 - 1 are those of the last evaluation that kept its values: what
    # depends only on them (and on the neighbours' rows, never perturbed) is read back
    q0 = numba.int64(tmp[_CTL, 0])
    keep = tmp[_CTL, 1] != 0.0
    nmax = max(m.nmax, 1)
    cj = N_TMP + 5                  # step j's (N_j1, N_j2): rows cj + 2 (j - 1), +1
    cf = cj + 2 * (nmax - 1)        # the plant's raw f (n_max rows), then g
    cg = cf + nmax
    deg = m.indptr[i + 1] - m.indptr[i]
    # `_norms` takes run-time flags and dimension, never literals: numba compiles one
    # specialisation of a callee per literal argument, and four copies of `_norms` in the
    # kernel were about 3 s of its first compile (the same code, the same bits).
    yes = deg >= 0
    no = not yes
    ivw = m.inv2w2     # what `_norms` reads of the model (see there)
    hg = m.halfgrid
    ntab = m.k1tab.shape[0]
    hmx = m.hmax
    hpo = m.hpoly
    cc1 = m.c1
    cc2 = m.c2
    gr = tmp[_GR]
    x1 = s[o]
    mu_r = tmp[_MU]
    xi_r = tmp[_XI]
    xiq_r = tmp[_XIQ]
    es_r = tmp[_ES]
    ex_r = tmp[_EXIT]
    sat_r = tmp[_SAT]
    c11 = tmp[_C11]
    c12 = tmp[_C12]
    cxi = tmp[_CXI]
    t1 = tmp[_T1]
    n1 = tmp[_N1]
    n2 = tmp[_N2]
    if q0 == 0:
        # ---- eq. (11): consensus error from own and neighbours' outputs
        for l in range(L):
            sum_ay[l] = 0.0
            s1n[l] = 0.0
            s1n2[l] = 0.0
        for e in range(m.indptr[i], m.indptr[i + 1]):
            om = m.boff[m.indices[e]]
            we = m.weights[e]
            ym = s[om]
            ym2 = s[om + 1]
            for l in range(L):
                sum_ay[l] += we * ym[l]
                s1n[l] += ym[l]
                s1n2[l] += ym2[l]
        zout = out[i]
        esout = out[N + i]
        mu_clip = m.mu_clip
        # the funnel flags as 0/1 factors: with `bad and not clip` (a short-circuit `and`)
        # and stores of a row's own old value, LLVM kept branches in this loop and left it
        # scalar, the hottest loop of the kernel (a fifth of an explicit step)
        fexit = 0.0 if mu_clip < 1.0 else 1.0
        fsat = 1.0 - fexit
        for l in range(L):
            z = q * x1[l] - sum_ay[l] - b * yr[l]
            mu = z / sigma[l]
            bad = not (abs(mu) < 1.0)
            mc = mu_clip if mu > 0 else -mu_clip
            mu = mc if bad else mu
            # ---- eqs. (12), (15): e* = tan(pi mu / 2), xi sigma = pi (1 + e*^2) / 2
            e = ftan(_HALF_PI * mu)
            xi = 0.5 * math.pi * (1.0 + e * e) / sigma[l]
            mu_r[l] = mu
            xi_r[l] = xi
            xiq_r[l] = xi * q
            es_r[l] = e
            zout[l] = z
            badf = 1.0 if bad else 0.0
            bx = badf * fexit
            esout[l] = np.nan if bx != 0.0 else e
            ex_r[l] = max(ex_r[l], bx)
            sat_r[l] = max(sat_r[l], badf * fsat)
        # ---- fuzzy norms for step 1 (R5): X_i12 = [x_i1, x_m1], X_i11 = [.., x_m2]
        for l in range(L):
            t1[l] = x1[l] + s1n[l]
        if deg == 0:  # no neighbours: X_i11 = X_i12 = [x_i1], one G for both bases
            _norms(ivw, hg, ntab, hmx, hpo, cc1, cc2, t1, 1 + deg, yes, yes, n1, n2, gr)
        else:
            # n12 in n2, then n11 in n1
            _norms(ivw, hg, ntab, hmx, hpo, cc1, cc2, t1, 1 + deg, no, yes, n1, n2, gr)
            for l in range(L):
                t1[l] = t1[l] + s1n2[l]
            _norms(ivw, hg, ntab, hmx, hpo, cc1, cc2, t1, 1 + 2 * deg, yes, no, n1,
                   n2, gr)
        for l in range(L):
            nn = n1[l]
            c11[l] = fcbrt(nn * nn)
            c12[l] = n2[l]
            cxi[l] = fcbrt(xi_r[l])
        if keep:
            _copy_row(ex_r, tmp[_CEX])
            _copy_row(sat_r, tmp[_CSAT])
    else:               # z depends on the plant rows only: its flags as kept
        cex = tmp[_CEX]
        csat = tmp[_CSAT]
        for l in range(L):
            ex_r[l] = 1.0 if cex[l] != 0.0 else ex_r[l]
            sat_r[l] = 1.0 if csat[l] != 0.0 else sat_r[l]
    # ---- step 1: eq. (22), eq. (17), R10
    eta1r = s[o + 2 * n - 1]
    eta2r = s[o + 2 * n]
    thr = s[o + 3 * n - 1]
    astr = s[o + n]
    k1 = m.k[so]
    lam1 = m.lam[so]
    tau1 = m.tau[so]
    w1 = m.w[so, 0]
    w2 = m.w[so, 1]
    w3 = m.w[so, 2]
    w4 = m.w[so, 3]
    dsum = tmp[_DSUM]
    adot = tmp[_ADOT]
    sx1 = tmp[_SX1]
    f_astar = f[o + n]
    f_eta1 = f[o + 2 * n - 1]
    for l in range(L):
        e = es_r[l]
        xi = xi_r[l]
        xi_q = xiq_r[l]
        n11 = c11[l]
        n12 = c12[l]
        th = thr[l]
        eta1 = eta1r[l]
        zbar1 = e - eta1
        xi13 = cxi[l]
        xi3 = xi * xi * xi
        inner = (b * ydr[l] + mu_r[l] * dsigma[l]
                 - w1 * zbar1 * xi13 * th * n11
                 - w3 * zbar1 * xi3 * th * n12
                 - 0.75 * zbar1 * xi13
                 - w2 * zbar1 * xi13
                 - w4 * zbar1 * xi3)
        alpha1 = -(k1 + 1.0) / (xi * q) * e + inner / q
        z4 = zbar1 * zbar1 * zbar1 * zbar1
        dsum[l] = w1 * z4 * xi * xi13 * n11 + w3 * z4 * xi3 * xi * n12
        astar = astr[l]
        ad = command_filter(alpha1, astar, tau1)
        adot[l] = ad
        f_astar[l] = ad
        sg = 1.0 if eta1 > 0.0 else (-1.0 if eta1 < 0.0 else 0.0)
        f_eta1[l] = (-(k1 + 1.0) * eta1 + xi_q * (astar - alpha1) + xi_q * eta2r[l]
                     - lam1 * xi_q * sg)
        sx1[l] = x1[l]
    # ---- steps 2 .. n: eqs. (26), (28), (31), (23), R9, R10
    ubar_r = tmp[_UBAR]
    tanh_r = tmp[_TANH]
    zbn_r = tmp[_ZBN]
    eps_tanh = m.adapt[i, 6]
    for j in range(1, n):
        xj = s[o + j]
        for l in range(L):
            sx1[l] += xj[l]
        cn1 = tmp[cj + 2 * (j - 1)]
        cn2 = tmp[cj + 2 * (j - 1) + 1]
        if j >= q0:     # step j's bases read the plant rows 0 .. j
            _norms(ivw, hg, ntab, hmx, hpo, cc1, cc2, sx1, j + 1, yes, yes, n1, n2,
                   gr)
            for l in range(L):
                nn = n1[l]
                cn1[l] = fcbrt(nn * nn)
                cn2[l] = n2[l]
        sj = so + j
        kj = m.k[sj]
        lamj = m.lam[sj]
        w1 = m.w[sj, 0]
        w2 = m.w[sj, 1]
        w3 = m.w[sj, 2]
        w4 = m.w[sj, 3]
        astar_prev = s[o + n + j - 1]
        etar = s[o + 2 * n - 1 + j]
        etapr = s[o + 2 * n - 2 + j]
        f_eta = f[o + 2 * n - 1 + j]
        first = j == 1
        if j < n - 1:
            tauj = m.tau[sj]
            astar_r = s[o + n + j]
            etanr = s[o + 2 * n + j]
            f_as = f[o + n + j]
            for l in range(L):
                nj1 = cn1[l]
                zeta = xj[l] - astar_prev[l]
                etaj = etar[l]
                zbar = zeta - etaj
                c = xiq_r[l] if first else 1.0
                alpha, dj = virtual_control_middle(zeta, zbar, adot[l], etapr[l], c, kj, w1,
                                                   w2, w3, w4, thr[l], nj1, cn2[l])
                astar_j = astar_r[l]
                f_eta[l] = compensator_middle(etaj, etapr[l], etanr[l], astar_j, alpha, c, kj,
                                              lamj)
                ad = command_filter(alpha, astar_j, tauj)
                adot[l] = ad
                f_as[l] = ad
                dsum[l] += dj
        else:
            vthr = s[o + 3 * n]
            r6 = m.adapt[i, 8] != 0.0
            kap_xq = m.adapt[i, 9] != 0.0
            for l in range(L):
                nj1 = cn1[l]
                zeta = xj[l] - astar_prev[l]
                etaj = etar[l]
                zbar = zeta - etaj
                c = xiq_r[l] if first else 1.0
                # n = 2: eq. (31)'s + eta_1 unless the r6 reading, kappa_2 of eq. (26)
                # unless the printed one (R6 revised)
                c_eta = c if (r6 or not first) else 1.0
                c_kap = c if (kap_xq or not first) else 1.0
                # eq. (31) (intermediate_control with the vectorisable tanh)
                kappa = KAPPA * c_kap * c_kap * c_kap * c_kap
                zb3 = zbar * zbar * zbar
                th = ftanh(zb3 / eps_tanh)
                nj2 = cn2[l]
                ubar = ((kj + 1.0) * zeta + w1 * zbar * thr[l] * nj1 + w2 * zbar
                        + w3 * zbar * thr[l] * nj2 + w4 * zbar
                        + kappa * zbar - adot[l] + c_eta * etapr[l] + vthr[l] * th)
                z4 = zb3 * zbar
                dsum[l] += w1 * z4 * nj1 + w3 * z4 * nj2
                ubar_r[l] = ubar
                tanh_r[l] = th
                zbn_r[l] = zbar
                f_eta[l] = compensator_last(etaj, etapr[l], c_eta, kj, lamj)
    # ---- eq. (33): fault-tolerant law; eq. (10): actuator outputs
    phr = s[o + 3 * n + 1]
    abar = tmp[_ABAR]
    inp = tmp[_INP]
    seg = tmp[_SEG]
    eps_u = m.adapt[i, 7]
    for l in range(L):
        abar[l] = fault_tolerant_law(zbn_r[l], phr[l], ubar_r[l], eps_u)
        inp[l] = 0.0
    M = m.M
    uniform = tmp[_UNIF, 0] != 0.0
    for a in range(m.aoff[i], m.aoff[i + 1]):
        sg = m.sgn_l[a]
        lg = m.l_gain[a]
        uo = out[2 * N + a]
        wo = out[2 * N + M + a]
        rho = m.rho
        nu = m.nu
        if uniform:  # one segment for the block: no per-lane gather of rho, nu
            s0 = numba.int64(seg[0])
            ra = rho[s0, a]
            na = nu[s0, a]
            for l in range(L):
                uh = sg * abar[l]
                wh = ra * uh + na
                uo[l] = uh
                wo[l] = wh
                inp[l] += lg * wh
            continue
        for l in range(L):
            sgi = numba.int64(seg[l])
            uh = sg * abar[l]
            wh = rho[sgi, a] * uh + nu[sgi, a]
            uo[l] = uh
            wo[l] = wh
            inp[l] += lg * wh
    # ---- eq. (34): adaptive laws
    ad = m.adapt
    delta, dbar, gam, gbar, psi, pbar = ad[i, 0], ad[i, 1], ad[i, 2], ad[i, 3], ad[i, 4], ad[i, 5]
    vthr = s[o + 3 * n]
    f0 = f[o + 3 * n - 1]
    f1 = f[o + 3 * n]
    f2 = f[o + 3 * n + 1]
    for l in range(L):
        d0, d1, d2 = adaptive_laws(dsum[l], zbn_r[l], ubar_r[l], tanh_r[l], thr[l], vthr[l],
                                   phr[l], delta, dbar, gam, gbar, psi, pbar)
        f0[l] = d0
        f1[l] = d1
        f2[l] = d2
    # ---- eq. (9): the plant
    fp = f[o:o + n]
    gp = g[o:o + n]
    r = m.noff[i + 1] - m.noff[i]
    rmax = m.rmax
    if q0 < n:
        dynamics_lanes(m.model[i], s[o:o + n], m.pflat[m.poff[i]:m.poff[i + 1]], fp, gp,
                       xb[:n], fb[:n], gb[:n, :r])
        if keep:
            for j in range(n):
                _copy_row(fp[j], tmp[cf + j])
                for rr in range(r):
                    _copy_row(gp[j, rr], tmp[cg + j * rmax + rr])
    else:               # no plant row changed: the model's raw f, g as kept
        for j in range(n):
            _copy_row(tmp[cf + j], fp[j])
            for rr in range(r):
                _copy_row(tmp[cg + j * rmax + rr], gp[j, rr])
    bad_r = tmp[_T1]
    for l in range(L):
        bad_r[l] = 0.0
    for j in range(n):
        fj = fp[j]
        for l in range(L):
            v = fj[l]
            ok = abs(v) < np.inf
            bad_r[l] = bad_r[l] if ok else 1.0
            fj[l] = v if ok else 0.0
        for rr in range(r):
            gj = gp[j, rr]
            for l in range(L):
                v = gj[l]
                ok = abs(v) < np.inf
                bad_r[l] = bad_r[l] if ok else 1.0
                gj[l] = v if ok else 0.0
    for j in range(n - 1):
        fj = fp[j]
        xn = s[o + j + 1]
        for l in range(L):
            fj[l] = xn[l] + fj[l]
    fl = fp[n - 1]
    for l in range(L):
        fl[l] = inp[l] + fl[l]
    agent_row = out[2 * N + 2 * M + 1]
    for l in range(L):
        hit = bad_r[l] != 0.0 and status[l] == 0
        status[l] = NONFINITE_DYNAMICS if hit else status[l]
        agent_row[l] = i if hit else agent_row[l]


@numba.njit(**_NOREF)
def rhs_linear(m, s, f, g):
    """The linear test SDE (problem 1): ``f = A s + a``, ``g[:, c] = B_c s + b_c``."""
    d = s.shape[0]
    L = s.shape[1]
    R = m.lin_B.shape[0]
    for r in range(d):
        fr = f[r]
        for l in range(L):
            fr[l] = m.lin_a[r]
        for c in range(d):
            ac = m.lin_A[r, c]
            sc = s[c]
            for l in range(L):
                fr[l] += ac * sc[l]
        for col in range(R):
            gr = g[r, col]
            for l in range(L):
                gr[l] = m.lin_b[r, col]
            for c in range(d):
                bc = m.lin_B[col, r, c]
                sc = s[c]
                for l in range(L):
                    gr[l] += bc * sc[l]


# Inlined into its callers at numba's IR level: a compiled layer of its own re-emits all of
# `rhs_block_eval` once more (about 2 s of the first compile), for a loop over the agents.
@numba.njit(cache=True, error_model="numpy", _nrt=False, inline="always")
def rhs_eval(m, t, s, f, g, out, status, tmp, xb, fb, gb):
    """Drift ``f (ns, L)`` and diffusion ``g (ns, rmax, L)`` of the network at ``(t, s)``.

    Contract section 3.  Sets ``status`` (only lanes still at 0): 1 where some
    ``|z_i1| >= sigma`` with the "stop" policy (``out`` row ``2N+2M+1`` = agent),
    4 for a non-finite leader, 5 for a non-finite ``f`` / ``g`` of the dynamics;
    ``out`` row ``2N+2M`` is 1 where a ratio was clipped ("saturate").  Masked and
    failed lanes keep finite garbage.
    """
    L = s.shape[1]
    if m.problem == 1:
        rhs_linear(m, s, f, g)
        return
    N = m.N
    M = m.M
    time_functions(m, t, tmp, status)
    ex_r = tmp[_EXIT]
    sat_r = tmp[_SAT]
    agent_row = out[2 * N + 2 * M + 1]
    for l in range(L):
        sat_r[l] = 0.0
        agent_row[l] = -1.0
    rhs_block_eval(m, 0, N, True, t, s, f, g, out, status, tmp, xb, fb, gb)
    sr = out[2 * N + 2 * M]
    for l in range(L):
        sr[l] = sat_r[l]


@numba.njit(**_OPTS)
def scratch(m, L):
    """Allocate the scratch of :func:`rhs_eval`: ``(tmp, xb, fb, gb)``."""
    nmax = max(m.nmax, 1)
    return (np.zeros((tmp_rows(m), L)), np.zeros(nmax), np.zeros(nmax),
            np.zeros((nmax, m.rmax)))


@numba.njit(**_OPTS)
def rhs_network(m, t, s, f, g, out, status):
    """Contract section 3 form of :func:`rhs_eval` (allocates its scratch per call)."""
    tmp, xb, fb, gb = scratch(m, s.shape[1])
    rhs_eval(m, t, s, f, g, out, status, tmp, xb, fb, gb)


@numba.njit(**_OPTS)
def rhs_block(m, i, t, s, fb_out, gb_out, out, status):
    """Agent `i`'s block only (contract section 3): ``fb_out (3 n_i + 2, L)``,
    ``gb_out (3 n_i + 2, rmax, L)``; the neighbours' rows of `s` are read as they are.
    Allocates its scratch per call (:func:`rhs_block_cached` on a fresh
    :func:`block_scratch`)."""
    rhs_block_cached(m, i, t, s, fb_out, gb_out, out, status, block_scratch(m, s.shape[1]))


@numba.njit(**_OPTS)
def block_scratch(m, L):
    """The scratch of :func:`rhs_block_cached` for blocks of `L` lanes, allocated once.

    Returns
    -------
    tuple
        ``(tmp, xb, fb, gb, f, g, t_cached, leader_bad)``: :func:`scratch`'s arrays, the
        network-sized drift and diffusion that :func:`rhs_block_eval` writes its rows of,
        the lane times whose time functions ``tmp`` holds (NaN: none yet) and their
        non-finite-leader codes.
    """
    tmp, xb, fb, gb = scratch(m, L)
    return (tmp, xb, fb, gb, np.zeros((m.ns, L)), np.zeros((m.ns, m.rmax, L)),
            np.full(L, np.nan), np.zeros(L, np.int64))


@numba.njit(**_NOREF)
def rhs_block_cached(m, i, t, s, fb_out, gb_out, out, status, scr):
    """:func:`rhs_block` on a scratch kept by the caller (:func:`block_scratch`).

    The same values as :func:`rhs_block`, bit for bit, without its allocations, and with
    the time functions (FTPF, leader, fault segment: per lane, libm ``sin``/``cos`` and
    ``log``) evaluated only when a lane's time differs from the last call's.  An implicit
    step evaluates its blocks many times at one time (Newton iterations, difference
    Jacobians, sweeps): measured on ``vehicles``, one block of 8 lanes, 2.6 us a call for
    :func:`rhs_block` against 1.0 us here (64 lanes at distinct times: 7.1 against 2.5 us).
    Rows of ``f`` and ``g`` outside the block's plant and filter rows are never written,
    so they stay 0 as in :func:`rhs_block`'s fresh arrays.  The values that depend only on
    the block's plant rows are kept in the scratch for :func:`rhs_block_reuse`.
    """
    # q = 0 as a run-time int (i - i): a literal 0 would compile a specialisation of its own
    _block_cached(m, i, t, s, fb_out, gb_out, out, status, scr, i - i)


@numba.njit(**_NOREF)
def rhs_block_reuse(m, i, t, s, fb_out, gb_out, out, status, scr, q):
    """:func:`rhs_block_cached` at a state that differs from the last call's in row `q`.

    The last call on `scr` must have been for the same block `i`, at the same lane
    times, by :func:`rhs_block_cached` or by this function with a `q` as large or larger (so
    difference Jacobians take their columns from the last row to the first), and every
    row of the block but `q` must be bit for bit as it was.  What depends only on the
    plant rows ``0 .. q - 1`` (``q >= n_i``: all of them) is read back instead of
    evaluated: for the rows after the plant the error transformation, every fuzzy basis
    norm (``exp`` and two polynomials each), three cube roots and the model's
    dynamics; the result is the same, bit for bit (the same operations on the same
    inputs), and so are the statuses (a funnel exit seen by the kept evaluation is
    reported again: ``z`` depends on the plant rows only).
    """
    _block_cached(m, i, t, s, fb_out, gb_out, out, status, scr, min(q, m.order[i]))


@numba.njit(cache=True, error_model="numpy", _nrt=False, inline="always")
def _block_cached(m, i, t, s, fb_out, gb_out, out, status, scr, q0):
    tmp, xb, fb, gb, f, g, tc, lbad = scr
    L = s.shape[1]
    same = True
    for l in range(L):
        same = same and t[l] == tc[l]
    if not same:
        for l in range(L):
            lbad[l] = 0
        time_functions(m, t, tmp, lbad)
        for l in range(L):
            tc[l] = t[l]
    for l in range(L):
        status[l] = lbad[l] if (status[l] == 0 and lbad[l] != 0) else status[l]
        tmp[_EXIT, l] = 0.0
        tmp[_SAT, l] = 0.0
    tmp[_CTL, 0] = q0
    tmp[_CTL, 1] = 1.0
    rhs_block_eval(m, i, i + 1, False, t, s, f, g, out, status, tmp, xb, fb, gb)
    tmp[_CTL, 0] = 0.0
    tmp[_CTL, 1] = 0.0
    for l in range(L):
        hit = tmp[_EXIT, l] != 0.0 and status[l] == 0
        status[l] = FUNNEL_EXIT if hit else status[l]
    o = m.boff[i]
    for r in range(m.boff[i + 1] - o):
        fr = f[o + r]
        fo = fb_out[r]
        for l in range(L):
            fo[l] = fr[l]
        for c in range(m.rmax):
            gr = g[o + r, c]
            go = gb_out[r, c]
            for l in range(L):
                go[l] = gr[l]
