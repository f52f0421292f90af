"""``fuzzybct reproduce``: run Section VI, write the figures, result files and a report.

:func:`reproduce` runs a :class:`Plan` (by default :func:`default_plan`): both
examples of Section VI under the paper's FTPF (Lemma 4) and under the
comparison FTPF (``ftpf="classic"``, an inference: ruling R2), the numerical
example at the printed noise level, the R13 topology variants, and a short
noise study.  Every run is saved as netCDF (``results/<run>.nc``) and drawn
with :func:`fuzzybct.plotting.plot_all` (``figures/<run>/``).

:func:`build_report` then writes ``report.md`` and ``report.html`` **from the
saved files alone**: every number in the report is computed from the result
files by :mod:`fuzzybct.analysis` (the test suite recomputes them).  The run
settings (paths, dt, horizon, method, topology reconstruction, FTPF) are read
from the files' attributes.

Layout of the output folder::

    results/<run>.nc          one per run of the plan (attrs: reproduce_*)
    figures/<run>/*.png|pdf   plot_all of each run
    noise/noise_scale<s>.nc   the noise study's runs, noise.md|csv|png|pdf
    topologies_<ex>.md        the topology study, when run with --topologies
    claims.csv                every cell of the claims tables (machine-readable)
    report.md, report.html    the report (HTML: figures linked, page under 2 MB)
"""

from __future__ import annotations

import csv
import html
import math
import os
import re
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import xarray as xr

from fuzzybct import analysis as an
from fuzzybct.config import check_tolerance
from fuzzybct.errors import ScenarioError

__all__ = ["RunSpec", "NoisePlan", "Plan", "default_plan", "estimate_seconds", "plan_lines",
           "reproduce", "build_report", "report_markdown", "render_html", "cell_markdown",
           "load_runs", "claims_table", "split_row", "EXAMPLES"]

EXAMPLES = ("numerical", "vehicles")
THROUGHPUT = 1.0e6
"""Kernel speed assumed by :func:`estimate_seconds` [agent-steps / s / thread]."""
IMPLICIT_THROUGHPUT = 1.5e4
"""Speed assumed by :func:`estimate_seconds` for an adaptive implicit run
[lane-steps / s / thread]: the adaptive trapezoidal rule on the stiff runs of
:func:`default_plan` at rtol 1e-4 (1.7e4 measured on 2 cores)."""
ADAPTIVE_STEPS_PER_SECOND = 3.0e5
"""Steps per simulated second assumed for an adaptive run: the stiff runs of
:func:`default_plan` at rtol 1e-4 take 2-8e5 before their stops (rtol 1e-3 about
a fifth of that; a calm loop far fewer)."""
STOP_AGREEMENT = an.STOP_AGREEMENT
"""``(atol, rtol)`` of :func:`fuzzybct.analysis.stop_agreement` in the report's
section "Stops at two tolerances"."""
FIGURE_SECONDS = 20.0
"""Assumed cost of plot_all for one run [s] (six figures, PNG 300 dpi + PDF)."""
COMPILE_SECONDS = 30.0
"""Assumed cost of compiling the kernel once [s]."""
MEASURED_QUIET_S = 675.0
"""Wall time of ``fuzzybct reproduce`` with :func:`default_plan` (4 paths) measured on
a quiet 2-core Linux machine (docs/results/reproduce_default.md, 2026-12-24) [s]: the
README's figure, and the reference that :func:`plan_lines` prints beside its estimate."""
MEASURED_LOADED_S = 2396.0
"""The same plan on the same kind of 2-core machine with its cores shared by other
long jobs (40 min, 2026-12-25, under the printed reading of the last step, whose coupled
variants run their whole horizon: docs/results/reproduce_default.md) [s]: the estimate is
no bound under load.  The quiet figure above was measured under the earlier r6 reading,
whose coupled variants stopped before their horizon."""


@dataclass(frozen=True)
class RunSpec:
    """One simulation of the plan.

    Attributes
    ----------
    id : str
        File stem and column name in the report.
    scenario : str
        Built-in scenario.
    example : {"numerical", "vehicles"}
    role : {"paper", "comparison", "printed-noise", "variant", "check"}
    ftpf : {"improved", "classic"}
    noise_scale : float or None
        None: the scenario's (the printed noise, 1).
    dt, horizon, record_every : float
    paths, seed : int
    method : str
    rtol : float or None
        Relative tolerance of an adaptive implicit `method` (None: the
        scenario's).
    check_rtol : float or None
        If set, the run is repeated at this tolerance on the same Brownian
        paths (run ``<id>-check``, no figures, not in the claims tables) and
        the report compares each path's stop at the two tolerances (section
        "Stops at two tolerances").
    note : str
        Why the run is set up so; ``{dt}``, ``{horizon}``, ``{paths}``,
        ``{noise_scale}``, ``{settling_time}``, ``{rtol}`` are filled in from the result
        file when the report is written (no number typed by hand).
    figures : bool
        Draw the run's figures.
    """

    id: str
    scenario: str
    example: str
    role: str
    ftpf: str = "improved"
    noise_scale: float | None = None
    dt: float = 1e-5
    horizon: float = 20.0
    paths: int = 4
    record_every: float = 0.01
    method: str = "euler-maruyama"
    seed: int = 0
    note: str = ""
    figures: bool = True
    rtol: float | None = None
    check_rtol: float | None = None

    def __post_init__(self):
        if self.check_rtol is not None and self.rtol is None:
            raise ScenarioError("a check run repeats an adaptive run: set rtol too",
                                field=f"RunSpec({self.id!r}).check_rtol",
                                value=self.check_rtol)
        for name in ("rtol", "check_rtol"):
            check_tolerance(getattr(self, name), f"RunSpec({self.id!r}).{name}")

    @property
    def adaptive(self) -> bool:
        """Whether the run takes adaptive steps (an implicit method with `rtol`)."""
        return self.rtol is not None

    def check(self) -> "RunSpec":
        """The run repeated at `check_rtol` (same seed and paths, no figures)."""
        return replace(self, id=f"{self.id}-check", role="check", rtol=self.check_rtol,
                       check_rtol=None, figures=False,
                       note=f"{self.id} repeated at rtol {self.check_rtol:g} on the same "
                            "Brownian paths, to tell the loop's stop from the tolerance's")

    def expanded(self) -> tuple:
        """This run, and its check run when `check_rtol` is set."""
        return (self, self.check()) if self.check_rtol is not None else (self,)


