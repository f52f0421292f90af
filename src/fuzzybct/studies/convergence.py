"""Time-step convergence of the integrators against a fine explicit reference.

The closed loop of the paper (eqs. 9-34) is stiff after the settling time: the
last-step control (eq. 33) carries ``xi^4`` with ``xi >= pi / (2 sigma_inf)``
(DESIGN.md section 3), so explicit Euler-Maruyama needs ``dt`` of 1e-5 or
less, and a drift-implicit scheme that runs at 1e-4 may damp a real
instability.  :func:`convergence_study` decides, per scheme, which step sizes
give the same statistics as a fine explicit Euler-Maruyama reference.

Procedure
---------
1. Every run is driven by the *same* Brownian paths: a run at step ``dt`` uses
   ``simulate(..., brownian_substeps=dt / ref_dt)``, so that each of its
   increments is the sum of the ``dt / ref_dt`` fine increments that the
   reference (explicit EM at ``ref_dt``, one sub-step) uses over that step.
   Hence ``dt / ref_dt`` must be an integer for every ``dt`` of the grid.
   When an implicit scheme (``trapezoidal``, ``backward-euler``) is in the study,
   every run reads each path's virtual Brownian tree instead (``noise = "tree"``,
   :mod:`fuzzybct._kernel.brownian`): its increments on the grid ``k dt`` are the
   same path's for every ``dt``; the implicit schemes run with fixed steps of ``dt``.
2. The reference is checked against explicit EM at ``2 ref_dt`` on the same
   paths ("reference converged", below).
3. Per (method, dt) the statistics of the paths are compared with the
   reference's Monte Carlo confidence intervals.

Statistics (per method and dt, over the ``paths`` sample paths)
---------------------------------------------------------------
``zmax``
    ``E max_{t >= T_s} |z_i1|`` per agent (eq. 11), from the kernel's running
    maximum over every step (not only the recorded ones).  The rule of the one
    statistics layer (:data:`fuzzybct.stats.RULE`): the mean is over the paths that
    ran to the horizon; paths that stopped (funnel exit, divergence) are counted in
    ``p_exit`` / ``p_div``, never averaged in (``zmax_n`` counts the paths that have
    a value).  95 % Student-t interval over the paths (:func:`fuzzybct.stats.mean_ci`):
    ``mean +- t_{0.975, n-1} s / sqrt(n)``.
``umax``
    ``E max_t |u_ih|`` per agent (eq. 33), max over the agent's actuators, same
    interval.
``p_exit``, ``p_div``
    Share of paths that left the funnel (``|z_i1| >= sigma``, the path stops)
    and share that diverged (state not finite or above
    :data:`fuzzybct.simulation.DIVERGENCE_LIMIT`), each with a 95 % Wilson score
    interval.  A path does at most one of the two.
``strong_error``
    ``E max_{t_k} max_i |y_i(t_k) - y_i^ref(t_k)|`` over the recorded samples
    ``t_k`` (every run records at the same ``record_every``, a multiple of
    every ``dt``), with a t-interval.  Only samples at which the reference path
    is still running count; a sample at which the reference runs but the
    compared run has stopped counts as an infinite error.
    ``strong_error_agent`` keeps the agents apart.

Acceptance of a (method, dt) cell
---------------------------------
All of:

- ``zmax`` of every agent lies in the reference band ``zmax_ref +- h``,
  ``h = max(t_{0.975, n-1} s / sqrt(n), rtol |zmax_ref|)``: the Monte Carlo
  interval of the reference, with a relative floor `rtol` so that noise-free
  runs (all paths equal, an interval of zero width) can be compared at all;
  ``rtol = 0`` gives the bare Monte Carlo interval.  A value that is undefined
  (every path stopped before ``T_s``) agrees only with an undefined one;
- ``p_exit`` lies in the reference's Wilson interval;
- no path diverges where no reference path diverges (otherwise ``p_div`` lies
  in the reference's Wilson interval).

The *largest acceptable dt* of a method is the largest ``dt`` of the grid that
is accepted together with every finer ``dt`` of the grid (a cell that passes
while a finer one fails is not named).  "Reference converged" means that the
run at ``2 ref_dt`` passes the same test against the reference; only then is
the largest acceptable dt reported as *validated*.
"""

from __future__ import annotations

import contextlib

import json
import math
import time as _time
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import numpy as np
import xarray as xr

from fuzzybct.config import Scenario, load_scenario
from fuzzybct.stats import mean_ci
from fuzzybct.stats import wilson_interval as _wilson
from fuzzybct.errors import ScenarioError
from fuzzybct.integrators import IMPLICIT_METHODS, method_id

__all__ = ["ConvergenceResult", "convergence_study", "convergence_markdown",
           "convergence_rows", "convergence_figure", "write_convergence", "parse_float_list",
           "t_interval", "DEFAULT_DTS", "Z_95"]

DEFAULT_DTS: tuple[float, ...] = (1e-4, 3e-5, 1e-5)
"""Default step-size grid [s]."""

Z_95 = 1.959963984540054
"""Standard normal 97.5 % quantile (two-sided 95 % intervals)."""

_REF_LABELS = ("ref", "ref2")


class ConvergenceResult(NamedTuple):
    """What :func:`convergence_study` returns (unpacks as ``table, summary``).

    Attributes
    ----------
    table : xarray.Dataset
        The statistics, dims ``method``, ``dt``, ``agent`` (and ``path``,
        ``reference``); see :func:`convergence_study`.
    summary : dict
        Reference convergence, the largest acceptable and the validated dt per
        method, run settings and total wall time (also stored as JSON in
        ``table.attrs["summary"]``).
    """

    table: xr.Dataset
    summary: dict


# ---------------------------------------------------------------------------
# Interval estimates
# ---------------------------------------------------------------------------


def t_interval(values, axis: int = 0, level: float = 0.95):
    """Student-t confidence interval of a mean, ignoring NaN, along an axis.

    The interval of each column is :func:`fuzzybct.stats.mean_ci` (the one statistics
    layer); this study adds one rule on top: a column with an infinite sample (a
    diverged path's strong error) has an infinite mean and interval.

    Parameters
    ----------
    values : array_like
        Samples along `axis` (NaN = no sample; ``inf`` makes the mean infinite).
    axis : int
    level : float
        Two-sided confidence level.

    Returns
    -------
    mean, low, high : ndarray
        ``mean +- t_{(1+level)/2, n-1} s / sqrt(n)``; ``low``/``high`` are NaN
        with fewer than two samples, ``inf`` where a sample is infinite.
    n : ndarray of int
        Number of samples used.
    """
    a = np.moveaxis(np.asarray(values, dtype=float), axis, 0)
    shape = a.shape[1:]
    cols = a.reshape(a.shape[0], -1)
    mean, low, high = (np.empty(cols.shape[1]) for _ in range(3))
    n = np.sum(~np.isnan(cols), axis=0)
    for j in range(cols.shape[1]):
        if np.isinf(cols[:, j]).any():
            mean[j] = low[j] = high[j] = np.inf
            continue
        est = mean_ci(cols[:, j], confidence=level)
        mean[j], low[j], high[j] = est.value, est.lo, est.hi
    return mean.reshape(shape), low.reshape(shape), high.reshape(shape), n.reshape(shape)


