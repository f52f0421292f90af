"""The drift-implicit theta schemes on the linear test SDE: solved to convergence, orders.

The same step code (``theta_core``) runs the closed loop; here its right-hand side is
the multi-block linear SDE of ``fuzzybct._kernel.testproblem``, whose implicit step has
a closed form and whose solution (geometric Brownian motion) is known.
"""

import math

import numba as nb
import numpy as np
import pytest

from fuzzybct._kernel.brownian import grid_increments, new_walker, walker_init
from fuzzybct._kernel.rng import path_keys
from fuzzybct._kernel.schemes.backward_euler import be_step
from fuzzybct._kernel.schemes.euler_maruyama import em_step
from fuzzybct._kernel.schemes.theta import (NEWTON_MAXIT_FIRST, newton_tolerances, theta_core,
                                           theta_workspace_rows)
from fuzzybct._kernel.schemes.trapezoidal import tr_step
from fuzzybct._kernel.testproblem import linear_model, rhs_network


@nb.njit(cache=True, error_model="numpy")
def tr_step_jfac(jfac, m, t, h, s, f, g, dW, active, ws, s_new, err, info, count):
    """Trapezoidal with the Newton matrix built from ``jfac`` times the Jacobian."""
    theta_core(0.5, jfac, m, t, h, s, f, g, dW, active, ws, s_new, err, info, count)


@nb.njit(cache=True, error_model="numpy")
def run_fixed(step, m, x0, nsteps, dt, dW, count):
    """Fixed steps ``k dt`` of `step` from ``x0 (ns, L)`` with increments ``dW (nsteps, R, L)``.

    Returns the final state ``(ns, L)`` and the lanes' ``info`` (first non-zero one).
    """
    ns, L = x0.shape
    lmax = 1
    for i in range(m.N):
        lmax = max(lmax, m.boff[i + 1] - m.boff[i])
    ws = np.zeros((theta_workspace_rows(ns, m.rmax, lmax, m.N), L))
    s = x0.copy()
    s_new = np.zeros((ns, L))
    f = np.zeros((ns, L))
    g = np.zeros((ns, m.rmax, L))
    out = np.zeros((m.n_out, L))
    st = np.zeros(L, np.int64)
    t = np.zeros(L)
    h = np.full(L, dt)
    err = np.zeros(L)
    info = np.zeros(L, np.int64)
    first = np.zeros(L, np.int64)
    act = np.ones(L, np.uint8)
    for k in range(nsteps):
        for l in range(L):
            t[l] = k * dt
        rhs_network(m, t, s, f, g, out, st)
        step(m, t, h, s, f, g, dW[k], act, ws, s_new, err, info, count)
        for l in range(L):
            if info[l] != 0 and first[l] == 0:
                first[l] = info[l]
        s[:, :] = s_new
    return s, first


def _coupled(L=5, seed=0, stiff=1e4):
    """Three coupled blocks (sizes 2, 3, 2), one stiff mode per block, two noise columns."""
    rng = np.random.default_rng(seed)
    ns = 7
    A = 0.3 * rng.standard_normal((ns, ns))
    A[np.diag_indices(ns)] -= [1.0, stiff, 2.0, stiff, 1.0, 3.0, stiff]
    B = 0.1 * rng.standard_normal((3, ns, ns))
    b = 0.2 * rng.standard_normal((ns, 3))
    m = linear_model(A, a=rng.standard_normal(ns), B=B, b=b, boff=[0, 2, 5, 7], noff=[0, 1, 2, 3])
    s = rng.standard_normal((ns, L))
    dW = 0.01 * rng.standard_normal((3, L))
    return m, s, dW


def _one_step(step, m, s, dW, h, *extra):
    ns, L = s.shape
    f = np.zeros((ns, L))
    g = np.zeros((ns, m.rmax, L))
    rhs_network(m, np.zeros(L), s, f, g, np.zeros((4, L)), np.zeros(L, np.int64))
    ws = np.zeros((theta_workspace_rows(ns, m.rmax, 3, m.N), L))
    s_new = np.zeros((ns, L))
    err = np.zeros(L)
    info = np.zeros(L, np.int64)
    count = np.zeros(4, np.int64)
    step(*extra, m, np.zeros(L), np.full(L, h), s, f, g, dW, np.ones(L, np.uint8), ws, s_new,
         err, info, count)
    return s_new, info, count, f, g