@dataclass(frozen=True)
class NoisePlan:
    """The noise study of the report (:mod:`fuzzybct.studies.noise`).

    By default the adaptive trapezoidal rule at rtol 1e-3 (`dt` its first
    step): above noise 0.01 explicit EM diverges on `numerical` at a time that
    moves with its step, while the implicit rule runs on until the loop stiffens
    past it (step underflow, told apart from a funnel exit;
    ``docs/results/noise_numerical.md``).  ``method="euler-maruyama"`` with
    ``rtol=None`` runs explicit EM at the fixed `dt` instead.

    Attributes
    ----------
    scenario : str
    scales : tuple of float
    paths : int
    dt, horizon, record_every : float
    seed : int
    method : str
    rtol : float or None
        Relative tolerance of an adaptive implicit `method`; None: a fixed step.
    """

    scenario: str = "numerical"
    scales: tuple = (0.01, 0.03, 0.1, 0.3, 1.0)
    paths: int = 4
    dt: float = 2.0 ** -17
    horizon: float = 2.0
    record_every: float = 2.0 ** -7
    seed: int = 0
    method: str = "trapezoidal"
    rtol: float | None = 1e-3

    def __post_init__(self):
        check_tolerance(self.rtol, "NoisePlan.rtol")

    @property
    def adaptive(self) -> bool:
        """Whether the study runs an adaptive implicit method (`rtol` set)."""
        return self.rtol is not None


@dataclass(frozen=True)
class Plan:
    """What :func:`reproduce` runs.

    Attributes
    ----------
    runs : tuple of RunSpec
    noise : NoisePlan or None
    """

    runs: tuple
    noise: NoisePlan | None = field(default_factory=NoisePlan)

    @property
    def all_runs(self) -> tuple:
        """Every simulation of the plan: each run followed by its check run, if any."""
        return tuple(x for r in self.runs for x in r.expanded())


_NOTE_NOISE = ("noise scaled by {noise_scale}: at the printed noise explicit EM paths leave "
               "the funnel or diverge early (run numerical-printed-noise, noise study)")
_NOTE_CLASSIC = ("comparison FTPF of refs [25]-[28] in its inferred form (R2), same paths "
                 "and seed as the paper's FTPF run")


_NOTE_STIFF = ("the adaptive trapezoidal rule at rtol {rtol}: where the loop stiffens past "
               "what it follows, a path stops at the step floor (step underflow), told apart "
               "from a funnel exit; explicit EM diverges there at a time that moves with its "
               "step, which cannot be told from the loop's failure")


def default_plan(paths: int = 4) -> Plan:
    """The default reproduction (about 11 minutes on 2 cores: 675 s measured).

    Parameters
    ----------
    paths : int
        Paths of every run (the noise study: ``paths`` per scale).

    Returns
    -------
    Plan
        - ``numerical`` and ``numerical-classic``: 20 s, explicit EM at
          dt = 1e-5, noise scale 0.01 (the largest of the noise study at which
          dt = 1e-5 holds);
        - ``numerical-printed-noise``: noise scale 1, 1 s, the adaptive
          trapezoidal rule at rtol 1e-3, checked at 1e-4;
        - ``vehicles`` and ``vehicles-classic``: 20 s, dt = 1e-5, printed noise;
        - ``numerical-leader-only`` (20 s, dt = 1e-5, noise 0.01);
          ``numerical-antagonistic`` (noise 0.01, 1 s), ``vehicles-cooperative``
          and ``vehicles-antagonistic`` (printed noise, 2 s, past T_s = 1.5 s):
          the adaptive trapezoidal rule at rtol 1e-3, each checked at 1e-4
          (their loops stiffen past explicit EM's reach well before the horizon);
        - the noise study of ``numerical``: scales 0.01 .. 1, 2 s, the
          adaptive trapezoidal rule at rtol 1e-3 (explicit EM diverges above
          0.01 at a time that moves with its step).

    Raises
    ------
    ScenarioError
        If `paths` < 1.
    """
    if int(paths) != paths or paths < 1:
        raise ScenarioError("must be an integer >= 1", field="--paths", value=paths)
    P = int(paths)
    implicit = {"method": "trapezoidal", "dt": 2.0 ** -17, "rtol": 1e-3, "check_rtol": 1e-4}
    runs = (
        RunSpec("numerical", "numerical", "numerical", "paper", noise_scale=0.01, paths=P,
                note=_NOTE_NOISE),
        RunSpec("numerical-classic", "numerical", "numerical", "comparison", ftpf="classic",
                noise_scale=0.01, paths=P, note=_NOTE_CLASSIC + "; " + _NOTE_NOISE),
        RunSpec("numerical-printed-noise", "numerical", "numerical", "printed-noise",
                noise_scale=1.0, horizon=1.0, paths=P, record_every=2.0 ** -10,
                note="the printed noise; " + _NOTE_STIFF + "; {horizon} s suffice: the "
                     "paths stop early", **implicit),
        RunSpec("numerical-leader-only", "numerical-leader-only", "numerical", "variant",
                noise_scale=0.01, paths=P, note="R13 variant; " + _NOTE_NOISE),
        RunSpec("numerical-antagonistic", "numerical-antagonistic", "numerical", "variant",
                noise_scale=0.01, horizon=1.0, paths=P, record_every=2.0 ** -10,
                note="R13 variant; " + _NOTE_STIFF + "; {horizon} s suffice: the paths "
                     "stop before it; " + _NOTE_NOISE, **implicit),
        RunSpec("vehicles", "vehicles", "vehicles", "paper", paths=P),
        RunSpec("vehicles-classic", "vehicles", "vehicles", "comparison", ftpf="classic",
                paths=P, note=_NOTE_CLASSIC),
        RunSpec("vehicles-cooperative", "vehicles-cooperative", "vehicles", "variant",
                horizon=2.0, paths=P, record_every=2.0 ** -10,
                note="R13 variant; " + _NOTE_STIFF + "; {paths} path(s) over {horizon} s, "
                     "past T_s = {settling_time} s", **implicit),
        RunSpec("vehicles-antagonistic", "vehicles-antagonistic", "vehicles", "variant",
                horizon=2.0, paths=P, record_every=2.0 ** -10,
                note="R13 variant; " + _NOTE_STIFF + "; {paths} path(s) over {horizon} s, "
                     "past T_s = {settling_time} s", **implicit),
    )
    return Plan(runs=runs, noise=NoisePlan(paths=P))


