"""Figures of the paper's Section VI (Figs. 2-16) drawn from a result Dataset.

Every function takes a result of :func:`fuzzybct.simulation.simulate` (or one
read back with :func:`fuzzybct.io.load_result`) and returns a
:class:`matplotlib.figure.Figure`. No pyplot is used: figures are built with
``Figure`` directly (Agg/PDF canvases), so nothing touches global state and the
module works without a display.

===================  ======================================  ==================
function             what                                    paper (numerical /
                                                             vehicles)
===================  ======================================  ==================
:func:`plot_outputs`     outputs y_i with +-y_r                  Fig. 2 / Fig. 10
:func:`plot_errors`      z_i1 in the funnel +-sigma(t), zoom     Fig. 3 / Fig. 11
                         on t >= T_s (comparison FTPF:           (Fig. 4 / Fig. 12)
                         ``attrs["performance"]`` says
                         "classic" or "inferred")
:func:`plot_actuators`   u_ih and omega_ih of one follower,      Figs. 5-8 /
                         fault windows shaded                    Figs. 13-16
:func:`plot_all`         all of the above, written to a folder
:func:`save_figure`      PNG (300 dpi) + vector PDF
===================  ======================================  ==================

With several Monte Carlo paths each signal is drawn as its mean over the paths
(thick line), a 5-95 % band (quantiles over the paths) and up to three thin
sample paths. Paths that stopped (funnel exit, divergence, step underflow) are NaN
from then on and are left out of the statistics (``nanmean``/``nanquantile``); a
marker shows where each stopped and why (``"stop:<reason>"`` below), and the subtitle
counts them by reason and names the method (an adaptive run with its tolerances).

Figures 1 and 9 of the paper (the topologies) are missing; every title states
the topology reconstruction (``attrs["reconstruction"]``, ruling R13).

Artist ids (``Artist.get_gid()``), a stable interface for tests and scripts:

- ``"mean:<var>:<agent>[:<actuator>]"``  the mean line (the path itself for one path)
- ``"sample:<var>:<agent>[:<actuator>]:<path>"``  a thin sample path
- ``"band:<var>:<agent>[:<actuator>]"``  the 5-95 % band (a PolyCollection)
- ``"leader:+"``, ``"leader:-"``  y_r and -y_r
- ``"funnel:+"``, ``"funnel:-"``  +-sigma(t) (main panel; ``"funnel-zoom:..."`` in the zoom)
- ``"settling"``  the vertical line at T_s
- ``"fault:<KIND>:<agent>:<actuator>"``  a shaded fault window (a Rectangle whose
  x extent is the window, clipped to the simulated time span)
- ``"stop:<reason>"``  where paths stopped, one marker per stopped path and curve at
  its stop time and last recorded value (a PathCollection, in the legend with the
  reason): ``funnel_exit`` (circle), ``diverged`` (x: a non-finite or huge state, a
  non-finite leader or dynamics), ``step_underflow`` (triangle: the adaptive step fell
  below ``dt_min``)
"""

from __future__ import annotations

import functools
import textwrap
import tomllib
import warnings
from pathlib import Path
from typing import Sequence

import matplotlib
import numpy as np
import xarray as xr
from matplotlib.figure import Figure
from matplotlib.patches import Patch, Rectangle

from fuzzybct._outcome import agent_units, model_units, path_status
from fuzzybct.errors import ScenarioError

__all__ = ["plot_outputs", "plot_errors", "plot_actuators", "plot_all", "save_figure",
           "COLUMN_WIDTH", "DOUBLE_COLUMN_WIDTH", "FONT_SIZE"]

COLUMN_WIDTH = 3.5          # IEEE single column [in]
DOUBLE_COLUMN_WIDTH = 7.16  # IEEE double column [in]
FONT_SIZE = 8
N_SAMPLES = 3               # thin sample paths drawn with several paths
QUANTILES = (0.05, 0.95)

_RC = {
    "font.size": FONT_SIZE,
    "axes.titlesize": FONT_SIZE,
    "axes.labelsize": FONT_SIZE,
    "xtick.labelsize": FONT_SIZE - 1,
    "ytick.labelsize": FONT_SIZE - 1,
    "legend.fontsize": FONT_SIZE - 1,
    "figure.titlesize": FONT_SIZE,
    "legend.framealpha": 0.85,
    "legend.handlelength": 1.8,
    "legend.borderaxespad": 0.3,
    "axes.linewidth": 0.6,
    "axes.grid": True,
    "grid.linewidth": 0.3,
    "grid.alpha": 0.5,
    "lines.linewidth": 1.0,
    "xtick.major.width": 0.6,
    "ytick.major.width": 0.6,
    "mathtext.fontset": "dejavusans",
    "pdf.fonttype": 42,        # embed TrueType: text stays text in the PDF
    "savefig.dpi": 300,
}

