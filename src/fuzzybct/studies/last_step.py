"""The readings of the last backstepping step for n_i = 2, compared on the same runs.

For n_i = 2 the last step's compensator and the eta term of ubar (eq. (31)) couple
eta_i2 to eta_i1 with 1 as printed (``controller.last_step = "printed"``) or with
xi_i q_i (``"r6"``), and kappa_2 is (27/256)(xi_i q_i)^4 (``last_step_kappa = "xi-q"``)
or the printed 27/256 (``"printed"``).  The four combinations are named here:

======  ===========================  =====================================================
name    ``(last_step, kappa)``       reading
======  ===========================  =====================================================
``M2``  ``("printed", "xi-q")``      the default: eta coupling 1, kappa_2 = (27/256)(xi q)^4
``R6``  ``("r6", "xi-q")``           the former ruling: eta coupling xi q
``M1``  ``("printed", "printed")``   fully literal: eta coupling 1, kappa_2 = 27/256
``M3``  ``("r6", "printed")``        eta coupling xi q, kappa_2 = 27/256
======  ===========================  =====================================================

Every run uses the adaptive trapezoidal rule on each path's virtual Brownian tree
(steps end on a 2^-17 s grid, records every 2^-7 s).  A cell (scenario, reading, noise
level) is run at two tolerances; where their stops disagree by
:func:`fuzzybct.analysis.stops_agree` the cell is rerun at tighter tolerances and decided
by its two tightest runs (as the topology reruns are).  A scenario is a built-in name or
``"<example>#<n>"``, graph ``n`` of the topology study of that example
(:func:`fuzzybct.studies.topologies.candidates_for`).

=====================================  ===============================================
:func:`reading_scenario`               a scenario under one reading
:func:`last_step_cell`                 one cell: runs at the tolerances, agreement
:func:`last_step_study`                the cells of a grid of scenarios and readings
:func:`last_step_markdown`             the cells as markdown tables
:func:`write_last_step`                ``last_step.md`` and ``last_step.json``
=====================================  ===============================================
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from fuzzybct.errors import ScenarioError

__all__ = ["READINGS", "SCENARIOS", "LastStepRun", "LastStepCell", "reading_scenario",
           "last_step_cell", "last_step_study", "last_step_markdown", "write_last_step",
           "read_last_step"]

READINGS = {"M2": ("printed", "xi-q"), "R6": ("r6", "xi-q"), "M1": ("printed", "printed"),
            "M3": ("r6", "printed")}
"""Reading name -> ``(controller.last_step, controller.last_step_kappa)``."""

SCENARIOS = ("numerical-antagonistic", "vehicles-cooperative", "vehicles-antagonistic",
             "numerical", "vehicles", "numerical-leader-only", "numerical#25", "numerical#10")
"""The scenarios of the study: the built-ins, then two coupled topology-study graphs."""

GRID = 2.0 ** -17
"""Grid of the adaptive steps' ends [s] (the horizon must be a multiple)."""
RECORD = 2.0 ** -7
"""Record interval [s]."""


def reading_scenario(name: str, reading: str):
    """A scenario under one reading of the last step.

    Parameters
    ----------
    name : str
        A built-in scenario, a TOML file, or ``"<example>#<n>"`` (graph ``n`` of the
        topology study of ``numerical`` or ``vehicles``).
    reading : {"M2", "R6", "M1", "M3"}
        See :data:`READINGS`.

    Returns
    -------
    Scenario

    Raises
    ------
    ScenarioError
        For an unknown reading, scenario or graph number.
    """
    import copy

    from fuzzybct.config import load_scenario, parse_scenario

    if reading not in READINGS:
        raise ScenarioError("must be one of " + ", ".join(READINGS), field="reading",
                            value=reading)
    if "#" in name:
        from fuzzybct.studies.topologies import candidate_scenario, candidates_for

        example, num = name.split("#", 1)
        cands = candidates_for(example)
        if not num.isdigit() or not 1 <= int(num) <= len(cands):
            raise ScenarioError(f"no such graph (1 .. {len(cands)})", field="scenario",
                                value=name)
        base = candidate_scenario(example, cands[int(num) - 1])
    else:
        base = load_scenario(name)
    raw = copy.deepcopy(base.raw)
    ctl = raw.setdefault("controller", {})
    ctl["last_step"], ctl["last_step_kappa"] = READINGS[reading]
    return parse_scenario(raw, source=f"last-step study ({name}, {reading})")


