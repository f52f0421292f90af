"""Which topologies could Figs. 1 and 9 have shown? (ruling R13)

The paper's topology figures are missing.  The text fixes (Section VI):

- four followers and one leader; the bipartition V1 = {1, 3, 4}, V2 = {2},
  i.e. the gauge S = [+1, -1, +1, +1] of Lemma 2;
- ``hbar(L + B) = 1`` (numerical example) or ``2`` (vehicles), exactly;
- Assumption 1 (a spanning tree rooted at the leader, structural balance);
- ``|z_i1(0)| < sigma(0)`` with the printed initial outputs (eq. 12).

:func:`enumerate_candidates` lists every signed digraph with unit follower
weights ``a_im in {-1, 0, +1}`` and leader weights ``b_i in {-|b|, 0, +|b|}``
(``|b| = 1`` numerical, ``2`` vehicles) that satisfies all of it.
:func:`topology_study` simulates each with the printed gains and no noise
(explicit Euler-Maruyama) and classifies it:

``holds``
    ran the whole horizon inside the funnel;
``left the funnel``
    ``|z_i1| >= sigma`` at some step (a property of the loop: DESIGN.md
    section 3 found dt = 1e-6 and 1e-7 to agree on such exits);
``too stiff``
    diverged within the first ``stiff_time`` seconds (0.05 s) at ``dt`` *and*
    again at ``dt / 10``: undecidable at these steps;
``diverged``
    diverged at ``dt`` and at ``dt / 10`` (later than ``stiff_time``), or at
    ``dt`` while a shortened retry survived: undecided.

With ``method="trapezoidal"`` (or ``"backward-euler"``) each candidate is one noise-free
run of that implicit method with adaptive steps (``rtol``; issue 10), no retry, and the
outcomes are ``holds``, ``left the funnel`` (the crossing located by the adaptive loop),
``step underflow`` (the step fell below dt_min: the loop stiffened past what the solver
follows) and ``diverged``.  Every implicit run also names its *coupling mode*: the
fastest growing mode of the network that the followers' own blocks do not have, seen at
2 or more of 8 samples before the run stopped (:func:`fuzzybct.diagnosis.coupling_modes`),
the mechanism by which the coupled built-in scenarios fail.

The graphs one study leaves undecided are run again by another, e.g. the graphs
explicit EM left ``too stiff`` or ``diverged`` by the trapezoidal rule at several
tolerances (``--only "too stiff@topologies_numerical.csv"``).
:func:`rerun_decisions` reads what such reruns decided: each graph by its run at the
tightest tolerance, confirmed when its two tightest tolerances stop alike
(:func:`fuzzybct.analysis.stop_agreement`'s rule); :func:`reruns_markdown` is the table
that ``fuzzybct reproduce`` adds under each explicit study.

A run that diverges at ``dt`` is retried at ``dt / 10``, by default over the
whole horizon: at dt = 1e-5 nearly every coupled numerical graph diverges
between 0.4 and 0.8 s (explicit EM's stability limit shrinks as sigma(t) does),
so a retry of the first milliseconds only would leave them all undecided.  The
retry's outcome (held, left the funnel, diverged) is the candidate's outcome.

Signs.  Under Assumption 1 the undirected graph with the leader is connected,
so the gauge S is unique and an edge can only have the sign ``S_i S_m`` (and
``b_i`` the sign ``S_i``): any other sign breaks either structural balance or
the partition.  So :func:`enumerate_candidates` by default ranges over edge
*presence* (2^16 graphs for N = 4), each present edge carrying its forced
sign; ``signs="all"`` ranges over every sign (3^(N^2), for small N) and must
give the same list (tested).
"""

from __future__ import annotations

import csv
import math
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from fuzzybct.errors import ScenarioError

__all__ = ["Candidate", "TopologyResult", "enumerate_candidates", "candidates_for",
           "candidate_scenario", "simulate_candidate", "topology_study", "topology_markdown",
           "write_topologies", "topology_stem", "implicit_run_text", "read_topology_csv",
           "rerun_decisions", "reruns_markdown", "EXAMPLES", "PAPER_GAUGE"]

PAPER_GAUGE = (1, -1, 1, 1)
"""Lemma 2's S for V1 = {1, 3, 4}, V2 = {2} (Section VI)."""

EXAMPLES = {
    "numerical": {"base": "numerical", "leader_weight": 1.0, "hbar": 1.0, "horizon": 1.5},
    "vehicles": {"base": "vehicles", "leader_weight": 2.0, "hbar": 2.0, "horizon": 2.0},
}
"""The two examples: base scenario (agents, gains, x0), |b_i|, the text's hbar and
the default horizon of the study."""


@dataclass(frozen=True)
class Candidate:
    """A signed digraph consistent with the paper's text.

    Attributes
    ----------
    index : int
        Position in the enumeration (1-based).
    adjacency : tuple of tuple of int
        ``a_im`` (follower i receives from m), 0-based rows/columns.
    leader : tuple of float
        ``b_i``.
    hbar : float
        Minimum singular value of L + B.
    q : tuple of float
        ``q_i = sum_m |a_im| + |b_i|``.
    """

    index: int
    adjacency: tuple
    leader: tuple
    hbar: float
    q: tuple

    @property
    def edges(self) -> str:
        """The follower edges as text, 1-based: ``"a_34 = +1, a_43 = +1"`` or ``"none"``."""
        out = [f"a_{i + 1}{m + 1} = {v:+d}" for i, row in enumerate(self.adjacency)
               for m, v in enumerate(row) if v]
        return ", ".join(out) if out else "none"

    @property
    def label(self) -> str:
        """A reconstruction label, as the built-in scenarios carry."""
        b = ", ".join(f"{v:g}" for v in self.leader)
        return f"topology study candidate {self.index}: b = [{b}], follower edges: {self.edges}"