_FAULT_COLOURS = {"TLOE": "tab:red", "PLOE": "tab:orange"}
_AGENT_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple",
                  "tab:brown", "tab:pink", "tab:gray", "tab:olive", "tab:cyan")


def _styled(func):
    """Run `func` under the module's rc settings (a context, no global change)."""
    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with matplotlib.rc_context(_RC):
            return func(*args, **kwargs)
    return wrapper


# ---------------------------------------------------------------------------
# what the result is
# ---------------------------------------------------------------------------

def _example(ds: xr.Dataset) -> str | None:
    """``"numerical"``, ``"vehicles"`` or None (from ``attrs["scenario"]``)."""
    name = str(ds.attrs.get("scenario", ""))
    for ex in ("numerical", "vehicles"):
        if name.startswith(ex):
            return ex
    return None


def _is_comparison(ds: xr.Dataset) -> bool:
    perf = str(ds.attrs.get("performance", "")).lower()
    return "classic" in perf or "inferred" in perf


_FIGS = {"numerical": {"outputs": 2, "errors": 3, "errors-comparison": 4, "actuators": 5},
         "vehicles": {"outputs": 10, "errors": 11, "errors-comparison": 12, "actuators": 13}}
_EXAMPLE_TEXT = {"numerical": "numerical example", "vehicles": "practical example: vehicles"}


def _paper_ref(ds: xr.Dataset, kind: str, agent: int | None = None) -> str:
    """``"cf. Fig. 3 of the paper (numerical example)"`` or ``""``."""
    ex = _example(ds)
    if ex is None:
        return ""
    if kind == "errors" and _is_comparison(ds):
        kind = "errors-comparison"
    num = _FIGS[ex][kind]
    if kind == "actuators":
        if agent is None or not 1 <= agent <= 4:   # the paper has four followers
            return ""
        num += agent - 1
    extra = ""
    if kind == "errors-comparison":
        extra = "; comparison FTPF of refs [25]-[28], inferred form (R2)"
    return f"cf. Fig. {num} of the paper ({_EXAMPLE_TEXT[ex]}{extra})"


def _unit(ds: xr.Dataset, what: str, agent: int | None = None) -> str:
    """``"[m]"``, ``"[N]"``, ``"[-]"`` (dimensionless), from the followers' models (of
    follower `agent`, 1-based, when given); in a mixed network each unit with its agents."""
    units = agent_units(ds)
    if agent is not None and 1 <= agent <= len(units):
        unit = units[agent - 1]["output" if what == "y" else "input"]
    else:
        out_u, in_u = model_units(ds)
        unit = {"y": out_u, "u": in_u}[what]
    return "[" + ("-" if unit == "1" else unit.replace("1 (agent", "- (agent")) + "]"


def _n_paths(ds: xr.Dataset) -> int:
    return int(ds.sizes.get("path", 1))


_STOPS = (   # (gid reason, key of path_status, marker, legend text)
    ("funnel_exit", "exited", "o", "left the funnel"),
    ("diverged", "diverged", "x", "diverged"),
    ("step_underflow", "underflow", "v", "step underflow (step < dt_min)"),
)
"""How a stopped path is marked: the reasons of :func:`fuzzybct._outcome.path_status`."""


def _stop_times(ds: xr.Dataset) -> np.ndarray:
    """Per path, the time it stopped (NaN: it ran to the horizon)."""
    P = _n_paths(ds)
    if "stop_time" in ds and ds["stop_time"].dims == ("path",):
        return np.asarray(ds["stop_time"].values, float)
    out = np.full(P, np.nan)
    for v in ("funnel_exit_time", "diverged_time", "step_underflow_time"):
        if v in ds and ds[v].dims == ("path",):
            out = np.where(np.isnan(out), np.asarray(ds[v].values, float), out)
    return out


def _stopped_paths(ds: xr.Dataset) -> dict[str, int]:
    """How many paths stopped for each reason of :data:`_STOPS` (only the non-zero)."""
    st = path_status(ds)
    return {text: int(st[key].sum()) for _, key, _, text in _STOPS if st[key].any()}


