"""Tests of fuzzybct.performance: Definition 3, Lemma 4, eqs. (12) and (15)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose, assert_array_equal

from fuzzybct.errors import ScenarioError
from fuzzybct.performance import (
    ClassicFTPF,
    ExponentialPPF,
    ImprovedFTPF,
    PerformanceFunction,
    PolynomialFTPF,
    beta,
    ftpf_eval,
    inverse_transform,
    performance_from_config,
    transform_error,
    xi,
)

EPS = np.finfo(float).eps
HYP = settings(max_examples=40, deadline=None)

# ---------------------------------------------------------------- strategies

levels = st.tuples(st.floats(1e-3, 10.0), st.floats(1e-3, 100.0)).map(
    lambda p: (p[0] + p[1], p[0]))                      # (sigma0, sigma_inf)
settling = st.floats(1e-3, 100.0)
rates = st.floats(1.0, 50.0)
powers = st.integers(1, 6)
decays = st.floats(1e-2, 20.0)


@st.composite
def ftpfs(draw):
    """Any performance function with a finite settling time."""
    s0, sinf = draw(levels)
    ts = draw(settling)
    which = draw(st.sampled_from(["improved", "classic", "polynomial"]))
    if which == "improved":
        return ImprovedFTPF(s0, sinf, draw(rates), ts)
    if which == "classic":
        return ClassicFTPF(s0, sinf, ts)
    return PolynomialFTPF(s0, sinf, ts, draw(powers))


@st.composite
def any_pf(draw):
    if draw(st.booleans()):
        return draw(ftpfs())
    s0, sinf = draw(levels)
    return ExponentialPPF(s0, sinf, draw(decays))


def local_scale(pf: PerformanceFunction, t: float) -> float:
    """Time over which the derivatives of `pf` change by O(1) near `t`."""
    if isinstance(pf, ExponentialPPF):
        return 1.0 / pf.decay
    u = pf.settling_time - t
    if isinstance(pf, PolynomialFTPF):
        return u / pf.power
    # exp(-s), s = k t/u: ds/dt = k Ts / u^2; the powers of 1/u vary over u
    return min(u, u * u / (pf.rate * pf.settling_time))


def log_size(pf: PerformanceFunction, t: float) -> float:
    """|argument of exp| in the evaluation, which scales its rounding error."""
    if isinstance(pf, ExponentialPPF):
        return pf.decay * t
    if isinstance(pf, PolynomialFTPF):
        return float(pf.power)
    return pf.rate * t / (pf.settling_time - t)


# ---------------------------------------------------------------- Definition 3

@HYP
@given(ftpfs())
def test_definition3_properties(pf):
    ts = pf.settling_time
    t = np.linspace(0.0, 1.5 * ts, 3001)
    t = np.union1d(t, [ts, np.nextafter(ts, 0.0), np.nextafter(ts, np.inf)])
    sig = pf(t)
    assert np.all(sig > 0.0)                                  # property 2
    assert np.all(np.diff(sig) <= 0.0)                        # non-increasing
    assert np.all(pf.derivative(t, 1) <= 0.0)                 # property 2
    assert np.all(sig[t >= ts] == pf.sigma_inf)               # property 4, exactly
    assert pf(0.0) == pf.sigma0                               # exactly
    assert pf(ts) == pf.sigma_inf
    assert pf(10.0 * ts + 1e3) == pf.sigma_inf


@HYP
@given(levels, decays)
def test_exponential_ppf_never_settles(lv, lam):
    pf = ExponentialPPF(*lv, lam)
    assert pf.settling_time is None
    assert pf(0.0) == pf.sigma0
    t = np.linspace(0.0, 5.0 / lam, 500)   # exp(-l t) >= exp(-5): not yet sinf
    sig = pf(t)
    assert np.all(np.diff(sig) < 0.0)
    assert np.all(sig > pf.sigma_inf)


def test_scalar_and_array_calls():
    pf = ImprovedFTPF(1.05, 0.05, 4.0, 0.8)
    assert isinstance(pf(0.3), float)
    assert isinstance(pf.derivative(0.3, 2), float)
    out = pf(np.zeros((2, 3)))
    assert out.shape == (2, 3) and np.all(out == 1.05)
    assert math.isnan(pf(float("nan")))
    assert pf(np.inf) == 0.05
    with pytest.raises(ValueError, match="order"):
        pf.derivative(0.1, -1)
    with pytest.raises(ValueError, match="order"):
        pf.derivative(0.1, 1.5)


def test_negative_time_is_the_smooth_extension():
    # documented: t < 0 evaluates the closed form; it exceeds sigma0 there
    pf = ImprovedFTPF(1.05, 0.05, 4.0, 0.8)
    t = -0.1
    assert pf(t) == pytest.approx(0.05 + 1.0 * math.exp(-4.0 * t / (0.8 - t)), rel=1e-14)
    assert pf(t) > pf.sigma0


# ---------------------------------------------------------------- derivatives

@settings(max_examples=60, deadline=None)
@given(any_pf(), st.floats(0.0, 0.85), st.integers(1, 4))
def test_derivatives_match_finite_differences(pf, frac, order):
    # Central difference of the analytic derivative of order n-1 against the
    # analytic derivative of order n. Step h = 1e-4 * (local time scale tau):
    # the truncation error is h^2/6 |f^(n+2)(eta)|, eta in [t-h, t+h]; over
    # 2h = 2e-4 tau the derivatives change by well under 1 %, so 10x the max
    # of |f^(n+2)| at the three points bounds it. The rounding error is
    # (error of f^(n-1)) / h, where f^(n-1) carries a relative error of a
    # few eps times (1 + |argument of exp|); 1e3 eps covers it.
    # A wrong coefficient gives an error of order |f^(n)| itself, far above
    # the 1e-9 |f^(n)| allowed for rounding in sums of terms of mixed sign.
    ts = pf.settling_time if pf.settling_time is not None else 1.0 / pf.decay
    t = frac * ts
    h = 1e-4 * local_scale(pf, t)
    tp, tm = t + h, t - h
    h_eff = 0.5 * (tp - tm)                    # exact step (Sterbenz)
    fd = (pf.derivative(tp, order - 1) - pf.derivative(tm, order - 1)) / (2.0 * h_eff)
    an = pf.derivative(t, order)
    pts = (tm, t, tp)
    m3 = max(abs(pf.derivative(x, order + 2)) for x in pts)
    m0 = max(abs(pf.derivative(x, order - 1)) for x in pts)
    tol = 10.0 * (h_eff ** 2 / 6.0 * m3 + 1e3 * EPS * (1.0 + log_size(pf, tp)) * m0 / h_eff)
    assert abs(fd - an) <= tol + 1e-9 * abs(an), (fd, an, tol)


def test_second_derivative_closed_form():
    # eq. (4) of the paper: sigma'' = A (alpha'' + alpha'^2) e^alpha with
    # alpha = k t/(t - Ts), alpha' = -k Ts/(t-Ts)^2, alpha'' = 2 k Ts/(t-Ts)^3
    s0, sinf, k, ts = 1.05, 0.05, 4.0, 0.8
    pf = ImprovedFTPF(s0, sinf, k, ts)
    for t in (0.0, 0.1, 0.4, 0.7):
        al = k * t / (t - ts)
        a1 = -k * ts / (t - ts) ** 2
        a2 = 2.0 * k * ts / (t - ts) ** 3
        assert pf.derivative(t, 1) == pytest.approx((s0 - sinf) * a1 * math.exp(al), rel=1e-13)
        assert pf.derivative(t, 2) == pytest.approx(
            (s0 - sinf) * (a2 + a1 * a1) * math.exp(al), rel=1e-13)


@pytest.mark.parametrize("ts", [1e-290, 1e-3, 0.8, 1e3])
@pytest.mark.parametrize("rate", [1.0, 4.0, 50.0])
def test_ftpf_derivatives_continuous_and_finite_at_settling_time(ts, rate):
    pf = ImprovedFTPF(1.05, 0.05, rate, ts)
    near = [ts - 1e-300, np.nextafter(ts, 0.0), ts * (1.0 - 1e-12), ts * (1.0 - 1e-6)]
    # (for Ts = 1e-290 the derivatives far from Ts are genuinely beyond the
    # float range, ~1e580: there only the points next to Ts are checked)
    approach = ts * (1.0 - np.logspace(-1 if ts > 1e-200 else -8, -16, 31))
    for order in (1, 2, 3, 4):
        assert pf.derivative(ts, order) == 0.0                 # exactly 0 at Ts
        assert np.all(pf.derivative(ts * np.array([1.0 + 1e-15, 2.0, 1e3]), order) == 0.0)
        vals = pf.derivative(np.array(near + list(approach)), order)
        assert np.all(np.isfinite(vals)), (order, vals)
        if order <= 3 and ts >= 1e-3:
            # Ts - 1e-6: exp(-k (Ts - 1e-6)/1e-6) is below 1e-400: tiny (0)
            assert abs(pf.derivative(ts - 1e-6, order)) <= 1e-200
        # the left limit is 0 (Lemma 4): the last points of the approach are 0
        assert np.all(vals[-5:] == 0.0)
    # ftpf_eval too
    for t in near:
        sig, dsig = ftpf_eval(pf.kind_id, pf.params, t)
        assert math.isfinite(sig) and math.isfinite(dsig)


def test_ftpf_huge_rate_near_settling_time():
    # rate = 1e300 is valid; next to Ts, s = k t/(Ts - t) overflows to inf and
    # every term of the derivative is exp(-inf): the result must be 0, not NaN
    pf = ImprovedFTPF(1.05, 0.05, 1e300, 0.8)
    t = np.array([np.nextafter(0.8, 0.0), 0.8 - 1e-10, 0.4])
    for order in range(5):
        vals = pf.derivative(t, order)
        assert np.all(np.isfinite(vals)), (order, vals)
        assert np.all(vals == (0.05 if order == 0 else 0.0))
    assert ftpf_eval(pf.kind_id, pf.params, float(t[0])) == (0.05, 0.0)


@pytest.mark.parametrize("rate", [1.0, 4.0, 50.0])
def test_ftpf_derivative_log_domain_at_tiny_settling_time(rate):
    # dsigma/dt(0) = -A k / Ts: 1e290-sized but finite; a naive
    # A * (k Ts) * (1/Ts)^2 overflows at (1/Ts)^2 = 1e580.
    ts = 1e-290
    pf = ImprovedFTPF(1.05, 0.05, rate, ts)
    assert pf.derivative(0.0, 1) == pytest.approx(-1.0 * rate / ts, rel=1e-12)
    assert ftpf_eval(pf.kind_id, pf.params, 0.0)[1] == pytest.approx(-rate / ts, rel=1e-12)


@HYP
@given(levels, settling, rates, st.integers(1, 3))
def test_ftpf_derivatives_continuous_random(lv, ts, rate, order):
    pf = ImprovedFTPF(*lv, rate, ts)
    assert pf.derivative(ts, order) == 0.0
    for t in (ts - 1e-300, np.nextafter(ts, 0.0), ts * (1 - 1e-9)):
        assert math.isfinite(pf.derivative(t, order))
    # approaching Ts the derivative dies out: at Ts (1 - 1e-3), s >= 999
    assert abs(pf.derivative(ts * (1 - 1e-3), order)) <= 1e-300


def test_polynomial_derivative_discontinuity_documented():
    pf = PolynomialFTPF(1.05, 0.05, 0.8, power=3)
    just_before = np.nextafter(0.8, 0.0)
    # orders < p tend to 0 at Ts
    for order in (1, 2):
        assert abs(pf.derivative(0.8 * (1 - 1e-6), order)) < 1e-5
        assert pf.derivative(0.8, order) == 0.0
    # order p is the constant A p! (-1/Ts)^p before Ts and 0 at/after Ts
    const = 1.0 * 6.0 * (-1.0 / 0.8) ** 3
    assert pf.derivative(just_before, 3) == pytest.approx(const, rel=1e-14)
    assert pf.derivative(0.1, 3) == pytest.approx(const, rel=1e-14)
    assert pf.derivative(0.8, 3) == 0.0
    assert pf.derivative(0.3, 4) == 0.0


# ---------------------------------------------------------------- settling time

@pytest.mark.parametrize("sigma0", [0.06, 1.05, 5.0, 100.0])
@pytest.mark.parametrize("rate", [1.0, 2.0, 4.0, 20.0, 50.0])
def test_settling_time_independent_of_parameters(sigma0, rate):
    ts, sinf = 0.8, 0.05
    pf = ImprovedFTPF(sigma0, sinf, rate, ts)
    assert pf(ts) == sinf
    assert pf(ts + 1e-12) == sinf
    gap = pf(ts - 1e-9) - sinf
    assert 0.0 <= gap <= 1e-300
    # and before that it has not yet settled (within Ts/10 it is clearly above)
    assert pf(0.9 * ts * 0.1) - sinf > 1e-3 * (sigma0 - sinf)


def test_classic_equals_improved_with_rate_one():
    c = ClassicFTPF(1.05, 0.05, 0.8)
    i = ImprovedFTPF(1.05, 0.05, 1.0, 0.8)
    t = np.linspace(0.0, 1.0, 1001)
    for order in range(4):
        assert_array_equal(c.derivative(t, order), i.derivative(t, order))
    assert c.rate == 1.0
    assert "inferred form of refs [25]-[28]" in c.label
    assert "inferred form of refs [25]-[28]" in ClassicFTPF.__doc__
    assert_array_equal(c.params[[0, 1, 2, 3]], [1.05, 0.05, 0.8, 1.0])


@HYP
@given(levels, settling, st.floats(1.5, 50.0))
def test_improved_funnel_below_classic(lv, ts, rate):
    # the paper's claim (Remark 1, Figs. 3-4): larger rate, tighter funnel
    imp = ImprovedFTPF(*lv, rate, ts)
    cls = ClassicFTPF(*lv, ts)
    t = np.linspace(0.0, ts, 2001)[1:-1]
    si, sc = imp(t), cls(t)
    assert np.all(si <= sc)
    resolvable = sc - cls.sigma_inf > 1e-250
    assert np.any(resolvable)
    assert np.all(si[resolvable] < sc[resolvable])


# ---------------------------------------------------------------- ftpf_eval

@settings(max_examples=60, deadline=None)
@given(any_pf())
def test_ftpf_eval_agrees_with_classes(pf):
    # same formulas in the same order: agreement to a few ulp
    horizon = pf.settling_time if pf.settling_time is not None else 3.0 / pf.decay
    t = np.concatenate([np.linspace(0.0, 1.2 * horizon, 61),
                        [horizon, np.nextafter(horizon, 0.0)]])
    sig = pf(t)
    dsig = pf.derivative(t, 1)
    for k, tk in enumerate(t):
        s, d = ftpf_eval(pf.kind_id, pf.params, float(tk))
        assert_allclose(s, sig[k], rtol=1e-12, atol=0.0)
        assert_allclose(d, dsig[k], rtol=1e-12, atol=0.0)


def test_ftpf_eval_kind_ids_and_params_layout():
    pfs = [ImprovedFTPF(2.0, 0.5, 3.0, 1.5), ClassicFTPF(2.0, 0.5, 1.5),
           PolynomialFTPF(2.0, 0.5, 1.5, 2), ExponentialPPF(2.0, 0.5, 0.7)]
    assert [p.kind_id for p in pfs] == [0, 1, 2, 3]
    shapes = [3.0, 1.0, 2.0, 0.7]
    for p, shape in zip(pfs, shapes):
        par = p.params
        assert par.dtype == np.float64 and par.shape == (5,)
        assert par[0] == 2.0 and par[1] == 0.5 and par[3] == shape
        assert par[1] + par[4] == par[0]        # no rounding tie here
        assert isinstance(p.label, str) and p.label
    assert [p.params[2] for p in pfs] == [1.5, 1.5, 1.5, np.inf]
    with pytest.raises(ValueError):
        ftpf_eval(7, pfs[0].params, 0.1)


def test_amplitude_makes_sigma0_exact_in_a_rounding_tie():
    # fl(sinf + fl(s0 - sinf)) != s0 here (a rounding tie); sigma(0) must still be s0
    # (no amplitude A at all has fl(sinf + A) == s0 here)
    s0, sinf = 1.0 + 2.0 ** -52, 2.0 ** -53
    assert sinf + (s0 - sinf) != s0
    for pf in (ImprovedFTPF(s0, sinf, 2.0, 1.0), PolynomialFTPF(s0, sinf, 1.0),
               ExponentialPPF(s0, sinf, 1.0)):
        assert pf(0.0) == s0
        assert ftpf_eval(pf.kind_id, pf.params, 0.0)[0] == s0
        sig = pf(np.linspace(0.0, 1.0, 101))
        assert np.all(np.diff(sig) <= 0.0) and sig[0] == s0


# ---------------------------------------------------------------- refusals

NAN, INF = float("nan"), float("inf")
OK = dict(sigma0=1.0, sigma_inf=0.1, rate=4, settling_time=1)   # a valid ImprovedFTPF


def _with(**kw):
    return {**OK, **kw}


REFUSALS = [
    (ImprovedFTPF, _with(sigma_inf=1.0), "performance.sigma_inf", 1.0),     # == sigma0
    (ImprovedFTPF, _with(sigma_inf=2.0), "performance.sigma_inf", 2.0),     # > sigma0
    (ImprovedFTPF, _with(sigma_inf=0.0), "performance.sigma_inf", 0.0),
    (ImprovedFTPF, _with(sigma_inf=-0.1), "performance.sigma_inf", -0.1),
    (ImprovedFTPF, _with(settling_time=0.0), "performance.settling_time", 0.0),
    (ImprovedFTPF, _with(settling_time=-2.0), "performance.settling_time", -2.0),
    (ImprovedFTPF, _with(settling_time=INF), "performance.settling_time", INF),
    (ImprovedFTPF, _with(rate=0.5), "performance.rate", 0.5),
    (ImprovedFTPF, _with(rate=0.0, allow_rate_below_one=True), "performance.rate", 0.0),
    (ImprovedFTPF, _with(sigma0=NAN), "performance.sigma0", NAN),
    (ImprovedFTPF, _with(sigma_inf=NAN), "performance.sigma_inf", NAN),
    (ImprovedFTPF, _with(rate=NAN), "performance.rate", NAN),
    (ImprovedFTPF, _with(settling_time=NAN), "performance.settling_time", NAN),
    (ImprovedFTPF, _with(sigma0="1.0"), "performance.sigma0", "1.0"),
    (ImprovedFTPF, _with(rate=True), "performance.rate", True),
    (ClassicFTPF, dict(sigma0=1.0, sigma_inf=0.1, settling_time=0), "performance.settling_time", 0),
    (ClassicFTPF, dict(sigma0=0.1, sigma_inf=0.1, settling_time=1), "performance.sigma_inf", 0.1),
    (PolynomialFTPF, dict(sigma0=1.0, sigma_inf=0.1, settling_time=1, power=2.5),
     "performance.power", 2.5),
    (PolynomialFTPF, dict(sigma0=1.0, sigma_inf=0.1, settling_time=1, power=0),
     "performance.power", 0),
    (ExponentialPPF, dict(sigma0=1.0, sigma_inf=0.1, decay=0.0), "performance.decay", 0.0),
    (ExponentialPPF, dict(sigma0=1.0, sigma_inf=0.1, decay=NAN), "performance.decay", NAN),
]


@pytest.mark.parametrize("cls,kwargs,field,value", REFUSALS)
def test_refusals_name_field_and_value(cls, kwargs, field, value):
    with pytest.raises(ScenarioError) as info:
        cls(**kwargs)
    err = info.value
    assert isinstance(err, ValueError)
    assert err.field == field
    assert f"{field} = {value!r}" in str(err)
    assert len(str(err)) > len(f"{field} = {value!r}: ")   # states a rule


def test_rate_below_one_accepted_behind_flag():
    pf = ImprovedFTPF(1.0, 0.1, 0.5, 1.0, allow_rate_below_one=True)
    assert pf.rate == 0.5
    assert pf(1.0) == 0.1 and pf(0.0) == 1.0


def test_performance_from_config():
    kw = dict(sigma0=1.05, sigma_inf=0.05)
    assert performance_from_config("improved", rate=4, settling_time=0.8, **kw) == \
        ImprovedFTPF(1.05, 0.05, 4.0, 0.8)
    assert isinstance(performance_from_config("classic", settling_time=0.8, **kw), ClassicFTPF)
    assert performance_from_config("polynomial", settling_time=0.8, **kw).power == 3
    assert isinstance(performance_from_config("exponential", decay=2.0, **kw), ExponentialPPF)
    with pytest.raises(ScenarioError, match=r"performance\.kind = 'tanh'"):
        performance_from_config("tanh", **kw)
    with pytest.raises(ScenarioError, match=r"performance\.settling_time = 1"):
        performance_from_config("exponential", decay=1.0, settling_time=1, **kw)
    with pytest.raises(ScenarioError, match=r"performance\.rate"):
        performance_from_config("improved", settling_time=0.8, **kw)
    with pytest.raises(ScenarioError, match=r"performance\.rate = 0\.5"):
        performance_from_config("improved", rate=0.5, settling_time=0.8, **kw)


def test_frozen():
    pf = ImprovedFTPF(1.05, 0.05, 4.0, 0.8)
    with pytest.raises(AttributeError):
        pf.rate = 2.0
    p = pf.params
    p[0] = 99.0
    assert pf.params[0] == 1.05


# ---------------------------------------------------------------- eqs. (12), (15)

ratios = st.floats(-1.0 + 1e-9, 1.0 - 1e-9)
sigmas = st.floats(1e-3, 10.0)


@HYP
@given(ratios, sigmas)
def test_transform_round_trip_and_mu(r, sigma):
    z = r * sigma
    assume_inside = abs(z) < sigma
    assert assume_inside
    e = transform_error(z, sigma)
    assert math.isfinite(e)
    # a few roundings (z/sigma, *pi/2, tan, arctan, *2/pi, *sigma); arctan
    # undoes tan's ill-conditioning near the boundary: 1e-12 relative is ample
    assert inverse_transform(e, sigma) == pytest.approx(z, rel=1e-12, abs=1e-300)
    assert (2.0 / np.pi) * math.atan(e) == pytest.approx(z / sigma, rel=1e-12, abs=1e-300)


def test_transform_nan_outside_funnel():
    sigma = np.array([1.0, 1.0, 1.0, 1.0, 1.0, 2.0, 0.5])
    z = np.array([1.0, -1.0, 1.5, -7.0, np.nan, 1.999, 0.4])
    e = transform_error(z, sigma)
    assert np.all(np.isnan(e[:5]))
    assert np.all(np.isfinite(e[5:]))
    assert math.isnan(transform_error(0.05, 0.05))
    assert transform_error(0.0, 0.05) == 0.0
    # broadcasting
    assert transform_error(np.zeros((2, 3)), 1.0).shape == (2, 3)


@HYP
@given(st.floats(-0.99, 0.99), sigmas)
def test_xi_is_derivative_of_transform(r, sigma):
    # central difference in z with h = 1e-5 * (distance to the boundary):
    # relative truncation ~ (h/delta)^2 = 1e-10, rounding ~ eps |e*| / h
    # relative to xi ~ |e*|/delta: 1e-11; 1e-7 is a safe bound for both.
    z = r * sigma
    delta = sigma - abs(z)
    h = 1e-5 * delta
    zp, zm = z + h, z - h
    fd = (transform_error(zp, sigma) - transform_error(zm, sigma)) / (zp - zm)
    assert xi(transform_error(z, sigma), sigma) == pytest.approx(fd, rel=1e-7)


def test_eq15_chain_rule_with_beta():
    # e*(t) = tan(pi z(t)/(2 sigma(t))) satisfies de*/dt = xi (dz/dt - beta)
    # (eq. (15) without noise). Central differences, h = 1e-6: truncation
    # h^2 |e*'''| ~ 1e-12 * O(100), rounding eps |e*|/h ~ 1e-10: rel 1e-6.
    pf = ImprovedFTPF(1.05, 0.05, 4.0, 0.8)

    def z(t):
        return 0.6 * pf(t) * np.sin(3.0 * t + 0.3)

    def dz(t):
        return 0.6 * (pf.derivative(t, 1) * np.sin(3.0 * t + 0.3)
                      + pf(t) * 3.0 * np.cos(3.0 * t + 0.3))

    h = 1e-6
    for t in (0.05, 0.2, 0.4, 0.6, 0.75, 1.2):
        e = transform_error(z(t), pf(t))
        fd = (transform_error(z(t + h), pf(t + h)) - transform_error(z(t - h), pf(t - h))) / (2 * h)
        rhs = xi(e, pf(t)) * (dz(t) - beta(e, pf.derivative(t, 1)))
        assert rhs == pytest.approx(fd, rel=1e-6, abs=1e-9)
    # beta vanishes after Ts (the funnel is constant)
    assert beta(3.0, pf.derivative(1.0, 1)) == 0.0


def test_docstrings_cite_equations():
    assert "Lemma 4" in ImprovedFTPF.__doc__
    assert "Eq. (12)" in transform_error.__doc__
    assert "Eq. (12)" in inverse_transform.__doc__
    assert "Eq. (15)" in xi.__doc__
    assert "Eq. (15)" in beta.__doc__
    import fuzzybct.performance as mod
    for name in mod.__all__:
        obj = getattr(mod, name)
        if callable(obj):
            assert obj.__doc__ and obj.__doc__.strip(), name
