"""Tests of fuzzybct.analysis: the claims on hand-built results with known answers.

The datasets are synthetic (the layout of ``simulation._to_dataset``), so every
expected number below follows from how the dataset was built, not from the
code under test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import xarray as xr

from fuzzybct import analysis as an
from fuzzybct.errors import ScenarioError

SIGMA_INF = 0.05
T_S = 0.8
GAUGE = np.array([1, -1, 1, 1])
T_975 = {1: 12.706204736174707, 3: 3.182446305284263}   # Student t quantiles (tables)
Z_975 = 1.959963984540054


def make_result(*, z_after=0.03, paths=4, horizon=20.0, dt=0.01, settling=T_S, hbar=1.0,
                z_jitter=None, e_level=0.02, exit_t=None, div_t=None, eta_late=None,
                flip_agent=None, seed=0, under_t=None, status=False) -> xr.Dataset:
    """A result whose z is exactly `z_after` (in absolute value) for t >= T_s.

    `under_t` (per path, NaN = never) adds step underflows; with it or `status`,
    the result carries the kernel's per-path ``status`` (0 ok, 1 funnel exit,
    2 diverged, 3 step underflow), ``stop_time`` and ``step_underflow_time``, as
    an implicit run's result does.
    """
    rng = np.random.default_rng(seed)
    t = np.round(np.arange(0.0, horizon + dt / 2, dt), 10)
    T, N, M, P = t.size, 4, 2, paths
    late = t >= settling
    sig = np.where(t < settling, (1.05 - SIGMA_INF) * np.exp(-4 * t / np.maximum(
        settling - t, 1e-12)) + SIGMA_INF, SIGMA_INF)
    zval = np.full((P, N), float(z_after))
    if z_jitter is not None:
        zval = zval + np.asarray(z_jitter, float).reshape(P, 1)
    z = np.where(late[None, :, None], zval[:, None, :], 0.5 * sig[None, :, None]).copy()
    y_r = np.sin(t)
    S = GAUGE.astype(float).copy()
    side = S.copy()
    if flip_agent is not None:
        side[flip_agent - 1] *= -1
    y = np.broadcast_to(side[None, None, :] * y_r[None, :, None] + e_level, (P, T, N)).copy()
    u = 2.0 + np.cos(t)[None, :, None, None] * np.ones((P, T, N, M))
    omega = u.copy()
    for a, b in an.paper_fault_windows(horizon):
        on = (t >= a) & (t < b)
        omega[:, on, :, 0] = 1.0
        omega[:, on, :, 1] = 0.5 * u[:, on, :, 1]
    eta = np.empty((P, T, N, 2))
    eta[:] = (0.15 * np.exp(-5.0 * t))[None, :, None, None]
    if eta_late is not None:
        eta[:, t >= settling] = eta_late
    th = 1.0 + 0.01 * t[None, :, None] * np.ones((P, T, N))
    exit_arr = np.full(P, np.nan) if exit_t is None else np.asarray(exit_t, float)
    div_arr = np.full(P, np.nan) if div_t is None else np.asarray(div_t, float)
    under_arr = np.full(P, np.nan) if under_t is None else np.asarray(under_t, float)
    for p in range(P):
        stop = np.fmin(np.fmin(exit_arr[p], div_arr[p]), under_arr[p])
        if np.isfinite(stop):
            gone = t > stop
            for arr in (z, y, u, omega, eta, th):
                arr[p, gone] = np.nan
    zmax = np.abs(zval).copy()
    for p in range(P):
        stop = np.fmin(np.fmin(exit_arr[p], div_arr[p]), under_arr[p])
        if np.isfinite(stop) and stop < settling:
            zmax[p] = np.nan
    iae = np.tile(np.trapezoid(0.5 * sig[~late], t[~late]) if (~late).any() else 0.0, (P, N))
    d3 = ("path", "time", "agent")
    out = xr.Dataset(
        {"y": (d3, y), "y_r": (("time",), y_r), "z": (d3, z), "sigma": (("time",), sig),
         "u": (d3 + ("actuator",), u), "omega": (d3 + ("actuator",), omega),
         "eta": (d3 + ("step",), eta), "theta_hat": (d3, th), "vartheta_hat": (d3, th),
         "phi_hat": (d3, 2 * th), "bipartite_error": (d3, y - S * y_r[None, :, None]),
         "funnel_exit_time": (("path",), exit_arr), "diverged_time": (("path",), div_arr),
         "max_abs_z_after_settling": (("path", "agent"), zmax),
         "max_abs_u": (("path", "agent"), 3.0 + rng.uniform(0, 1e-3, (P, N))),
         "iae_transient": (("path", "agent"), iae),
         "max_abs_x": (("path", "agent"), np.full((P, N), 4.0))},
        coords={"path": np.arange(P), "time": t, "agent": np.arange(1, N + 1),
                "actuator": np.arange(1, M + 1), "step": np.arange(1, 3),
                "gauge": ("agent", GAUGE)},
        attrs={"scenario": "numerical", "settling_time": settling, "sigma_inf": SIGMA_INF,
               "hbar": hbar, "horizon": horizon, "dt": 1e-5, "seed": 0, "noise_scale": 0.01,
               "method": "euler-maruyama", "brownian_substeps": 1})
    if under_t is not None or status:
        code = np.where(np.isfinite(exit_arr), 1, np.where(np.isfinite(div_arr), 2, np.where(
            np.isfinite(under_arr), 3, 0)))
        out["status"] = (("path",), code.astype(np.int8))
        out["stop_time"] = (("path",), np.fmin(np.fmin(exit_arr, div_arr), under_arr))
        out["step_underflow_time"] = (("path",), under_arr)
        out.attrs.update({"method": "trapezoidal", "rtol": 1e-3, "atol": 1e-6,
                          "dt_min": 1e-10, "adaptive": 1})
        out["accepted_steps"] = (("path",), np.full(P, 1000, np.int64))
    return out


def cell(cells, cid):
    return next(c for c in cells if c.claim == cid)


# --- numbers with intervals ------------------------------------------------

def test_mean_ci_matches_the_t_table():
    est = an.mean_ci([1.0, 2.0, 3.0, 4.0])
    half = T_975[3] * np.std([1, 2, 3, 4], ddof=1) / 2.0
    assert est.n == 4 and est.value == 2.5
    assert est.lo == pytest.approx(2.5 - half, rel=1e-9)
    assert est.hi == pytest.approx(2.5 + half, rel=1e-9)
    assert an.mean_ci([np.nan, 5.0]).n == 1 and math.isnan(an.mean_ci([5.0]).lo)
    assert an.mean_ci([]).n == 0


def test_wilson_interval_known_values():
    p, lo, hi = an.wilson_interval(0, 10)
    assert (p, lo) == (0.0, 0.0)
    assert hi == pytest.approx(Z_975 ** 2 / (10 + Z_975 ** 2), rel=1e-9)   # k = 0 closed form
    p, lo, hi = an.wilson_interval(5, 10)
    assert p == 0.5 and lo + hi == pytest.approx(1.0)                      # symmetric at 1/2
    assert hi == pytest.approx(0.7634, abs=1e-4)
    with pytest.raises(ScenarioError):
        an.wilson_interval(3, 2)


def test_fmt():
    assert an.fmt(0.0036522) == "0.00365"
    assert an.fmt(float("nan")) == "n/a"
    assert an.fmt(float("inf")) == "inf"


# --- C1, C2 ------------------------------------------------------------------

def test_z_of_003_after_settling_holds_and_007_fails():
    good = an.claim_cells(make_result(z_after=0.03), "r")
    bad = an.claim_cells(make_result(z_after=0.07), "r")
    for a in (1, 2, 3, 4):
        assert cell(good, f"C1.{a}").verdict == "holds"
        assert cell(good, f"C1.{a}").value == pytest.approx(0.03)
        assert an.verdict_keyword(cell(bad, f"C1.{a}").verdict) == "fails"
    assert cell(good, "C1.sup").verdict == "holds"
    assert cell(good, "C1.sup").value == pytest.approx(0.03)
    assert an.verdict_keyword(cell(bad, "C1.sup").verdict) == "fails"


def test_interval_straddling_the_bound_is_undecided():
    ds = make_result(z_after=0.05, z_jitter=[-0.02, 0.02, -0.01, 0.01])
    c = cell(an.claim_cells(ds, "r"), "C1.1")
    assert c.verdict.startswith("undecided")
    est = an.max_z_after_settling(ds)[0]
    vals = 0.05 + np.array([-0.02, 0.02, -0.01, 0.01])
    assert est.value == pytest.approx(vals.mean())
    assert est.hi - est.value == pytest.approx(T_975[3] * vals.std(ddof=1) / 2)


def test_a_path_that_left_the_funnel_makes_c1_fail():
    ds = make_result(z_after=0.01, exit_t=[np.nan, 0.5, np.nan, np.nan])
    cells = an.claim_cells(ds, "r")
    assert cell(cells, "C1.1").verdict.startswith("fails (1/4")
    assert cell(cells, "C1.1").value == pytest.approx(0.01)      # over the 3 surviving paths
    assert an.max_z_after_settling(ds)[0].n == 3
    assert cell(cells, "C9").verdict.startswith("fails (1/4")


def test_horizon_before_settling_is_not_applicable():
    cells = an.claim_cells(make_result(horizon=0.5), "r")
    for cid in ("C1.1", "C1.sup", "C2", "C3", "C4", "C5.5", "C8.1"):
        assert an.verdict_keyword(cell(cells, cid).verdict) == "n/a", cid
    assert cell(cells, "C9").verdict.startswith("holds")


def test_tracking_error_bound_of_eq_41():
    ds = make_result(e_level=0.02)                   # ||e|| = 0.02 * sqrt(4) = 0.04
    est, bound = an.tracking_error_after_settling(ds)
    assert bound == pytest.approx(SIGMA_INF * 2 / 1.0)
    assert est.value == pytest.approx(0.04)
    assert cell(an.claim_cells(ds, "r"), "C2").verdict == "holds"
    ds2 = make_result(e_level=0.03, hbar=2.0)        # 0.06 > 0.05 * 2 / 2
    assert an.tracking_error_after_settling(ds2)[1] == pytest.approx(0.05)
    assert an.verdict_keyword(cell(an.claim_cells(ds2, "r"), "C2").verdict) == "fails"


# --- C3 ----------------------------------------------------------------------

def test_bipartition_seen_in_the_outputs():
    bp = an.observed_bipartition(make_result())
    assert (bp["V1"], bp["V2"]) == ((1, 3, 4), (2,))
    assert bp["n_agree"] == bp["n"] == 4
    flipped = make_result(flip_agent=3)
    bp = an.observed_bipartition(flipped)
    assert (bp["V1"], bp["V2"]) == ((1, 4), (2, 3))
    assert bp["n_agree"] == 0
    assert an.verdict_keyword(cell(an.claim_cells(flipped, "r"), "C3").verdict) == "fails"
    assert cell(an.claim_cells(make_result(), "r"), "C3").verdict == "holds"


# --- C4, C5 ------------------------------------------------------------------

def test_fault_windows_of_eq_42():
    assert an.paper_fault_windows(20.0) == [(5.0, 10.0), (15.0, 20.0)]
    assert an.paper_fault_windows(12.0) == [(5.0, 10.0)]
    assert an.paper_fault_windows(5.0) == []


def test_actuator_outputs_follow_eq_42():
    ds = make_result()
    res = an.actuator_fault_check(ds)
    on = int(((ds.time >= 5) & (ds.time < 10)).sum() + ((ds.time >= 15) & (ds.time < 20)).sum())
    assert res["tloe"] == (4 * 4 * on, 4 * 4 * on)
    assert res["ploe"][0] == res["ploe"][1] == 4 * 4 * on
    assert cell(an.claim_cells(ds, "r"), "C4").verdict == "holds"
    om = ds.omega.values.copy()
    om[0, int(np.flatnonzero(ds.time.values >= 6.0)[0]), 2, 1] *= 1.5   # PLOE broken once
    bad = ds.assign(omega=(ds.omega.dims, om))
    assert an.actuator_fault_check(bad)["ploe"][0] == res["ploe"][0] - 1
    assert an.verdict_keyword(cell(an.claim_cells(bad, "r"), "C4").verdict) == "fails"


def test_tracking_inside_each_fault_window():
    ds = make_result(z_after=0.02)
    z = ds.z.values.copy()
    z[:, (ds.time.values >= 16) & (ds.time.values < 16.5), 1] = 0.2
    spiked = ds.assign(z=(ds.z.dims, z))
    cells = an.claim_cells(spiked, "r")
    assert cell(cells, "C5.5").verdict == "holds"
    assert cell(cells, "C5.5").value == pytest.approx(0.02)
    assert cell(cells, "C5.15").value == pytest.approx(0.2)
    assert an.verdict_keyword(cell(cells, "C5.15").verdict) == "fails"


# --- C6 ----------------------------------------------------------------------

def test_transient_metrics_and_comparison():
    ds = make_result(paths=3)
    t = ds.time.values
    z = np.where(t[None, :, None] < 2.0, 0.5 * np.exp(-10 * t)[None, :, None], 0.01)
    z = np.broadcast_to(z, ds.z.shape).copy()
    a = ds.assign(z=(ds.z.dims, z))
    m = an.transient_metrics(a)
    # 0.5 exp(-10 t) < 2 sigma_inf = 0.1  <=>  t > ln(5) / 10 = 0.161: first sample 0.17
    assert m["settle"] == pytest.approx([0.17, 0.17, 0.17])
    assert m["iae"] == pytest.approx(ds.iae_transient.values.sum(axis=1))
    assert m["peak_fault"] == pytest.approx([0.01] * 3)
    worse = a.assign(iae_transient=a.iae_transient * 2.0 + 0.01 * np.arange(3)[:, None])
    rows = {r["metric"]: r for r in an.compare_transient(a, worse)}
    assert rows["iae"]["paired"] is True
    assert rows["iae"]["verdict"] == "holds"
    assert rows["iae"]["difference"].value == pytest.approx(
        -(ds.iae_transient.values.sum(axis=1) + 0.04 * np.arange(3)).mean())
    back = {r["metric"]: r for r in an.compare_transient(worse, a)}
    assert back["iae"]["verdict"].startswith("fails")
    assert rows["settle"]["verdict"].startswith("n/a") is False      # defined, equal -> zero
    assert an.verdict_keyword(rows["settle"]["verdict"]) == "undecided"


def test_settle_is_undefined_for_a_path_that_never_settles():
    ds = make_result(z_after=0.3, paths=2)
    assert np.isnan(an.transient_metrics(ds)["settle"]).all()


# --- C7, C8, C9 ----------------------------------------------------------------

def test_signal_bounds():
    ds = make_result()
    b = an.signal_bounds(ds)
    assert b["x"][1] == 4.0
    assert b["u"][1] == pytest.approx(float(ds.max_abs_u.values.max()))
    assert b["phi_hat"][1] == pytest.approx(2 * (1 + 0.01 * 20.0))
    cells = an.claim_cells(ds, "r")
    assert cell(cells, "C7.u").verdict.startswith("holds")
    div = an.claim_cells(make_result(div_t=[np.nan, np.nan, 3.0, np.nan]), "r")
    assert cell(div, "C7.u").verdict.startswith("fails (1/4 paths diverged")


def test_eta_decay_ratio():
    ok = an.claim_cells(make_result(), "r")              # 0.15 exp(-5 t): gone by t = 16
    assert cell(ok, "C8.1").verdict == "holds"
    stays = make_result(eta_late=0.04)
    rows = an.eta_decay(stays)
    assert rows[0]["ratio"] == pytest.approx(0.04 / 0.15)
    assert rows[0]["window"] == (16.0, 20.0)
    assert cell(an.claim_cells(stays, "r"), "C8.1").verdict.startswith("fails")


def test_funnel_exit_probability():
    ds = make_result(exit_t=[np.nan, 1.0, np.nan, np.nan], div_t=[np.nan, np.nan, 2.0, np.nan])
    fe = an.funnel_exit_probability(ds)
    assert (fe["exited"], fe["diverged"], fe["stopped"], fe["n"]) == (1, 1, 2, 4)
    p, lo, hi = fe["p_stop"]
    den = 1 + Z_975 ** 2 / 4
    c = (0.5 + Z_975 ** 2 / 8) / den
    h = Z_975 * math.sqrt(0.25 / 4 + Z_975 ** 2 / 64) / den
    assert (p, lo, hi) == pytest.approx((0.5, c - h, c + h))
    assert fe["median_stop_time"] == pytest.approx(1.5)


def test_step_underflow_is_its_own_kind():
    # paths: ok, left the funnel at 1.0, diverged at 2.0, step underflow at 3.0 and 5.0
    ds = make_result(paths=5, exit_t=[np.nan, 1.0, np.nan, np.nan, np.nan],
                     div_t=[np.nan, np.nan, 2.0, np.nan, np.nan],
                     under_t=[np.nan, np.nan, np.nan, 3.0, 5.0])
    st = an.path_status(ds)
    assert (st["n_exited"], st["n_diverged"], st["n_underflow"], st["n_stopped"]) == (1, 1, 2, 4)
    assert st["underflow"].tolist() == [False, False, False, True, True]
    assert not (st["underflow"] & (st["exited"] | st["diverged"] | st["alive"])).any()
    fe = an.funnel_exit_probability(ds)
    assert (fe["exited"], fe["diverged"], fe["underflow"], fe["stopped"]) == (1, 1, 2, 4)
    assert fe["p_under"] == pytest.approx(an.wilson_interval(2, 5))
    assert fe["p_exit"] == pytest.approx(an.wilson_interval(1, 5))
    assert (fe["median_exit_time"], fe["median_div_time"], fe["median_under_time"]) == \
        pytest.approx((1.0, 2.0, 4.0))
    assert fe["median_stop_time"] == pytest.approx(2.5)               # of 1, 2, 3, 5
    c9 = cell(an.claim_cells(ds, "r"), "C9")
    assert "step underflow 2/5" in c9.text and "left the funnel 1/5" in c9.text
    assert c9.verdict == "fails (1/5 left the funnel, 1/5 diverged, 2/5 step underflow)"


def test_only_step_underflow_is_never_held_nor_a_funnel_exit():
    ds = make_result(under_t=[np.nan, 3.0, np.nan, np.nan])
    st = an.path_status(ds)
    assert (st["n_exited"], st["n_diverged"], st["n_underflow"]) == (0, 0, 1)
    assert st["alive"].sum() == 3
    cells = an.claim_cells(ds, "r")
    for cid in ("C1.1", "C1.sup", "C2", "C3", "C7.u", "C8.1", "C9"):
        v = cell(cells, cid).verdict
        assert an.verdict_keyword(v) == "undecided", (cid, v)
        assert "step floor" in v
    # without the status variable, the times alone tell the three kinds apart
    bare = ds.drop_vars(["status", "stop_time"])
    st2 = an.path_status(bare)
    assert (st2["n_exited"], st2["n_diverged"], st2["n_underflow"]) == (0, 0, 1)


def test_status_codes_beat_the_times():
    # status 3 with a finite diverged_time too (the kernel records only one kind per path)
    ds = make_result(under_t=[np.nan, 3.0, np.nan, np.nan])
    ds["diverged_time"] = (("path",), np.array([np.nan, 3.0, np.nan, np.nan]))
    st = an.path_status(ds)
    assert (st["n_diverged"], st["n_underflow"]) == (0, 1)


def test_overall_verdict():
    assert an.overall_verdict({"a": "holds", "b": "holds (1 path, no CI)"}) == "holds (2 runs)"
    assert an.overall_verdict({"a": "n/a (x)"}) == "n/a"
    text = an.overall_verdict({"a": "holds", "b": "fails (1/4 paths)", "c": "n/a (x)"})
    assert text == "holds only for a; fails for b"