def _mark_stops(ax, ds: xr.Dataset, t: np.ndarray, data: np.ndarray) -> list:
    """Mark where and why the paths of `data` stopped; return the legend handles.

    Parameters
    ----------
    ax : matplotlib Axes
        The panel the curves are drawn in (its limits are kept).
    ds : xarray.Dataset
        The result (path status and stop times).
    t : ndarray, shape (time,)
    data : ndarray, shape (path, time) or (path, time, curve)
        The curves drawn, one marker per stopped path and curve at the stop time and
        the curve's last finite value (moved onto the edge of the view when outside).

    Returns
    -------
    list
        One PathCollection per reason (gid ``"stop:<reason>"``), labelled with the
        reason and the number of paths.
    """
    data = np.asarray(data, dtype=float)
    if data.ndim == 2:
        data = data[:, :, None]
    st = path_status(ds)
    if not st["n_stopped"] or data.shape[0] != st["n"]:
        return []
    when = _stop_times(ds)
    ylim = ax.get_ylim()
    ax.set_ylim(ylim)   # the markers never rescale the panel
    handles = []
    for reason, key, marker, text in _STOPS:
        xs, ys = [], []
        for p in np.flatnonzero(st[key]):
            for c in range(data.shape[2]):
                ok = np.flatnonzero(np.isfinite(data[p, :, c]))
                if not ok.size:
                    continue
                last = ok[-1]
                xs.append(when[p] if np.isfinite(when[p]) else t[last])
                ys.append(float(np.clip(data[p, last, c], *sorted(ylim))))
        if not xs:
            continue
        n = int(st[key].sum())
        colours = ({"c": "black"} if marker == "x"   # unfilled: its face is its colour
                   else {"facecolors": "none", "edgecolors": "black"})
        handles.append(ax.scatter(
            xs, ys, s=22, marker=marker, linewidths=0.9, zorder=6, **colours,
            gid=f"stop:{reason}", label=f"{text}: {n} of {st['n']} path{'s' * (st['n'] > 1)}"))
    return handles


def _details(ds: xr.Dataset) -> str:
    """One line on how the result was produced (scenario, paths, noise, step)."""
    P = _n_paths(ds)
    parts = [f"scenario {ds.attrs.get('scenario', '?')}"]
    if P > 1:
        parts.append(f"{P} paths: mean, {int(QUANTILES[0] * 100)}-{int(QUANTILES[1] * 100)} % "
                     f"band, {min(N_SAMPLES, P)} thin samples")
    else:
        parts.append("1 path")
    stopped = _stopped_paths(ds)
    if stopped:
        parts.append(f"{sum(stopped.values())} stopped early ("
                     + ", ".join(f"{n} {text}" for text, n in stopped.items()) + ")")
    if "noise_scale" in ds.attrs:
        parts.append(f"noise scale {float(ds.attrs['noise_scale']):g}")
    step = _step_text(ds)
    if step:
        parts.append(step)
    if int(ds.attrs.get("partial", 0) or 0):
        parts.append("PARTIAL (interrupted) result")
    return ", ".join(parts)


def _step_text(ds: xr.Dataset) -> str:
    """How the steps were taken: ``"dt = 1e-05 s, euler-maruyama"``, or for an
    adaptive run the method with its tolerances (its ``dt`` is not the step)."""
    method = str(ds.attrs.get("method") or "")
    if method and int(ds.attrs.get("adaptive", 0) or 0):
        text = f"{method}, adaptive"
        for tol in ("rtol", "atol"):
            if tol in ds.attrs:
                text += f", {tol} {float(ds.attrs[tol]):g}"
        return text
    parts = [f"dt = {float(ds.attrs['dt']):g} s"] if "dt" in ds.attrs else []
    if method:
        parts.append(method + (", fixed steps" if "adaptive" in ds.attrs else ""))
    return ", ".join(parts)


def _title(fig: Figure, ds: xr.Dataset, what: str, ref: str, *, extra: str = "") -> str:
    """The title block: what is shown, the paper's figure, the topology, the run."""
    width = max(40, int(fig.get_figwidth() * 21))
    _wrap = functools.partial(textwrap.wrap, width=width, break_on_hyphens=False)

    def wrap(text: str) -> list[str]:   # never break "Fig. 1" or "= 0.5"
        text = text.replace("Fig. ", "Fig.\u00a0").replace("= ", "=\u00a0")
        return _wrap(text)
    head = what + (f" - {ref}" if ref else "")
    if len(head) <= width or not ref:
        lines = wrap(head)
    else:   # what, then the paper's figure on lines of their own
        lines = wrap(what) + wrap(ref)
    recon = ds.attrs.get("reconstruction") or "not recorded"
    lines += wrap(f"topology: {recon}")
    if extra:
        lines += wrap(extra)
    lines += wrap(_details(ds))
    return "\n".join(lines)


def _scenario(ds: xr.Dataset):
    """The scenario stored in the result, or None when it cannot be read."""
    text = ds.attrs.get("scenario_toml")
    if not text:
        return None
    from fuzzybct.config import parse_scenario

    try:
        return parse_scenario(tomllib.loads(str(text)), source="scenario_toml")
    except (ScenarioError, tomllib.TOMLDecodeError, ValueError, TypeError, KeyError):
        return None


# ---------------------------------------------------------------------------
# drawing helpers
# ---------------------------------------------------------------------------