def enumerate_candidates(x0: Sequence[float], *, gauge: Sequence[int] = PAPER_GAUGE,
                         leader_weight: float = 1.0, target_hbar: float = 1.0,
                         sigma0: float = 1.05, y_r0: float = 0.0, tol: float = 1e-9,
                         signs: str = "forced", chunk: int = 65536) -> list[Candidate]:
    """Every signed digraph with unit weights that satisfies the paper's text.

    Parameters
    ----------
    x0 : sequence of float
        Initial outputs ``y_i(0)`` (one per follower; N = len(x0)).
    gauge : sequence of int
        The required S of Lemma 2 (+1 for V1, -1 for V2).
    leader_weight : float
        ``|b_i|`` of a leader link.
    target_hbar : float
        The text's ``hbar(L + B)``; kept when within `tol`.
    sigma0 : float
        ``sigma(0)`` of the FTPF: kept when ``|z_i1(0)| < sigma0`` for all i.
    y_r0 : float
        ``y_r(0)``.
    tol : float
        Tolerance on hbar.
    signs : {"forced", "all"}
        ``"forced"``: edges carry the sign the gauge forces (see the module
        notes); ``"all"``: every sign in {-1, 0, +1} (3^(N^2) graphs).
    chunk : int
        Graphs per vectorised batch.

    Returns
    -------
    list of Candidate
        In enumeration order (leader links as the low bits).

    Raises
    ------
    ScenarioError
        For a bad `signs` or a gauge of the wrong length.
    """
    from fuzzybct.graph import SignedDigraph

    x0 = np.asarray(x0, float)
    S = np.asarray(gauge, float)
    n = x0.size
    if S.size != n:
        raise ScenarioError("needs one sign per follower", field="gauge", value=tuple(gauge))
    if signs not in ("forced", "all"):
        raise ScenarioError("must be 'forced' or 'all'", field="signs", value=signs)
    pairs = [(i, m) for i in range(n) for m in range(n) if i != m]
    slots = n + len(pairs)                 # leader links first, then follower edges
    base = 2 if signs == "forced" else 3
    total = base ** slots
    out: list[Candidate] = []
    for start in range(0, total, chunk):
        codes = np.arange(start, min(total, start + chunk), dtype=np.int64)
        digits = np.empty((codes.size, slots), np.int64)
        c = codes.copy()
        for k in range(slots):
            digits[:, k] = c % base
            c //= base
        if signs == "forced":
            val = digits.astype(float)                      # 0 / 1: presence
            b = val[:, :n] * S[None, :] * leader_weight
            sgn = np.array([S[i] * S[m] for i, m in pairs])
            a_vals = val[:, n:] * sgn[None, :]
        else:
            val = digits.astype(float) - 1.0                # -1 / 0 / +1
            b = val[:, :n] * leader_weight
            a_vals = val[:, n:]
        G = codes.size
        A = np.zeros((G, n, n))
        for k, (i, m) in enumerate(pairs):
            A[:, i, m] = a_vals[:, k]
        q = np.abs(A).sum(axis=2) + np.abs(b)
        # structural balance with the given gauge: S_i S_m a_im >= 0 and S_i b_i >= 0
        bal = ((S[None, :, None] * S[None, None, :] * A >= 0).all(axis=(1, 2))
               & (S[None, :] * b >= 0).all(axis=1))
        # spanning tree rooted at the leader
        reach = b != 0
        for _ in range(n):
            reach = reach | ((A != 0) & reach[:, None, :]).any(axis=2)
        tree = reach.all(axis=1)
        z0 = q * x0[None, :] - np.einsum("gim,m->gi", A, x0) - b * y_r0
        inside = (np.abs(z0) < sigma0).all(axis=1)
        keep = bal & tree & inside
        if not keep.any():
            continue
        M = q[:, :, None] * np.eye(n)[None] - A          # L + |B| = diag(q) - A
        hb = np.full(G, np.nan)
        hb[keep] = np.linalg.svd(M[keep], compute_uv=False)[:, -1]
        keep &= np.abs(hb - target_hbar) <= tol
        for g in np.flatnonzero(keep):
            Ag = A[g].astype(int)
            # independent check with the package's graph code (Assumption 1, Lemma 2)
            graph = SignedDigraph(Ag, b[g]).validate()
            if tuple(int(s) for s in graph.gauge) != tuple(int(s) for s in S):
                continue
            out.append(Candidate(index=len(out) + 1,
                                 adjacency=tuple(tuple(int(v) for v in r) for r in Ag),
                                 leader=tuple(float(v) for v in b[g]),
                                 hbar=float(graph.hbar), q=tuple(float(v) for v in q[g])))
    return out


def candidates_for(example: str) -> list[Candidate]:
    """:func:`enumerate_candidates` with the settings of one of the paper's examples.

    Parameters
    ----------
    example : {"numerical", "vehicles"}

    Returns
    -------
    list of Candidate

    Raises
    ------
    ScenarioError
        For an unknown example.
    """
    from fuzzybct.config import load_scenario

    if example not in EXAMPLES:
        raise ScenarioError(f"must be one of {', '.join(EXAMPLES)}", field="EXAMPLE",
                            value=example)
    cfg = EXAMPLES[example]
    sc = load_scenario(cfg["base"])
    x0 = [a.x0[0] for a in sc.agents]
    y_r0 = float(sc.leader(0.0)[0])
    return enumerate_candidates(x0, leader_weight=cfg["leader_weight"],
                                target_hbar=cfg["hbar"], sigma0=float(sc.performance(0.0)),
                                y_r0=y_r0)


def candidate_scenario(base, cand: Candidate):
    """The base scenario (agents, gains, x0, faults) on a candidate's graph.

    Parameters
    ----------
    base : str or Scenario
        The example's scenario.
    cand : Candidate

    Returns
    -------
    Scenario
        Its graph label names the candidate.
    """
    import copy

    from fuzzybct.config import Scenario, load_scenario, parse_scenario

    sc = base if isinstance(base, Scenario) else load_scenario(base)
    raw = copy.deepcopy(sc.raw)
    raw["name"] = f"{sc.name}-candidate-{cand.index}"
    raw["graph"] = {"label": cand.label, "leader": [float(v) for v in cand.leader],
                    "adjacency": [[int(v) for v in r] for r in cand.adjacency]}
    return parse_scenario(raw, source=f"topology study ({sc.name})")