def _n_agents(scenario: str) -> int:
    from fuzzybct.config import load_scenario

    return load_scenario(scenario).n_agents


def estimate_seconds(plan: Plan, *, cores: int | None = None) -> dict[str, float]:
    """An estimate of the plan's wall time on idle cores (not a bound).

    Parameters
    ----------
    plan : Plan
    cores : int, optional
        Default ``os.cpu_count()``.

    Returns
    -------
    dict
        run id (and ``"noise study"``, ``"compile"``) -> seconds, from
        ``paths * horizon / dt * N`` agent-steps at :data:`THROUGHPUT` per
        thread (paths run in parallel over the cores), an adaptive run
        ``paths * horizon *`` :data:`ADAPTIVE_STEPS_PER_SECOND` lane-steps at
        :data:`IMPLICIT_THROUGHPUT`, plus :data:`FIGURE_SECONDS` per plotted
        run.  Paths that stop early cost less; other processes on the cores cost more,
        without a limit: the default plan took :data:`MEASURED_QUIET_S` on a quiet
        2-core machine (less than its estimate there: the assumed speeds are
        conservative) and :data:`MEASURED_LOADED_S` with those cores shared by other
        jobs (more).
    """
    cores = int(cores or os.cpu_count() or 1)
    out = {"compile": COMPILE_SECONDS}
    for r in plan.all_runs:
        par = min(cores, r.paths)
        if r.adaptive:
            sec = r.paths * r.horizon * ADAPTIVE_STEPS_PER_SECOND / (IMPLICIT_THROUGHPUT * par)
        else:
            sec = r.paths * r.horizon / r.dt * _n_agents(r.scenario) / (THROUGHPUT * par)
        out[r.id] = sec + (FIGURE_SECONDS if r.figures else 0.0)
    if plan.noise is not None:
        n = plan.noise
        par = min(cores, n.paths)
        if n.adaptive:
            steps = len(n.scales) * n.paths * n.horizon * ADAPTIVE_STEPS_PER_SECOND
            out["noise study"] = steps / (IMPLICIT_THROUGHPUT * par) + 5.0
        else:
            steps = len(n.scales) * n.paths * n.horizon / n.dt * _n_agents(n.scenario)
            out["noise study"] = steps / (THROUGHPUT * par) + 5.0
    return out


def _noise_text(r: RunSpec) -> str:
    return "printed" if r.noise_scale is None else f"{r.noise_scale:g}"


def _step_text(r: RunSpec) -> str:
    return f"{r.method} rtol {r.rtol:g}" if r.adaptive else f"{r.method} dt {r.dt:g} s"


def plan_lines(plan: Plan) -> list[str]:
    """The plan as printable lines (runs, paths, dt, horizon, estimated time).

    Parameters
    ----------
    plan : Plan

    Returns
    -------
    list of str
    """
    est = estimate_seconds(plan)
    lines = ["plan:"]
    for r in plan.all_runs:
        lines.append(f"  {r.id:30s} {r.scenario:24s} FTPF {r.ftpf:8s} noise "
                     f"{_noise_text(r):7s} {_step_text(r)}, {r.horizon:g} s, {r.paths} path(s)"
                     f"  ~{est[r.id]:.0f} s")
    if plan.noise is not None:
        n = plan.noise
        lines.append(f"  noise study: {n.scenario}, scales {', '.join(f'{s:g}' for s in n.scales)}"
                     f", {n.method} " + (f"rtol {n.rtol:g}" if n.adaptive else f"dt {n.dt:g} s")
                     + f", {n.horizon:g} s, {n.paths} path(s) per scale"
                     f"  ~{est['noise study']:.0f} s")
    total = sum(est.values())
    cores = int(os.cpu_count() or 1)
    lines.append(f"estimated total: about {total / 60:.1f} min on {cores} idle core"
                 f"{'s' * (cores > 1)} (an estimate, not a bound: paths that stop early "
                 "cost less, other processes on the cores cost more; the default plan took "
                 f"{MEASURED_QUIET_S / 60:.1f} min on a quiet 2-core machine and "
                 f"{MEASURED_LOADED_S / 60:.1f} min on 2 cores shared with other jobs)")
    return lines


# ---------------------------------------------------------------------------
# running the plan
# ---------------------------------------------------------------------------

def _check_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise ScenarioError("is a file, expected a folder", field="--out", value=str(out))
    if out.is_dir() and not overwrite:
        for name in ("report.md", "report.html", "results"):
            if (out / name).exists():
                raise ScenarioError("already holds a reproduction (use --overwrite)",
                                    field="--out", value=str(out))


