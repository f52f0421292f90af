"""Counter-based normals of the kernel: known-answer vectors, statistics, independence.

Statistical tolerances are 5 standard errors of the statistic under the null (a false
failure has probability below 1e-6 per check); the draws are deterministic, so each
check either always passes or always fails for this code.
"""

import math

import numba as nb
import numpy as np
import pytest

from fuzzybct._kernel.rng import (fill_normals, grid_normals, normal, normal_pair,
                                  normal_pair_lanes, path_keys, philox4x32, sincos_2pi)

U = np.uint64
N = 1_000_000


def test_philox_known_answers():
    # Known-answer vectors of Philox4x32-10 published with Random123 (kat_vectors).
    F = 0xFFFFFFFF
    cases = [
        ((0, 0, 0, 0, 0, 0), (0x6627E8D5, 0xE169C58D, 0xBC57AC4C, 0x9B00DBD8)),
        ((F, F, F, F, F, F), (0x408F276D, 0x41C83B0E, 0xA20BC7C6, 0x6D5451FD)),
        ((0x243F6A88, 0x85A308D3, 0x13198A2E, 0x03707344, 0xA4093822, 0x299F31D0),
         (0xD16CFE09, 0x94FDCCEB, 0x5001E420, 0x24126EA1)),
    ]
    for args, want in cases:
        got = philox4x32(*[U(a) for a in args])
        assert [int(g) for g in got] == list(want)


def test_path_keys_match_seedsequence_spawn():
    keys = path_keys(12345, 5)
    children = np.random.SeedSequence(12345).spawn(5)
    for p in range(5):
        assert np.array_equal(keys[p], children[p].generate_state(2, np.uint64))
    # a chunk is keyed without the paths before it
    assert np.array_equal(path_keys(12345, 3, 5), keys[3:5])


def test_path_keys_reject_bad_input():
    with pytest.raises(ValueError, match="seed"):
        path_keys(-1, 2)
    with pytest.raises(ValueError, match="start <= stop"):
        path_keys(0, 3, 1)


def _draws(keys, stream=0, counter0=0, n=N):
    out = np.empty((n, keys.shape[0]))
    fill_normals(keys, U(stream), U(counter0), out)
    return out


def _ks_normal(x):
    x = np.sort(x)
    n = x.size
    cdf = 0.5 * (1.0 + np.vectorize(math.erf)(x / math.sqrt(2.0)))
    i = np.arange(1, n + 1)
    return max(np.max(i / n - cdf), np.max(cdf - (i - 1) / n))


def test_moments_and_ks_on_a_million_draws():
    z = _draws(path_keys(2026, 1))[:, 0]
    n = z.size
    assert abs(z.mean()) < 5 / math.sqrt(n)                       # SE of the mean 1/sqrt(n)
    assert abs(z.var() - 1.0) < 5 * math.sqrt(2.0 / n)            # SE of the variance
    skew = np.mean(z ** 3)
    kurt = np.mean(z ** 4)
    assert abs(skew) < 5 * math.sqrt(15.0 / n)                    # Var(z^3) = 15
    assert abs(kurt - 3.0) < 5 * math.sqrt(96.0 / n)              # Var(z^4) = 105 - 9 = 96
    # Kolmogorov-Smirnov: sqrt(n) D < 1.95 is the 0.1 % critical value
    assert math.sqrt(n) * _ks_normal(z[:200_000]) < 1.95


def _corr(a, b):
    a = a - a.mean()
    b = b - b.mean()
    return float(np.dot(a, b) / math.sqrt(np.dot(a, a) * np.dot(b, b)))


def test_independence_across_keys_counters_streams_and_pair_halves():
    keys = path_keys(99, 2)
    z = _draws(keys)                                    # (N, 2): two paths, same counters
    bound = 5 / math.sqrt(N)                            # SE of a correlation under independence
    assert abs(_corr(z[:, 0], z[:, 1])) < bound                      # across keys
    assert abs(_corr(z[:-1, 0], z[1:, 0])) < bound                   # lag 1 (inside pairs and across)
    assert abs(_corr(z[:-2, 0], z[2:, 0])) < bound                   # next counter, same half
    assert abs(_corr(z[0::2, 0], z[1::2, 0])) < 5 / math.sqrt(N / 2)  # the two halves of a pair
    # dependence beyond linear: squares of the two halves of a pair (Box-Muller shares u1)
    assert abs(_corr(z[0::2, 0] ** 2, z[1::2, 0] ** 2)) < 5 / math.sqrt(N / 2)
    other = _draws(keys[:1], stream=1)[:, 0]
    assert abs(_corr(z[:, 0], other)) < bound                        # across streams
    # neighbouring seeds
    z2 = _draws(path_keys(100, 1))[:, 0]
    assert abs(_corr(z[:, 0], z2)) < bound