@dataclass
class TopologyResult:
    """One candidate's simulation outcome.

    Attributes
    ----------
    candidate : Candidate
    status : str
        ``holds``, ``left the funnel``, ``too stiff``, ``diverged``.
    stop_time : float
        When the deciding run stopped (NaN: never).
    zmax : float
        ``max_{t >= T_s} max_i |z_i1|`` of the run at dt (NaN if it stopped
        before T_s).
    umax : float
        ``max_t max_i |u_ih|`` of the run at dt (up to its stop).
    dt : float
    retry : str
        What the retry at dt / 10 saw, or empty.
    builtin : str
        Name of the built-in scenario with this graph, or empty.
    wall : float
        Seconds spent.
    """

    candidate: Candidate
    status: str
    stop_time: float
    zmax: float
    umax: float
    dt: float
    retry: str = ""
    builtin: str = ""
    wall: float = 0.0
    extra: dict = field(default_factory=dict)


def _summary(ds) -> tuple[float, float, float, float]:
    ex = float(ds.funnel_exit_time.values[0])
    dv = float(ds.diverged_time.values[0])
    zm = np.asarray(ds.max_abs_z_after_settling.values[0], float)
    zmax = float(np.nanmax(zm)) if np.isfinite(zm).any() else float("nan")
    umax = float(np.nanmax(ds.max_abs_u.values[0]))
    return ex, dv, zmax, umax


IMPLICIT_DT = 2.0 ** -17
"""Record grid of the implicit runs [s] (steps are adaptive; horizons are multiples)."""
IMPLICIT_RECORD = 2.0 ** -7
"""Record interval of the implicit runs [s]: the samples of the coupling modes."""
IMPLICIT_DT_MIN = 1e-10
"""Smallest step of the implicit runs [s] (the scenarios' default).  Most coupled vehicle
graphs start with a mode near 3e9 rad/s and a growing one of 7e3 1/s (|u(0)| ~ 1e7),
which the error test follows only with steps of ~1e-12 s: at 1e-10 those runs stop with
step underflow at t = 0, so the vehicle study is run with ``dt_min = 1e-14``.  A smaller
floor costs much more where a run ends in a stiffening it cannot follow (the numerical
graphs: several minutes each at 1e-14), so it is not the default."""


def simulate_candidate(base, cand: Candidate, *, dt: float = 1e-5, horizon: float = 1.5,
                       retry_horizon: float | None = None, stiff_time: float = 0.05,
                       record_every: float = 0.05, threads: int | None = 1,
                       method: str = "euler-maruyama", rtol: float = 1e-3,
                       dt_min: float = IMPLICIT_DT_MIN) -> TopologyResult:
    """Simulate one candidate (noise off, printed gains) and classify it.

    A run that diverges at `dt` is retried at ``dt / 10`` (same scenario, no
    noise) over `retry_horizon`; the retry decides the outcome.

    Parameters
    ----------
    base : str or Scenario
        The example's scenario.
    cand : Candidate
    dt : float
        Step of the main run (explicit Euler-Maruyama).
    horizon : float
        Simulated time of the main run.
    retry_horizon : float, optional
        Horizon of the retry at ``dt / 10`` (default: `horizon`).
    stiff_time : float
        A candidate whose runs diverge before this time at `dt` and at
        ``dt / 10`` is "too stiff" (undecidable at these steps).
    record_every : float
        Sampling interval (coarse: only the running statistics are used).
    threads : int, optional
        Kernel threads (one path: 1 is enough).
    method : str
        ``"euler-maruyama"`` (with the retry above) or an implicit method of
        :data:`fuzzybct.integrators.IMPLICIT_METHODS`: one adaptive run at `rtol`,
        recorded every 2^-7 s (`dt`, `retry_horizon`, `stiff_time`, `record_every`
        unused).
    rtol : float
        Relative tolerance of the implicit method's adaptive steps.
    dt_min : float
        Its smallest step [s] (:data:`IMPLICIT_DT_MIN`).

    Returns
    -------
    TopologyResult
        ``status``: ``holds`` (at dt, or at dt / 10 when dt diverged: see
        ``retry``), ``left the funnel``, ``too stiff`` or ``diverged`` (at
        both steps, later than `stiff_time`, or at dt while the shorter retry
        survived: undecided); implicit methods: ``holds``, ``left the funnel``,
        ``step underflow``, ``diverged``, with ``extra["coupling"]`` (a one-line
        description of the coupling mode, or empty) and ``extra["steps"]``.
    """
    from fuzzybct.integrators import IMPLICIT_METHODS
    from fuzzybct.simulation import simulate

    t0 = time.perf_counter()
    sc = candidate_scenario(base, cand)
    if method in IMPLICIT_METHODS:
        return _simulate_implicit(sc, cand, horizon, method, rtol, dt_min, threads, t0)
    if method != "euler-maruyama":
        raise ScenarioError(f"must be euler-maruyama or one of {', '.join(IMPLICIT_METHODS)}",
                            field="method", value=method)
    sc = sc.replace(method="euler-maruyama")
    rec = max(dt, min(record_every, horizon))  # a record_every past the horizon is refused
    ds = simulate(sc, paths=1, seed=0, dt=dt, horizon=horizon, noise_scale=0.0,
                  record_every=rec, threads=threads, progress=False)
    ex, dv, zmax, umax = _summary(ds)
    retry = ""
    used = dt
    if math.isfinite(ex):
        status, stop = "left the funnel", ex
    elif math.isfinite(dv):
        dt2 = dt / 10
        rh = float(horizon if retry_horizon is None else min(retry_horizon, horizon))
        ds2 = simulate(sc, paths=1, seed=0, dt=dt2, horizon=rh, noise_scale=0.0,
                       record_every=max(dt2, min(rec, rh / 10)), threads=threads,
                       progress=False)
        ex2, dv2, zmax2, umax2 = _summary(ds2)
        if math.isfinite(dv2):
            stop, used = dv2, dt2
            zmax, umax = zmax2, umax2
            status = "too stiff" if (dv < stiff_time and dv2 < stiff_time) else "diverged"
            outcome = f"diverged at t = {dv2:.3g} s (max abs(u) {umax2:.3g})"
        elif math.isfinite(ex2):
            status, stop, used = "left the funnel", ex2, dt2
            zmax, umax = zmax2, umax2
            outcome = f"left the funnel at t = {ex2:.3g} s"
        elif rh < horizon:
            status, stop = "diverged", dv
            outcome = f"survived its {rh:g} s (max abs(u) {umax2:.3g}): undecided"
        else:
            status, stop, used = "holds", float("nan"), dt2
            zmax, umax = zmax2, umax2
            outcome = "held the funnel (the divergence at dt was numerical)"
        retry = f"dt = {dt:g} diverged at t = {dv:.3g} s; dt = {dt2:g}: {outcome}"
    else:
        status, stop = "holds", float("nan")
    return TopologyResult(candidate=cand, status=status, stop_time=stop, zmax=zmax, umax=umax,
                          dt=used, retry=retry, wall=time.perf_counter() - t0)