@dataclass
class LastStepRun:
    """One run of a cell: every path at one tolerance.

    Attributes
    ----------
    rtol : float
        Tolerance of the adaptive trapezoidal rule.
    kinds : list of str
        Per path: ``"ran to the horizon"``, ``"left the funnel"``, ``"diverged"`` or
        ``"step underflow"``.
    times : list of float
        Per path, the stop [s] (NaN for a path that ran to the horizon).
    z_after : list of float
        Per path, max over agents and t >= T_s of |z_i1| / sigma_inf (NaN for a path
        that stopped before T_s).
    z_peak : list of float
        Per path, the largest recorded |z_i1| / sigma(t) (every agent, every record).
    steps : int
        Accepted steps (all paths).
    wall : float
        Wall time of the run [s].
    """

    rtol: float
    kinds: list
    times: list
    z_after: list
    z_peak: list
    steps: int
    wall: float


@dataclass
class LastStepCell:
    """A scenario under one reading at one noise level, decided by two tolerances.

    Attributes
    ----------
    scenario, reading : str
    noise_scale : float
    paths, seed : int
    horizon, dt_min : float
    runs : list of LastStepRun
        In the order run (loosest first); the last two decide.
    agree : list of bool
        Per path, whether the two deciding runs stop alike
        (:func:`fuzzybct.analysis.stops_agree`).
    """

    scenario: str
    reading: str
    noise_scale: float
    paths: int
    seed: int
    horizon: float
    dt_min: float
    runs: list = field(default_factory=list)
    agree: list = field(default_factory=list)

    @property
    def decided(self) -> bool:
        """Whether the two deciding runs agree on every path."""
        return bool(self.agree) and all(self.agree)


def _run(sc, *, rtol, paths, seed, horizon, noise_scale, dt_min, threads) -> LastStepRun:
    from fuzzybct.analysis import _stop_kinds, stop_times
    from fuzzybct.simulation import simulate

    t0 = time.perf_counter()
    ds = simulate(sc, paths=paths, seed=seed, dt=GRID, horizon=horizon,
                  noise_scale=noise_scale, method="trapezoidal", adaptive=True, rtol=rtol,
                  dt_min=dt_min, record_every=RECORD, threads=threads, progress=False)
    wall = time.perf_counter() - t0
    s_inf = float(sc.performance.sigma_inf)
    za = np.asarray(ds.max_abs_z_after_settling.values, float).reshape(paths, -1)
    z_after = [float(np.max(r)) / s_inf if np.isfinite(r).any() else float("nan")
               for r in za]
    ratio = np.abs(np.asarray(ds.z.values, float)) / np.asarray(ds.sigma.values,
                                                                float)[None, :, None]
    z_peak = [float(np.nanmax(r)) if np.isfinite(r).any() else float("nan") for r in ratio]
    return LastStepRun(rtol=float(rtol), kinds=[str(k) for k in _stop_kinds(ds)],
                       times=[float(t) for t in stop_times(ds)], z_after=z_after,
                       z_peak=z_peak, steps=int(ds.attrs["accepted_steps"]), wall=wall)


def _agreement(a: LastStepRun, b: LastStepRun) -> list:
    from fuzzybct.analysis import stops_agree

    return [stops_agree(ka, ta, kb, tb)
            for ka, ta, kb, tb in zip(a.kinds, a.times, b.kinds, b.times)]