def _path_stats(a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean, lower and upper quantile over axis 0 (paths), ignoring NaN."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)   # all-NaN time slices
        mean = np.nanmean(a, axis=0)
        lo, hi = np.nanquantile(a, QUANTILES, axis=0)
    return mean, lo, hi


def _draw_signal(ax, t: np.ndarray, data: np.ndarray, *, key: str, color, label: str,
                 linestyle: str = "-", linewidth: float = 1.0, zorder: float = 3.0):
    """Draw a (path, time) signal: mean + band + samples (or the single path).

    Returns the mean line.
    """
    data = np.asarray(data, dtype=float)
    if data.ndim == 1:
        data = data[None, :]
    P = data.shape[0]
    if P == 1:
        (line,) = ax.plot(t, data[0], color=color, linestyle=linestyle, linewidth=linewidth,
                          label=label, gid=f"mean:{key}", zorder=zorder)
        return line
    mean, lo, hi = _path_stats(data)
    band = ax.fill_between(t, lo, hi, color=color, alpha=0.2, linewidth=0, zorder=zorder - 1)
    band.set_gid(f"band:{key}")
    for p in range(min(N_SAMPLES, P)):
        ax.plot(t, data[p], color=color, linestyle=linestyle, linewidth=0.35, alpha=0.6,
                gid=f"sample:{key}:{p}", zorder=zorder - 0.5)
    (line,) = ax.plot(t, mean, color=color, linestyle=linestyle, linewidth=linewidth,
                      label=label, gid=f"mean:{key}", zorder=zorder)
    return line


def _finite_max_abs(arrays: Sequence[np.ndarray]) -> float:
    vals = [np.abs(np.asarray(a, float)) for a in arrays]
    vals = [v[np.isfinite(v)] for v in vals]
    vals = [v for v in vals if v.size]
    return float(max(v.max() for v in vals)) if vals else float("nan")


def _clip_initial_peak(ax, t: np.ndarray, arrays: Sequence[np.ndarray], *,
                       ratio: float = 5.0, head: float = 0.02) -> float | None:
    """If an initial transient dwarfs the rest, zoom on the rest and say so.

    `arrays` are (..., time) arrays. The first `head` fraction of the time span
    is the transient; when its peak exceeds `ratio` times the later peak, the
    y-range is fitted to the later part and the clipped peak is returned
    (None when nothing was clipped).
    """
    if len(t) < 10:
        return None
    cut = t[0] + head * (t[-1] - t[0])
    late = t >= cut
    peak_all = _finite_max_abs(arrays)
    peak_late = _finite_max_abs([np.asarray(a)[..., late] for a in arrays])
    if not (np.isfinite(peak_all) and np.isfinite(peak_late)) or peak_late <= 0:
        return None
    if peak_all <= ratio * peak_late:
        return None
    lo = min(np.nanmin(np.asarray(a)[..., late]) for a in arrays)
    hi = max(np.nanmax(np.asarray(a)[..., late]) for a in arrays)
    pad = 0.08 * (hi - lo if hi > lo else abs(hi) + 1.0)
    ax.set_ylim(lo - pad, hi + pad)
    return peak_all


def _shade_faults(ax, windows, t0: float, t1: float, *, agent: int, actuator: int) -> set[str]:
    """Shade fault windows (start, end, kind) clipped to [t0, t1]; return the kinds."""
    kinds = set()
    for start, end, kind in windows:
        a, b = max(float(start), t0), min(float(end), t1)
        if not b > a:
            continue
        rect = Rectangle((a, 0.0), b - a, 1.0, transform=ax.get_xaxis_transform(),
                         facecolor=_FAULT_COLOURS.get(kind, "0.5"), alpha=0.13,
                         edgecolor="none", zorder=0.5, gid=f"fault:{kind}:{agent}:{actuator}")
        ax.add_patch(rect)
        ax.text(0.5 * (a + b), 0.985, kind, transform=ax.get_xaxis_transform(),
                ha="center", va="top", fontsize=FONT_SIZE - 1,
                color=_FAULT_COLOURS.get(kind, "0.3"), zorder=6)
        kinds.add(kind)
    return kinds


def _fault_text(sc, agent: int, kind: str) -> str:
    """Legend text of a fault kind with its rho / nu values for `agent` (1-based)."""
    recs = [r for r in sc.faults.to_records() if r["agent"] == agent and r["kind"] == kind]
    if kind == "TLOE":
        nus = sorted({float(r["nu"]) for r in recs})
        vals = ", ".join(f"{v:g}" for v in nus)
        return f"TLOE: total loss, $\\omega_{{ih}}$ stuck at $\\nu$ = {vals}"
    rhos = sorted({float(r["rho"]) for r in recs})
    vals = ", ".join(f"{v:g}" for v in rhos)
    return f"PLOE: partial loss, $\\omega_{{ih}} = \\rho u_{{ih}}$, $\\rho$ = {vals}"


def _new_figure(width: float, height: float) -> Figure:
    return Figure(figsize=(width, height), layout="constrained")


def _finish(fig: Figure, title: str, handles, labels, *, ncols: int, own: bool, ax=None):
    """Title + legend: outside below the axes when the figure is ours."""
    if own:
        fig.suptitle(title, fontsize=FONT_SIZE - 1, linespacing=1.25)
        # at most as many columns as fit the figure's width (6 agents: two rows)
        width_in = fig.get_figwidth()
        longest = max((len(str(lb)) for lb in labels), default=1)
        fit = max(1, int(width_in * 72 / ((longest * 0.55 + 4) * (FONT_SIZE - 1))))
        fig.legend(handles, labels, loc="outside lower center", ncols=min(ncols, fit),
                   frameon=False, columnspacing=1.2)
    elif ax is not None:
        head = []
        for line in title.split("\n"):   # what is shown and the paper's figure
            if line.startswith("topology:"):
                break
            head.append(line)
        ax.set_title(" ".join(head).replace("\u00a0", " "), fontsize=FONT_SIZE - 1)
        ax.legend(handles, labels, loc="best", ncols=max(1, ncols // 2))


def _agent_label(ds: xr.Dataset, i: int) -> str:
    agent = int(ds.agent.values[i])
    s = int(ds.gauge.values[i]) if "gauge" in ds.coords else 1
    return f"agent {agent} ($S_{{{agent}}} = {s:+d}$)"


def _maybe_save(fig: Figure, folder, stem: str) -> None:
    if folder is not None:
        save_figure(fig, folder, stem)


# ---------------------------------------------------------------------------
# figures
# ---------------------------------------------------------------------------

@_styled
def plot_outputs(ds: xr.Dataset, ax=None, *, folder=None, stem: str = "outputs") -> Figure:
    """Outputs y_i of the followers with y_r and -y_r (Figs. 2 and 10).

    Parameters
    ----------
    ds : xarray.Dataset
        A result (variables ``y`` (path, time, agent) and ``y_r`` (time)).
    ax : matplotlib Axes, optional
        Draw into it (title and legend go on the axes); by default a new
        single-column figure (3.5 in wide).
    folder : path, optional
        Also write ``<stem>.png`` and ``<stem>.pdf`` there (:func:`save_figure`).
    stem : str

    Returns
    -------
    matplotlib.figure.Figure

    Notes
    -----
    One colour per agent, legend ``agent i (S_i = +1)``; y_r and -y_r dashed.
    With several paths: the mean over paths, a 5-95 % band and up to three thin
    sample paths.
    """
    own = ax is None
    if own:
        fig = _new_figure(COLUMN_WIDTH, 3.3)
        ax = fig.add_subplot()
    else:
        fig = ax.figure
    t = ds.time.values
    yr = ds.y_r.values
    handles = [ax.plot(t, yr, color="black", linestyle="--", linewidth=0.9, label="$y_r$",
                       gid="leader:+", zorder=4)[0],
               ax.plot(t, -yr, color="0.45", linestyle="--", linewidth=0.9, label="$-y_r$",
                       gid="leader:-", zorder=4)[0]]
    y = ds.y.transpose("path", "time", "agent").values
    for i in range(ds.sizes["agent"]):
        agent = int(ds.agent.values[i])
        handles.append(_draw_signal(ax, t, y[:, :, i], key=f"y:{agent}",
                                    color=_AGENT_COLOURS[i % len(_AGENT_COLOURS)],
                                    label=_agent_label(ds, i)))
    ax.set_xlim(t[0], t[-1])
    handles += _mark_stops(ax, ds, t, y)
    ax.set_xlabel("time $t$ [s]")
    ax.set_ylabel(f"output $y_i$ {_unit(ds, 'y')}")
    title = _title(fig, ds, "Outputs $y_i$ and $\\pm y_r$", _paper_ref(ds, "outputs"))
    _finish(fig, title, handles, [h.get_label() for h in handles], ncols=3, own=own, ax=ax)
    _maybe_save(fig, folder, stem)
    return fig


@_styled
def plot_errors(ds: xr.Dataset, axes=None, *, folder=None, stem: str = "errors") -> Figure:
    """Bipartite consensus errors z_i1 inside the funnel +-sigma(t) (Figs. 3/11, 4/12).

    Parameters
    ----------
    ds : xarray.Dataset
        A result (``z`` (path, time, agent), ``sigma`` (time); attrs
        ``settling_time``, ``sigma_inf``, ``performance``).
    axes : pair of matplotlib Axes, optional
        (main, zoom); by default a new double-column figure with two panels.
    folder : path, optional
        Also write ``<stem>.png`` / ``.pdf`` there.
    stem : str

    Returns
    -------
    matplotlib.figure.Figure

    Notes
    -----
    Left: the whole horizon with +-sigma(t) and the settling time T_s. Right:
    zoom on t >= T_s with +-sigma_inf. When the result used the comparison FTPF
    (``attrs["performance"]`` mentions "classic" or "inferred") the title
    refers to Fig. 4 / 12 instead of Fig. 3 / 11.
    """
    own = axes is None
    if own:
        fig = _new_figure(DOUBLE_COLUMN_WIDTH, 3.0)
        ax, axz = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.35, 1.0]})
    else:
        ax, axz = axes
        fig = ax.figure
    t = ds.time.values
    sigma = ds.sigma.values
    z = ds.z.transpose("path", "time", "agent").values
    Ts = float(ds.attrs.get("settling_time", 0.0) or 0.0)
    sinf = float(ds.attrs.get("sigma_inf", np.nanmin(sigma)))
    unit = _unit(ds, "y")

    fun = ax.plot(t, sigma, color="black", linewidth=1.1, label="$\\pm\\sigma(t)$",
                  gid="funnel:+", zorder=4)[0]
    ax.plot(t, -sigma, color="black", linewidth=1.1, gid="funnel:-", zorder=4)
    handles = []
    for i in range(ds.sizes["agent"]):
        agent = int(ds.agent.values[i])
        handles.append(_draw_signal(ax, t, z[:, :, i], key=f"z:{agent}",
                                    color=_AGENT_COLOURS[i % len(_AGENT_COLOURS)],
                                    label=_agent_label(ds, i)))
    handles.append(fun)
    if Ts > 0:
        handles.append(ax.axvline(Ts, color="0.3", linestyle=":", linewidth=0.9,
                                  label=f"$T_s$ = {Ts:g} s", gid="settling", zorder=2))
    smax = float(np.nanmax(sigma)) if np.isfinite(sigma).any() else 1.0
    zmax = _finite_max_abs([z])
    lim = 1.12 * max(smax, min(zmax if np.isfinite(zmax) else 0.0, 2.0 * smax))
    ax.set_ylim(-lim, lim)
    ax.set_xlim(t[0], t[-1])
    handles += _mark_stops(ax, ds, t, z)
    ax.set_xlabel("time $t$ [s]")
    ax.set_ylabel(f"consensus error $z_{{i1}}$ {unit}")
    ax.set_title("(a) whole horizon", fontsize=FONT_SIZE)

    # zoom on t >= T_s
    late = t >= Ts
    tl = t[late]
    note = ""
    if tl.size:
        axz.plot(tl, sigma[late], color="black", linewidth=1.1, gid="funnel-zoom:+", zorder=4)
        axz.plot(tl, -sigma[late], color="black", linewidth=1.1, gid="funnel-zoom:-", zorder=4)
        for i in range(ds.sizes["agent"]):
            agent = int(ds.agent.values[i])
            _draw_signal(axz, tl, z[:, late, i], key=f"z-zoom:{agent}",
                         color=_AGENT_COLOURS[i % len(_AGENT_COLOURS)], label="_nolegend_")
        axz.set_xlim(tl[0], max(tl[-1], tl[0] + 1e-9))
        zl = _finite_max_abs([z[:, late, :]])
        if np.isfinite(zl):
            note = f"max $|z_{{i1}}|$ = {zl:.2g}"
        if not np.isfinite(zl):
            axz.set_ylim(-1.2 * sinf, 1.2 * sinf)
            axz.text(0.5, 0.5, "no path reached $T_s$", transform=axz.transAxes,
                     ha="center", va="center")
        elif zl >= 0.15 * sinf:
            zlim = 1.15 * max(sinf, zl)
            axz.set_ylim(-zlim, zlim)
        else:   # errors far inside the funnel: show them, name the funnel off view
            axz.set_ylim(-1.3 * zl, 1.3 * zl)
            note += " (funnel off view)"
            axz.ticklabel_format(axis="y", style="sci", scilimits=(-2, 3))
    else:
        axz.text(0.5, 0.5, f"horizon ends before $T_s$ = {Ts:g} s", transform=axz.transAxes,
                 ha="center", va="center")
    axz.set_xlabel("time $t$ [s]")
    axz.set_ylabel(f"$z_{{i1}}$ {unit}")
    zoom_title = f"(b) zoom on $t \\geq T_s$, funnel $\\pm\\sigma_\\infty$ = $\\pm${sinf:g}"
    if note:
        zoom_title += "\n" + note
    axz.set_title(zoom_title, fontsize=FONT_SIZE)

    perf = ds.attrs.get("performance", "")
    title = _title(fig, ds, "Bipartite consensus errors $z_{i1}$ in the funnel",
                   _paper_ref(ds, "errors"), extra=f"funnel: {perf}" if perf else "")
    labels = [h.get_label() for h in handles]
    _finish(fig, title, handles, labels, ncols=len(handles), own=own, ax=ax)
    _maybe_save(fig, folder, stem)
    return fig


