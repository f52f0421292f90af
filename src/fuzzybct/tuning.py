"""Search for controller settings that keep a user's network inside the funnel.

:func:`tune` searches over named scenario parameters (``controller.k``,
``controller.tau``, ..., one value for every agent, or ``controller.k[3]`` for
agent 3 only) for a setting under which the Monte Carlo paths keep
``|z_i1| < sigma`` over the horizon at the given noise level with a probability of at
least `keep` (0.95) at confidence `confidence` (0.95): the one-sided Wilson lower
bound of the fraction of paths that held must reach `keep` (with 64 paths that means
all of them; 52 paths is the fewest that can show it).  Among those it minimises an
objective over the paths that held (``iae``: ``E sum_i int_0^{T_s} |z_i1| dt``;
``max_u``: ``E max_i max_t |u_i|``; ``max_z``: ``E max_i max_{t >= T_s} |z_i1|``).

The best setting is then written into the user's own scenario text (only the tuned
keys and the simulation settings that changed are edited, with ``tomlkit``, so the
layout and comments stay) together with the method and step (or tolerance) it is to
run with: explicit Euler-Maruyama where its step is below the stability limit of the
tuned loop (:func:`fuzzybct.diagnosis.diagnose`), else the adaptive trapezoidal rule
at rtol 1e-3.  That text, parsed back, is re-run on fresh paths (the held-out check)
at the target noise; :func:`write_tuned` writes only a text whose settings passed it.

The optimiser is scipy's differential evolution (:func:`scipy.optimize.differential_evolution`),
chosen over Optuna because (i) it is deterministic for a given seed and, with
``updating="deferred"``, evaluates a whole generation at once (so the trials of a
generation can run on any executor, the Dask layer included) while its proposals do
not depend on how or where they ran; (ii) it needs no storage server: every trial is
written atomically to a point file keyed by a hash of the scenario, the parameter
values and the run settings, so a search that is interrupted and started again with
the same command re-proposes the same points and reads the finished ones back
(resumable, bit-identical); (iii) it handles the flat infeasible plateaus of this
problem (most settings lose the funnel) without a surrogate model.  Infeasible trials
are cheap anyway: the simulation of a path stops when it leaves the funnel.
Parameters whose bounds span more than two decades are searched on a log scale.

Infeasible settings are ranked behind every feasible one by the fraction of the
horizon their paths survived (a graded penalty, so that the search can climb out
of the infeasible region).
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import re
import time as _time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fuzzybct.config import Scenario, load_scenario, parse_scenario
from fuzzybct.errors import ScenarioError
from fuzzybct.stats import wilson_interval

__all__ = ["OBJECTIVES", "KEEP", "CONFIDENCE", "STABLE_RTOL", "TuneParam", "TuneResult",
           "parse_params", "apply_params", "keep_lower_bound", "evaluate", "default_horizon",
           "explicit_limit", "tune", "write_tuned", "plot_trials"]

OBJECTIVES = ("iae", "max_u", "max_z")
"""Objectives :func:`tune` can minimise (see the module docstring)."""

_INFEASIBLE = 1e20  # every infeasible trial scores above this, every feasible one below

_PARAM = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)\.([A-Za-z_][A-Za-z0-9_]*)(?:\[(\d+)\])?$")


@dataclass(frozen=True)
class TuneParam:
    """One searched parameter.

    Attributes
    ----------
    name : str
        As given, e.g. ``"controller.k"`` or ``"controller.k[3]"``.
    section, key : str
        The TOML table and key.
    agent : int or None
        1-based agent for a per-agent value, None for one value for all agents.
    low, high : float
        Bounds.
    log : bool
        Searched on a log scale (bounds spanning more than two decades).
    """

    name: str
    section: str
    key: str
    agent: int | None
    low: float
    high: float
    log: bool

    def from_unit(self, u: float) -> float:
        """The parameter value at a position in its range.

        Parameters
        ----------
        u : float
            Position in [0, 1] (0: `low`, 1: `high`; logarithmic when `log`).

        Returns
        -------
        float
        """
        if self.log:
            return float(10 ** (math.log10(self.low)
                                + u * (math.log10(self.high) - math.log10(self.low))))
        return float(self.low + u * (self.high - self.low))


# defaults for the parameters a user is most likely to tune (from the paper's ranges)
DEFAULT_BOUNDS = {"k": (1.0, 30.0), "tau": (1e-4, 0.05), "lambda": (1e-3, 1.0),
                  "eps_tanh": (0.01, 1.0), "eps_u": (0.01, 1.0), "delta": (0.1, 10.0),
                  "delta_bar": (0.05, 2.0), "Gamma": (0.1, 10.0), "Gamma_bar": (0.05, 2.0),
                  "Psi": (0.1, 10.0), "Psi_bar": (0.05, 2.0)}


def parse_params(params, bounds=None, scenario: Scenario | None = None) -> list[TuneParam]:
    """Parse ``--params`` and ``--bounds``.

    Parameters
    ----------
    params : str or sequence of str
        Comma-separated names ``section.key`` or ``section.key[agent]`` (1-based agent).
    bounds : str or sequence of str, optional
        Comma-separated ``low:high`` per parameter, in the same order; a parameter
        without bounds takes its default range (:data:`DEFAULT_BOUNDS`).
    scenario : Scenario, optional
        Used to check, before any trial, the agent numbers, that the scenario's schema
        knows the key (an unknown key is refused under ``--params`` with the closest
        valid key) and that it accepts both bounds.

    Returns
    -------
    list of TuneParam

    Raises
    ------
    ScenarioError
        Naming ``--params`` or ``--bounds``, the value and the rule.
    """
    names = [p.strip() for p in (params.split(",") if isinstance(params, str) else params)
             if p.strip()]
    if not names:
        raise ScenarioError("name at least one parameter, e.g. controller.k",
                            field="--params", value=params)
    if bounds is None or bounds == "":
        blist = [None] * len(names)
    else:
        blist = [b.strip() for b in (bounds.split(",") if isinstance(bounds, str) else bounds)]
        if len(blist) != len(names):
            raise ScenarioError(f"give one low:high per parameter ({len(names)} parameters)",
                                field="--bounds", value=bounds)
    out = []
    for name, b in zip(names, blist):
        m = _PARAM.match(name)
        if not m:
            raise ScenarioError("must look like section.key or section.key[agent]",
                                field="--params", value=name)
        section, key, agent = m.group(1), m.group(2), m.group(3)
        agent = int(agent) if agent is not None else None
        if scenario is not None:
            if section not in scenario.raw or not isinstance(scenario.raw[section], dict):
                raise ScenarioError(f"the scenario has no [{section}] table",
                                    field="--params", value=name)
            if agent is not None and not 1 <= agent <= scenario.n_agents:
                raise ScenarioError(f"agent must lie in 1..{scenario.n_agents}",
                                    field="--params", value=name)
            _check_key(scenario, TuneParam(name, section, key, agent, 1.0, 2.0, False))
        if b is None:
            if key not in DEFAULT_BOUNDS:
                raise ScenarioError("no default range for this parameter: give --bounds",
                                    field="--bounds", value=name)
            lo, hi = DEFAULT_BOUNDS[key]
        else:
            try:
                lo, hi = (float(v) for v in b.split(":"))
            except ValueError:
                raise ScenarioError("must be low:high with two numbers", field="--bounds",
                                    value=b) from None
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ScenarioError("needs finite low < high", field="--bounds", value=b or name)
        log = lo > 0 and hi / lo > 100.0
        par = TuneParam(name, section, key, agent, lo, hi, log)
        if scenario is not None:
            for v in (lo, hi):  # the schema's rules are ranges: both ends must pass
                try:
                    apply_params(scenario, [par], [v])
                except ScenarioError as err:
                    raise ScenarioError(f"the scenario refuses {name} = {v:g} ({err.rule})",
                                        field="--bounds", value=b or f"{lo:g}:{hi:g}") from None
        out.append(par)
    if len({p.name for p in out}) != len(out):
        raise ScenarioError("a parameter is named twice", field="--params", value=params)
    return out


def _check_key(scenario: Scenario, par: TuneParam) -> None:
    """Refuse a key that the scenario's schema does not know, under ``--params``."""
    table = scenario.raw.get(par.section, {})
    if par.key in table:
        return  # the scenario was validated with it
    try:
        apply_params(scenario, [par], [1.0])
    except ScenarioError as err:
        if err.rule.startswith("unknown key"):
            raise ScenarioError(err.rule, field="--params", value=par.name) from None
        # any other refusal is about the value: the bounds are checked on their own


