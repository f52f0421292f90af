"""The one statistics layer: the sweep, the analysis and the report agree."""

from __future__ import annotations

import math

import numpy as np
import pytest
import xarray as xr

from fuzzybct import analysis, stats, sweep
from fuzzybct._kernel import status as codes


def _result(z, exit_t, div_t, status=None, **attrs):
    z = np.asarray(z, float)
    data = {"max_abs_z_after_settling": (("path", "agent"), z),
            "max_abs_u": (("path", "agent"), np.abs(z) * 10),
            "funnel_exit_time": (("path",), np.asarray(exit_t, float)),
            "diverged_time": (("path",), np.asarray(div_t, float))}
    if status is not None:
        data["status"] = (("path",), np.asarray(status, np.int8))
    return xr.Dataset(data, coords={"agent": np.arange(1, z.shape[1] + 1)}, attrs=attrs)


def test_sweep_and_analysis_use_one_rule_for_stopped_paths():
    # path 1 left the funnel after T_s: its running maximum is finite but it must not be
    # averaged (the old sweep.summarize averaged every finite path: mean 2, not 1.5)
    ds = _result([[1.0], [3.0], [2.0]], [np.nan, 0.7, np.nan], [np.nan] * 3)
    s = sweep.summarize(ds)
    c1 = analysis.max_z_after_settling(ds)[0]
    assert float(s.max_abs_z_after_settling_mean[0]) == c1.value == 1.5
    assert float(s.max_abs_z_after_settling_ci95_high[0]) == pytest.approx(c1.hi, rel=1e-12)
    assert int(s.paths_past_settling[0]) == c1.n == 2
    assert float(s.funnel_exit_probability) == pytest.approx(1 / 3)
    assert s.attrs["rule"] == stats.RULE


def test_status_codes_take_precedence_over_the_exit_times():
    # the kernel's status: 0 ok, 1 funnel exit, 3 step underflow (a numerical stop)
    ds = _result([[1.0], [2.0], [4.0]], [np.nan] * 3, [np.nan] * 3,
                 status=[codes.OK, codes.FUNNEL_EXIT, codes.STEP_UNDERFLOW])
    st = stats.path_status(ds)
    assert st["exited"].tolist() == [False, True, False]
    # a step underflow is its own kind: neither a divergence nor a funnel exit (issue 10)
    assert st["diverged"].tolist() == [False, False, False]
    assert st["underflow"].tolist() == [False, False, True]
    assert st["stopped"].tolist() == [False, True, True]
    assert float(stats.summarize(ds).max_abs_z_after_settling_mean[0]) == 1.0


def test_the_summary_reports_the_step_underflow_probability_apart():
    # 4 paths: ok, funnel exit, step underflow, step underflow: each kind its own probability
    ds = _result([[1.0], [2.0], [4.0], [3.0]], [np.nan] * 4, [np.nan] * 4,
                 status=[codes.OK, codes.FUNNEL_EXIT, codes.STEP_UNDERFLOW,
                         codes.STEP_UNDERFLOW])
    s = stats.summarize(ds)
    assert float(s.step_underflow_probability) == 0.5
    assert float(s.funnel_exit_probability) == 0.25
    assert float(s.divergence_probability) == 0.0
    lo, hi = stats.wilson_interval(2, 4)[1:]
    assert float(s.step_underflow_probability_ci95_low) == lo
    assert float(s.step_underflow_probability_ci95_high) == hi
    # without statuses, from the stop times; a fixed-step result has no underflow column
    ds2 = _result([[1.0], [2.0]], [np.nan, np.nan], [np.nan, np.nan])
    ds2["step_underflow_time"] = ("path", [np.nan, 0.4])
    assert float(stats.summarize(ds2).step_underflow_probability) == 0.5
    assert float(stats.summarize(ds2.drop_vars("step_underflow_time"))
                 .step_underflow_probability) == 0.0


@pytest.mark.parametrize("k,n", [(0, 1), (0, 5), (1, 3), (7, 20), (20, 20)])
def test_wilson_interval_is_the_closed_form(k, n):
    z = 1.959963984540054  # 0.975 quantile of N(0, 1) (tables)
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    got = stats.wilson_interval(k, n)
    assert got[0] == p
    np.testing.assert_allclose(got[1:], [max(0, centre - half), min(1, centre + half)],
                               rtol=1e-9, atol=1e-15)  # scipy's root vs the closed form


def test_mean_ci_is_student_t():
    est = stats.mean_ci([1.0, 3.0, 5.0, np.nan])
    # t_{0.975} with 2 degrees of freedom in closed form: (2q - 1) / sqrt(2 q (1 - q))
    t2 = 0.95 / math.sqrt(2 * 0.975 * 0.025)
    assert (est.value, est.n) == (3.0, 3)
    assert est.hi == pytest.approx(3 + t2 * 2 / math.sqrt(3), rel=1e-12)


def test_unreachable_statistic_is_nan_with_a_note():
    # horizon 0.5 s < T_s = 1.5 s: no path reaches T_s, the statistic says why
    ds = _result([[np.nan], [np.nan]], [np.nan] * 2, [np.nan] * 2, horizon=0.5,
                 settling_time=1.5)
    var = stats.summarize(ds).max_abs_z_after_settling_mean
    assert np.isnan(var.values).all()
    assert "horizon 0.5 s ends before the settling time T_s = 1.5 s" in var.attrs["note"]


def test_every_path_stopped_gives_a_note():
    ds = _result([[1.0], [2.0]], [0.1, np.nan], [np.nan, 0.2])
    var = stats.summarize(ds).max_abs_z_after_settling_mean
    assert np.isnan(var.values).all()
    assert "no path ran to the horizon (1 of 2 left the funnel, 1 diverged)" in var.attrs["note"]


def test_summary_units_follow_the_models():
    toml = 'name = "v"\n[agents]\nmodel = "vehicle"\n'
    ds = _result([[1.0], [2.0]], [np.nan] * 2, [np.nan] * 2, scenario_toml=toml)
    s = stats.summarize(ds)
    assert s.max_abs_z_after_settling_mean.attrs["units"] == "m"
    assert s.max_abs_u.attrs["units"] == "N"
    assert stats.summarize(_result([[1.0]], [np.nan], [np.nan])).max_abs_u.attrs["units"] == "1"
