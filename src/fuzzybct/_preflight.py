"""Checks made before anything is compiled or allocated (private).

:func:`simulate <fuzzybct.simulation.simulate>` and the command line call
:func:`preflight` first, so that a request that cannot succeed is refused in
well under a second with one line naming the value and the rule, instead of
failing after the kernel has compiled (tens of seconds), after an allocation
(``MemoryError``) or never (a run of hours).  ``fuzzybct check`` calls
:func:`check_scenario`, the part that depends on the scenario alone, so that
``check`` and ``run`` accept and refuse the same files.

What is checked, in this order (the cheap arithmetic first):

1. ``paths`` and ``seed`` (an integer in ``0 .. 2**63 - 1``: it is the root of
   ``numpy.random.SeedSequence`` and is stored as a 64-bit attribute).
2. The step count: ``N x horizon / dt`` agent-steps per path above ``max_steps``
   (default :data:`DEFAULT_MAX_STEPS`) is refused with the count.  An adaptive
   implicit run has no step count before it runs (its steps lie between ``dt_min``
   and ``dt_max``): it is refused only when even its fewest steps,
   ``N x horizon / dt_max``, are above the limit.
3. Memory: an estimate of the peak (:func:`memory_estimate`) above the memory
   available now (:func:`available_memory`) is refused with the estimate, its
   parts and the options that reduce it.
4. The graph: ``hbar(L + B)`` (Eq. (40)) must exceed the accuracy with which it
   is computed; a numerically singular ``L + B`` (an edge weight of ``1e-300``)
   gives no bound in Eq. (41) and is refused, with ``hbar`` in the message.
5. User functions, where that can be done honestly without the kernel:

   * the leader signal ``y_r, ydot_r`` is evaluated on the record grid (at most
     :data:`LEADER_GRID_MAX` points); the first non-finite value is refused with
     the time, the value and the function's name.  A non-finite value *between*
     the grid points is not seen here; the kernel reports it per path as the
     status ``nonfinite_leader`` (:mod:`fuzzybct._kernel.status`) where it
     supports statuses.
   * every agent's dynamics ``f, g`` (eq. (9)) are evaluated at its initial
     state ``x0``; a non-finite value there is refused with the agent and the
     function's name.  Non-finite values at later states depend on the path and
     are the kernel's to report (status ``nonfinite_dynamics``).

6. Warnings (the run goes on): fault windows that start at or after the horizon
   never act; a sine leader faster than the step resolves (``frequency x step``
   above :data:`LEADER_RAD_PER_STEP` rad, fewer than about 63 steps a period).
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, field

import numpy as np

from fuzzybct.errors import ScenarioError

__all__ = ["DEFAULT_MAX_STEPS", "SEED_MAX", "LEADER_GRID_MAX", "LEADER_RAD_PER_STEP",
           "PreflightWarning", "Plan",
           "preflight", "check_scenario", "memory_estimate", "available_memory",
           "check_seed", "step_count"]

DEFAULT_MAX_STEPS = 1e9
"""Most agent-steps per path (``N x horizon / dt``) a run may take unless told otherwise.