def _set_agent(value, agent: int, v: float, n_agents: int, orders):
    """Set agent ``agent``'s entry of a per-agent (or per-agent-per-step) value."""
    if isinstance(value, list) and value and isinstance(value[0], list):
        rows = copy.deepcopy(value)
        rows[agent - 1] = [v] * len(rows[agent - 1])
        return rows
    if isinstance(value, list):
        vals = list(value)
        if len(vals) == 1:
            vals = vals * n_agents
        vals[agent - 1] = v
        return vals
    vals = [value] * n_agents
    vals[agent - 1] = v
    return vals


def apply_params(scenario: Scenario, params, values) -> Scenario:
    """Return the scenario with the parameters set to the values.

    Parameters
    ----------
    scenario : Scenario
    params : sequence of TuneParam
    values : sequence of float

    Returns
    -------
    Scenario
        Validated through the one schema (a bad value is refused there).
    """
    raw = copy.deepcopy(scenario.raw)
    orders = [a.order for a in scenario.agents]
    for p, v in zip(params, values):
        table = raw.setdefault(p.section, {})
        if p.agent is None:
            table[p.key] = float(v)
        else:
            table[p.key] = _set_agent(table.get(p.key, float(v)), p.agent, float(v),
                                      scenario.n_agents, orders)
    return parse_scenario(raw, source=scenario.source)


def _held_mask(ds) -> np.ndarray:
    """Per path: True when it kept the funnel to the horizon."""
    if "status" in ds:
        return np.asarray(ds["status"].values) == 0
    exit_t = np.asarray(ds["funnel_exit_time"].values, float)
    div_t = np.asarray(ds["diverged_time"].values, float)
    return ~np.isfinite(np.fmin(exit_t, div_t))