def test_pure_function_of_key_stream_counter():
    keys = path_keys(3, 4)
    a = _draws(keys, stream=7, counter0=1000, n=64)
    # the same values one at a time, in another order
    for j in reversed(range(64)):
        for l in range(4):
            z0, z1 = normal_pair(keys[l, 0], keys[l, 1], U(7), U(1000 + j // 2))
            assert a[j, l] == (z0 if j % 2 == 0 else z1)
    assert normal(keys[0, 0], keys[0, 1], U(7), U(1000)) == a[0, 0]
    # a block of lanes gives what single lanes give
    for l in range(4):
        assert np.array_equal(_draws(keys[l:l + 1], 7, 1000, 64)[:, 0], a[:, l])


@nb.njit
def _sincos_many(u, s, c):
    for i in range(u.shape[0]):
        s[i], c[i] = sincos_2pi(u[i])


def test_sincos_2pi_against_libm():
    rng = np.random.default_rng(5)
    u = np.concatenate([rng.uniform(0.0, 1.0, 200_000), np.arange(0, 4097) / 4096.0,
                        [1e-300, 0.125 - 1e-17, 0.875 + 1e-16, 1.0 - 2.0 ** -53]])
    s = np.empty_like(u)
    c = np.empty_like(u)
    _sincos_many(u, s, c)
    # absolute error (the values are in [-1, 1]; 2 pi u itself is rounded, ~4.4e-16 at u ~ 1)
    assert np.max(np.abs(s - np.sin(2 * np.pi * u))) < 2e-15
    assert np.max(np.abs(c - np.cos(2 * np.pi * u))) < 2e-15
    assert s[-4] == pytest.approx(2 * np.pi * 1e-300, rel=1e-15)


@nb.njit
def _pairs(keys, stream, n, fast):
    out = np.empty((n, keys.shape[0], 2))
    for j in range(n):
        for l in range(keys.shape[0]):
            if fast:
                out[j, l, 0], out[j, l, 1] = normal_pair_lanes(keys[l, 0], keys[l, 1], stream,
                                                               np.uint64(j))
            else:
                out[j, l, 0], out[j, l, 1] = normal_pair(keys[l, 0], keys[l, 1], stream,
                                                         np.uint64(j))
    return out


def test_vectorisable_normals_are_the_libm_normals_to_rounding():
    keys = path_keys(11, 8)
    a = _pairs(keys, U(3), 20_000, True)
    b = _pairs(keys, U(3), 20_000, False)
    # same Philox words and uniforms; only log, sin and cos are evaluated differently
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-14 * np.maximum(1.0, np.abs(b)).max())


def _grid(keys, k0, n, R, sub=1):
    z = np.zeros((R + R % 2, keys.shape[0]))
    out = np.empty((n, R, keys.shape[0]))
    k0w, k1w = keys[:, 0].copy(), keys[:, 1].copy()
    for k in range(n):
        grid_normals(k0w, k1w, k0 + k, sub, 1.0 / np.sqrt(sub), z)
        out[k] = z[:R]
    return out


def test_grid_normals_moments_independence_and_purity():
    keys = path_keys(2027, 4)
    z = _grid(keys, 0, 250_000, 3)                 # (steps, columns, lanes)
    x = z[:, 0, 0]
    n = x.size
    assert abs(x.mean()) < 5 / math.sqrt(n)
    assert abs(x.var() - 1.0) < 5 * math.sqrt(2.0 / n)
    assert abs(np.mean(x ** 3)) < 5 * math.sqrt(15.0 / n)
    assert abs(np.mean(x ** 4) - 3.0) < 5 * math.sqrt(96.0 / n)
    assert math.sqrt(n) * _ks_normal(x[:200_000]) < 1.95
    bound = 5 / math.sqrt(n)
    assert abs(_corr(z[:, 0, 0], z[:, 1, 0])) < bound     # the two halves of a pair
    assert abs(_corr(z[:, 0, 0] ** 2, z[:, 1, 0] ** 2)) < bound
    assert abs(_corr(z[:, 0, 0], z[:, 2, 0])) < bound     # across column pairs (streams)
    assert abs(_corr(z[:, 0, 0], z[:, 0, 1])) < bound     # across paths
    assert abs(_corr(z[:-1, 0, 0], z[1:, 0, 0])) < bound  # across steps
    # a pure function of (key, column, step): any window, any subset of lanes
    np.testing.assert_array_equal(_grid(keys[2:3], 1000, 50, 3)[:, :, 0], z[1000:1050, :, 2])
    # the third column is the first half of the second pair, whatever R is
    np.testing.assert_array_equal(_grid(keys, 0, 20, 4)[:, :3], z[:20])
