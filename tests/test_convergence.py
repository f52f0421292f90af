"""Convergence study (fuzzybct.studies.convergence): shared Brownian paths, the reference
check, the acceptance rule, agreement with separate simulate() calls, the CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import xarray as xr
from scipy import stats
from typer.testing import CliRunner

from fuzzybct.cli import app
from fuzzybct.config import load_scenario
from fuzzybct.errors import ScenarioError
from fuzzybct.simulation import simulate
from fuzzybct.stats import wilson_interval
from fuzzybct.studies.convergence import (convergence_figure, convergence_markdown,
                                          convergence_study, t_interval, write_convergence)

# vehicles: T_s = 1.5 s. dts 1e-4, 3e-5, 1e-5 and ref 5e-6 are 20, 6 and 2 sub-steps:
# lcm(20, 6, 2) * 5e-6 = 3e-4 s divides both the horizon and the sampling interval, so
# neither is rounded and the cell can be recomputed with the same arguments.
VEH = dict(dts=(1e-4, 3e-5, 1e-5), ref_dt=5e-6, paths=2, horizon=1.8, noise_scale=0.1,
           seed=3, record_every=0.012)


@pytest.fixture(scope="module")
def vehicles():
    return convergence_study("vehicles", methods=("euler-maruyama",), progress=False, **VEH)


@pytest.fixture(scope="module")
def numerical():
    """numerical, noise off, 1 s: explicit EM dies near t = 0.79 s at dt = 3e-5 (DESIGN.md 3)."""
    return convergence_study("numerical", methods=("euler-maruyama", "trapezoidal"),
                             dts=(3e-5, 1e-5), ref_dt=5e-6, paths=2, horizon=1.0,
                             noise_scale=0.0, seed=0, progress=False)


# ---------------------------------------------------------------------------
# interval estimates against closed forms and scipy
# ---------------------------------------------------------------------------


def test_wilson_interval_closed_forms():
    # k = 0: [0, z^2 / (n + z^2)]; k = n: [n / (n + z^2), 1]
    z = stats.norm.ppf(0.975)
    p, lo, hi = wilson_interval(0, 8)
    assert p == 0 and lo == 0 and hi == pytest.approx(z * z / (8 + z * z), rel=1e-12)
    p, lo, hi = wilson_interval(8, 8)
    assert p == 1 and hi == 1 and lo == pytest.approx(8 / (8 + z * z), rel=1e-12)
    # k = n/2: symmetric about 1/2
    _, lo, hi = wilson_interval(5, 10)
    assert lo + hi == pytest.approx(1.0, abs=1e-14) and 0.2 < lo < 0.3


def test_t_interval_matches_scipy_and_skips_nan():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(7, 3))
    a[2, 1] = np.nan
    m, lo, hi, n = t_interval(a)
    for j in range(3):
        col = a[:, j][~np.isnan(a[:, j])]
        ref = stats.t.interval(0.95, len(col) - 1, loc=col.mean(), scale=stats.sem(col))
        assert m[j] == pytest.approx(col.mean(), rel=1e-12)
        assert (lo[j], hi[j]) == pytest.approx(ref, rel=1e-12)
        assert n[j] == len(col)
    m, lo, hi, n = t_interval(np.array([[1.0], [np.inf]]))
    assert np.isinf(m[0]) and np.isinf(hi[0])
    m, lo, hi, n = t_interval(np.array([[1.0], [np.nan]]))
    assert m[0] == 1.0 and np.isnan(lo[0]) and n[0] == 1


# ---------------------------------------------------------------------------
# the study on vehicles (noise 0.1) and numerical (noise off)
# ---------------------------------------------------------------------------


def test_grid_is_not_rounded(vehicles):
    t, _ = vehicles
    assert t.attrs["horizon"] == pytest.approx(VEH["horizon"], rel=1e-12)
    assert t.attrs["record_every"] == pytest.approx(VEH["record_every"], rel=1e-12)
    assert list(t.brownian_substeps.values) == [20, 6, 2]


def test_reference_two_finest_agree(vehicles, numerical):
    for table, summary in (vehicles, numerical):
        assert summary["reference_converged"]
        ref = table.ref_zmax_mean.sel(reference="ref").values
        ref2 = table.ref_zmax_mean.sel(reference="ref2").values
        assert np.all(np.isfinite(ref)) and np.all(ref > 0)
        # halving dt from 1e-5 to 5e-6 changes E max|z| after T_s by a few per cent
        # (DESIGN.md section 3: 3.28e-3 at 1e-5 against 3.25e-3 at 1e-6 on numerical);
        # 20 % leaves room for the noise, not for a different trajectory.
        np.testing.assert_allclose(ref2, ref, rtol=0.2)
        # and the outputs themselves, path by path: within 1 % of the funnel's final
        # width sigma_inf (0.05), far less than the error of a scheme that fails
        sigma_inf = load_scenario(table.attrs["scenario"]).performance.sigma_inf
        assert table.ref_strong_error.sel(reference="ref2").item() < 0.01 * sigma_inf
        assert int(table.ref_n_exit.sum()) == 0 and int(table.ref_n_div.sum()) == 0


def test_diverging_dt_is_not_acceptable(vehicles, numerical):
    t, s = numerical
    em = t.sel({"method": "euler-maruyama"})
    bad = em.sel(dt=3e-5)
    # the known blow-up of explicit EM on numerical at 3e-5 (DESIGN.md section 3)
    assert int(bad.n_div + bad.n_exit) == 2
    stop = np.fmin(bad.exit_time.values, bad.diverged_time.values)
    assert np.all((stop > 0.6) & (stop < 0.95))
    assert int(bad.acceptable) == 0
    assert s["largest_acceptable_dt"]["euler-maruyama"] == pytest.approx(1e-5)
    assert s["validated_dt"]["euler-maruyama"] == pytest.approx(1e-5)
    # vehicles at 1e-4 with noise: both paths diverge before T_s
    tv, sv = vehicles
    cell = tv.sel({"method": "euler-maruyama"}).sel(dt=1e-4)
    assert int(cell.n_div) == 2 and int(cell.acceptable) == 0
    assert sv["largest_acceptable_dt"]["euler-maruyama"] != pytest.approx(1e-4)


def test_trapezoidal_survives_where_explicit_dies(numerical):
    t, _ = numerical
    imp = t.sel({"method": "trapezoidal"}).sel(dt=3e-5)
    assert int(imp.n_div) == 0 and int(imp.n_exit) == 0
    assert np.all(np.isfinite(imp.zmax_mean.values))


def test_strong_error_decreases_with_dt(vehicles):
    t, _ = vehicles
    em = t.sel({"method": "euler-maruyama"})
    e_coarse = float(em.strong_error.sel(dt=3e-5))
    e_fine = float(em.strong_error.sel(dt=1e-5))
    assert np.isfinite(e_coarse) and 0 < e_fine < e_coarse
    # strong order >= 1/2 gives at least sqrt(3) for a factor 3 in dt (more, since the
    # reference's own error cancels partly); 1.5 leaves room for two paths' noise
    assert e_coarse / e_fine > 1.5
    assert math.isinf(float(em.strong_error.sel(dt=1e-4)))   # diverged: infinite error


def test_cell_equals_separate_simulate_calls(vehicles):
    """Recompute the (euler-maruyama, 3e-5) cell from two plain simulate() runs."""
    t, _ = vehicles
    kw = dict(paths=VEH["paths"], seed=VEH["seed"], horizon=VEH["horizon"],
              noise_scale=VEH["noise_scale"], record_every=VEH["record_every"],
              method="euler-maruyama", progress=False, noise="pcg64")  # the study's
    ref = simulate("vehicles", dt=5e-6, brownian_substeps=1, **kw)
    run = simulate("vehicles", dt=3e-5, brownian_substeps=6, **kw)
    cell = t.sel({"method": "euler-maruyama"}).sel(dt=3e-5)
    z = run.max_abs_z_after_settling.values
    np.testing.assert_allclose(cell.zmax_path.values, z, rtol=0, atol=0)
    np.testing.assert_allclose(cell.zmax_mean.values, z.mean(axis=0), rtol=1e-12)
    lo, hi = stats.t.interval(0.95, z.shape[0] - 1, loc=z.mean(axis=0),
                              scale=stats.sem(z, axis=0))
    np.testing.assert_allclose(cell.zmax_lo.values, lo, rtol=1e-10)
    np.testing.assert_allclose(cell.zmax_hi.values, hi, rtol=1e-10)
    np.testing.assert_allclose(cell.umax_mean.values, run.max_abs_u.values.mean(axis=0),
                               rtol=1e-12)
    assert int(cell.n_exit) == int(np.isfinite(run.funnel_exit_time).sum())
    assert int(cell.n_div) == int(np.isfinite(run.diverged_time).sum())
    # strong error: both runs sampled at the same instants
    np.testing.assert_allclose(run.time.values, ref.time.values, rtol=0, atol=1e-9)
    err = np.abs(run.y.values - ref.y.values).max(axis=(1, 2))
    np.testing.assert_allclose(cell.strong_error_path.values, err, rtol=1e-12)
    assert float(cell.strong_error) == pytest.approx(err.mean(), rel=1e-12)
    # the reference statistics too
    np.testing.assert_allclose(t.ref_zmax_mean.sel(reference="ref").values,
                               ref.max_abs_z_after_settling.values.mean(axis=0), rtol=1e-12)


def test_acceptance_rule_by_hand(vehicles):
    """Every cell's verdict from the stored numbers and the documented rule."""
    t, s = vehicles
    rtol = t.attrs["rtol"]
    r = t.sel(reference="ref")
    m = r.ref_zmax_mean.values
    half = np.fmax(r.ref_zmax_hi.values - m, rtol * np.abs(m))
    z = stats.norm.ppf(0.975)
    n = t.attrs["paths"]
    k = int(r.ref_n_exit)
    c = (k / n + z * z / (2 * n)) / (1 + z * z / n)
    h = z * math.sqrt(k / n * (1 - k / n) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    for dt in t.dt.values:
        cell = t.sel({"method": "euler-maruyama"}).sel(dt=dt)
        v = cell.zmax_mean.values
        z_ok = np.all(np.abs(v - m) <= half * (1 + 1e-9))   # NaN compares False
        ok = z_ok and (c - h - 1e-12 <= float(cell.p_exit) <= c + h + 1e-12) and \
            int(cell.n_div) == 0
        assert bool(cell.acceptable) == ok, dt
    assert s["largest_acceptable_dt"]["euler-maruyama"] == pytest.approx(3e-5)


def test_outputs_markdown_figure_netcdf(vehicles, tmp_path):
    t, s = vehicles
    files = write_convergence(vehicles, tmp_path)
    assert sorted(f.name for f in files) == ["convergence.md", "convergence.nc",
                                             "convergence.pdf", "convergence.png"]
    back = xr.load_dataset(tmp_path / "convergence.nc")
    np.testing.assert_array_equal(back.acceptable.values, t.acceptable.values)
    assert json.loads(back.attrs["summary"])["largest_acceptable_dt"] == \
        s["largest_acceptable_dt"]
    md = (tmp_path / "convergence.md").read_text()
    assert md == convergence_markdown(back)
    rows = [ln for ln in md.splitlines() if ln.startswith("| euler-maruyama")]
    assert len(rows) == 3
    # every row has as many cells as the header (pipes inside cells are escaped)
    head = next(ln for ln in md.splitlines() if ln.startswith("| method"))
    ncell = len(head.replace("\\|", "").split("|"))
    assert all(len(r.replace("\\|", "").split("|")) == ncell for r in rows)
    assert "no (" in rows[0] and "diverged" in rows[0]
    fig = convergence_figure(t)
    gids = {a.get_gid() for ax in fig.axes for a in ax.get_children()}
    assert {"reference-band", "reference", "diverged:euler-maruyama",
            "rejected:euler-maruyama", "ok:euler-maruyama"} <= gids
    assert fig.axes[0].get_xscale() == "log" and fig.axes[0].get_yscale() == "log"
    with pytest.raises(ScenarioError):
        write_convergence(vehicles, tmp_path)            # exists, no overwrite


@pytest.mark.parametrize("kw, field", [
    (dict(dts=(3e-5,), ref_dt=2e-5), "dts"),
    (dict(dts=(1e-5, 1e-5)), "dts"),
    (dict(dts=(-1e-5,)), "dts"),
    (dict(paths=1), "paths"),
    (dict(methods=("rk4",)), "method"),
    (dict(ref_dt=0.0), "ref_dt"),
    (dict(horizon=-1.0), "horizon"),
    (dict(rtol=-0.1), "rtol"),
])
def test_bad_options_are_refused(kw, field):
    args = dict(dts=(1e-5,), paths=2, horizon=0.01)
    args.update(kw)
    with pytest.raises(ScenarioError) as info:
        convergence_study("vehicles", **args)
    assert info.value.field == field


def test_cli(tmp_path):
    runner = CliRunner()
    out = tmp_path / "conv"
    res = runner.invoke(app, ["study", "convergence", "vehicles", "--methods",
                              "euler-maruyama", "--dts", "2e-5", "--ref-dt", "1e-5",
                              "--paths", "2", "--horizon", "0.06", "--noise-scale", "0.1",
                              "--out", str(out)])
    assert res.exit_code == 0, res.output
    # the grid's only cell (EM at 2 dt_ref) is the reference check itself: two runs
    assert "[2/2]" in res.output and "[3/" not in res.output
    assert "reference converged" in res.output
    assert (out / "convergence.md").exists() and (out / "convergence.png").exists()
    res = runner.invoke(app, ["study", "convergence", "vehicles", "--dts", "3e-5",
                              "--ref-dt", "2e-5", "--out", str(tmp_path / "other")])
    assert res.exit_code == 2 and "error: dts = 3e-05" in res.output
    res = runner.invoke(app, ["study", "convergence", "vehicles", "--dts", "1e-5",
                              "--paths", "2", "--horizon", "0.06", "--out", str(out)])
    assert res.exit_code == 2 and "exists" in res.output


@pytest.mark.slow
def test_full_vehicles_study():
    """The documented study (docs/results/convergence_vehicles.md): 8 paths, 3 s, noise 1."""
    table, summary = convergence_study("vehicles", paths=8, horizon=3.0, noise_scale=1.0,
                                       ref_dt=1e-6, progress=False)
    assert summary["reference_converged"]
    em = table.sel({"method": "euler-maruyama"})
    assert int(em.sel(dt=1e-4).acceptable) == 0          # DESIGN.md 3: unstable at 1e-4
    assert summary["largest_acceptable_dt"]["euler-maruyama"] != pytest.approx(1e-4)
    # the implicit scheme is stable on the whole grid; its strong error falls with dt down
    # to the reference's own resolution: EM at 2 ref_dt is 4.6e-5 from the reference in
    # this metric, and the trapezoidal rule at 3e-5 and 1e-5 s is as close (4.4e-5,
    # 4.5e-5), so the study cannot order those two (it asserted e[1] > e[2] before, which
    # failed by 2 %; with Newton solved to 1e-10 the two stay at 4.4e-5 and 4.5e-5)
    imp = table.sel({"method": "trapezoidal"})
    assert int(imp.n_div.sum()) == 0
    e = imp.strong_error.sel(dt=[1e-4, 3e-5, 1e-5]).values
    floor = summary["reference_check"]["strong_error_ref2"]
    assert np.all(np.isfinite(e)) and np.all(e > 0)
    assert e[0] > 2 * floor > e[1]      # resolved at 1e-4, at the floor from 3e-5 on
    assert e[2] < 2 * floor


def test_stopped_paths_are_counted_not_averaged():
    """One rule with the stats layer (fuzzybct.stats.RULE): a path that left the funnel
    after T_s keeps no zmax in the study's mean; it is counted in n_exit."""
    import xarray as xr

    from fuzzybct.studies.convergence import _cell_stats, _numbers

    ds = xr.Dataset(
        {"max_abs_z_after_settling": (("path", "agent"), [[1.0], [2.0], [9.0]]),
         "max_abs_u": (("path", "agent"), [[1.0], [1.0], [50.0]]),
         "funnel_exit_time": (("path",), [np.nan, np.nan, 1.7]),
         "diverged_time": (("path",), [np.nan, np.nan, np.nan]),
         "y": (("path", "time", "agent"), np.zeros((3, 2, 1)))},
        attrs={"wall_time_s": 0.1, "settling_time": 1.5})
    cell = _cell_stats(_numbers(ds), None)
    assert cell["zmax_mean"][0] == pytest.approx(1.5) and cell["zmax_n"][0] == 2
    assert cell["umax_mean"][0] == pytest.approx(1.0)
    assert cell["n_exit"] == 1 and cell["p_exit"] == pytest.approx(1 / 3)


def test_the_study_reads_each_paths_pcg64_increments_not_the_default(monkeypatch):
    # its documented results were computed on them (docs/results/convergence_*.md)
    import fuzzybct.simulation as simmod
    from fuzzybct.studies import convergence as conv

    seen = []
    monkeypatch.setattr(simmod, "simulate", lambda *a, **kw: seen.append(kw) or 1 / 0)
    with pytest.raises(ZeroDivisionError):
        conv._run("vehicles", method="euler-maruyama", dt=1e-5, substeps=2, paths=1, seed=0,
                  noise_scale=1.0, horizon=1e-3, record_every=1e-3, progress=False,
                  threads=1, on_funnel_exit="stop")
    assert seen[0]["noise"] == "pcg64" and seen[0]["brownian_substeps"] == 2

