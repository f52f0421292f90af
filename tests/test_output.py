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
    # (uses the kernel compiled by the fixture) record_every beyond the horizon records
    # t = 0 only, and the attribute says 1 s (it used to say 1e-05)
    from fuzzybct.simulation import simulate

    ds = simulate("numerical", horizon=0.01, dt=1e-5, record_every=1.0, progress=False)
    assert ds.time.values.tolist() == [0.0] and ds.attrs["record_every"] == 1.0
    assert ds.attrs["horizon"] == 0.01 and ds.attrs["dt"] == 1e-5