def last_step_cell(scenario: str, reading: str, *, noise_scale: float = 0.0,
                   paths: int = 1, seed: int = 0, horizon: float = 20.0,
                   rtols: Sequence[float] = (1e-3, 1e-4), tighter: Sequence[float] = (1e-5,),
                   dt_min: float = 1e-10, threads: int | None = 1,
                   log: Callable[[str], None] | None = None) -> LastStepCell:
    """Run one cell at two tolerances, and tighter ones where their stops disagree.

    Parameters
    ----------
    scenario : str
        See :func:`reading_scenario`.
    reading : {"M2", "R6", "M1", "M3"}
    noise_scale : float
        0: noise off (one path is every path); 1: the printed noise.
    paths, seed : int
        Brownian paths ``0 .. paths - 1`` of ``SeedSequence(seed)``.
    horizon : float
        Simulated time [s], a multiple of 2^-17 s.
    rtols : sequence of two floats
        The two tolerances run first.
    tighter : sequence of float
        Tolerances run one after another while the two tightest runs disagree.
    dt_min : float
        Smallest step [s].
    threads : int, optional
        Kernel threads.
    log : callable, optional
        Called with one line per run.

    Returns
    -------
    LastStepCell

    Raises
    ------
    ScenarioError
        For bad options.
    """
    if len(rtols) != 2:
        raise ScenarioError("must name two tolerances", field="rtols", value=list(rtols))
    n = round(horizon / GRID)
    if n < 1 or abs(n * GRID - horizon) > 1e-12 * horizon:
        raise ScenarioError(f"must be a positive multiple of {GRID:g} s", field="horizon",
                            value=horizon)
    sc = reading_scenario(scenario, reading)
    cell = LastStepCell(scenario=scenario, reading=reading, noise_scale=float(noise_scale),
                        paths=int(paths), seed=int(seed), horizon=float(horizon),
                        dt_min=float(dt_min))
    todo = list(rtols) + list(tighter)
    for i, rtol in enumerate(todo):
        run = _run(sc, rtol=rtol, paths=paths, seed=seed, horizon=horizon,
                   noise_scale=noise_scale, dt_min=dt_min, threads=threads)
        cell.runs.append(run)
        if log is not None:
            log(f"{scenario} {reading} noise {noise_scale:g} rtol {rtol:g}: "
                + _outcome_text(run) + f" ({run.steps} steps, {run.wall:.0f} s)")
        if i >= 1:
            cell.agree = _agreement(cell.runs[-2], cell.runs[-1])
            if all(cell.agree):
                break
    return cell


def last_step_study(scenarios: Sequence[str] = SCENARIOS,
                    readings: Sequence[str] = tuple(READINGS), *, noise_scale: float = 0.0,
                    paths: int = 1, seed: int = 0, horizon: float = 20.0,
                    rtols: Sequence[float] = (1e-3, 1e-4),
                    tighter: Sequence[float] = (1e-5,), dt_min: float = 1e-10,
                    threads: int | None = 1,
                    log: Callable[[str], None] | None = None) -> list[LastStepCell]:
    """:func:`last_step_cell` for every scenario and reading.

    Parameters
    ----------
    scenarios : sequence of str
    readings : sequence of str
    noise_scale, paths, seed, horizon, rtols, tighter, dt_min, threads, log
        As :func:`last_step_cell`.

    Returns
    -------
    list of LastStepCell
        Scenario-major.
    """
    return [last_step_cell(s, r, noise_scale=noise_scale, paths=paths, seed=seed,
                           horizon=horizon, rtols=rtols, tighter=tighter, dt_min=dt_min,
                           threads=threads, log=log)
            for s in scenarios for r in readings]


def _fmt(x: float, spec: str = ".3g") -> str:
    return "n/a" if not math.isfinite(x) else format(x, spec)


_SHORT = {"left the funnel": "funnel_exit", "diverged": "diverged",
          "step underflow": "step_underflow"}


def _outcome_text(run: LastStepRun) -> str:
    held = [k == "ran to the horizon" for k in run.kinds]
    n = len(run.kinds)
    za = [z for z in run.z_after if math.isfinite(z)]
    if n == 1:
        if held[0]:
            return f"holds, max|z|/sigma after T_s {_fmt(run.z_after[0])}"
        return (f"stops at {run.times[0]:.4f} s ({_SHORT[run.kinds[0]]}), "
                f"peak |z|/sigma {_fmt(run.z_peak[0], '.2f')}")
    stops = [t for t, h in zip(run.times, held) if not h]
    kinds = sorted({_SHORT[k] for k, h in zip(run.kinds, held) if not h})
    text = f"holds on {sum(held)}/{n}"
    if stops:
        text += f"; stops at {min(stops):.3f}-{max(stops):.3f} s ({', '.join(kinds)})"
    if any(held):
        text += (", max|z|/sigma after T_s of the held paths <= "
                 + _fmt(max(z for z, h in zip(run.z_after, held) if h)))
    elif za:
        text += f", max|z|/sigma after T_s before the stop <= {_fmt(max(za))}"
    return text