def _outcome(ds, horizon: float) -> dict:
    """Per-path outcome of a run: left the funnel, diverged, or held."""
    exit_t = np.asarray(ds["funnel_exit_time"].values, float)
    div_t = np.asarray(ds["diverged_time"].values, float)
    stop = np.fmin(exit_t, div_t)
    if "status" in ds:
        st = np.asarray(ds["status"].values)
        failed = st != 0
        if "stop_time" in ds:
            stop = np.where(failed, np.asarray(ds["stop_time"].values, float), np.nan)
    else:
        failed = np.isfinite(stop)
    survived = np.where(failed, np.nan_to_num(stop, nan=0.0) / horizon, 1.0)
    return {"n_exit": int(np.isfinite(exit_t).sum()), "n_diverged": int(np.isfinite(div_t).sum()),
            "n_failed": int(failed.sum()), "survival": float(np.mean(survived)),
            "first_failure": float(np.nanmin(stop)) if failed.any() else math.nan}


KEEP = 0.95
"""Default lower limit of P(keep the funnel) that a tuned setting must show."""

CONFIDENCE = 0.95
"""Default confidence of that (one-sided) lower bound."""


def keep_lower_bound(held: int, paths: int, confidence: float = CONFIDENCE) -> float:
    """One-sided lower confidence bound of P(keep the funnel) from `held` of `paths`.

    Parameters
    ----------
    held, paths : int
        Paths that kept the funnel over the horizon, and paths run.
    confidence : float
        One-sided level in [0, 1): the Wilson score bound (the lower end of the
        two-sided interval at ``2 confidence - 1``, :func:`fuzzybct.stats.wilson_interval`);
        0 gives the fraction ``held / paths`` itself.

    Returns
    -------
    float
    """
    if confidence == 0:
        return held / paths
    return wilson_interval(int(held), int(paths), 2.0 * confidence - 1.0)[1]


def _check_keep(keep, confidence) -> None:
    if not (isinstance(keep, (int, float)) and 0.0 < keep <= 1.0):
        raise ScenarioError("must be a probability in (0, 1]", field="--keep", value=keep)
    if not (isinstance(confidence, (int, float)) and 0.0 <= confidence < 1.0):
        raise ScenarioError("must lie in [0, 1) (0: the fraction of paths that held, no "
                            "bound)", field="--confidence", value=confidence)


def evaluate(scenario: Scenario, *, objective: str = "iae", paths: int = 2, seed: int = 0,
             horizon: float | None = None, noise_scale: float | None = None,
             dt: float | None = None, method: str | None = None, rtol: float | None = None,
             keep: float = KEEP, confidence: float = CONFIDENCE,
             threads: int | None = None) -> dict:
    """Run one trial and score it.

    Parameters
    ----------
    scenario : Scenario
    objective : {"iae", "max_u", "max_z"}
    paths, seed : int
        Monte Carlo paths and root seed.
    horizon, noise_scale, dt, method, rtol : optional
        Override the scenario's ``[simulation]`` values.
    keep, confidence : float
        The trial is feasible when the lower bound of P(keep the funnel) at
        `confidence` (:func:`keep_lower_bound`) is at least `keep`.
    threads : int, optional
        Numba threads of the simulation (default: numba's).

    Returns
    -------
    dict
        ``feasible``, ``objective`` (over the paths that held; NaN when infeasible),
        ``score`` (what the search minimises), ``n_exit``, ``n_diverged``,
        ``n_failed``, ``p_keep_low`` (the lower bound), ``survival`` (mean fraction of
        the horizon survived), ``first_failure`` [s], ``wall`` [s].
    """
    from fuzzybct.simulation import simulate

    if objective not in OBJECTIVES:
        raise ScenarioError(f"must be one of {list(OBJECTIVES)}", field="--objective",
                            value=objective)
    _check_keep(keep, confidence)
    t0 = _time.perf_counter()
    sc = scenario.replace(horizon=horizon, noise_scale=noise_scale, dt=dt, method=method,
                          rtol=rtol)
    h = sc.horizon
    rec = sc.horizon  # one sample at t = 0 and one at the end: only statistics are used
    import warnings

    from fuzzybct._preflight import PreflightWarning

    with warnings.catch_warnings():  # e.g. fault windows after a shortened horizon: the
        warnings.simplefilter("ignore", PreflightWarning)  # same for every trial
        ds = simulate(sc, paths=paths, seed=seed, record_every=rec, progress=False,
                      threads=threads)
    out = _outcome(ds, h)
    out["p_keep_low"] = keep_lower_bound(paths - out["n_failed"], paths, confidence)
    feasible = out["p_keep_low"] >= keep
    held = _held_mask(ds)
    if objective == "iae":
        per_path = ds["iae_transient"].sum("agent")
    elif objective == "max_u":
        per_path = ds["max_abs_u"].max("agent")
    else:
        per_path = ds["max_abs_z_after_settling"].max("agent")
    vals = np.asarray(per_path.values, float)[held]
    val = float(vals.mean()) if held.any() else math.nan
    if feasible and not math.isfinite(val):
        raise ScenarioError(f"objective {objective!r} is not defined for this run (is the "
                            f"horizon {h} s past T_s?)", field="--objective", value=objective)
    out.update(feasible=bool(feasible), objective=val if feasible else math.nan,
               score=val if feasible else _INFEASIBLE * (2.0 - out["survival"]),
               wall=_time.perf_counter() - t0)
    return out