def _wilson_elementwise(k, n, z: float = Z_95):
    """Wilson score interval of a binomial proportion, element by element.

    Each element is :func:`fuzzybct.stats.wilson_interval` (the one statistics layer).

    Parameters
    ----------
    k, n : array_like of int
        Successes and trials (``n >= 1``).
    z : float
        Normal quantile of the two-sided level (1.96 for 95 %).

    Returns
    -------
    p, low, high : ndarray
        ``k / n`` and the interval
        ``(p + z^2/2n -+ z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)``.
    """
    from scipy.stats import norm

    level = float(2 * norm.cdf(z) - 1)
    kk, nn = np.broadcast_arrays(np.asarray(k), np.asarray(n))
    out = np.array([_wilson(int(a), int(b), level) for a, b in zip(kk.ravel(), nn.ravel())],
                   dtype=float).reshape(kk.shape + (3,))
    return out[..., 0], out[..., 1], out[..., 2]


class _quiet:
    """Silence numpy's 'mean of empty slice' warnings (NaN is the answer)."""

    def __enter__(self):
        import warnings

        self._cm = warnings.catch_warnings()
        self._cm.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *exc):
        return self._cm.__exit__(*exc)


# ---------------------------------------------------------------------------
# One run and its per-path numbers
# ---------------------------------------------------------------------------


def _run(sc, *, method, dt, substeps, paths, seed, noise_scale, horizon, record_every,
         progress, threads, on_funnel_exit, **extra) -> dict:
    from fuzzybct.simulation import simulate

    # the increments drawn by NumPy from each path's PCG64 stream and fed to the kernel,
    # not the kernel's own (the default): the study's documented results
    # (docs/results/convergence_*.md) were computed on these paths
    extra.setdefault("noise", "pcg64")
    ds = simulate(sc, paths=paths, seed=seed, dt=dt, horizon=horizon, noise_scale=noise_scale,
                  method=method, record_every=record_every, brownian_substeps=substeps,
                  progress=progress, threads=threads, on_funnel_exit=on_funnel_exit, **extra)
    if ds.attrs["partial"]:
        raise KeyboardInterrupt
    return _numbers(ds)


def _numbers(ds) -> dict:
    """The per-path numbers of one run that the study needs.

    ``zmax`` and ``umax`` follow the rule of :data:`fuzzybct.stats.RULE`: NaN for a path
    that left the funnel or diverged (it is counted by ``n_exit`` / ``n_div``, never
    averaged in).
    """
    from fuzzybct.stats import path_status

    stopped = path_status(ds)["stopped"]
    zmax = ds.max_abs_z_after_settling.transpose("path", "agent").values.copy()
    umax = ds.max_abs_u.transpose("path", "agent").values.copy()
    zmax[stopped] = np.nan
    umax[stopped] = np.nan
    return {"zmax": zmax,
            "umax": umax,
            "exit_time": ds.funnel_exit_time.values.copy(),
            "diverged_time": ds.diverged_time.values.copy(),
            "y": ds.y.values.copy(), "wall": float(ds.attrs["wall_time_s"]),
            "settling_time": float(ds.attrs["settling_time"]),
            "n_time": int(ds.sizes["time"])}


def _strong_error(y, y_ref) -> np.ndarray:
    """Per path and agent: max over samples where the reference runs of |y - y_ref|."""
    ref_on = np.isfinite(y_ref)
    d = np.abs(y - y_ref)
    d = np.where(ref_on & ~np.isfinite(y), np.inf, d)     # stopped while the reference runs
    d = np.where(ref_on, d, -np.inf)
    out = d.max(axis=1)                                    # over time
    return np.where(np.isneginf(out), np.nan, out)         # reference never ran


def _cell_stats(run: dict, ref: dict | None) -> dict:
    zm, zl, zh, zn = t_interval(run["zmax"], axis=0)
    um, ul, uh, _ = t_interval(run["umax"], axis=0)
    n = run["exit_time"].shape[0]
    n_exit = int(np.isfinite(run["exit_time"]).sum())
    n_div = int(np.isfinite(run["diverged_time"]).sum())
    pe, pel, peh = _wilson_elementwise(n_exit, n)
    pd, pdl, pdh = _wilson_elementwise(n_div, n)
    if ref is None:
        se_agent_path = np.zeros_like(run["zmax"])
    else:
        se_agent_path = _strong_error(run["y"], ref["y"])
    with _quiet():
        se_path = np.where(np.all(np.isnan(se_agent_path), axis=1), np.nan,
                           np.nanmax(np.where(np.isnan(se_agent_path), -np.inf,
                                              se_agent_path), axis=1))
    sm, sl, sh, _ = t_interval(se_path)
    sam, _, _, _ = t_interval(se_agent_path, axis=0)
    return {"zmax_mean": zm, "zmax_lo": zl, "zmax_hi": zh, "zmax_n": zn,
            "umax_mean": um, "umax_lo": ul, "umax_hi": uh,
            "n_exit": n_exit, "p_exit": float(pe), "p_exit_lo": float(pel),
            "p_exit_hi": float(peh), "n_div": n_div, "p_div": float(pd),
            "p_div_lo": float(pdl), "p_div_hi": float(pdh),
            "strong_error": float(sm), "strong_error_lo": float(sl),
            "strong_error_hi": float(sh), "strong_error_agent": sam,
            "strong_error_path": se_path, "wall_time_s": run["wall"]}


def _band(ref: dict, rtol: float):
    """The reference band of zmax per agent: centre, low, high."""
    m = ref["zmax_mean"]
    half_mc = ref["zmax_hi"] - m
    half = np.fmax(half_mc, rtol * np.abs(m))    # fmax: a NaN interval falls back to rtol
    return m, m - half, m + half


def _accept(cell: dict, ref: dict, rtol: float) -> dict:
    """The three acceptance tests of a cell against the reference (module docstring)."""
    m, lo, hi = _band(ref, rtol)
    v = cell["zmax_mean"]
    both_nan = np.isnan(v) & np.isnan(m)
    eps = 1e-12
    with np.errstate(invalid="ignore"):
        z_ok = both_nan | ((v >= lo - eps * np.abs(lo)) & (v <= hi + eps * np.abs(hi)))
    exit_ok = ref["p_exit_lo"] - eps <= cell["p_exit"] <= ref["p_exit_hi"] + eps
    if ref["n_div"] == 0:
        div_ok = cell["n_div"] == 0
    else:
        div_ok = ref["p_div_lo"] - eps <= cell["p_div"] <= ref["p_div_hi"] + eps
    return {"zmax_ok": z_ok, "exit_ok": bool(exit_ok), "div_ok": bool(div_ok),
            "acceptable": bool(np.all(z_ok) and exit_ok and div_ok)}


