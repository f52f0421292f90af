"""Tests of fuzzybct.plotting: the figures show the result's data.

The results are synthetic Datasets with the layout of ``simulation._to_dataset``
(fast); one slow test plots a real simulation (``pytest -m slow``).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import xarray as xr
from matplotlib.figure import Figure

from fuzzybct import plotting
from fuzzybct.config import load_scenario
from fuzzybct.errors import ScenarioError

HORIZON = 17.0   # periodic faults: windows [5, 10) and [15, 20) -> clipped to [15, 17]


def _result(scenario="numerical-leader-only", *, paths=4, n_time=341, horizon=HORIZON,
            stop_path_at=3.0, ftpf=None, seed=1) -> xr.Dataset:
    """A synthetic result with the variables, coords and attrs of a simulation."""
    sc = load_scenario(scenario).replace(horizon=horizon, ftpf=ftpf)
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, horizon, n_time)
    N, M = sc.n_agents, 2
    gauge = np.asarray(sc.graph.gauge, float)
    y_r = np.asarray(sc.leader(t)[0], float)
    sigma = np.asarray(sc.performance(t), float)
    decay = np.exp(-5.0 * t)
    z = (0.2 * decay[None, :, None] * rng.uniform(-1, 1, (paths, 1, N))
         + 0.01 * sigma[None, :, None] * rng.standard_normal((paths, n_time, N)))
    y = gauge[None, None, :] * y_r[None, :, None] + z
    u = 3.0 * np.sin(t)[None, :, None, None] + rng.standard_normal((paths, n_time, N, M))
    omega = u.copy()
    for i in range(N):
        for h in range(M):
            for start, end, kind in sc.faults.windows(i, h):
                on = (t >= start) & (t < end)
                omega[:, on, i, h] = 1.0 if kind == "TLOE" else 0.5 * u[:, on, i, h]
    if stop_path_at is not None and paths > 1:   # the last path stops (funnel exit)
        gone = t > stop_path_at
        for a in (y, z, u, omega):
            a[-1, gone] = np.nan
    exit_t = np.full(paths, np.nan)
    if stop_path_at is not None and paths > 1:
        exit_t[-1] = stop_path_at
    d3 = ("path", "time", "agent")
    return xr.Dataset(
        {"y": (d3, y), "y_r": (("time",), y_r), "z": (d3, z), "sigma": (("time",), sigma),
         "e_star": (d3, np.tan(np.pi * z / (2 * sigma[None, :, None]))),
         "u": (d3 + ("actuator",), u), "omega": (d3 + ("actuator",), omega),
         "bipartite_error": (d3, y - gauge * y_r[None, :, None]),
         "funnel_exit_time": (("path",), exit_t),
         "diverged_time": (("path",), np.full(paths, np.nan))},
        coords={"path": np.arange(paths), "time": ("time", t, {"units": "s"}),
                "agent": np.arange(1, N + 1), "actuator": np.arange(1, M + 1),
                "gauge": ("agent", gauge.astype(np.int64))},
        attrs={"scenario": sc.name, "scenario_toml": sc.to_toml(),
               "reconstruction": sc.reconstruction, "performance": sc.performance.label,
               "settling_time": float(sc.performance.settling_time or 0.0),
               "sigma_inf": float(sc.performance.sigma_inf), "dt": 1e-5,
               "method": "euler-maruyama", "paths": paths, "noise_scale": 0.1, "partial": 0,
               "horizon": horizon, "fuzzybct_version": "test"})


@pytest.fixture(scope="module")
def ds():
    return _result()


def _by_gid(ax, gid):
    found = [a for a in list(ax.lines) + list(ax.collections) + list(ax.patches)
             if a.get_gid() == gid]
    assert found, f"no artist with gid {gid!r}"
    return found


def _one(ax, gid):
    (a,) = _by_gid(ax, gid)
    return a


def _nanmean(a):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(a, axis=0)


def _close(a, b):
    np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), rtol=0, atol=1e-12,
                               equal_nan=True)


def _title(fig: Figure) -> str:
    """The figure's title block, with line breaks as spaces."""
    text = fig._suptitle.get_text() if fig._suptitle is not None else ""
    return " ".join(text.split())


# ---------------------------------------------------------------------------
# outputs (Figs. 2 / 10)
# ---------------------------------------------------------------------------