def reproduce(out, *, plan: Plan | None = None, paths: int = 4, topologies: bool = False,
              overwrite: bool = False, log: Callable[[str], None] | None = None,
              progress: bool | None = None, workers: int = 1, scheduler: str | None = None,
              paths_per_task: int | None = None,
              saved_results: str | Path | None = None) -> dict[str, Path]:
    """Run the plan, save every result and figure, and write the report.

    Parameters
    ----------
    out : path
        Output folder (created).
    plan : Plan, optional
        Default :func:`default_plan` with `paths`.
    paths : int
        Paths per run of the default plan.
    topologies : bool
        Also run the topology studies (:mod:`fuzzybct.studies.topologies`,
        several minutes each) into `out`; otherwise the report includes the
        saved tables ``topologies_<example>.md`` of `saved_results` if given.
    overwrite : bool
        Replace an earlier reproduction in `out`.
    log : callable, optional
        Called with each progress line (default: nothing is printed).
    progress : bool, optional
        Kept for compatibility: the runs are tasks of the execution layer
        (:mod:`fuzzybct._cluster`) and report as they complete through `log`.
    workers : int
        Worker processes of a local Dask cluster (1: run in this process).
    scheduler : str, optional
        Address of a Dask scheduler to run on (default ``$FUZZYBCT_SCHEDULER``).
    paths_per_task : int, optional
        Paths of one task (default: all the paths of a run in one task); the
        results do not depend on it.
    saved_results : path, optional
        A folder of saved study tables (a checkout's ``docs/results``) whose topology
        tables and implicit reruns the report includes where `out` has none; default:
        none, the report reads `out` alone.

    Returns
    -------
    dict
        ``"report.md"``, ``"report.html"``, ``"claims.csv"`` -> path.

    Raises
    ------
    ScenarioError
        For a bad output folder or plan.
    """
    from fuzzybct._cluster import Executor, blocks, simulate_paths
    from fuzzybct.config import load_scenario
    from fuzzybct.io import save_dataset
    from fuzzybct.plotting import plot_all

    say = log or (lambda line: None)
    plan = plan or default_plan(paths)
    blocks(1, paths_per_task)               # checks --paths-per-task
    ex = Executor(workers, scheduler, log=say)   # checks --workers (starts nothing yet)
    out = Path(out)
    saved = _saved_folder(saved_results)
    _check_out(out, overwrite)
    (out / "results").mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    for line in plan_lines(plan):
        say(line)
    specs = plan.all_runs
    n_steps = len(specs) + (plan.noise is not None) + 2 * bool(topologies)
    say(f"{len(specs)} runs start together on the execution layer; each is numbered "
        f"[k/{n_steps}] when it finishes")
    runs = [{"scenario": load_scenario(r.scenario), "paths": r.paths,
             "simulate": {"seed": r.seed, "dt": r.dt, "horizon": r.horizon,
                          "noise_scale": r.noise_scale, "method": r.method,
                          "record_every": r.record_every, "ftpf": r.ftpf,
                          **({"rtol": r.rtol} if r.adaptive else {})}}
            for r in specs]

    done = [0]

    def finished(k: int, ds: xr.Dataset) -> None:
        r = specs[k]
        ds.attrs.update({"reproduce_run": r.id, "reproduce_role": r.role,
                         "reproduce_example": r.example, "reproduce_ftpf": r.ftpf,
                         "reproduce_note": r.note, "reproduce_order": k})
        if r.role == "check":
            ds.attrs["reproduce_check_of"] = r.id[:-len("-check")]
        save_dataset(ds, out / "results" / f"{r.id}.nc", overwrite=overwrite)
        fe = an.funnel_exit_probability(ds)
        done[0] += 1
        say(f"[{done[0]}/{n_steps}] {r.id}: {r.scenario}, FTPF {r.ftpf}, noise "
            f"{_noise_text(r)}, {_step_text(r)}, {r.horizon:g} s, {r.paths} path(s), "
            f"simulated in {ds.attrs['wall_time_s']:.1f} s ({time.perf_counter() - t0:.0f} s "
            f"since the start): left the funnel {fe['exited']}/{fe['n']}, diverged "
            f"{fe['diverged']}/{fe['n']}, step underflow {fe['underflow']}/{fe['n']}")
        if r.figures:
            t1 = time.perf_counter()
            plot_all(ds, out / "figures" / r.id)
            say(f"    figures in {time.perf_counter() - t1:.1f} s")

    with ex:
        simulate_paths(ex, runs, per_task=paths_per_task, on_done=finished)
        if plan.noise is not None:
            from fuzzybct.studies.noise import noise_study, write_noise

            n = plan.noise
            say(f"[{len(specs) + 1}/{n_steps}] noise study of {n.scenario} (starts now)")
            res = noise_study(n.scenario, n.scales, paths=n.paths, dt=n.dt,
                              horizon=n.horizon, seed=n.seed, record_every=n.record_every,
                              method=n.method, rtol=n.rtol,
                              log=lambda line: say("    " + line), executor=ex,
                              paths_per_task=paths_per_task)
            write_noise(res, out / "noise", overwrite=overwrite)
        if topologies:
            from fuzzybct.studies.topologies import topology_study, write_topologies

            for j, ex_name in enumerate(EXAMPLES):
                say(f"[{len(specs) + 2 + j}/{n_steps}] topology study of {ex_name}")
                res, meta = topology_study(ex_name, log=lambda line: say("    " + line),
                                           workers=max(1, ex.workers), executor=ex)
                write_topologies(res, meta, out, overwrite=overwrite)
        if ex.compile_summary():
            say(ex.compile_summary())
    files = build_report(out, saved_results=saved)
    say(f"total wall time {time.perf_counter() - t0:.0f} s")
    for f in files.values():
        say(f"wrote {f}")
    return files


# ---------------------------------------------------------------------------
# the report, from the files
# ---------------------------------------------------------------------------

def load_runs(out) -> list[xr.Dataset]:
    """The results of a reproduction, in plan order.

    Parameters
    ----------
    out : path
        The reproduction's folder (``results/*.nc``).

    Returns
    -------
    list of xarray.Dataset

    Raises
    ------
    ScenarioError
        If there is no result file.
    """
    from fuzzybct.io import load_result

    files = sorted(Path(out, "results").glob("*.nc"))
    if not files:
        raise ScenarioError("no result files (results/*.nc)", field="--out", value=str(out))
    runs = [load_result(f) for f in files]
    return sorted(runs, key=lambda ds: int(ds.attrs.get("reproduce_order", 0)))


def _rid(ds: xr.Dataset) -> str:
    return str(ds.attrs.get("reproduce_run", ds.attrs.get("scenario", "?")))


def _ex(ds: xr.Dataset) -> str:
    ex = ds.attrs.get("reproduce_example")
    if ex:
        return str(ex)
    name = str(ds.attrs.get("scenario", ""))
    return "vehicles" if name.startswith("vehicles") else "numerical"


def _note(ds: xr.Dataset) -> str:
    note = str(ds.attrs.get("reproduce_note", ""))
    vals = {"dt": an.fmt(ds.attrs["dt"]), "horizon": an.fmt(ds.attrs["horizon"]),
            "rtol": an.fmt(ds.attrs.get("rtol", float("nan"))),
            "paths": str(int(ds.sizes["path"])), "noise_scale": an.fmt(ds.attrs["noise_scale"]),
            "settling_time": an.fmt(ds.attrs.get("settling_time", float("nan")))}
    try:
        return note.format(**vals)
    except (KeyError, IndexError, ValueError):
        return note