# ---------------------------------------------------------------------------
# The study
# ---------------------------------------------------------------------------


def parse_float_list(text: str, field: str) -> list[float]:
    """Parse a comma-separated list of numbers (``"1e-4,3e-5"``), as the CLI takes it.

    Parameters
    ----------
    text : str
    field : str
        Named in the error message (``"--dts"``).

    Returns
    -------
    list of float

    Raises
    ------
    ScenarioError
        If an item is not a number or the list is empty.
    """
    items = [t.strip() for t in str(text).split(",") if t.strip()]
    if not items:
        raise ScenarioError("needs at least one value", field=field, value=text)
    try:
        return [float(t) for t in items]
    except ValueError:
        raise ScenarioError("must be comma-separated numbers", field=field,
                            value=text) from None


def _check_grid(dts, ref_dt):
    if isinstance(dts, (int, float)):
        dts = (dts,)
    try:
        dts = [float(d) for d in dts]
    except (TypeError, ValueError):
        raise ScenarioError("must be a list of step sizes", field="dts", value=dts) from None
    if not dts:
        raise ScenarioError("needs at least one step size", field="dts", value=dts)
    for d in dts:
        if not (math.isfinite(d) and d > 0):
            raise ScenarioError("every step size must be finite and > 0", field="dts",
                                value=d)
    if len(set(dts)) != len(dts):
        raise ScenarioError("step sizes must be distinct", field="dts", value=dts)
    if ref_dt is None:
        ref_dt = min(dts) / 10
    ref_dt = float(ref_dt)
    if not (math.isfinite(ref_dt) and ref_dt > 0):
        raise ScenarioError("must be finite and > 0", field="ref_dt", value=ref_dt)
    subs = []
    for d in dts:
        m = round(d / ref_dt)
        if m < 1 or abs(m * ref_dt - d) > 1e-9 * d:
            raise ScenarioError(f"every dt must be an integer multiple of ref_dt = {ref_dt:g} "
                                "(the runs share the reference's Brownian path)",
                                field="dts", value=d)
        subs.append(int(m))
    return dts, ref_dt, subs


