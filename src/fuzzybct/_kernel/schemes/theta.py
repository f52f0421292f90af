"""Drift-implicit theta steps solved to convergence (backward Euler, trapezoidal), Ito.

The step
--------
For each lane, with ``X_0 = s`` at ``t``, ``f_0, g_0`` the drift and diffusion there,
``t_1 = t + h`` and ``dW`` the Brownian increments of the step::

    X_1 = X_0 + h [(1 - theta) f_0 + theta f(t_1^-, X_1)] + noise_scale g_0 dW          (*)

(noise on each agent's plant rows, from its own columns): ``theta = 1`` is backward
Euler (drift-implicit Euler-Maruyama), ``theta = 1/2`` the drift-implicit trapezoidal
rule.  The drift is implicit, the diffusion explicit at the
left point (Ito).  The implicit stage is evaluated at ``t_1^- = t_1 (1 - 2^-52)`` (at
least one float below ``t_1``), the left limit, so a step that ends on a breakpoint (fault onset, ``T_s``,
a leader breakpoint) is integrated with the parameters that hold inside it.

Solving (*) to convergence
--------------------------
(*) is solved per follower block (the rows ``boff[i]:boff[i+1]``) by Newton's method
on the exact residual ``F_i(X_i) = X_i - c_i - theta h f_i(t_1^-, X)`` with the
neighbours' rows of ``X`` at their latest values, and the coupling between blocks by
block Gauss-Seidel sweeps:

- Newton, block ``i``: ``(I - theta h J_i) delta = -F_i``, ``X_i += delta``, until the
  scaled correction ``dn = max_r |delta_r| / (atol_n + rtol_n |X_r|)`` (a
  ``NEWTON_KAPPA = 0.01`` share of the step's error tolerance, :func:`newton_tolerances`) is at
  most 1 and so is the error left after it, estimated from the contraction
  ``rho = dn_k / dn_{k-1}`` as ``rho / (1 - rho) dn_k`` (Hairer and Wanner's test, as in
  scipy's Radau), or until a correction is at most ``NEWTON_SMALL`` (a hundredth) of the
  tolerance, at most ``NEWTON_MAXIT_FIRST`` iterations (``NEWTON_MAXIT`` on the retry of
  a step that was not solved).  (Before, a correction within the
  tolerance ended the iteration on its own, and the estimate alone did too: measured on
  the test network of ``tests/test_stiff_closed_loop.py``, the first left an iterate 46x
  the tolerance from the root at a contraction near 1, the second 28x after a change of
  the Newton matrix.)
  ``J_i`` is the block Jacobian by forward differences (step
  ``1.49e-8 max(1, |x|)``, backward where the forward point leaves the funnel; measured on
  ``vehicles`` at the printed noise: 4e-8 median, 6e-7 worst relative (Frobenius) error
  against a second-order reference; against the exact Jacobian by forward-mode
  differentiation, ``benchmarks/jacobian_accuracy.py``: 1.4-1.9e-8 median, 2-4e-7
  worst at states of fine EM, but 0.4-2.6e-6 median and up to 1.6e-5 worst at relative
  perturbations of 1e-3 .. 1e-2 of them, where one column, ``d/dx_2`` of agent 3 in the
  high-gain zone of eq. (33), is 2.8e-3 off: truncation, linear in the step, which central
  differences at the same step reduce to 2e-8.  Newton's result does not depend on it
  (the stopping test bounds the correction), only its iterations).  Its
  columns are taken from the last row to the first, and a column evaluates only what
  depends on its row (:func:`.problems.block_rhs_reuse`): the error transformation, the
  fuzzy norms, their cube roots and the plant's dynamics of the rows before it are read
  back from the evaluation at the iterate, bit for bit (measured on ``vehicles``, a block
  of 16 lanes: 1.23 us a full evaluation, 0.89 us for the x_2 column, 0.67 us for a
  filter or adaptive row's, so a difference Jacobian costs about 5 full evaluations, not
  8).  It is stored raw in the workspace and kept for the first iteration of the lane's next step
  (the Newton matrix ``I - theta h J`` is refactored for the new ``h``, which costs no
  evaluation); it is differenced afresh, per lane, at the lane's first step (or after an
  unsolved attempt, or when the workspace column last served another state).  After
  every iteration that has not converged (``REFRESH_RATE`` 0) it is renewed: by Broyden's
  secant update ``J += (df - J dx) dx^T / |dx|^2`` from the last two iterates (no
  evaluation; :func:`_broyden`) while the iteration contracted by at least
  ``BROYDEN_RATE`` and at most ``BROYDEN_MAX`` updates follow each other in the block's
  solve, never across a sign change of an ``eta`` row (the jump of ``sgn``, below), and
  else by a fresh difference Jacobian.  Measured on ``vehicles`` at the printed noise,
  16 paths over 0.5 s, against differencing afresh every time (same machine, medians of
  2-3; the secant updates alone, before the one-sweep solve below): fixed ``h = 2^-13``
  1.70e5 block evaluations instead of 3.63e5 and 0.89 s instead of 1.29 s (the states
  after 0.125 s equal to 1e-10 relative); adaptive, ``rtol = 1e-2``, 1.00e5 instead of
  1.56e5 and 0.53 s instead of 0.64 s with as many rejected steps (217 against 212).
  Over 2 s, where the loop enters the high-gain zone of eq. (33) and the secant update
  often gives way, the saving is 16-39 % (docs/results/stiff_convergence.md).  The
  iteration converges to the root of the exact residual whatever the Jacobian's accuracy
  (so long as it contracts): the Jacobian moves the number of iterations, not the
  converged ``X_1`` (beyond the Newton tolerance).  Why the refresh rule matters
  (measured, ``vehicles``, printed noise, ``h = 2^-13``): the Jacobian at the predictor is
  exact to 1e-7 but the root lies up to 8e-4 away in the high-gain zone of eq. (33), so
  the Jacobian at the predictor is stale at the root: the chord contracts by only 0.1-0.25
  per iteration and needs 11-17 iterations from the first correction
  (``dn ~ 1e7 .. 3e8``), while Newton with the Jacobian refreshed converges quadratically
  in 4-5 (8-12 at ``h = 2^-11``); the secant update captures the same change along the
  iteration's direction at no evaluation.  Newton's full step is taken (no damping): with the
  refreshed Jacobian every traced step converged without it.
- Gauss-Seidel: sweeps over the blocks until a sweep in which no block's first Newton
  correction exceeds the Newton tolerance (at most ``GS_MAXIT`` sweeps).  One sweep when
  there is one block, or when the closed loop's digraph of who reads whom (eq. (11)) is
  acyclic: the blocks are then solved in a topological order, each after the blocks it
  reads (:func:`.problems.sweep_order`), which makes the single sweep exact (``vehicles``, where
  every follower reads only the leader, and the chains; measured on ``vehicles`` at the
  printed noise, 16 paths over 0.5 s, adaptive ``rtol = 1e-2``: 4.8 sweeps a step before;
  with the secant updates, block evaluations 1.32e5 at ``h = 2^-13`` and 9.3e4 at
  ``rtol = 1e-2``).
- A lane whose Newton or Gauss-Seidel iteration does not converge, or whose Newton
  matrix is singular, gets ``info = 2`` (the time loop rejects the step); a lane whose
  stage evaluation leaves the funnel gets ``info = 1``; a non-finite leader or user function
  ``info = 10 + status + 16 (agent + 1)`` (:data:`..status.INFO_AGENT_STRIDE`).  Lanes are never coupled: every decision is per lane, so a
  lane's result does not depend on the other lanes of its block.

The ``-gamma sgn(eta)`` terms (eqs. 17, 23)
-------------------------------------------
The compensator rows ``eta_j`` carry ``-gamma_j sgn(eta_j)`` (``gamma_1 = lambda_1 xi q``,
``gamma_j = lambda_j``), a jump at ``eta_j = 0`` where the implicit equation may have no
classical root: Newton then cycles across 0 (measured on ``vehicles`` at ``t = 0``, where
``eta(0) = 0`` exactly: the residual stalled at 7.7e-7 and every step was rejected).  The
step is solved in the set-valued sense instead (``sgn(0)`` is ``[-1, 1]``, the implicit
discretisation of sliding modes of Acary and Brogliato): when a Newton iterate of such a row
straddles 0, :func:`_pin_rows` tests whether ``eta = 0`` satisfies the row's inclusion and, if
so, pins it at 0 (the row becomes ``delta = 0``) while the other rows converge; at the end
every pinned row is tested again at the converged point, to within the Newton tolerance of
its residual (failure: ``info = 2``; an exact test there failed on every step size where a
row leaves its sliding mode, and stopped every path of `vehicles-antagonistic` at the
printed noise with step underflow at 0.96-1.08 s, the loop calm).  The
Jacobian column of such a row is differenced away from 0 (one-sided between ``+d`` and
``+2d`` at exactly 0), so the jump never enters it.  Explicit EM instead chatters around 0
with an amplitude of order ``h gamma``; both tend to the same (Filippov) solution as ``h -> 0``.

Error estimate (embedded)
-------------------------
``E = (I - theta h J)^{-1} [h/2 (f(t_1^-, X_1) - f_0) + noise_scale/2 (g(t_1^-, X_1) - g_0) dW]``
per block (the difference between the Ito-Heun and Euler-Maruyama increments, filtered by
the Newton matrix so that resolved stiff modes do not inflate it; its ``J`` is the block
Jacobian the last Newton iteration used, a difference Jacobian or its secant update, so
the filter is approximate in the same way), scaled
``err = sqrt(mean_r (E_r / (atol + rtol max(|X_0r|, |X_1r|)))^2)`` with ``m.rtol``,
``m.atol``.  It needs one more evaluation of every block at ``X_1``, which also tells
whether the accepted point is inside the funnel.  ``E`` is ``O(h^2)`` without noise and
``O(h)`` with multiplicative noise (a first-order estimate: the trapezoidal rule's
second deterministic order is not used by the step controller).

Kept between steps (workspace rows): each block's raw Jacobian ``J_i`` and, per lane,
``t_1`` and ``X_1[0]`` of the last solved step and ``t_0``, ``X_0[0]`` of the last attempt
(the test that the stored Jacobians belong to this lane's own previous step).

Orders (Ito, general multiplicative noise): strong 0.5, weak 1 for both; strong 1 for
additive noise; without noise, order 1 (backward Euler) and 2 (trapezoidal).  Cost per
step: per block and Newton iteration one block evaluation, one ``n x n`` solve and (after a
secant update) one LU, per difference Jacobian ``n`` block evaluations (about 5 full ones'
worth, above) and one LU, plus one evaluation of every block at the end (Jacobians mostly
reused from the previous step).  Where the time goes (sampling profile, ``vehicles`` at the
printed noise, 16 paths over 2 s, adaptive at ``rtol = 1e-3``, after the changes of
docs/results/stiff_convergence.md, section "Cost per step"): block evaluations 36 %, the
Brownian tree's walker and libm (the tree's normals, the time functions) 18 %, this
function's own loops 15 %, LU factorisations 13 %, LU solves 8 %, secant updates 4 %.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from ..newton import lu_factor, lu_solve
from .problems import block_rhs_cached, block_rhs_reuse, block_scratch, sign_rows, sweep_order
from ..status import (FUNNEL_EXIT, INFO_AGENT_STRIDE, INFO_FUNNEL, INFO_NO_CONVERGENCE,
                      INFO_STATUS_OFFSET, NONFINITE_DYNAMICS)

__all__ = ["theta_core", "theta_workspace_rows", "NEWTON_KAPPA", "NEWTON_RTOL", "NEWTON_ATOL",
           "NEWTON_MAXIT", "NEWTON_MAXIT_FIRST", "newton_tolerances",
           "GS_MAXIT", "REFRESH_RATE", "NEWTON_SMALL", "BROYDEN_MAX", "BROYDEN_RATE", "JAC_REUSE",
           "theta_jacobians"]

NEWTON_KAPPA = 1e-2
"""Newton stops when every correction (or its estimated remaining error) is below
``NEWTON_KAPPA`` times the step's error tolerance, ``atol_n + rtol_n |x|`` with
``rtol_n = max(NEWTON_KAPPA rtol, NEWTON_RTOL)`` and ``atol_n = max(NEWTON_KAPPA atol,
NEWTON_ATOL)`` (:func:`newton_tolerances`), as in Hairer and Wanner's codes, which stop
the simplified Newton iteration at 0.01-0.03 of the step tolerance (RADAU5's ``FNEWT``):
a root solved much further than the local error it carries buys nothing.  Measured on
``vehicles`` at the printed noise, 16 paths over 2 s, adaptive trapezoidal at ``rtol =
1e-3``, one thread, medians of 3: the fixed tolerance of before (``1e-10 |x| + 1e-12``)
10.74 s and 9.99e5 Newton iterations, ``1e-6 |x| + 1e-8`` 9.61 s and 8.29e5, this rule
(``1e-5 |x| + 1e-8``) 9.08 s and 7.69e5; its accuracy is that of the convergence study
(docs/results/stiff_convergence.md, section "Newton tolerance")."""
NEWTON_RTOL = 1e-10
"""The floor of the relative Newton tolerance (the fixed tolerance of earlier versions)."""
NEWTON_ATOL = 1e-12
"""The floor of the absolute Newton tolerance."""
NEWTON_MAXIT = 20
"""Newton iterations per block and sweep before the retry of a step that a lane could not
solve within ``NEWTON_MAXIT_FIRST`` is declared unsolved too (10 left lanes unsolved at
``h = 2^-11`` on ``vehicles`` with the noise on, where Newton from the predictor first
contracts by only ~0.8 per iteration, then quadratically)."""
NEWTON_MAXIT_FIRST = 10
"""Newton iterations per block and sweep on a lane's first attempt at a step; a lane not
converged by then is unsolved (the loop retries it at a quarter of the step, with
``NEWTON_MAXIT`` iterations), as Hairer and Wanner's RADAU5 gives up after 7 and halves
the step.  Why a cap below ``NEWTON_MAXIT``: on a block of lanes every iteration any lane
still needs costs the block's evaluations for all lanes.  Measured on ``vehicles`` at the
printed noise (16 lanes over 2 s, adaptive ``rtol = 1e-2``, ``NEWTON_MAXIT = 20`` for
every attempt): a lane's block solve converges after 2, 3, 4, 5 iterations in 33, 26,
24, 9 % of the solves and after more than 7 in 2.6 %, but the block iterates until its
slowest lane has converged, 11.2 times a step (3.8 a lane), with 7.3 difference Jacobians
(0.9 a lane).  With this cap: 7.9 iterations and 4.7 Jacobians a block, 11 % more steps,
20 % less wall (docs/results/stiff_convergence.md, section "A first attempt capped at 10
Newton iterations")."""
GS_MAXIT = 30
"""Block Gauss-Seidel sweeps before the step is declared unsolved."""
REFRESH_RATE = 0.0
"""The Jacobian is differenced afresh when an iteration's contraction ``dn_k / dn_{k-1}``
exceeds this.  0 (Newton proper: a fresh Jacobian after every iteration that has not
converged) was measured cheapest on the lane blocks, because a refresh in any lane costs
the block's evaluations for all lanes: on 16 lanes of ``vehicles`` at the printed noise,
block evaluations per step at h = 2^-11 / 2^-13 / 2^-15: 718 / 188 / 148 with 0,
643 / 240 / 249 with 0.05, 885 / 283 / 245 with 0.12, 944 / 323 / - with 0.25."""
NEWTON_SMALL = 0.01
"""A Newton correction at most this share of the Newton tolerance ends the iteration
without a contraction estimate (the first one, or one where corrections stall at
rounding); a larger one within the tolerance needs the estimate of the error left
(Hairer and Wanner's test) from the iteration before."""
BROYDEN_MAX = 8
"""Secant (Broyden) updates of a block's Jacobian in a row before it is differenced afresh
(0: a fresh difference Jacobian for every stale one)."""
BROYDEN_RATE = 0.5
"""A secant update follows only an iteration that contracted by at least this; after a
slower one the Jacobian is differenced afresh."""
JAC_REUSE = True
"""Keep each block's Jacobian from one step of a lane to its next (chord across steps)."""
_FD = 1.4901161193847656e-08
_EPS = 2.220446049250313e-16
_D0 = 1e-250


@nb.njit(cache=True)
def newton_tolerances(m):
    """``(rtol_n, atol_n)``: the Newton tolerance of a step of the model `m`, a
    ``NEWTON_KAPPA`` share of its error tolerance ``m.rtol``, ``m.atol`` (also where the
    steps are fixed, where the two set nothing else), floored at ``NEWTON_RTOL``,
    ``NEWTON_ATOL``."""
    return max(NEWTON_KAPPA * m.rtol, NEWTON_RTOL), max(NEWTON_KAPPA * m.atol, NEWTON_ATOL)


@nb.njit(cache=True)
def theta_workspace_rows(ns, rmax, lmax, nblk):
    """Rows of the ``(rows, L)`` float64 workspace of :func:`theta_core`."""
    return ns + 5 * lmax + 2 * lmax * rmax + 2 * nblk * lmax * lmax + 10


def theta_jacobians(ws, ns, rmax, lmax, nblk):
    """The block Jacobians that :func:`theta_core` keeps in its workspace `ws`.

    Returns
    -------
    ndarray, shape (nblk, lmax, lmax, L)
        A view: ``[i, r, q, l]`` = ``d f_r / d x_q`` of block ``i`` (local rows) in lane
        ``l``, as last differenced or reused there.
    """
    row = ns + 5 * lmax + 2 * lmax * rmax
    return ws[row:row + nblk * lmax * lmax].reshape((nblk, lmax, lmax, ws.shape[1]))


@nb.njit(cache=True, error_model="numpy")
def _broyden(J, nb_, s_new, o, xprev, fb, fprev, sel, w, wsum):
    """Broyden's ("good") secant update of the raw block Jacobians ``J (lmax, lmax, L)``
    in the lanes of `sel`: with ``dx = X_k - X_{k-1}`` (rows ``o:o + nb_`` of `s_new`
    against `xprev`) and ``df = f(X_k) - f(X_{k-1})`` (`fb` against `fprev`),
    ``J += (df - J dx) dx^T / (dx^T dx)``, so that ``J dx = df`` afterwards and ``J`` is
    unchanged on directions orthogonal to ``dx``.  (Weighting ``dx`` by ``1 / |x|``, the
    relative scaling, was measured worse: more unsolved steps.)  `w`, `wsum` are ``(L,)``
    scratch rows.  A lane with ``dx = 0`` is left as it is."""
    L = sel.shape[0]
    # every loop over the lanes innermost (vectorised); per lane the same operations in
    # the same order as the textbook update
    dx = np.empty((nb_, L))
    for l in range(L):
        wsum[l] = 0.0
    for q in range(nb_):
        for l in range(L):
            d = s_new[o + q, l] - xprev[q, l]
            dx[q, l] = d
            wsum[l] += d * d
    for r in range(nb_):
        for l in range(L):
            w[l] = fb[r, l] - fprev[r, l]
        for q in range(nb_):
            for l in range(L):
                w[l] -= J[r, q, l] * dx[q, l]
        for l in range(L):
            w[l] = w[l] / wsum[l] if (sel[l] and wsum[l] > 0.0) else 0.0
        for q in range(nb_):
            for l in range(L):
                J[r, q, l] += w[l] * dx[q, l]


@nb.njit(cache=True)
def _info_status(code, i):
    """``info`` of a lane whose evaluation in block `i` returned the path status `code`:
    the agent is named for the dynamics, not for the leader (:mod:`..status`)."""
    agent = i if code == NONFINITE_DYNAMICS else -1
    return INFO_STATUS_OFFSET + code + INFO_AGENT_STRIDE * (agent + 1)


@nb.njit(cache=True, error_model="numpy")
def _pin_rows(m, i, o, r, theta, h, ts, s_new, c, fp, fm, gj, out, st, cand, pin, xs, count,
              scr, slack, ntr, nta):
    """Pin ``eta = X[o + r] = 0`` in the lanes of `cand` where 0 is the set-valued root.

    The row's residual ``R(eta) = eta - c - theta h f_r(eta)`` jumps up by
    ``2 theta h gamma`` at 0 (the ``-gamma sgn(eta)`` term, nondecreasing); ``eta = 0``
    solves the inclusion ``0 in R(0)`` iff ``R(-d0) <= 0 <= R(+d0)`` (``d0 = 1e-250``, far
    below any scale of the smooth part), to within ``slack`` times the Newton tolerance
    of the residual, ``nta + ntr (|c| + theta h (|f_r(+d0)| + |f_r(-d0)|))`` (the Newton
    tolerance ``ntr``, ``nta`` of :func:`newton_tolerances`)
    (0 while Newton decides; 1 for the test at the converged point, see
    :func:`theta_core`).  Lanes where it holds get ``pin = 1`` and ``X[o + r] = 0``; the
    others keep their value.  Returns the number pinned.
    """
    L = s_new.shape[1]
    lr = r
    for l in range(L):
        xs[0, l] = s_new[o + lr, l]
        s_new[o + lr, l] = _D0 if cand[l] else xs[0, l]
        st[l] = 0
    block_rhs_cached(m, i, ts, s_new, fp, gj, out, st, scr)
    for l in range(L):
        s_new[o + lr, l] = -_D0 if cand[l] else xs[0, l]
        st[l] = 0
    block_rhs_cached(m, i, ts, s_new, fm, gj, out, st, scr)
    count[0] += 2
    npin = 0
    for l in range(L):
        rp = _D0 - c[o + lr, l] - theta * h[l] * fp[lr, l]
        rm = -_D0 - c[o + lr, l] - theta * h[l] * fm[lr, l]
        tol = slack * (nta + ntr * (abs(c[o + lr, l]) + theta * h[l] * (
            abs(fp[lr, l]) + abs(fm[lr, l]))))
        ok = cand[l] == 1 and rm <= tol and -tol <= rp
        pin[i, lr, l] = 1 if ok else pin[i, lr, l]
        s_new[o + lr, l] = 0.0 if ok else xs[0, l]
        npin += 1 if ok else 0
    return npin


@nb.njit(cache=True, error_model="numpy")
def theta_core(theta, jfac, m, t, h, s, f, g, dW, active, ws, s_new, err, info, count):
    """One drift-implicit theta step of every lane (see the module docstring).

    Parameters
    ----------
    theta : float
        1 (backward Euler) or 0.5 (trapezoidal).
    jfac : float
        1 for the schemes; the Newton matrix is ``I - theta h jfac J`` (other values
        only to test that a wrong Jacobian changes the iterations, not the solution).
    m, t, h, s, f, g, dW, active, ws, s_new, err, info, count
        The scheme step arguments of the kernel contract (``f``, ``g`` at ``(t, s)``).
    """
    ns = s.shape[0]
    L = s.shape[1]
    N = m.N
    rmax = m.rmax
    lmax = 1
    for i in range(N):
        lmax = max(lmax, m.boff[i + 1] - m.boff[i])
    row = 0
    c = ws[row:row + ns]
    row += ns
    fb = ws[row:row + lmax]
    row += lmax
    fp = ws[row:row + lmax]
    row += lmax
    dl = ws[row:row + lmax]
    row += lmax
    xs = ws[row:row + lmax]
    row += lmax
    fm = ws[row:row + lmax]
    row += lmax
    gb = ws[row:row + lmax * rmax].reshape((lmax, rmax, L))
    row += lmax * rmax
    gj = ws[row:row + lmax * rmax].reshape((lmax, rmax, L))
    row += lmax * rmax
    Jst = ws[row:row + N * lmax * lmax].reshape((N, lmax, lmax, L))   # kept between steps
    row += N * lmax * lmax
    LU = ws[row:row + N * lmax * lmax].reshape((N, lmax, lmax, L))
    row += N * lmax * lmax
    dn = ws[row]
    dnp = ws[row + 1]
    moved = ws[row + 2]
    dpert = ws[row + 3]
    esum = ws[row + 4]
    ts = ws[row + 5]
    jt1 = ws[row + 6]          # kept between steps: t_1 of the last solved step ...
    jx1 = ws[row + 7]          # ... and its X_1[0]; t_0 of the last attempt and its X_0[0]
    jt0 = ws[row + 8]
    jx0 = ws[row + 9]
    piv = np.zeros((N, lmax, L), np.int64)
    # one scratch for every block evaluation of this step: the time functions at ts are
    # evaluated once, not at every Newton iteration and difference column
    scr = block_scratch(m, L)
    out = np.zeros((m.n_out, L))
    st = np.zeros(L, np.int64)
    alive = np.zeros(L, np.uint8)
    done = np.zeros(L, np.uint8)
    work = np.zeros(L, np.uint8)
    need = np.zeros(L, np.uint8)
    refresh = np.zeros(L, np.uint8)
    okf = np.zeros(L, np.uint8)
    bwd = np.zeros(L, np.uint8)
    cand = np.zeros(L, np.uint8)
    valid = np.zeros(L, np.uint8)
    cap = np.zeros(L, np.int64)
    refac = np.zeros(L, np.uint8)
    repin = np.zeros(L, np.uint8)
    pin = np.zeros((N, lmax, L), np.uint8)
    bro = np.zeros(L, np.uint8)
    brok = np.zeros(L, np.uint8)
    nbro = np.zeros(L, np.int64)
    xprev = np.zeros((lmax, L))
    fprev = np.zeros((lmax, L))
    nsc = m.noise_scale
    ntr, nta = newton_tolerances(m)
    for l in range(L):
        alive[l] = 1 if active[l] else 0
        info[l] = 0
        err[l] = 0.0
        t1 = t[l] + h[l]
        ts[l] = t1 - _EPS * abs(t1) if h[l] > _EPS * abs(t1) else t1   # t_1^-
        # the stored Jacobians belong to this lane's previous step (continued from its end,
        # or retried from its start after a solved but rejected step): reuse them;
        # otherwise (first step, an unsolved previous attempt, another path in this column
        # of the workspace) difference afresh
        cont = jt1[l] > 0.0 and abs(t[l] - jt1[l]) <= 4.0 * _EPS * abs(t[l]) and s[0, l] == jx1[l]
        retry = t[l] == jt0[l] and s[0, l] == jx0[l] and jt1[l] > 0.0    # solved, rejected
        valid[l] = 1 if (JAC_REUSE and (cont or retry)) else 0
        # the retry of an unsolved attempt (same start, its step not solved) may iterate
        # NEWTON_MAXIT times, a first attempt NEWTON_MAXIT_FIRST
        unsolved = t[l] == jt0[l] and s[0, l] == jx0[l] and not (jt1[l] > 0.0)
        cap[l] = NEWTON_MAXIT if unsolved else NEWTON_MAXIT_FIRST
        if active[l]:
            # a masked lane keeps its records: whether it waits while its block mates
            # step must not change its own next solve
            jt0[l] = t[l]
            jx0[l] = s[0, l]
    # constant part c = X0 + (1 - theta) h f0 + noise ; predictor X = X0 + noise
    for a in range(ns):
        for l in range(L):
            c[a, l] = s[a, l] + (1.0 - theta) * h[l] * f[a, l]
            s_new[a, l] = s[a, l]
    for i in range(N):
        o = m.boff[i]
        r0 = m.noff[i]
        nr = m.noff[i + 1] - r0
        for j in range(m.order[i]):
            a = o + j
            for rr in range(nr):
                for l in range(L):
                    inc = nsc * g[a, rr, l] * dW[r0 + rr, l]
                    c[a, l] += inc
                    s_new[a, l] += inc
    perm = np.zeros(N, np.int64)
    one_sweep = sweep_order(m, perm)
    for sweep in range(GS_MAXIT):
        nleft = 0
        for l in range(L):
            moved[l] = 0.0
            nleft += 1 if (alive[l] and not done[l]) else 0
        if nleft == 0:
            break
        for ii in range(N):
            i = perm[ii]
            o = m.boff[i]
            nb_ = m.boff[i + 1] - o
            sr0, sn = sign_rows(m, i)
            for l in range(L):
                work[l] = 1 if (alive[l] and not done[l]) else 0
                dnp[l] = np.inf
                nbro[l] = 0
                brok[l] = 0
            for it in range(NEWTON_MAXIT):
                nw = 0
                for l in range(L):
                    nw += work[l]
                if nw == 0:
                    break
                for l in range(L):
                    st[l] = 0
                block_rhs_cached(m, i, ts, s_new, fb, gb, out, st, scr)
                count[0] += 1
                nneed = 0
                for l in range(L):
                    if work[l] and st[l] != 0:
                        info[l] = INFO_FUNNEL if st[l] == FUNNEL_EXIT else _info_status(st[l], i)
                        alive[l] = 0
                        work[l] = 0
                    first = sweep == 0 and it == 0
                    # a stale Jacobian is updated by Broyden's secant rule (no evaluation)
                    # while that keeps contracting, else differenced afresh
                    bro[l] = 1 if (work[l] and refresh[l] and it >= 1 and brok[l]
                                   and nbro[l] < BROYDEN_MAX) else 0
                    need[l] = 1 if (work[l] and ((first and not valid[l])
                                                 or (refresh[l] and not bro[l]))) else 0
                    refac[l] = 1 if (work[l] and (need[l] or bro[l] or (first and valid[l])
                                                  or repin[l])) else 0
                    repin[l] = 0
                    nneed += refac[l]
                nbr = 0
                for l in range(L):
                    nbr += bro[l]
                if nbr > 0:
                    # sgn rows (eqs. 17, 23): never a secant across the jump at 0
                    for q in range(sr0, sr0 + sn):
                        for l in range(L):
                            if bro[l] and not (xprev[q, l] * s_new[o + q, l] > 0.0):
                                bro[l] = 0
                                need[l] = 1
                    _broyden(Jst[i], nb_, s_new, o, xprev, fb, fprev, bro, dpert, esum)
                    for l in range(L):
                        nbro[l] += bro[l]
                for l in range(L):
                    nbro[l] = 0 if need[l] else nbro[l]
                for r in range(nb_):
                    for l in range(L):
                        xprev[r, l] = s_new[o + r, l]
                        fprev[r, l] = fb[r, l]
                for r in range(nb_):
                    for l in range(L):
                        v = -(s_new[o + r, l] - c[o + r, l] - theta * h[l] * fb[r, l])
                        dl[r, l] = 0.0 if pin[i, r, l] else v
                nfd = 0
                for l in range(L):
                    nfd += need[l]
                if nfd > 0:
                    # forward-difference block Jacobian J (stored raw, for reuse), its
                    # columns from the last row to the first: a column evaluates only what
                    # depends on its row (block_rhs_reuse), the rest is the evaluation at
                    # the iterate's, just above
                    for qq in range(nb_):
                        q = nb_ - 1 - qq
                        isg = sr0 <= q < sr0 + sn
                        nzero = 0
                        for l in range(L):
                            xs[q, l] = s_new[o + q, l]
                            dpert[l] = _FD * max(1.0, abs(xs[q, l]))
                            if isg and xs[q, l] < 0.0:
                                dpert[l] = -dpert[l]     # sgn rows: difference away from 0
                            if isg and xs[q, l] == 0.0 and need[l]:
                                nzero += 1
                            s_new[o + q, l] = xs[q, l] + dpert[l]
                            st[l] = 0
                        block_rhs_reuse(m, i, ts, s_new, fp, gj, out, st, scr, q)
                        count[0] += 1
                        nb_bad = 0
                        for l in range(L):
                            bwd[l] = 1 if (need[l] and st[l] != 0) else 0
                            nb_bad += bwd[l]
                        for r in range(nb_):
                            for l in range(L):
                                if need[l]:
                                    Jst[i, r, q, l] = (fp[r, l] - fb[r, l]) / dpert[l]
                        if nzero > 0:
                            # sgn row at exactly 0: one-sided difference between +d and +2d,
                            # so that the jump of sgn at 0 does not enter the Jacobian
                            for l in range(L):
                                s_new[o + q, l] = xs[q, l] + 2.0 * dpert[l]
                                st[l] = 0
                            block_rhs_reuse(m, i, ts, s_new, fm, gj, out, st, scr, q)
                            count[0] += 1
                            for r in range(nb_):
                                for l in range(L):
                                    if need[l] and xs[q, l] == 0.0:
                                        Jst[i, r, q, l] = (fm[r, l] - fp[r, l]) / dpert[l]
                        if nb_bad > 0:
                            for l in range(L):
                                s_new[o + q, l] = xs[q, l] - dpert[l]
                                st[l] = 0
                            block_rhs_reuse(m, i, ts, s_new, fp, gj, out, st, scr, q)
                            count[0] += 1
                            for l in range(L):
                                if bwd[l] and st[l] != 0:
                                    info[l] = INFO_NO_CONVERGENCE
                                    alive[l] = 0
                                    work[l] = 0
                                    need[l] = 0
                            for r in range(nb_):
                                for l in range(L):
                                    if bwd[l]:
                                        Jst[i, r, q, l] = (fb[r, l] - fp[r, l]) / dpert[l]
                        for l in range(L):
                            s_new[o + q, l] = xs[q, l]
                    count[1] += 1
                if nneed > 0:
                    # Newton matrix I - theta h J from the stored J (fresh or reused), pinned
                    # rows replaced by identity rows
                    for r in range(nb_):
                        for q in range(nb_):
                            for l in range(L):
                                if refac[l]:
                                    idr = 1.0 if q == r else 0.0
                                    pv = idr if pin[i, r, l] else idr - jfac * theta * h[l] * Jst[i, r, q, l]
                                    LU[i, r, q, l] = pv
                    lu_factor(LU[i], piv[i], okf, nb_, refac)
                    for l in range(L):
                        if refac[l]:
                            refresh[l] = 0
                            if not okf[l]:
                                info[l] = INFO_NO_CONVERGENCE
                                alive[l] = 0
                                work[l] = 0
                lu_solve(LU[i], piv[i], nb_, dl, work)
                count[2] += 1
                count[3] += 1
                for l in range(L):
                    dn[l] = 0.0
                for r in range(nb_):
                    for l in range(L):
                        x = s_new[o + r, l]
                        d = dl[r, l]
                        x1 = x + d if work[l] else x
                        s_new[o + r, l] = x1
                        v = abs(d) / (nta + ntr * max(abs(x), abs(x1)))
                        dn[l] = v if (v > dn[l] or v != v) else dn[l]
                for l in range(L):
                    if work[l]:
                        if it == 0 and dn[l] > moved[l]:
                            moved[l] = dn[l]
                        if not (dn[l] < np.inf):       # non-finite correction
                            info[l] = INFO_NO_CONVERGENCE
                            alive[l] = 0
                            work[l] = 0
                        else:
                            rate = dn[l] / dnp[l]          # contraction of this iteration
                            brok[l] = 1 if rate < BROYDEN_RATE else 0
                            # converged when the correction is within the tolerance and
                            # so is the error left after it, estimated from the
                            # contraction (Hairer and Wanner; scipy's Radau; needs the
                            # correction before: dnp is inf at the first and after a
                            # re-pinning), or when it is NEWTON_SMALL of the tolerance
                            # (where corrections stall at rounding their ratio is noise
                            # near 1: without this, `numerical` at the printed noise
                            # stopped with step underflow at 3 ms).  Not on a small
                            # correction alone: measured on the sweep test's network at
                            # 2^-14 s, one within the tolerance at a contraction near 1
                            # left the iterate 46x the tolerance from the root
                            est = (dnp[l] < np.inf and rate < 1.0
                                   and rate / (1.0 - rate) * dn[l] <= 1.0)
                            if dn[l] <= 1.0 and (dn[l] <= NEWTON_SMALL or est):
                                work[l] = 0                # converged (estimated remaining error)
                            elif rate > REFRESH_RATE or (
                                    dn[l] * rate ** (cap[l] - 1 - it) > 1.0 - rate):
                                # stale Jacobian (slow, or too slow to converge within the
                                # iterations left): difference afresh
                                refresh[l] = 1
                        dnp[l] = dn[l]
                        # not converged within its cap (cap <= NEWTON_MAXIT: every lane
                        # still iterating is stopped here by its last iteration)
                        if work[l] and it + 1 >= cap[l]:
                            info[l] = INFO_NO_CONVERGENCE
                            alive[l] = 0
                            work[l] = 0
                # sgn rows straddling 0: is eta = 0 the set-valued root of the row?
                if it >= 1:
                    for r in range(sr0, sr0 + sn):
                        ncand = 0
                        for l in range(L):
                            cd = (work[l] == 1 and pin[i, r, l] == 0
                                  and abs(s_new[o + r, l]) <= abs(dl[r, l]))
                            cand[l] = 1 if cd else 0
                            ncand += cand[l]
                        if ncand > 0:
                            ncand = _pin_rows(m, i, o, r, theta, h, ts, s_new, c, fp, fm, gj, out,
                                              st, cand, pin, xs, count, scr, 0.0, ntr, nta)
                            for l in range(L):
                                if cand[l]:
                                    repin[l] = 1           # refactor with the pinned row
                                    dnp[l] = np.inf
        for l in range(L):
            if alive[l] and not done[l] and (one_sweep or (sweep > 0 and moved[l] <= 1.0)):
                done[l] = 1
    for l in range(L):
        if alive[l] and not done[l]:                   # Gauss-Seidel did not converge
            info[l] = INFO_NO_CONVERGENCE
            alive[l] = 0
    # pinned sgn rows: eta = 0 must still be the set-valued root at the converged point,
    # to within the Newton tolerance of the row's residual: the other rows and the
    # neighbours moved by up to that tolerance since the pin was decided, and where a
    # row leaves its sliding mode (the inclusion marginal) an exact test fails on every
    # step size (measured: vehicles-antagonistic at the printed noise, 16/16 paths
    # stopped with step underflow at 0.96-1.08 s, eta_11 on its sgn surface at each stop)
    for i in range(N):
        o = m.boff[i]
        sr0, sn = sign_rows(m, i)
        for r in range(sr0, sr0 + sn):
            npin = 0
            for l in range(L):
                cand[l] = 1 if (alive[l] and pin[i, r, l]) else 0
                npin += cand[l]
            if npin > 0:
                for l in range(L):
                    pin[i, r, l] = 0
                _pin_rows(m, i, o, r, theta, h, ts, s_new, c, fp, fm, gj, out, st, cand, pin,
                          xs, count, scr, 1.0, ntr, nta)
                for l in range(L):
                    if cand[l] and not pin[i, r, l]:
                        info[l] = INFO_NO_CONVERGENCE
                        alive[l] = 0
    # embedded error estimate and the funnel at X_1: one more evaluation of every block
    for l in range(L):
        esum[l] = 0.0
    for i in range(N):
        o = m.boff[i]
        nb_ = m.boff[i + 1] - o
        r0 = m.noff[i]
        nr = m.noff[i + 1] - r0
        for l in range(L):
            st[l] = 0
        block_rhs_cached(m, i, ts, s_new, fb, gb, out, st, scr)
        count[0] += 1
        for l in range(L):
            if alive[l] and st[l] != 0:
                info[l] = INFO_FUNNEL if st[l] == FUNNEL_EXIT else _info_status(st[l], i)
                alive[l] = 0
        for r in range(nb_):
            for l in range(L):
                dl[r, l] = 0.5 * h[l] * (fb[r, l] - f[o + r, l])
        for j in range(m.order[i]):
            for rr in range(nr):
                for l in range(L):
                    dl[j, l] += 0.5 * nsc * (gb[j, rr, l] - g[o + j, rr, l]) * dW[r0 + rr, l]
        lu_solve(LU[i], piv[i], nb_, dl, alive)
        count[3] += 1
        for r in range(nb_):
            for l in range(L):
                sc = m.atol + m.rtol * max(abs(s[o + r, l]), abs(s_new[o + r, l]))
                e = dl[r, l] / sc
                esum[l] += e * e
    for l in range(L):
        err[l] = np.sqrt(esum[l] / ns) if alive[l] else 0.0
        # the Jacobians stay valid for the lane's next step if this one was solved
        if active[l]:
            jt1[l] = t[l] + h[l] if alive[l] else -1.0
            jx1[l] = s_new[0, l] if alive[l] else 0.0