def _closed_form(m, s, dW, h, theta, f, g):
    """X1 = (I - theta h A)^{-1} (X0 + (1 - theta) h f0 + theta h a + noise)."""
    ns, L = s.shape
    noise = np.zeros((ns, L))
    for i in range(m.N):
        for r in range(m.boff[i], m.boff[i + 1]):
            for c in range(m.noff[i], m.noff[i + 1]):
                noise[r] += g[r, c - m.noff[i]] * dW[c]
    rhs = s + (1 - theta) * h * f + theta * h * m.lin_a[:, None] + noise
    return np.linalg.solve(np.eye(ns) - theta * h * m.lin_A, rhs)


@pytest.mark.parametrize("rtol", [1e-3, 1e-8])
@pytest.mark.parametrize("step,theta", [(be_step, 1.0), (tr_step, 0.5)])
def test_coupled_blocks_solved_to_the_newton_tolerance(step, theta, rtol):
    m, s, dW = _coupled()
    # the Newton tolerance follows the step's: 0.01 of rtol 1e-3, and at rtol 1e-8 the
    # floor (1e-10 |x| + 1e-12, the fixed tolerance of earlier versions)
    m = m._replace(rtol=rtol, atol=1e-3 * rtol)
    ntr, nta = newton_tolerances(m)
    assert (ntr, nta) == ((1e-5, 1e-8) if rtol == 1e-3 else (1e-10, 1e-12))
    h = 1e-2                      # h * 1e4 = 100: far outside explicit stability
    x, info, count, f, g = _one_step(step, m, s, dW, h)
    assert np.all(info == 0)
    want = _closed_form(m, s, dW, h, theta, f, g)
    # converged to the Newton tolerance per row (x10: the tolerance bounds the last
    # correction, the Gauss-Seidel coupling adds errors of the same order)
    tol = 10 * (nta + ntr * np.abs(want))
    assert np.all(np.abs(x - want) <= tol)
    assert count[2] > 3          # several blocks and sweeps really iterated


def test_jacobian_accuracy_moves_iterations_not_the_solution():
    m, s, dW = _coupled(seed=3)
    h = 1e-2
    x1, info1, c1, f, g = _one_step(tr_step_jfac, m, s, dW, h, 1.0)
    x2, info2, c2, _, _ = _one_step(tr_step_jfac, m, s, dW, h, 1.05)   # a 5 % wrong Jacobian
    assert np.all(info1 == 0) and np.all(info2 == 0)
    want = _closed_form(m, s, dW, h, 0.5, f, g)
    ntr, nta = newton_tolerances(m)
    tol = 10 * (nta + ntr * np.abs(want))
    assert np.all(np.abs(x1 - want) <= tol)
    assert np.all(np.abs(x2 - want) <= tol)
    assert c2[2] > c1[2]          # ... but it needs more Newton iterations


def test_a_solve_that_does_not_converge_is_flagged_never_ignored():
    m, s, dW = _coupled(seed=4)
    # a Newton matrix of the wrong sign: the iteration diverges
    x, info, count, _, _ = _one_step(tr_step_jfac, m, s, dW, 1e-2, -1.0)
    assert np.all(info == 2)