def _agree_text(cell: LastStepCell) -> str:
    if len(cell.runs) < 2:
        return "one run"
    a, b = cell.runs[-2], cell.runs[-1]
    pair = f"{a.rtol:g} / {b.rtol:g}"
    if not cell.decided:
        return f"**disagree** ({pair}: {sum(cell.agree)}/{len(cell.agree)} paths agree)"
    held = all(k == "ran to the horizon" for k in b.kinds)
    if held:
        extra = "both hold"
    else:
        d = [abs(x - y) for x, y in zip(a.times, b.times) if math.isfinite(x + y)]
        extra = f"stops within {max(d) * 1e3:.2g} ms" if d else "same stops"
    note = "" if len(cell.runs) == 2 else f", after {cell.runs[0].rtol:g} disagreed"
    return f"agree ({pair}: {extra}{note})"


def last_step_markdown(cells: Sequence[LastStepCell]) -> str:
    """The cells as markdown: a summary table (scenarios x readings) and every run.

    Parameters
    ----------
    cells : sequence of LastStepCell

    Returns
    -------
    str
    """
    cells = list(cells)
    lines = []
    groups = list(dict.fromkeys((c.noise_scale, c.paths, c.horizon) for c in cells))
    for noise, paths, horizon in groups:
        part = [c for c in cells if (c.noise_scale, c.paths, c.horizon) == (noise, paths,
                                                                            horizon)]
        scen = list(dict.fromkeys(c.scenario for c in part))
        reads = list(dict.fromkeys(c.reading for c in part))
        by = {(c.scenario, c.reading): c for c in part}
        lines.append(("Noise off" if noise == 0 else f"Noise scale {noise:g}")
                     + f", {paths} path{'s' if paths > 1 else ''}, {horizon:g} s "
                     "(the tighter run of each cell):")
        lines.append("")
        lines.append("| scenario | " + " | ".join(reads) + " |")
        lines.append("|---|" + "---|" * len(reads))
        for s in scen:
            row = []
            for r in reads:
                c = by.get((s, r))
                if c is None:
                    row.append("-")
                    continue
                row.append(_outcome_text(c.runs[-1]).replace("|", "\\|")
                           + ("" if c.decided else " (**tolerances disagree**)"))
            lines.append(f"| `{s}` | " + " | ".join(row) + " |")
        lines.append("")
    lines.append("Every run (the last two of a cell decide it):")
    lines.append("")
    lines.append("| scenario | reading | noise | paths | rtol | outcome | accepted steps "
                 "| wall (s) | two tolerances |")
    lines.append("|---|---|---|---|---|---|---|---|---|")
    for c in cells:
        for i, run in enumerate(c.runs):
            lines.append(f"| `{c.scenario}` | {c.reading} | {c.noise_scale:g} | {c.paths} | "
                         f"{run.rtol:g} | " + _outcome_text(run).replace("|", "\\|")
                         + f" | {run.steps} | {run.wall:.0f} | "
                         + (_agree_text(c) if i == len(c.runs) - 1 else "") + " |")
    return "\n".join(lines) + "\n"


def write_last_step(cells: Sequence[LastStepCell], out, *, header: str = "",
                    overwrite: bool = False) -> dict:
    """Write ``last_step.md`` (with `header` above the tables) and ``last_step.json``.

    Parameters
    ----------
    cells : sequence of LastStepCell
    out : path-like
        Output folder (created).
    header : str
        Markdown put before the tables (the command, the settings).
    overwrite : bool
        Replace existing files.

    Returns
    -------
    dict
        ``markdown``, ``json``: the paths written.

    Raises
    ------
    ScenarioError
        If a file exists and `overwrite` is false.
    """
    from fuzzybct.io import check_output_path

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    md, js = out / "last_step.md", out / "last_step.json"
    for p in (md, js):
        check_output_path(p, overwrite=overwrite)
    md.write_text(header + last_step_markdown(cells), encoding="utf-8")
    js.write_text(json.dumps([asdict(c) for c in cells], indent=1) + "\n", encoding="utf-8")
    return {"markdown": md, "json": js}


def read_last_step(path) -> list[LastStepCell]:
    """Cells written by :func:`write_last_step` (``last_step.json``).

    Parameters
    ----------
    path : path-like

    Returns
    -------
    list of LastStepCell
    """
    cells = []
    for d in json.loads(Path(path).read_text(encoding="utf-8")):
        runs = [LastStepRun(**r) for r in d.pop("runs")]
        cells.append(LastStepCell(**d, runs=runs))
    return cells