def _n_actuators(ds: xr.Dataset, idx: int, agent: int, sc) -> int:
    if sc is not None:
        return int(sc.agents[agent - 1].n_actuators)
    u = ds.u.isel(agent=idx).transpose("actuator", ...).values
    used = [h for h in range(u.shape[0]) if np.isfinite(u[h]).any()]
    return (max(used) + 1) if used else int(ds.sizes["actuator"])


@_styled
def plot_actuators(ds: xr.Dataset, agent: int, axes=None, *, folder=None,
                   stem: str | None = None) -> Figure:
    """Actuator inputs u_ih and outputs omega_ih of one follower (Figs. 5-8, 13-16).

    Parameters
    ----------
    ds : xarray.Dataset
        A result (``u``, ``omega`` (path, time, agent, actuator); the fault
        schedule is read from ``attrs["scenario_toml"]``).
    agent : int
        The follower, **1-based** as the ``agent`` coordinate (and the paper).
    axes : sequence of matplotlib Axes, optional
        One per actuator; by default a new figure with one panel per actuator
        (double column, two panels per row).
    folder : path, optional
        Also write ``<stem>.png`` / ``.pdf`` there (default stem
        ``actuators_agent<agent>``).
    stem : str, optional

    Returns
    -------
    matplotlib.figure.Figure

    Raises
    ------
    ScenarioError
        If `agent` is not a follower of the result.

    Notes
    -----
    Panel h shows u_ih (solid) and omega_ih (dashed); the fault windows of
    actuator h are shaded (TLOE red, PLOE orange) and labelled. An initial
    transient that would flatten the rest of the curves is clipped, and its
    peak written in the panel.
    """
    agents = [int(a) for a in ds.agent.values]
    if agent not in agents:
        raise ScenarioError(f"no such follower in the result (agents {agents[0]}..{agents[-1]})",
                            field="agent", value=agent)
    idx = agents.index(agent)
    sc = _scenario(ds)
    if sc is not None and not 1 <= agent <= sc.n_agents:
        sc = None   # the stored scenario does not describe this follower
    M = min(_n_actuators(ds, idx, agent, sc), int(ds.sizes["actuator"]))
    own = axes is None
    if own:
        ncols = 1 if M == 1 else 2
        nrows = -(-M // ncols)
        width = COLUMN_WIDTH if M == 1 else DOUBLE_COLUMN_WIDTH
        fig = _new_figure(width, 1.0 + 2.2 * nrows)
        axs = list(np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False)).ravel())
        for extra in axs[M:]:
            extra.remove()
        axs = axs[:M]
    else:
        axs = list(axes)
        if len(axs) < M:
            raise ScenarioError(f"needs one Axes per actuator ({M})", field="axes",
                                value=len(axs))
        fig = axs[0].figure
    t = ds.time.values
    u = ds.u.isel(agent=idx).transpose("path", "time", "actuator").values
    om = ds.omega.isel(agent=idx).transpose("path", "time", "actuator").values
    unit = _unit(ds, "u", agent)
    kinds: set[str] = set()
    h_u = h_w = None
    stops: dict[str, object] = {}
    for h in range(M):
        ax = axs[h]
        act = int(ds.actuator.values[h])
        if sc is not None:
            try:
                windows = sc.faults.windows(agent - 1, h)
            except ScenarioError:
                windows = []
            kinds |= _shade_faults(ax, windows, float(t[0]), float(t[-1]),
                                   agent=agent, actuator=act)
        h_u = _draw_signal(ax, t, u[:, :, h], key=f"u:{agent}:{act}", color="tab:blue",
                           label="input $u_{ih}$ (eq. 33)")
        h_w = _draw_signal(ax, t, om[:, :, h], key=f"omega:{agent}:{act}", color="tab:green",
                           label="output $\\omega_{ih}$ (eq. 10)", linestyle="--",
                           linewidth=1.1, zorder=3.5)
        peak = _clip_initial_peak(ax, t, [u[:, :, h], om[:, :, h]])
        ax.set_xlim(t[0], t[-1])
        for mark in _mark_stops(ax, ds, t, u[:, :, h]):
            stops.setdefault(mark.get_gid(), mark)
        ax.set_xlabel("time $t$ [s]")
        ax.set_ylabel(f"$u_{{{agent}{act}}}$, $\\omega_{{{agent}{act}}}$ {unit}")
        panel = f"actuator h = {act}"
        if peak is not None:
            panel += f" (initial peak $|\\cdot|$ = {peak:.3g} off scale)"
        ax.set_title(panel, fontsize=FONT_SIZE)
    handles = [h_u, h_w, *stops.values()]
    for kind in ("TLOE", "PLOE"):
        if kind in kinds:
            handles.append(Patch(facecolor=_FAULT_COLOURS[kind], alpha=0.25,
                                 label=_fault_text(sc, agent, kind)))
    if sc is None:
        extra = "fault schedule not recorded in the result: windows not shaded"
    elif not kinds:
        extra = "no fault window in the simulated time span"
    else:
        extra = ""
    title = _title(fig, ds, f"Actuator inputs and outputs of follower {agent}",
                   _paper_ref(ds, "actuators", agent), extra=extra)
    _finish(fig, title, handles, [h.get_label() for h in handles], ncols=len(handles),
            own=own, ax=axs[0])
    _maybe_save(fig, folder, stem or f"actuators_agent{agent}")
    return fig


