"""Parameter sweeps (fuzzybct.sweep): grid validation, gathering, failures, resuming.

The sweep grid is small (2 x 2 points, 2 paths, 0.05 s at dt = 1e-5). The base
scenario is `vehicles` with a funnel that settles within the horizon
(T_s = 0.04 s, varsigma = 1, sigma_inf >= 0.7 > |z_i1(0)| = 0.6) so that
``max_{t >= T_s} |z_i1|`` is finite and differs between paths: a short horizon
with the paper's T_s = 1.5 s would leave every such value NaN, and faster
funnels with varsigma = 6 diverge within 1e-4 s (measured).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import os
import shutil
import tomllib
from pathlib import Path

import numpy as np
import pytest
import scipy.stats
import tomli_w
import xarray as xr

import fuzzybct.simulation as simmod
from fuzzybct.cli import main
from fuzzybct.config import builtin_scenarios, load_scenario, parse_scenario
from fuzzybct.errors import ScenarioError
from fuzzybct.io import load_result
from fuzzybct.stats import summarize
from fuzzybct.sweep import (Z95, builtin_sweeps, load_sweep, parse_sweep, points_folder,
                            run_sweep)

BAD = Path(__file__).parent / "bad_inputs"
CASES = tomllib.loads((BAD / "cases.toml").read_text(encoding="utf-8"))["case"]

SWEEP = {
    "scenario": "base.toml",
    "grid": {"controller.k": [3, 8], "performance.sigma_inf": [0.7, 0.9]},
    "run": {"paths": 2, "horizon": 0.05, "dt": 1e-5, "seed": 3, "record_every": 0.01},
}
K_NAME, S_NAME = "controller_k", "performance_sigma_inf"  # dims of "controller.k", ...
_SIMULATE = simmod.simulate  # the real one, before any test patches it
FLOAT_VARS = ("max_abs_z_after_settling_mean", "max_abs_z_after_settling_ci95_low",
              "max_abs_z_after_settling_ci95_high", "max_abs_z_after_settling_worst",
              "max_abs_u", "funnel_exit_probability", "divergence_probability")


def _base_dict() -> dict:
    d = copy.deepcopy(load_scenario("vehicles").raw)
    d["performance"].update({"rate": 1, "settling_time": 0.04})
    return d


def _write_sweep(folder: Path, sweep: dict = SWEEP, name: str = "sweep.toml") -> Path:
    (folder / "base.toml").write_text(tomli_w.dumps(_base_dict()), encoding="utf-8")
    path = folder / name
    path.write_text(tomli_w.dumps(sweep), encoding="utf-8")
    return path


class _Counter:
    """Wraps fuzzybct.simulation.simulate: counts calls, can fail or interrupt one point."""

    def __init__(self, fail_at=None, interrupt_on_call=None):
        self.real = _SIMULATE
        self.calls = []
        self.fail_at = fail_at
        self.interrupt_on_call = interrupt_on_call

    def __call__(self, sc, **kw):
        point = (sc.raw["controller"]["k"], sc.raw["performance"]["sigma_inf"])
        self.calls.append(point)
        if self.fail_at is not None and point == self.fail_at:
            raise RuntimeError("boom: the solver exploded")
        ds = self.real(sc, **kw)
        if self.interrupt_on_call == len(self.calls):
            ds.attrs["partial"] = 1  # what simulate() returns after a Ctrl-C
        return ds


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    folder = tmp_path_factory.mktemp("sweep")
    path = _write_sweep(folder)
    counter = _Counter()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(simmod, "simulate", counter)
        ds = run_sweep(path, folder / "out.nc", workers=1, progress=False)
    return {"ds": ds, "folder": folder, "path": path, "calls": counter.calls}


def _drop_times(ds):
    return ds.drop_vars(["wall_time_s"])


# --------------------------------------------------------------------------
# gathering
# --------------------------------------------------------------------------

def test_gathered_dataset_has_one_dimension_per_grid_key(swept):
    ds = swept["ds"]
    assert dict(ds.sizes) == {K_NAME: 2, S_NAME: 2, "agent": 4}
    assert ds[K_NAME].values.tolist() == [3, 8]
    assert ds[S_NAME].values.tolist() == [0.7, 0.9]
    assert ds["max_abs_z_after_settling_mean"].dims == (K_NAME, S_NAME, "agent")
    assert ds["funnel_exit_probability"].dims == (K_NAME, S_NAME)
    assert (ds.status.values == "ok").all() and (ds.error.values == "").all()
    assert sorted(swept["calls"]) == [(3, 0.7), (3, 0.9), (8, 0.7), (8, 0.9)]
    assert ds.attrs["partial"] == 0 and ds.attrs["failed_points"] == 0
    assert json.loads(ds.attrs["grid_keys"]) == ["controller.k", "performance.sigma_inf"]
    assert ds[K_NAME].attrs["key"] == "controller.k"
    assert ds.attrs["paths"] == 2 and ds.attrs["seed"] == 3 and ds.attrs["dt"] == 1e-5
    # the written file holds the same
    xr.testing.assert_identical(load_result(swept["folder"] / "out.nc"), ds)
    # one file per point, named in the dataset
    files = sorted(p.name for p in points_folder(swept["folder"] / "out.nc").glob("*.nc"))
    assert files == sorted(d + ".nc" for d in ds.point_digest.values.ravel())


def test_a_point_equals_simulate_run_by_hand(swept):
    ds = swept["ds"]
    d = _base_dict()
    d["controller"]["k"] = 8
    d["performance"]["sigma_inf"] = 0.7
    res = _SIMULATE(parse_scenario(d), paths=2, seed=3, horizon=0.05, dt=1e-5,
                          record_every=0.01, progress=False)
    z = res.max_abs_z_after_settling.values  # (path, agent)
    assert np.isfinite(z).all() and not np.array_equal(z[0], z[1])
    mean = z.mean(axis=0)
    half = scipy.stats.t.ppf(0.975, 1) * z.std(axis=0, ddof=1) / np.sqrt(2)
    pt = ds.sel({K_NAME: 8, S_NAME: 0.7})
    # same scenario, seed and paths: the same numbers up to summation order
    np.testing.assert_allclose(pt.max_abs_z_after_settling_mean, mean, rtol=1e-12)
    np.testing.assert_allclose(pt.max_abs_z_after_settling_ci95_low, mean - half, rtol=1e-10)
    np.testing.assert_allclose(pt.max_abs_z_after_settling_ci95_high, mean + half, rtol=1e-10)
    np.testing.assert_allclose(pt.max_abs_z_after_settling_worst, z.max(axis=0), rtol=1e-12)
    np.testing.assert_allclose(pt.max_abs_u, res.max_abs_u.values.max(axis=0), rtol=1e-12)
    assert (pt.paths_past_settling.values == 2).all()
    assert float(pt.funnel_exit_probability) == np.isfinite(res.funnel_exit_time).mean()
    assert float(pt.divergence_probability) == np.isfinite(res.diverged_time).mean()
    # ... and not those of another point (the grid is not mixed up)
    other = ds.sel({K_NAME: 3, S_NAME: 0.7})
    assert not np.allclose(other.max_abs_z_after_settling_mean, mean, rtol=1e-6)


# --------------------------------------------------------------------------
# the reduction
# --------------------------------------------------------------------------

def _fake_result(z, exit_t, div_t):
    z = np.asarray(z, float)
    return xr.Dataset({"max_abs_z_after_settling": (("path", "agent"), z),
                       "max_abs_u": (("path", "agent"), np.abs(z) * 10),
                       "funnel_exit_time": (("path",), np.asarray(exit_t, float)),
                       "diverged_time": (("path",), np.asarray(div_t, float))},
                      attrs={"wall_time_s": 1.5})


def test_summarize_mean_and_student_t_interval():
    # path 2 left the funnel: under the one rule of fuzzybct.stats it is counted, not
    # averaged.  agent 1: 1, 5 (n = 2, mean 3, s = sqrt 8); agent 2: 2, 6 (n = 2, mean 4,
    # s = sqrt 8); agent 3: one path only
    s = summarize(_fake_result([[1, 2, 7], [3, np.nan, np.nan], [5, 6, np.nan]],
                               [np.nan, 0.2, np.nan], [np.nan, np.nan, np.nan]))
    t1 = 12.706204736174698  # t_{0.975} with 1 dof (tables)
    np.testing.assert_allclose(s.max_abs_z_after_settling_mean, [3, 4, 7])
    np.testing.assert_allclose(s.max_abs_z_after_settling_ci95_high[:2],
                               [3 + t1 * 2, 4 + t1 * 2])  # s / sqrt(n) = sqrt(8 / 2)
    assert np.isnan(s.max_abs_z_after_settling_ci95_low[2])  # no interval from one path
    assert s.paths_past_settling.values.tolist() == [2, 2, 1]
    np.testing.assert_allclose(s.max_abs_z_after_settling_worst, [5, 6, 7])
    np.testing.assert_allclose(s.max_abs_u, [50, 60, 70])
    assert float(s.funnel_exit_probability) == pytest.approx(1 / 3)
    assert float(s.divergence_probability) == 0.0
    assert float(s.wall_time_s) == 1.5


@pytest.mark.parametrize("k,n", [(0, 3), (1, 3), (2, 2), (7, 20)])
def test_wilson_interval_solves_its_defining_equation(k, n):
    """The ends p of the Wilson interval solve (p_hat - p)^2 = z^2 p (1 - p) / n."""
    paths = np.arange(n)
    s = summarize(_fake_result(np.ones((n, 1)), np.where(paths < k, 1.0, np.nan),
                               np.full(n, np.nan)))
    p_hat = float(s.funnel_exit_probability)
    assert p_hat == k / n
    lo, hi = float(s.funnel_exit_probability_ci95_low), float(s.funnel_exit_probability_ci95_high)
    assert 0 <= lo <= p_hat <= hi <= 1 and lo < hi
    for p in (lo, hi):
        if p in (0.0, 1.0) and p == p_hat:
            continue  # the end of the interval at p_hat = 0 or 1 is p_hat itself
        assert (p_hat - p) ** 2 == pytest.approx(Z95 ** 2 * p * (1 - p) / n, rel=1e-9)


# --------------------------------------------------------------------------
# failures, interruptions and resuming
# --------------------------------------------------------------------------

def test_a_failing_point_is_recorded_and_the_others_are_kept(swept, tmp_path, monkeypatch):
    path = _write_sweep(tmp_path)
    counter = _Counter(fail_at=(8, 0.9))
    monkeypatch.setattr(simmod, "simulate", counter)
    ds = run_sweep(path, tmp_path / "out.nc", workers=1, progress=False)
    assert len(counter.calls) == 4
    bad = ds.sel({K_NAME: 8, S_NAME: 0.9})
    assert str(bad.status.values) == "failed"
    assert str(bad.error.values) == "RuntimeError: boom: the solver exploded"
    for name in FLOAT_VARS:
        assert np.isnan(bad[name].values).all(), name
    ok = ds.status.values == "ok"
    assert ok.sum() == 3 and ds.attrs["failed_points"] == 1
    for name in FLOAT_VARS:  # the other points: exactly the numbers of the clean sweep
        np.testing.assert_array_equal(ds[name].values[ok], swept["ds"][name].values[ok],
                                      err_msg=name)
    # a rerun tries the failed point again, and only that one
    counter2 = _Counter()
    monkeypatch.setattr(simmod, "simulate", counter2)
    ds2 = run_sweep(path, tmp_path / "out.nc", workers=1, overwrite=True, progress=False)
    assert counter2.calls == [(8, 0.9)]
    assert (ds2.status.values == "ok").all()
    xr.testing.assert_equal(_drop_times(ds2), _drop_times(swept["ds"]))


def test_resume_skips_finished_points(swept, tmp_path, monkeypatch):
    path = _write_sweep(tmp_path)
    out = tmp_path / "out.nc"
    folder = points_folder(out)
    shutil.copytree(points_folder(swept["folder"] / "out.nc"), folder)
    lost = sorted(folder.glob("*.nc"))[:2]
    for f in lost:
        f.unlink()
    counter = _Counter()
    monkeypatch.setattr(simmod, "simulate", counter)
    ds = run_sweep(path, out, workers=1, progress=False)
    assert len(counter.calls) == 2
    xr.testing.assert_equal(_drop_times(ds), _drop_times(swept["ds"]))
    # everything done: an --overwrite rerun simulates nothing and writes the same
    counter.calls.clear()
    ds = run_sweep(path, out, workers=1, overwrite=True, progress=False)
    assert counter.calls == []
    xr.testing.assert_identical(load_result(out), ds)


def test_ctrl_c_keeps_finished_points_and_a_rerun_resumes(swept, tmp_path, monkeypatch):
    path = _write_sweep(tmp_path)
    out = tmp_path / "out.nc"
    counter = _Counter(interrupt_on_call=3)
    monkeypatch.setattr(simmod, "simulate", counter)
    with pytest.raises(KeyboardInterrupt):
        run_sweep(path, out, workers=1, progress=False)
    assert not out.exists()
    assert len(list(points_folder(out).glob("*.nc"))) == 2  # the interrupted point is not saved
    counter2 = _Counter()
    monkeypatch.setattr(simmod, "simulate", counter2)
    ds = run_sweep(path, out, workers=1, progress=False)
    assert len(counter2.calls) == 2
    xr.testing.assert_equal(_drop_times(ds), _drop_times(swept["ds"]))


def test_a_changed_run_setting_is_not_resumed_from_stale_points(swept, tmp_path, monkeypatch):
    sweep = copy.deepcopy(SWEEP)
    sweep["run"]["seed"] = 4
    path = _write_sweep(tmp_path, sweep)
    out = tmp_path / "out.nc"
    shutil.copytree(points_folder(swept["folder"] / "out.nc"), points_folder(out))
    counter = _Counter()
    monkeypatch.setattr(simmod, "simulate", counter)
    ds = run_sweep(path, out, workers=1, progress=False)
    assert len(counter.calls) == 4
    assert not np.allclose(ds.max_abs_z_after_settling_mean,
                           swept["ds"].max_abs_z_after_settling_mean, rtol=1e-9)


# --------------------------------------------------------------------------
# validation before anything runs
# --------------------------------------------------------------------------

def test_an_invalid_grid_value_is_refused_before_anything_runs(tmp_path, monkeypatch):
    sweep = copy.deepcopy(SWEEP)
    sweep["grid"]["controller.k"] = [3, -1]
    path = _write_sweep(tmp_path, sweep)
    counter = _Counter()
    monkeypatch.setattr(simmod, "simulate", counter)
    with pytest.raises(ScenarioError) as info:
        run_sweep(path, tmp_path / "out.nc", workers=1, progress=False)
    msg = str(info.value)
    assert msg.startswith(str(path) + ": grid.controller.k = -1: ")
    assert "k must be > 0" in msg and "\n" not in msg
    assert counter.calls == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["base.toml", "sweep.toml"]


def test_the_base_scenario_file_is_found_next_to_the_sweep_file(tmp_path, monkeypatch):
    path = _write_sweep(tmp_path)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    sw = load_sweep(path)
    assert sw.base_source == str(tmp_path / "base.toml")
    assert sw.shape == (2, 2) and len(sw.points) == 4
    # the last key varies fastest
    assert sw.points[1].assignment == {"controller.k": 3, "performance.sigma_inf": 0.9}
    assert sw.points[1].scenario["performance"]["sigma_inf"] == 0.9
    assert sw.points[1].scenario["simulation"]["horizon"] == 0.05


def test_grid_values_that_are_lists_or_strings_get_text_coordinates():
    sw = parse_sweep({"scenario": "vehicles",
                      "grid": {"controller.k": [5, [3, 3, 8, 8]],
                               "simulation.method": ["euler-maruyama", "trapezoidal"]}})
    assert sw.coords[0].tolist() == ["5", "[3, 3, 8, 8]"]
    assert sw.coords[1].tolist() == ["euler-maruyama", "trapezoidal"]
    assert sw.points[2].scenario["controller"]["k"] == [3, 3, 8, 8]
    # the default sampling interval of a sweep is coarse (summaries use every step)
    assert sw.points[0].scenario["simulation"]["record_every"] == 0.01


def test_a_bad_per_agent_list_names_the_grid_key():
    with pytest.raises(ScenarioError, match=r"grid\.controller\.k = \[3, 3\]: .*N = 4"):
        parse_sweep({"scenario": "vehicles", "grid": {"controller.k": [5, [3, 3]]}})


_SWEEP_FILE_CASES = [c for c in CASES if c.get("argv", [""])[0] == "sweep"
                     and len(c["argv"]) == 4 and "setup_files" not in c
                     and (BAD / c["argv"][1]).is_file()]


@pytest.mark.parametrize("case", _SWEEP_FILE_CASES, ids=[c["name"] for c in _SWEEP_FILE_CASES])
def test_bad_sweep_files_through_the_api(case, monkeypatch):
    """The bad sweep files of tests/bad_inputs are refused by load_sweep as by the CLI."""
    monkeypatch.chdir(BAD)
    with pytest.raises(ScenarioError) as info:
        load_sweep(case["argv"][1])
    msg = str(info.value)
    assert isinstance(info.value, ValueError) and "\n" not in msg
    assert [e for e in case["expect"] if e not in msg] == []


def test_bad_sweep_file_cases_exist():
    assert len(_SWEEP_FILE_CASES) >= 6


# --------------------------------------------------------------------------
# the example and the command line
# --------------------------------------------------------------------------

def test_the_example_sweep_is_shipped_and_valid():
    assert "vehicles_gains" in builtin_sweeps()
    assert not any("gains" in s for s in builtin_scenarios())
    sw = load_sweep("vehicles_gains")
    assert sw.keys == ("controller.k", "simulation.noise_scale") and sw.shape == (3, 2)
    assert sw.run["paths"] >= 1 and sw.points[-1].scenario["simulation"]["horizon"] > 1.5


def test_cli_sweep_reports_a_failed_point_with_exit_status_1(swept, tmp_path, monkeypatch,
                                                          capsys):
    path = _write_sweep(tmp_path)
    monkeypatch.setattr(simmod, "simulate", _Counter(fail_at=(3, 0.7)))
    capsys.readouterr()
    rc = main(["sweep", str(path), "--out", str(tmp_path / "r.nc"), "--workers", "1"])
    out, err = capsys.readouterr()
    assert rc == 1
    assert "4 point(s), 1 failed" in out
    assert ("failed: controller.k = 3, performance.sigma_inf = 0.7: RuntimeError: boom"
            in out)
    assert load_result(tmp_path / "r.nc").attrs["failed_points"] == 1
    assert "point 4/4" in err  # progress, one line per point off a terminal


def test_cli_sweep_ctrl_c_exits_130_and_says_how_to_resume(swept, tmp_path, monkeypatch,
                                                         capsys):
    path = _write_sweep(tmp_path)
    out = tmp_path / "r.nc"
    monkeypatch.setattr(simmod, "simulate", _Counter(interrupt_on_call=2))
    capsys.readouterr()
    rc = main(["sweep", str(path), "--out", str(out), "--workers", "1"])
    _, err = capsys.readouterr()
    assert rc == 130
    assert err.rstrip().endswith(f"interrupted: finished points are kept in "
                                 f"{points_folder(out)}; run the same command again to resume")
    assert not out.exists() and len(list(points_folder(out).glob("*.nc"))) == 1


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="needs two CPUs for two workers")
def test_points_fail_and_are_recorded_in_worker_processes(tmp_path):
    """The embedded Dask LocalCluster, cheaply: points made invalid after validation fail
    in the workers before any compilation, and come back recorded, each with its own
    error."""
    path = _write_sweep(tmp_path)
    sw = load_sweep(path)
    broken = []
    for i, p in enumerate(sw.points):
        scenario = copy.deepcopy(p.scenario)
        scenario["controller"]["tau"] = -(i + 1.0)
        broken.append(dataclasses.replace(p, scenario=scenario))
    sw = dataclasses.replace(sw, points=tuple(broken))
    ds = run_sweep(sw, tmp_path / "out.nc", workers=2, progress=False)
    assert (ds.status.values == "failed").all()
    for i, p in enumerate(sw.points):
        err = str(ds.error.values[p.index])
        assert err.startswith("ScenarioError: ") and f"controller.tau = -{i + 1}.0" in err
    assert np.isnan(ds.max_abs_u.values).all()
    assert len(list(points_folder(tmp_path / "out.nc").glob("*.nc"))) == 4


@pytest.mark.slow
@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="needs two CPUs for two workers")
def test_cli_sweep_in_two_worker_processes_gives_the_same_numbers(swept, tmp_path, capsys):
    """The default path for real (each worker compiles the kernel: about a minute)."""
    sweep = copy.deepcopy(SWEEP)
    sweep["grid"] = {"controller.k": [3, 8], "performance.sigma_inf": [0.7]}
    path = _write_sweep(tmp_path, sweep)
    rc = main(["sweep", str(path), "--out", str(tmp_path / "w.nc"), "--workers", "2"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "2 point(s), 0 failed" in out
    ds = load_result(tmp_path / "w.nc")
    ref = swept["ds"].sel({S_NAME: [0.7]})
    xr.testing.assert_equal(_drop_times(ds), _drop_times(ref))


def test_a_huge_grid_is_refused_before_validating_its_points():
    grid = {"controller.k": list(range(1, 102)), "controller.tau": [0.01 + i * 1e-4
                                                                    for i in range(100)]}
    with pytest.raises(ScenarioError, match=r"has 10100 points \(101 x 100\), more than 10000"):
        parse_sweep({"scenario": "vehicles", "grid": grid})
