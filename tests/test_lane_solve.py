"""The implicit schemes' lane kernels: the difference-Jacobian columns that reuse the
evaluation at the iterate, and the lane-wise LU factorisation and solve."""

import numpy as np
import pytest
from test_controller import _mixed_scenario

from fuzzybct._kernel import rhs
from fuzzybct._kernel.newton import lu_factor, lu_solve
from fuzzybct.config import load_scenario
from fuzzybct._kernel.layout import pack_arrays
from fuzzybct.simulation import _kernel_model


def _states(sc, L, seed):
    pk = pack_arrays(sc)
    rng = np.random.default_rng(seed)
    s = np.repeat(pk.s0.reshape(-1, 1), L, 1).astype(float)
    s = s + 0.05 * rng.standard_normal(s.shape) * (1.0 + np.abs(s))
    s[:, 0] = pk.s0          # one lane at the start itself (eta = 0: the sgn rows at 0)
    return np.ascontiguousarray(s)


@pytest.mark.parametrize("name", ["vehicles", "numerical", "mixed"])
def test_a_column_evaluation_that_reuses_the_iterate_is_the_full_evaluation(name):
    # a difference column perturbs one row of one block; what depends only on the
    # plant rows before it is read back (rhs_block_reuse), in the order the Jacobian
    # takes its columns (last row first, each row perturbed once or twice, then restored):
    # every output must be the full evaluation's at the perturbed state, bit for bit
    sc = _mixed_scenario() if name == "mixed" else load_scenario(name)
    _, m = _kernel_model(sc, noise_scale=1.0, mu_clip=1.0)
    L = 6
    s = _states(sc, L, seed=1)
    t = 0.1 + 0.01 * np.arange(L)               # lanes at their own times
    lmax = int(np.max(np.diff(m.boff)))
    kept, fresh = rhs.block_scratch(m, L), rhs.block_scratch(m, L)

    def buffers():
        return (np.zeros((lmax, L)), np.zeros((lmax, m.rmax, L)), np.zeros((m.n_out, L)),
                np.zeros(L, np.int64))

    compared = 0
    for i in range(m.N):
        nb = int(m.boff[i + 1] - m.boff[i])
        fb, gb, out, st = buffers()
        rhs.rhs_block_cached(m, i, t, s, fb, gb, out, st, kept)
        for q in range(nb - 1, -1, -1):
            row = m.boff[i] + q
            for d in (1e-6, 2e-6, -1e-6):
                sq = s.copy()
                sq[row] += d * np.maximum(1.0, np.abs(s[row]))
                got, want = buffers(), buffers()
                rhs.rhs_block_reuse(m, i, t, sq, *got, kept, q)
                rhs.rhs_block_cached(m, i, t, sq, *want, fresh)
                for a, b, what in zip(got, want, ("f", "g", "out", "status")):
                    if what == "out":
                        continue    # rows of other quantities are scratch for the columns
                    assert np.array_equal(a, b), (name, i, q, d, what)
                compared += 1
    assert compared > 20
    # a full evaluation on the scratch that served the columns reads nothing they left
    # there: the same as on the other scratch
    fb0, gb0, out0, st0 = buffers()
    rhs.rhs_block_cached(m, 0, t, s, fb0, gb0, out0, st0, fresh)
    fb1, gb1, out1, st1 = buffers()
    rhs.rhs_block_cached(m, 0, t, s, fb1, gb1, out1, st1, kept)
    assert np.array_equal(fb0, fb1) and np.array_equal(gb0, gb1)


def _textbook_lu(A, n):
    """Partial pivoting, one matrix: the first largest |a_rk| as pivot, l_rk = a_rk / a_kk,
    a_rc -= l_rk a_kc, row by row (plain Python floats)."""
    A = [list(map(float, r)) for r in A[:n, :n]]
    piv, ok = [], True
    for k in range(n):
        p, best = k, abs(A[k][k])
        for r in range(k + 1, n):
            if abs(A[r][k]) > best:
                p, best = r, abs(A[r][k])
        piv.append(p)
        ok = ok and 0.0 < best < np.inf
        A[k], A[p] = A[p], A[k]
        for r in range(k + 1, n):
            f = A[r][k] / A[k][k] if A[k][k] != 0.0 else 0.0
            A[r][k] = f
            for c in range(k + 1, n):
                A[r][c] -= f * A[k][c]
    return np.array(A), np.array(piv), ok


def test_lane_lu_is_each_lanes_textbook_elimination():
    rng = np.random.default_rng(4)
    n, L = 7, 11
    A = rng.standard_normal((n, n, L))
    A[:, :, 2] += 50.0 * np.eye(n)             # no row swap at all
    A[:, :, 5] = 0.0                           # singular
    A[3, 3, 7] = np.nan                        # not finite
    mask = np.ones(L, np.uint8)
    mask[9] = 0                                # left as it was, pivots included
    LU = np.ascontiguousarray(A.copy())
    piv = np.full((n, L), -3, np.int64)
    ok = np.full(L, 7, np.uint8)
    lu_factor(LU, piv, ok, n, mask)
    for l in range(L):
        if not mask[l]:
            assert np.array_equal(LU[:, :, l], A[:, :, l]) and np.all(piv[:, l] == -3)
            assert ok[l] == 7
            continue
        want, wpiv, wok = _textbook_lu(A[:, :, l], n)
        assert np.array_equal(LU[:, :, l], want, equal_nan=True), l
        assert np.array_equal(piv[:, l], wpiv) and bool(ok[l]) == wok, l
    assert list(ok[[5, 7]]) == [0, 0] and ok[0] == 1
    # the solve: A x = b for the regular lanes, the others untouched
    b = rng.standard_normal((n, L))
    x = b.copy()
    solve = ok.copy()
    solve[9] = 0
    lu_solve(LU, piv, n, x, solve)
    for l in range(L):
        if solve[l]:
            np.testing.assert_allclose(A[:, :, l] @ x[:, l], b[:, l], rtol=0, atol=1e-11)
        else:
            assert np.array_equal(x[:, l], b[:, l])
