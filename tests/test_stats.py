"""The one statistics layer: the sweep, the analysis and the report agree."""

from __future__ import annotations

import math

import numpy as np
import pytest
import xarray as xr

from fuzzybct.errors import _short  # the value as error messages show it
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
    assert not hasattr(sweep, "summarize")  # the sweep reduces its points by stats.summarize
    s = stats.summarize(ds)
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


def test_summarize_opens_a_result_file_given_by_its_name(tmp_path):
    ds = _result([[1.0], [3.0], [2.0]], [np.nan, 0.7, np.nan], [np.nan] * 3,
                 fuzzybct_version="test")
    path = tmp_path / "mynet.nc"
    ds.to_netcdf(path, engine="h5netcdf")
    for given in (str(path), path):   # it used to fail: 'str' object has no attribute 'sizes'
        xr.testing.assert_identical(stats.summarize(given), stats.summarize(ds))


def _sweep_result(exit_p, div_p, paths=4):
    """Summaries of a 2-point sweep over controller.k, as run_sweep gathers them."""
    k = ("controller_k", [3, 8], {"key": "controller.k"})
    data = {"status": ("controller_k", np.array(["ok", "ok"], dtype=object)),
            "max_abs_u": (("controller_k", "agent"), np.array([[2.0], [5e21]]))}
    for name, v in (("funnel_exit_probability", exit_p), ("divergence_probability", div_p),
                    ("step_underflow_probability", [0.0, 0.0])):
        data[name] = ("controller_k", np.asarray(v, float))
        data[name + "_ci95_low"] = ("controller_k", np.zeros(2))
        data[name + "_ci95_high"] = ("controller_k", np.ones(2))
    z = np.array([[0.5], [np.nan]])
    for suffix in ("mean", "ci95_low", "ci95_high"):
        data[f"max_abs_z_after_settling_{suffix}"] = (("controller_k", "agent"), z)
    return xr.Dataset(data, coords={"controller_k": k, "agent": [1]},
                      attrs={"grid_keys": '["controller.k"]', "paths": paths, "points": 2})


def test_sweep_summary_reports_how_the_paths_of_a_point_ended():
    header, rows = sweep.summary_rows(_sweep_result([0.25, 0.0], [0.25, 1.0]))
    status, umax = header.index("status"), header.index("max abs(u)")
    # a point whose every path diverged used to read "ok"
    assert rows[0][status] == "ok 2/4, left the funnel 1/4, diverged 1/4"
    assert rows[1][status] == "diverged 4/4"
    # max |u| counts a stopped path's inputs up to its stop: said where it does
    assert rows[0][umax] == "2 (incl. 2 stopped)"
    assert rows[1][umax] == "5e+21 (incl. 4 stopped)"
    assert rows[1][header.index("E max_{t>=T_s} abs(z_i1) (worst agent) [95 % CI]")] == "n/a"
    header, rows = sweep.summary_rows(_sweep_result([0.0, 0.0], [0.0, 0.0]))
    assert [r[status] for r in rows] == ["ok", "ok"] and rows[0][umax] == "2"


def test_summarize_and_plot_refuse_a_sweep_result_clearly(tmp_path, capsys):
    from fuzzybct import ScenarioError
    from fuzzybct.cli import main
    from fuzzybct.plotting import plot_all

    ds = _sweep_result([0.0, 0.0], [0.0, 1.0])
    ds["point_digest"] = ("controller_k", np.array(["a", "b"], dtype=object))
    with pytest.raises(ScenarioError, match="this is a sweep result .* sweep-summary"):
        plot_all(ds, tmp_path / "fig")
    with pytest.raises(ScenarioError, match="a sweep result"):
        stats.summarize(ds)
    ds.attrs["fuzzybct_version"] = "test"
    path = tmp_path / "sweep.nc"
    ds.to_netcdf(path, engine="h5netcdf")
    capsys.readouterr()
    rc = main(["plot", str(path), "--out", str(tmp_path / "fig")])
    err = capsys.readouterr().err
    assert rc == 2, err   # it was 1: "unexpected AttributeError ... (a bug in fuzzybct)"
    assert err.startswith(f"error: RESULT = {_short(str(path))}: this is a sweep result")
    assert "fuzzybct sweep-summary" in err and "Traceback" not in err
    assert not (tmp_path / "fig").exists()