def _step(ds: xr.Dataset) -> str:
    """The run's step: ``dt = ...`` or ``adaptive, rtol ...``."""
    if int(ds.attrs.get("adaptive", 0)):
        return f"adaptive, rtol = {an.fmt(ds.attrs.get('rtol', float('nan')))}"
    return f"dt = {an.fmt(ds.attrs['dt'])} s"


def _is_check(ds: xr.Dataset) -> bool:
    return ds.attrs.get("reproduce_role") == "check"


def _esc(text: str) -> str:
    """Escape the pipes of a markdown table cell (an escaped pipe stays escaped)."""
    return re.sub(r"(?<!\\)\|", r"\\|", str(text)).replace("\n", " ")


def split_row(line: str) -> list[str]:
    """Split a markdown table row into its cells (escaped pipes do not split).

    Parameters
    ----------
    line : str

    Returns
    -------
    list of str
    """
    s = line.strip()
    if s.startswith("|"):
        s = s[1:]
    if s.endswith("|") and not s.endswith("\\|"):
        s = s[:-1]
    return [c.strip() for c in re.split(r"(?<!\\)\|", s)]


def cell_markdown(cell: an.Cell) -> str:
    """How a claim cell is printed in the report: ``text — **verdict**``.

    Parameters
    ----------
    cell : fuzzybct.analysis.Cell

    Returns
    -------
    str
    """
    return _esc(f"{cell.text} — **{cell.verdict}**")


def _run_header(ds: xr.Dataset) -> str:
    noise = an.fmt(ds.attrs["noise_scale"])
    return _esc(f"`{_rid(ds)}` — topology: {ds.attrs.get('reconstruction') or 'not recorded'}; "
                f"FTPF: {ds.attrs.get('performance', '?')}; noise scale {noise}; "
                f"{ds.attrs.get('method', '?')}, {_step(ds)}; "
                f"{int(ds.sizes['path'])} path(s); horizon {an.fmt(ds.attrs['horizon'])} s")


def _row_title(cid: str) -> str:
    group, _, sub = cid.partition(".")
    if group == "C1" and sub == "sup":
        return "C1 read literally: max_i sup_(t>=T_s) E abs(z_i1(t))"
    if group == "C1":
        return f"C1, agent {sub}: E max_(t>=T_s) abs(z_{sub}1)"
    if group == "C5":
        return f"C5, fault window from {sub} s: E max_(t in window) max_i abs(z_i1)"
    if group == "C6":
        return "C6, " + an.TRANSIENT_NAMES[sub]
    if group == "C7":
        return f"C7: {an.SIGNALS[sub]}"
    if group == "C8":
        return f"C8, step j = {sub}: late max abs(eta_ij)"
    return f"{group}: {an.CLAIMS[group]['title']}"


def _quote(cid: str, example: str) -> str:
    group = cid.split(".")[0]
    q = an.CLAIMS[group]["quote"]
    return q[example] if q else ""


def claims_table(runs: list[xr.Dataset], example: str) -> tuple[list[str], list[list[str]],
                                                                   dict]:
    """The claims table of one example: header, rows, and the cells behind them.

    Parameters
    ----------
    runs : list of xarray.Dataset
        All results of the reproduction (those of other examples are skipped).
    example : {"numerical", "vehicles"}

    Returns
    -------
    header : list of str
        ``claim``, ``paper's words``, ``measured``, ``bound``, one column per
        run (its id, topology, FTPF, noise, dt, paths), ``overall verdict``.
    rows : list of list of str
        One row per claim (sub-claims per agent, window, signal, step).
    cells : dict
        run id -> list of :class:`fuzzybct.analysis.Cell`.
    """
    sel = [ds for ds in runs if _ex(ds) == example]
    cells = {_rid(ds): an.claim_cells(ds, _rid(ds)) for ds in sel}
    order: list[str] = []
    for ds in sel:
        for c in cells[_rid(ds)]:
            if c.claim not in order:
                order.append(c.claim)
    comp = _comparisons(sel)
    header = ["claim", "paper's words", "measured", "bound"] + [_run_header(ds) for ds in sel] \
        + ["overall verdict"]
    paper = next((ds for ds in sel if ds.attrs.get("reproduce_role") == "paper"), sel[0])
    sinf = an.fmt(paper.attrs.get("sigma_inf", float("nan")))
    rows = []
    seen_groups = set()
    for cid in order:
        group = cid.split(".")[0]
        quote = _quote(cid, example) if group not in seen_groups else "(as above)"
        seen_groups.add(group)
        spec = an.CLAIMS.get(cid, an.CLAIMS[group])
        bound = spec["bound"]
        if bound == "sigma_inf":
            bound = f"sigma_inf = {sinf}"
        measured = spec["measured"]
        if group == "C6":
            measured = an.TRANSIENT_MEASURED[cid.split(".", 1)[1]]
        row = [_esc(f"**{cid}** {_row_title(cid)}"), _esc(quote), _esc(measured), _esc(bound)]
        verdicts = {}
        for ds in sel:
            rid = _rid(ds)
            c = next((c for c in cells[rid] if c.claim == cid), None)
            if c is None:
                row.append("n/a")
                continue
            row.append(cell_markdown(c))
            verdicts[rid] = c.verdict
        if group == "C6":
            key = cid.split(".", 1)[1]
            ov = "; ".join(f"{a} vs {b}: {r['verdict']}" for (a, b), rr in comp.items()
                           for r in rr if r["metric"] == key) or "n/a (no comparison run)"
        else:
            ov = an.overall_verdict(verdicts)
        row.append(_esc(ov))
        rows.append(row)
    return header, rows, cells


def _comparisons(sel: list[xr.Dataset]) -> dict:
    """(paper run, comparison run) -> compare_transient rows, for runs of one example."""
    paper = [ds for ds in sel if ds.attrs.get("reproduce_role") == "paper"]
    comp = [ds for ds in sel if ds.attrs.get("reproduce_role") == "comparison"]
    out = {}
    for a in paper:
        for b in comp:
            if a.attrs.get("scenario") == b.attrs.get("scenario"):
                out[(_rid(a), _rid(b))] = an.compare_transient(a, b)
    return out


_RANK = {"fails": 3, "undecided": 2, "holds": 1, "n/a": 0, "see": 0}