def test_a_first_attempt_is_capped_and_its_retry_may_iterate_longer():
    # a 2x wrong Newton matrix: the iteration contracts by about a half, so it needs more
    # than NEWTON_MAXIT_FIRST iterations and fewer than NEWTON_MAXIT
    m, s, dW = _coupled(L=4, seed=3)
    ns, L = s.shape
    h = 1e-2
    f = np.zeros((ns, L))
    g = np.zeros((ns, m.rmax, L))
    rhs_network(m, np.zeros(L), s, f, g, np.zeros((4, L)), np.zeros(L, np.int64))
    ws = np.zeros((theta_workspace_rows(ns, m.rmax, 3, m.N), L))   # kept: the lanes' history

    def attempt(active):
        x = np.zeros((ns, L))
        info = np.zeros(L, np.int64)
        count = np.zeros(4, np.int64)
        tr_step_jfac(2.0, m, np.zeros(L), np.full(L, h), s, f, g, dW, active, ws, x,
                     np.zeros(L), info, count)
        return x, info, count

    x, info, count = attempt(np.ones(L, np.uint8))
    assert np.all(info == 2)
    assert count[2] == NEWTON_MAXIT_FIRST      # every lane gave up in the first block
    # the retry from the same start (what the time loop does after h /= 4; here at the
    # same h) gets NEWTON_MAXIT iterations and converges to the root
    x, info, count = attempt(np.ones(L, np.uint8))
    assert np.all(info == 0)
    assert count[2] > NEWTON_MAXIT_FIRST
    want = _closed_form(m, s, dW, h, 0.5, f, g)
    ntr, nta = newton_tolerances(m)
    assert np.all(np.abs(x - want) <= 10 * (nta + ntr * np.abs(want)))
    # the cap is each lane's own: lane 0's next step from this start is a first attempt
    # again once it has solved it, the others' records are untouched while masked
    x, info, count = attempt(np.array([1, 0, 0, 0], np.uint8))
    assert info[0] == 2 and count[2] == NEWTON_MAXIT_FIRST
    _, info, _ = attempt(np.array([0, 1, 1, 1], np.uint8))
    assert np.all(info[1:] == 2)


def test_a_lane_does_not_depend_on_its_block():
    m, s, dW = _coupled(L=6, seed=5)
    x, info, _, _, _ = _one_step(be_step, m, s, dW, 1e-2)
    for l in range(6):
        xl, il, _, _, _ = _one_step(be_step, m, s[:, l:l + 1].copy(), dW[:, l:l + 1].copy(), 1e-2)
        assert np.array_equal(xl[:, 0], x[:, l])


def _path(keys, T, n, R=1):
    w = new_walker(R, keys.shape[0])
    walker_init(keys, *w)
    dW = np.empty((n, R, keys.shape[0]))
    grid_increments(keys, 0, T / n, *w, dW)
    return dW


def _slope(dts, errs):
    return np.polyfit(np.log(dts), np.log(errs), 1)[0]


@pytest.mark.parametrize("step", [be_step, tr_step])
def test_strong_order_half_for_multiplicative_noise(step):
    # geometric Brownian motion: X_T = exp((lam - mu^2/2) T + mu W_T), known on the tree
    lam, mu, T, L = -1.0, 1.0, 1.0, 400
    m = linear_model([[lam]], B=[[[mu]]])
    keys = path_keys(17, L)
    dts, errs = [], []
    for K in (5, 6, 7, 8, 9):
        n = 2 ** K
        dW = _path(keys, T, n)
        exact = np.exp((lam - mu ** 2 / 2) * T + mu * dW.sum(0)[0])
        x, info = run_fixed(step, m, np.ones((1, L)), n, T / n, dW, np.zeros(4, np.int64))
        assert np.all(info == 0)
        dts.append(T / n)
        errs.append(np.mean(np.abs(x[0] - exact)))
    # stated strong order 0.5; band [0.35, 0.75] (400 paths: the slope's sampling spread
    # is a few hundredths; the pre-asymptotic drift error lifts it a little)
    assert 0.35 < _slope(dts, errs) < 0.75


@pytest.mark.parametrize("step,order", [(be_step, 1.0), (tr_step, 2.0)])
def test_deterministic_order(step, order):
    # dx = -5 x dt + sin-free linear: x(T) = exp(-5 T)
    m = linear_model([[-5.0]])
    T = 1.0
    dts, errs = [], []
    for n in (16, 32, 64, 128):
        x, info = run_fixed(step, m, np.ones((1, 1)), n, T / n, np.zeros((n, 1, 1)),
                            np.zeros(4, np.int64))
        dts.append(T / n)
        errs.append(abs(x[0, 0] - math.exp(-5.0)))
    # band +-0.15 around the stated order (asymptotic regime, h lambda <= 0.3)
    assert abs(_slope(dts, errs) - order) < 0.15