def _simulate_implicit(sc, cand, horizon, method, rtol, dt_min, threads,
                       t0) -> TopologyResult:
    """One noise-free adaptive run of an implicit method, and its coupling mode."""
    from fuzzybct.simulation import simulate

    n = round(horizon / IMPLICIT_DT)
    if abs(n * IMPLICIT_DT - horizon) > 1e-12 * horizon:
        raise ScenarioError(f"must be a multiple of {IMPLICIT_DT:g} s for the implicit runs",
                            field="--horizon", value=horizon)
    ds = simulate(sc, paths=1, seed=0, dt=IMPLICIT_DT, horizon=horizon, noise_scale=0.0,
                  method=method, adaptive=True, rtol=rtol, dt_min=dt_min,
                  record_every=min(IMPLICIT_RECORD, horizon), threads=threads,
                  progress=False)
    ex, dv, zmax, umax = _summary(ds)
    uf = float(ds.step_underflow_time.values[0])
    if math.isfinite(ex):
        status, stop = "left the funnel", ex
    elif math.isfinite(dv):
        status, stop = "diverged", dv
    elif math.isfinite(uf):
        status, stop = "step underflow", uf
    else:
        status, stop = "holds", float("nan")
    coupling = _coupling_along(sc, ds)
    return TopologyResult(candidate=cand, status=status, stop_time=stop, zmax=zmax,
                          umax=umax, dt=float("nan"),
                          retry=implicit_run_text(method, rtol, dt_min, horizon),
                          wall=time.perf_counter() - t0,
                          extra={"coupling": coupling,
                                 "steps": int(ds.attrs["accepted_steps"])})


def implicit_run_text(method: str, rtol: float, dt_min: float,
                      horizon: float | None = None) -> str:
    """How an implicit run was made, as the ``retry`` column of its table says it.

    Parameters
    ----------
    method : str
        The implicit method (``"trapezoidal"``, ``"backward-euler"``).
    rtol : float
        Its relative tolerance.
    dt_min : float
        Its smallest step [s].
    horizon : float, optional
        The simulated time [s]; tables written before it was recorded lack the
        ``, over ... s``.

    Returns
    -------
    str
        e.g. ``"trapezoidal, adaptive, rtol 0.001, dt_min 1e-10, over 2 s"``, which
        :func:`read_topology_csv` reads back.
    """
    return (f"{method}, adaptive, rtol {rtol:g}, dt_min {dt_min:g}"
            + ("" if horizon is None else f", over {horizon:g} s"))


def _coupling_along(sc, ds) -> str:
    """The persistent coupling mode of a one-path run (empty when none)."""
    from fuzzybct.diagnosis import _persistent_coupling, coupling_modes_along

    picks = [cm for cm, _ in _persistent_coupling((), tuple(coupling_modes_along(sc, ds)))]
    if not picks:
        return ""
    cm = picks[0]
    return (f"{cm.eigenvalue.real:.3g}{cm.eigenvalue.imag:+.3g}j 1/s on agents "
            f"{', '.join(str(a) for a in cm.agents)} at {cm.time:.3g} s")


def _builtin_graphs(example: str) -> dict:
    from fuzzybct.config import builtin_scenarios, load_scenario

    out = {}
    for name in builtin_scenarios():
        if not name.startswith(example):
            continue
        sc = load_scenario(name)
        key = (tuple(tuple(int(v) for v in r) for r in np.asarray(sc.graph.adjacency)),
               tuple(float(v) for v in sc.graph.leader))
        out[key] = name
    return out


_WORKER: dict = {}


def _candidate_task(task: dict) -> dict:
    """Simulate one candidate (a task of the execution layer; the base scenario is
    loaded and the kernel compiled once per process)."""
    from fuzzybct._cluster import _in_worker, _where, warm_up
    from fuzzybct.config import load_scenario

    name = task["base"]
    if name not in _WORKER:
        _WORKER[name] = load_scenario(name)
    base = _WORKER[name]
    compile_s = warm_up(base) if _in_worker() else 0.0
    res = simulate_candidate(base, task["candidate"], **task["kw"])
    return {"result": res, "compile_s": compile_s, "worker": _where()}


