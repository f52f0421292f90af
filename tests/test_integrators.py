"""Empirical strong orders (diffrax-style): the stochastic increments and the update rules
that the kernel uses, on linear SDEs with known solutions."""

from __future__ import annotations

import numpy as np

from fuzzybct.integrators import brownian_increments, em_update, solve_in_place

ROWS = np.array([[0, 1]], dtype=np.int64)
NOFF = np.array([0, 1], dtype=np.int64)


def _gbm_strong_errors(scheme, a, b, dts, T=1.0, paths=400, seed=0, substeps_ref=None):
    """E|X_T - exact| for dX = a X dt + b X dW, all dts on the same Brownian paths."""
    finest = min(dts)
    errs = []
    for dt in dts:
        m = int(round(dt / finest))
        gens = [np.random.Generator(np.random.PCG64(s))
                for s in np.random.SeedSequence(seed).spawn(paths)]
        n = int(round(T / dt))
        dW = brownian_increments(gens, n, 1, dt, substeps=m)
        x = np.ones(paths)
        for k in range(n):
            x = scheme(x, dt, dW[:, k, 0], a, b)
        W = dW[:, :, 0].sum(axis=1)
        exact = np.exp((a - 0.5 * b * b) * T + b * W)
        errs.append(np.mean(np.abs(x - exact)))
    return np.array(errs)


def _em_with_kernel_update(x, dt, dw, a, b):
    out = np.empty_like(x)
    s = np.empty(1)
    for p in range(x.size):
        s[0] = x[p]
        em_update(s, np.array([a * x[p] * dt]), np.array([[b * x[p]]]), np.array([dw[p]]), 1.0,
                  ROWS, NOFF)
        out[p] = s[0]
    return out


def _order(dts, errs):
    return np.polyfit(np.log(dts), np.log(errs), 1)[0]


def test_em_strong_order_half_on_multiplicative_noise():
    dts = np.array([2.0 ** -k for k in range(4, 10)])
    errs = _gbm_strong_errors(_em_with_kernel_update, a=1.0, b=0.8, dts=dts)
    order = _order(dts, errs)
    # theory 0.5; band as in diffrax's test_sde (+-0.15 for 400 paths and 6 step sizes)
    assert 0.35 < order < 0.65, order


def test_em_strong_order_one_on_additive_noise():
    """Ornstein-Uhlenbeck: EM has strong order 1 for additive noise."""
    dts = np.array([2.0 ** -k for k in range(4, 10)])
    a, b, T, paths = -1.0, 0.5, 1.0, 400
    finest = dts.min()
    gens0 = np.random.SeedSequence(5).spawn(paths)
    # exact solution on the finest grid by the exact OU transition (piecewise)
    errs = []
    nf = int(round(T / finest))
    g = [np.random.Generator(np.random.PCG64(s)) for s in gens0]
    dWf = brownian_increments(g, nf, 1, finest)[:, :, 0]
    # reference: EM at a 64x finer step would still carry O(dt) error; use the exact
    # stochastic integral x_T = e^{aT} x0 + b sum e^{a(T - t_k)} dW_k, accurate to O(finest^1)
    # with midpoint weights, far below the coarse errors
    tk = (np.arange(nf) + 0.5) * finest
    exact = np.exp(a * T) + b * (dWf * np.exp(a * (T - tk))).sum(axis=1)
    for dt in dts:
        m = int(round(dt / finest))
        n = int(round(T / dt))
        dW = dWf.reshape(paths, n, m).sum(axis=2)
        x = np.ones(paths)
        for k in range(n):
            x = x + a * x * dt + b * dW[:, k]
        errs.append(np.mean(np.abs(x - exact)))
    errs = np.array(errs)[:-2]
    order = _order(dts[:-2], errs)
    assert 0.8 < order < 1.2, order


