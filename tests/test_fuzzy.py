"""Tests of fuzzybct.fuzzy: the Gaussian fuzzy basis of eq. (8) (ruling R5)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from numpy.testing import assert_allclose
from scipy.special import logsumexp

from fuzzybct.errors import ScenarioError
from fuzzybct.fuzzy import (
    CENTERS_DIFFUSION,
    CENTERS_DRIFT,
    GaussianBasis,
    basis_norm_sq,
    basis_norm_sq_from_sums,
)

HYP = settings(max_examples=50, deadline=None)
BASES = [GaussianBasis(CENTERS_DRIFT), GaussianBasis(CENTERS_DIFFUSION)]


def direct(X, centers, width):
    """Eq. (8) literally: product of memberships over the inputs / sum over rules."""
    X = np.asarray(X, dtype=float)
    c = np.asarray(centers, dtype=float)
    memb = np.exp(-(X[..., None, :] - c[:, None]) ** 2 / (2.0 * width ** 2))  # (..., P, d)
    prod = np.prod(memb, axis=-1)
    return prod / np.sum(prod, axis=-1, keepdims=True)


def lse_reference(X, centers, width):
    """Log-sum-exp of the full exponent -sum_j (x_j - c_r)^2 / (2 w^2)."""
    X = np.asarray(X, dtype=float)
    c = np.asarray(centers, dtype=float)
    logw = -np.sum((X[..., None, :] - c[:, None]) ** 2, axis=-1) / (2.0 * width ** 2)
    return np.exp(logw - logsumexp(logw, axis=-1, keepdims=True))


def test_centre_sets_of_section_vi():
    assert CENTERS_DRIFT == (-1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5)
    assert CENTERS_DIFFUSION == (-2.0, -1.5, -0.5, 0.0, 0.5, 1.5, 2.0)
    b = GaussianBasis(CENTERS_DRIFT)
    assert b.n_rules == 7 and b.width == 1.0 and b.inv2w2 == 0.5


# ---------------------------------------------------------------- values

small_inputs = st.integers(1, 4).flatmap(
    lambda d: hnp.arrays(np.float64, st.tuples(st.integers(1, 5), st.just(d)),
                         elements=st.floats(-3.0, 3.0)))


@HYP
@given(small_inputs, st.sampled_from([0, 1]), st.floats(0.5, 2.0))
def test_agrees_with_direct_product_formula(X, which, width):
    # exponents are at most 4 * 4.5^2 / (2 * 0.25) = 162: the product does not
    # underflow, and both ways carry a relative error of ~d * 162 * eps ~ 1e-13
    centers = (CENTERS_DRIFT, CENTERS_DIFFUSION)[which]
    b = GaussianBasis(centers, width)
    assert_allclose(b(X), direct(X, centers, width), rtol=1e-11, atol=0.0)


@HYP
@given(hnp.arrays(np.float64, st.tuples(st.integers(1, 4), st.integers(5, 60)),
                  elements=st.floats(-6.0, 6.0)))
def test_agrees_with_logsumexp_reference(X):
    # reference: log-weights from sum_j (x_j - c)^2 (up to 60 * 7.5^2 / 2 = 1.7e3,
    # rounded to ~1e-12 absolute); Phi's relative error is that absolute error
    for b in BASES:
        ref = lse_reference(X, b.centers, b.width)
        phi = b(X)
        keep = ref > 1e-250
        assert_allclose(phi[keep], ref[keep], rtol=1e-9)
        assert np.all(phi[~keep] < 1e-240)


@HYP
@given(hnp.arrays(np.float64, st.tuples(st.integers(1, 3), st.integers(1, 40)),
                  elements=st.floats(-1e6, 1e6)))
def test_partition_of_unity(X):
    for b in BASES:
        phi = b(X)
        assert phi.shape == X.shape[:-1] + (7,)
        assert np.all(phi >= 0.0)
        assert_allclose(phi.sum(axis=-1), 1.0, rtol=0, atol=8 * np.finfo(float).eps)


@pytest.mark.parametrize("scale", [1.0, 1e6, 1e150, 1e306])   # 500 * 1e306 overflows
def test_no_nan_in_500_dimensions(scale):
    rng = np.random.default_rng(7)
    X = scale * rng.standard_normal((20, 500))
    X[0] = scale
    X[1] = -scale
    for b in BASES:
        phi = b(X)
        assert np.all(np.isfinite(phi))
        assert_allclose(phi.sum(axis=-1), 1.0, atol=1e-15)
        assert np.all(np.isfinite(b.norm(X, 4.0 / 3.0)))
        if scale > 1.0:
            # far outside the centres the nearest (extreme) centre takes all
            assert phi[0, -1] == 1.0 and phi[1, 0] == 1.0
        for x in X:
            assert np.isfinite(basis_norm_sq(x, b.centers_array, b.inv2w2, np.empty(0)))


def test_huge_inputs_with_zero_mean_keep_precision():
    # x = +-1e6 alternating in 500 dimensions: the mean is exactly 0, so
    # Phi_r is proportional to exp(-500 c_r^2 / 2) (the common sum of squares
    # 5e14 cancels). A log-weight formed as -sum (x_j - c)^2 / 2 would lose
    # ~0.06 to rounding of the 2.5e14-sized sums and miss this by several %.
    x = np.tile([1e6, -1e6], 250)
    for b in BASES:
        c = np.asarray(b.centers)
        w = np.exp(-500 * c ** 2 / 2.0)
        expect = w / w.sum()
        assert_allclose(b(x), expect, rtol=1e-12, atol=1e-300)
        assert basis_norm_sq(x, b.centers_array, b.inv2w2, np.empty(0)) == \
            pytest.approx(np.sum(expect ** 2), rel=1e-12)


def test_batch_shapes_and_scalar_refused():
    b = BASES[0]
    X = np.zeros((2, 3, 4))
    assert b(X).shape == (2, 3, 7)
    assert b.norm(X, 2).shape == (2, 3)
    assert isinstance(b.norm(np.zeros(4), 2), float)
    # d = 0: the empty product, every rule has weight 1
    assert_allclose(b(np.zeros((3, 0))), 1.0 / 7.0)
    with pytest.raises(ValueError):
        b(1.0)
    assert np.all(np.isnan(b(np.array([np.nan, 0.0]))))


@HYP
@given(hnp.arrays(np.float64, st.tuples(st.integers(1, 4), st.integers(1, 12)),
                  elements=st.floats(-4.0, 4.0)),
       st.sampled_from([2.0, 4.0 / 3.0, 1.0]))
def test_norm_is_euclidean_norm_to_power(X, power):
    b = BASES[1]
    expect = np.linalg.norm(b(X), axis=-1) ** power
    assert_allclose(b.norm(X, power), expect, rtol=1e-13)
    # Cauchy-Schwarz: 1/P <= ||Phi||^2 <= 1
    n2 = b.norm(X, 2.0)
    assert np.all(n2 >= 1.0 / 7.0 - 1e-15) and np.all(n2 <= 1.0 + 1e-15)


# ---------------------------------------------------------------- compiled kernels

@HYP
@given(hnp.arrays(np.float64, st.integers(1, 50), elements=st.floats(-5.0, 5.0)),
       st.sampled_from([0, 1]), st.floats(0.3, 3.0))
def test_kernel_agrees_with_class(x, which, width):
    # the class sums with numpy (pairwise), the kernel sequentially: the
    # means differ by a few ulp, which moves ||Phi||^2 by < 1e-13 here
    b = GaussianBasis((CENTERS_DRIFT, CENTERS_DIFFUSION)[which], width)
    c = b.centers_array
    work = np.full(7, -1.0)
    got = basis_norm_sq(x, c, b.inv2w2, work)
    assert got == pytest.approx(b.norm(x, 2.0), rel=1e-12)
    # each value is exp of a log-weight ``-d (m - c)^2 / (2 w^2)`` rounded to a few ulps
    # of its own size: far out in the tails (|log| ~ 650, values ~ 1e-286) that alone
    # is ~1e-13 relative, so the bound grows with |log Phi_r| there
    want = b(x)
    tol = (1e-12 + 16 * np.finfo(float).eps * np.abs(np.log(np.maximum(want, 1e-300)))) * want
    assert np.all(np.abs(work - want) <= tol + 1e-300), (work, want)
    s1, s2 = float(np.sum(x)), float(np.sum(x * x))
    from_sums = basis_norm_sq_from_sums(s1, s2, x.size, c, b.inv2w2)
    assert from_sums == pytest.approx(got, rel=1e-12)
    # S2 cancels exactly: a drifted S2 changes nothing
    assert basis_norm_sq_from_sums(s1, 1e3 * s2 + 7.0, x.size, c, b.inv2w2) == from_sums


@HYP
@given(hnp.arrays(np.float64, st.integers(1, 30), elements=st.floats(-1e300, 1e300)))
def test_kernel_never_nan_for_finite_input(x):
    for b in BASES:
        work = np.empty(7)
        v = basis_norm_sq(x, b.centers_array, b.inv2w2, work)
        assert 1.0 / 7.0 - 1e-15 <= v <= 1.0 + 1e-15
        assert np.all(np.isfinite(work)) and abs(work.sum() - 1.0) < 1e-14
        assert np.all(np.isfinite(b(x)))


def test_kernel_edge_cases():
    b = BASES[0]
    c = b.centers_array
    work = np.empty(7)
    assert basis_norm_sq(np.empty(0), c, b.inv2w2, work) == pytest.approx(1.0 / 7.0)
    assert_allclose(work, 1.0 / 7.0)
    assert basis_norm_sq_from_sums(0.0, 0.0, 0, c, b.inv2w2) == pytest.approx(1.0 / 7.0)
    assert np.isnan(basis_norm_sq(np.array([np.nan, 1.0]), c, b.inv2w2, work))
    assert np.all(np.isnan(work))
    # a single rule: Phi = 1
    one = GaussianBasis((0.3,))
    assert basis_norm_sq(np.array([5.0, -2.0]), one.centers_array, one.inv2w2, work) == 1.0
    # x exactly at a centre in one dimension, d = 1: matches the 1-D Gaussian
    x = np.array([0.5])
    w = np.exp(-(0.5 - c) ** 2 / 2.0)
    assert basis_norm_sq(x, c, b.inv2w2, work) == pytest.approx(np.sum(w ** 2) / np.sum(w) ** 2,
                                                                rel=1e-14)


# ---------------------------------------------------------------- refusals

@pytest.mark.parametrize("centers,width,field,value", [
    ((), 1.0, "fuzzy.centers", ()),
    ((0.0, float("nan")), 1.0, "fuzzy.centers", (0.0, float("nan"))),
    ((0.0, float("inf")), 1.0, "fuzzy.centers", (0.0, float("inf"))),
    (((0.0, 1.0), (2.0, 3.0)), 1.0, "fuzzy.centers", ((0.0, 1.0), (2.0, 3.0))),
    (("a", "b"), 1.0, "fuzzy.centers", ("a", "b")),
    (CENTERS_DRIFT, 0.0, "fuzzy.width", 0.0),
    (CENTERS_DRIFT, -1.0, "fuzzy.width", -1.0),
    (CENTERS_DRIFT, float("nan"), "fuzzy.width", float("nan")),
    (CENTERS_DRIFT, float("inf"), "fuzzy.width", float("inf")),
    (CENTERS_DRIFT, 1e-200, "fuzzy.width", 1e-200),
    (CENTERS_DRIFT, 1e-155, "fuzzy.width", 1e-155),   # 1/(2 w^2) = inf
    (CENTERS_DRIFT, "1", "fuzzy.width", "1"),
])
def test_refusals_name_field_and_value(centers, width, field, value):
    with pytest.raises(ScenarioError) as info:
        GaussianBasis(centers, width)
    err = info.value
    assert err.field == field
    assert f"{field} = {value!r}" in str(err)


def test_frozen_and_docstring():
    b = GaussianBasis([0.0, 1.0])
    assert b.centers == (0.0, 1.0)
    with pytest.raises(AttributeError):
        b.width = 2.0
    assert "Eq. (8)" in GaussianBasis.__doc__
    assert "Eq. (8)" in basis_norm_sq.__doc__


def test_halfgrid_polynomial_norms_match_eq8_and_the_kernel():
    """The half-grid form Q(G^2) / P(G)^2 (controller.halfgrid_norm_sq, the kernel's
    _norms) against eq. (8) written out, over the whole range where it is used."""
    from fuzzybct._kernel.fastmath import fexp
    from fuzzybct._kernel.rhs import norms_of, scratch
    from fuzzybct.config import load_scenario
    from fuzzybct.controller import HALFGRID_LOG_LIMIT, halfgrid_norm_sq
    from fuzzybct.simulation import _kernel_model

    _, m = _kernel_model(load_scenario("numerical"), noise_scale=1.0, mu_clip=1.0)
    assert m.halfgrid == 1
    rng = np.random.default_rng(8)
    L = 512
    for d in range(1, m.k1tab.shape[0]):
        # inputs x (d,) whose sum covers |S1| / (2 w^2) * hmax up to the limit
        smax = HALFGRID_LOG_LIMIT / (m.hmax * m.inv2w2)
        s1 = rng.uniform(-0.999, 0.999, L) * smax
        X = rng.normal(size=(L, d))
        X += ((s1 - X.sum(axis=1)) / d)[:, None]
        o1, o2 = np.zeros(L), np.zeros(L)
        tmp = scratch(m, L)[0]
        norms_of(m, X.sum(axis=1), d, True, True, o1, o2, tmp)
        for which, (cent, out) in enumerate(((m.c1, o1), (m.c2, o2))):
            want = np.array([np.sum(direct(x, cent, 1.0 / np.sqrt(2 * m.inv2w2)) ** 2)
                             for x in X])
            hs, tab = (m.h1, m.k1tab) if which == 0 else (m.h2, m.k2tab)
            ref = np.array([halfgrid_norm_sq(np.exp(m.inv2w2 * v), tab[d], hs)
                            for v in X.sum(axis=1)])
            assert_allclose(ref, want, rtol=1e-12)
            assert_allclose(out, want, rtol=1e-12)
            # bit for bit with the kernel at the kernel's G
            same = np.array([halfgrid_norm_sq(fexp(m.inv2w2 * v), tab[d], hs)
                             for v in X.sum(axis=1)])
            np.testing.assert_array_equal(out, same)