def topology_study(example: str, *, dt: float = 1e-5, horizon: float | None = None,
                   retry_horizon: float | None = None, stiff_time: float = 0.05,
                   record_every: float = 0.05, workers: int = 1,
                   limit: int | None = None,
                   log: Callable[[str], None] | None = None, scheduler: str | None = None,
                   executor=None, method: str = "euler-maruyama",
                   rtol: float = 1e-3, dt_min: float = IMPLICIT_DT_MIN,
                   indices: Sequence[int] | None = None) -> tuple[list[TopologyResult], dict]:
    """Enumerate the text-consistent topologies of an example and simulate each.

    Parameters
    ----------
    example : {"numerical", "vehicles"}
    dt : float
        Step of the main runs (explicit EM); retries use ``dt / 10``.
    horizon : float, optional
        Default 1.5 s (numerical, T_s = 0.8) or 2 s (vehicles, T_s = 1.5).
    retry_horizon : float, optional
        Horizon of the retries at ``dt / 10`` of runs that diverged (default:
        the whole horizon).
    stiff_time : float
        Runs that diverge before this time at both steps are "too stiff".
    record_every : float
        Sampling interval (the statistics are running ones).
    workers : int
        Worker processes of a local Dask cluster (each simulates with one kernel
        thread); 1 runs in this process.
    limit : int, optional
        Simulate only the first `limit` candidates (tests).
    indices : sequence of int, optional
        Simulate only the candidates with these (1-based) numbers, e.g. those an
        earlier study left "too stiff".
    log : callable, optional
        Called with one progress line per candidate (and lines about the cluster).
    scheduler : str, optional
        Address of a Dask scheduler to run the candidates on (default
        ``$FUZZYBCT_SCHEDULER``).
    executor : fuzzybct._cluster.Executor, optional
        An open executor to use instead (`workers`, `scheduler` ignored).
    method : str
        ``"euler-maruyama"`` (with retries) or an implicit method (one adaptive run
        per candidate, see :func:`simulate_candidate`).
    rtol : float
        Tolerance of the implicit method.
    dt_min : float
        Smallest step of the implicit method [s].

    Returns
    -------
    results : list of TopologyResult
        In enumeration order.
    meta : dict
        ``example``, ``count`` (text-consistent graphs), ``simulated``,
        ``dt``, ``horizon``, ``retry_horizon``, ``wall`` (s), ``counts``
        (status -> number).

    Raises
    ------
    ScenarioError
        For an unknown example or bad options.
    """
    if example not in EXAMPLES:
        raise ScenarioError(f"must be one of {', '.join(EXAMPLES)}", field="EXAMPLE",
                            value=example)
    if not (dt > 0 and math.isfinite(dt)):
        raise ScenarioError("must be a positive number", field="--dt", value=dt)
    from fuzzybct._cluster import Executor

    own = Executor(workers, scheduler, log=log) if executor is None else None  # checks
    cfg = EXAMPLES[example]
    horizon = float(cfg["horizon"] if horizon is None else horizon)
    if not (horizon > 0 and math.isfinite(horizon)):
        raise ScenarioError("must be a positive number", field="--horizon", value=horizon)
    t0 = time.perf_counter()
    cands = candidates_for(example)
    todo = cands if limit is None else cands[:int(limit)]
    if indices is not None:
        want = {int(i) for i in indices}
        bad = sorted(want - {c.index for c in cands})
        if bad:
            raise ScenarioError(f"no such graph (1 .. {len(cands)})", field="--only",
                                value=bad[0])
        todo = [c for c in todo if c.index in want]
    if log is not None and method != "euler-maruyama":
        log(f"{example}: {len(cands)} text-consistent graphs; simulating {len(todo)} with "
            f"the adaptive {method} rule (rtol {rtol:g}) over {horizon:g} s, "
            f"{workers} worker(s)")
    elif log is not None:
        rh = horizon if retry_horizon is None else min(retry_horizon, horizon)
        log(f"{example}: {len(cands)} text-consistent graphs; simulating {len(todo)} at "
            f"dt = {dt:g} s over {horizon:g} s (diverged runs retried at {dt / 10:g} s over "
            f"{rh:g} s), {workers} worker(s)")
    from fuzzybct.integrators import IMPLICIT_METHODS

    if method != "euler-maruyama" and method not in IMPLICIT_METHODS:
        raise ScenarioError(f"must be euler-maruyama or one of {', '.join(IMPLICIT_METHODS)}",
                            field="--method", value=method)
    if not (0 < rtol < 1):
        raise ScenarioError("must lie in (0, 1)", field="--rtol", value=rtol)
    if not (0 < dt_min < 1e-3):
        raise ScenarioError("must lie in (0, 1e-3) s", field="--dt-min", value=dt_min)
    kw = {"dt": dt, "horizon": horizon, "retry_horizon": retry_horizon,
          "stiff_time": stiff_time, "record_every": record_every, "method": method,
          "rtol": rtol, "dt_min": dt_min}
    builtins = _builtin_graphs(example)
    results: dict[int, TopologyResult] = {}

    def done(res: TopologyResult):
        c = res.candidate
        res.builtin = builtins.get((c.adjacency, c.leader), "")
        results[c.index] = res
        if log is not None:
            log(f"[{len(results)}/{len(todo)}] #{c.index} {c.edges}: {res.status}"
                + (f" at {res.stop_time:.3g} s" if math.isfinite(res.stop_time) else "")
                + (f" ({res.builtin})" if res.builtin else ""))

    tasks = [{"base": cfg["base"], "candidate": c, "kw": kw, "threads": 1} for c in todo]

    def run_all(ex):
        for _, res in ex.map(_candidate_task, tasks):
            if isinstance(res, BaseException):
                raise RuntimeError(f"a candidate failed: {res!r}") from res
            ex.note(res)
            done(res["result"])

    if executor is not None:
        run_all(executor)
    else:
        with own as ex:
            run_all(ex)
            if log is not None and ex.compile_summary():
                log(ex.compile_summary())
    ordered = [results[c.index] for c in todo]
    counts: dict[str, int] = {}
    for r in ordered:
        counts[r.status] = counts.get(r.status, 0) + 1
    meta = {"example": example, "count": len(cands), "simulated": len(todo), "dt": dt,
            "horizon": horizon, "stiff_time": stiff_time,
            "retry_horizon": horizon if retry_horizon is None else min(retry_horizon, horizon),
            "workers": int(workers),
            "wall": time.perf_counter() - t0, "counts": counts, "method": method,
            "rtol": rtol, "dt_min": dt_min,
            "base": cfg["base"], "leader_weight": cfg["leader_weight"], "hbar": cfg["hbar"]}
    return ordered, meta