# ---------------------------------------------------------------------------
# files
# ---------------------------------------------------------------------------

@_styled
def save_figure(fig: Figure, folder, stem: str, *, overwrite: bool = True) -> list[Path]:
    """Write `fig` as ``<folder>/<stem>.png`` (300 dpi) and ``<stem>.pdf`` (vector).

    The folder is created if missing.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        The figure.
    folder : str or Path
        Output folder.
    stem : str
        File name without suffix (no folders).
    overwrite : bool
        Replace existing files (default); ``False`` refuses an existing
        ``<stem>.png`` or ``<stem>.pdf`` (the rule of ``fuzzybct run``).

    Returns
    -------
    list of Path
        [png, pdf].

    Raises
    ------
    ScenarioError
        If `stem` is empty or holds a path separator, or the files cannot be
        written.
    """
    if not stem or "/" in stem or "\\" in stem or stem in (".", ".."):
        raise ScenarioError("must be a plain file name without folders", field="stem",
                            value=stem)
    folder = Path(folder)
    png = folder / f"{stem}.png"
    pdf = folder / f"{stem}.pdf"
    if not overwrite:
        _refuse_existing([png, pdf])
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fig.savefig(png, dpi=300)
        fig.savefig(pdf, metadata={"Creator": "fuzzybct", "CreationDate": None})
    except OSError as exc:
        raise ScenarioError(f"could not write the figure ({exc.strerror or exc})",
                            field="--out", value=str(folder)) from None
    return [png, pdf]


