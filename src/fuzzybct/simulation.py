"""Closed-loop Monte Carlo simulation: the compiled kernel and its driver.

:func:`simulate` advances many independent sample paths of the whole network
(all followers of a path together, since they are coupled through the graph)
with a numba-compiled kernel, paths in parallel.  The Brownian increments of
path ``p`` come from its own generator, spawned from ``SeedSequence(seed)``,
so a result depends on ``(scenario, seed, paths, dt, method)`` only: not on the
number of threads, the chunk size or the machine's load.

Time is advanced in chunks; between chunks the driver draws the next
increments, updates the progress bar and checks for Ctrl-C, which ends the run
early with the finished part kept (``attrs["partial"] = 1``).  Only decimated
samples are stored (every ``record_every`` of simulated time), so memory grows
with ``horizon / record_every`` and the number of paths, never with the number
of steps.

Explicit Euler-Maruyama runs on the fixed-step lane loop
(:mod:`fuzzybct._kernel.loop`); the implicit schemes ``"trapezoidal"`` and
``"backward-euler"`` run on the adaptive/fixed-step lane loop
(:mod:`fuzzybct._kernel.loop_adaptive`), which reads each path's virtual Brownian
tree, ends its steps on the record times (where it also splits the run for the
progress bar and Ctrl-C) and returns the same dataset, with the step counts.
"""

from __future__ import annotations

import time as _time

import numba
import numpy as np
import xarray as xr

from fuzzybct import __version__, _preflight
from fuzzybct._kernel.layout import PackedArrays, pack_arrays
from fuzzybct._metadata import annotate
from fuzzybct.config import Scenario, load_scenario, record_times
from fuzzybct.controller import block_layout
from fuzzybct.errors import ScenarioError
from fuzzybct.integrators import IMPLICIT_METHODS, brownian_increments, method_id

__all__ = ["simulate", "closed_loop_rhs", "initial_state", "on_manifold", "DIVERGENCE_LIMIT"]

DIVERGENCE_LIMIT = 1e12
"""A path whose state exceeds this magnitude (or is not finite) is stopped as diverged."""

STATUS_OK, STATUS_EXIT, STATUS_SATURATED = 0, 1, 2


def closed_loop_rhs(scenario: Scenario, state, t: float, *, mu_clip: float = 1.0):
    """Evaluate the closed loop's drift and diffusion at one state (for tests).

    Parameters
    ----------
    scenario : Scenario
    state : ndarray, shape (n_state,)
        A path's state vector (blocks as in :func:`fuzzybct.controller.block_layout`).
    t : float
    mu_clip : float
        1 means no clipping of ``z / sigma``.

    Returns
    -------
    dict
        ``status`` (0 fine, 1 ``|z| >= sigma``, 2 a ratio was clipped, or a kernel
        status code 4/5), ``drift`` (n_state,), ``diffusion`` (n_state, n_noise),
        ``u`` and ``omega`` (n_act,), ``z`` and ``e_star`` (N,).
    """
    pk = pack_arrays(scenario)
    mod, m = _kernel_model(scenario, noise_scale=1.0, mu_clip=mu_clip)
    s = np.ascontiguousarray(state, dtype=float).reshape(-1, 1).copy()
    f = np.zeros((m.ns, 1))
    g = np.zeros((m.ns, m.rmax, 1))
    out = np.zeros((m.n_out, 1))
    st = np.zeros(1, np.int64)
    mod.rhs_once(m, np.array([float(t)]), s, f, g, out, st)
    N, M = m.N, m.M
    status = int(st[0])
    if status == 0 and out[2 * N + 2 * M, 0] != 0.0:
        status = STATUS_SATURATED
    full = np.zeros((pk.n_state, pk.n_noise))  # each agent's rows, in global noise columns
    for i in range(len(pk.orders)):
        o, n = pk.block_off[i], pk.orders[i]
        r0, r1 = pk.noise_off[i], pk.noise_off[i + 1]
        full[o:o + n, r0:r1] = g[o:o + n, :r1 - r0, 0]
    return {"status": status, "drift": f[:, 0].copy(), "diffusion": full,
            "u": out[2 * N:2 * N + M, 0].copy(), "omega": out[2 * N + M:2 * N + 2 * M, 0].copy(),
            "z": out[:N, 0].copy(), "e_star": out[N:2 * N, 0].copy()}


def _kernel_model(sc: Scenario, *, noise_scale: float, mu_clip: float):
    """The lane kernel's module for `sc` and its :class:`~fuzzybct._kernel.layout.KernelModel`."""
    from fuzzybct._kernel import compile as kcompile
    from fuzzybct._kernel import layout

    mod, ids = kcompile.kernel_for(sc)
    return mod, layout.pack(sc, noise_scale=noise_scale, mu_clip=mu_clip, dyn_ids=ids)


def initial_state(scenario: Scenario) -> np.ndarray:
    """A path's initial state vector, with ``alphastar(0) = alpha(0)`` (R10)."""
    pk = pack_arrays(scenario)
    return _initial_state(pk, scenario)


