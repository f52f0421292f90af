"""Performance benchmark of the closed-loop kernel, run by ``fuzzybct bench`` (or the
script ``benchmarks/bench.py`` of a checkout, which calls it).

What is measured
----------------
``peer_agreement``
    Before anything is timed, each peer (the NumPy peer of
    :mod:`fuzzybct._bench.peer_numpy` and, where JAX is installed, the JAX peer of
    :mod:`fuzzybct._bench.peer_jax`) and the kernel are run on the same Brownian
    increments over a short horizon and their recorded trajectories compared
    (relative deviation, tolerance :data:`AGREEMENT_RTOL`).
``throughput``
    For each number of paths of the profile (256 and 1000): agent-steps per
    second (paths x followers x steps / seconds) on the same closed loop
    (``vehicles``, explicit Euler-Maruyama, ``dt = 1e-5``, the scenario's
    noise) of the NumPy peer, the JAX peer (jit + lax.scan over a vmapped
    step, float64, one XLA thread), and :func:`fuzzybct.simulation.simulate`
    with one and two threads, timed in turn within each repeat.  Seconds are
    those of the time-stepping loop, drawing the Brownian increments included,
    compilation and result assembly excluded (the JAX compilation is timed
    apart, ``compile_s``).  ``per_core`` divides by the CPU cores the call
    kept busy (process CPU seconds / wall seconds), the figure a core of its
    own would give on this shared machine.  Ratios (kernel / NumPy, kernel /
    JAX, 2 threads / 1 thread) are medians of the ratios within each repeat.
``W1`` .. ``W4``
    The workloads of the issue, 20 s of simulated time each: ``W1``
    ``vehicles`` with 1 path, ``W2`` with 1000 paths, ``W3`` ``numerical``
    with 256 paths at noise scale 0.01, ``W4`` ``vehicles-cooperative`` with
    256 paths (stiff: several step sizes are probed).  ``wall_s`` is the whole
    :func:`~fuzzybct.simulation.simulate` call after compilation (time stepping
    plus packing and result assembly).  A run longer than the profile's
    ``max_agent_steps`` is measured on a shorter horizon (and, in the quick
    profile, fewer paths) and extrapolated linearly in paths x steps; such
    numbers carry ``extrapolated: true`` and ``wall_s_extrapolated_from``.
``W2_validated``
    W2 with the best method that the stiff convergence study validated on ``vehicles``
    at the printed noise (:data:`W2_VALIDATED`: ``sk-rock`` at ``2^-13`` s with 8
    stages, ``docs/results/stiff_convergence.md``), its increments drawn in the kernel;
    ``speedup_vs_peer`` against ``W2_peer`` when that ran.
``W2_peer``
    The NumPy peer on W2 at explicit EM's stable ``dt = 1e-5``, always
    extrapolated: the median time per step of a measured run with the same
    1000 paths, times the 2e6 steps of 20 s.
``scaling``
    Time per step (one path, one thread, noise 0) and peak resident memory for
    structurally balanced signed graphs with N = 16 .. 4096 followers: a
    directed ring with two antagonistic cuts
    (:func:`fuzzybct.graph.ring_with_cuts`) and a sparse random balanced
    digraph (:func:`fuzzybct.graph.random_balanced`, mean in-degree 3, rows
    rescaled so that ``sum_m |a_im| <= 1``: the loop's stiffness grows like
    ``q_i^4``, DESIGN.md section 3).  The exponent ``p`` of
    ``time per step ~ (N + |E|)^p`` is fitted by least squares in log-log.
``work``
    Operations per agent-step of the reference implementation, counted by
    running it on arrays that count every ufunc (:func:`work_per_agent_step`):
    derived from the code on every run, never written by hand.  No roofline
    fraction is formed from it: see :func:`work` for why such a "bound" would
    not bound the kernel.

Every timing is repeated (``repeats``, at least 3) and the median reported,
with the individual values.  Ratios (speed-ups) come from timings taken side
by side in one run.  Nothing here asserts a speed.
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import math
import os
import platform
import resource
import statistics
import sys
import time
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from fuzzybct.errors import ScenarioError

__all__ = ["BenchProfile", "QUICK", "FULL", "TINY", "PeakRSS", "run_bench", "bench_table",
           "write_bench_json", "get_key", "load_peer", "peer_agreement", "throughput",
           "workload", "w2_peer", "w4", "scaling", "scaling_scenario", "accuracy_matched",
           "load_jax_peer", "work", "work_per_agent_step", "PARTS", "REQUIRED_KEYS"]

HORIZON = 20.0
"""Simulated seconds of the W workloads (the paper's figures)."""

DEFAULT_ACCURACY_DT = {"vehicles": ("euler-maruyama", 1e-5),
                       "numerical": ("euler-maruyama", 1e-5)}
"""Documented step sizes used when no convergence study result is found:
explicit EM at 1e-5 holds the funnel on ``vehicles`` (max |z| after T_s about
4e-4) and ``numerical`` (3.3e-3 against 3.25e-3 at 1e-6), DESIGN.md section 3."""

AGREEMENT_RTOL = 1e-9
"""Peer-vs-kernel tolerance (relative to each state component's largest
magnitude along the run).  Both sides evaluate the same formulas in a
different order (the kernel reads the fuzzy basis through the input mean with
one ``exp`` and a table of powers, takes ``cbrt(x*x)`` where the peer forms
``exp`` per rule and normalises, ...), so single evaluations differ by a few
ulp (about 1e-16 relative, tested at random states in tests/test_controller.py).
Over 2000 steps the stable loop at ``dt = 1e-5`` carries such differences
along with a growth of at most about 1e3 (measured: below 1e-12); 1e-9 keeps
a margin of that, while a wrong gain, index or noise column gives 1e-6 .. 1."""


# ---------------------------------------------------------------------------
# Profiles
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class BenchProfile:
    """Sizes of one benchmark run.

    Attributes
    ----------
    name : str
    repeats : int
        Repetitions of every timing (median reported); >= 3 except in the
        test-only ``TINY`` profile.
    seed : int
    max_agent_steps : float
        Largest ``paths * followers * steps`` of one timed W run; longer
        workloads run a shorter horizon and are extrapolated.
    max_paths : int or None
        Cap on the paths of a measured W run (None: the workload's own).
    throughput_paths : tuple of int
        Paths of the peer-vs-kernel throughput runs (one row each).
    throughput_steps_kernel, throughput_steps_peer, throughput_steps_jax : int
        Steps of those runs (kernel, NumPy peer, JAX peer).
    agree_seeds, agree_paths, agree_steps :
        The peer-vs-kernel trajectory comparison.
    w2_peer_steps : int
        Steps of the measured peer run on W2 (1000 paths).
    w4_candidates : tuple of (str, float)
        (method, dt) probed on ``vehicles-cooperative``.
    w4_probe_paths : int
        Paths of each W4 probe (before extrapolation to 256).
    w4_max_agent_steps : float
        Budget of each W4 probe.
    scaling_sizes : tuple of int
    scaling_steps : (int, int)
        Short and long horizon (steps) of every scaling size; memory is
        measured for both, time from the long one.
    """

    name: str
    repeats: int = 3
    seed: int = 0
    max_agent_steps: float = 1e8
    max_paths: int | None = None
    throughput_paths: tuple = (256, 1000)
    throughput_steps_kernel: int = 2000
    throughput_steps_peer: int = 200
    throughput_steps_jax: int = 1000
    agree_seeds: tuple = (0, 1, 2)
    agree_paths: int = 2
    agree_steps: int = 2000
    w2_peer_steps: int = 200
    w4_candidates: tuple = (("euler-maruyama", 1e-5), ("euler-maruyama", 1e-6),
                            ("euler-maruyama", 1e-7), ("trapezoidal", 1e-3))
    w4_probe_paths: int = 8
    w4_max_agent_steps: float = 5e7
    scaling_sizes: tuple = (16, 64, 256, 1024, 4096)
    scaling_steps: tuple = (200, 1000)


FULL = BenchProfile(name="full", max_agent_steps=math.inf, max_paths=None)
"""The workloads exactly as defined (hours on two cores: W2 alone is 8e9 agent-steps)."""

QUICK = BenchProfile(name="quick", max_agent_steps=1e6, max_paths=None,
                     throughput_paths=(256,), throughput_steps_kernel=400,
                     throughput_steps_peer=40, throughput_steps_jax=200,
                     agree_seeds=(0,), agree_steps=2000, w2_peer_steps=20,
                     w4_candidates=(("euler-maruyama", 1e-5), ("euler-maruyama", 1e-6),
                                    ("euler-maruyama", 1e-7), ("trapezoidal", 1e-3)),
                     w4_probe_paths=2, w4_max_agent_steps=5e5,
                     scaling_sizes=(16, 64, 256, 512), scaling_steps=(50, 200))
"""CI profile: about a minute and a half on two cores, compilation included."""

TINY = BenchProfile(name="tiny", repeats=1, max_agent_steps=2e4, max_paths=4,
                    throughput_paths=(4,), throughput_steps_kernel=20, throughput_steps_peer=5,
                    throughput_steps_jax=10, agree_seeds=(0,), agree_paths=1, agree_steps=50,
                    w2_peer_steps=3,
                    w4_candidates=(("euler-maruyama", 1e-5), ("trapezoidal", 1e-3)),
                    w4_probe_paths=1, w4_max_agent_steps=2e3, scaling_sizes=(8, 16, 32),
                    scaling_steps=(10, 20))
"""For the tests only: every code path, tiny sizes, one repeat (timings meaningless)."""

PROFILES = {"quick": QUICK, "full": FULL, "tiny": TINY}

PARTS = ("agreement", "throughput", "W1", "W2", "W2_peer", "W2_validated", "W3", "W4",
         "scaling", "work")
"""The parts of :func:`run_bench`, in the order they run (``W2_peer`` needs ``W2``)."""


# ---------------------------------------------------------------------------
# Helpers: timing, memory, the peer
# ---------------------------------------------------------------------------


def _median(values) -> float:
    return float(statistics.median(values))


def _status_kb(key: str) -> float | None:
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith(key + ":"):
                    return float(line.split()[1])
    except OSError:
        return None
    return None


class PeakRSS:
    """Peak resident set size of this process over a ``with`` block.

    On Linux the high-water mark ``VmHWM`` is reset at entry (writing ``5`` to
    ``/proc/self/clear_refs``) and read at exit, so the peak belongs to the
    block alone.  Where that is impossible the process-lifetime
    ``ru_maxrss`` is reported and :attr:`reset` is False.
    """

    def __enter__(self):
        self.reset = False
        try:
            with open("/proc/self/clear_refs", "w", encoding="ascii") as fh:
                fh.write("5")
            self.reset = True
        except OSError:
            pass
        self.rss_before_mb = (_status_kb("VmRSS") or 0.0) / 1024.0
        return self

    def __exit__(self, *exc):
        hwm = _status_kb("VmHWM") if self.reset else None
        if hwm is None:
            ru = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
            hwm = ru / 1024.0 if sys.platform == "darwin" else float(ru)
        self.peak_mb = hwm / 1024.0
        return False


def load_peer():
    """The NumPy peer (:mod:`fuzzybct._bench.peer_numpy`).

    Returns
    -------
    module
    """
    return importlib.import_module("fuzzybct._bench.peer_numpy")


def load_jax_peer():
    """Import the JAX peer (:mod:`fuzzybct._bench.peer_jax`), or say why it is unavailable.

    Returns
    -------
    (module or None, str or None)
        The module, or None and the reason (JAX not installed: the optional
        ``bench`` extra, ``pip install 'fuzzybct[bench]'``).
    """
    if importlib.util.find_spec("jax") is None:
        return None, "jax is not installed (optional extra: pip install 'fuzzybct[bench]')"
    try:
        return importlib.import_module("fuzzybct._bench.peer_jax"), None
    except ImportError as err:  # jax present but broken (e.g. jaxlib missing)
        sys.modules.pop("fuzzybct._bench.peer_jax", None)
        return None, f"jax could not be imported: {err}"


def _kernel_state(ds) -> np.ndarray:
    """The kernel's per-agent state blocks, shape (paths, time, N, 3n+2), for n = 2."""
    return np.concatenate([ds.x.values, ds.alpha_star.values, ds.eta.values,
                           ds.theta_hat.values[..., None], ds.vartheta_hat.values[..., None],
                           ds.phi_hat.values[..., None]], axis=-1)


def _finite(v) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


# ---------------------------------------------------------------------------
# Peer agreement
# ---------------------------------------------------------------------------


def _run_peer(which: str, sc, *, paths, seed, nsteps, dt, noise, dW=None):
    """One recorded peer run (every step), as a PeerResult."""
    if which == "numpy":
        return load_peer().simulate_peer(sc, paths=paths, seed=seed, nsteps=nsteps, dt=dt,
                                         noise_scale=noise, dW=dW)
    mod, why = load_jax_peer()
    if mod is None:
        raise ScenarioError(why, field="peer", value="jax")
    return mod.simulate_peer_jax(sc, paths=paths, seed=seed, nsteps=nsteps, dt=dt,
                                 noise_scale=noise, record=True, chunk_steps=nsteps, dW=dW)


def peer_agreement(cases=(("vehicles", 1.0), ("numerical", 0.1)), seeds=(0, 1, 2), *,
                   paths: int = 2, nsteps: int = 2000, dt: float = 1e-5,
                   peers=("numpy", "jax")) -> dict:
    """Run each peer and the kernel on the same Brownian increments and compare.

    All draw path ``p``'s increments from ``SeedSequence(seed).spawn(paths)[p]``
    with :func:`fuzzybct.integrators.brownian_increments` (one column per
    follower).  The kernel records every step (``record_every = dt``).

    Parameters
    ----------
    cases : sequence of (str, float)
        (built-in scenario, noise scale).
    seeds : sequence of int
    paths, nsteps : int
    dt : float
    peers : sequence of str
        ``"numpy"``, ``"jax"`` (skipped, with the reason, where JAX is absent).

    Returns
    -------
    dict
        Per peer (``numpy``, ``jax``): ``max_rel_dev`` (the largest, over cases,
        seeds, paths, steps, agents and state components, of ``|kernel - peer|``
        divided by that component's largest ``|kernel|`` along the run),
        ``max_rel_dev_u`` (the same for the commanded inputs), ``agree`` (both
        below ``rtol`` and no path stopped on one side only) and the per-case
        values, or ``available: false`` and ``reason``.  At the top: ``rtol``
        (:data:`AGREEMENT_RTOL`) and its reason, and, for compatibility, the
        NumPy peer's ``max_rel_dev``, ``max_rel_dev_u`` and ``agree``.
    """
    from fuzzybct.config import load_scenario
    from fuzzybct.simulation import simulate

    out = {"rtol": AGREEMENT_RTOL, "rtol_reason": AGREEMENT_RTOL_REASON, "paths": paths,
           "steps": nsteps, "dt": dt}
    runs = {}
    for name, noise in cases:
        sc = load_scenario(name)
        for seed in seeds:
            ds = simulate(sc, paths=paths, seed=seed, dt=dt, horizon=nsteps * dt,
                          record_every=dt, noise_scale=noise, progress=False, noise="pcg64")
            runs[(name, noise, seed)] = (sc, ds)
    for which in peers:
        if which == "jax":
            mod, why = load_jax_peer()
            if mod is None:
                out["jax"] = {"available": False, "reason": why, "agree": None}
                continue
        per_case = []
        worst = worst_u = 0.0
        same_stops = True
        for (name, noise, seed), (sc, ds) in runs.items():
            k = _kernel_state(ds)
            r = _run_peer(which, sc, paths=paths, seed=seed, nsteps=nsteps, dt=dt, noise=noise)
            dev = _rel_dev(k, r.state, axes=(1,))
            dev_u = _rel_dev(ds.u.values, r.u, axes=(1,))
            stops_k = (np.isfinite(ds.funnel_exit_time.values)
                       | np.isfinite(ds.diverged_time.values))
            stops_p = np.isfinite(r.stop_time)
            same = bool(np.array_equal(stops_k, stops_p))
            same_stops &= same
            worst = max(worst, dev)
            worst_u = max(worst_u, dev_u)
            per_case.append({"scenario": name, "noise_scale": noise, "seed": seed,
                             "max_rel_dev": dev, "max_rel_dev_u": dev_u,
                             "stopped_kernel": int(stops_k.sum()),
                             "stopped_peer": int(stops_p.sum()), "same_stops": same})
        out[which] = {"available": True, "max_rel_dev": worst, "max_rel_dev_u": worst_u,
                      "agree": bool(worst < AGREEMENT_RTOL and worst_u < AGREEMENT_RTOL
                                    and same_stops),
                      "cases": per_case}
    if "numpy" in out:
        for key in ("max_rel_dev", "max_rel_dev_u", "agree"):
            out[key] = out["numpy"][key]
    return out



AGREEMENT_RTOL_REASON = (
    "same formulas evaluated in a different order (fuzzy basis through the input mean with "
    "one exp vs exp per rule, cbrt vs pow, ...): ~1e-16 per evaluation, carried by the "
    "stable loop over 2000 steps with growth below ~1e3; a wrong gain or index gives 1e-6..1")


def _rel_dev(a, b, axes) -> float:
    """max |a - b| / max_along(|a|) with the normaliser taken per component over `axes`
    (and paths); NaN where both are NaN is ignored, NaN on one side only counts as inf."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    both_nan = np.isnan(a) & np.isnan(b)
    one_nan = np.isnan(a) ^ np.isnan(b)
    if one_nan.any():
        return math.inf
    scale = np.nanmax(np.abs(a), axis=(0,) + tuple(axes), keepdims=True)
    scale = np.where(scale > 0, scale, 1.0)
    d = np.where(both_nan, 0.0, np.abs(a - b)) / scale
    return float(np.max(d)) if d.size else 0.0


# ---------------------------------------------------------------------------
# Throughput: peer vs kernel
# ---------------------------------------------------------------------------


W2_VALIDATED = {"method": "sk-rock", "dt": 2.0 ** -13, "stages": 8,
                "source": "docs/results/stiff_convergence.md, section 'The explicit "
                          "stabilised scheme': 2.8 % in E max|z| after T_s against EM at "
                          "2^-20 s on the same trees (64 paths over 20 s), no path lost"}
"""The cheapest run of ``vehicles`` at the printed noise that the stiff convergence study
accepted (W2 with the best validated method)."""

EXPLICIT = ("euler-maruyama", "sk-rock")
"""The schemes of the explicit kernel (fixed steps, increments drawn in the kernel)."""


def _kernel_run(sc, *, paths, nsteps, dt, threads=None, method="euler-maruyama",
                noise_scale=None, seed=0, record_every=None, noise="pcg64", stages=None):
    """One simulate() call; returns (loop seconds, call seconds, dataset)."""
    from fuzzybct.simulation import simulate

    rec = record_every if record_every is not None else nsteps * dt
    c0 = _cpu_s()
    t0 = time.perf_counter()
    fixed = {} if method in EXPLICIT else {"adaptive": False}  # implicit: at dt
    if stages is not None:
        fixed["stages"] = int(stages)
    ds = simulate(sc, paths=paths, seed=seed, dt=dt, horizon=nsteps * dt, method=method,
                  noise_scale=noise_scale, record_every=rec, threads=threads, progress=False,
                  noise=noise, **fixed)
    call = time.perf_counter() - t0
    ds.attrs["bench_cpu_s"] = _cpu_s() - c0
    return float(ds.attrs["wall_time_s"]), call, ds


def _cpu_s() -> float:
    """CPU seconds of this process so far (all threads, user + system)."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def throughput(profile: BenchProfile, log: Callable[[str], None] = print) -> dict:
    """Agent-steps per second of the peers and of the kernel (1 and 2 threads).

    ``vehicles``, explicit EM, ``dt = 1e-5``, noise scale 1 (the scenario's),
    for each of ``profile.throughput_paths``.  Within one repetition the NumPy
    peer, the JAX peer, the kernel with one thread and with two are timed in
    turn, so that a change of the machine's load affects them alike.  The JAX
    chunk is compiled ahead (``compile_s``, not part of the timings).  The kernel
    runs twice per thread count: with ``noise="pcg64"`` (drawn in NumPy like the peers'
    draws), keys ``kernel_1thread`` and ``kernel_2threads``, and with the default
    ``noise="philox"`` (drawn inside the kernel), keys ``kernel_1thread_philox`` and
    ``kernel_2threads_philox``.

    Parameters
    ----------
    profile : BenchProfile
    log : callable
        Receives one line per repetition.

    Returns
    -------
    dict
        ``paths`` (the list) and ``by_paths[str(P)]`` with ``peer_numpy``,
        ``peer_jax``, ``kernel_1thread``, ``kernel_2threads`` (each with
        ``agent_steps_per_s``, the median over the repeats, ``per_core``,
        ``cpu_cores_used``, the repeats, paths and steps; ``peer_jax`` is
        ``available: false`` with the reason where JAX is absent) and
        ``ratios`` (medians of the per-repeat ratios).
    """
    import numba

    from fuzzybct.config import load_scenario

    peer = load_peer()
    jmod, jax_why = load_jax_peer()
    sc = load_scenario("vehicles")
    N = sc.n_agents
    dt = 1e-5
    two = min(2, numba.config.NUMBA_NUM_THREADS)
    pp = peer.NumpyPeer(sc)
    jp = jmod.JaxPeer(sc) if jmod is not None else None
    kernels = ("kernel_1thread", "kernel_2threads", "kernel_1thread_philox",
               "kernel_2threads_philox")
    steps = {"peer_numpy": profile.throughput_steps_peer, "peer_jax": profile.throughput_steps_jax,
             **{k: profile.throughput_steps_kernel for k in kernels}}
    threads = {"peer_numpy": 1, "peer_jax": 1, "kernel_1thread": 1, "kernel_2threads": two,
               "kernel_1thread_philox": 1, "kernel_2threads_philox": two}
    by_paths = {}
    for P in profile.throughput_paths:
        keys = ["peer_numpy"] + (["peer_jax"] if jp is not None else []) + list(kernels)
        rates = {k: [] for k in keys}
        cores = {k: [] for k in keys}
        compile_s = None
        if jp is not None:
            log(f"  compiling the JAX peer for {P} paths x {steps['peer_jax']} steps ...")
            compile_s = jp.compile(P, steps["peer_jax"], dt, record=False)
            log(f"    compiled in {compile_s:.2f} s")
        for rep in range(profile.repeats):
            c0, t0 = _cpu_s(), time.perf_counter()
            r = peer.simulate_peer(pp, paths=P, seed=profile.seed, nsteps=steps["peer_numpy"],
                                   dt=dt, noise_scale=1.0, record_every=steps["peer_numpy"])
            cores["peer_numpy"].append((_cpu_s() - c0) / (time.perf_counter() - t0))
            rates["peer_numpy"].append(P * N * steps["peer_numpy"] / r.wall_s)
            if jp is not None:
                c0, t0 = _cpu_s(), time.perf_counter()
                r = jmod.simulate_peer_jax(jp, paths=P, seed=profile.seed,
                                           nsteps=steps["peer_jax"], dt=dt, noise_scale=1.0,
                                           record=False, chunk_steps=steps["peer_jax"])
                cores["peer_jax"].append((_cpu_s() - c0) / (time.perf_counter() - t0))
                rates["peer_jax"].append(P * N * steps["peer_jax"] / r.wall_s)
            for key in kernels:
                t0 = time.perf_counter()
                loop, _, ds = _kernel_run(sc, paths=P, nsteps=steps[key], dt=dt,
                                          threads=threads[key], noise_scale=1.0,
                                          seed=profile.seed,
                                          noise="philox" if key.endswith("philox") else "pcg64")
                cores[key].append(ds.attrs["bench_cpu_s"] / (time.perf_counter() - t0))
                rates[key].append(P * N * steps[key] / loop)
            log(f"  {P} paths, repeat {rep + 1}/{profile.repeats}: "
                + ", ".join(f"{k} {rates[k][-1]:.3g}" for k in keys) + " agent-steps/s")
        row = {}
        for key in keys:
            per_core = [r / max(c, 1e-9) for r, c in zip(rates[key], cores[key])]
            row[key] = {"agent_steps_per_s": _median(rates[key]), "repeats": rates[key],
                        "per_core": _median(per_core), "per_core_repeats": per_core,
                        "cpu_cores_used": _median(cores[key]),
                        "paths": P, "agents": N, "steps": steps[key], "dt": dt,
                        "scenario": "vehicles", "method": "euler-maruyama",
                        "noise_scale": 1.0, "threads": threads[key],
                        "noise": ("philox" if key.endswith("philox") else
                                  ("pcg64" if key.startswith("kernel") else "numpy pcg64"))}
        if jp is None:
            row["peer_jax"] = {"available": False, "reason": jax_why}
        else:
            row["peer_jax"]["compile_s"] = compile_s
            row["peer_jax"]["xla_flags"] = os.environ.get("XLA_FLAGS", "")

        def ratio(a, b, field):
            if a not in rates or b not in rates:  # a peer not run (JAX absent)
                return None
            return _median([x / y for x, y in zip(row[a][field], row[b][field])])

        row["ratios"] = {
            "kernel_1thread_over_numpy_per_core": ratio("kernel_1thread", "peer_numpy",
                                                        "per_core_repeats"),
            "kernel_1thread_over_jax_per_core": ratio("kernel_1thread", "peer_jax",
                                                      "per_core_repeats"),
            "kernel_1thread_over_numpy_wall": ratio("kernel_1thread", "peer_numpy", "repeats"),
            "kernel_1thread_over_jax_wall": ratio("kernel_1thread", "peer_jax", "repeats"),
            "jax_over_numpy_per_core": ratio("peer_jax", "peer_numpy", "per_core_repeats"),
            "kernel_2threads_over_1thread_wall": ratio("kernel_2threads", "kernel_1thread",
                                                       "repeats"),
            "kernel_1thread_philox_over_numpy_per_core": ratio(
                "kernel_1thread_philox", "peer_numpy", "per_core_repeats"),
            "kernel_1thread_philox_over_jax_per_core": ratio(
                "kernel_1thread_philox", "peer_jax", "per_core_repeats"),
            "kernel_2threads_philox_over_1thread_wall": ratio(
                "kernel_2threads_philox", "kernel_1thread_philox", "repeats"),
            "philox_over_pcg64_1thread_wall": ratio("kernel_1thread_philox", "kernel_1thread",
                                                    "repeats"),
            "definition": "median over the repeats of the ratio of the two rates measured "
                          "in the same repeat; per_core = agent-steps/s divided by the CPU "
                          "cores the call kept busy (process CPU s / wall s)"}
        by_paths[str(P)] = row
    return {"paths": list(profile.throughput_paths), "by_paths": by_paths,
            "cpu_cores_used_note": "process CPU seconds / wall seconds of the call: below "
                                   "the thread count when the machine's other work holds "
                                   "the cores"}


# ---------------------------------------------------------------------------
# Accuracy-matched step sizes
# ---------------------------------------------------------------------------


def accuracy_matched(scenario: str, noise_scale: float, search_dirs=None,
                     step_cost: Callable[[str, float], float] | None = None) -> dict:
    """The method and ``dt`` a workload is run at.

    Looks for a result of :func:`fuzzybct.studies.convergence_study`
    (``*convergence*.nc`` anywhere under `search_dirs`, default ``docs/results`` of
    the working directory) whose ``summary`` names this scenario and
    noise scale and has a converged reference, then

    1. among the methods with a validated ``dt``, takes the one with the least
       cost per simulated second, ``step_cost(method, dt) / dt``;
    2. if the study validated no ``dt`` of its grid, takes explicit EM at
       ``2 ref_dt``, the reference check that the study found to agree with
       its reference (the largest step shown to match);

    and without such a result uses :data:`DEFAULT_ACCURACY_DT`.

    Parameters
    ----------
    scenario : str
    noise_scale : float
    search_dirs : sequence of Path, optional
        Folders searched for saved convergence results (default ``docs/results`` of
        the working directory; the package never reads its own source tree).
    step_cost : callable, optional
        Seconds per step of a method at a dt (measured by :func:`workload`);
        default: 1 for explicit EM, 8 for any other scheme (the drift-implicit
        step's cost, :mod:`fuzzybct.integrators`).

    Returns
    -------
    dict
        ``method``, ``dt``, ``source`` (how the choice was made).
    """
    if step_cost is None:
        def step_cost(m, dt):
            return 1.0 if m == "euler-maruyama" else 8.0
    dirs = search_dirs if search_dirs is not None else [Path.cwd() / "docs" / "results"]
    seen = set()
    fallback = None
    for d in dirs:
        d = Path(d)
        if not d.is_dir():
            continue
        for f in sorted(d.rglob("*convergence*.nc")):
            if f.resolve() in seen:
                continue
            seen.add(f.resolve())
            summ = _convergence_summary(f)
            if not summ or summ.get("scenario") != scenario:
                continue
            if not math.isclose(float(summ.get("noise_scale", -1)), noise_scale):
                continue
            if not summ.get("reference_converged"):
                continue
            name = f.relative_to(d).as_posix()
            valid = {m: v for m, v in (summ.get("validated_dt") or {}).items() if v}
            if valid:
                costs = {k: float(step_cost(k, float(v))) for k, v in valid.items()}
                m = min(valid, key=lambda k: costs[k] / float(valid[k]))
                return {"method": m, "dt": float(valid[m]),
                        "source": f"convergence study {name}: validated_dt {valid}, cost "
                                  f"per step {costs}, least cost per simulated second"}
            if fallback is None and summ.get("ref_dt"):
                dt2 = 2.0 * float(summ["ref_dt"])
                fallback = {"method": "euler-maruyama", "dt": dt2,
                            "source": f"convergence study {name}: no dt of its grid "
                                      f"validated (largest_acceptable_dt "
                                      f"{summ.get('largest_acceptable_dt')}); explicit EM at "
                                      f"2 ref_dt = {dt2:g}, the converged reference check, "
                                      f"is the largest step shown to match the reference"}
    if fallback is not None:
        return fallback
    m, dt = DEFAULT_ACCURACY_DT.get(scenario, ("euler-maruyama", 1e-5))
    return {"method": m, "dt": dt,
            "source": "documented default (no convergence study result for this scenario "
                      "and noise scale): explicit EM holds the funnel at dt = 1e-5 "
                      "(DESIGN.md section 3)"}


def _convergence_summary(path: Path) -> dict | None:
    try:
        import xarray as xr

        with xr.open_dataset(path) as ds:
            text = ds.attrs.get("summary")
        return json.loads(text) if text else None
    except Exception:  # noqa: BLE001 - an unreadable file is just not a study result
        return None


# ---------------------------------------------------------------------------
# W1 .. W3: a workload, measured or extrapolated
# ---------------------------------------------------------------------------


def _plan(paths: int, agents: int, steps: int, profile: BenchProfile, budget=None):
    """Paths and steps actually run for a workload of `paths` x `steps`."""
    budget = profile.max_agent_steps if budget is None else budget
    p = paths if profile.max_paths is None else min(paths, profile.max_paths)
    if p * agents * steps <= budget:
        return p, steps
    s = int(max(10, min(steps, budget // (p * agents))))
    return p, s


def workload(name: str, scenario: str, *, paths: int, noise_scale: float | None,
             profile: BenchProfile, record_samples: int = 200, memory: bool = False,
             log: Callable[[str], None] = print, choice: dict | None = None) -> dict:
    """Time one 20 s workload at its accuracy-matched method and dt.

    Parameters
    ----------
    name : str
        ``"W1"`` ...
    scenario : str
        Built-in scenario.
    paths : int
        Paths of the workload as defined.
    noise_scale : float or None
        None: the scenario's own.
    profile : BenchProfile
    record_samples : int
        The full run records ``record_samples + 1`` samples (``record_every =
        20 s / record_samples``).  A shortened run is timed with the full run's record
        stride (at most its own length), so that its time per step is the full run's;
        its memory (`memory`) is measured in one more run that records as many samples
        as the full run over its shorter horizon.  (Timed with that many samples, a
        quick profile's W2 recorded every step and ran 3.5x slower per step than the
        workload does.)
    memory : bool
        Also measure the peak resident memory of the call.
    log : callable
        Receives one line per repetition.
    choice : dict, optional
        ``method``, ``dt``, ``source`` and (``sk-rock``) ``stages`` to run at instead of
        :func:`accuracy_matched`'s choice (:data:`W2_VALIDATED`).

    Returns
    -------
    dict
    """
    from fuzzybct.config import load_scenario

    sc = load_scenario(scenario)
    noise = float(sc.noise_scale if noise_scale is None else noise_scale)

    def step_cost(method, dt):
        """Median seconds per step of one path over 500 steps (for the choice only)."""
        vals = [_kernel_run(sc, paths=1, nsteps=500, dt=dt, method=method, noise_scale=noise,
                            threads=1)[0] / 500 for _ in range(3)]
        return _median(vals)

    if choice is None:
        choice = accuracy_matched(scenario, noise, step_cost=step_cost)
    dt, method, stages = choice["dt"], choice["method"], choice.get("stages")
    # the explicit schemes with the increments drawn inside the kernel (the fastest
    # source; the implicit methods always read each path's Brownian tree)
    source = "philox" if method in EXPLICIT else "tree"
    steps = int(round(HORIZON / dt))
    N = sc.n_agents
    p_run, s_run = _plan(paths, N, steps, profile)
    exact = (p_run, s_run) == (paths, steps)
    stride_mem = max(1, s_run // record_samples)                # the full run's samples
    stride = min(max(1, steps // record_samples), s_run)        # the full run's stride
    rec = stride * dt
    loops, calls, rss, rss0 = [], [], [], []
    for rep in range(profile.repeats):
        # the same seed in every repeat: the repeats do the same work
        with PeakRSS() as mem:
            loop, call, ds = _kernel_run(sc, paths=p_run, nsteps=s_run, dt=dt, method=method,
                                         noise_scale=noise, seed=profile.seed,
                                         record_every=rec, noise=source, stages=stages)
        loops.append(loop)
        calls.append(call)
        rss.append(mem.peak_mb)
        rss0.append(mem.rss_before_mb)
        stop = np.fmin(ds.funnel_exit_time.values, ds.diverged_time.values)
        n_exit = int(np.isfinite(ds.funnel_exit_time.values).sum())
        n_div = int(np.isfinite(ds.diverged_time.values).sum())
        del ds
        log(f"  {name} repeat {rep + 1}/{profile.repeats}: {p_run} paths x {s_run} steps "
            f"in {loop:.3g} s (call {call:.3g} s)"
            + (f"; {n_exit} left the funnel, {n_div} diverged" if n_exit + n_div else ""))
    # path-steps actually taken (a path stops at its funnel exit or divergence)
    done = np.where(np.isfinite(stop), np.minimum(np.round(stop / dt), s_run), s_run)
    done_total = float(max(done.sum(), 1.0))
    factor = (paths * steps) / done_total
    loop_m, call_m = _median(loops), _median(calls)
    assembly = call_m - loop_m
    if stride_mem != stride:
        # as many samples as the full run over the shorter horizon: the full run's memory
        # and result assembly (packing, records, dataset)
        with PeakRSS() as mem:
            loop_f, call_f, _ = _kernel_run(sc, paths=p_run, nsteps=s_run, dt=dt,
                                            method=method, noise_scale=noise,
                                            seed=profile.seed, record_every=stride_mem * dt,
                                            noise=source, stages=stages)
        rss, rss0 = [mem.peak_mb], [mem.rss_before_mb]
        assembly = call_f - loop_f
    wall = call_m if exact else assembly + loop_m * factor
    out = {"scenario": scenario, "paths": paths, "horizon": HORIZON, "method": method,
           "dt": dt, "stages": stages, "noise_scale": noise, "noise": source,
           "accuracy_choice": choice["source"],
           "agents": N, "steps": steps, "wall_s": wall,
           "agent_steps_per_s": N * done_total / loop_m,
           "extrapolated": not exact, "seed": profile.seed,
           "paths_left_funnel": n_exit, "paths_diverged": n_div,
           "held_funnel_while_measured": n_exit + n_div == 0,
           "repeats_loop_s": loops, "repeats_call_s": calls,
           "record_every": HORIZON / record_samples}
    if not exact:
        out["wall_s_extrapolated_from"] = {
            "paths": p_run, "steps": s_run, "horizon": s_run * dt, "loop_s": loop_m,
            "call_s": call_m, "path_steps_done": done_total, "factor": factor,
            "rule": "wall = (call - loop) + loop * (paths * steps) / (path-steps done in the "
                    "measured run): the time-stepping loop scales linearly in path-steps "
                    "(it is timed recording at the full run's stride), the packing and "
                    "result assembly are kept as measured in a run that records as many "
                    "samples as the full one; every path is assumed to run the whole 20 s "
                    "(paths that leave the funnel earlier stop, so the real run is at most "
                    "this long)"}
    if memory:
        out["peak_rss_mb"] = _median(rss)
        out["peak_rss_repeats_mb"] = rss
        out["rss_before_call_mb"] = _median(rss0)
        out["peak_rss_increase_mb"] = _median(rss) - _median(rss0)
        out["peak_rss_note"] = ("peak resident memory of the process during the simulate() "
                                "call (VmHWM reset before it), the interpreter, numpy, "
                                "xarray and the compiled kernel included"
                                + ("" if p_run == paths else
                                   f"; measured with {p_run} paths, not {paths}"))
    return out


def w2_peer(profile: BenchProfile, w2: dict, log: Callable[[str], None] = print) -> dict:
    """The NumPy peer on W2 (1000 paths, 20 s) at explicit EM's stable ``dt = 1e-5``.

    Extrapolated: median seconds per step of a measured run with the same 1000
    paths (``profile.w2_peer_steps`` steps, increments drawn as in the kernel's
    driver) times the 2e6 steps of 20 s.

    Parameters
    ----------
    profile : BenchProfile
    w2 : dict
        The W2 result (for its paths).
    log : callable

    Returns
    -------
    dict
    """
    from fuzzybct.config import load_scenario

    peer = load_peer()
    sc = load_scenario("vehicles")
    dt = 1e-5
    P = w2["paths"] if profile.max_paths is None else min(w2["paths"], profile.max_paths)
    nsteps = profile.w2_peer_steps
    pp = peer.NumpyPeer(sc)
    walls = []
    for rep in range(profile.repeats):
        r = peer.simulate_peer(pp, paths=P, seed=profile.seed, nsteps=nsteps, dt=dt,
                               noise_scale=float(sc.noise_scale), record_every=nsteps)
        walls.append(r.wall_s)
        log(f"  W2_peer repeat {rep + 1}/{profile.repeats}: {P} paths x {nsteps} steps in "
            f"{r.wall_s:.3g} s")
    steps = int(round(HORIZON / dt))
    per_step = _median(walls) / nsteps
    est = per_step * steps * (w2["paths"] / P)
    return {"wall_s_estimated": est, "extrapolated": True, "method": "euler-maruyama",
            "dt": dt, "paths": w2["paths"], "horizon": HORIZON,
            "wall_s_extrapolated_from": {
                "paths": P, "steps": nsteps, "wall_s_median": _median(walls),
                "repeats_s": walls,
                "rule": f"median seconds per step of {P} paths x {nsteps} steps, times "
                        f"{steps} steps" + ("" if P == w2["paths"] else
                                            f" and {w2['paths']}/{P} paths")}}


# ---------------------------------------------------------------------------
# W4: the stiff cooperative case
# ---------------------------------------------------------------------------


def w4(profile: BenchProfile, log: Callable[[str], None] = print) -> dict:
    """``vehicles-cooperative``, 256 paths, 20 s: does it hold, at what dt, at what cost.

    Every candidate (method, dt) of the profile is probed with
    ``w4_probe_paths`` paths over the horizon that ``w4_max_agent_steps``
    allows (capped at 20 s); "held" means no path left the funnel or
    diverged over the probe.  The cost of the full workload (256 paths x 20 s)
    is extrapolated linearly from the probe.  The result names the cheapest
    explicit-EM candidate that held; the fixed-step trapezoidal one is reported, not chosen,
    since a convergence study against a fine explicit reference has not
    validated it on this scenario (it can damp a real instability, DESIGN.md
    section 3).

    Parameters
    ----------
    profile : BenchProfile
    log : callable

    Returns
    -------
    dict
    """
    from fuzzybct.config import load_scenario

    sc = load_scenario("vehicles-cooperative")
    N = sc.n_agents
    paths = 256
    rows = []
    for method, dt in profile.w4_candidates:
        steps_full = int(round(HORIZON / dt))
        p = min(profile.w4_probe_paths, paths)
        budget = min(profile.w4_max_agent_steps, profile.max_agent_steps)
        s = int(max(10, min(steps_full, budget // (p * N))))
        loops = []
        ds = None
        for rep in range(profile.repeats):
            loop, call, ds = _kernel_run(sc, paths=p, nsteps=s, dt=dt, method=method,
                                         seed=profile.seed, record_every=s * dt)
            loops.append(loop)
        ex = ds.funnel_exit_time.values
        dv = ds.diverged_time.values
        held = bool(np.all(np.isnan(ex)) and np.all(np.isnan(dv)))
        first_fail = np.nanmin(np.concatenate([ex, dv])) if not held else math.nan
        loop_m = _median(loops)
        # a path that stopped early did fewer steps: the rate is only meaningful if it held
        rate = p * N * s / loop_m if held else None
        est = (paths * N * steps_full / rate) if rate else None
        row = {"method": method, "dt": dt, "probe_paths": p, "probe_steps": s,
               "probe_horizon": s * dt, "held": held,
               "first_stop_time": _finite(first_fail),
               "paths_exited": int(np.isfinite(ex).sum()),
               "paths_diverged": int(np.isfinite(dv).sum()),
               "max_abs_u": _finite(np.nanmax(ds.max_abs_u.values)),
               "probe_loop_s": loop_m, "probe_repeats_s": loops,
               "agent_steps_per_s": rate, "wall_s_extrapolated": est,
               "validated_against_explicit_reference": method == "euler-maruyama"}
        rows.append(row)
        log(f"  W4 {method} dt={dt:g}: {'held' if held else 'stopped'} over "
            f"{s * dt:.3g} s ({p} paths)"
            + (f", first stop at {first_fail:.3g} s" if not held else "")
            + (f", 256 x 20 s would take {est:.3g} s" if est else ""))
    ok = [r for r in rows if r["held"] and r["validated_against_explicit_reference"]]
    best = min(ok, key=lambda r: r["wall_s_extrapolated"]) if ok else None
    stable_implicit = [r for r in rows if r["held"] and r["method"] == "trapezoidal"]
    out = {"scenario": "vehicles-cooperative", "paths": paths, "horizon": HORIZON,
           "noise_scale": float(sc.noise_scale), "candidates": rows,
           "holds": best is not None,
           "holds_meaning": "no path left the funnel or diverged over the probe horizon of "
                            "the chosen candidate (explicit EM only)",
           "method": best["method"] if best else None, "dt": best["dt"] if best else None,
           "probe_horizon": best["probe_horizon"] if best else None,
           "wall_s": best["wall_s_extrapolated"] if best else None,
           "extrapolated": bool(best and (best["probe_paths"] != paths
                                          or best["probe_steps"]
                                          != int(round(HORIZON / best["dt"])))),
           "implicit_held_at": [r["dt"] for r in stable_implicit],
           "note": "fixed-step trapezoidal 'holding' at large dt is stability, not accuracy: "
                   "it is not "
                   "chosen without a convergence study on this scenario (DESIGN.md section 3)"}
    if best is not None and out["extrapolated"]:
        out["wall_s_extrapolated_from"] = {
            "paths": best["probe_paths"], "steps": best["probe_steps"],
            "loop_s": best["probe_loop_s"],
            "rule": "loop seconds x (256 x steps of 20 s) / (probe paths x probe steps)"}
    return out


# ---------------------------------------------------------------------------
# Scaling with the graph size
# ---------------------------------------------------------------------------


def scaling_scenario(graph, *, horizon: float, dt: float = 1e-5,
                     record_every: float | None = None, template: str = "vehicles"):
    """A scenario on `graph` with the controller, agents and leader of `template`.

    The template's TOML is loaded, ``[graph]`` replaced by the graph's signed
    edges (``edges = [[i, m, a_im], ...]``, 1-based) and leader weights, and
    every follower starts at ``x_i(0) = [0.01 S_i, 0]`` (``S_i`` the gauge of
    Lemma 2): with ``y_r(0) = 0`` this gives ``z_i1(0) = 0.01 S_i |b_i|``,
    well inside ``sigma(0)``.  Noise is off.

    Parameters
    ----------
    graph : SignedDigraph
    horizon, dt : float
    record_every : float, optional
        Default: ``horizon / 2`` (three samples).
    template : str

    Returns
    -------
    Scenario
    """
    from fuzzybct.config import load_scenario, parse_scenario

    base = load_scenario(template)
    data = tomllib.loads(base.to_toml())
    indptr, indices, weights = graph.csr()
    edges = []
    for i in range(graph.n):
        for e in range(indptr[i], indptr[i + 1]):
            edges.append([i + 1, int(indices[e]) + 1, float(weights[e])])
    data["name"] = f"{template}-scaling-{graph.n}"
    data["description"] = f"{template} agents on a generated signed digraph (benchmark)"
    data["graph"] = {"leader": [float(v) for v in graph.leader], "edges": edges,
                     "label": "generated for the scaling benchmark"}
    gauge = np.asarray(graph.gauge, float)
    data["agents"]["x0"] = [[0.01 * float(s), 0.0] for s in gauge]
    data["simulation"] = {"horizon": float(horizon), "dt": float(dt), "noise_scale": 0.0,
                          "record_every": float(record_every if record_every else horizon / 2),
                          "method": "euler-maruyama"}
    return parse_scenario(data, source="<scaling benchmark>")


def _scaling_graph(kind: str, n: int, seed: int):
    import scipy.sparse as sp

    from fuzzybct.graph import SignedDigraph, random_balanced, ring_with_cuts

    if kind == "ring":
        return ring_with_cuts(n, cuts=(n // 4, (3 * n) // 4), leader_weight=1.0, leaders=(0,))
    g = random_balanced(n, avg_degree=3.0, seed=seed, leader_fraction=0.05)
    # rescale rows so that sum_m |a_im| <= 1 (signs and hence balance unchanged)
    A = g.adjacency_sparse().astype(float)
    rows = np.asarray(abs(A).sum(axis=1)).ravel()
    scale = 1.0 / np.maximum(rows, 1.0)
    A = sp.csr_array(sp.diags_array(scale) @ A)
    b = np.sign(g.leader) * np.minimum(np.abs(g.leader), 1.0)
    return SignedDigraph(A, b)


def _with_horizon(sc, horizon: float):
    """`sc` with another horizon and record interval, sharing its graph object (so that
    graph properties such as hbar are computed once); the scenario is unchanged otherwise."""
    import copy
    import dataclasses

    raw = copy.deepcopy(sc.raw)
    raw["simulation"]["horizon"] = float(horizon)
    raw["simulation"]["record_every"] = float(horizon / 2)
    return dataclasses.replace(sc, horizon=float(horizon), record_every=float(horizon / 2),
                               raw=raw)


def _scenario_run(sc, threads=None):
    """simulate() with the scenario's own settings (no re-parsing); (loop seconds, dataset)."""
    from fuzzybct.simulation import simulate

    ds = simulate(sc, paths=1, seed=0, threads=threads, progress=False)
    return float(ds.attrs["wall_time_s"]), ds


def scaling(profile: BenchProfile, log: Callable[[str], None] = print) -> dict:
    """Time per step and peak memory against the number of followers.

    For each graph kind (``ring``: directed ring with two antagonistic cuts,
    leader at follower 1; ``random``: sparse random balanced digraph) and size
    N: one path, one thread, noise 0, explicit EM at ``dt = 1e-5``, two
    horizons (``profile.scaling_steps``) each recording three samples.  The
    time per step is the median over the repeats of the long horizon's loop
    seconds divided by its steps; the peak resident memory of the process is
    taken during each horizon's call (VmHWM reset before it), so the two
    values show that memory does not grow with the number of steps (beyond
    the Brownian increments, drawn in chunks of at most 32 MB).

    Parameters
    ----------
    profile : BenchProfile
    log : callable

    Returns
    -------
    dict
        Per kind: rows (N, |E|, time per step, per agent-step, peak RSS for
        both horizons, whether every path held the funnel) and the fitted
        ``exponent`` of time per step against ``N + |E|``; ``exponent`` (the
        larger of the two).
    """
    short, long_ = profile.scaling_steps
    dt = 1e-5
    out = {"dt": dt, "paths": 1, "threads": 1, "steps": [short, long_], "kinds": {}}
    worst = -math.inf
    for kind in ("ring", "random"):
        rows = []
        for n in profile.scaling_sizes:
            g = _scaling_graph(kind, int(n), profile.seed)
            E = int(g.num_edges)
            sc_l = scaling_scenario(g, horizon=long_ * dt, dt=dt)
            sc_s = _with_horizon(sc_l, short * dt)
            _ = sc_l.graph.hbar  # shared by both; simulate() puts it in the attributes
            peaks = {}
            loops = []
            loops_short = []
            held = True
            for label, sc, steps in (("short", sc_s, short), ("long", sc_l, long_)):
                for rep in range(profile.repeats):
                    with PeakRSS() as mem:
                        loop, ds = _scenario_run(sc, threads=1)
                    held &= bool(np.isnan(ds.funnel_exit_time.values[0])
                                 and np.isnan(ds.diverged_time.values[0]))
                    del ds
                    peaks.setdefault(label, []).append(mem.peak_mb)
                    (loops if label == "long" else loops_short).append(loop)
            tps = _median(loops) / long_
            marginal = (_median(loops) - _median(loops_short)) / (long_ - short)
            row = {"N": int(n), "edges": E, "N_plus_E": int(n) + E, "time_per_step_s": tps,
                   "marginal_time_per_step_s": marginal,
                   "time_per_agent_step_s": tps / n, "repeats_loop_s": loops,
                   "peak_rss_mb_short": _median(peaks["short"]),
                   "peak_rss_mb_long": _median(peaks["long"]),
                   "rss_reset": mem.reset, "held": held}
            rows.append(row)
            log(f"  scaling {kind} N={n}: {tps * 1e6:.3g} us/step, peak RSS "
                f"{row['peak_rss_mb_short']:.0f} / {row['peak_rss_mb_long']:.0f} MB "
                f"({short} / {long_} steps){'' if held else ', FUNNEL NOT HELD'}")
        x = np.log([r["N_plus_E"] for r in rows])
        y = np.log([r["time_per_step_s"] for r in rows])
        p = float(np.polyfit(x, y, 1)[0]) if len(rows) >= 2 else math.nan
        ym = np.array([r["marginal_time_per_step_s"] for r in rows])
        pm = (float(np.polyfit(x, np.log(ym), 1)[0]) if len(rows) >= 2 and np.all(ym > 0)
              else math.nan)
        worst = max(worst, p)
        out["kinds"][kind] = {"rows": rows, "exponent": p, "exponent_marginal": pm,
                              "graph": ("ring_with_cuts(N, cuts=(N//4, 3N//4), leader_weight=1, "
                                        "leaders=(0,))" if kind == "ring" else
                                        "random_balanced(N, avg_degree=3, seed, "
                                        "leader_fraction=0.05), rows scaled to "
                                        "sum_m |a_im| <= 1, |b_i| <= 1")}
    out["exponent"] = worst
    out["exponent_fit"] = ("least squares of log(time per step of the long run) on "
                           "log(N + |E|) over the sizes; 'exponent' is the larger of the two "
                           "graph kinds.  'exponent_marginal' fits (t_long - t_short) / "
                           "(steps_long - steps_short) instead, which removes the cost paid "
                           "once per kernel call (allocating and zeroing the per-path "
                           "buffers); in a long run that cost recurs once per chunk of "
                           "about 32 MB of Brownian increments")
    return out


# ---------------------------------------------------------------------------
# Work per agent-step (counted from the reference implementation)
# ---------------------------------------------------------------------------

OPS = ("flop", "div", "sqrt", "exp", "log", "tan", "tanh", "cbrt", "sin", "cos", "normal")
"""Operation kinds of the counted work.  ``flop``: add, subtract, multiply, negate,
absolute value; divisions, square roots and the transcendental functions are counted
apart because their throughput differs by 10-100x; ``normal``: one standard normal."""

_UFUNC_KIND = {"add": "flop", "subtract": "flop", "multiply": "flop", "negative": "flop",
               "absolute": "flop", "square": "flop", "true_divide": "div", "divide": "div",
               "reciprocal": "div", "sqrt": "sqrt", "exp": "exp", "log": "log", "tan": "tan",
               "tanh": "tanh", "cbrt": "cbrt", "sin": "sin", "cos": "cos", "arctan": "tan",
               "power": "exp", "matmul": "flop"}
"""How a NumPy ufunc of the reference implementation is counted (``power``: as an exp
and a log would cost; ``arctan`` with the tangent; ``matmul``: a multiply and an add per
nonzero of the constant matrix, the sums over the neighbours that a sparse loop does;
comparisons, selects and ``sign`` are not counted)."""


def _matmul_ops(a, b) -> int:
    """Multiply-adds of ``a @ b`` counted on the nonzeros of the 2-D (constant) operand."""
    a = np.asarray(a)
    b = np.asarray(b)
    if b.ndim == 2:
        return 2 * int(np.count_nonzero(b)) * (a.size // max(a.shape[-1], 1))
    if a.ndim == 2:
        return 2 * int(np.count_nonzero(a)) * (b.size // max(b.shape[0], 1))
    return 2 * a.size


class _Counted(np.ndarray):
    """An array that counts the elements every ufunc applied to it produces."""

    counts: dict = {}

    def __array_ufunc__(self, ufunc, method, *inputs, out=None, **kw):
        args = [np.asarray(x) if isinstance(x, _Counted) else x for x in inputs]
        if out is not None:
            kw["out"] = tuple(np.asarray(o) if isinstance(o, _Counted) else o for o in out)
        res = getattr(ufunc, method)(*args, **kw)
        first = res[0] if isinstance(res, tuple) else res
        kind = _UFUNC_KIND.get(ufunc.__name__)
        if kind is not None:
            n = np.size(first)
            if ufunc.__name__ == "matmul":
                n = _matmul_ops(*args[:2])
            elif method == "reduce":  # a sum over an axis: one add per reduced element
                n = np.size(args[0]) - np.size(first)
            _Counted.counts[kind] = _Counted.counts.get(kind, 0) + n
        if isinstance(res, tuple):
            return tuple(np.asarray(r).view(_Counted) if isinstance(r, np.ndarray) else r
                         for r in res)
        return np.asarray(res).view(_Counted) if isinstance(res, np.ndarray) else res


def work_per_agent_step(scenario: str = "vehicles", paths: int = 16, steps: int = 3) -> dict:
    """Operations per agent-step, counted by running the NumPy reference implementation
    (:mod:`fuzzybct._bench.peer_numpy`, eqs. (9)-(34) and the Euler-Maruyama update) on
    arrays that count every ufunc they pass through.

    The count is taken from the code each time (it cannot go stale: change a formula
    of the peer and the count changes with it); it is the work of the closed loop as
    the reference evaluates it.  Per-step quantities shared by all paths and
    followers (the FTPF, the leader) are evaluated once per step by the reference and
    counted so.

    Parameters
    ----------
    scenario : str or Scenario
        A scenario the peer supports (order-2 followers, a built-in model).
    paths, steps : int
        Size of the counted run (the count is divided by paths x followers x steps).

    Returns
    -------
    dict
        Count per kind of :data:`OPS` (``normal``: the increments drawn per agent-step).
    """
    from fuzzybct.config import load_scenario

    peer = load_peer()
    sc = load_scenario(scenario) if isinstance(scenario, str) else scenario
    pp = peer.NumpyPeer(sc)
    N = pp.N
    S = pp.initial_state(paths).view(_Counted)
    dW = np.zeros((paths, steps, N))
    tb = pp.tables(0, steps, 1e-5)
    _Counted.counts = {}
    pp.run(S, dW, 1e-5, tables=tb)
    counts = dict(_Counted.counts)
    per = float(paths * N * steps)
    out = dict.fromkeys(OPS, 0.0)
    for k, v in counts.items():
        out[k] = v / per
    out["normal"] = 1.0  # one noise column per follower (R12)
    return out


WHY_NO_ROOFLINE = (
    "no roofline fraction: the counted work is the reference's, and the kernel does "
    "less of it (one exp per fuzzy input, the rules read from a table of its powers, "
    "where the reference takes one exp per rule and basis), so "
    "charging that work at any measured rate gives a time the kernel can beat: such a "
    "'bound' bounds nothing (an earlier version also charged each transcendental at "
    "the scalar libm rate, whereas the kernel's polynomial transcendentals vectorise, "
    "and reported a kernel at 1.95 of its 'bound').  A true bound needs the kernel's "
    "own operation count, which is not derived from its code yet")


def work(scenario: str = "vehicles") -> dict:
    """The counted work per agent-step of the reference, without a roofline fraction.

    See :data:`WHY_NO_ROOFLINE` for why no fraction of a bound is reported.

    Parameters
    ----------
    scenario : str

    Returns
    -------
    dict
        ``work_per_agent_step`` (:func:`work_per_agent_step`), ``work_source``,
        ``no_roofline_reason``.
    """
    return {"scenario": scenario, "work_per_agent_step": work_per_agent_step(scenario),
            "work_source": "counted from fuzzybct/_bench/peer_numpy.py by a ufunc-counting array "
                           "on every run (work_per_agent_step)",
            "no_roofline_reason": WHY_NO_ROOFLINE}


# ---------------------------------------------------------------------------
# The whole benchmark
# ---------------------------------------------------------------------------

REQUIRED_KEYS = (
    "throughput.by_paths", "W1.wall_s", "W2.wall_s", "W2.paths", "W2.method",
    "W2.dt", "W2.peak_rss_mb", "W2_peer.wall_s_estimated", "W2.speedup_vs_peer",
    "W3.wall_s", "W4.holds", "W4.candidates", "scaling.exponent",
    "work.work_per_agent_step", "peer_agreement.numpy.max_rel_dev", "W2_validated.wall_s",
    "W2_validated.speedup_vs_peer",
)
"""Dotted keys every complete result of :func:`run_bench` has (W4.wall_s/dt may be null if
no candidate held)."""


def _machine_info() -> dict:
    import numba

    info = {"cpu_count": os.cpu_count(), "numba_threads": numba.config.NUMBA_NUM_THREADS,
            "platform": platform.platform(), "python": platform.python_version(),
            "numpy": np.__version__, "numba": numba.__version__,
            "load_average_at_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as fh:
            for line in fh:
                if line.startswith("model name"):
                    info["cpu"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return info


def run_bench(profile: BenchProfile = QUICK, log: Callable[[str], None] = print,
              parts=PARTS) -> dict:
    """Run the parts of the benchmark and return the result as a JSON-ready dict.

    Parameters
    ----------
    profile : BenchProfile
        :data:`QUICK` (CI), :data:`FULL` (the workloads as defined) or a
        variant (``dataclasses.replace(FULL, max_agent_steps=...)``).
    log : callable
        Receives one line per finished measurement.
    parts : sequence of str
        Which of :data:`PARTS` to run (all by default; ``W2_peer`` needs ``W2``).

    Returns
    -------
    dict
        Keys ``peer_agreement``, ``throughput``, ``W1``, ``W2``, ``W2_peer``,
        ``W3``, ``W4``, ``scaling``, ``work`` (those run), ``machine``,
        ``profile``, ``parts``, ``goals``, ``total_s``; see the module docstring.

    Raises
    ------
    ScenarioError
        For repeats < 1, an unknown part, or W2_peer without W2.
    """
    if profile.repeats < 1:
        raise ScenarioError("must be >= 1", field="repeats", value=profile.repeats)
    parts = tuple(parts)
    for p in parts:
        if p not in PARTS:
            raise ScenarioError(f"must be one of {', '.join(PARTS)}", field="parts", value=p)
    if "W2_peer" in parts and "W2" not in parts:
        raise ScenarioError("W2_peer needs W2 (its paths and the speed-up)", field="parts",
                            value=",".join(parts))
    from fuzzybct.simulation import simulate

    t_start = time.perf_counter()
    res: dict = {"fuzzybct_bench": 2, "profile": asdict(profile), "machine": _machine_info(),
                 "parts": [p for p in PARTS if p in parts],
                 "kernel_note": "the kernel of the checkout this benchmark runs from"}
    log("compiling the kernel ...")
    t0 = time.perf_counter()
    simulate("vehicles", paths=1, horizon=1e-4, dt=1e-5, record_every=1e-4, progress=False)
    res["compile_s"] = time.perf_counter() - t0
    log(f"  compiled in {res['compile_s']:.1f} s")
    sections = {}

    def part(label, fn):
        if label not in parts:
            return
        log(f"{label} ...")
        t = time.perf_counter()
        res[label if label != "agreement" else "peer_agreement"] = fn()
        sections[label] = time.perf_counter() - t

    part("agreement", lambda: peer_agreement(
        seeds=profile.agree_seeds, paths=profile.agree_paths, nsteps=profile.agree_steps))
    if "peer_agreement" in res:
        pa = res["peer_agreement"]
        for which in ("numpy", "jax"):
            d = pa[which]
            if not d.get("available"):
                log(f"  {which} peer: not run ({d['reason']})")
            else:
                log(f"  {which} peer: max relative deviation {d['max_rel_dev']:.3g} (inputs "
                    f"{d['max_rel_dev_u']:.3g}), tolerance {AGREEMENT_RTOL:g}: "
                    + ("agrees" if d["agree"] else "DISAGREES"))
    part("throughput", lambda: throughput(profile, log))
    part("W1", lambda: workload("W1", "vehicles", paths=1, noise_scale=None, profile=profile,
                                log=log))
    part("W2", lambda: workload("W2", "vehicles", paths=1000, noise_scale=None,
                                profile=profile, memory=True, log=log))
    part("W2_peer", lambda: w2_peer(profile, res["W2"], log))
    if "W2_peer" in res:
        res["W2"]["speedup_vs_peer"] = res["W2_peer"]["wall_s_estimated"] / res["W2"]["wall_s"]
    part("W2_validated", lambda: workload("W2_validated", "vehicles", paths=1000,
                                          noise_scale=None, profile=profile, log=log,
                                          choice=W2_VALIDATED))
    if "W2_validated" in res and "W2_peer" in res:
        res["W2_validated"]["speedup_vs_peer"] = (res["W2_peer"]["wall_s_estimated"]
                                                  / res["W2_validated"]["wall_s"])
    part("W3", lambda: workload("W3", "numerical", paths=256, noise_scale=0.01,
                                profile=profile, log=log))
    part("W4", lambda: w4(profile, log))
    part("scaling", lambda: scaling(profile, log))
    part("work", lambda: work("vehicles"))
    res["section_s"] = sections
    res["goals"] = _goals(res)
    res["total_s"] = time.perf_counter() - t_start
    return res


def _goals(res: dict) -> dict:
    """The issue's goals that the parts run can decide (met or not, with the value)."""
    goals = {}
    tp = res.get("throughput", {}).get("by_paths", {})
    for P, row in tp.items():
        r = row["ratios"]
        # the in-kernel increments (the default, `_philox` keys), then NumPy's pcg64 ones
        # (keys without a tag in the results; `_pcg64` in the goals' names, which were
        # `kernel_ge_...` before the default changed)
        for tag, name in (("_philox", "_philox"), ("", "_pcg64")):
            v = r.get(f"kernel_1thread{tag}_over_numpy_per_core")
            if v is not None:
                goals[f"kernel{name}_ge_10x_numpy_per_core_{P}_paths"] = {
                    "target": 10.0, "value": v, "met": v >= 10.0}
            v = r.get(f"kernel_1thread{tag}_over_jax_per_core")
            if v is not None:
                goals[f"kernel{name}_ge_5x_jax_per_core_{P}_paths"] = {
                    "target": 5.0, "value": v, "met": v >= 5.0}
    if "1000" in tp:
        for tag, name in (("_philox", "_philox"), ("", "_pcg64")):
            v = tp["1000"]["ratios"].get(f"kernel_2threads{tag}_over_1thread_wall")
            if v is not None:
                goals[f"2threads{name}_ge_1.8x_1thread_1000_paths"] = {
                    "target": 1.8, "value": v, "met": v >= 1.8}
    for key, prefix in (("W2", ""), ("W2_validated", "W2_validated_")):
        w = res.get(key)
        if w is None:
            continue
        goals[f"{key}_wall_s_le_60"] = {"target": 60.0, "value": w["wall_s"],
                                        "met": w["wall_s"] <= 60.0,
                                        "extrapolated": w["extrapolated"]}
        if "speedup_vs_peer" in w:
            v = w["speedup_vs_peer"]
            goals[f"{prefix}speedup_vs_peer_ge_100"] = {"target": 100.0, "value": v,
                                                        "met": v >= 100.0}
    if "scaling" in res:
        v = res["scaling"]["exponent"]
        goals["scaling_exponent_le_1.05"] = {"target": 1.05, "value": v, "met": v <= 1.05}
    return goals


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def write_bench_json(result: dict, path) -> Path:
    """Write a :func:`run_bench` result as JSON (non-finite numbers as null), atomically.

    Parameters
    ----------
    result : dict
    path : str or Path

    Returns
    -------
    Path

    Raises
    ------
    ScenarioError
        If the file cannot be written.
    """
    from fuzzybct.io import _atomic_write

    p = Path(path)
    text = json.dumps(_jsonable(result), indent=2, sort_keys=False) + "\n"
    _atomic_write(p, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))
    return p


def get_key(result: dict, dotted: str):
    """``result["a"]["b"]`` for ``"a.b"`` (KeyError if absent).

    Parameters
    ----------
    result : dict
    dotted : str
        Keys joined by dots, e.g. ``"W2.wall_s"``.
    """
    cur = result
    for part in dotted.split("."):
        cur = cur[part]
    return cur


def bench_table(res: dict):
    """A rich table of the headline numbers of a :func:`run_bench` result.

    Parameters
    ----------
    res : dict
        From :func:`run_bench` (or its JSON, loaded).

    Returns
    -------
    rich.table.Table
    """
    from rich.table import Table

    def f(v, unit="", digits=3):
        if v is None:
            return "n/a"
        if isinstance(v, bool):
            return "yes" if v else "no"
        return f"{v:.{digits}g}{unit}"

    def ex(d):
        return " (extrapolated)" if d.get("extrapolated") else ""

    t = Table(title=f"fuzzybct bench ({res['profile']['name']} profile, "
                    f"{res['machine'].get('cpu_count')} cores)", show_header=True,
              header_style="bold")
    t.add_column("measurement")
    t.add_column("value", justify="right")
    t.add_column("conditions")
    pa = res.get("peer_agreement")
    if pa is not None:
        for which in ("numpy", "jax"):
            d = pa[which]
            if not d.get("available"):
                t.add_row(f"{which} peer vs kernel", "not run", d["reason"])
                continue
            t.add_row(f"{which} peer vs kernel, max rel. deviation",
                      f(d["max_rel_dev"]) + " / " + f(d["max_rel_dev_u"]),
                      f"state / inputs; {pa['steps']} steps, same increments, tolerance "
                      f"{pa['rtol']:g}: " + ("agree" if d["agree"] else "DISAGREE"))
    tp = res.get("throughput")
    if tp is not None:
        names = {"peer_numpy": "NumPy peer", "peer_jax": "JAX peer",
                 "kernel_1thread": "kernel, 1 thread, pcg64",
                 "kernel_2threads": "kernel, 2 threads, pcg64",
                 "kernel_1thread_philox": "kernel, 1 thread, philox (default)",
                 "kernel_2threads_philox": "kernel, 2 threads, philox (default)"}
        for P, row in tp["by_paths"].items():
            for key, label in names.items():
                if key not in row:  # a result written before the philox rows
                    continue
                d = row[key]
                if not d.get("available", True):
                    t.add_row(f"{label}, {P} paths", "not run", d["reason"])
                    continue
                extra = (f"; compile {d['compile_s']:.2f} s (apart)"
                         if d.get("compile_s") is not None else "")
                t.add_row(f"{label}, {P} paths: agent-steps/s (per core)",
                          f"{f(d['agent_steps_per_s'])} ({f(d['per_core'])})",
                          f"vehicles, EM dt=1e-5, {d['steps']} steps, "
                          f"{f(d['cpu_cores_used'], digits=2)} cores busy, median of "
                          f"{len(d['repeats'])}{extra}")
            r = row["ratios"]
            t.add_row(f"ratios, pcg64, {P} paths",
                      f"{f(r['kernel_1thread_over_numpy_per_core'])} / "
                      f"{f(r['kernel_1thread_over_jax_per_core'])} / "
                      f"{f(r['kernel_2threads_over_1thread_wall'])}",
                      "kernel/NumPy, kernel/JAX (1 thread, per core), 2 threads/1 thread "
                      "(wall); medians of same-repeat ratios")
            if r.get("kernel_1thread_philox_over_numpy_per_core") is not None:
                t.add_row(f"ratios, philox (default), {P} paths",
                          f"{f(r['kernel_1thread_philox_over_numpy_per_core'])} / "
                          f"{f(r['kernel_1thread_philox_over_jax_per_core'])} / "
                          f"{f(r['kernel_2threads_philox_over_1thread_wall'])}",
                          "the same with the increments drawn inside the kernel")
    for key in ("W1", "W2", "W2_validated", "W3"):
        if key not in res:
            continue
        d = res[key]
        t.add_row(f"{key} wall", f(d["wall_s"], " s") + ex(d),
                  f"{d['scenario']}, {d['paths']} paths, 20 s, {d['method']} dt={d['dt']:g}"
                  + (f" ({d['stages']} stages)" if d.get("stages") else "") + ", "
                  f"noise {d['noise_scale']:g}" + (f" ({d['noise']} increments)"
                                                   if d.get("noise") else ""))
    if "W2" in res:
        t.add_row("W2 peak RSS", f(res["W2"]["peak_rss_mb"], " MB"), "process, during simulate()")
    if "W2_peer" in res:
        t.add_row("W2_peer wall (estimated)", f(res["W2_peer"]["wall_s_estimated"], " s"),
                  "NumPy peer, EM dt=1e-5, from a measured shorter run")
        t.add_row("W2 speed-up vs peer", f(res["W2"]["speedup_vs_peer"], "x"), "side by side")
    if "speedup_vs_peer" in res.get("W2_validated", {}):
        t.add_row("W2_validated speed-up vs peer", f(res["W2_validated"]["speedup_vs_peer"], "x"),
                  "the peer at its stable dt = 1e-5")
    if "W4" in res:
        w = res["W4"]
        t.add_row("W4 holds / dt / wall",
                  f"{f(w['holds'])} / {f(w['dt'])} / {f(w['wall_s'], ' s')}" + ex(w),
                  "vehicles-cooperative, 256 paths, 20 s; explicit EM; fixed-step trapezoidal "
                  "held the funnel at dt " + (", ".join(f"{v:g}" for v in w["implicit_held_at"])
                                              or "none"))
    if "scaling" in res:
        sc = res["scaling"]
        t.add_row("scaling exponent", f(sc["exponent"]),
                  "time/step ~ (N+|E|)^p, "
                  + ", ".join(f"{k}: {v['exponent']:.3g}" for k, v in sc["kinds"].items()))
    if "work" in res:
        w = res["work"]["work_per_agent_step"]
        t.add_row("reference work / agent-step",
                  f"{w['flop']:.0f} flop + "
                  f"{sum(v for k, v in w.items() if k not in ('flop', 'normal')):.0f} other",
                  "counted from peer_numpy.py on this run; "
                  + ", ".join(f"{k} {v:.3g}" for k, v in w.items() if k != "flop" and v)
                  + "; no roofline fraction (see benchmarks/README.md)")
    for name, g in res["goals"].items():
        t.add_row(f"goal {name}", f(g["value"]), "met" if g["met"] else "NOT met")
    return t
