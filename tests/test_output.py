"""Output says what it means: units and equations on every variable (netCDF and .mat),
NaN with a note, a warning (and --strict) when every path failed, help with units."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.io
import xarray as xr
from typer.testing import CliRunner

from fuzzybct.cli import app
from fuzzybct.integrators import METHODS

ROOT = Path(__file__).resolve().parents[1]
# a short run of the built-in numerical example: 2000 steps, T_s = 0.8 s not reached
RUN = ["run", "numerical", "--paths", "2", "--horizon", "0.02", "--dt", "1e-5",
       "--record-every", "1e-3"]


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    res = CliRunner().invoke(app, RUN + ["--out", str(out / "r.nc"), "--mat",
                                         str(out / "r.mat")])
    assert res.exit_code == 0, res.output
    with xr.open_dataset(out / "r.nc", engine="h5netcdf") as ds:
        ds = ds.load()
    return {"output": res.output, "ds": ds,
            "mat": scipy.io.loadmat(out / "r.mat", simplify_cells=True)}


def test_every_variable_has_units_long_name_and_description(written):
    ds = written["ds"]
    for name, var in ds.variables.items():
        for key in ("units", "long_name", "description"):
            assert var.attrs.get(key), (name, key)
    # the equation is named where the variable implements one
    assert "eq. 11" in ds.z.attrs["description"] and "eq. 33" in ds.u.attrs["description"]
    assert ds.funnel_exit_time.attrs["units"] == "s"


def test_the_mat_file_carries_units_and_long_names(written):
    mat, ds = written["mat"], written["ds"]
    for name in ds.variables:
        assert mat["units"][name] == ds[name].attrs["units"], name
        assert mat["long_names"][name] == ds[name].attrs["long_name"], name
    assert "eq. 11" in mat["descriptions"]["z"]


def test_unreachable_statistic_is_nan_with_a_note_in_file_and_output(written):
    ds = written["ds"]
    assert np.isnan(ds.max_abs_z_after_settling.values).all()
    note = ds.max_abs_z_after_settling.attrs["note"]
    assert "horizon 0.02 s ends before the settling time T_s = 0.8 s" in note
    assert note in " ".join(written["output"].split())


def test_time_coordinates_are_exact(written):
    ds = written["ds"]
    assert ds.attrs["record_every"] == 1e-3
    assert float(ds.sel(time=0.007).time) == 0.007   # was 0.007000000000000001
    assert ds.time.values[-1] == 0.02


def test_every_path_failing_warns_and_strict_exits_3(tmp_path):
    # noise 1e4 times the printed one: every path leaves the funnel within a few steps
    args = ["run", "numerical", "--paths", "2", "--horizon", "0.01", "--dt", "1e-5",
            "--record-every", "1e-3", "--noise-scale", "1e4"]
    res = CliRunner().invoke(app, args + ["--out", str(tmp_path / "a.nc")])
    assert res.exit_code == 0
    text = " ".join(res.output.split())
    assert "warning: no path ran to the horizon" in text
    assert "smaller --dt" in text and "--method trapezoidal" in text
    assert "study convergence" in text
    res = CliRunner().invoke(app, args + ["--out", str(tmp_path / "b.nc"), "--strict"])
    assert res.exit_code == 3
    assert (tmp_path / "b.nc").exists()   # the result is still written


def test_help_keeps_units_and_lists_choices():
    res = CliRunner().invoke(app, ["run", "--help"], terminal_width=100)
    text = " ".join(res.output.split())
    assert "Time step [s]" in text and "Sampling interval [s]" in text
    for name in METHODS:
        assert name in text, name
    assert "improved" in text and "classic" in text and "saturate" in text


@pytest.mark.parametrize("columns", [60, 80])
def test_check_table_fits_the_terminal(columns):
    env = {**os.environ, "COLUMNS": str(columns),
           "PYTHONPATH": str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", "")}
    out = subprocess.run([sys.executable, "-m", "fuzzybct.cli", "check", "numerical",
                          "--at-start-only"],
                         capture_output=True, text=True, env=env, check=True).stdout
    assert "\u2026" not in out                      # nothing cut to "..."
    assert max(len(line) for line in out.splitlines()) <= columns
    assert "sigma(0)" in out.replace("\n", "") or "sigma(" in out


def test_plot_refuses_existing_figures_without_overwrite(written, tmp_path):
    nc = tmp_path / "r.nc"
    written["ds"].to_netcdf(nc, engine="h5netcdf")
    (tmp_path / "fig").mkdir()
    (tmp_path / "fig" / "outputs.png").write_bytes(b"keep me")
    res = CliRunner().invoke(app, ["plot", str(nc), "--out", str(tmp_path / "fig")])
    assert res.exit_code == 2 and "--overwrite" in res.output
    assert (tmp_path / "fig" / "outputs.png").read_bytes() == b"keep me"


def test_a_legend_with_many_agents_fits_the_figure():
    """A legend of 8 entries (6 agents, funnel, leader) used to be clipped at the sides."""
    from matplotlib.figure import Figure

    from fuzzybct import plotting

    fig = Figure(figsize=(plotting.COLUMN_WIDTH, 2.5), layout="constrained")
    ax = fig.add_subplot()
    handles = [ax.plot([0, 1], [0, k], label=f"agent {k} ($S_{{{k}}} = +1$)")[0]
               for k in range(1, 7)]
    handles += [ax.plot([0, 1], [1, 1], label="funnel $\\pm\\sigma(t)$")[0],
                ax.plot([0, 1], [2, 2], label="leader $y_r$")[0]]
    plotting._finish(fig, "title", handles, [h.get_label() for h in handles],
                     ncols=len(handles), own=True)
    fig.canvas.draw()
    box = fig.legends[0].get_window_extent()
    assert box.x0 >= 0 and box.x1 <= fig.bbox.width + 0.5   # half a pixel of rounding


def test_the_attributes_say_what_was_recorded(written):
    # (uses the kernel compiled by the fixture) a record_every beyond the horizon is
    # refused (it used to record t = 0 only); a horizon shorter than the scenario's
    # record_every, given alone, records t = 0 and the end, and the attribute says so
    from fuzzybct.errors import ScenarioError
    from fuzzybct.simulation import simulate

    with pytest.raises(ScenarioError, match="simulation.record_every = 1.0: is longer"):
        simulate("numerical", horizon=0.01, dt=1e-5, record_every=1.0, progress=False)
    ds = simulate("numerical", horizon=2e-4, dt=1e-5, progress=False)
    assert ds.time.values.tolist() == [0.0, 2e-4] and ds.attrs["record_every"] == 2e-4
    assert ds.attrs["horizon"] == 2e-4 and ds.attrs["dt"] == 1e-5


def test_output_folder_makes_the_folder_and_checks_every_file_first(tmp_path):
    from fuzzybct.errors import ScenarioError
    from fuzzybct.io import output_folder

    out = tmp_path / "a" / "b"
    assert output_folder(out, ["x.md", "y.csv"]) == [out / "x.md", out / "y.csv"]
    assert out.is_dir() and not any(out.iterdir())
    (out / "y.csv").write_text("kept")
    with pytest.raises(ScenarioError, match="y.csv.*file exists"):
        output_folder(out, ["x.md", "y.csv"])
    assert (out / "y.csv").read_text() == "kept"
    assert output_folder(out, ["y.csv"], overwrite=True) == [out / "y.csv"]
    (tmp_path / "f").write_text("")
    with pytest.raises(ScenarioError, match="cannot create the folder"):
        output_folder(tmp_path / "f" / "sub", field="--out")


def _stopped(n_underflow=0, n_exited=0, n_diverged=0, n=2) -> dict:
    return {"n": n, "n_exited": n_exited, "n_diverged": n_diverged,
            "n_underflow": n_underflow, "n_stopped": n_exited + n_diverged + n_underflow}


def test_the_advice_after_every_path_stopped_fits_the_method_that_was_used():
    import xarray as xr

    from fuzzybct.cli import _all_stopped_hint

    trap = xr.Dataset(attrs={"dt": 1e-5, "method": "trapezoidal", "adaptive": 1,
                             "rtol": 1e-4, "dt_min": 1e-10, "noise_scale": 0.0})
    text = _all_stopped_hint(trap, _stopped(n_underflow=2))
    assert "method = trapezoidal, adaptive, rtol = 0.0001, dt_min = 1e-10 s" in text
    assert "--rtol (e.g. 1e-05)" in text and "--dt-min (e.g. 1e-12)" in text
    for advice in ("smaller --dt", "--method euler-maruyama", "--noise-scale 0"):
        assert advice not in text   # advice for another method, or for noise there is not
    fixed = xr.Dataset(attrs={"dt": 1e-4, "method": "backward-euler", "adaptive": 0,
                              "rtol": 1e-4, "dt_min": 1e-10})
    text = _all_stopped_hint(fixed, _stopped(n_diverged=2))
    assert "fixed steps of dt = 0.0001 s" in text and "smaller --dt (e.g. 1e-05)" in text
    assert "--fixed-step" in text and "--method" not in text.split("Try:")[1].split("`")[0]
    em = xr.Dataset(attrs={"dt": 1e-5, "method": "euler-maruyama", "noise_scale": 1.0})
    text = _all_stopped_hint(em, _stopped(n_exited=2))
    assert "smaller --dt (e.g. 1e-06)" in text and "--method trapezoidal" in text
    assert "--noise-scale 0" in text


@pytest.mark.parametrize("columns", [60, 80])
def test_the_stiffness_table_keeps_every_number_whole(columns, monkeypatch):
    """With complex modes of four digits the table was wider than 80 columns and split
    numbers across lines (``0.0001`` / ``7``)."""
    import io
    from types import SimpleNamespace

    from rich.console import Console

    from fuzzybct import cli

    agents = [SimpleNamespace(agent=i, q=0.0123, u0=-1.23e5, z0_ratio=0.0952, xi_inf=157.08,
                              fastest0=complex(-1.23e4, 4.5e3), limit0=1.7e-5,
                              fastest_late=complex(-3.81e4, -2.2e4), limit_late=1.07e-5)
              for i in (1, 10000)]
    d = SimpleNamespace(agents=agents, network_fastest0=None, network_limit0=None,
                        late_note="after T_s", coupling0=[], coupling_run=[],
                        recommendations=[])
    buf = io.StringIO()
    monkeypatch.setattr(cli, "console", Console(file=buf, width=columns))
    cli._print_diagnosis(d)
    out = buf.getvalue()
    assert max(len(line) for line in out.splitlines()) <= columns
    assert "\u2026" not in out
    assert "limit [s]" in " ".join(out.split())   # a unit, not markup
    for number in ("0.0123", "-1.23e5", "0.0952", "157", "-1.23e4+4.5e3j", "1.7e-5",
                   "-3.81e4-2.2e4j", "1.1e-5", "10000"):
        assert any(number in line.split() for line in out.splitlines()), number