def test_outputs_lines_are_the_data(ds):
    fig = plotting.plot_outputs(ds)
    ax = fig.axes[0]
    t = ds.time.values
    _close(_one(ax, "leader:+").get_xdata(), t)
    _close(_one(ax, "leader:+").get_ydata(), ds.y_r.values)
    _close(_one(ax, "leader:-").get_ydata(), -ds.y_r.values)
    assert _one(ax, "leader:+").get_linestyle() == "--"
    assert _one(ax, "leader:-").get_linestyle() == "--"
    colours = set()
    for i, agent in enumerate(ds.agent.values):
        y = ds.y.sel(agent=agent).transpose("path", "time").values
        mean = _one(ax, f"mean:y:{agent}")
        _close(mean.get_ydata(), _nanmean(y))
        colours.add(mean.get_color())
        for p in range(3):   # three thin sample paths, the first three
            _close(_one(ax, f"sample:y:{agent}:{p}").get_ydata(), y[p])
        assert not [a for a in ax.lines if a.get_gid() == f"sample:y:{agent}:3"]
        band = _one(ax, f"band:y:{agent}")
        lo, hi = np.nanquantile(y, [0.05, 0.95], axis=0)
        ys = np.concatenate([p.vertices[:, 1] for p in band.get_paths()])
        assert np.isclose(ys.max(), hi.max()) and np.isclose(ys.min(), lo.min())
    assert len(colours) == ds.sizes["agent"]
    labels = [tx.get_text() for tx in fig.legends[0].get_texts()]
    assert "agent 2 ($S_{2} = -1$)" in labels and "agent 1 ($S_{1} = +1$)" in labels
    assert "$y_r$" in labels and "$-y_r$" in labels
    assert ax.get_xlabel() == "time $t$ [s]" and ax.get_ylabel().endswith("[-]")
    title = _title(fig)
    assert "cf. Fig. 2 of the paper (numerical example)" in title
    assert ds.attrs["reconstruction"] in title
    assert fig.get_figwidth() == pytest.approx(plotting.COLUMN_WIDTH)


def test_stopped_paths_are_left_out_without_warnings(ds):
    with warnings.catch_warnings():
        warnings.simplefilter("error")   # no "Mean of empty slice" and the like
        fig = plotting.plot_outputs(ds)
    ax = fig.axes[0]
    t = ds.time.values
    y = ds.y.sel(agent=1).transpose("path", "time").values
    mean = _one(ax, "mean:y:1").get_ydata()
    late = t > 3.0
    assert np.isfinite(mean).all()
    _close(mean[late], y[:-1, late].mean(axis=0))     # the stopped path is left out
    _close(mean[~late], y[:, ~late].mean(axis=0))
    assert "1 stopped early" in _title(fig)


def _stopped_result() -> xr.Dataset:
    """An adaptive trapezoidal result whose paths 0, 1, 2 diverged, hit the step floor
    and left the funnel at 2, 4 and 3 s (status codes, as the implicit driver writes)."""
    res = _result(paths=4, n_time=341, stop_path_at=None)
    stops = {0: (2, 2.0), 1: (3, 4.0), 2: (1, 3.0)}   # path: (status, time)
    status = np.zeros(4, np.int8)
    when = np.full(4, np.nan)
    t = res.time.values
    for p, (code, at) in stops.items():
        status[p], when[p] = code, at
        for v in ("y", "z", "u", "omega"):
            res[v].values[p, t > at] = np.nan
    res["status"] = (("path",), status)
    res["stop_time"] = (("path",), when)
    res["funnel_exit_time"] = (("path",), np.where(status == 1, when, np.nan))
    res["diverged_time"] = (("path",), np.where(status == 2, when, np.nan))
    res["step_underflow_time"] = (("path",), np.where(status == 3, when, np.nan))
    res.attrs.update(method="trapezoidal", adaptive=1, rtol=1e-3, atol=1e-6)
    return res


def _legend_labels(fig: Figure) -> list[str]:
    return [tx.get_text() for tx in fig.legends[0].get_texts()]