def _initial_state(pk: PackedArrays, sc: Scenario, standalone: bool = False) -> np.ndarray:
    """R10 on the scenario's start, through the explicit kernel (`standalone`: a small
    compiled function of its own, for the implicit loop; the same bits)."""
    from types import SimpleNamespace

    from fuzzybct._kernel.compile import compile_notice

    mod, m = _kernel_model(sc, noise_scale=1.0, mu_clip=1.0)
    s = np.ascontiguousarray(pk.s0, dtype=float).reshape(-1, 1).copy()
    with compile_notice(SimpleNamespace(run_chunk=mod._init_filters_nb) if standalone else mod):
        mod.init_filters(m, s, standalone=standalone)
    return s[:, 0].copy()


# ---------------------------------------------------------------------------
# Driver
# ---------------------------------------------------------------------------


def simulate(scenario, *, paths: int = 1, seed: int = 0, dt: float | None = None,
             horizon: float | None = None, noise_scale: float | None = None,
             method: str | None = None, record_every: float | None = None,
             on_funnel_exit: str = "stop", saturation_margin: float = 1e-6,
             brownian_substeps: int = 1, threads: int | None = None,
             progress: bool | None = None, ftpf: str | None = None,
             chunk_steps: int | None = None, rtol: float | None = None,
             atol: float | None = None, dt_min: float | None = None,
             dt_max: float | None = None, adaptive: bool | None = None,
             max_steps: float | None = None, first_path: int = 0,
             noise: str = "philox", stages: int | None = None) -> xr.Dataset:
    """Simulate the closed loop for many Monte Carlo paths.

    Parameters
    ----------
    scenario : str, Path or Scenario
        A built-in name, a TOML file or a loaded scenario.
    paths : int
        Number of independent sample paths.
    seed : int
        Root of ``numpy.random.SeedSequence``; path ``p`` uses
        ``SeedSequence(seed, spawn_key=(first_path + p,))``, which is
        ``SeedSequence(seed).spawn(n)[first_path + p]`` for any ``n``.
    noise : {"pcg64", "philox", "tree"}
        Source of the Brownian increments (explicit schemes).  ``"philox"`` (the
        default): drawn inside the kernel, ``sqrt(dt)`` times counter-based normals
        (Philox4x32-10 and a vectorised Box-Muller, :func:`fuzzybct._kernel.rng.grid_normals`)
        keyed by the path's ``SeedSequence``, the noise column and the step index: no
        serial draws in Python, the fastest source for fixed steps (results do not
        depend on threads, lanes or chunks).  ``"pcg64"``: drawn in NumPy from each
        path's ``PCG64`` generator and fed to the kernel, a different sample path for
        the same seed: the default before the switch, which earlier runs (such as
        the reproduction in ``docs/results``) were made with; the convergence study
        keeps it, and it is what the NumPy and JAX peers draw.  ``"tree"``: drawn
        inside the kernel from each path's virtual Brownian tree (counter-based normals
        keyed by the path's ``SeedSequence``), the path that runs at any step size or
        adaptive steps read; ``brownian_substeps`` must be 1.
        The implicit methods always read the tree (this option is for the explicit
        schemes, EM and ``"sk-rock"``).
    first_path : int
        Index of the first path (>= 0): a run of paths ``a .. b-1`` can be split into
        runs with ``first_path = a, a + k, ...`` that reproduce it path by path.
    dt, horizon, noise_scale, method, record_every : optional
        Override the scenario's ``[simulation]`` values.  ``method`` is one of
        :data:`fuzzybct.integrators.METHODS`.
    on_funnel_exit : {"stop", "saturate"}
        ``"stop"``: a path stops at its first step with ``|z_i1| >= sigma``
        (``funnel_exit_time``), later samples are NaN.  ``"saturate"``:
        ``|z / sigma|`` is clipped to ``1 - saturation_margin`` and the run goes
        on; ``saturation_events`` counts the clipped steps per path.
    saturation_margin : float
        See `on_funnel_exit`.
    brownian_substeps : int
        Each step's Brownian increment is the sum of this many finer increments
        (of step ``dt / brownian_substeps``), so that runs at different ``dt`` can
        share one Brownian path (convergence studies).
    threads : int, optional
        Number of numba threads (default: numba's default).
    progress : bool, optional
        Show a progress bar; default: when the run is expected to take more than
        about two seconds.
    ftpf : {"improved", "classic"}, optional
        Swap the funnel for the comparison FTPF (R2).
    rtol, atol, dt_min, dt_max, adaptive : optional
        The implicit methods (``"trapezoidal"``, ``"backward-euler"``): override the
        scenario's ``[simulation]`` tolerances of the local error estimate, step bounds
        and whether steps are adaptive (else fixed steps of ``dt``); fixed or adaptive,
        each step's Newton iteration stops at 0.01 of ``rtol``, ``atol``.  Their steps end
        exactly on the record times, fault onsets and ``T_s``; every path reads its own
        virtual Brownian tree (keys of ``SeedSequence(seed, spawn_key=(first_path + p,))``),
        so results do not depend on chunking, threads or ``first_path`` splits.  The
        dataset adds ``step_underflow_time``, ``accepted_steps``, ``rejected_steps`` per
        path and the attributes ``adaptive``, ``rtol``, ``atol``, ``dt_min``,
        ``dt_max``, ``accepted_steps``, ``rejected_steps``, ``rhs_evaluations``,
        ``jacobian_evaluations``, ``newton_iterations`` (totals).
    stages : int, optional
        Method ``"sk-rock"`` (the explicit stabilised scheme): Chebyshev stages per step,
        overriding ``[simulation] stages``.  Each step costs ``stages`` evaluations of the
        right-hand side and is stable for ``dt |lambda|`` up to about ``1.93 stages^2``
        (:func:`fuzzybct._kernel.schemes.sk_rock.stability_interval`); it runs in the
        explicit lane kernel and reads `noise` as explicit EM does.
    chunk_steps : int, optional
        Steps per kernel call (rounded to a multiple of the record stride);
        default: about 32 MB of Brownian increments.  Results do not depend on it.
    max_steps : float, optional
        Most agent-steps per path (``N x horizon / dt``); default
        :data:`fuzzybct._preflight.DEFAULT_MAX_STEPS` (1e9); ``math.inf`` lifts it.

    Returns
    -------
    xarray.Dataset
        Dimensions ``path``, ``time``, ``agent``, ``actuator``, ``state``,
        ``step``; variables ``y``, ``x``, ``y_r``, ``z``, ``sigma``, ``e_star``,
        ``u``, ``omega``, ``eta``, ``alpha_star``, ``theta_hat``,
        ``vartheta_hat``, ``phi_hat``, ``bipartite_error``, per path
        ``funnel_exit_time``, ``diverged_time``, ``saturation_events`` and the
        running statistics ``max_abs_z_after_settling``, ``max_abs_u``,
        ``iae_transient``, ``max_abs_x`` (per path and agent, over every step,
        not just the recorded ones).  Attributes record the scenario (TOML
        text), seed, method, dt, noise scale and package version.

    Raises
    ------
    ScenarioError
        For invalid options, and before anything is compiled for a request that
        cannot succeed (:func:`fuzzybct._preflight.preflight`: seed range, step
        count, memory estimate, numerically singular graph, non-finite user
        functions on the record grid or at x0).
    """
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    if any(v is not None for v in (dt, horizon, noise_scale, method, record_every, ftpf,
                                   rtol, atol, dt_min, dt_max, adaptive, stages)):
        sc = sc.replace(dt=dt, horizon=horizon, noise_scale=noise_scale, method=method,
                        record_every=record_every, ftpf=ftpf, rtol=rtol, atol=atol,
                        dt_min=dt_min, dt_max=dt_max, adaptive=adaptive, stages=stages)
    if int(paths) != paths or paths < 1:
        raise ScenarioError("must be an integer >= 1", field="paths", value=paths)
    if on_funnel_exit not in ("stop", "saturate"):
        raise ScenarioError("must be 'stop' or 'saturate'", field="on_funnel_exit",
                            value=on_funnel_exit)
    if not 0 < saturation_margin < 1:
        raise ScenarioError("must lie in (0, 1)", field="saturation_margin",
                            value=saturation_margin)
    if int(brownian_substeps) != brownian_substeps or brownian_substeps < 1:
        raise ScenarioError("must be an integer >= 1", field="brownian_substeps",
                            value=brownian_substeps)
    method_id(sc.method)
    implicit = sc.method in IMPLICIT_METHODS
    if implicit and brownian_substeps != 1:
        raise ScenarioError(f"the implicit method {sc.method!r} reads each path's Brownian "
                            "tree; brownian_substeps must be 1", field="brownian_substeps",
                            value=brownian_substeps)
    _preflight.preflight(sc, paths=paths, seed=seed, max_steps=max_steps,
                         brownian_substeps=brownian_substeps, warn=True)
    paths = int(paths)
    if int(first_path) != first_path or first_path < 0:
        raise ScenarioError("must be an integer >= 0", field="first_path", value=first_path)
    first_path = int(first_path)
    mu_clip = 1.0 - saturation_margin if on_funnel_exit == "saturate" else 1.0
    if noise not in NOISE_SOURCES:
        raise ScenarioError("must be one of " + ", ".join(map(repr, NOISE_SOURCES)),
                            field="noise", value=noise)
    if noise == "tree" and brownian_substeps != 1:
        raise ScenarioError("the Brownian tree needs brownian_substeps = 1", field="noise",
                            value=noise)
    if not implicit:
        return _simulate_lanes(sc, paths=paths, seed=seed, first_path=first_path, noise=noise,
                               mu_clip=mu_clip, on_funnel_exit=on_funnel_exit,
                               brownian_substeps=int(brownian_substeps), threads=threads,
                               progress=progress, chunk_steps=chunk_steps)
    return _simulate_implicit(sc, paths=paths, seed=seed, first_path=first_path,
                              mu_clip=mu_clip, on_funnel_exit=on_funnel_exit, threads=threads,
                              progress=progress)