def convergence_study(scenario, methods: Sequence[str] = ("euler-maruyama", "trapezoidal"),
                      dts: Sequence[float] = DEFAULT_DTS, ref_dt: float | None = None,
                      paths: int = 8, horizon: float | None = None,
                      noise_scale: float | None = None, seed: int = 0, *,
                      record_every: float = 0.01, rtol: float = 0.05,
                      on_funnel_exit: str = "stop", threads: int | None = None,
                      progress: bool | None = None,
                      on_run: Callable[[int, int, str], None] | None = None,
                      out=None, overwrite: bool = False, workers: int = 1,
                      scheduler: str | None = None, paths_per_task: int | None = None,
                      executor=None) -> ConvergenceResult:
    """Compare integrators and step sizes with a fine explicit EM reference.

    See the module docstring for the statistics and the acceptance rule.
    Runs ``len(methods) * len(dts) + 2`` simulations (the reference at
    `ref_dt` and its check at ``2 ref_dt``; a grid cell that is explicit EM at
    one of these is not run twice).

    Parameters
    ----------
    scenario : str, Path or Scenario
        A built-in name, a TOML file or a loaded scenario.
    methods : sequence of str
        Schemes of :data:`fuzzybct.integrators.METHODS` to test.  The implicit ones
        (``trapezoidal``, ``backward-euler``) run with fixed steps of each `dts` on each
        path's virtual Brownian tree; when one is listed, every run (the EM reference
        too) reads the tree (``noise = "tree"``) instead of summed PCG64 sub-steps, so
        that all see the same Brownian path.
    dts : sequence of float
        Step sizes [s]; each an integer multiple of `ref_dt`.
    ref_dt : float, optional
        Step of the explicit EM reference (default ``min(dts) / 10``).
    paths : int
        Monte Carlo paths (>= 2: the intervals need a spread).
    horizon : float, optional
        Simulated time [s] (default: the scenario's).  Rounded to a multiple of
        ``lcm(dt / ref_dt, 2) * ref_dt`` so that every run ends at the same
        instant (``attrs["horizon"]`` holds the value used).
    noise_scale : float, optional
        Multiplies every diffusion term (default: the scenario's).
    seed : int
        Root seed: path ``p`` has the same Brownian path in every run.
    record_every : float
        Target sampling interval of y for the strong error; rounded up to a
        common multiple of every step (``attrs["record_every"]``).
    rtol : float
        Relative floor of the reference band of ``zmax`` (module docstring);
        ``0`` uses the bare Monte Carlo interval.
    on_funnel_exit : {"stop", "saturate"}
        Passed to :func:`~fuzzybct.simulation.simulate`.
    threads : int, optional
        Kernel threads.
    progress : bool, optional
        Progress bar of each run (default: for runs longer than about 2 s).
    on_run : callable, optional
        Called as ``on_run(index, total, label)`` before each run (in this process)
        or as each run completes (on the execution layer).
    out : str or Path, optional
        If given, :func:`write_convergence` writes the table, markdown and
        figure into this folder.
    overwrite : bool
        Replace existing files in `out`.
    workers, scheduler, paths_per_task, executor : optional
        The execution layer (:mod:`fuzzybct._cluster`): with ``workers > 1``, a
        `scheduler` address (or ``$FUZZYBCT_SCHEDULER``) or an open `executor`, the
        runs are split into tasks of `paths_per_task` paths and run on Dask; every
        run is bit-identical to the run in this process (each path keeps its own
        Brownian path), so the table does not depend on where it was computed
        (but for the wall times).

    Returns
    -------
    ConvergenceResult
        ``(table, summary)``.  `table` has dims ``method``, ``dt``, ``agent``,
        ``path`` and ``reference`` (``"ref"`` at `ref_dt`, ``"ref2"`` at
        ``2 ref_dt``) with, per (method, dt): ``zmax_mean/lo/hi/n`` and
        ``umax_mean/lo/hi`` (per agent), ``p_exit/lo/hi``, ``n_exit``,
        ``p_div/lo/hi``, ``n_div``, ``strong_error/lo/hi``,
        ``strong_error_agent``, ``wall_time_s``, the flags ``zmax_ok``,
        ``exit_ok``, ``div_ok``, ``acceptable`` (0/1) and per path
        ``zmax_path``, ``exit_time``, ``diverged_time``,
        ``strong_error_path``; the same statistics of the two reference runs as
        ``ref_*`` variables over ``reference``, and the band
        ``zmax_band_lo/hi`` (per agent).

    Raises
    ------
    ScenarioError
        For a bad option (unknown method, a dt that is not a multiple of
        `ref_dt`, fewer than two paths, ...).
    KeyboardInterrupt
        If a run was interrupted (nothing partial is returned).
    """
    t_start = _time.perf_counter()
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    if isinstance(methods, str):
        methods = [m.strip() for m in methods.split(",") if m.strip()]
    methods = list(methods)
    if not methods:
        raise ScenarioError("needs at least one method", field="methods", value=methods)
    for m in methods:
        method_id(m)
    if len(set(methods)) != len(methods):
        raise ScenarioError("methods must be distinct", field="methods", value=methods)
    dts, ref_dt, subs = _check_grid(dts, ref_dt)
    if int(paths) != paths or paths < 2:
        raise ScenarioError("must be an integer >= 2 (confidence intervals need a spread)",
                            field="paths", value=paths)
    paths = int(paths)
    if not (math.isfinite(rtol) and rtol >= 0):
        raise ScenarioError("must be finite and >= 0", field="rtol", value=rtol)
    if not (math.isfinite(record_every) and record_every > 0):
        raise ScenarioError("must be finite and > 0", field="record_every", value=record_every)
    horizon = float(sc.horizon if horizon is None else horizon)
    if not (math.isfinite(horizon) and horizon > 0):
        raise ScenarioError("must be finite and > 0", field="horizon", value=horizon)
    noise_scale = float(sc.noise_scale if noise_scale is None else noise_scale)
    if not (math.isfinite(noise_scale) and noise_scale >= 0):
        raise ScenarioError("must be finite and >= 0", field="noise_scale", value=noise_scale)
    # a common grid (in units of ref_dt) for the end time and the samples
    unit = math.lcm(2, *subs)
    rec_units = unit * max(1, math.ceil(record_every / (unit * ref_dt) - 1e-9))
    h_units = unit * max(1, round(horizon / (unit * ref_dt)))
    horizon_used = h_units * ref_dt
    record_used = rec_units * ref_dt
    if rec_units > h_units:
        raise ScenarioError(f"the sampling interval {record_used:g} s (a common multiple of "
                            "the steps) exceeds the horizon", field="horizon", value=horizon)
    # the runs: the reference first, its check, then the grid
    jobs = [("euler-maruyama", 1, "ref"), ("euler-maruyama", 2, "ref2")]
    for meth in methods:
        for m in subs:
            jobs.append((meth, m, None))
    cache: dict = {}
    order = []
    for meth, m, _ in jobs:
        if (meth, m) not in order:
            order.append((meth, m))
    tree = any(m in IMPLICIT_METHODS for m in methods)
    common = dict(paths=paths, seed=seed, noise_scale=noise_scale, horizon=horizon_used,
                  record_every=record_used, progress=progress, threads=threads,
                  on_funnel_exit=on_funnel_exit)
    step_of = {1: ref_dt, 2: 2 * ref_dt}
    step_of.update({m: d for d, m in zip(dts, subs)})   # the grid's values, as given

    def run_kw(meth, m):
        """The per-run options: the tree for every run when an implicit scheme is in."""
        if not tree:  # each path's NumPy PCG64 increments (see `_run`)
            return {"method": meth, "dt": step_of[m], "brownian_substeps": m, "noise": "pcg64"}
        kw = {"method": meth, "dt": step_of[m], "brownian_substeps": 1, "noise": "tree"}
        if meth in IMPLICIT_METHODS:
            kw["adaptive"] = False
        return kw

    def label(meth, m):
        what = {1: " (reference)", 2: " (reference check)"}.get(m, "") \
            if meth == "euler-maruyama" else ""
        return (f"{meth} dt = {step_of[m]:.3g} s, {m} Brownian sub-step(s) of "
                f"{ref_dt:.3g} s, {paths} paths, horizon {horizon_used:g} s{what}")

    from fuzzybct import _cluster

    if executor is None and _cluster.resolve_scheduler(scheduler) is None and workers == 1:
        for k, (meth, m) in enumerate(order):
            if on_run is not None:
                on_run(k + 1, len(order), label(meth, m))
            kw = run_kw(meth, m)
            cache[(meth, m)] = _run(sc, substeps=kw.pop("brownian_substeps"), **kw, **common)
    else:
        kw = {k: v for k, v in common.items() if k not in ("paths", "progress", "threads")}
        runs = [{"scenario": sc, "paths": paths,
                 "simulate": dict(kw, **run_kw(meth, m))}
                for meth, m in order]
        done = [0]

        def finished(r, ds):
            done[0] += 1
            if on_run is not None:
                on_run(done[0], len(order), label(*order[r]) + " (done)")

        ctx = (_cluster.executor(workers, scheduler) if executor is None
               else contextlib.nullcontext(executor))
        with ctx as ex:
            results = _cluster.simulate_paths(ex, runs, per_task=paths_per_task,
                                              on_done=finished, threads=threads)
        for key, ds in zip(order, results):
            cache[key] = _numbers(ds)
    ref_run = cache[("euler-maruyama", 1)]
    n_time = {r["n_time"] for r in cache.values()}
    if len(n_time) != 1:  # pragma: no cover - guaranteed by the common grid
        raise RuntimeError(f"runs recorded different numbers of samples: {n_time}")
    ref = _cell_stats(ref_run, None)
    ref2 = _cell_stats(cache[("euler-maruyama", 2)], ref_run)
    ref2_acc = _accept(ref2, ref, rtol)
    cells = {(meth, m): _cell_stats(cache[(meth, m)], ref_run) for meth in methods
             for m in subs}
    accs = {key: _accept(c, ref, rtol) for key, c in cells.items()}
    table = _assemble(sc, methods, dts, subs, ref_dt, cells, accs, ref, ref2, ref2_acc,
                      cache, rtol=rtol, horizon=horizon_used, record=record_used,
                      noise_scale=noise_scale, seed=seed, paths=paths)
    summary = _summary(table, ref2_acc, wall=_time.perf_counter() - t_start)
    table.attrs["summary"] = json.dumps(summary)
    table.attrs["reference_converged"] = int(summary["reference_converged"])
    table.attrs["total_wall_time_s"] = summary["total_wall_time_s"]
    result = ConvergenceResult(table, summary)
    if out is not None:
        write_convergence(result, out, overwrite=overwrite)
    return result