@pytest.mark.parametrize("draw", ["outputs", "errors", "actuators"])
def test_stops_are_marked_with_their_reason(draw):
    res = _stopped_result()
    fig = {"outputs": plotting.plot_outputs, "errors": plotting.plot_errors,
           "actuators": lambda r: plotting.plot_actuators(r, 1)}[draw](res)
    ax = fig.axes[0]
    var = {"outputs": "y", "errors": "z", "actuators": "u"}[draw]
    for reason, path, at, marker_text in (("diverged", 0, 2.0, "diverged"),
                                          ("step_underflow", 1, 4.0, "step underflow"),
                                          ("funnel_exit", 2, 3.0, "left the funnel")):
        mark = _one(ax, f"stop:{reason}")
        xy = np.asarray(mark.get_offsets())
        assert np.allclose(xy[:, 0], at)   # at the stop time ...
        data = res[var].isel(path=path).transpose("time", ...).values
        data = data.reshape(data.shape[0], -1)[:, :xy.shape[0]]
        last = np.isfinite(data).all(axis=1).nonzero()[0][-1]
        lo, hi = sorted(ax.get_ylim())
        _close(np.sort(xy[:, 1]), np.sort(np.clip(data[last], lo, hi)))   # ... on the curve
        (label,) = [lb for lb in _legend_labels(fig) if lb.startswith(marker_text)]
        assert label == mark.get_label() and label.endswith(": 1 of 4 paths")
    assert not [a for a in ax.collections if (a.get_gid() or "").startswith("stop:")
                and a.get_gid()[5:] not in ("diverged", "step_underflow", "funnel_exit")]
    title = _title(fig)
    assert ("3 stopped early (1 left the funnel, 1 diverged, 1 step underflow "
            "(step < dt_min))") in title


def test_markers_keep_the_view_and_healthy_runs_have_none(ds):
    healthy = _result(paths=2, n_time=61, horizon=3.0, stop_path_at=None)
    fig = plotting.plot_outputs(healthy)
    assert not [a for a in fig.axes[0].collections if (a.get_gid() or "").startswith("stop:")]
    res = _stopped_result()
    res["z"].values[0, 200] = 1e9   # the diverging path's last value, far off the view
    res["z"].values[0, 201:] = np.nan
    res["stop_time"].values[0] = res.time.values[200]
    fig = plotting.plot_errors(res)
    ax = fig.axes[0]
    lo, hi = ax.get_ylim()
    assert hi < 10 * res.sigma.values.max()   # the view is the funnel's ...
    # ... and the marker stays in it, on its edge
    assert np.asarray(_one(ax, "stop:diverged").get_offsets())[:, 1].max() == pytest.approx(hi)


def test_subtitle_names_the_adaptive_method_and_its_tolerances(ds):
    title = _title(plotting.plot_outputs(_stopped_result()))
    assert "trapezoidal, adaptive, rtol 0.001, atol 1e-06" in title
    assert "dt =" not in title   # an adaptive run's dt is not its step
    fixed = ds.copy()
    fixed.attrs = dict(ds.attrs, method="trapezoidal", adaptive=0, rtol=1e-3)
    title = _title(plotting.plot_outputs(fixed))
    assert "dt = 1e-05 s, trapezoidal, fixed steps" in title and "rtol" not in title
    assert "dt = 1e-05 s, euler-maruyama" in _title(plotting.plot_outputs(ds))


def test_single_path_is_drawn_as_is_and_vehicles_have_units():
    one = _result("vehicles", paths=1, n_time=101, horizon=3.0)
    fig = plotting.plot_outputs(one)
    ax = fig.axes[0]
    _close(_one(ax, "mean:y:3").get_ydata(), one.y.isel(path=0).sel(agent=3).values)
    assert not [a for a in ax.lines if (a.get_gid() or "").startswith("sample:")]
    assert not ax.collections
    assert ax.get_ylabel() == "output $y_i$ [m]"
    assert "cf. Fig. 10 of the paper" in _title(fig)


def test_outputs_into_given_axes(ds):
    fig = Figure()
    ax = fig.add_subplot()
    assert plotting.plot_outputs(ds, ax=ax) is fig
    _close(_one(ax, "leader:+").get_ydata(), ds.y_r.values)
    assert ax.get_legend() is not None and "Fig. 2" in ax.get_title()


# ---------------------------------------------------------------------------
# errors (Figs. 3 / 11, comparison 4 / 12)
# ---------------------------------------------------------------------------