def _f(x: float) -> str:
    return "n/a" if not math.isfinite(x) else f"{x:.3g}"


STATUS_ORDER = ("holds", "left the funnel", "step underflow", "diverged", "too stiff")


def topology_markdown(results: Sequence[TopologyResult], meta: dict) -> str:
    """The study as markdown: settings, counts, and one row per candidate.

    Parameters
    ----------
    results : sequence of TopologyResult
    meta : dict
        As returned by :func:`topology_study`.

    Returns
    -------
    str
    """
    ex = meta["example"]
    counts = meta["counts"]
    lines = [
        f"# Topology study: `{ex}` (R13)",
        "",
        f"Text-consistent signed digraphs: **{meta['count']}** (4 followers, unit follower "
        f"weights a_im in {{-1, 0, +1}}, leader weights b_i in {{0, +-{meta['leader_weight']:g}}}, "
        f"partition V1 = {{1, 3, 4}}, V2 = {{2}}, hbar(L + B) = {meta['hbar']:g} to 1e-9, "
        f"Assumption 1, abs(z_i1(0)) < sigma(0) with the printed x0).",
        "",
        _how(meta) + f" Simulated: {meta['simulated']} of {meta['count']}; wall time "
        f"{meta['wall']:.0f} s.",
        "",
        "| outcome | graphs |",
        "|---|---|",
    ]
    for s in STATUS_ORDER:
        if s in counts:
            lines.append(f"| {s} | {counts[s]} |")
    for s, v in counts.items():
        if s not in STATUS_ORDER:
            lines.append(f"| {s} | {v} |")
    holds = [r for r in results if r.status == "holds"]
    lines += ["", "Graphs that kept the funnel: " + (", ".join(
        f"#{r.candidate.index} ({r.candidate.edges}"
        + (f"; built-in `{r.builtin}`" if r.builtin else "") + f"; max abs(z) after T_s "
        f"{_f(r.zmax)}, max abs(u) {_f(r.umax)})" for r in holds) or "none") + ".", ""]
    implicit = meta.get("method", "euler-maruyama") != "euler-maruyama"
    if implicit:
        with_mode = [r for r in results if r.extra.get("coupling")]
        lines += [f"Coupling mode (a growing mode of the network that the followers' own "
                  f"blocks do not have, >= 2 1/s at 2 or more of 8 samples before the run "
                  f"stopped): {len(with_mode)} of {len(results)} graphs; of those that did "
                  f"not hold: {sum(r.status != 'holds' for r in with_mode)} of "
                  f"{sum(r.status != 'holds' for r in results)}.", ""]
        lines += ["| # | follower edges | b | q | hbar | outcome | stop [s] | "
                  "max abs(z_i1) after T_s | max abs(u) | accepted steps | coupling mode | "
                  "built-in |", "|" + "---|" * 12]
    else:
        lines += ["| # | follower edges | b | q | hbar | outcome | stop [s] | "
                  "max abs(z_i1) after T_s | max abs(u) | dt [s] | retry at dt/10 | built-in |",
                  "|" + "---|" * 12]
    for r in results:
        c = r.candidate
        mid = (f"{r.extra.get('steps', '')} | {r.extra.get('coupling', '')}" if implicit
               else f"{r.dt:g} | {r.retry}")
        lines.append(
            f"| {c.index} | {c.edges} | [{', '.join(f'{v:g}' for v in c.leader)}] | "
            f"[{', '.join(f'{v:g}' for v in c.q)}] | {c.hbar:.6g} | {r.status} | "
            f"{_f(r.stop_time)} | {_f(r.zmax)} | {_f(r.umax)} | {mid} | "
            f"{r.builtin} |")
    return "\n".join(lines) + "\n"


def _how(meta: dict) -> str:
    if meta.get("method", "euler-maruyama") != "euler-maruyama":
        return (f"Each was simulated with the printed gains of `{meta['base']}`, noise off, "
                f"by the adaptive {meta['method']} rule at rtol {meta['rtol']:g}, dt_min "
                f"{meta.get('dt_min', IMPLICIT_DT_MIN):g} s, over {meta['horizon']:g} s "
                f"(one path, no retry; step underflow: the step fell below dt_min, the loop "
                f"stiffened past what the solver follows).")
    return (f"Each was simulated with the printed gains of `{meta['base']}`, noise off, "
            f"explicit Euler-Maruyama at dt = {meta['dt']:g} s over {meta['horizon']:g} s (one "
            f"path); runs that diverged were retried at dt = {meta['dt'] / 10:g} s over "
            f"{meta['retry_horizon']:g} s and the retry decides (too stiff: diverged before "
            f"{meta.get('stiff_time', 0.05):g} s at both steps).")


def topology_stem(example: str, method: str = "euler-maruyama") -> str:
    """File stem of a study's outputs.

    Parameters
    ----------
    example : str
        ``"numerical"`` or ``"vehicles"``.
    method : str
        The study's method.

    Returns
    -------
    str
        ``topologies_<example>`` (explicit EM) or ``topologies_<example>_<method>``.
    """
    return f"topologies_{example}" + ("" if method == "euler-maruyama" else f"_{method}")