def _assemble(sc, methods, dts, subs, ref_dt, cells, accs, ref, ref2, ref2_acc, cache, *,
              rtol, horizon, record, noise_scale, seed, paths) -> xr.Dataset:
    N = sc.n_agents
    nm, nd = len(methods), len(dts)

    def grid(key, shape=(), dtype=float):
        arr = np.empty((nm, nd) + shape, dtype=dtype)
        for a, meth in enumerate(methods):
            for b, m in enumerate(subs):
                arr[a, b] = cells[(meth, m)][key]
        return arr

    def flags(key, shape=()):
        arr = np.empty((nm, nd) + shape, dtype=np.int8)
        for a, meth in enumerate(methods):
            for b, m in enumerate(subs):
                arr[a, b] = accs[(meth, m)][key]
        return arr

    def per_path(key):
        arr = np.empty((nm, nd, paths) + cache[("euler-maruyama", 1)][key].shape[1:])
        for a, meth in enumerate(methods):
            for b, m in enumerate(subs):
                arr[a, b] = cache[(meth, m)][key]
        return arr

    MD, MDA, MDP = ("method", "dt"), ("method", "dt", "agent"), ("method", "dt", "path")
    data = {
        "zmax_mean": (MDA, grid("zmax_mean", (N,)),
                      {"long_name": "mean over paths of max_{t >= T_s} |z_i1| (eq. 11)"}),
        "zmax_lo": (MDA, grid("zmax_lo", (N,)), {"long_name": "95 % t-interval, low"}),
        "zmax_hi": (MDA, grid("zmax_hi", (N,)), {"long_name": "95 % t-interval, high"}),
        "zmax_n": (MDA, grid("zmax_n", (N,), np.int64),
                   {"long_name": "paths that reached T_s"}),
        "umax_mean": (MDA, grid("umax_mean", (N,)),
                      {"long_name": "mean over paths of max_t |u_ih| (eq. 33)"}),
        "umax_lo": (MDA, grid("umax_lo", (N,)), {"long_name": "95 % t-interval, low"}),
        "umax_hi": (MDA, grid("umax_hi", (N,)), {"long_name": "95 % t-interval, high"}),
        "n_exit": (MD, grid("n_exit", (), np.int64), {"long_name": "paths that left the funnel"}),
        "p_exit": (MD, grid("p_exit"), {"long_name": "funnel-exit probability"}),
        "p_exit_lo": (MD, grid("p_exit_lo"), {"long_name": "95 % Wilson interval, low"}),
        "p_exit_hi": (MD, grid("p_exit_hi"), {"long_name": "95 % Wilson interval, high"}),
        "n_div": (MD, grid("n_div", (), np.int64), {"long_name": "paths that diverged"}),
        "p_div": (MD, grid("p_div"), {"long_name": "divergence probability"}),
        "p_div_lo": (MD, grid("p_div_lo"), {"long_name": "95 % Wilson interval, low"}),
        "p_div_hi": (MD, grid("p_div_hi"), {"long_name": "95 % Wilson interval, high"}),
        "strong_error": (MD, grid("strong_error"),
                         {"long_name": "E max_t max_i |y_i - y_i^ref| on the same Brownian path"}),
        "strong_error_lo": (MD, grid("strong_error_lo"), {"long_name": "95 % t-interval, low"}),
        "strong_error_hi": (MD, grid("strong_error_hi"), {"long_name": "95 % t-interval, high"}),
        "strong_error_agent": (MDA, grid("strong_error_agent", (N,)),
                               {"long_name": "E max_t |y_i - y_i^ref|"}),
        "wall_time_s": (MD, grid("wall_time_s"), {"long_name": "wall time of the run",
                                                   "units": "s"}),
        "zmax_ok": (MDA, flags("zmax_ok", (N,)),
                    {"long_name": "zmax inside the reference band (1 = yes)"}),
        "exit_ok": (MD, flags("exit_ok"),
                    {"long_name": "p_exit inside the reference's Wilson interval"}),
        "div_ok": (MD, flags("div_ok"),
                   {"long_name": "no divergence where the reference has none"}),
        "acceptable": (MD, flags("acceptable"), {"long_name": "all three tests pass"}),
        "zmax_path": (MDP + ("agent",), per_path("zmax"),
                      {"long_name": "max_{t >= T_s} |z_i1| per path"}),
        "exit_time": (MDP, per_path("exit_time"), {"long_name": "funnel exit time (NaN: never)",
                                                   "units": "s"}),
        "diverged_time": (MDP, per_path("diverged_time"),
                          {"long_name": "divergence time (NaN: never)", "units": "s"}),
        "strong_error_path": (MDP, grid("strong_error_path", (paths,)),
                              {"long_name": "max_t max_i |y_i - y_i^ref| per path"}),
    }
    refs = (ref, ref2)
    R, RA = ("reference",), ("reference", "agent")
    for key in ("zmax_mean", "zmax_lo", "zmax_hi", "umax_mean", "umax_lo", "umax_hi",
                "strong_error_agent"):
        data["ref_" + key] = (RA, np.stack([r[key] for r in refs]),
                              {"long_name": data[key][2]["long_name"]})
    for key in ("n_exit", "p_exit", "p_exit_lo", "p_exit_hi", "n_div", "p_div", "p_div_lo",
                "p_div_hi", "strong_error", "strong_error_lo", "strong_error_hi",
                "wall_time_s"):
        data["ref_" + key] = (R, np.array([r[key] for r in refs]),
                              {"long_name": data[key][2]["long_name"]})
    data["ref_zmax_n"] = (RA, np.stack([r["zmax_n"] for r in refs]).astype(np.int64),
                          {"long_name": "paths that reached T_s"})
    _, blo, bhi = _band(ref, rtol)
    data["zmax_band_lo"] = (("agent",), blo, {"long_name": "reference band of zmax, low"})
    data["zmax_band_hi"] = (("agent",), bhi, {"long_name": "reference band of zmax, high"})
    data["ref2_zmax_ok"] = (("agent",), ref2_acc["zmax_ok"].astype(np.int8),
                            {"long_name": "2 ref_dt run inside the reference band"})
    coords = {"method": np.array(methods, dtype=object), "dt": np.array(dts, dtype=float),
              "agent": np.arange(1, N + 1), "path": np.arange(paths),
              "reference": np.array(_REF_LABELS, dtype=object),
              "brownian_substeps": ("dt", np.array(subs, dtype=np.int64)),
              "reference_dt": ("reference", np.array([ref_dt, 2 * ref_dt]))}
    attrs = {"title": f"fuzzybct convergence study of scenario {sc.name!r}",
             "scenario": sc.name, "scenario_toml": sc.to_toml(),
             "reconstruction": sc.reconstruction or "", "paths": int(paths),
             "seed": int(seed), "horizon": float(horizon), "noise_scale": float(noise_scale),
             "ref_dt": float(ref_dt), "record_every": float(record), "rtol": float(rtol),
             "settling_time": float(cache[("euler-maruyama", 1)]["settling_time"]),
             "confidence": "95 %: Student-t intervals of means, Wilson intervals of "
                           "proportions, over paths",
             "acceptance": "zmax per agent inside ref +- max(t-interval, rtol |ref|); "
                           "p_exit inside the reference's Wilson interval; no divergence "
                           "where the reference has none",
             "ref2_exit_ok": int(ref2_acc["exit_ok"]), "ref2_div_ok": int(ref2_acc["div_ok"])}
    return xr.Dataset(data, coords=coords, attrs=attrs)