@pytest.mark.parametrize("step", [be_step, tr_step])
def test_strong_order_one_for_additive_noise_against_fine_em(step):
    # Ornstein-Uhlenbeck pair; reference: explicit EM at T / 2^14 on the same tree
    A = [[-3.0, 1.0], [0.0, -2.0]]
    m = linear_model(A, b=[[0.5], [1.0]])
    T, L = 1.0, 200
    keys = path_keys(23, L)
    nref = 2 ** 14
    x0 = np.ones((2, L))
    ref, _ = run_fixed(em_step, m, x0, nref, T / nref, _path(keys, T, nref),
                       np.zeros(4, np.int64))
    dts, errs = [], []
    for K in (4, 5, 6, 7):
        n = 2 ** K
        x, _ = run_fixed(step, m, x0, n, T / n, _path(keys, T, n), np.zeros(4, np.int64))
        dts.append(T / n)
        errs.append(np.mean(np.abs(x - ref)))
    # stated order 1 for additive noise; band [0.8, 1.3] (reference error ~1e-4 of errs)
    assert 0.8 < _slope(dts, errs) < 1.3


def _step_ws(m, s, dW, h, t, ws, theta=0.5):
    """One theta step from `t` on the workspace `ws` (kept by the caller)."""
    from fuzzybct._kernel.schemes.theta import theta_core

    ns, L = s.shape
    f = np.zeros((ns, L))
    g = np.zeros((ns, m.rmax, L))
    rhs_network(m, np.full(L, t), s, f, g, np.zeros((4, L)), np.zeros(L, np.int64))
    s_new = np.zeros((ns, L))
    info = np.zeros(L, np.int64)
    count = np.zeros(4, np.int64)
    theta_core(theta, 1.0, m, np.full(L, t), np.full(L, h), s, f, g, dW, np.ones(L, np.uint8),
               ws, s_new, np.zeros(L), info, count)
    return s_new, info, count, f, g


def test_the_jacobian_is_kept_from_one_step_of_a_lane_to_its_next():
    m, s, dW = _coupled(seed=6)
    ns, L = s.shape
    h = 1e-2
    ws = np.zeros((theta_workspace_rows(ns, m.rmax, 3, m.N), L))
    x1, info, c1, _, _ = _step_ws(m, s, dW, h, 0.0, ws)
    assert np.all(info == 0)
    assert c1[1] == m.N                     # first step: one Jacobian per block
    # the next step of the same lanes (from t + h, at the state just solved), with a
    # different step size: no new Jacobian (the Newton matrix is refactored from J) ...
    x2, info2, c2, f, g = _step_ws(m, x1, dW, h / 2, h, ws)
    assert np.all(info2 == 0) and c2[1] == 0
    # ... and the same root as with fresh Jacobians, to the Newton tolerance
    want = _closed_form(m, x1, dW, h / 2, 0.5, f, g)
    ntr, nta = newton_tolerances(m)
    tol = 10 * (nta + ntr * np.abs(want))  # as in the first test above
    assert np.all(np.abs(x2 - want) <= tol)
    # a workspace column that last served another state differences afresh
    x3, info3, c3, _, _ = _step_ws(m, x1 + 1.0, dW, h / 2, h, ws)
    assert np.all(info3 == 0) and c3[1] == m.N


def test_a_retried_step_reuses_the_jacobian_only_after_a_solved_attempt():
    m, s, dW = _coupled(seed=7)
    ns, L = s.shape
    ws = np.zeros((theta_workspace_rows(ns, m.rmax, 3, m.N), L))
    _, info, c1, _, _ = _step_ws(m, s, dW, 1e-2, 0.0, ws)
    assert np.all(info == 0) and c1[1] == m.N
    # the same start again (the loop rejected the step on its error estimate): reused
    _, info, c2, _, _ = _step_ws(m, s, dW, 2.5e-3, 0.0, ws)
    assert np.all(info == 0) and c2[1] == 0