def test_errors_in_the_funnel(ds):
    fig = plotting.plot_errors(ds)
    ax, axz = fig.axes[:2]
    t = ds.time.values
    sigma = ds.sigma.values
    _close(_one(ax, "funnel:+").get_ydata(), sigma)
    _close(_one(ax, "funnel:-").get_ydata(), -sigma)
    _close(_one(ax, "funnel:+").get_xdata(), t)
    for agent in ds.agent.values:
        z = ds.z.sel(agent=agent).transpose("path", "time").values
        _close(_one(ax, f"mean:z:{agent}").get_ydata(), _nanmean(z))
    Ts = ds.attrs["settling_time"]
    _close(_one(ax, "settling").get_xdata(), [Ts, Ts])
    # zoom on t >= T_s: the funnel there is +-sigma_inf
    late = t >= Ts
    zp = _one(axz, "funnel-zoom:+")
    _close(zp.get_xdata(), t[late])
    _close(zp.get_ydata(), sigma[late])
    assert np.allclose(zp.get_ydata(), ds.attrs["sigma_inf"])
    _close(_one(axz, "funnel-zoom:-").get_ydata(), -sigma[late])
    z2 = ds.z.sel(agent=2).transpose("path", "time").values
    _close(_one(axz, "mean:z-zoom:2").get_ydata(), _nanmean(z2[:, late]))
    assert axz.get_xlim()[0] == pytest.approx(t[late][0])
    title = _title(fig)
    assert "cf. Fig. 3 of the paper (numerical example)" in title
    assert "improved FTPF" in title
    assert fig.get_figwidth() == pytest.approx(plotting.DOUBLE_COLUMN_WIDTH)


@pytest.mark.parametrize("scenario, fig_no", [("numerical-leader-only", 4), ("vehicles", 12)])
def test_comparison_ftpf_refers_to_figs_4_and_12(scenario, fig_no):
    res = _result(scenario, paths=2, n_time=61, horizon=3.0, ftpf="classic")
    assert "classic" in res.attrs["performance"]
    fig = plotting.plot_errors(res)
    title = _title(fig)
    assert f"cf. Fig. {fig_no} of the paper" in title and "inferred" in title
    _close(_one(fig.axes[0], "funnel:+").get_ydata(), res.sigma.values)


def test_other_scenarios_get_no_figure_number(ds):
    other = ds.copy()
    other.attrs = dict(ds.attrs, scenario="my-own-study")
    for fig in (plotting.plot_outputs(other), plotting.plot_errors(other),
                plotting.plot_actuators(other, 1)):
        title = _title(fig)
        assert "of the paper" not in title and "Fig. 1 missing" in title


# ---------------------------------------------------------------------------
# actuators (Figs. 5-8 / 13-16)
# ---------------------------------------------------------------------------

def test_actuator_lines_and_fault_windows(ds):
    fig = plotting.plot_actuators(ds, 2)
    ax1, ax2 = fig.axes[:2]
    for h, ax in ((1, ax1), (2, ax2)):
        u = ds.u.sel(agent=2, actuator=h).transpose("path", "time").values
        om = ds.omega.sel(agent=2, actuator=h).transpose("path", "time").values
        _close(_one(ax, f"mean:u:2:{h}").get_ydata(), _nanmean(u))
        _close(_one(ax, f"mean:omega:2:{h}").get_ydata(), _nanmean(om))
    # R11: actuator 1 TLOE, actuator 2 PLOE on [5, 10) and [15, 20), clipped at 17
    for h, ax, kind, other in ((1, ax1, "TLOE", "PLOE"), (2, ax2, "PLOE", "TLOE")):
        rects = _by_gid(ax, f"fault:{kind}:2:{h}")
        spans = sorted((r.get_x(), r.get_x() + r.get_width()) for r in rects)
        assert spans == [pytest.approx((5.0, 10.0)), pytest.approx((15.0, HORIZON))]
        assert not [p for p in ax.patches if (p.get_gid() or "").startswith(f"fault:{other}")]
        texts = [tx.get_text() for tx in ax.texts]
        assert texts.count(kind) == 2
    title = _title(fig)
    assert "cf. Fig. 6 of the paper (numerical example)" in title
    labels = " ".join(tx.get_text() for tx in fig.legends[0].get_texts())
    assert "TLOE" in labels and "PLOE" in labels and "0.5" in labels