def _group_verdicts(cells: dict) -> dict[str, dict[str, str]]:
    """claim group -> run -> the worst verdict keyword over the group's rows."""
    out: dict[str, dict[str, str]] = {}
    for rid, cs in cells.items():
        for c in cs:
            g = c.claim.split(".")[0]
            k = an.verdict_keyword(c.verdict)
            cur = out.setdefault(g, {}).get(rid)
            if cur is None or _RANK.get(k, 0) > _RANK.get(cur, 0):
                out[g][rid] = k
    return out


def _summary_table(runs: list[xr.Dataset]) -> list[str]:
    """One row per claim group, one column per example: the overall verdicts."""
    exs = [ex for ex in EXAMPLES if any(_ex(ds) == ex for ds in runs)]
    per_ex = {}
    for ex in exs:
        sel = [ds for ds in runs if _ex(ds) == ex]
        cells = {_rid(ds): an.claim_cells(ds, _rid(ds)) for ds in sel}
        gv = _group_verdicts(cells)
        comp = _comparisons(sel)
        per_ex[ex] = (gv, comp)
    rows = []
    for g, spec in an.CLAIMS.items():
        if "." in g:
            continue
        row = [_esc(f"**{g}** {spec['title']}")]
        for ex in exs:
            gv, comp = per_ex[ex]
            if g == "C6":
                parts = []
                for (a, b), rr in comp.items():
                    parts.append(f"{a} vs {b}: " + ", ".join(
                        f"{r['metric']} {an.verdict_keyword(r['verdict'])}" for r in rr))
                row.append(_esc("; ".join(parts) or "n/a"))
            else:
                row.append(_esc(an.overall_verdict(gv.get(g, {}))))
        rows.append(row)
    return _md_table(["claim"] + [f"{ex} example" for ex in exs], rows)


def _t5(t: float) -> str:
    """A stop time to 5 significant digits (stops 0.1 ms apart stay apart)."""
    return "n/a" if not math.isfinite(t) else f"{t:.5g}"


def _stops_section(runs: list[xr.Dataset]) -> list[str]:
    """Section "Stops at two tolerances": each run beside its check run, path by path."""
    checks = [ds for ds in runs if _is_check(ds)]
    if not checks:
        return []
    atol, rtol = STOP_AGREEMENT
    L = ["## Stops at two tolerances", "",
         "A path that stops at the step floor (step underflow) is neither held nor failed in "
         "the claims above.  Each run below was repeated at a tighter tolerance on the same "
         "Brownian paths (its `-check` run, not in the claims tables).  Where both runs stop "
         "a path the same way at about the same time (within "
         f"{an.fmt(atol * 1e3)} ms + {an.fmt(rtol * 100)} % of the time), the loop, not the "
         "tolerance, sets the stop: the loop stiffens past what the solver follows there.  "
         "A stop that moves with the tolerance, or a path that holds at one tolerance only, "
         "is the solver's.", ""]
    head = ["run", "path", "stop", "time [s]", "check run", "stop", "time [s]",
            "difference [ms]", "agree"]
    body = []
    summary = []
    by_id = {_rid(ds): ds for ds in runs}
    for c in checks:
        base = by_id.get(str(c.attrs.get("reproduce_check_of", "")))
        if base is None:
            continue
        rows = an.stop_agreement(base, c, atol=atol, rtol=rtol)
        ra = an.fmt(base.attrs.get("rtol", float("nan")))
        rb = an.fmt(c.attrs.get("rtol", float("nan")))
        for r in rows:
            body.append([f"`{_rid(base)}` (rtol {ra})", str(r["path"]), r["kind_a"],
                         _t5(r["time_a"]), f"`{_rid(c)}` (rtol {rb})", r["kind_b"],
                         _t5(r["time_b"]), an.fmt(r["difference"] * 1e3),
                         "yes" if r["agree"] else "**no**"])
        n_agree = sum(r["agree"] for r in rows)
        stopped = [r for r in rows if r["agree"] and r["kind_a"] != "ran to the horizon"]
        text = f"`{_rid(base)}`: {n_agree}/{len(rows)} paths agree"
        if stopped:
            kinds = sorted({r["kind_a"] for r in stopped})
            t = [r["time_a"] for r in stopped]
            text += (f"; {len(stopped)} of them stop ({', '.join(kinds)}) at "
                     f"{_t5(min(t))} .. {_t5(max(t))} s at both tolerances")
        summary.append(text + ".")
    L += _md_table(head, body) + [""]
    L += ["- " + t for t in summary] + [""]
    return L


def _md_table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return lines


def _saved_folder(saved_results) -> Path | None:
    """`saved_results` as a folder, or None; a folder that is not there is refused."""
    if saved_results is None:
        return None
    saved = Path(saved_results)
    if not saved.is_dir():
        raise ScenarioError("is not a folder", field="--saved-results", value=str(saved))
    return saved


def _find_topologies(out: Path, example: str, saved: Path | None) -> tuple[Path | None, str]:
    p = out / f"topologies_{example}.md"
    if p.is_file():
        return p, "computed by this reproduction (--topologies)"
    if saved is not None and (saved / f"topologies_{example}.md").is_file():
        return saved / f"topologies_{example}.md", (
            f"the saved table {(saved / f'topologies_{example}.md').as_posix()} of "
            f"`fuzzybct study topologies {example}` (not recomputed by this run; "
            "use --topologies)")
    return None, ""


_READINGS = ("topologies_{example}.md", "topologies_r6.md")
"""Documents among the saved results that read the implicit reruns of the topology studies
(the study of the example, with how its reruns were made; the comparison with the r6
reading of the last step)."""


def _rerun_section(out: Path, table: Path, example: str, saved: Path | None) -> list[str]:
    """What implicit reruns (in `out`, else among the `saved` results) decided about the
    graphs of the explicit topology table `table`."""
    from fuzzybct.studies.topologies import reruns_markdown

    explicit_csv = table.with_suffix(".csv")
    if not explicit_csv.is_file():
        return []
    reruns = {}
    folders = ([saved] if saved is not None else []) + [out]
    for folder in folders:                            # a rerun in `out` replaces a saved one
        for f in sorted(folder.glob(f"topologies_{example}_*.csv")):
            reruns[f.name] = f
    readings = ([(saved / r.format(example=example)).as_posix() for r in _READINGS
                 if (saved / r.format(example=example)).is_file()]
                if saved is not None else [])
    md = reruns_markdown(explicit_csv, list(reruns.values()), readings=readings)
    if not md:
        return []
    return [f"#### `{example}`: the undecided graphs rerun by an implicit rule", "",
            md.strip(), ""]