def _largest_acceptable(acc_row: np.ndarray, dts: np.ndarray):
    """Largest dt accepted together with every finer dt of the grid (None if none)."""
    best = None
    for i in np.argsort(dts):
        if not acc_row[i]:
            break
        best = float(dts[i])
    return best


def _summary(table: xr.Dataset, ref2_acc: dict, *, wall: float) -> dict:
    dts = table.dt.values
    largest = {str(m): _largest_acceptable(table.acceptable.sel({"method": m}).values, dts)
               for m in table.method.values}
    conv = bool(ref2_acc["acceptable"])
    ref_m = table.ref_zmax_mean.sel(reference="ref").values
    ref2_m = table.ref_zmax_mean.sel(reference="ref2").values
    return {
        "scenario": table.attrs["scenario"], "paths": table.attrs["paths"],
        "seed": table.attrs["seed"], "horizon": table.attrs["horizon"],
        "noise_scale": table.attrs["noise_scale"], "ref_dt": table.attrs["ref_dt"],
        "record_every": table.attrs["record_every"], "rtol": table.attrs["rtol"],
        "reference_converged": conv,
        "reference_check": {
            "zmax_ref": [_num(v) for v in ref_m], "zmax_ref2": [_num(v) for v in ref2_m],
            "zmax_band_lo": [_num(v) for v in table.zmax_band_lo.values],
            "zmax_band_hi": [_num(v) for v in table.zmax_band_hi.values],
            "n_exit": [int(v) for v in table.ref_n_exit.values],
            "n_div": [int(v) for v in table.ref_n_div.values],
            "strong_error_ref2": _num(table.ref_strong_error.sel(reference="ref2").item()),
            "zmax_ok": bool(np.all(ref2_acc["zmax_ok"])), "exit_ok": ref2_acc["exit_ok"],
            "div_ok": ref2_acc["div_ok"]},
        "largest_acceptable_dt": largest,
        "validated_dt": {m: (v if conv else None) for m, v in largest.items()},
        "total_wall_time_s": float(wall),
    }


def _num(v):
    v = float(v)
    return v if math.isfinite(v) else (None if math.isnan(v) else ("inf" if v > 0 else "-inf"))


# ---------------------------------------------------------------------------
# Output: markdown, figure, files
# ---------------------------------------------------------------------------


def _fmt(v, digits: int = 3) -> str:
    v = float(v)
    if math.isnan(v):
        return "n/a"
    if math.isinf(v):
        return "inf"
    return f"{v:.{digits}g}"


def _fmt_ci(m, lo, hi) -> str:
    if math.isnan(float(lo)) or math.isinf(float(m)):
        return _fmt(m)
    return f"{_fmt(m)} [{_fmt(lo)}, {_fmt(hi)}]"


def _summary_of(table: xr.Dataset) -> dict:
    return json.loads(table.attrs["summary"])


def convergence_rows(table: xr.Dataset, *, compact: bool = False
                     ) -> tuple[list[str], list[list[str]]]:
    """The study as a header and text rows (reference runs first).

    Parameters
    ----------
    table : xarray.Dataset
        ``convergence_study(...).table`` (or one read back from netCDF).
    compact : bool
        Means only, without the intervals and with short headers (for a
        terminal).

    Notes
    -----
    The column "max dev. from ref" is ``max_i |zmax_i - zmax_i^ref| /
    zmax_i^ref``: the smallest `rtol` at which the zmax test would pass on its
    own, for readers who want another tolerance than the study's.

    Returns
    -------
    header : list of str
    rows : list of list of str
    """
    agents = [int(a) for a in table.agent.values]
    if compact:
        header = (["method", "dt", "sub"] + [f"z{a} max" for a in agents]
                  + ["dev", "exit", "div", "max|u|", "strong err", "wall s", "accepted"])
    else:
        header = (["method", "dt [s]", "substeps"]
                  + [f"E max|z_{a}1| (t>=T_s)" for a in agents]
                  + ["max dev. from ref", "exits", "P(exit) [95 %]", "diverged", "E max|u| (max agent)",
                     "E max|y-y_ref|", "wall [s]", "accepted"])
    rows = []
    n = int(table.attrs["paths"])

    zref = table.ref_zmax_mean.isel(reference=0).values

    def rel_dev(zm) -> str:
        """max_i |zmax_i - zmax_i^ref| / zmax_i^ref: the rtol at which zmax would pass."""
        with np.errstate(all="ignore"):
            d = np.abs(np.asarray(zm) - zref) / np.abs(zref)
        both = np.isnan(zm) & np.isnan(zref)
        if np.all(both):
            return "n/a"
        if np.any(np.isnan(d) & ~both):
            return "n/a"
        v = 100 * np.nanmax(d)
        return f"{v:.2g} %" if v < 100 else f"{v:.0f} %"

    def row(name, dt, subs, zm, zl, zh, n_exit, pe, pel, peh, n_div, um, se, sel, seh,
            wall, acc):
        umax = _fmt(np.nanmax(um) if np.any(np.isfinite(um)) else np.nan)
        if compact:
            return ([name, f"{dt:.3g}", str(subs)] + [_fmt(v) for v in zm]
                    + [rel_dev(zm), f"{n_exit}/{n}", f"{n_div}/{n}", umax, _fmt(se),
                       f"{wall:.1f}", acc])
        return ([name, f"{dt:.3g}", str(subs)]
                + [_fmt_ci(zm[i], zl[i], zh[i]) for i in range(len(agents))]
                + [rel_dev(zm), f"{n_exit}/{n}",
                   f"{_fmt(pe, 2)} [{_fmt(pel, 2)}, {_fmt(peh, 2)}]",
                   f"{n_div}/{n}", umax, _fmt_ci(se, sel, seh), f"{wall:.1f}", acc])

    for r, label in enumerate(("reference (EM)", "reference check (EM)")):
        g = table.isel(reference=r)
        acc = "-" if r == 0 else (
            "converged" if _summary_of(table)["reference_converged"] else "NOT converged")
        rows.append(row(label, float(g.reference_dt), 1 if r == 0 else 2,
                        g.ref_zmax_mean.values, g.ref_zmax_lo.values, g.ref_zmax_hi.values,
                        int(g.ref_n_exit), float(g.ref_p_exit), float(g.ref_p_exit_lo),
                        float(g.ref_p_exit_hi), int(g.ref_n_div), g.ref_umax_mean.values,
                        float(g.ref_strong_error), float(g.ref_strong_error_lo),
                        float(g.ref_strong_error_hi), float(g.ref_wall_time_s), acc))
    for meth in table.method.values:
        for b in np.argsort(-table.dt.values):
            g = table.sel({"method": meth}).isel(dt=b)
            if int(g.acceptable):
                acc = "yes"
            else:
                why = []
                if not np.all(g.zmax_ok.values):
                    bad = [str(agents[i]) for i in np.flatnonzero(g.zmax_ok.values == 0)]
                    why.append("zmax " + ",".join(bad))
                if not int(g.exit_ok):
                    why.append("exit")
                if not int(g.div_ok):
                    why.append("diverged")
                acc = "no (" + "; ".join(why) + ")"
            rows.append(row(str(meth), float(g.dt), int(g.brownian_substeps),
                            g.zmax_mean.values, g.zmax_lo.values, g.zmax_hi.values,
                            int(g.n_exit), float(g.p_exit), float(g.p_exit_lo),
                            float(g.p_exit_hi), int(g.n_div), g.umax_mean.values,
                            float(g.strong_error), float(g.strong_error_lo),
                            float(g.strong_error_hi), float(g.wall_time_s), acc))
    return header, rows


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|")