def test_actuators_vehicles_numbering_and_units():
    res = _result("vehicles", paths=2, n_time=61, horizon=6.0)
    fig = plotting.plot_actuators(res, 4)
    assert "cf. Fig. 16 of the paper" in _title(fig)
    assert fig.axes[0].get_ylabel().endswith("[N]")
    spans = [(r.get_x(), r.get_x() + r.get_width())
             for r in _by_gid(fig.axes[0], "fault:TLOE:4:1")]
    assert spans == [pytest.approx((5.0, 6.0))]


def test_actuators_without_faults_in_span_and_bad_agent(ds):
    short = ds.sel(time=slice(0.0, 4.0))
    fig = plotting.plot_actuators(short, 1)
    assert not [p for p in fig.axes[0].patches if (p.get_gid() or "").startswith("fault:")]
    assert "no fault window" in _title(fig)
    with pytest.raises(ScenarioError):
        plotting.plot_actuators(ds, 5)


def test_initial_peak_is_clipped_and_named(ds):
    spiky = ds.copy(deep=True)
    spiky["u"][:, 0] = 1e6
    fig = plotting.plot_actuators(spiky, 1)
    ax = fig.axes[0]
    assert ax.get_ylim()[1] < 100.0
    assert "initial peak" in ax.get_title() and "1e+06" in ax.get_title()
    u = spiky.u.sel(agent=1, actuator=1).transpose("path", "time").values
    _close(_one(ax, "mean:u:1:1").get_ydata(), _nanmean(u))   # data not altered


# ---------------------------------------------------------------------------
# files and CLI
# ---------------------------------------------------------------------------

def test_save_figure_writes_png_and_pdf(tmp_path, ds):
    fig = plotting.plot_outputs(ds)
    files = plotting.save_figure(fig, tmp_path / "new" / "folder", "outputs")
    png, pdf = files
    assert png.name == "outputs.png" and pdf.name == "outputs.pdf"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert pdf.read_bytes()[:5] == b"%PDF-"
    assert png.stat().st_size > 10_000 and pdf.stat().st_size > 5_000
    from PIL import Image

    with Image.open(png) as im:   # 3.5 in at 300 dpi
        assert im.size[0] == pytest.approx(plotting.COLUMN_WIDTH * 300, abs=2)
    with pytest.raises(ScenarioError):
        plotting.save_figure(fig, tmp_path, "../escape")


def test_cli_plot_writes_every_figure(tmp_path):
    from fuzzybct.cli import main
    from fuzzybct.io import save_dataset

    res = _result(paths=2, n_time=61, horizon=12.0).isel(agent=[0, 1])
    nc = save_dataset(res, tmp_path / "result.nc")
    out = tmp_path / "figs"
    assert main(["plot", str(nc), "--out", str(out)]) == 0
    stems = ["outputs", "errors", "actuators_agent1", "actuators_agent2"]
    for stem in stems:
        for ext in ("png", "pdf"):
            f = out / f"{stem}.{ext}"
            assert f.is_file() and f.stat().st_size > 1000, f
    assert sorted(p.name for p in out.iterdir()) == sorted(
        f"{s}.{e}" for s in stems for e in ("png", "pdf"))


def test_cli_plot_refuses_a_missing_file(tmp_path, capsys):
    from fuzzybct.cli import main

    assert main(["plot", str(tmp_path / "nope.nc"), "--out", str(tmp_path / "f")]) == 2
    assert "error:" in capsys.readouterr().err
    assert not (tmp_path / "f").exists()


@pytest.mark.slow
def test_plot_all_of_a_real_simulation(tmp_path):
    from fuzzybct.simulation import simulate

    res = simulate("vehicles", paths=3, horizon=0.3, dt=1e-5, noise_scale=0.1)
    files = plotting.plot_all(res, tmp_path)
    assert len(files) == 2 * (2 + res.sizes["agent"])
    assert all(f.stat().st_size > 1000 for f in files)
    fig = plotting.plot_outputs(res)
    y = res.y.sel(agent=2).transpose("path", "time").values
    _close(_one(fig.axes[0], "mean:y:2").get_ydata(), _nanmean(y))