def _refuse_existing(files) -> None:
    for f in files:
        if Path(f).exists():
            raise ScenarioError("exists (use --overwrite to replace it)", field="--out",
                                value=str(f))


def _require_run_result(ds: xr.Dataset) -> None:
    """Refuse a dataset these figures cannot draw: a sweep's summaries, or anything
    without the time series of a run (``time``, ``y``, ``y_r``)."""
    source = str(ds.encoding.get("source", ""))
    where = {"value": source} if source else {}
    if "point_digest" in ds or "grid_keys" in ds.attrs:
        raise ScenarioError("this is a sweep result (fuzzybct sweep), not a run's: use "
                            "`fuzzybct sweep-summary RESULT --out FOLDER` for its table and "
                            "figures", field="RESULT", **where)
    missing = [v for v in ("time", "y", "y_r") if v not in ds.variables]
    if missing:
        raise ScenarioError(f"has no {', '.join(map(repr, missing))}: not the result of a "
                            "run (fuzzybct run / fuzzybct.simulate), which these figures "
                            "draw", field="RESULT", **where)


def plot_all(ds: xr.Dataset, folder, *, overwrite: bool = True) -> list[Path]:
    """Write every figure of a result into `folder` (PNG + PDF each).

    Files: ``outputs``, ``errors`` (or ``errors_comparison`` for the comparison
    FTPF), ``actuators_agent<i>`` for every follower i.

    Parameters
    ----------
    ds : xarray.Dataset
        A result of :func:`fuzzybct.simulate`.
    folder : str or Path
        Output folder (created if missing).
    overwrite : bool
        Replace existing figure files (default); ``False`` refuses an existing
        file before anything is drawn (``fuzzybct plot`` without
        ``--overwrite``).

    Returns
    -------
    list of Path
        The files written, in that order.

    Raises
    ------
    ScenarioError
        For a sweep result (``fuzzybct sweep-summary`` draws those) or a dataset
        without a run's time series; for an existing file when not `overwrite`.
    """
    _require_run_result(ds)
    if not overwrite:
        stems = ["outputs", "errors_comparison" if _is_comparison(ds) else "errors"]
        stems += [f"actuators_agent{int(a)}" for a in ds.agent.values]
        _refuse_existing([Path(folder) / f"{s}.{ext}" for s in stems for ext in ("png", "pdf")])
    written: list[Path] = []
    fig = plot_outputs(ds)
    written += save_figure(fig, folder, "outputs")
    fig = plot_errors(ds)
    written += save_figure(fig, folder, "errors_comparison" if _is_comparison(ds) else "errors")
    for agent in ds.agent.values:
        fig = plot_actuators(ds, int(agent))
        written += save_figure(fig, folder, f"actuators_agent{int(agent)}")
    return written