@dataclass
class TuneResult:
    """The outcome of :func:`tune`.

    Attributes
    ----------
    params : list of TuneParam
    trials : list of dict
        One per evaluated setting, in evaluation order: the values (by name), and
        the fields of :func:`evaluate`.
    best : dict or None
        The best feasible trial (None when no trial was feasible).
    scenario : Scenario or None
        The tuned scenario as written: `text` parsed back (None when no trial was
        feasible).
    settings : dict
        The search's settings (objective, paths, seed, noise, horizon, method, dt,
        rtol, keep, confidence, budget, bounds) and ``written``: the method, dt, rtol
        and noise scale of `text`.
    check : dict or None
        `scenario` run as written on fresh seeds (see `check_paths` of :func:`tune`):
        the fields of :func:`evaluate` and the ``seed``, ``paths``, ``horizon``,
        ``method``, ``dt``, ``rtol`` and ``noise_scale`` it ran with.
    wall : float
        Wall time of the search and the check [s].
    influence : dict
        Per parameter, ``|Spearman rank correlation|`` of its values with the
        score over the trials: a ranking of influence (the figure's axes), not a
        sensitivity.
    text : str or None
        The tuned scenario's TOML text (the user's file with the tuned keys edited),
        without the header :func:`write_tuned` adds.
    note : str
        Why the written method differs from the trials' (empty when it does not).
    """

    params: list
    trials: list
    best: dict | None
    scenario: Scenario | None
    settings: dict
    check: dict | None = None
    wall: float = 0.0
    influence: dict = field(default_factory=dict)
    text: str | None = None
    note: str = ""

    @property
    def passed(self) -> bool:
        """True when the held-out check ran and passed the rule of the search."""
        return self.check is not None and bool(self.check["feasible"])

    def errors(self) -> list[str]:
        """The distinct errors that made trials infeasible (values the scenario refused)."""
        return sorted({t["error"] for t in self.trials if t.get("error")})

    def table(self) -> str:
        """The trials as CSV text (one row per trial)."""
        cols = ([p.name for p in self.params]
                + ["feasible", "objective", "n_exit", "n_diverged", "n_failed", "p_keep_low",
                   "survival", "first_failure", "wall"])
        lines = [",".join(cols)]
        for t in self.trials:
            lines.append(",".join(f"{t.get(c, math.nan):.6g}"
                                  if isinstance(t.get(c, math.nan), float) else str(t[c])
                                  for c in cols))
        return "\n".join(lines) + "\n"


def _ordered_map(executor):
    """``map(fn, tasks)`` returning results in task order on `executor`.

    `executor` is None (this process), a :class:`fuzzybct._cluster.Executor` (whose
    ``map`` yields ``(index, result)`` as tasks complete; a task that failed yields
    its exception, raised here) or any object with a ``concurrent.futures``-style
    ordered ``map``.
    """
    if executor is None:
        return map
    from fuzzybct._cluster import Executor

    if not isinstance(executor, Executor):
        return executor.map

    def ordered(fn, tasks):
        tasks = list(tasks)
        out = [None] * len(tasks)
        for i, res in executor.map(fn, tasks):
            if isinstance(res, BaseException):
                raise res
            executor.note(res)
            out[i] = res
        return out

    return ordered


def _trial_key(toml: str, values, run: dict) -> str:
    blob = json.dumps({"scenario": toml, "values": [repr(float(v)) for v in values],
                       "run": run}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:24]


def _run_trial(task: dict) -> dict:
    """Evaluate one setting, reading or writing its point file (runs in a worker)."""
    from fuzzybct.io import _atomic_write

    path = Path(task["file"]) if task["file"] else None
    if path is not None and path.exists():
        try:
            return json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            pass  # a damaged point file is recomputed
    base = parse_scenario(task["raw"], source=task["source"])
    params = [TuneParam(**p) for p in task["params"]]
    try:
        sc = apply_params(base, params, task["values"])
        res = evaluate(sc, threads=task.get("threads"), **task["run"])
    except ScenarioError as err:  # a value the schema refuses is an infeasible trial
        res = {"feasible": False, "objective": math.nan, "score": _INFEASIBLE * 2.0,
               "n_exit": 0, "n_diverged": 0, "n_failed": task["run"]["paths"],
               "p_keep_low": 0.0, "survival": 0.0, "first_failure": math.nan, "wall": 0.0,
               "error": str(err)}
    if path is not None:
        _atomic_write(path, lambda tmp: Path(tmp).write_text(json.dumps(res)))
    return res


