"""The lane kernel (paths innermost): trajectories against an independent NumPy
Euler-Maruyama loop on the oracle of eqs. (11)-(34), independence of lanes, blocks,
threads and path offsets, user functions through the cached generated kernel, and the
status codes of the kernel contract."""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

import fuzzybct.simulation as simmod
from fuzzybct.config import load_scenario, parse_scenario
from fuzzybct.integrators import brownian_increments
from fuzzybct.controller import block_layout
from fuzzybct._kernel.layout import pack_arrays
from fuzzybct.simulation import initial_state, on_manifold, simulate

sys.path.insert(0, str(Path(__file__).parent))
from test_controller import _mixed_scenario, oracle_network  # noqa: E402


def _oracle_filters(sc, s):
    """R10 on the oracle's own drift: ``alphastar_j(0) = alpha_j(0)``, step by step, each
    filter moved by ``tau_j`` times its drift until that drift is exactly 0.

    The oracle must start from its own filter values: at ``t = 0`` (``eta = 0``) the
    difference ``alphastar_1 - alpha_1`` alone decides ``sgn(eta_1)`` in eq. (17) after
    the first step (DESIGN.md section 4), so a start computed by the package's ``alpha``
    (one ulp off the oracle's) would couple the two sides through a sign."""
    pk = pack_arrays(sc)
    s = s.copy()
    for j in range(max(a.order for a in sc.agents) - 1):
        for _ in range(5):
            drift, _, _ = oracle_network(sc, s, 0.0)
            moved = False
            for i, a in enumerate(sc.agents):
                if j < a.order - 1:
                    r = pk.block_off[i] + block_layout(a.order)["alpha_star"].start + j
                    moved |= drift[r] != 0.0
                    s[r] += sc.controller[i].tau[j] * drift[r]
            if not moved:
                break
    return s


def _oracle_em(sc, paths, seed, n_steps, dt):
    """Euler-Maruyama in NumPy on the oracle drift, the kernel's diffusion rows, and the
    same increments as simulate(), from the oracle's own filter start (R10)."""
    pk = pack_arrays(sc)
    s0 = _oracle_filters(sc, initial_state(sc))
    gens = simmod._generators(seed, 0, paths)
    dW = brownian_increments(gens, n_steps, pk.n_noise, dt)
    out = np.empty((paths, n_steps + 1, pk.n_state))
    for p in range(paths):
        s = s0.copy()
        out[p, 0] = s
        for k in range(n_steps):
            t = k * dt
            drift, _, _ = oracle_network(sc, s, t)
            new = s + drift * dt
            for i, a in enumerate(sc.agents):
                o = pk.block_off[i]
                _, g = a.drift_diffusion(s[o:o + a.order])
                new[o:o + a.order] += sc.noise_scale * (
                    g @ dW[p, k, pk.noise_off[i]:pk.noise_off[i + 1]])
            s = new
            out[p, k + 1] = s
    return out


# not "vehicles": there eta_1(0) = 0 exactly and the first steps leave eta_1 within 1e-20
# of 0, so sgn(eta_1) in eq. (17) flips on a one-ulp difference of alpha_1 (DESIGN.md
# section 4) and two correct implementations part by 1e-6 after three steps.
@pytest.mark.parametrize("name", ["vehicles-antagonistic", "numerical", "mixed"])
def test_lane_kernel_follows_the_numpy_oracle_em(name):
    # the mixed network starts on the virtual-control manifold (its order-3 agents blow
    # up from x(0) = 0 at dt = 1e-5)
    sc = on_manifold(_mixed_scenario()) if name == "mixed" else load_scenario(name)
    # the antagonistic vehicles need dt = 1e-7 in their first microseconds (DESIGN.md 3)
    dt, n = (1e-7 if name == "vehicles-antagonistic" else 1e-5), 60
    sc = sc.replace(noise_scale=0.5)
    ds = simulate(sc, paths=2, seed=3, dt=dt, horizon=n * dt, record_every=dt, progress=False,
                  noise="pcg64")  # the oracle draws each path's NumPy PCG64 increments
    ref = _oracle_em(sc, 2, 3, n, dt)
    pk = pack_arrays(sc)
    for i, a in enumerate(sc.agents):
        got = ds.x.values[:, :, i, :a.order]
        want = ref[:, :, pk.block_off[i]:pk.block_off[i] + a.order]
        # rounding only: the oracle and the kernel order their sums differently, and the
        # loop is stiff (gains ~1e5), which amplifies a 1e-16 difference per step
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-11)
    assert np.all(ds.status.values == 0)