NOISE_SOURCES = ("pcg64", "philox", "tree")
"""Sources of the Brownian increments of the explicit schemes (:func:`simulate`'s `noise`)."""


def _generators(seed, first_path, paths):
    """Path ``p``'s generator: ``PCG64(SeedSequence(seed, spawn_key=(first_path + p,)))``."""
    return [np.random.Generator(np.random.PCG64(np.random.SeedSequence(
        seed, spawn_key=(first_path + p,)))) for p in range(paths)]


def _draw_increments(dW, gens, nsteps, dim, dt, substeps):
    """:func:`~fuzzybct.integrators.brownian_increments` of every path into ``dW[:paths]``,
    the paths split over the kernel's threads (NumPy releases the GIL while it fills; each
    path's generator is used by one thread only, so the draws do not depend on the split).
    Drawn in one thread these were the serial part of a multi-threaded run (about 15 % of
    its loop time with one thread)."""
    paths = len(gens)
    workers = min(numba.get_num_threads(), max(1, paths // 16))
    if workers <= 1:
        brownian_increments(gens, nsteps, dim, dt, substeps, out=dW[:paths])
        return
    from concurrent.futures import ThreadPoolExecutor

    edges = np.linspace(0, paths, workers + 1).astype(int)

    def part(w):
        a, b = edges[w], edges[w + 1]
        brownian_increments(gens[a:b], nsteps, dim, dt, substeps, out=dW[a:b])

    with ThreadPoolExecutor(workers) as ex:
        list(ex.map(part, range(workers)))


LANES_MIN, LANES_MAX, LANES_MAX_IMPLICIT = 1, 512, 64
"""Bounds of the lanes per block of the kernel (contract section 1); the count within
them is :func:`_lanes_for`'s (results do not depend on it)."""

LANE_MULTIPLE = 8
"""Blocks of more lanes than this hold a multiple of it (8 doubles: one AVX-512 register,
a 64-byte row segment)."""


def _lanes_for(paths: int, cap: int = LANES_MAX) -> int:
    """Lanes per block for `paths` paths: as few blocks as `cap` allows, as many as the
    threads (and a multiple of them), the paths spread evenly over them, rounded up to a
    multiple of :data:`LANE_MULTIPLE`.

    Why (explicit EM, ``vehicles``, philox, one thread, ``benchmarks/lanes.py``;
    docs/kernel.md, "The fixed cost of a block-step"): every block-step has a cost that
    does not grow with its lanes (the loops' run-time alias checks and set-up, the calls'
    arguments), about 2.7 us here, so the rate grows with the block (two blocks of
    ``L``, medians of 3: 4.2e7 agent-steps/s at 64 lanes, 5.4e7 at 128, 6.1-6.4e7 from
    256 to 512) and falls beyond 512 (5.6e7 at 1024, the block no longer in L2).  1000
    paths: 2 blocks of 504 (1008 lanes computed), 6.2e7 against 5.8e7 as 4 blocks of 256
    or 2 of 512 (medians of 5).  The implicit steps keep at most 64 lanes (a lane's
    Newton iterations are paid by the whole block).
    """
    threads = max(1, numba.get_num_threads())
    paths = max(int(paths), 1)
    blocks = max(-(-paths // cap), min(threads, paths))
    blocks = -(-blocks // threads) * threads if blocks > threads else blocks
    L = max(LANES_MIN, -(-paths // blocks))
    if L > LANE_MULTIPLE:
        L = min(cap, -(-L // LANE_MULTIPLE) * LANE_MULTIPLE)
    return L


def _simulate_lanes(sc, *, paths, seed, first_path, mu_clip, on_funnel_exit,
                    brownian_substeps, threads, progress, chunk_steps, lanes=None,
                    increments=None, noise="philox"):
    """The driver of the lane kernel (explicit schemes of :mod:`fuzzybct._kernel`)."""
    from fuzzybct._kernel import registry, schemes  # noqa: F401 - registers the schemes
    from fuzzybct._kernel.status import DIVERGED, FUNNEL_EXIT

    scheme = registry.get_scheme(sc.method)
    pk = pack_arrays(sc)
    mod, m = _kernel_model(sc, noise_scale=float(sc.noise_scale), mu_clip=mu_clip)
    dt = sc.dt
    n_steps = int(round(sc.horizon / dt))
    rec_stride = max(1, int(round(sc.record_every / dt)))
    n_rec = n_steps // rec_stride + 1
    N, M, ns, R = sc.n_agents, pk.n_act, pk.n_state, pk.n_noise
    n_threads_before = numba.get_num_threads()
    if threads is not None:
        numba.set_num_threads(int(threads))  # before the lane count, which depends on it
    L = _lanes_for(paths) if lanes is None else int(lanes)
    nb = -(-paths // L)
    Pp = nb * L
    ws_shape = scheme.workspace(ns, m.rmax, R, L, int((3 * pk.orders + 2).max()))
    ws_rows = int(np.prod(ws_shape)) // L
    out_s = np.full((paths, n_rec, ns), np.nan)
    out_o = np.full((paths, n_rec, 2 * N + 2 * M), np.nan)
    s_init = _initial_state(pk, sc)
    S = np.empty((nb, ns, L))  # writable (a broadcast view would be read-only)
    S[:] = s_init[None, :, None]
    active = np.zeros((nb, L), np.int64)
    active.reshape(-1)[:paths] = 1
    status = np.zeros((nb, L), np.int64)
    stop_time = np.full((nb, L), np.nan)
    stop_agent = np.full((nb, L), -1, np.int64)
    sat = np.zeros((nb, L), np.int64)
    stats = np.zeros((nb, 4, N, L))
    stats[:, 0] = -1.0  # "no step after T_s yet": becomes NaN in the dataset
    count = np.zeros((nb, 4), np.int64)
    tree = noise == "tree" and increments is None
    grid = noise == "philox" and increments is None
    gens = (_generators(seed, first_path, paths)
            if (increments is None and not (tree or grid)) else None)
    keys = np.zeros((Pp, 2), np.uint64)
    if tree or grid:
        from fuzzybct._kernel.rng import path_keys
        keys[:paths] = path_keys(seed, first_path, first_path + paths)
    per_step = Pp * max(R, 1) * 8 * brownian_substeps
    chunk = max(rec_stride, (32 * 2 ** 20 // max(per_step, 1)) // rec_stride * rec_stride)
    chunk = min(chunk, max(rec_stride, 4_000_000 // (paths * N) // rec_stride * rec_stride))
    if chunk_steps is not None:
        chunk = max(rec_stride, int(chunk_steps) // rec_stride * rec_stride)
    chunk = min(chunk, max(rec_stride, (n_steps // rec_stride + 1) * rec_stride))
    partial = False
    _compile_lanes(mod, m, scheme.id, S, ws_rows)
    t_start = _time.perf_counter()
    bar = _Progress(n_steps, enabled=progress)
    # one buffer for every chunk's increments: a fresh np.zeros of 32 MB a chunk (1000
    # paths) made the system zero its pages again each time, 46 % of the samples of a
    # default-increment run of `vehicles` at 1000 paths; the padding lanes are zero
    rows_dw = Pp if not (tree or grid) else 1
    dw_buf = np.zeros(rows_dw * min(chunk, n_steps + 1) * max(R, 1))
    try:
        k0 = 0
        while k0 <= n_steps and active.any():
            nsteps = min(chunk, n_steps + 1 - k0)  # the last "step" only records t = horizon
            dW = dw_buf[:rows_dw * nsteps * max(R, 1)].reshape(rows_dw, nsteps, max(R, 1))
            dW[paths:] = 0.0  # (a shorter last chunk maps other elements to the padding)
            if tree or grid:
                pass
            elif increments is None:
                _draw_increments(dW, gens, nsteps, max(R, 1), dt, brownian_substeps)
            else:
                dW[:paths] = increments(k0, nsteps)
            nrec_chunk = (nsteps - 1) // rec_stride + 1
            rs = np.full((Pp, nrec_chunk, ns), np.nan)
            ro = np.full((Pp, nrec_chunk, 2 * N + 2 * M), np.nan)
            mod.run_chunk_threaded(numba.get_num_threads(), m, scheme.id, S, active, status,
                                   stop_time, stop_agent, sat, stats, count, k0, nsteps,
                                   n_steps, dt, dW, rec_stride, rs, ro, ws_rows,
                                   1 if tree else (2 if grid else 0), keys,
                                   int(brownian_substeps))
            r0 = k0 // rec_stride
            out_s[:, r0:r0 + nrec_chunk] = rs[:paths]
            out_o[:, r0:r0 + nrec_chunk] = ro[:paths]
            k0 += nsteps
            bar.update(min(k0, n_steps))
    except KeyboardInterrupt:
        partial = True
    finally:
        bar.close()
        if threads is not None:
            numba.set_num_threads(n_threads_before)
    wall = _time.perf_counter() - t_start
    times = record_times(n_rec, rec_stride, dt)  # k * stride * dt from integers
    st = status.reshape(-1)[:paths]
    tstop = stop_time.reshape(-1)[:paths]
    exit_t = np.where(st == FUNNEL_EXIT, tstop, np.nan)
    div_t = np.where(st == DIVERGED, tstop, np.nan)
    stats_p = stats.transpose(0, 3, 1, 2).reshape(Pp, 4, N)[:paths]
    ds = _to_dataset(sc, pk, times, out_s, out_o[..., :N], out_o[..., N:2 * N],
                     out_o[..., 2 * N:2 * N + M], out_o[..., 2 * N + M:], stats_p, exit_t,
                     div_t, sat.reshape(-1)[:paths].copy(), seed=seed, paths=paths,
                     method=scheme.name, partial=partial, wall=wall,
                     on_funnel_exit=on_funnel_exit, mu_clip=mu_clip,
                     brownian_substeps=brownian_substeps)
    _add_status(ds, st, tstop, stop_agent.reshape(-1)[:paths])
    ds.attrs["method"] = scheme.name
    ds.attrs["first_path"] = int(first_path)
    ds.attrs["noise"] = ("external" if increments is not None
                         else ("tree" if tree else ("philox" if grid else "pcg64")))
    ds.attrs["rhs_evaluations"] = int(count[:, 0].sum())
    if scheme.name == "sk-rock":
        ds.attrs["stages"] = int(m.stages)
    return annotate(ds)  # again: the status variables and their notes


def _add_status(ds, st, tstop, stop_agent):
    """The per-path status variables of the lane kernels (contract section 2)."""
    from fuzzybct._kernel.status import NAMES
    ds["status"] = (("path",), np.asarray(st).copy(), {
        "long_name": "path status (kernel contract section 2)",
        "flag_values": np.arange(len(NAMES)), "flag_meanings": " ".join(NAMES)})
    ds["stop_time"] = (("path",), np.asarray(tstop).copy(),
                       {"long_name": "time the path stopped (NaN: never)", "units": "s"})
    ds["stop_agent"] = (("path",), np.asarray(stop_agent).copy() + 1, {
        "long_name": "agent (1-based) concerned by the stop, 0: none"})


def rejects_on_error(sc, noise_scale: float) -> bool:
    """Whether an adaptive implicit run of `sc` rejects a step whose error estimate
    exceeds the tolerance: without noise, or when every agent's noise is additive
    (``[agents] additive_noise``; :mod:`fuzzybct._kernel.loop_adaptive` says why not with
    multiplicative noise).

    Parameters
    ----------
    sc : fuzzybct.config.Scenario
    noise_scale : float

    Returns
    -------
    bool
    """
    return bool(noise_scale == 0.0 or all(a.additive_noise for a in sc.agents))


def _adaptive_module(mod):
    """The implicit loop (:mod:`fuzzybct._kernel.loop_adaptive`) of the kernel package of
    `mod` (the built-in package or a generated one that calls the user's functions)."""
    import importlib

    return importlib.import_module(mod.__name__.rsplit(".", 1)[0] + ".loop_adaptive")


H0 = 1e-6
"""First trial step of an adaptive implicit run (s), clipped to ``[dt_min, dt_max]``."""


def _simulate_implicit(sc, *, paths, seed, first_path, mu_clip, on_funnel_exit, threads,
                       progress, lanes=None, chunk_records=None):
    """The driver of the implicit schemes (:mod:`fuzzybct._kernel.loop_adaptive`).

    Each path reads its own virtual Brownian tree; steps are adaptive (``sc.adaptive``)
    or fixed (``sc.dt``) and end exactly on the record times ``k record_every``, which
    are also where the run is split into kernel calls (for the progress bar and
    Ctrl-C): the steps, hence the results, do not depend on the split.
    """
    from types import SimpleNamespace

    from fuzzybct._kernel.compile import compile_notice
    from fuzzybct._kernel.rng import path_keys
    from fuzzybct._kernel.status import DIVERGED, FUNNEL_EXIT, STEP_UNDERFLOW

    pk = pack_arrays(sc)
    mod, m = _kernel_model(sc, noise_scale=float(sc.noise_scale), mu_clip=mu_clip)
    m = m._replace(rtol=float(sc.rtol), atol=float(sc.atol))
    la = _adaptive_module(mod)
    dt = sc.dt
    n_steps = int(round(sc.horizon / dt))
    rec_stride = max(1, int(round(sc.record_every / dt)))
    n_rec = n_steps // rec_stride + 1
    times = record_times(n_rec, rec_stride, dt)
    N, M = sc.n_agents, pk.n_act
    dt_max = float(sc.dt_max) if sc.dt_max is not None else float(sc.horizon)
    h0 = min(dt_max, max(float(sc.dt_min), H0))
    n_threads_before = numba.get_num_threads()
    if threads is not None:
        numba.set_num_threads(int(threads))
    L = _lanes_for(paths, LANES_MAX_IMPLICIT) if lanes is None else int(lanes)
    keys = path_keys(seed, first_path, first_path + paths)
    s_init = _initial_state(pk, sc, standalone=True)
    run = la.LaneRun(m, keys, s_init, sc.horizon, sc.method, adaptive=bool(sc.adaptive),
                     dt=dt, h0=h0, dt_min=float(sc.dt_min), dt_max=dt_max, lanes=L,
                     rec_t=times, reject_on_err=rejects_on_error(sc, m.noise_scale))
    # chunk ends: record times (breakpoints already), about 200 calls in all
    c = max(1, int(chunk_records) if chunk_records else n_rec // 200)
    ends = [float(v) for v in times[c::c] if v < sc.horizon] + [float(sc.horizon)]
    partial = False
    try:
        with compile_notice(SimpleNamespace(run_chunk=la.run_blocks)):
            run.advance(0.0)   # compiles; records t = 0 (what the first call does anyway)
        t_start = _time.perf_counter()
        bar = _Progress(len(ends), enabled=progress)
        try:
            for k, te in enumerate(ends):
                run.advance(te)
                bar.update(k + 1)
                if not run.ACT.any():
                    break
        except KeyboardInterrupt:
            partial = True
        finally:
            bar.close()
    finally:
        if threads is not None:
            numba.set_num_threads(n_threads_before)
    wall = _time.perf_counter() - t_start
    out_s = run.rec_s[:paths]
    out_o = run.rec_o[:paths]
    st = run.per_path("status")
    tstop = run.per_path("stop_time")
    ds = _to_dataset(sc, pk, times, out_s, out_o[..., :N], out_o[..., N:2 * N],
                     out_o[..., 2 * N:2 * N + M], out_o[..., 2 * N + M:],
                     run.stats_per_path(), np.where(st == FUNNEL_EXIT, tstop, np.nan),
                     np.where(st == DIVERGED, tstop, np.nan), run.per_path("sat"), seed=seed,
                     paths=paths, method=sc.method, partial=partial, wall=wall,
                     on_funnel_exit=on_funnel_exit, mu_clip=mu_clip, brownian_substeps=1)
    _add_status(ds, st, tstop, run.per_path("stop_agent"))
    ds["step_underflow_time"] = (("path",), np.where(st == STEP_UNDERFLOW, tstop, np.nan))
    nacc, nrej = run.per_path("nacc"), run.per_path("nrej")
    ds["accepted_steps"] = (("path",), nacc)
    ds["rejected_steps"] = (("path",), nrej)
    cnt = run.count.sum(axis=0)
    ds.attrs.update({
        "first_path": int(first_path), "noise": "tree", "adaptive": int(bool(sc.adaptive)),
        "rtol": float(sc.rtol), "atol": float(sc.atol), "dt_min": float(sc.dt_min),
        "dt_max": dt_max, "accepted_steps": int(nacc.sum()), "rejected_steps": int(nrej.sum()),
        # network-equivalent evaluations (a network evaluation is N block evaluations)
        "rhs_evaluations": int(round(cnt[0] / max(N, 1))),
        "rhs_block_evaluations": int(cnt[0]), "jacobian_evaluations": int(cnt[1]),
        "newton_iterations": int(cnt[2]), "lanes": int(L),
        # 1: a step with err > 1 was rejected (no noise, or additive noise), 0: err set
        # only the next step (multiplicative noise; fuzzybct._kernel.loop_adaptive)
        "rejects_on_error": int(run.reject_on_err)})
    return annotate(ds)


def _compile_lanes(mod, m, sid, S, ws_rows):
    """Compile (or load from the disk cache) the lane kernel with a zero-step call;
    say so with a spinner when it is not cached yet."""
    from fuzzybct._kernel.compile import compile_notice

    token = mod.scheme_token(sid)
    with compile_notice(mod, token):
        mod.run_chunk(m, token, *mod.empty_chunk_args(m, np.zeros((1,) + S.shape[1:]), ws_rows,
                                                      0))


class _Progress:
    """A rich progress bar that appears only for runs longer than about 2 s."""

    def __init__(self, total: int, enabled: bool | None):
        self.total = total
        self.enabled = enabled
        self.t0 = _time.perf_counter()
        self.bar = None
        self.task = None

    def update(self, done: int):
        if self.enabled is False:
            return
        if self.bar is None:
            elapsed = _time.perf_counter() - self.t0
            expected = elapsed / max(done, 1) * self.total
            if not (self.enabled or expected > 2.0):
                return
            from rich.progress import (BarColumn, Progress, TextColumn, TimeElapsedColumn,
                                       TimeRemainingColumn)

            self.bar = Progress(TextColumn("simulating"), BarColumn(),
                                TextColumn("{task.percentage:>5.1f} %"), TimeElapsedColumn(),
                                TimeRemainingColumn(), transient=False)
            self.bar.start()
            self.task = self.bar.add_task("sim", total=self.total)
        self.bar.update(self.task, completed=done)

    def close(self):
        if self.bar is not None:
            self.bar.stop()


def _to_dataset(sc, pk, times, out_s, out_z, out_es, out_u, out_om, stats, exit_t, div_t,
                sat, *, seed, paths, method, partial, wall, on_funnel_exit, mu_clip,
                brownian_substeps) -> xr.Dataset:
    N = sc.n_agents
    nmax = int(pk.orders.max())
    Mmax = max(a.n_actuators for a in sc.agents)
    P, T = out_s.shape[:2]
    stats = stats.copy()
    stats[:, 0][stats[:, 0] < 0] = np.nan
    x = np.full((P, T, N, nmax), np.nan)
    astar = np.full((P, T, N, nmax - 1), np.nan)
    eta = np.full((P, T, N, nmax), np.nan)
    th = np.empty((P, T, N))
    vth = np.empty((P, T, N))
    ph = np.empty((P, T, N))
    u = np.full((P, T, N, Mmax), np.nan)
    om = np.full((P, T, N, Mmax), np.nan)
    for i, a in enumerate(sc.agents):
        lay = block_layout(a.order)
        blk = out_s[:, :, pk.block_off[i]:pk.block_off[i + 1]]
        x[:, :, i, :a.order] = blk[:, :, lay["x"]]
        astar[:, :, i, :a.order - 1] = blk[:, :, lay["alpha_star"]]
        eta[:, :, i, :a.order] = blk[:, :, lay["eta"]]
        th[:, :, i] = blk[:, :, lay["theta_hat"]][..., 0]
        vth[:, :, i] = blk[:, :, lay["vartheta_hat"]][..., 0]
        ph[:, :, i] = blk[:, :, lay["phi_hat"]][..., 0]
        M = a.n_actuators
        u[:, :, i, :M] = out_u[:, :, pk.act_off[i]:pk.act_off[i] + M]
        om[:, :, i, :M] = out_om[:, :, pk.act_off[i]:pk.act_off[i] + M]
    y_r, _ = sc.leader(times)
    sigma = sc.performance(times)
    gauge = np.asarray(sc.graph.gauge, dtype=float)
    y = x[..., 0]
    dims3 = ("path", "time", "agent")
    ds = xr.Dataset(
        {
            "y": (dims3, y, {"long_name": "follower output y_i = x_i1", "units": "1"}),
            "x": (dims3 + ("state",), x, {"long_name": "follower state x_ij (eq. 9)"}),
            "y_r": (("time",), np.asarray(y_r, float), {"long_name": "leader output y_r"}),
            "z": (dims3, out_z, {"long_name": "bipartite consensus error z_i1 (eq. 11)"}),
            "sigma": (("time",), np.asarray(sigma, float),
                      {"long_name": f"performance function sigma(t): {sc.performance.label}"}),
            "e_star": (dims3, out_es, {"long_name": "transformed error e*_i1 (eq. 12)"}),
            "u": (dims3 + ("actuator",), u, {"long_name": "commanded actuator input u_ih (eq. 33)"}),
            "omega": (dims3 + ("actuator",), om,
                      {"long_name": "actuator output omega_ih (eq. 10)"}),
            "eta": (dims3 + ("step",), eta, {"long_name": "compensation signal eta_ij (eqs. 17, 23)"}),
            "alpha_star": (dims3 + ("filter",), astar,
                           {"long_name": "command-filter output alphastar_ij (R10)"}),
            "theta_hat": (dims3, th, {"long_name": "adaptive estimate Thetahat_i (eq. 34)"}),
            "vartheta_hat": (dims3, vth, {"long_name": "adaptive estimate varthetahat_i (eq. 34)"}),
            "phi_hat": (dims3, ph, {"long_name": "adaptive estimate phihat_i (eq. 34)"}),
            "bipartite_error": (dims3, y - gauge * np.asarray(y_r)[None, :, None],
                                {"long_name": "bipartite tracking error y_i - S_i y_r (eq. 40)"}),
            "funnel_exit_time": (("path",), exit_t,
                                 {"long_name": "first time |z_i1| >= sigma (NaN: never)",
                                  "units": "s"}),
            "diverged_time": (("path",), div_t,
                              {"long_name": "time the state became non-finite or > 1e12 "
                                            "(NaN: never)", "units": "s"}),
            "saturation_events": (("path",), sat,
                                  {"long_name": "steps with |z/sigma| clipped (policy saturate)"}),
            "max_abs_z_after_settling": (("path", "agent"), stats[:, 0],
                                         {"long_name": "max over steps t >= T_s of |z_i1|"}),
            "max_abs_u": (("path", "agent"), stats[:, 1],
                          {"long_name": "max over steps of |u_ih|"}),
            "iae_transient": (("path", "agent"), stats[:, 2],
                              {"long_name": "integral of |z_i1| over [0, T_s)"}),
            "max_abs_x": (("path", "agent"), stats[:, 3], {"long_name": "max over steps of |x_ij|"}),
        },
        coords={
            "path": np.arange(P), "time": ("time", times, {"units": "s"}),
            "agent": np.arange(1, N + 1), "actuator": np.arange(1, Mmax + 1),
            "state": np.arange(1, nmax + 1), "step": np.arange(1, nmax + 1),
            "filter": np.arange(1, nmax),
            "gauge": ("agent", gauge.astype(np.int64), {"long_name": "S_i of Lemma 2"}),
        },
        attrs={
            "title": f"fuzzybct simulation of scenario {sc.name!r}",
            "scenario": sc.name, "scenario_toml": sc.to_toml(), "reconstruction": sc.reconstruction,
            "last_step": sc.controller[0].last_step,
            "last_step_kappa": sc.controller[0].last_step_kappa,
            "seed": int(seed), "paths": int(paths), "method": method, "dt": float(sc.dt),
            "horizon": float(sc.horizon), "noise_scale": float(sc.noise_scale),
            "record_every": float(sc.record_every),
            "on_funnel_exit": on_funnel_exit, "mu_clip": float(mu_clip),
            "brownian_substeps": int(brownian_substeps),
            "performance": sc.performance.label, "settling_time": float(
                sc.performance.settling_time or 0.0),
            "sigma_inf": float(sc.performance.sigma_inf), "hbar": float(sc.graph.hbar),
            "fuzzybct_version": __version__, "partial": int(partial), "wall_time_s": float(wall),
            "Conventions": "CF-1.10",
        },
    )
    return annotate(ds)  # units, long names, equations (fuzzybct._metadata)


def on_manifold(scenario: Scenario, passes: int | None = None) -> Scenario:
    """Return the scenario with ``x_{i,j+1}(0) = alphastar_ij(0)`` for ``j = 1 .. n-1``.

    Starting on the virtual-control manifold (``zeta_ij(0) = 0`` for
    ``j >= 2``) avoids the explosive start-up of higher-order agents: with
    ``x_ij(0) = 0`` the cubic and quartic adaptive laws (34) see a huge
    ``zbar_in(0)``.  ``x_i1(0)`` is kept.  The virtual controls depend on the
    neighbours' states, so the assignment is repeated to a fixed point.

    Parameters
    ----------
    scenario : Scenario
    passes : int, optional
        Number of sweeps (default ``2 * max order``).

    Returns
    -------
    Scenario
    """
    import tomllib

    from fuzzybct.config import parse_scenario

    data = tomllib.loads(scenario.to_toml())
    x0 = [list(a.x0) for a in scenario.agents]
    nmax = max(a.order for a in scenario.agents)
    sc = scenario
    for _ in range(passes or 2 * nmax):
        s = initial_state(sc)
        pk = pack_arrays(sc)
        for i, a in enumerate(sc.agents):
            for j in range(1, a.order):
                x0[i][j] = float(s[pk.block_off[i] + a.order + j - 1])
        data["agents"]["x0"] = x0
        sc = parse_scenario(data, source=scenario.source)
    return sc


def warmup() -> None:
    """Compile (or load) the built-in kernel: the time loops (explicit EM, the explicit
    ``"sk-rock"``, each a kernel of its own, and the implicit loop), the initial filters
    and the one-point evaluation, with the spinner of
    :class:`fuzzybct._kernel.compile.compile_notice` (``fuzzybct warmup``)."""
    sc = load_scenario("vehicles")
    simulate(sc, paths=1, horizon=sc.dt, progress=False)
    simulate(sc, paths=1, horizon=sc.dt, method="sk-rock", progress=False)
    simulate(sc, paths=1, horizon=sc.dt, record_every=sc.dt, method="trapezoidal",
             progress=False)
    closed_loop_rhs(sc, initial_state(sc), 0.0)