def test_increments_do_not_depend_on_chunking_and_sum_to_the_fine_path():
    seeds = np.random.SeedSequence(9).spawn(3)
    g1 = [np.random.Generator(np.random.PCG64(s)) for s in seeds]
    g2 = [np.random.Generator(np.random.PCG64(s)) for s in seeds]
    g3 = [np.random.Generator(np.random.PCG64(s)) for s in seeds]
    whole = brownian_increments(g1, 10, 2, 0.1)
    parts = np.concatenate([brownian_increments(g2, 4, 2, 0.1),
                            brownian_increments(g2, 6, 2, 0.1)], axis=1)
    np.testing.assert_array_equal(whole, parts)
    fine = brownian_increments(g3, 40, 2, 0.025)
    coarse = brownian_increments([np.random.Generator(np.random.PCG64(s)) for s in seeds],
                                 10, 2, 0.1, substeps=4)
    np.testing.assert_allclose(coarse, fine.reshape(3, 10, 4, 2).sum(axis=2), rtol=1e-13)
    # variance dt
    big = brownian_increments([np.random.Generator(np.random.PCG64(1))], 200000, 1, 0.01)
    assert abs(big.var() / 0.01 - 1) < 0.02


def test_linearly_implicit_step_is_stable_where_em_diverges_and_has_order_half():
    """dX = lam X dt + b X dW with lam = -500: EM diverges for dt > 2/500; the drift-implicit
    step X + (1 - dt lam)^{-1} lam X dt + b X dW (what the kernel does per block) does not."""
    lam, b = -500.0, 0.3

    def implicit(x, dt, dw, a, bb):
        out = np.empty_like(x)
        for p in range(x.size):
            A = np.array([[1.0 - dt * a]])
            rhs = np.array([a * x[p] * dt])
            assert solve_in_place(A, rhs)
            out[p] = x[p] + rhs[0] + bb * x[p] * dw[p]
        return out

    def em(x, dt, dw, a, bb):
        return x + a * x * dt + bb * x * dw

    big = np.array([0.02])
    e_imp = _gbm_strong_errors(implicit, lam, b, big, T=1.0, paths=50)
    e_em = _gbm_strong_errors(em, lam, b, big, T=1.0, paths=50)
    assert e_imp[0] < 1e-3 and not e_em[0] < 1e3
    # on a non-stiff problem its strong order is 0.5 like EM
    dts = np.array([2.0 ** -k for k in range(4, 10)])
    errs = _gbm_strong_errors(implicit, 1.0, 0.8, dts)
    assert 0.35 < _order(dts, errs) < 0.65


def test_solve_in_place_matches_numpy():
    rng = np.random.default_rng(0)
    for n in (1, 3, 8, 14):
        A = rng.normal(size=(n, n)) + n * np.eye(n)
        b = rng.normal(size=n)
        x = b.copy()
        assert solve_in_place(A.copy(), x)
        np.testing.assert_allclose(x, np.linalg.solve(A, b), rtol=1e-10, atol=1e-12)
    assert not solve_in_place(np.zeros((2, 2)), np.ones(2))


def test_lu_factor_and_solve_match_numpy():
    from fuzzybct.integrators import lu_factor_in_place, lu_solve_in_place

    rng = np.random.default_rng(1)
    for n in (1, 2, 8, 11):
        A = rng.normal(size=(n, n))
        if n > 1:
            A[0, 0] = 0.0  # forces a pivot
        LU = A.copy()
        piv = np.zeros(n, np.int64)
        assert lu_factor_in_place(LU, piv)
        for _ in range(3):
            b = rng.normal(size=n)
            x = b.copy()
            lu_solve_in_place(LU, piv, x)
            np.testing.assert_allclose(A @ x, b, rtol=1e-9, atol=1e-10)
    assert not lu_factor_in_place(np.zeros((3, 3)), np.zeros(3, np.int64))


def test_brownian_increments_into_a_buffer_are_the_same_draws():
    """`out=` fills the caller's buffer with the values the allocating call returns (the
    kernel's loop reuses one buffer for every chunk), and refuses a wrong shape."""
    import pytest

    def gens():
        return [np.random.default_rng(s) for s in (3, 4, 5)]

    for substeps in (1, 4):
        want = brownian_increments(gens(), 7, 2, 1e-3, substeps)
        buf = np.full((3, 7, 2), np.nan)
        got = brownian_increments(gens(), 7, 2, 1e-3, substeps, out=buf)
        assert got is buf
        np.testing.assert_array_equal(buf, want)
    with pytest.raises(ValueError, match="out: shape"):
        brownian_increments(gens(), 7, 2, 1e-3, out=np.empty((3, 6, 2)))