def test_blocks_lanes_threads_and_path_offsets_do_not_matter():
    sc = load_scenario("vehicles")
    kw = dict(seed=8, dt=1e-5, horizon=0.01, noise_scale=0.4, progress=False)
    a = simulate(sc, paths=5, **kw)
    b = simulate(sc, paths=2, first_path=3, threads=1, **kw)
    np.testing.assert_array_equal(a.x.values[3:], b.x.values)
    np.testing.assert_array_equal(a.max_abs_u.values[3:], b.max_abs_u.values)
    common = dict(paths=5, seed=8, first_path=0, mu_clip=1.0, on_funnel_exit="stop",
                  brownian_substeps=1, threads=None, progress=False, chunk_steps=None)
    scr = sc.replace(dt=1e-5, horizon=0.01, noise_scale=0.4)
    for lanes in (8, 32, 3, 24):  # (and lane counts that are not powers of two)
        c = simmod._simulate_lanes(scr, lanes=lanes, **common)
        np.testing.assert_array_equal(a.x.values, c.x.values)
        np.testing.assert_array_equal(a.iae_transient.values, c.iae_transient.values)


def test_the_lane_rule_takes_few_even_blocks_one_per_thread_at_least():
    import numba
    before = numba.get_num_threads()
    try:
        for threads in (1, 2):
            numba.set_num_threads(threads)
            for paths in (1, 2, 3, 7, 17, 100, 256, 1000, 1024, 1030, 4097):
                for cap in (simmod.LANES_MAX, simmod.LANES_MAX_IMPLICIT):
                    L = simmod._lanes_for(paths, cap)
                    blocks = -(-paths // L)
                    assert 1 <= L <= cap
                    assert L <= simmod.LANE_MULTIPLE or L % simmod.LANE_MULTIPLE == 0
                    assert blocks >= min(threads, paths)          # every thread a block
                    assert blocks * L - paths < simmod.LANE_MULTIPLE * blocks  # even spread
                    if threads == 1:
                        assert blocks == -(-paths // cap)         # as few as cap allows
        numba.set_num_threads(1)
        assert simmod._lanes_for(1000) == 504  # 2 blocks of 504, not 4 of 256
    finally:
        numba.set_num_threads(before)


def test_thread_count_splits_blocks_and_draws_bit_identically():
    # one thread: one block of 48 lanes and the draws in this thread; two threads: two
    # blocks of 24 run by two threads, the paths' draws split over two threads too
    sc = load_scenario("vehicles")
    kw = dict(seed=5, dt=1e-5, horizon=0.002, noise_scale=0.4, progress=False)
    a = simulate(sc, paths=48, threads=1, **kw)
    b = simulate(sc, paths=48, threads=2, **kw)
    np.testing.assert_array_equal(a.x.values, b.x.values)
    np.testing.assert_array_equal(a.u.values, b.u.values)
    np.testing.assert_array_equal(a.max_abs_u.values, b.max_abs_u.values)
    np.testing.assert_array_equal(a.iae_transient.values, b.iae_transient.values)
    gens = simmod._generators(5, 0, 40)
    want = brownian_increments(simmod._generators(5, 0, 40), 7, 3, 1e-5)
    got = np.zeros((48, 7, 3))
    import numba
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(2)
        simmod._draw_increments(got, gens, 7, 3, 1e-5, 1)
    finally:
        numba.set_num_threads(before)
    np.testing.assert_array_equal(got[:40], want)
    assert np.all(got[40:] == 0.0)


def test_initial_filters_through_the_time_loop_equal_the_standalone_function():
    # R10 runs inside run_chunk (no compiled layer of its own) for the explicit loop and in
    # a small function of its own for the implicit loop: the same start, bit for bit, and
    # the filters land on alpha_j(0) (drift exactly 0 after R10)
    from fuzzybct._kernel import loop
    from fuzzybct.simulation import _kernel_model

    for sc in (load_scenario("numerical"), _mixed_scenario()):
        pk = pack_arrays(sc)
        _, m = _kernel_model(sc, noise_scale=1.0, mu_clip=1.0)
        s0 = np.ascontiguousarray(np.repeat(pk.s0.reshape(-1, 1), 3, 1), dtype=float)
        s0[0] += np.array([0.0, 0.1, -0.2])  # three lanes, three starts
        a, b = s0.copy(), s0.copy()
        loop.init_filters(m, a)
        loop.init_filters(m, b, standalone=True)
        assert np.array_equal(a, b)
        assert not np.array_equal(a, s0)
        f = np.zeros((a.shape[0], 3))
        g = np.zeros((a.shape[0], m.rmax, 3))
        out = np.zeros((m.n_out, 3))
        loop.rhs_once(m, np.zeros(3), a, f, g, out, np.zeros(3, np.int64))
        for i, ag in enumerate(sc.agents):
            rows = pk.block_off[i] + block_layout(ag.order)["alpha_star"].start + np.arange(
                ag.order - 1)
            assert np.all(f[rows] == 0.0)


def test_first_path_is_the_spawned_child():
    seq = np.random.SeedSequence(17)
    kids = seq.spawn(6)
    for p in (0, 4):
        ours = np.random.SeedSequence(17, spawn_key=(p,))
        np.testing.assert_array_equal(ours.generate_state(4), kids[p].generate_state(4))
    with pytest.raises(ValueError, match="first_path"):
        simulate("vehicles", first_path=-1, horizon=0.001)


def _user_scenario(bad_agent=None):
    """vehicles with both its dynamics and its leader given as user functions (one
    generated kernel serves every run below)."""
    d = tomllib.loads(load_scenario("vehicles").to_toml())
    n = len(d["agents"]["x0"])
    d["agents"]["model"] = "user_models:vehicle_copy"
    d["agents"]["order"] = 2
    d["agents"]["noise_dim"] = 1
    d["agents"]["params"] = [[0.5, 0.5, 0.02, 10.0, 0.1, 1.0 if i == bad_agent else 0.0]
                             for i in range(n)]
    d["leader_signal"] = {"kind": "function", "function": "user_models:nan_after_20ms"}
    return parse_scenario(d)


@pytest.mark.slow  # compiles a generated kernel (1-3 min); test_simulation's funnel-exit
# test covers a generated kernel (a user leader) in the default suite
def test_user_functions_run_in_the_generated_kernel_and_statuses_4_5(monkeypatch):
    # the pre-checks (tests/test_preflight.py) refuse these scenarios before compiling;
    # switched off here so that the kernel's own statuses 4 and 5 (its second line of
    # defence, for values off the record grid) are exercised
    monkeypatch.setattr(simmod._preflight, "preflight", lambda *a, **k: None)
    kw = dict(paths=2, seed=2, dt=1e-5, noise_scale=0.3, progress=False)
    # before 20 ms the user copies give the built-in trajectories (same arithmetic)
    ref = simulate(load_scenario("vehicles"), horizon=0.015, **kw)
    good = simulate(_user_scenario(), horizon=0.015, **kw)
    np.testing.assert_array_equal(good.x.values, ref.x.values)
    assert np.all(good.status.values == 0)
    # status 5: a non-finite f of agent 3's dynamics stops the path at t = 0
    bad = simulate(_user_scenario(bad_agent=2), horizon=0.03, **kw)
    assert np.all(bad.status.values == 5) and np.all(bad.stop_time.values == 0.0)
    assert np.all(bad.stop_agent.values == 3)
    # status 4: the non-finite leader stops the path at the first step with t >= 0.02 s
    lead = simulate(_user_scenario(), horizon=0.03, **kw)
    assert np.all(lead.status.values == 4)
    np.testing.assert_allclose(lead.stop_time.values, 0.02, atol=1e-12)
    assert np.all(np.isnan(lead.funnel_exit_time.values))
    assert np.all(np.isnan(lead.x.values[:, -1]))  # nothing recorded after the stop


def test_fast_transcendentals_match_libm():
    sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
    from fastmath_accuracy import _eval, cases

    for name, which, ref, label, x in cases(n=20_000, seed=5):
        out = np.empty_like(x)
        _eval(which, x, out)
        rel = np.abs(out - ref(x)) / np.abs(ref(x))
        # a few ulps: the polynomials are truncated near 1e-17; what is left is rounding
        # in their evaluation (2.2e-16 is one ulp of 1)
        assert rel.max() < 2e-15, (name, label, rel.max())
    for fn in (1, 2, 3, 4):  # NaN stays NaN (a non-finite state must still be detected)
        out = np.empty(1)
        _eval(fn, np.array([np.nan]), out)
        assert np.isnan(out[0])


@pytest.mark.parametrize("model", ["numerical", "chain"])
def test_model_lanes_match_the_scalar_models_past_the_fast_sine_range(model):
    """The lane versions of the models with a sine (`fsin`, libm beyond `FSIN_LIMIT` and for
    non-finite arguments) against the scalar model functions (NumPy's sine), lane by lane."""
    from fuzzybct import agents
    from fuzzybct._kernel.fastmath import FSIN_LIMIT
    from fuzzybct._kernel.models import BUILTIN_IDS, dynamics_lanes

    rng = np.random.default_rng(4)
    n, L = (2, 37) if model == "numerical" else (3, 37)
    x = rng.uniform(-3.0, 3.0, (n, L))
    far = [5, 9, 11, 20]            # lanes where libm must take over
    x[0, 5] = 1e12                  # far beyond the fast range (where `fsin` is wrong)
    x[1, 9] = 1e12 / 3.0            # numerical: p4 x_1 x_2 beyond it; chain: x_2
    x[0, 11] = np.nan
    x[n - 1, 20] = -np.inf
    assert abs(x[1, 9] * x[0, 9] * 6.0) > FSIN_LIMIT
    p = (np.array([0.2, 0.2, 0.2, 0.2, 6.0]) if model == "numerical"
         else np.array([0.3, -0.1, 0.5]))
    f = np.empty((n, L))
    g = np.empty((n, 1, L))
    dynamics_lanes(BUILTIN_IDS[model], x, p, f, g, np.empty(n), np.empty(n), np.empty((n, 1)))
    scalar = agents.numerical_dynamics if model == "numerical" else agents.chain_dynamics
    for lane in range(L):
        fs, gs = np.empty(n), np.empty((n, 1))
        scalar(x[:, lane].copy(), p, fs, gs)
        if lane in far:  # libm's own value there
            np.testing.assert_array_equal(f[:, lane], fs)
            np.testing.assert_array_equal(g[:, 0, lane], gs[:, 0])
        else:            # within the fast sine's few ulps
            np.testing.assert_allclose(f[:, lane], fs, rtol=1e-15, atol=1e-300)
            np.testing.assert_allclose(g[:, 0, lane], gs[:, 0], rtol=1e-15, atol=1e-300)


_INC_SC = load_scenario("numerical").replace(dt=1e-5, horizon=0.004, noise_scale=0.5)
_INC_KW = dict(paths=3, seed=9, progress=False)
_INC_COMMON = dict(seed=9, first_path=0, mu_clip=1.0, on_funnel_exit="stop",
                   brownian_substeps=1, threads=None, progress=False, chunk_steps=None)


def _in_kernel_increments_run(noise, reference):
    """`simulate` with `noise` drawn in the kernel: the same states as the run fed the
    `reference(k0, nsteps) -> (3, nsteps, R)` increments, and independent of threads,
    chunks and the path offset.  Returns the first run."""
    a = simulate(_INC_SC, noise=noise, **_INC_KW)
    b = simmod._simulate_lanes(_INC_SC, paths=3, increments=reference, **_INC_COMMON)
    np.testing.assert_array_equal(a.x.values, b.x.values)
    c = simulate(_INC_SC, noise=noise, threads=1, chunk_steps=100,
                 **{**_INC_KW, "paths": 2}, first_path=1)
    np.testing.assert_array_equal(a.x.values[1:], c.x.values)
    other = "pcg64" if noise != "pcg64" else "philox"
    assert not np.array_equal(a.x.values, simulate(_INC_SC, noise=other, **_INC_KW).x.values)
    return a


def test_in_kernel_tree_increments_are_the_trees_grid_increments():
    from fuzzybct._kernel.brownian import grid_increments, new_walker, walker_init
    from fuzzybct._kernel.rng import path_keys

    keys = path_keys(9, 0, 3)
    R = pack_arrays(_INC_SC).n_noise

    def tree_increments(k0, nsteps):
        w = new_walker(R, 3)
        walker_init(keys, *w)
        out = np.zeros((nsteps, R, 3))
        grid_increments(keys, k0, _INC_SC.dt, *w, out)
        return out.transpose(2, 0, 1)

    _in_kernel_increments_run("tree", tree_increments)


def test_in_kernel_philox_increments_are_sqrt_dt_times_the_grid_normals():
    from fuzzybct._kernel.rng import grid_normals, path_keys

    keys = path_keys(9, 0, 3)
    R = pack_arrays(_INC_SC).n_noise

    def philox_increments(k0, nsteps):
        out = np.zeros((3, nsteps, R))
        z = np.zeros((R + R % 2, 3))
        k0w, k1w = keys[:, 0].copy(), keys[:, 1].copy()
        for kk in range(nsteps):
            grid_normals(k0w, k1w, k0 + kk, 1, np.sqrt(_INC_SC.dt), z)
            out[:, kk] = z[:R].T
        return out

    a = _in_kernel_increments_run("philox", philox_increments)
    assert a.attrs["noise"] == "philox"
    # the default source of the increments
    np.testing.assert_array_equal(a.x.values, simulate(_INC_SC, **_INC_KW).x.values)
    # lanes and threads do not matter either
    d = simmod._simulate_lanes(_INC_SC, paths=3, noise="philox", lanes=2,
                               **{**_INC_COMMON, "threads": 2, "chunk_steps": 64})
    np.testing.assert_array_equal(a.x.values, d.x.values)
    # a path of its own: not the tree of the same seed (nor its PCG64 draws, above)
    assert not np.array_equal(a.x.values, simulate(_INC_SC, noise="tree", **_INC_KW).x.values)


def test_philox_substeps_add_up_to_the_finer_runs_increments():
    # brownian_substeps = 2 at dt sums the normals that a run at dt / 2 draws one a step,
    # so the two runs see one Brownian path (to rounding)
    from fuzzybct._kernel.rng import grid_normals, path_keys

    keys = path_keys(4, 0, 5)
    k0w, k1w = keys[:, 0].copy(), keys[:, 1].copy()
    coarse = np.zeros((4, 5))
    fine_a = np.zeros((4, 5))
    fine_b = np.zeros((4, 5))
    for k in (0, 7, 123456):
        grid_normals(k0w, k1w, k, 2, 1.0 / np.sqrt(2.0), coarse)
        grid_normals(k0w, k1w, 2 * k, 1, 1.0, fine_a)
        grid_normals(k0w, k1w, 2 * k + 1, 1, 1.0, fine_b)
        np.testing.assert_allclose(coarse, (fine_a + fine_b) / np.sqrt(2.0), rtol=0,
                                   atol=1e-15 * np.abs(fine_a).max() * 4)
    sc = load_scenario("numerical").replace(horizon=0.002, noise_scale=0.5)
    a = simulate(sc, paths=2, seed=4, dt=1e-5, noise="philox", brownian_substeps=2,
                 progress=False)
    b = simulate(sc, paths=2, seed=4, dt=1e-5, noise="philox", progress=False)
    assert not np.array_equal(a.x.values, b.x.values)


def test_simulate_names_the_noise_sources():
    from fuzzybct.errors import ScenarioError

    with pytest.raises(ScenarioError, match="noise.*'pcg64', 'philox', 'tree'"):
        simulate("numerical", paths=1, horizon=1e-3, noise="sobol", progress=False)


def test_the_compile_notice_announces_the_last_measured_compile(tmp_path, monkeypatch):
    """The spinner's "about N s" is the last first-compile measured here, per loop."""
    from types import SimpleNamespace

    from fuzzybct._kernel import compile as kcompile

    monkeypatch.setenv("FUZZYBCT_CACHE_DIR", str(tmp_path))
    monkeypatch.delenv("FUZZYBCT_QUIET_COMPILE", raising=False)

    def run_blocks():     # a loop without a disk cache: kernel_cached() is False
        pass

    mod = SimpleNamespace(run_chunk=run_blocks)
    note = kcompile.compile_notice(mod)
    assert note.estimate() == kcompile.compile_notice.ESTIMATE_S["run_blocks"]
    clock = iter([100.0, 112.3])
    monkeypatch.setattr(kcompile.time, "perf_counter", lambda: next(clock))
    with kcompile.compile_notice(mod):
        pass
    assert kcompile.compile_notice(mod).estimate() == 15        # 12.3 s, rounded up to 5 s
    other = SimpleNamespace(run_chunk=test_the_compile_notice_announces_the_last_measured_compile)
    assert kcompile.compile_notice(other).estimate() == 60      # unknown loop: the default
    # a compile that raised is not remembered; a corrupt file falls back to the default
    clock2 = iter([0.0, 500.0])
    monkeypatch.setattr(kcompile.time, "perf_counter", lambda: next(clock2))
    with pytest.raises(RuntimeError):
        with kcompile.compile_notice(mod):
            raise RuntimeError("compile failed")
    assert kcompile.compile_notice(mod).estimate() == 15
    (tmp_path / "compile_seconds.json").write_text("not json")
    assert (kcompile.compile_notice(mod).estimate()
            == kcompile.compile_notice.ESTIMATE_S["run_blocks"])


@pytest.mark.slow  # compiles EM's kernel in a fresh cache (about 30 s)
def test_the_cache_check_tells_each_schemes_kernel_apart(tmp_path):
    """Each explicit scheme compiles a kernel of its own (loop.scheme_token): the cache
    check (and so the compile notice) looks for that scheme's, in a fresh cache."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    code = (
        "from fuzzybct._kernel import compile as kc, loop\n"
        "from fuzzybct.simulation import simulate\n"
        "em, sk = loop.scheme_token(0), loop.scheme_token(3)\n"
        "print(kc.kernel_cached(loop, em), kc.kernel_cached(loop, sk))\n"
        "simulate('vehicles', paths=1, horizon=1e-4, dt=1e-5, record_every=1e-5,"
        " progress=False)\n"
        "print(kc.kernel_cached(loop, em), kc.kernel_cached(loop, sk),"
        " kc.kernel_cached(loop))\n")
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path), "FUZZYBCT_QUIET_COMPILE": "1",
           "PYTHONPATH": str(Path(__file__).parents[1] / "src") + os.pathsep
           + os.environ.get("PYTHONPATH", "")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, check=True).stdout.split("\n")
    assert out[0] == "False False"
    assert out[1] == "True False True"