def tune(scenario, params, bounds=None, *, objective: str = "iae", paths: int = 64,
         noise_scale: float | None = None, horizon: float | None = None,
         dt: float | None = None, method: str | None = None, rtol: float | None = None,
         keep: float = KEEP, confidence: float = CONFIDENCE, budget: int = 12,
         seed: int = 0, store=None, executor=None, check_paths: int | None = None,
         progress=None) -> TuneResult:
    """Search for a setting that keeps the funnel with P >= `keep`, minimising `objective`.

    Parameters
    ----------
    scenario : str, Path or Scenario
    params, bounds : str or sequence of str
        See :func:`parse_params` (checked against the scenario before any trial).
    objective : {"iae", "max_u", "max_z"}
    paths : int
        Monte Carlo paths per trial (seeds ``seed .. `` of ``SeedSequence``); at least
        as many as `keep` and `confidence` need (52 for the defaults).
    noise_scale, horizon, dt, method, rtol : optional
        Override the scenario's ``[simulation]`` values for every trial (default: the
        scenario's, but `horizon` defaults to ``min(horizon, T_s + 2 s)``, see
        :func:`default_horizon`).
    keep, confidence : float
        A setting is feasible when the one-sided lower bound at `confidence` of
        P(keep the funnel over the horizon) is at least `keep` (:func:`keep_lower_bound`).
    budget : int
        Largest number of trials (settings evaluated).
    seed : int
        Seed of the search and of the trials' paths: the same seed gives the same
        search.
    store : str or Path, optional
        Folder of point files (one JSON file a trial).  A second call with the same
        arguments and store evaluates nothing that is already there.
    executor : object, optional
        Where a generation's trials run (default: in this process): an open
        :class:`fuzzybct._cluster.Executor` (a Dask LocalCluster or scheduler), or
        any object with a ``concurrent.futures``-style ``map``.
    check_paths : int, optional
        The held-out check: the tuned scenario text (``result.text``: the best values,
        and the method and step it is written with) is parsed back and run as written
        on this many fresh paths (root seed ``seed + 1``) over the same horizon, and
        must pass the same rule (default: `paths`; 0 to skip, and then
        :func:`write_tuned` writes nothing).
    progress : callable, optional
        Called as ``progress(done, budget, best_score)`` after each generation.

    Returns
    -------
    TuneResult

    Raises
    ------
    ScenarioError
        For bad parameters, bounds or settings.
    """
    from scipy.optimize import differential_evolution

    sc, source_text = _load_with_text(scenario)
    plist = parse_params(params, bounds, sc)
    if objective not in OBJECTIVES:
        raise ScenarioError(f"must be one of {list(OBJECTIVES)}", field="--objective",
                            value=objective)
    n_check = paths if check_paths is None else check_paths
    for name, v, lo in (("--budget", budget, 2), ("--paths", paths, 1),
                        ("--check-paths", n_check, 0)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or int(v) != v or v < lo:
            raise ScenarioError(f"must be an integer >= {lo}", field=name, value=v)
    _check_keep(keep, confidence)
    for name, n in (("--paths", int(paths)), ("--check-paths", int(n_check))):
        if n and keep_lower_bound(n, n, confidence) < keep:
            need = _paths_needed(keep, confidence)
            raise ScenarioError(
                f"{n} paths can never show P(keep the funnel) >= {keep:g} at confidence "
                f"{confidence:g} (all {n} holding gives a lower bound of "
                f"{keep_lower_bound(n, n, confidence):.3f}): run at least {need} paths, "
                "or lower --keep or --confidence", field=name, value=n)
    horizon = default_horizon(sc) if horizon is None else horizon
    trial_sc = sc.replace(horizon=horizon, noise_scale=noise_scale, dt=dt, method=method,
                          rtol=rtol)  # refuses a bad override before any trial
    run = {"objective": objective, "paths": int(paths), "seed": int(seed), "horizon": horizon,
           "noise_scale": noise_scale, "dt": dt, "method": method, "rtol": rtol,
           "keep": keep, "confidence": confidence}
    folder = Path(store) if store is not None else None
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
    toml = sc.to_toml()
    d = len(plist)
    popsize = max(2, min(8, int(budget) // (3 * d)))   # individuals = popsize * d
    maxiter = max(0, int(budget) // (popsize * d) - 1)
    trials: list[dict] = []
    cache: dict[tuple, dict] = {}
    t_start = _time.perf_counter()
    pdicts = [p.__dict__ for p in plist]
    mapper = _ordered_map(executor)

    def batch(units):
        todo = []
        for u in units:
            vals = tuple(p.from_unit(float(x)) for p, x in zip(plist, u))
            if vals not in cache and vals not in [t for t, _ in todo]:
                todo.append((vals, {"raw": sc.raw, "source": sc.source, "params": pdicts,
                                    "values": list(vals), "run": run,
                                    "file": str(folder / f"{_trial_key(toml, vals, run)}.json")
                                    if folder is not None else ""}))
        room = int(budget) - len(trials)
        for (vals, _), res in zip(todo[:max(room, 0)],
                                  mapper(_run_trial, [t for _, t in todo[:max(room, 0)]])):
            cache[vals] = res
            trials.append(dict(zip([p.name for p in plist], vals)) | res)
        out = []
        for u in units:
            vals = tuple(p.from_unit(float(x)) for p, x in zip(plist, u))
            out.append(cache[vals]["score"] if vals in cache else _INFEASIBLE * 3.0)
        if progress is not None and todo:
            feas = [t["score"] for t in trials if t["feasible"]]
            progress(len(trials), int(budget), min(feas) if feas else None)
        return out

    def vec_objective(x):
        x = np.atleast_2d(np.asarray(x, float).T)  # vectorized=True passes (d, S)
        return np.asarray(batch(x))

    differential_evolution(vec_objective, [(0.0, 1.0)] * d, popsize=popsize, maxiter=maxiter,
                           seed=int(seed), polish=False, init="sobol" if popsize * d >= 4
                           else "latinhypercube", updating="deferred", vectorized=True,
                           tol=0.0, atol=0.0)
    feasible = [t for t in trials if t["feasible"]]
    best = min(feasible, key=lambda t: t["objective"]) if feasible else None
    best_sc = apply_params(sc, plist, [best[p.name] for p in plist]) if best else None
    settings = {"objective": objective, "paths": int(paths), "seed": int(seed),
                "noise_scale": float(trial_sc.noise_scale), "horizon": float(trial_sc.horizon),
                "dt": float(trial_sc.dt), "method": trial_sc.method,
                "rtol": float(trial_sc.rtol), "keep": float(keep),
                "confidence": float(confidence), "budget": int(budget),
                "bounds": {p.name: [p.low, p.high, "log" if p.log else "linear"]
                           for p in plist}}
    res = TuneResult(plist, trials, best, best_sc, settings, None,
                     _time.perf_counter() - t_start)
    if best_sc is not None:
        # the method and step the file is written with: the trials' unless explicit EM's
        # step is above the stability limit of the tuned loop
        written = {"method": trial_sc.method, "dt": trial_sc.dt, "rtol": trial_sc.rtol,
                   "noise_scale": trial_sc.noise_scale}
        if trial_sc.method == "euler-maruyama":
            lim = explicit_limit(best_sc.replace(dt=trial_sc.dt, horizon=trial_sc.horizon))
            if math.isfinite(lim) and trial_sc.dt > lim:
                written.update(method="trapezoidal", rtol=STABLE_RTOL)
                res.note = (f"explicit Euler-Maruyama at dt = {trial_sc.dt:g} s is above the "
                            f"stability limit {lim:.2g} s of the tuned loop "
                            "(fuzzybct.diagnosis.diagnose): the file is written with the "
                            f"adaptive trapezoidal rule at rtol {STABLE_RTOL:g}")
        res.text = _tuned_text(source_text, sc, plist, best_sc, written)
        res.scenario = _parse_text(res.text, sc.source)
        res.settings["written"] = {"method": res.scenario.method, "dt": res.scenario.dt,
                                   "rtol": res.scenario.rtol,
                                   "noise_scale": res.scenario.noise_scale}
        if int(n_check) > 0:
            check = evaluate(res.scenario, objective=objective, paths=int(n_check),
                             seed=int(seed) + 1, horizon=trial_sc.horizon, keep=keep,
                             confidence=confidence)
            check.update(seed=int(seed) + 1, paths=int(n_check), horizon=trial_sc.horizon,
                         **res.settings["written"])
            res.check = check
    res.wall = _time.perf_counter() - t_start
    res.influence = _influence(res)
    return res


STABLE_RTOL = 1e-3
"""Tolerance of the adaptive trapezoidal rule written where explicit EM's step is unstable."""


def default_horizon(scenario: Scenario) -> float:
    """The horizon :func:`tune` runs by default: ``min(horizon, T_s + 2 s)``.

    Parameters
    ----------
    scenario : Scenario

    Returns
    -------
    float
        [s]; without a settling time, ``min(horizon, 2 s)``.
    """
    ts = scenario.performance.settling_time
    return float(min(scenario.horizon, (float(ts) if ts else 0.0) + 2.0))


def explicit_limit(scenario: Scenario) -> float:
    """Largest stable explicit Euler-Maruyama step of a scenario [s].

    The smallest of the limits :func:`fuzzybct.diagnosis.diagnose` finds: of the
    whole network and per agent at ``t = 0`` and, when those are not already below
    the scenario's ``dt``, per agent after its short noise-free run past ``T_s``
    (made only when it stays explicit, at most 2e6 steps: an implicit short run can
    take minutes).

    Parameters
    ----------
    scenario : Scenario

    Returns
    -------
    float
        ``inf`` when no limit is known.
    """
    from fuzzybct.diagnosis import diagnose

    def smallest(values):
        vals = [float(v) for v in values if v is not None and math.isfinite(v) and v > 0]
        return min(vals) if vals else math.inf

    d = diagnose(scenario, after_settling=False)
    lim = smallest([d.network_limit0] + [a.limit0 for a in d.agents])
    ts = scenario.performance.settling_time
    t_end = min((float(ts) if ts else 0.0) + 0.25, scenario.horizon)
    if lim >= scenario.dt and t_end / min(scenario.dt, 0.5 * lim) <= 2e6:
        late = diagnose(scenario, after_settling=True)
        lim = min(lim, smallest([a.limit_late for a in late.agents]))
    return lim


def _paths_needed(keep: float, confidence: float) -> int:
    n = 1
    while keep_lower_bound(n, n, confidence) < keep:
        n = n * 2 if n < 1024 else n + 1024
        if n > 10**7:
            break
    lo = max(1, n // 2)
    while lo < n:  # the fewest paths that can show it, when all of them hold
        mid = (lo + n) // 2
        if keep_lower_bound(mid, mid, confidence) >= keep:
            n = mid
        else:
            lo = mid + 1
    return n


def _load_with_text(scenario) -> tuple[Scenario, str | None]:
    """The scenario and the TOML text it was read from (None when it has none)."""
    import tomllib

    from fuzzybct.config import _read

    if not isinstance(scenario, Scenario):
        text, source = _read(scenario)
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ScenarioError(f"TOML syntax error: {exc}", source=source) from None
        return parse_scenario(data, source=source), text
    try:  # a loaded scenario: its file's text, if it still describes it
        text, _ = _read(scenario.source)
        if tomllib.loads(text) == scenario.raw:
            return scenario, text
    except (ScenarioError, tomllib.TOMLDecodeError, OSError, ValueError):
        pass
    return scenario, None


def _parse_text(text: str, source: str) -> Scenario:
    import tomllib

    return parse_scenario(tomllib.loads(text), source=source)


_HEADER = "# Tuned by fuzzybct"


def _tuned_text(source_text: str | None, base: Scenario, plist, best: Scenario,
                written: dict) -> str:
    """The user's scenario text with the tuned keys and changed settings edited.

    Only the tuned keys, and the ``[simulation]`` keys whose value changes, are
    touched (``tomlkit`` keeps every other line, comment and the layout); a header
    left by an earlier tune is dropped.
    """
    import tomlkit

    if source_text is None:
        doc = tomlkit.document()
        for k, v in base.raw.items():
            doc[k] = v
    else:
        lines = source_text.splitlines(keepends=True)
        if lines and lines[0].startswith(_HEADER):
            while lines and lines[0].startswith("#"):
                lines.pop(0)
            while lines and not lines[0].strip():
                lines.pop(0)
        doc = tomlkit.parse("".join(lines))
    for p in plist:
        if p.section not in doc:
            doc[p.section] = tomlkit.table()
        doc[p.section][p.key] = best.raw[p.section][p.key]
    edits = {}
    if written["method"] != base.method:
        edits["method"] = written["method"]
    if written["dt"] != base.dt:
        edits["dt"] = float(written["dt"])
    if written["noise_scale"] != base.noise_scale:
        edits["noise_scale"] = float(written["noise_scale"])
    if written["method"] in ("backward-euler", "trapezoidal"):
        if written["rtol"] != base.rtol:
            edits["rtol"] = float(written["rtol"])
        if not base.adaptive and written["method"] != base.method:
            edits["adaptive"] = True
    if edits:
        if "simulation" not in doc:
            doc["simulation"] = tomlkit.table()
        for k, v in edits.items():
            doc["simulation"][k] = v
    return tomlkit.dumps(doc)


def _influence(res: TuneResult) -> dict:
    """|Spearman rank correlation| of each parameter with the score (a ranking only)."""
    from scipy.stats import spearmanr

    if len(res.trials) < 3:
        return {p.name: math.nan for p in res.params}
    score = np.array([t["score"] for t in res.trials])
    out = {}
    for p in res.params:
        x = np.array([t[p.name] for t in res.trials])
        if np.ptp(x) == 0 or np.ptp(score) == 0:
            out[p.name] = 0.0
        else:
            out[p.name] = float(abs(spearmanr(x, score).statistic))
    return out


def write_tuned(res: TuneResult, path, *, command: str = "", overwrite: bool = False,
                failed: bool = False):
    """Write the tuned scenario: the user's file with the tuned keys edited, and the
    search and its held-out check in a comment header.

    Only a text whose own settings (method, step or tolerance, noise scale) passed the
    held-out check is written; ``failed=True`` writes a text whose check failed, with
    a header that says so, and only under a name that contains ``failed``.

    Parameters
    ----------
    res : TuneResult
    path : str or Path
        ``.toml`` file.
    command : str
        The command line that ran the search (recorded in the header).
    overwrite : bool
        Replace an existing file.
    failed : bool
        Write the text of a failed check (see above).

    Returns
    -------
    Path

    Raises
    ------
    ScenarioError
        When no trial was feasible (nothing to write), the check did not run or
        failed (without `failed`), the text does not describe the checked scenario,
        or the file exists.
    """
    import tomllib

    from fuzzybct import __version__
    from fuzzybct.io import _atomic_write, check_output_path

    if res.scenario is None or res.text is None:
        raise ScenarioError(f"no feasible setting in {len(res.trials)} trials: nothing to "
                            "write; widen --bounds, raise --budget or lower --noise-scale",
                            field="--out", value=str(path))
    if res.check is None:
        raise ScenarioError("the held-out check did not run (check_paths = 0): a tuned file "
                            "is written only with settings it has run", field="--out",
                            value=str(path))
    c = res.check
    if not res.passed and not failed:
        raise ScenarioError(_check_line(res) + ": no tuned file written", field="--out",
                            value=str(path))
    if res.passed and failed:
        raise ScenarioError("the held-out check passed: write it without `failed`",
                            field="--out", value=str(path))
    if failed and "failed" not in Path(path).name:
        raise ScenarioError("a tuned file whose held-out check failed is written only under "
                            "a name that contains 'failed'", field="--out", value=str(path))
    if tomllib.loads(res.text) != res.scenario.raw or any(
            getattr(res.scenario, k) != c[k] for k in ("method", "dt", "rtol", "noise_scale")):
        raise ScenarioError("the text differs from the scenario the held-out check ran: "
                            "refused", field="--out", value=str(path))
    path = check_output_path(path, overwrite=overwrite, field="--out")
    s = res.settings
    best = res.best
    w = s["written"]
    head = [f"{_HEADER} {__version__} (differential evolution, seed {s['seed']}).",
            f"# command: {command}" if command else "# command: (library call)",
            f"# search: {len(res.trials)} trials of budget {s['budget']}, objective "
            f"{s['objective']}, {s['paths']} paths per trial, noise scale {s['noise_scale']}, "
            f"horizon {s['horizon']} s, {_method_text(s['method'], s['dt'], s['rtol'])}; "
            f"feasible: P(keep the funnel) >= {s['keep']:g} at confidence "
            f"{s['confidence']:g} (one-sided Wilson bound)",
            "# bounds: " + ", ".join(f"{k} in [{lo:g}, {hi:g}] ({sc})"
                                     for k, (lo, hi, sc) in s["bounds"].items()),
            "# best: " + ", ".join(f"{p.name} = {best[p.name]:.6g}" for p in res.params)
            + f"; objective {best['objective']:.6g}",
            f"# feasible trials: {sum(t['feasible'] for t in res.trials)} of {len(res.trials)}",
            f"# written with: {_method_text(w['method'], w['dt'], w['rtol'])}, noise scale "
            f"{w['noise_scale']:g}" + (f" ({res.note})" if res.note else ""),
            "# " + _check_line(res)
            + (f", objective {c['objective']:.6g}" if c["feasible"] else ""),
            f"# horizon of the file: {res.scenario.horizon:g} s"
            + ("" if res.scenario.horizon <= c["horizon"] else
               f" (tuned and checked over the first {c['horizon']:g} s only)")]
    if failed:
        head.insert(0, "# HELD-OUT CHECK FAILED: these settings did not keep the funnel as "
                       "required; kept for inspection only.")
    text = "\n".join(head) + "\n\n" + res.text
    _atomic_write(path, lambda tmp: Path(tmp).write_text(text))
    return path


def _method_text(method: str, dt: float, rtol: float) -> str:
    if method in ("backward-euler", "trapezoidal"):
        return f"method {method} (rtol {rtol:g})"
    return f"method {method}, dt {dt:g} s"


def _check_line(res: TuneResult) -> str:
    """One line: the held-out check and its outcome."""
    c = res.check
    s = res.settings
    head = (f"held-out check ({c['paths']} fresh paths, seed {c['seed']}, "
            f"{_method_text(c['method'], c['dt'], c['rtol'])}, noise scale "
            f"{c['noise_scale']:g}, {c['horizon']:g} s): ")
    kept = c["paths"] - c["n_failed"]
    bound = f"P(keep) >= {c['p_keep_low']:.3f} at confidence {s['confidence']:g}"
    if c["feasible"]:
        return head + f"passed, {kept} of {c['paths']} paths kept the funnel, {bound}"
    first = (f" (first at {c['first_failure']:.4g} s)"
             if math.isfinite(c["first_failure"]) else "")
    return (head + f"FAILED, {c['n_failed']} of {c['paths']} paths failed{first}, {bound} "
            f"< {s['keep']:g}")


def plot_trials(res: TuneResult, path, *, overwrite: bool = False):
    """Figure of the trials over the two most influential parameters.

    Feasible trials are coloured by their objective, infeasible ones are grey
    crosses; the best is circled.  With one parameter the score is plotted against it.

    Parameters
    ----------
    res : TuneResult
    path : str or Path
        Image file (``.png``, ``.pdf``, ``.svg``).
    overwrite : bool

    Returns
    -------
    Path
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fuzzybct.io import check_output_path

    path = check_output_path(path, overwrite=overwrite, field="--figure")
    ranked = sorted(res.params, key=lambda p: -(res.influence.get(p.name) or 0.0))
    feas = [t for t in res.trials if t["feasible"]]
    infe = [t for t in res.trials if not t["feasible"]]
    fig, ax = plt.subplots(figsize=(6, 4.5), constrained_layout=True)
    if len(ranked) == 1:
        p = ranked[0]
        ax.plot([t[p.name] for t in infe], [t["survival"] for t in infe], "x", color="0.5",
                label="left the funnel / diverged (fraction of horizon survived)")
        ax2 = ax.twinx()
        ax2.plot([t[p.name] for t in feas], [t["objective"] for t in feas], "o", color="C0",
                 label=f"held: {res.settings['objective']}")
        ax.set_xlabel(p.name)
        ax.set_ylabel("survived fraction (infeasible trials)")
        ax2.set_ylabel(res.settings["objective"])
        if p.log:
            ax.set_xscale("log")
    else:
        px, py = ranked[0], ranked[1]
        ax.plot([t[px.name] for t in infe], [t[py.name] for t in infe], "x", color="0.6",
                label="left the funnel / diverged")
        if feas:
            sc = ax.scatter([t[px.name] for t in feas], [t[py.name] for t in feas],
                            c=[t["objective"] for t in feas], cmap="viridis", label="held")
            fig.colorbar(sc, ax=ax, label=res.settings["objective"])
        ax.set_xlabel(f"{px.name} (influence {res.influence.get(px.name, 0):.2f})")
        ax.set_ylabel(f"{py.name} (influence {res.influence.get(py.name, 0):.2f})")
        if px.log:
            ax.set_xscale("log")
        if py.log:
            ax.set_yscale("log")
    if res.best is not None and len(ranked) >= 2:
        ax.plot(res.best[ranked[0].name], res.best[ranked[1].name], "o", ms=14, mfc="none",
                mec="C3", label="best")
    ax.set_title(f"{len(res.trials)} trials, {len(feas)} kept the funnel on every path")
    handles, labels = [], []
    for a in fig.axes:  # one legend for both y axes of the one-parameter figure
        h, lab = a.get_legend_handles_labels()
        handles += h
        labels += lab
    ax.legend(handles, labels, loc="best", fontsize=8)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