At about 1e7 agent-steps per second and path on one core (explicit EM, the
paper's examples), 1e9 is a couple of minutes per path."""

SEED_MAX = 2 ** 63 - 1
"""Largest root seed (stored as a signed 64-bit attribute of the result)."""

LEADER_GRID_MAX = 100_000
"""Most points of the record grid on which a user's leader function is pre-checked."""

LEADER_RAD_PER_STEP = 0.1
"""Largest phase advance of a sine leader in one step [rad] before a warning: at more,
a period has fewer than 2 pi / 0.1 = 63 steps, so the step no longer resolves
``y_r`` (and ``ydot_r`` is sampled too coarsely for the controller).  The step is
``dt``, or ``dt_max`` for an adaptive implicit run (none: no warning; its error
control resolves the signal)."""

_PER_PATH_OVERHEAD = 2048
"""Bytes per path outside the arrays (its numpy Generator and SeedSequence, measured
at about 1.3 kB with tracemalloc, rounded up)."""


class PreflightWarning(UserWarning):
    """A scenario that runs but probably not as meant (a fault window after the horizon)."""


@dataclass
class Plan:
    """What :func:`preflight` found: sizes of the run and the warnings.

    Attributes
    ----------
    n_steps : int
        Time steps over the horizon.
    agent_steps : int
        ``N x n_steps``, per path.
    n_records : int
        Recorded samples per path.
    memory_bytes : int
        Estimated peak memory of the run (:func:`memory_estimate`).
    available_bytes : int or None
        Memory available when checked (None: unknown).
    warnings : list of str
        One line each.
    """

    n_steps: int
    agent_steps: int
    n_records: int
    memory_bytes: int
    available_bytes: int | None
    warnings: list = field(default_factory=list)


def preflight(sc, *, paths: int, seed: int, max_steps: float | None = None,
              brownian_substeps: int = 1, writes: bool = False, warn: bool = False) -> Plan:
    """Every check of a run that can be made before compiling (see the module docstring).

    Parameters
    ----------
    sc : Scenario
        With every override (dt, horizon, ...) already applied.
    paths : int
    seed : int
    max_steps : float, optional
        Most agent-steps per path; default :data:`DEFAULT_MAX_STEPS`;
        ``math.inf`` lifts the limit.
    brownian_substeps : int
    writes : bool
        The result will be written as netCDF (``fuzzybct run``): the file encoded in
        memory counts in the memory estimate.
    warn : bool
        Also issue each warning as a :class:`PreflightWarning`.

    Returns
    -------
    Plan

    Raises
    ------
    ScenarioError
        One line naming the value and the rule.
    """
    if isinstance(paths, bool) or int(paths) != paths or paths < 1:
        raise ScenarioError("must be an integer >= 1", field="paths", value=paths)
    paths = int(paths)
    check_seed(seed)
    n_steps, agent_steps = step_count(sc, max_steps)
    need, parts, hint = memory_estimate(sc, paths, brownian_substeps=brownian_substeps,
                                        writes=writes)
    have = available_memory()
    if have is not None and need > have:
        detail = "; ".join(f"{k} {_size(v)}" for k, v in parts.items() if v)
        raise ScenarioError(f"the run needs about {_size(need)} of memory ({detail}) but "
                            f"about {_size(have)} is available; {hint}", field="memory",
                            source=sc.source)
    notes = check_scenario(sc)
    if warn:
        for line in notes:
            warnings.warn(line, PreflightWarning, stacklevel=3)
    rec_stride = max(1, int(round(sc.record_every / sc.dt)))
    return Plan(n_steps=n_steps, agent_steps=agent_steps,
                n_records=n_steps // rec_stride + 1, memory_bytes=need, available_bytes=have,
                warnings=notes)


def check_seed(seed) -> int:
    """Refuse a root seed outside ``0 .. SEED_MAX``.

    Parameters
    ----------
    seed : int

    Returns
    -------
    int

    Raises
    ------
    ScenarioError
    """
    ok = (not isinstance(seed, bool) and isinstance(seed, (int, np.integer))
          and 0 <= int(seed) <= SEED_MAX)
    if not ok:
        raise ScenarioError("the root seed must be an integer in 0 .. 2**63 - 1 "
                            "(numpy SeedSequence; stored as a 64-bit attribute)",
                            field="seed", value=seed)
    return int(seed)


def step_count(sc, max_steps: float | None = None) -> tuple[int, int]:
    """Steps over the horizon and agent-steps per path; refuse more than `max_steps`.

    Parameters
    ----------
    sc : Scenario
    max_steps : float, optional
        Default :data:`DEFAULT_MAX_STEPS`.

    Returns
    -------
    (int, int)
        ``n_steps`` and ``N x n_steps`` (steps of ``dt``, the record grid's unit).
        For an adaptive implicit run (``method`` implicit and ``adaptive``) the steps
        are not known before the run and ``dt`` is not its step: the limit is applied
        to its fewest steps, ``N x horizon / dt_max`` (``dt_max`` defaults to the
        horizon, one step), and the counts returned are still those of ``dt``.

    Raises
    ------
    ScenarioError
    """
    from fuzzybct.integrators import IMPLICIT_METHODS

    limit = DEFAULT_MAX_STEPS if max_steps is None else max_steps
    if not (isinstance(limit, (int, float, np.integer, np.floating)) and limit > 0):
        raise ScenarioError("must be > 0 (agent-steps per path; inf lifts the limit)",
                            field="max_steps", value=max_steps)
    n_steps = int(round(sc.horizon / sc.dt))
    agent_steps = sc.n_agents * n_steps
    if sc.method in IMPLICIT_METHODS and getattr(sc, "adaptive", False):
        dt_max = float(sc.dt_max) if sc.dt_max is not None else float(sc.horizon)
        fewest = sc.n_agents * max(1, math.ceil(sc.horizon / dt_max - 1e-9))
        if fewest > limit:
            raise ScenarioError(
                f"N x horizon / dt_max = {sc.n_agents} x {sc.horizon:g} s / {dt_max:g} s = "
                f"{_g(fewest)} agent-steps per path (the fewest an adaptive run can take) is "
                f"above the limit of {_g(limit)}; raise dt_max or shorten the horizon, or "
                f"pass --max-steps (API: max_steps=) {_g(fewest)} to run it anyway",
                field="steps", value=fewest, source=sc.source)
        return n_steps, agent_steps
    if agent_steps > limit:
        raise ScenarioError(
            f"N x horizon / dt = {sc.n_agents} x {sc.horizon:g} s / {sc.dt:g} s = "
            f"{_g(agent_steps)} agent-steps per path is above the limit of {_g(limit)}; "
            "raise dt or shorten the horizon, or pass --max-steps (API: max_steps=) "
            f"{_g(agent_steps)} to run it anyway", field="steps", value=agent_steps,
            source=sc.source)
    return n_steps, agent_steps


def memory_estimate(sc, paths: int, *, brownian_substeps: int = 1, writes: bool = True):
    """Peak memory of a run of the simulation driver, estimated before allocating.

    Counts the recorded samples (state, ``z``, ``e*``, ``u``, ``omega`` at every
    record time, per path), the result dataset built from them, the netCDF
    file encoded in memory when it is written (taken as large as the float
    variables: compression may not help), the Brownian increments of one chunk
    (at least one record interval of steps) and a per-path overhead.  The peak
    is the largest of: samples + chunk, samples + dataset, dataset + encoded
    file.  It describes the driver of :mod:`fuzzybct.simulation` as it
    allocates today (recorded samples dominate; the increments only when one
    record interval holds very many steps).

    Parameters
    ----------
    sc : Scenario
    paths : int
    brownian_substeps : int
    writes : bool
        Count the encoded netCDF file.

    Returns
    -------
    (int, dict, str)
        The estimate in bytes, its parts (bytes) and a hint naming the options
        that reduce the largest part.
    """
    P = int(paths)
    N = sc.n_agents
    orders = [a.order for a in sc.agents]
    ns = sum(3 * n + 2 for n in orders)
    M = sum(a.n_actuators for a in sc.agents)
    R = max(1, sum(a.noise_dim for a in sc.agents))
    nmax = max(orders)
    Mmax = max(a.n_actuators for a in sc.agents)
    dt = sc.dt
    n_steps = int(round(sc.horizon / dt))
    rec_stride = max(1, int(round(sc.record_every / dt)))
    n_rec = n_steps // rec_stride + 1
    per_rec = ns + 2 * N + 2 * max(M, 1)
    samples = 8 * P * n_rec * per_rec
    # dataset variables built anew: x, alpha_star, eta, three estimates, u, omega,
    # bipartite_error (z and e_star reuse the sample buffers)
    per_rec_ds = N * (nmax + (nmax - 1) + nmax + 3 + 2 * Mmax + 1)
    dataset = 8 * P * n_rec * per_rec_ds
    encoded = dataset + 8 * P * n_rec * 2 * N if writes else 0
    # one chunk: ~32 MiB of increments, never less than one record interval (the
    # implicit driver reads each path's Brownian tree and keeps no increments)
    from fuzzybct.integrators import IMPLICIT_METHODS

    per_step = P * R * 8 * brownian_substeps
    chunk = max(rec_stride, (32 * 2 ** 20 // max(per_step, 1)) // rec_stride * rec_stride)
    chunk = min(chunk, max(rec_stride, 2_000_000 // (P * N) // rec_stride * rec_stride))
    chunk = min(chunk, max(rec_stride, (n_steps // rec_stride + 1) * rec_stride))
    chunk_bytes = per_step * chunk + 8 * P * (chunk // rec_stride + 1) * per_rec
    if sc.method in IMPLICIT_METHODS:
        chunk_bytes = 0
    overhead = _PER_PATH_OVERHEAD * P
    peak = overhead + max(samples + chunk_bytes, samples + dataset, dataset + encoded)
    parts = {"recorded samples": samples, "result dataset": dataset,
             "encoded file": encoded, "increments per chunk": chunk_bytes,
             "per-path overhead": overhead}
    if chunk_bytes > samples + dataset:
        hint = ("lower --record-every (a chunk holds at least one record interval of "
                "Brownian increments: here "
                f"{rec_stride} steps) or --paths")
    else:
        hint = "reduce --paths, shorten --horizon or raise --record-every"
    return int(peak), parts, hint


def available_memory() -> int | None:
    """Bytes of memory available to this process now (None if unknown).

    ``MemAvailable`` of ``/proc/meminfo``, capped by the cgroup's limit where one
    is set (``memory.max - memory.current``, cgroup v2); elsewhere the free
    physical pages.
    """
    have = None
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    have = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError, IndexError):
        pass
    if have is None:
        try:
            have = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            have = None
    try:
        with open("/sys/fs/cgroup/memory.max", encoding="ascii") as fh:
            lim = fh.read().strip()
        if lim != "max":
            with open("/sys/fs/cgroup/memory.current", encoding="ascii") as fh:
                cur = int(fh.read().strip())
            room = max(0, int(lim) - cur)
            have = room if have is None else min(have, room)
    except (OSError, ValueError):
        pass
    return have


def check_scenario(sc) -> list[str]:
    """The checks that depend on the scenario alone (``check`` and ``run`` alike).

    Parameters
    ----------
    sc : Scenario

    Returns
    -------
    list of str
        Warnings, one line each (fault windows that never act, a leader faster
        than the step resolves).

    Raises
    ------
    ScenarioError
        A numerically singular ``L + B``; a leader signal that is not finite on
        the record grid; dynamics that are not finite at an initial state.
    """
    _check_hbar(sc)
    _check_leader(sc)
    _check_dynamics(sc)
    return _fault_warnings(sc) + _leader_warnings(sc)


def _leader_warnings(sc) -> list[str]:
    """A sine leader whose phase moves more than LEADER_RAD_PER_STEP in one step."""
    from fuzzybct.integrators import IMPLICIT_METHODS

    ls = sc.leader
    if ls.kind != "sine" or ls.amplitude == 0 or ls.frequency == 0:
        return []
    adaptive = sc.method in IMPLICIT_METHODS and getattr(sc, "adaptive", False)
    step = (sc.dt_max if adaptive else sc.dt)
    if step is None:
        return []
    w = abs(float(ls.frequency))
    if w * float(step) <= LEADER_RAD_PER_STEP:
        return []
    what = "dt_max" if adaptive else "dt"
    return [f"{sc.source}: leader_signal.frequency = {_g(w)} rad/s advances {_g(w * step)} "
            f"rad in one step ({what} = {_g(step)} s; fewer than {2 * math.pi / (w * step):.3g}"
            f" steps a period, more than the {LEADER_RAD_PER_STEP:g} rad that resolve it): "
            f"lower {what} to {_g(LEADER_RAD_PER_STEP / w)} s or less, or the frequency"]


def _check_hbar(sc) -> None:
    """``hbar(L + B)`` (Eq. (40)) must exceed ``N eps ||L + B||_2``: numpy's rank tolerance."""
    g = sc.graph
    h = float(g.hbar)
    # ||L + B||_2 <= sqrt(||.||_1 ||.||_inf), without densifying
    absA = abs((g.laplacian_sparse() + _diag(np.abs(g.leader))).tocsr())
    norm2 = math.sqrt(float(absA.sum(axis=0).max()) * float(absA.sum(axis=1).max()))
    tol = g.n * np.finfo(float).eps * norm2
    if not h > tol:
        w = _smallest_weight(sc)
        where = f"; its smallest nonzero weight is {w}" if w else ""
        raise ScenarioError(
            f"hbar(L + B) = {h:.3g} is not above the accuracy of its computation "
            f"(N eps ||L + B|| = {tol:.3g}): L + B is numerically singular, so Lemma 1 "
            f"and the bound of Eq. (41) do not apply{where}", field="graph", source=sc.source)


def _diag(v):
    import scipy.sparse as sp

    return sp.diags_array(np.asarray(v, dtype=float))


def _smallest_weight(sc) -> str:
    g = sc.graph
    A = np.asarray(g.adjacency, dtype=float)
    b = np.asarray(g.leader, dtype=float)
    best = None
    for (i, m) in zip(*np.nonzero(A)):
        if best is None or abs(A[i, m]) < best[0]:
            best = (abs(A[i, m]), f"a_{i + 1}{m + 1} = {A[i, m]:g}")
    for i in np.nonzero(b)[0]:
        if best is None or abs(b[i]) < best[0]:
            best = (abs(b[i]), f"b_{i + 1} = {b[i]:g}")
    return best[1] if best else ""


def record_grid(sc) -> np.ndarray:
    """The record times of a run (at most :data:`LEADER_GRID_MAX`, evenly picked)."""
    n_steps = int(round(sc.horizon / sc.dt))
    rec_stride = max(1, int(round(sc.record_every / sc.dt)))
    n_rec = n_steps // rec_stride + 1
    if n_rec > LEADER_GRID_MAX:
        idx = np.unique(np.linspace(0, n_rec - 1, LEADER_GRID_MAX).round().astype(np.int64))
    else:
        idx = np.arange(n_rec)
    return idx * rec_stride * sc.dt


def _check_leader(sc) -> None:
    ls = sc.leader
    name = ls.function if ls.kind == "function" else f"the {ls.kind} leader signal"
    field_name = "leader_signal.function" if ls.kind == "function" else "leader_signal"
    times = record_grid(sc)
    if ls.kind == "function":
        fn = ls.compiled_function()
        for t in times:
            try:
                y, yd = fn(float(t))
                y, yd = float(y), float(yd)
            except Exception as exc:  # noqa: BLE001 - anything the user's code does
                raise ScenarioError(f"failed at t = {float(t):g} s ({type(exc).__name__}: "
                                    f"{_first_line(exc)}); it must return (y_r, ydot_r)",
                                    field=field_name, value=ls.function,
                                    source=sc.source) from None
            if not (math.isfinite(y) and math.isfinite(yd)):
                _leader_error(sc, field_name, name, float(t), y, yd)
        return
    with np.errstate(all="ignore"):
        y, yd = ls(times)
    bad = ~(np.isfinite(y) & np.isfinite(yd))
    if bad.any():
        k = int(np.argmax(bad))
        _leader_error(sc, field_name, name, float(times[k]), float(y[k]), float(yd[k]))


def _leader_error(sc, field_name, name, t, y, yd):
    value = {"value": sc.leader.function} if sc.leader.kind == "function" else {}
    who = "returned" if sc.leader.kind == "function" else f"{name} returned"
    fix = ("fix the function" if sc.leader.kind == "function" else "fix its parameters")
    if t > 0:
        fix += f" or shorten the horizon below {t:g} s"
    raise ScenarioError(
        f"{who} a non-finite value at t = {t:g} s (y_r = {y!r}, ydot_r = {yd!r}; status "
        f"nonfinite_leader): every path would stop there; {fix}", field=field_name,
        source=sc.source, **value)


def _check_dynamics(sc) -> None:
    seen = set()
    for i, a in enumerate(sc.agents):
        key = (id(a.dynamics), a.params, a.x0, a.noise_dim)
        if key in seen:
            continue
        seen.add(key)
        x = np.array(a.x0, dtype=float)
        p = np.array(a.params or (0.0,), dtype=float)
        f = np.zeros(a.order)
        g = np.zeros((a.order, max(1, a.noise_dim)))
        try:
            a.dynamics(x, p, f, g)
        except Exception as exc:  # noqa: BLE001 - anything the user's code does
            raise ScenarioError(f"the dynamics failed at the initial state x0 = {list(a.x0)} "
                                f"of agent {i + 1} ({type(exc).__name__}: {_first_line(exc)})",
                                field="agents.model", value=a.name, source=sc.source) from None
        if not (np.isfinite(f).all() and np.isfinite(g).all()):
            raise ScenarioError(
                f"the dynamics returned a non-finite value at the initial state x0 = "
                f"{list(a.x0)} of agent {i + 1} (f = {f.tolist()}, g = {g.tolist()}; "
                "status nonfinite_dynamics)", field="agents.model", value=a.name,
                source=sc.source)


def _fault_warnings(sc) -> list[str]:
    out = []
    wins = (sc.raw.get("faults") or {}).get("windows") or []
    for k, w in enumerate(wins):
        start = float(w.get("start", 0.0))
        if start >= sc.horizon:
            out.append(f"{sc.source}: faults.windows[{k}] (agent {w.get('agent')}, actuator "
                       f"{w.get('actuator')}, {w.get('kind')}) starts at {start:g} s, at or "
                       f"after the horizon = {sc.horizon:g} s: it never acts")
    return out


def _first_line(exc) -> str:
    lines = str(exc).strip().splitlines()
    text = lines[0] if lines else ""
    return text if len(text) <= 160 else text[:157] + "..."


def _size(n: float) -> str:
    for unit, k in (("PiB", 2 ** 50), ("TiB", 2 ** 40), ("GiB", 2 ** 30), ("MiB", 2 ** 20),
                    ("KiB", 2 ** 10)):
        if n >= k:
            return f"{n / k:.3g} {unit}"
    return f"{int(n)} B"


def _g(x: float) -> str:
    """A number as short as --max-steps accepts it (2e+12 -> 2e12)."""
    return f"{x:.3g}".replace("e+", "e")
