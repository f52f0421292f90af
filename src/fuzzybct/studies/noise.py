"""Noise level against the funnel: where the paper's "with probability" meets the simulation.

Theorem 1 promises that all signals are SGUUB *in probability* and that the
consensus errors stay in the funnel ``|z_i1| < sigma(t)`` (objective (b),
Remark 2).  :func:`noise_study` scales every diffusion term of a scenario by a
factor ``s`` (``noise_scale``; ``s = 1`` is the printed noise), simulates
``paths`` sample paths per scale and measures, per scale:

``p_exit``
    share of paths that left the funnel (``|z_i1| >= sigma``; the path stops),
    with a Wilson 95 % interval;
``p_div``
    share of paths whose state diverged (non-finite or above
    :data:`fuzzybct.simulation.DIVERGENCE_LIMIT`), kept apart from ``p_exit``:
    explicit Euler-Maruyama's stability limit shrinks as the noise grows
    (DESIGN.md section 3), so a divergence may be a numerical instability of
    the integrator rather than a property of the loop; such rows are flagged;
``p_under``
    share of paths whose adaptive step fell below ``dt_min`` (step underflow,
    implicit methods): the integrator gave up, which is neither a funnel exit
    nor a divergence; such rows are flagged too;
``zmax``
    ``E max_{t >= T_s} max_i |z_i1|`` over the paths that ran to the end
    (the kernel's running maximum over every step), Student-t 95 % interval.

Each kind of stop has its count, Wilson interval and median time.  Every row
records its ``dt``, method and tolerances (``rtol``, ``atol``: NaN for the
fixed-step explicit method) and the mean number of accepted steps per path.  All scales use the same seed, so the
scales share their Brownian paths (the increments are scaled, not redrawn).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import xarray as xr

from fuzzybct.analysis import (Estimate, fmt, funnel_exit_probability, mean_ci, path_status,
                               stop_times, wilson_interval)
from fuzzybct.errors import ScenarioError

__all__ = ["NoiseRow", "noise_study", "noise_rows", "noise_row", "noise_markdown",
           "noise_figure", "noise_summary", "write_noise", "parse_scales",
           "DEFAULT_SCALES"]

DEFAULT_SCALES = (0.01, 0.03, 0.1, 0.3, 1.0)


@dataclass(frozen=True)
class NoiseRow:
    """One noise scale of the study.

    Attributes
    ----------
    scale : float
        ``noise_scale`` (1 = the paper's printed noise).
    dt : float
    method : str
    paths : int
    horizon : float
    rtol, atol : float
        Tolerances of an adaptive implicit run (NaN for explicit EM).
    steps : float
        Mean accepted steps per path (a fixed-step explicit run: the time each
        path ran, to its stop or the horizon, over ``dt``; NaN when unknown).
    noise : str
        Source of the Brownian increments: ``"pcg64"``, ``"philox"`` (in-kernel
        counter-based normals) or ``"tree"`` (each path's virtual Brownian tree, which
        the implicit methods always read).
    exited, diverged, underflow : int
        Paths that left the funnel / diverged / hit the step floor.
    p_exit, p_div, p_under : tuple of float
        ``(p, lo, hi)``, Wilson 95 %.
    median_stop : float
        Median time at which the stopped paths stopped (NaN if none).
    median_exit, median_div, median_under : float
        Median stop time of each kind (NaN if none).
    zmax : Estimate
        ``E max_{t >= T_s} max_i |z_i1|`` over the paths that ran to the end.
    flag : str
        Empty, or why the row needs care (divergence ended paths).
    """

    scale: float
    dt: float
    method: str
    paths: int
    horizon: float
    exited: int
    diverged: int
    p_exit: tuple
    p_div: tuple
    median_stop: float
    zmax: Estimate
    flag: str
    underflow: int = 0
    p_under: tuple = (0.0, 0.0, 1.0)
    median_exit: float = float("nan")
    median_div: float = float("nan")
    median_under: float = float("nan")
    rtol: float = float("nan")
    atol: float = float("nan")
    steps: float = float("nan")
    noise: str = "pcg64"


def parse_scales(text: str) -> list[float]:
    """Parse ``"0.01,0.03,0.1"`` into a list of positive floats.

    Parameters
    ----------
    text : str

    Returns
    -------
    list of float

    Raises
    ------
    ScenarioError
        ``field="--scales"`` for an empty list or a value that is not a
        finite number >= 0.
    """
    out = []
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        try:
            v = float(part)
        except ValueError:
            raise ScenarioError("must be a comma-separated list of numbers", field="--scales",
                                value=text) from None
        if not (math.isfinite(v) and v >= 0):
            raise ScenarioError("every scale must be a finite number >= 0", field="--scales",
                                value=part)
        out.append(v)
    if not out:
        raise ScenarioError("needs at least one scale", field="--scales", value=text)
    return out


def noise_row(ds: xr.Dataset) -> NoiseRow:
    """Summarise one result of the study (one noise scale).

    Parameters
    ----------
    ds : xarray.Dataset
        A result of :func:`fuzzybct.simulation.simulate`.

    Returns
    -------
    NoiseRow
    """
    fe = funnel_exit_probability(ds)
    st = path_status(ds)
    zm = np.asarray(ds.max_abs_z_after_settling.transpose("path", "agent").values, float)
    zm = zm[st["alive"]]
    with np.errstate(invalid="ignore"):
        per = np.array([np.nanmax(r) if np.isfinite(r).any() else np.nan for r in zm])
    method = str(ds.attrs["method"])
    implicit = "rtol" in ds.attrs
    adaptive = implicit and bool(int(ds.attrs.get("adaptive", 1)))
    flags = []
    if fe["diverged"]:
        how = (f"{method} at dt = {fmt(ds.attrs['dt'])}" if not adaptive else
               f"{method}, rtol = {fmt(ds.attrs['rtol'])}")
        flags.append(f"divergence ended {fe['diverged']}/{fe['n']} paths: a numerical "
                     f"({how}) or real instability; rerun at a smaller "
                     f"{'tolerance' if adaptive else 'dt'} or with another method to tell")
    if fe["underflow"]:
        flags.append(f"step underflow ended {fe['underflow']}/{fe['n']} paths (the adaptive "
                     f"step fell below dt_min = {fmt(ds.attrs.get('dt_min', float('nan')))} "
                     "s): undecided, neither a funnel exit nor a divergence")
    if "accepted_steps" in ds:
        steps = float(np.mean(np.asarray(ds["accepted_steps"].values, float)))
    elif not implicit:   # fixed step: the steps each path took before it stopped
        hz = float(ds.attrs["horizon"])
        ran = np.where(st["stopped"], np.nan_to_num(stop_times(ds), nan=hz), hz)
        steps = float(np.mean(ran)) / float(ds.attrs["dt"])
    else:
        steps = float("nan")
    nan = float("nan")
    return NoiseRow(scale=float(ds.attrs["noise_scale"]), dt=float(ds.attrs["dt"]),
                    method=method, paths=fe["n"],
                    horizon=float(ds.attrs["horizon"]), exited=fe["exited"],
                    diverged=fe["diverged"], p_exit=fe["p_exit"], p_div=fe["p_div"],
                    median_stop=fe["median_stop_time"], zmax=mean_ci(per),
                    flag="; ".join(flags), underflow=fe["underflow"], p_under=fe["p_under"],
                    median_exit=fe["median_exit_time"], median_div=fe["median_div_time"],
                    median_under=fe["median_under_time"],
                    rtol=float(ds.attrs["rtol"]) if implicit else nan,
                    atol=float(ds.attrs["atol"]) if implicit else nan, steps=steps,
                    noise=str(ds.attrs.get("noise", "pcg64")))


def noise_rows(datasets: Sequence[xr.Dataset]) -> list[NoiseRow]:
    """:func:`noise_row` of every result, sorted by noise scale.

    Parameters
    ----------
    datasets : sequence of xarray.Dataset

    Returns
    -------
    list of NoiseRow
    """
    return sorted((noise_row(ds) for ds in datasets),
                  key=lambda r: (r.scale, r.method, r.dt,
                                 -r.rtol if math.isfinite(r.rtol) else 0.0))


def noise_study(scenario, scales: Sequence[float] = DEFAULT_SCALES, *, paths: int = 4,
                dt: float | None = None, horizon: float | None = None, seed: int = 0,
                method: str | None = None, rtol: float | None = None,
                atol: float | None = None, record_every: float | None = None,
                noise: str = "philox", threads: int | None = None,
                progress: bool | None = None,
                log: Callable[[str], None] | None = None, workers: int = 1,
                scheduler: str | None = None, paths_per_task: int | None = None,
                executor=None) -> list[xr.Dataset]:
    """Simulate a scenario at several noise scales (same seed, same Brownian paths).

    The scales and blocks of ``paths_per_task`` paths run as tasks of the execution
    layer (:mod:`fuzzybct._cluster`): in this process, on a local Dask cluster of
    `workers` processes or on the scheduler `scheduler`; the merged result of each
    scale is bit-identical to one :func:`fuzzybct.simulation.simulate` call of all
    its paths (but for the wall time).

    Parameters
    ----------
    scenario : str, Path or Scenario
        A built-in name, a TOML file or a loaded scenario.
    scales : sequence of float
        Values of ``noise_scale``.
    paths : int
        Sample paths per scale.
    dt, horizon, method : optional
        Override the scenario's values (default horizon: ``T_s + 2`` s, at
        most the scenario's horizon).
    rtol, atol : float, optional
        Tolerances of the adaptive implicit methods (``"trapezoidal"``,
        ``"backward-euler"``), passed to :func:`fuzzybct.simulation.simulate`
        and recorded in every row; default: the scenario's.
    seed : int
        Root seed; every scale uses it.
    record_every : float, optional
        Sampling interval (default ``max(dt, 0.01)``, rounded down to a whole number of
        steps of ``dt``).
    noise : {"pcg64", "philox", "tree"}
        Brownian increments of explicit EM (:func:`fuzzybct.simulation.simulate`):
        ``"philox"`` (the default) draws them inside the kernel (fastest); ``"pcg64"``
        in NumPy from each path's generator (the default of earlier versions);
        ``"tree"`` reads each path's virtual Brownian tree, the paths that the implicit
        methods and the stiff convergence study read, so EM rows and implicit rows of
        one study share their Brownian paths.
    threads : int, optional
        Kernel threads of each task (default: all in this process, the worker's
        share on a cluster).
    progress : bool, optional
        Kept for compatibility: the simulations run as tasks without a progress
        bar; `log` reports each scale as it completes.
    log : callable, optional
        Called with one line per scale (progress messages) and about the cluster.
    workers : int
        Worker processes of a local Dask cluster (1: this process).
    scheduler : str, optional
        Address of a Dask scheduler (default ``$FUZZYBCT_SCHEDULER``).
    paths_per_task : int, optional
        Paths of one task (default: all the paths of a scale in one task).
    executor : fuzzybct._cluster.Executor, optional
        An open executor to use instead (`workers`, `scheduler` ignored).

    Returns
    -------
    list of xarray.Dataset
        One result per scale, in the order of `scales`.

    Raises
    ------
    ScenarioError
        For bad options.
    """
    from fuzzybct._cluster import Executor, blocks, simulate_paths
    from fuzzybct.config import Scenario, load_scenario

    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    if not scales:
        raise ScenarioError("needs at least one scale", field="--scales", value=scales)
    if horizon is None:
        Ts = sc.performance.settling_time or 0.0
        horizon = min(sc.horizon, float(Ts) + 2.0)
    dt_used = float(dt if dt is not None else sc.dt)
    from fuzzybct.simulation import NOISE_SOURCES

    if noise not in NOISE_SOURCES:
        raise ScenarioError("must be one of " + ", ".join(map(repr, NOISE_SOURCES)),
                            field="--noise", value=noise)
    if record_every is None:
        # 0.01 s rounded down to whole steps (a dyadic dt such as 2^-17 s does not divide it)
        record_every = dt_used * max(1, math.floor(0.01 / dt_used + 1e-9))
    if isinstance(paths, bool) or int(paths) != paths or paths < 1:
        raise ScenarioError("must be an integer >= 1", field="--paths", value=paths)
    blocks(paths, paths_per_task)   # checks --paths-per-task before anything starts
    say = log or (lambda line: None)
    runs = [{"scenario": sc, "paths": paths,
             "simulate": {"seed": seed, "dt": dt, "horizon": horizon,
                          "noise_scale": float(s), "method": method,
                          "record_every": record_every, "rtol": rtol,
                          "atol": atol, "noise": noise}} for s in scales]
    count = [0]

    def done(k, ds):
        count[0] += 1
        r = noise_row(ds)
        say(f"[{count[0]}/{len(scales)}] noise scale {fmt(scales[k])}: left the funnel "
            f"{r.exited}/{r.paths}, diverged {r.diverged}/{r.paths}, step underflow "
            f"{r.underflow}/{r.paths} ({r.method}, {_step_text(r)}, "
            f"wall {ds.attrs['wall_time_s']:.1f} s)")

    if executor is not None:
        return simulate_paths(executor, runs, per_task=paths_per_task, on_done=done,
                              threads=threads)
    with Executor(workers, scheduler, log=say) as ex:
        out = simulate_paths(ex, runs, per_task=paths_per_task, on_done=done,
                             threads=threads)
        if ex.compile_summary():
            say(ex.compile_summary())
    return out


def _p(t) -> str:
    p, lo, hi = t
    return f"{fmt(p)} [{fmt(lo)}, {fmt(hi)}]"


def _step_text(r: NoiseRow) -> str:
    """``dt = ...`` for a fixed step, ``rtol = ..., atol = ...`` for an adaptive run."""
    if math.isfinite(r.rtol):
        return f"rtol = {fmt(r.rtol)}, atol = {fmt(r.atol)}"
    return f"dt = {fmt(r.dt)}" + {"tree": ", Brownian tree", "philox": ", Philox increments"}.get(
        r.noise, "")


def _kind(count: int, r: NoiseRow, p, med: float) -> str:
    """``k/n``, Wilson interval and median time of one kind of stop (table cells)."""
    return f"{count}/{r.paths} | {_p(p)} | {fmt(med) if count else '-'}"


def noise_markdown(rows: Sequence[NoiseRow], *, scenario: str = "",
                   reconstruction: str = "") -> str:
    """The study's table in markdown (with its caption and flags).

    Parameters
    ----------
    rows : sequence of NoiseRow
    scenario : str
        Named in the caption.
    reconstruction : str
        The topology reconstruction (R13), stated in the caption.

    Returns
    -------
    str
    """
    head = ("| noise scale | method | dt [s] | rtol | atol | steps per path | paths | "
            "horizon [s] | left the funnel | P(left) [95 % CI] | median exit [s] | "
            "diverged | P(diverged) [95 % CI] | median divergence [s] | step underflow | "
            "P(underflow) [95 % CI] | median underflow [s] | "
            "E max_{t>=T_s} max_i abs(z_i1) [95 % CI] | flag |")
    lines = []
    if scenario:
        cap = f"Noise study of `{scenario}`"
        if reconstruction:
            cap += f" (topology: {reconstruction})"
        lines += [cap + ".", ""]
    lines += [head, "|" + "---|" * 19]
    for r in rows:
        ad = math.isfinite(r.rtol)
        lines.append(
            f"| {fmt(r.scale)} | {r.method} | {'adaptive' if ad else fmt(r.dt)} | "
            f"{fmt(r.rtol) if ad else '-'} | {fmt(r.atol) if ad else '-'} | "
            f"{fmt(r.steps) if math.isfinite(r.steps) else '-'} | {r.paths} | "
            f"{fmt(r.horizon)} | {_kind(r.exited, r, r.p_exit, r.median_exit)} | "
            f"{_kind(r.diverged, r, r.p_div, r.median_div)} | "
            f"{_kind(r.underflow, r, r.p_under, r.median_under)} | "
            f"{r.zmax.text() if r.zmax.n else 'n/a (no path ran to the end)'} | "
            f"{'**' + r.flag + '**' if r.flag else ''} |")
    return "\n".join(lines) + "\n"


def noise_summary(rows: Sequence[NoiseRow], sigma_inf: float | None = None) -> str:
    """A plain-words reading of the table (computed from the rows).

    Parameters
    ----------
    rows : sequence of NoiseRow
    sigma_inf : float, optional
        The funnel's final width, to compare ``zmax`` with.

    Returns
    -------
    str
    """
    if not rows:
        return ""
    safe = [r for r in rows if r.exited == 0 and r.diverged == 0 and r.underflow == 0]
    bad = [r for r in rows if r.exited or r.diverged or r.underflow]
    parts = []
    if safe:
        parts.append("no path left the funnel, diverged or hit the step floor at noise scale "
                     + ", ".join(f"{fmt(r.scale)} ({r.method}, {_step_text(r)})" for r in safe))
    if bad:
        parts.append("paths stopped at noise scale " + ", ".join(
            f"{fmt(r.scale)} ({r.method}, {_step_text(r)}: {r.exited}/{r.paths} left the "
            f"funnel, {r.diverged}/{r.paths} diverged, {r.underflow}/{r.paths} step "
            "underflow)" for r in bad))
    text = "; ".join(parts) + "."
    if any(r.diverged for r in rows):
        text += (" Rows with divergence are flagged: explicit Euler-Maruyama's stability limit "
                 "shrinks as the noise grows, so these paths may have been ended by the "
                 "integrator rather than by the loop.")
    if any(r.underflow for r in rows):
        text += (" Rows with step underflow are flagged: the adaptive step fell below dt_min, "
                 "so the integrator gave up; these paths are counted neither as funnel exits "
                 "nor as paths that held.")
    if sigma_inf is not None and safe:
        worst = max(safe, key=lambda r: r.zmax.value if r.zmax.n else -1)
        if worst.zmax.n:
            text += (f" Where every path held, E max |z_i1| after T_s was at most "
                     f"{fmt(worst.zmax.value)} against sigma_inf = {fmt(sigma_inf)}.")
    for r in bad:
        if r.scale != 1.0:
            continue
        kept = r.paths - r.exited - r.diverged - r.underflow
        p, lo, hi = wilson_interval(kept, r.paths)
        text += (f" At the printed noise (scale 1, {r.method}) {kept}/{r.paths} paths ran to "
                 f"the end of the {fmt(r.horizon)} s horizon ({r.exited} left the funnel, "
                 f"{r.diverged} diverged, {r.underflow} step underflow, median stop at "
                 f"{fmt(r.median_stop)} s, {_step_text(r)}): ")
        if r.exited:
            text += ("paths left the funnel, so the simulation does not reproduce the funnel "
                     "at the printed noise. The paper's guarantee is one in probability; the "
                     "measured probability of keeping the funnel over the horizon is "
                     f"{fmt(p)} [{fmt(lo)}, {fmt(hi)}] (Wilson 95 %).")
        else:
            text += ("no path was seen to leave the funnel; the runs were ended by the "
                     "integrator (divergence or step underflow), so this row neither "
                     "confirms nor refutes the funnel at the printed noise.")
    return text


def noise_figure(rows: Sequence[NoiseRow], *, sigma_inf: float | None = None,
                 title: str = ""):
    """Funnel-exit / divergence probability and E max |z| against the noise scale.

    Parameters
    ----------
    rows : sequence of NoiseRow
    sigma_inf : float, optional
        Drawn as a horizontal line in the right panel.
    title : str
        Figure title (scenario, topology, dt).

    Returns
    -------
    matplotlib.figure.Figure
        Left: P(left the funnel) and P(diverged) with Wilson intervals (log x).
        Right: E max_{t >= T_s} max_i |z_i1| with its interval (log-log).
    """
    from matplotlib.figure import Figure

    rows = list(rows)
    s = np.array([max(r.scale, 1e-12) for r in rows])

    def group(r):   # one curve per method and setting (rtol, or the fixed dt)
        return (r.method, f"rtol {r.rtol:g}" if math.isfinite(r.rtol) else f"dt {r.dt:.3g}")

    methods = sorted({group(r) for r in rows})
    # several methods: the legend goes below the panels (a column each), not over the points
    fig = Figure(figsize=(7.16, 3.0 + (0.18 * len(methods) if len(methods) > 1 else 0.0)),
                 layout="constrained")
    ax, ax2 = fig.subplots(1, 2)
    styles = ("-", "--", ":", "-.")
    for j, (meth, setting) in enumerate(methods):
        sel = [i for i, r in enumerate(rows) if group(r) == (meth, setting)]
        tag = f"{meth} {setting}"
        suffix = "" if len(methods) == 1 else f":{tag}"
        for key, lab, col, mk in (("p_exit", "left the funnel", "tab:red", "o"),
                                  ("p_div", "diverged", "tab:purple", "s"),
                                  ("p_under", "step underflow", "tab:orange", "^")):
            p = np.array([getattr(rows[i], key)[0] for i in sel])
            lo = np.array([getattr(rows[i], key)[1] for i in sel])
            hi = np.array([getattr(rows[i], key)[2] for i in sel])
            ax.errorbar(s[sel], p, yerr=[p - lo, hi - p], color=col, marker=mk, capsize=3,
                        linestyle=styles[j % len(styles)],
                        label=f"P({lab}){'' if len(methods) == 1 else ', ' + tag}",
                        gid=f"noise:{key}{suffix}")
    ax.set_xscale("log")
    ax.set_ylim(-0.05, 1.05)
    ax.set_xlabel("noise scale (1 = printed)")
    ax.set_ylabel("probability over the horizon")
    if len(methods) == 1:
        ax.legend(loc="center left", fontsize=7)
    else:
        handles, labels = ax.get_legend_handles_labels()
        fig.legend(handles, labels, loc="outside lower center", ncol=3, fontsize=6)
    flagged = [r for r in rows if r.flag]
    for r in flagged:
        ax.annotate("flag", (max(r.scale, 1e-12), max(r.p_div[0], r.p_under[0])),
                    textcoords="offset points", xytext=(-14, -12), fontsize=6,
                    color="tab:purple")
    z = np.array([r.zmax.value if r.zmax.n else np.nan for r in rows])
    zlo = np.array([r.zmax.lo if r.zmax.n > 1 else np.nan for r in rows])
    zhi = np.array([r.zmax.hi if r.zmax.n > 1 else np.nan for r in rows])
    ok = np.isfinite(z)
    if ok.any():
        err = np.vstack([np.where(np.isfinite(zlo), z - zlo, 0), np.where(np.isfinite(zhi),
                                                                          zhi - z, 0)])
        for j, g in enumerate(methods):
            sel = np.array([group(r) == g for r in rows]) & ok
            if not sel.any():
                continue
            ax2.errorbar(s[sel], z[sel], yerr=err[:, sel], marker="o", capsize=3,
                         linestyle=styles[j % len(styles)],
                         label="E max$_{t\\geq T_s}$ max$_i |z_{i1}|$"
                         + ("" if len(methods) == 1 else f", {g[0]} {g[1]}"),
                         gid="noise:zmax" + ("" if len(methods) == 1 else f":{g[0]} {g[1]}"))
        ax2.set_yscale("log")
    else:
        ax2.text(0.5, 0.5, "no path ran to the end", transform=ax2.transAxes, ha="center")
    if sigma_inf is not None:
        ax2.axhline(sigma_inf, color="black", linestyle="--", linewidth=0.9,
                    label=f"$\\sigma_\\infty$ = {sigma_inf:g}", gid="noise:sigma_inf")
    ax2.set_xscale("log")
    ax2.set_xlabel("noise scale (1 = printed)")
    ax2.set_ylabel("E max$_{t\\geq T_s}$ max$_i |z_{i1}|$\n(paths that ran to the end)")
    ax2.legend(loc="best", fontsize=7)
    if title:
        import textwrap

        fig.suptitle("\n".join(textwrap.wrap(title, 150)), fontsize=7)
    return fig


def write_noise(datasets: Sequence[xr.Dataset], out, *, stem: str = "noise",
                overwrite: bool = False, save_results: bool = True) -> dict[str, Path]:
    """Write the study: results (netCDF), table (markdown, CSV) and figure (PNG, PDF).

    Parameters
    ----------
    datasets : sequence of xarray.Dataset
        The results of :func:`noise_study`.
    out : path
        Folder (created if missing).
    stem : str
        File name stem.
    overwrite : bool
        Replace existing files.
    save_results : bool
        Also write one ``<stem>_scale<s>.nc`` per scale.

    Returns
    -------
    dict
        ``"markdown"``, ``"csv"``, ``"png"``, ``"pdf"`` -> path, and
        ``"results"`` -> list of paths.

    Raises
    ------
    ScenarioError
        If a file exists (and not `overwrite`) or cannot be written.
    """
    from fuzzybct.io import output_folder, save_dataset
    from fuzzybct.plotting import save_figure

    out = Path(out)
    md, cp = output_folder(out, [f"{stem}.md", f"{stem}.csv", f"{stem}.png", f"{stem}.pdf"],
                           overwrite=overwrite)[:2]
    rows = noise_rows(datasets)
    ds0 = datasets[0]
    scen = str(ds0.attrs.get("scenario", ""))
    recon = str(ds0.attrs.get("reconstruction", ""))
    sinf = float(ds0.attrs.get("sigma_inf", float("nan")))
    files: dict = {"results": []}
    if save_results:
        def key(ds):
            return (str(ds.attrs["method"]), float(ds.attrs.get("rtol", float("nan"))))
        mixed = len({repr(key(ds)) for ds in datasets}) > 1
        for ds in datasets:
            tag = ""
            if mixed:
                m, tol = key(ds)
                tag = f"_{m}" + (f"_rtol{fmt(tol)}" if math.isfinite(tol) else "")
            p = out / f"{stem}_scale{fmt(ds.attrs['noise_scale'])}{tag}.nc"
            files["results"].append(save_dataset(ds, p, overwrite=overwrite))
    md.write_text(noise_markdown(rows, scenario=scen, reconstruction=recon) + "\n"
                  + noise_summary(rows, sinf) + "\n", encoding="utf-8")
    files["markdown"] = md
    with open(cp, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["noise_scale", "dt", "method", "rtol", "atol", "steps", "paths", "horizon",
                    "exited", "p_exit", "p_exit_lo", "p_exit_hi", "median_exit",
                    "diverged", "p_div", "p_div_lo", "p_div_hi", "median_div",
                    "underflow", "p_under", "p_under_lo", "p_under_hi", "median_under",
                    "median_stop", "zmax", "zmax_lo", "zmax_hi", "zmax_n", "flag"])
        for r in rows:
            w.writerow([r.scale, r.dt, r.method, r.rtol, r.atol, r.steps, r.paths, r.horizon,
                        r.exited, *r.p_exit, r.median_exit, r.diverged, *r.p_div,
                        r.median_div, r.underflow, *r.p_under, r.median_under,
                        r.median_stop, r.zmax.value, r.zmax.lo, r.zmax.hi, r.zmax.n,
                        r.flag])
    files["csv"] = cp
    title = (f"noise study: {scen} (topology: {recon}); dt = "
             f"{', '.join(sorted({fmt(r.dt) for r in rows}))} s, "
             f"{', '.join(sorted({r.method for r in rows}))}, "
             f"{', '.join(str(p) for p in sorted({r.paths for r in rows}))} paths, horizon "
             f"{', '.join(fmt(h) for h in sorted({r.horizon for r in rows}))} s")
    fig = noise_figure(rows, sigma_inf=sinf if math.isfinite(sinf) else None, title=title)
    png, pdf = save_figure(fig, out, stem)
    files["png"], files["pdf"] = png, pdf
    return files