def write_topologies(results: Sequence[TopologyResult], meta: dict, out, *,
                     stem: str | None = None, overwrite: bool = False) -> dict[str, Path]:
    """Write the study as ``<stem>.md`` and ``<stem>.csv``.

    Parameters
    ----------
    results : sequence of TopologyResult
    meta : dict
    out : path
        Folder (created if missing).
    stem : str, optional
        Default :func:`topology_stem`.
    overwrite : bool

    Returns
    -------
    dict
        ``"markdown"``, ``"csv"`` -> path.

    Raises
    ------
    ScenarioError
        If a file exists (and not `overwrite`) or cannot be written.
    """
    from fuzzybct.io import output_folder

    out = Path(out)
    stem = stem or topology_stem(meta["example"], meta.get("method", "euler-maruyama"))
    md, cp = output_folder(out, [f"{stem}.md", f"{stem}.csv"], overwrite=overwrite)
    md.write_text(topology_markdown(results, meta), encoding="utf-8")
    with open(cp, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["index", "edges", "b", "q", "hbar", "status", "stop_time", "zmax_after_Ts",
                    "umax", "dt", "retry", "builtin", "accepted_steps", "coupling_mode"])
        for r in results:
            c = r.candidate
            w.writerow([c.index, c.edges, " ".join(f"{v:g}" for v in c.leader),
                        " ".join(f"{v:g}" for v in c.q), c.hbar, r.status, r.stop_time, r.zmax,
                        r.umax, r.dt, r.retry, r.builtin, r.extra.get("steps", ""),
                        r.extra.get("coupling", "")])
    return {"markdown": md, "csv": cp}


# --- the graphs explicit EM left undecided, decided by implicit reruns ----------------

CSV_COLUMNS = ("index", "edges", "b", "q", "hbar", "status", "stop_time", "zmax_after_Ts",
               "umax", "dt", "retry", "builtin")
"""Columns every topology study's CSV has (an implicit one adds ``accepted_steps``,
``coupling_mode``)."""
_IMPLICIT_RUN = re.compile(r"adaptive, rtol (?P<rtol>[^,\s]+), dt_min (?P<dt_min>[^,\s]+)"
                           r"(?:, over (?P<horizon>[^,\s]+) s)?")


def _float(text: str) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        return float("nan")


def read_topology_csv(path) -> list[dict]:
    """The rows of a topology study's CSV (:func:`write_topologies`).

    Parameters
    ----------
    path : path
        A ``topologies_<example>[_<method>...].csv``.

    Returns
    -------
    list of dict
        One per graph: the CSV's columns, with ``index`` an int and ``stop_time``
        a float (NaN: never stopped), plus ``rtol``, ``dt_min`` and ``horizon``
        (floats) for a run of an implicit method with adaptive steps, ``None`` for
        explicit EM (``horizon`` also ``None`` in tables that do not record it).

    Raises
    ------
    ScenarioError
        If the file cannot be read or lacks a column of :data:`CSV_COLUMNS`.
    """
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as exc:
        raise ScenarioError(f"cannot read it ({exc.strerror})", field="topology table",
                            value=str(path)) from None
    missing = [c for c in CSV_COLUMNS if rows and c not in rows[0]]
    if missing:
        raise ScenarioError(f"is not a topology study's CSV (no column {missing[0]!r})",
                            field="topology table", value=str(path))
    out = []
    for r in rows:
        m = _IMPLICIT_RUN.search(r.get("retry") or "")
        out.append({**r, "index": int(r["index"]), "stop_time": _float(r["stop_time"]),
                    "rtol": float(m["rtol"]) if m else None,
                    "dt_min": float(m["dt_min"]) if m else None,
                    "horizon": float(m["horizon"]) if m and m["horizon"] else None,
                    "file": path.name})
    return out


def _agree(a: dict, b: dict, atol: float, rtol: float) -> bool:
    """Whether two runs of one graph stop alike (:func:`fuzzybct.analysis.stops_agree`;
    a graph that holds ran to the horizon)."""
    from fuzzybct.analysis import stops_agree

    def kind(r):
        return "ran to the horizon" if r["status"] == "holds" else r["status"]

    return stops_agree(kind(a), a["stop_time"], kind(b), b["stop_time"], atol=atol, rtol=rtol)


def rerun_decisions(explicit: Sequence[dict], reruns: Sequence[dict], *,
                    atol: float | None = None, rtol: float | None = None) -> list[dict]:
    """What implicit reruns decided about the graphs of an explicit study.

    Each graph's outcome is that of its rerun at the tightest tolerance (then
    the lowest ``dt_min``; of two runs with the same settings, the one over the
    longer horizon, which takes the same steps and goes further).  It is
    confirmed when the runs at the two tightest tolerances of that ``dt_min``
    *agree*: they stop the same way within
    ``atol + rtol * max(t_a, t_b)`` (or both hold), the rule of
    :func:`fuzzybct.analysis.stop_agreement`, by which a stop is the loop's and
    not the solver's.  (A looser pair that agrees does not confirm a stop that a
    tighter run moves.)

    Parameters
    ----------
    explicit : sequence of dict
        Rows of the study whose graphs were rerun (:func:`read_topology_csv`): explicit
        EM, or an implicit rule, whose rows then count as runs too.
    reruns : sequence of dict
        Rows of implicit runs of some of the same graphs (any number of tables;
        rows of explicit runs among them are ignored).
    atol, rtol : float, optional
        Default :data:`fuzzybct.analysis.STOP_AGREEMENT`.

    Returns
    -------
    list of dict
        One per explicit outcome that has reruns, in the order of
        :data:`STATUS_ORDER`: ``explicit`` (the outcome), ``graphs`` (how many
        graphs had it), ``rerun`` (how many of them were rerun), ``outcomes``
        (outcome of the reruns -> count), ``stops`` (the deciding runs' stop
        times, s), ``checked`` (graphs rerun at two tolerances), ``agree``
        (graphs whose two tightest tolerances agree), ``coupling`` (deciding runs
        that name a coupling mode), ``indices`` (the rerun graphs) and
        ``holding`` (rerun graphs whose deciding run holds).
    """
    from fuzzybct.analysis import STOP_AGREEMENT

    atol = STOP_AGREEMENT[0] if atol is None else atol
    rtol = STOP_AGREEMENT[1] if rtol is None else rtol
    runs: dict[int, dict[tuple, dict]] = {}
    # a study run by an implicit rule is itself the first tolerance of its graphs
    for r in [*explicit, *reruns]:
        if r.get("rtol") is not None:
            mine = runs.setdefault(r["index"], {})
            key = (r["rtol"], r["dt_min"])
            # the same settings over a longer horizon take the same steps and go further
            if key not in mine or (r.get("horizon") or 0.0) > (mine[key].get("horizon") or 0.0):
                mine[key] = r
    rerun = {r["index"] for r in reruns if r.get("rtol") is not None}
    groups: dict[str, dict] = {}
    for e in explicit:
        g = groups.setdefault(e["status"], {"explicit": e["status"], "graphs": 0, "rerun": 0,
                                            "outcomes": {}, "stops": [], "checked": 0,
                                            "agree": 0, "coupling": 0, "indices": [],
                                            "holding": []})
        g["graphs"] += 1
        mine = runs.get(e["index"])
        if not mine or e["index"] not in rerun:
            continue
        g["rerun"] += 1
        g["indices"].append(e["index"])
        decisive = mine[min(mine)]
        g["outcomes"][decisive["status"]] = g["outcomes"].get(decisive["status"], 0) + 1
        if decisive["status"] == "holds":
            g["holding"].append(e["index"])
        elif math.isfinite(decisive["stop_time"]):
            g["stops"].append(decisive["stop_time"])
        if decisive.get("coupling_mode"):
            g["coupling"] += 1
        floor = [mine[k] for k in sorted(mine) if k[1] == min(mine)[1]]
        if len(floor) >= 2:                           # the two tightest tolerances decide
            g["checked"] += 1
            g["agree"] += _agree(floor[0], floor[1], atol, rtol)
    order = {s: i for i, s in enumerate(STATUS_ORDER)}
    return sorted((g for g in groups.values() if g["rerun"]),
                  key=lambda g: order.get(g["explicit"], len(order)))