def convergence_markdown(table: xr.Dataset) -> str:
    """The study's table and verdict in markdown.

    Parameters
    ----------
    table : xarray.Dataset
        ``convergence_study(...).table``.

    Returns
    -------
    str
    """
    s = _summary_of(table)
    header, rows = convergence_rows(table)
    a = table.attrs
    lines = [f"### Convergence study: `{a['scenario']}`, noise_scale = {a['noise_scale']:g}",
             "",
             f"{a['paths']} paths (seed {a['seed']}), horizon {a['horizon']:g} s "
             f"(T_s = {a['settling_time']:g} s), reference: explicit EM at "
             f"dt = {a['ref_dt']:g} s; every run on the same Brownian paths; y sampled "
             f"every {a['record_every']:g} s; band floor rtol = {a['rtol']:g}.", "",
             "| " + " | ".join(_md_cell(c) for c in header) + " |",
             "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(_md_cell(c) for c in r) + " |" for r in rows]
    lo = ", ".join(_fmt(v) for v in table.zmax_band_lo.values)
    hi = ", ".join(_fmt(v) for v in table.zmax_band_hi.values)
    lines += ["", f"Reference band of E max|z_i1| (agents 1..{table.sizes['agent']}): "
                  f"low [{lo}], high [{hi}].",
              f"Reference converged (EM at {2 * a['ref_dt']:g} s inside the reference's "
              f"intervals): **{'yes' if s['reference_converged'] else 'no'}**."]
    for meth, v in s["largest_acceptable_dt"].items():
        verdict = "none of the grid" if v is None else f"{v:g} s"
        tag = "" if s["reference_converged"] else " (reference not converged: not validated)"
        lines.append(f"Largest acceptable dt for {meth}: **{verdict}**{tag}.")
    lines.append(f"Total wall time: {s['total_wall_time_s']:.0f} s.")
    lines.append("")
    return "\n".join(lines)


def convergence_figure(table: xr.Dataset):
    """Statistics vs dt per method (log-log) with the reference band shaded.

    Panels: ``E max_{t>=T_s} |z_i1|`` per agent, ``E max|u|`` (max over the
    agents), the strong error ``E max|y - y_ref|`` and the funnel-exit /
    divergence probabilities.  Filled markers: accepted cells; open markers:
    rejected; a cross on the top edge: a cell in which some path diverged.

    Parameters
    ----------
    table : xarray.Dataset
        ``convergence_study(...).table``.

    Returns
    -------
    matplotlib.figure.Figure
    """
    import matplotlib
    from matplotlib.figure import Figure

    from fuzzybct.plotting import DOUBLE_COLUMN_WIDTH, FONT_SIZE

    rc = {"font.size": FONT_SIZE, "axes.titlesize": FONT_SIZE, "axes.labelsize": FONT_SIZE,
          "legend.fontsize": FONT_SIZE - 1, "xtick.labelsize": FONT_SIZE - 1,
          "ytick.labelsize": FONT_SIZE - 1, "axes.grid": True, "grid.linewidth": 0.3,
          "grid.alpha": 0.5, "pdf.fonttype": 42, "lines.linewidth": 1.0}
    with matplotlib.rc_context(rc):
        return _draw_figure(table, Figure, DOUBLE_COLUMN_WIDTH)


def _draw_figure(table, Figure, width):
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    from matplotlib.ticker import NullFormatter

    agents = [int(a) for a in table.agent.values]
    n_pan = len(agents) + 3
    ncols = min(4, n_pan)
    nrows = math.ceil(n_pan / ncols)
    fig = Figure(figsize=(width, 1.9 * nrows + 1.0), layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
    for ax in axes[n_pan:]:
        ax.set_visible(False)
    dts = table.dt.values
    order = np.argsort(dts)
    x = dts[order]
    ref_dt = float(table.attrs["ref_dt"])
    colours = ("tab:blue", "tab:red", "tab:green", "tab:purple")
    markers = ("o", "s", "^", "D")
    handles = {}
    shown = {k: [] for k in range(n_pan)}     # positive values drawn per panel (y limits)

    def keep(k, *vals):
        for v in vals:
            v = np.asarray(v, dtype=float).ravel()
            shown[k].extend(v[np.isfinite(v) & (v > 0)].tolist())

    def draw(k, y, lo, hi, acc, div, j, meth):
        ax = axes[k]
        c, mk = colours[j % 4], markers[j % 4]
        yy = np.where(np.isfinite(y) & (y > 0), y, np.nan)
        line, = ax.plot(x, yy, color=c, lw=0.8, gid=f"line:{meth}")
        lo_ = np.where(np.isfinite(lo), lo, yy)
        hi_ = np.where(np.isfinite(hi), hi, yy)
        err = np.vstack([np.clip(yy - lo_, 0, None), np.clip(hi_ - yy, 0, None)])
        ax.errorbar(x, yy, yerr=np.where(np.isfinite(err), err, 0), fmt="none", ecolor=c,
                    elinewidth=0.6, capsize=2)
        for xi, yi, ok in zip(x, yy, acc):
            ax.plot([xi], [yi], marker=mk, color=c, ms=4, ls="none",
                    mfc=c if ok else "white", gid=f"{'ok' if ok else 'rejected'}:{meth}")
        if np.any(div):
            ax.plot(x[div], np.ones(int(div.sum())), marker="x", color=c, ls="none",
                    transform=ax.get_xaxis_transform(), clip_on=False,
                    gid=f"diverged:{meth}")
        keep(k, yy, hi_)
        handles[meth] = line

    def reference(k, lo, hi, centre, centre2=None):
        ax = axes[k]
        if np.isfinite(lo) and np.isfinite(hi) and hi > 0:
            low = lo if lo > 0 else 0.0               # drawn down to the axis when <= 0
            ax.axhspan(low if low > 0 else hi * 1e-30, hi, color="0.8", alpha=0.6, lw=0,
                       gid="reference-band")
            keep(k, lo, hi)
        if np.isfinite(centre) and centre > 0:
            ax.plot([ref_dt], [centre], marker="*", color="k", ms=7, ls="none",
                    gid="reference")
            keep(k, centre)
        if centre2 is not None and np.isfinite(centre2) and centre2 > 0:
            ax.plot([2 * ref_dt], [centre2], marker="P", color="k", mfc="white", ms=5,
                    ls="none", gid="reference-check")
            keep(k, centre2)

    for j, meth in enumerate(table.method.values):
        g = table.sel({"method": meth}).isel(dt=order)
        acc = g.acceptable.values.astype(bool)
        div = g.n_div.values > 0
        for i in range(len(agents)):
            draw(i, g.zmax_mean.values[:, i], g.zmax_lo.values[:, i], g.zmax_hi.values[:, i],
                 acc, div, j, str(meth))
        um = g.umax_mean.values
        with _quiet():
            imax = np.argmax(np.where(np.isfinite(um), um, -np.inf), axis=1)
        rows = np.arange(len(x))
        draw(len(agents), um[rows, imax], g.umax_lo.values[rows, imax],
             g.umax_hi.values[rows, imax], acc, div, j, str(meth))
        draw(len(agents) + 1, g.strong_error.values, g.strong_error_lo.values,
             g.strong_error_hi.values, acc, div, j, str(meth))
        ax = axes[len(agents) + 2]
        c = colours[j % 4]
        ax.plot(x, g.p_exit.values, color=c, marker=markers[j % 4], ms=4, lw=0.8,
                gid=f"p_exit:{meth}")
        ax.plot(x, g.p_div.values, color=c, marker="x", ms=4, lw=0.8, ls="--",
                gid=f"p_div:{meth}")
    r, r2 = table.sel(reference="ref"), table.sel(reference="ref2")
    for i, a in enumerate(agents):
        reference(i, float(table.zmax_band_lo[i]), float(table.zmax_band_hi[i]),
                  float(r.ref_zmax_mean[i]), float(r2.ref_zmax_mean[i]))
        axes[i].set_title(f"E max$_{{t \\geq T_s}}$ |z$_{{{a},1}}$|")
    um = r.ref_umax_mean.values
    jm = int(np.argmax(np.where(np.isfinite(um), um, -np.inf)))
    reference(len(agents), float(r.ref_umax_lo[jm]), float(r.ref_umax_hi[jm]), float(um[jm]),
              float(r2.ref_umax_mean[jm]))
    axes[len(agents)].set_title(f"E max |u| (agent {agents[jm]})")
    reference(len(agents) + 1, np.nan, np.nan, np.nan, float(r2.ref_strong_error))
    axes[len(agents) + 1].set_title("strong error E max |y - y$_{ref}$|")
    ax = axes[len(agents) + 2]
    ax.axhspan(float(r.ref_p_exit_lo), float(r.ref_p_exit_hi), color="0.8", alpha=0.6,
               lw=0, gid="reference-band")
    ax.plot([ref_dt], [float(r.ref_p_exit)], marker="*", color="k", ms=7, ls="none")
    ax.set_ylim(-0.05, 1.05)
    ax.set_title("P(exit) solid, P(diverge) dashed")
    for k, ax in enumerate(axes[:n_pan]):
        ax.set_xscale("log")
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("dt [s]")
        if k < n_pan - 1 and shown[k]:
            ax.set_yscale("log")
            lo, hi = min(shown[k]), max(shown[k])
            ax.set_ylim(lo / 2, hi * 2)
    a = table.attrs
    conv = "converged" if _summary_of(table)["reference_converged"] else "NOT converged"
    fig.suptitle(f"Convergence study: {a['scenario']}, noise_scale {a['noise_scale']:g}, "
                 f"{a['paths']} paths, horizon {a['horizon']:g} s, T_s = "
                 f"{a['settling_time']:g} s\nreference: explicit EM at {a['ref_dt']:g} s "
                 f"(star; its 95 % band shaded; check at {2 * a['ref_dt']:g} s: {conv})")
    hs = list(handles.values()) + [
        Line2D([], [], marker="*", color="k", ls="none"),
        Line2D([], [], marker="P", color="k", mfc="white", ls="none"), Patch(color="0.8"),
        Line2D([], [], marker="o", color="k", mfc="white", ls="none"),
        Line2D([], [], marker="x", color="k", ls="none")]
    labels = list(handles.keys()) + ["reference", "reference at 2 dt_ref", "reference band",
                                     "rejected", "some path diverged"]
    fig.legend(hs, labels, loc="outside lower center", ncols=4, frameon=False)
    return fig


def write_convergence(result, out, *, overwrite: bool = False,
                      stem: str = "convergence") -> list[Path]:
    """Write ``<stem>.nc``, ``<stem>.md``, ``<stem>.png`` and ``<stem>.pdf`` into `out`.

    Parameters
    ----------
    result : ConvergenceResult or xarray.Dataset
    out : str or Path
        Folder (created if missing).
    overwrite : bool
        Replace existing files.
    stem : str
        File name without suffix.

    Returns
    -------
    list of Path

    Raises
    ------
    ScenarioError
        If a file exists (without `overwrite`) or cannot be written.
    """
    from fuzzybct.io import _atomic_write, output_folder, save_dataset
    from fuzzybct.plotting import save_figure

    table = result.table if isinstance(result, ConvergenceResult) else result
    out = Path(out)
    nc, md = output_folder(out, [f"{stem}.nc", f"{stem}.md", f"{stem}.png", f"{stem}.pdf"],
                           overwrite=overwrite)[:2]
    save_dataset(_for_netcdf(table), nc, overwrite=overwrite)
    text = convergence_markdown(table)
    _atomic_write(md, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))
    files = [nc, md]
    files += save_figure(convergence_figure(table), out, stem)
    return files


def _for_netcdf(table: xr.Dataset) -> xr.Dataset:
    ds = table.copy()
    for name in ("method", "reference"):
        ds = ds.assign_coords({name: ds[name].values.astype(str)})
    return ds
