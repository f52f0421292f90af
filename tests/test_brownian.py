"""The virtual Brownian tree: variance of increments, bridge consistency, determinism.

Variance checks: the sample variance of n independent N(0, v) values has standard error
v sqrt(2 / n); bounds are 5 standard errors (false-failure probability below 1e-6).
"""

import math

import numpy as np

from fuzzybct._kernel.brownian import (LEAF, grid_increments, increments, new_walker,
                                       value_at, walker_init, walker_value)
from fuzzybct._kernel.rng import path_keys

P = 20_000   # paths for the statistical checks


def _walker(keys, R=1):
    w = new_walker(R, keys.shape[0])
    walker_init(keys, *w)
    return w


def _incs(keys, ta, tb, r=0, R=1):
    L = keys.shape[0]
    w = _walker(keys, R)
    dW = np.empty((R, L))
    increments(keys, np.full(L, ta), np.full(L, tb), np.ones(L, np.uint8), *w, dW)
    return dW[r]


def test_increment_variance_dyadic_and_off_grid():
    keys = path_keys(11, P)
    for ta, tb in [(0.0, 1.0), (0.5, 0.5 + 2.0 ** -17), (0.3, 0.3 + 1e-5), (1.234567, 1.3),
                   (7.0, 19.0), (0.0, 1e-7)]:
        d = _incs(keys, ta, tb)
        v = tb - ta
        assert abs(d.mean()) < 5 * math.sqrt(v / P)
        assert abs(d.var() / v - 1.0) < 5 * math.sqrt(2.0 / P), (ta, tb)


def test_disjoint_increments_uncorrelated_and_columns_independent():
    keys = path_keys(12, P)
    L = P
    w = _walker(keys, R=2)
    d1 = np.empty((2, L))
    d2 = np.empty((2, L))
    one = np.ones(L, np.uint8)
    increments(keys, np.full(L, 0.1), np.full(L, 0.1 + 3e-5), one, *w, d1)
    increments(keys, np.full(L, 0.1 + 3e-5), np.full(L, 0.1 + 7e-5), one, *w, d2)
    for a, b in [(d1[0], d2[0]), (d1[0], d1[1]), (d1[1], d2[1])]:
        c = np.corrcoef(a, b)[0, 1]
        assert abs(c) < 5 / math.sqrt(P)


def test_refined_increments_add_up_to_the_coarse_one():
    keys = path_keys(5, 8)
    ta, tb = 0.37, 0.37 + 1e-3
    coarse = _incs(keys, ta, tb)
    w = _walker(keys)
    for n in (2, 7, 64, 1000):
        ts = np.linspace(ta, tb, n + 1)
        ts[-1] = tb
        tot = np.zeros(8)
        dW = np.empty((1, 8))
        for k in range(n):
            increments(keys, np.full(8, ts[k]), np.full(8, ts[k + 1]), np.ones(8, np.uint8),
                       *w, dW)
            tot += dW[0]
        # a telescoping sum of the same values: rounding only (values are O(1), 1e-13 bound)
        assert np.max(np.abs(tot - coarse)) < 1e-13


def test_values_do_not_depend_on_query_order_or_block():
    keys = path_keys(8, 6)
    rng = np.random.default_rng(0)
    ts = np.concatenate([rng.uniform(0, 20, 200), np.arange(0, 3, 2.0 ** -6)])
    fresh = np.array([value_at(keys, 1, t) for t in ts])                 # one walker per query
    w = _walker(keys, R=2)
    for order in (np.arange(ts.size), rng.permutation(ts.size)):
        got = np.array([[walker_value(keys, 1, l, ts[k], *w) for l in range(6)]
                        for k in order])
        assert np.array_equal(got, fresh[order])                        # bit-identical
    # a block of 2 lanes gives what the block of 6 gives
    sub = np.array([value_at(keys[2:4], 1, t) for t in ts])
    assert np.array_equal(sub, fresh[:, 2:4])


def test_fixed_grids_at_dt_and_dt_over_2_share_the_path():
    keys = path_keys(21, 4)
    dt = 2.0 ** -10
    w = _walker(keys, R=3)
    c = np.empty((64, 3, 4))
    grid_increments(keys, 0, dt, *w, c)
    f = np.empty((128, 3, 4))
    grid_increments(keys, 0, dt / 2, *w, f)
    assert np.max(np.abs(c - (f[0::2] + f[1::2]))) < 1e-14
    # non-dyadic step: same statement
    dt = 1e-4
    grid_increments(keys, 0, dt, *w, c)
    grid_increments(keys, 0, dt / 2, *w, f)
    assert np.max(np.abs(c - (f[0::2] + f[1::2]))) < 1e-14
    # and the grid agrees with point queries
    assert np.max(np.abs(np.cumsum(c[:, 2, 0]) - [value_at(keys[:1], 2, (k + 1) * dt)[0]
                                                  for k in range(64)])) < 1e-14


def test_leaf_is_tiny():
    assert LEAF == 2.0 ** -36