def _stop_range(stops: Sequence[float]) -> str:
    if not stops:
        return "-"
    lo, hi, med = min(stops), max(stops), float(np.median(stops))
    return f"{lo:.3g} .. {hi:.3g} (median {med:.3g})"


def reruns_markdown(explicit_csv, rerun_csvs: Sequence, *, readings: Sequence[str] = ()) -> str:
    """A table of what implicit reruns decided about an explicit study's graphs.

    Parameters
    ----------
    explicit_csv : path
        The study's CSV (explicit EM, or an implicit rule whose runs are then the
        first tolerance of its graphs).
    rerun_csvs : sequence of path
        Tables of implicit reruns of its graphs
        (``fuzzybct study topologies <example> --method trapezoidal --only ...``).
    readings : sequence of str
        Names of documents that read the groups, cited under the table.

    Returns
    -------
    str
        Markdown (empty when no graph was rerun): one row per explicit outcome
        (:func:`rerun_decisions`), the graphs that hold after the reruns, and the
        tables it was computed from.
    """
    explicit = read_topology_csv(explicit_csv)
    reruns = [r for p in rerun_csvs for r in read_topology_csv(p)]
    groups = rerun_decisions(explicit, reruns)
    if not groups:
        return ""
    from fuzzybct.analysis import STOP_AGREEMENT

    implicit = any(e["rtol"] is not None for e in explicit)
    study = "the study" if implicit else "explicit EM"
    used = sorted({r["file"] for r in [*explicit, *reruns] if r["index"] in
                   {i for g in groups for i in g["indices"]} and r["rtol"] is not None})
    lines = [("The graphs that the study's implicit rule did not see hold were simulated "
              "again by it at other tolerances" if implicit else
              "The graphs that explicit EM did not see hold were simulated again by an "
              "implicit rule with adaptive steps")
             + " (noise off, one path): each graph's outcome below is that of its run at "
             "the tightest tolerance (then the lowest dt_min), "
             "confirmed when the runs at its two tightest tolerances stop the same way within "
             f"{STOP_AGREEMENT[0] * 1e3:g} ms + {STOP_AGREEMENT[1] * 100:g} % "
             "(`fuzzybct.analysis.stop_agreement`).", "",
             f"| {study} | graphs | rerun | outcome of the rerun | stop [s] | "
             "run at two tolerances | of those, confirmed | coupling mode |",
             "|" + "---|" * 8]
    for g in groups:
        outcomes = ", ".join(f"{s} {n}" for s, n in sorted(
            g["outcomes"].items(), key=lambda kv: STATUS_ORDER.index(kv[0])
            if kv[0] in STATUS_ORDER else len(STATUS_ORDER)))
        lines.append(f"| {g['explicit']} | {g['graphs']} | {g['rerun']} | {outcomes} | "
                     f"{_stop_range(g['stops'])} | {g['checked']} | {g['agree']} | "
                     f"{g['coupling']} |")
    kept = sorted(e["index"] for e in explicit if e["status"] == "holds")
    rerun_holds = sorted(i for g in groups for i in g["holding"])
    not_rerun = {g["explicit"]: g["graphs"] - g["rerun"] for g in groups
                 if g["graphs"] > g["rerun"]}
    lines += ["", "Graphs that hold: " + (", ".join(f"#{i}" for i in kept) or "none")
              + f" by {study}; " + (", ".join(f"#{i}" for i in rerun_holds) or "none")
              + " of the rerun graphs" + (" (over the horizons of their tables)"
                                          if rerun_holds else "") + "."]
    if not_rerun:
        lines += ["Not rerun: " + ", ".join(f"{n} {s}" for s, n in not_rerun.items()) + "."]
    lines += ["", "Computed from " + ", ".join(f"`{u}`" for u in used) + "."]
    if readings:
        lines += ["How they were run, and what each group shows: "
                  + ", ".join(f"`{r}`" for r in readings) + "."]
    return "\n".join(lines) + "\n"