def _demote(md: str, levels: int = 2) -> str:
    return "\n".join(("#" * levels + line) if line.startswith("#") else line
                     for line in md.splitlines())


def report_markdown(out, saved_results: str | Path | None = None) -> str:
    """The report as markdown, computed from the files in `out`.

    Parameters
    ----------
    out : path
        A reproduction folder (``results/*.nc``, optional ``noise/*.nc``,
        figures, topology tables).
    saved_results : path, optional
        A folder of saved topology tables and implicit reruns (a checkout's
        ``docs/results``), used where `out` has none; default: `out` alone.

    Returns
    -------
    str

    Raises
    ------
    ScenarioError
        If there is no result file.
    """
    from fuzzybct import __version__

    out = Path(out)
    saved = _saved_folder(saved_results)
    runs = load_runs(out)
    claim_runs = [ds for ds in runs if not _is_check(ds)]
    L: list[str] = []
    L += ["# Reproduction of Section VI of the paper", "",
          f"Written by `fuzzybct reproduce` (fuzzybct {__version__}). Every number below is "
          "computed from the result files in `results/` and `noise/` by `fuzzybct.analysis`; "
          "the run settings are read from the files' attributes.", ""]
    # --- runs
    L += ["## Runs", "",
          "Each run below is one netCDF file in `results/`; its figures are in "
          "`figures/<run>/`. Topologies are reconstructions (Figs. 1 and 9 of the paper are "
          "missing; ruling R13); the comparison FTPF is an inferred form (R2).", ""]
    head = ["run", "scenario", "topology (R13 reconstruction)", "FTPF", "noise scale",
            "method", "increments", "step", "horizon [s]", "paths", "record every [s]",
            "seed", "wall [s]", "left the funnel", "diverged", "step underflow", "note"]
    rows = []
    total = 0.0
    for ds in runs:
        fe = an.funnel_exit_probability(ds)
        total += float(ds.attrs.get("wall_time_s", 0.0))
        rows.append([_esc(x) for x in (
            f"`{_rid(ds)}`", ds.attrs.get("scenario", ""), ds.attrs.get("reconstruction", ""),
            ds.attrs.get("performance", ""), an.fmt(ds.attrs["noise_scale"]),
            # files written before the source was recorded drew NumPy's pcg64 increments
            ds.attrs.get("method", ""), ds.attrs.get("noise", "pcg64"),
            _step(ds), an.fmt(ds.attrs["horizon"]),
            str(int(ds.sizes["path"])), an.fmt(ds.attrs.get("record_every", float("nan"))),
            str(ds.attrs.get("seed", "")), f"{float(ds.attrs.get('wall_time_s', 0)):.1f}",
            f"{fe['exited']}/{fe['n']}", f"{fe['diverged']}/{fe['n']}",
            f"{fe['underflow']}/{fe['n']}", _note(ds))])
    L += _md_table(head, rows)
    L += ["", f"Simulation wall time of these runs (kernel only): {total:.0f} s.", ""]
    # --- claims
    L += ["## Claims", "",
          "One row per claim of the paper, quoted; one column per run, with the run's "
          "topology reconstruction, FTPF, noise, step and path count in its header. Each cell: "
          "the measured value, mean over the paths with its 95 % confidence interval "
          "(Student t; one path: no interval), then the verdict.", "",
          "Verdicts: **holds** = the interval lies below the bound and no path left the "
          "funnel or diverged; **fails** = it lies above, or paths stopped (leaving the funnel "
          "violates every claim after it, a divergence ends the path's evidence); "
          "**undecided** = the interval contains the bound, or paths stopped only because "
          "the adaptive step fell below dt_min (step underflow: neither held nor failed); "
          "**n/a** = the run's horizon does not reach the claim (e.g. it ends before T_s or "
          "before the first fault). C8 holds when the late size of eta_ij is below "
          f"{an.fmt(an.ETA_DECAY_RATIO)} of its peak on [0, T_s). The overall verdict names "
          "the runs for which a claim holds and those for which it fails.", ""]
    L += ["### Summary", "",
          "Per claim and example, over all runs of the example (a run counts as failing a "
          "claim when any of the claim's rows fails for it); details in the tables below.", ""]
    L += _summary_table(claim_runs) + [""]
    all_cells = []
    for ex in EXAMPLES:
        if not any(_ex(ds) == ex for ds in claim_runs):
            continue
        header, rows, cells = claims_table(claim_runs, ex)
        for v in cells.values():
            all_cells += v
        title = "numerical example (Figs. 2-8)" if ex == "numerical" else \
            "practical example: vehicles (Figs. 10-16)"
        L += [f"### Claims: {title}", ""]
        L += _md_table(header, rows)
        L += [""]
    L += _stops_section(runs)
    # --- C6 comparison
    L += ["## C6: the paper's FTPF against the comparison FTPF", "",
          "The comparison FTPF of refs. [25]-[28] is not printed in the paper; it is inferred "
          "as the same form with the rate fixed to 1 (ruling R2). Both runs of a pair share "
          "seed, paths and step, hence their Brownian paths; the difference is taken path by "
          "path. Smaller is better for every metric; **holds** = the interval of the "
          "difference (paper - comparison) lies below 0.", ""]
    for ex in EXAMPLES:
        sel = [ds for ds in claim_runs if _ex(ds) == ex]
        for (a, b), rr in _comparisons(sel).items():
            da = next(ds for ds in sel if _rid(ds) == a)
            db = next(ds for ds in sel if _rid(ds) == b)
            L += [f"`{a}` (FTPF: {da.attrs.get('performance')}) against `{b}` (FTPF: "
                  f"{db.attrs.get('performance')}); topology: {da.attrs.get('reconstruction')}.",
                  ""]
            head = ["metric", f"`{a}`", f"`{b}`", "difference", "verdict"]
            body = [[_esc(r["name"]), r["paper"].text(), r["comparison"].text(),
                     r["difference"].text() + (" (paired)" if r["paired"] else " (Welch)"),
                     _esc(r["verdict"])] for r in rr]
            L += _md_table(head, body) + [""]
    # --- noise
    noise_files = sorted(Path(out, "noise").glob("*.nc"))
    L += ["## Noise study", ""]
    if noise_files:
        from fuzzybct.io import load_result
        from fuzzybct.studies.noise import noise_markdown, noise_rows, noise_summary

        nds = [load_result(f) for f in noise_files]
        nrows = noise_rows(nds)
        d0 = nds[0]
        L += ["The paper's guarantee is stochastic: SGUUB *in probability* and the funnel "
              "kept with probability (Theorem 1). This table measures that probability at "
              "several noise scales (1 = the printed noise), and keeps funnel exit apart "
              "from divergence of the state and from step underflow: explicit EM's "
              "stability limit shrinks as the noise grows, so a divergence may be the "
              "integrator's; the adaptive implicit rule follows the loop further and stops "
              "with step underflow where the loop stiffens past it (undecided, neither a "
              "funnel exit nor a hold).", ""]
        L += [noise_markdown(nrows, scenario=str(d0.attrs.get("scenario")),
                             reconstruction=str(d0.attrs.get("reconstruction"))).rstrip(), ""]
        L += ["What it shows: " + noise_summary(nrows, float(d0.attrs.get("sigma_inf"))), ""]
        if (out / "noise" / "noise.png").is_file():
            L += ["![Noise study: probability of leaving the funnel or diverging, and "
                  "E max abs(z) after T_s, against the noise scale](noise/noise.png)", ""]
    else:
        L += ["Not run in this reproduction (`fuzzybct study noise numerical`).", ""]
    # --- topologies
    L += ["## Topology study (R13)", ""]
    for ex in EXAMPLES:
        p, where = _find_topologies(out, ex, saved)
        if p is None:
            L += [f"`{ex}`: not available (run `fuzzybct study topologies {ex}` or "
                  "`fuzzybct reproduce --topologies`).", ""]
            continue
        L += [f"From {where}.", "", _demote(p.read_text(encoding="utf-8")).strip(), ""]
        L += _rerun_section(out, p, ex, saved)
    # --- figures
    L += ["## Figures", ""]
    for ds in runs:
        fdir = out / "figures" / _rid(ds)
        pngs = sorted(fdir.glob("*.png"), key=_fig_order)
        if not pngs:
            continue
        L += [f"### `{_rid(ds)}`", "",
              f"Topology: {ds.attrs.get('reconstruction')}; FTPF: "
              f"{ds.attrs.get('performance')}; noise scale {an.fmt(ds.attrs['noise_scale'])}; "
              f"dt = {an.fmt(ds.attrs['dt'])} s; {int(ds.sizes['path'])} path(s).", ""]
        for png in pngs:
            rel = png.relative_to(out).as_posix()
            L += [f"![{_rid(ds)}: {png.stem.replace('_', ' ')}]({rel})", ""]
    _write_claims_csv(out, all_cells)
    return "\n".join(L).rstrip() + "\n"


def _fig_order(p: Path):
    order = {"outputs": 0, "errors": 1, "errors_comparison": 1}
    return (order.get(p.stem, 2), p.stem)


def _write_claims_csv(out: Path, cells: list) -> Path:
    p = out / "claims.csv"
    with open(p, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["claim", "run", "value", "text", "verdict"])
        for c in cells:
            w.writerow([c.claim, c.run, repr(float(c.value)), c.text, c.verdict])
    return p


def build_report(out, saved_results: str | Path | None = None) -> dict[str, Path]:
    """Write ``report.md``, ``report.html`` and ``claims.csv`` from the files in `out`.

    Parameters
    ----------
    out : path
        A reproduction folder.
    saved_results : path, optional
        A folder of saved topology tables and reruns (:func:`report_markdown`).

    Returns
    -------
    dict
        ``"report.md"``, ``"report.html"``, ``"claims.csv"`` -> path.

    Raises
    ------
    ScenarioError
        If there is no result file.
    """
    out = Path(out)
    md = report_markdown(out, saved_results)
    pm = out / "report.md"
    pm.write_text(md, encoding="utf-8")
    ph = out / "report.html"
    ph.write_text(render_html(md, out, title="fuzzybct: reproduction of Section VI"),
                  encoding="utf-8")
    return {"report.md": pm, "report.html": ph, "claims.csv": out / "claims.csv"}


# ---------------------------------------------------------------------------
# HTML (markdown-it-py)
# ---------------------------------------------------------------------------

_CSS = """body{font-family:sans-serif;max-width:1400px;margin:2em auto;padding:0 1em;
line-height:1.4;font-size:14px}table{border-collapse:collapse;margin:1em 0;font-size:12px}
td,th{border:1px solid #bbb;padding:3px 6px;vertical-align:top}th{background:#eee}
img{max-width:100%;border:1px solid #ddd;margin:0.5em 0}code{background:#f3f3f3;
padding:0 2px}"""


def render_html(md: str, base, *, title: str = "report") -> str:
    """Render the report's markdown as an HTML page with markdown-it-py (CommonMark + tables).

    Figures are *linked* (``<img src="figures/...png">``, relative to `base`,
    where ``report.html`` is written), not embedded, so that the page stays
    small (under 2 MB whatever the number of figures); a figure whose file is
    missing is shown as the text "missing figure: <path>".  Raw HTML in the
    markdown is escaped.

    Parameters
    ----------
    md : str
        The markdown text.
    base : path
        Folder that image paths are relative to (the folder of ``report.html``).
    title : str
        The page title.

    Returns
    -------
    str
        The HTML page.
    """
    from markdown_it import MarkdownIt

    base = Path(base)
    mdi = MarkdownIt("commonmark", {"html": False}).enable("table")
    default_image = mdi.renderer.rules["image"]

    def image(self, tokens, idx, options, env):
        tok = tokens[idx]
        src = tok.attrGet("src") or ""
        if "://" not in src and not (base / src).is_file():
            return f"<em>missing figure: {html.escape(src)}</em>"
        tok.attrSet("loading", "lazy")
        return default_image(tokens, idx, options, env)

    mdi.add_render_rule("image", image)
    return ("<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\">"
            f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>\n"
            + mdi.render(md) + "</body></html>\n")
