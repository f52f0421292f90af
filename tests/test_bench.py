"""The benchmark (:mod:`fuzzybct._bench`, its NumPy peer): correctness only.

No timing is asserted anywhere: the numbers are measured and reported by
``fuzzybct bench``, never checked here.  What is checked: the NumPy peer
reproduces the kernel's trajectories on the same Brownian increments (and a
peer fed the wrong increments does not), the generated scaling scenarios are
the graphs they claim to be, the memory probe sees an allocation, the
accuracy-matched step is read from a convergence result, and a tiny benchmark
run produces every required key with finite numbers.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from fuzzybct._bench import bench
from fuzzybct.config import initial_consensus_error, load_scenario
from fuzzybct.graph import ring_with_cuts
from fuzzybct.simulation import simulate

peer = bench.load_peer()

# Relative tolerance of the peer-vs-kernel comparison and its reason: see
# bench.AGREEMENT_RTOL (same formulas in a different order, ~1e-16 per
# evaluation, carried over the run by a stable loop; a real error gives >= 1e-6).
RTOL = bench.AGREEMENT_RTOL
DT = 1e-5
STEPS = 1000


@pytest.fixture(scope="module", autouse=True)
def _compiled_kernel():
    """Compile the kernel once (15-60 s, machine-dependent), as setup of the first test."""
    simulate("vehicles", paths=1, horizon=1e-4, dt=DT, record_every=1e-4, progress=False)


def _kernel(sc, seed, noise, paths=2):
    # the peers draw each path's increments from its NumPy PCG64 stream: the kernel reads
    # the same ones with noise="pcg64" (its own, the default philox ones, are another path)
    return simulate(sc, paths=paths, seed=seed, dt=DT, horizon=STEPS * DT, record_every=DT,
                    noise_scale=noise, progress=False, noise="pcg64")


@pytest.mark.parametrize("name, noise, seeds", [("vehicles", 1.0, (3, 11, 2024)),
                                                 ("numerical", 0.1, (5, 77))])
def test_peer_reproduces_kernel_on_same_increments(name, noise, seeds):
    sc = load_scenario(name)
    for seed in seeds:
        ds = _kernel(sc, seed, noise)
        r = peer.simulate_peer(sc, paths=2, seed=seed, nsteps=STEPS, dt=DT, noise_scale=noise)
        k = bench._kernel_state(ds)
        assert k.shape == r.state.shape
        assert np.all(np.isfinite(k)) and np.all(np.isnan(ds.funnel_exit_time.values))
        assert bench._rel_dev(k, r.state, axes=(1,)) < RTOL, seed
        assert bench._rel_dev(ds.u.values, r.u, axes=(1,)) < RTOL, seed
        assert bench._rel_dev(ds.z.values, r.z, axes=(1,)) < RTOL, seed
        # the noise really acts: the run differs from the noise-free one by far more than RTOL
        r0 = peer.simulate_peer(sc, paths=2, seed=seed, nsteps=STEPS, dt=DT, noise_scale=0.0)
        assert bench._rel_dev(k, r0.state, axes=(1,)) > 1e-4


@pytest.mark.parametrize("last_step, kappa", [("r6", "xi-q"), ("printed", "printed"),
                                              ("r6", "printed")])
def test_peer_reproduces_kernel_under_every_reading_of_the_last_step(last_step, kappa):
    """The NumPy peer and the kernel agree under the other readings of the n = 2 last step
    too (the default one is the test above), on the coupled `numerical-antagonistic`."""
    import tomllib

    from fuzzybct.config import parse_scenario

    d = tomllib.loads(load_scenario("numerical-antagonistic").to_toml())
    d["controller"]["last_step"] = last_step
    d["controller"]["last_step_kappa"] = kappa
    sc = parse_scenario(d)
    ds = _kernel(sc, 9, 0.1)
    r = peer.simulate_peer(sc, paths=2, seed=9, nsteps=STEPS, dt=DT, noise_scale=0.1)
    k = bench._kernel_state(ds)
    assert np.all(np.isfinite(k))
    assert bench._rel_dev(k, r.state, axes=(1,)) < RTOL
    assert bench._rel_dev(ds.u.values, r.u, axes=(1,)) < RTOL
    # and the reading acts: the default reading's peer run is another trajectory
    r0 = peer.simulate_peer(load_scenario("numerical-antagonistic"), paths=2, seed=9,
                            nsteps=STEPS, dt=DT, noise_scale=0.1)
    assert bench._rel_dev(k, r0.state, axes=(1,)) > 1e-6


def test_peer_with_the_wrong_agents_increments_disagrees():
    """Feeding agent i the increments of agent i+1 must break the agreement."""
    sc = load_scenario("vehicles")
    seed = 4
    ds = _kernel(sc, seed, 1.0)
    gens = peer.generators_for(seed, 2)
    from fuzzybct.integrators import brownian_increments

    dW = brownian_increments(gens, STEPS, sc.n_agents, DT)
    good = peer.simulate_peer(sc, paths=2, seed=seed, nsteps=STEPS, dt=DT, noise_scale=1.0,
                              dW=dW)
    bad = peer.simulate_peer(sc, paths=2, seed=seed, nsteps=STEPS, dt=DT, noise_scale=1.0,
                             dW=np.roll(dW, 1, axis=2))
    k = bench._kernel_state(ds)
    assert bench._rel_dev(k, good.state, axes=(1,)) < RTOL
    assert bench._rel_dev(k, bad.state, axes=(1,)) > 1e-3


def test_peer_agreement_report():
    rep = bench.peer_agreement(cases=(("numerical", 0.01),), seeds=(1,), paths=1, nsteps=300,
                               peers=("numpy",))
    assert rep["agree"] and rep["max_rel_dev"] < RTOL
    assert rep["numpy"]["cases"][0]["same_stops"] and rep["rtol"] == RTOL
    assert "jax" not in rep


def test_peer_refuses_what_it_does_not_implement():
    sys.path.insert(0, str(Path(__file__).parent))
    from test_controller import _chain3_scenario

    with pytest.raises(ValueError, match="order 2"):
        peer.NumpyPeer(_chain3_scenario())


def test_scaling_scenario_is_the_generated_graph():
    g = ring_with_cuts(12, cuts=(3, 9), leader_weight=1.0, leaders=(0,))
    sc = bench.scaling_scenario(g, horizon=1e-3)
    np.testing.assert_array_equal(sc.graph.adjacency, g.adjacency)
    np.testing.assert_array_equal(sc.graph.leader, g.leader)
    # x_i1(0) = 0.01 S_i and y_r(0) = 0 give z_i1(0) = 0.01 S_i |b_i|
    z0 = initial_consensus_error(sc)
    np.testing.assert_allclose(z0, 0.01 * g.gauge * np.abs(g.leader), atol=1e-15)
    assert sc.noise_scale == 0.0 and sc.n_agents == 12
    # the random kind is rescaled to sum_m |a_im| <= 1 and stays balanced
    r = bench._scaling_graph("random", 200, seed=3)
    assert r.is_structurally_balanced and r.has_leader_spanning_tree
    assert np.abs(r.adjacency).sum(axis=1).max() <= 1.0 + 1e-12
    assert r.num_edges > 200


def test_scaling_scenario_holds_the_funnel_briefly():
    g = bench._scaling_graph("random", 64, seed=0)
    ds = simulate(bench.scaling_scenario(g, horizon=300 * DT), progress=False)
    assert np.isnan(ds.funnel_exit_time.values[0]) and np.isnan(ds.diverged_time.values[0])


def test_peak_rss_sees_an_allocation():
    with bench.PeakRSS() as m:
        a = np.ones(40_000_000)  # 320 MB, touched
        a[::512] = 2.0
    del a
    if not m.reset:
        pytest.skip("no resettable high-water mark on this system")
    assert m.peak_mb - m.rss_before_mb > 250


def test_a_shortened_workload_is_timed_at_the_full_runs_record_stride(monkeypatch):
    # timed recording as many samples as the full run over 250 steps, a quick W2 recorded
    # every step and ran 3.5x slower per step than the workload; the full run's samples
    # go to one more run (memory and result assembly)
    calls = []
    real = bench._kernel_run

    def spy(sc, **kw):
        calls.append((kw["nsteps"], kw["record_every"]))
        return real(sc, **kw)

    monkeypatch.setattr(bench, "_kernel_run", spy)
    choice = {"method": "euler-maruyama", "dt": 1e-5, "source": "test"}
    out = bench.workload("W2", "vehicles", paths=2, noise_scale=None, profile=bench.TINY,
                         memory=True, log=lambda line: None, choice=choice)
    steps = int(round(bench.HORIZON / 1e-5))
    s_run = out["wall_s_extrapolated_from"]["steps"]
    timed, extra = calls[:-1], calls[-1]
    assert len(timed) == bench.TINY.repeats
    full_stride = min(steps // 200, s_run)
    assert all(n == s_run and rec == pytest.approx(full_stride * 1e-5) for n, rec in timed)
    assert extra[1] == pytest.approx(max(1, s_run // 200) * 1e-5)
    assert out["wall_s"] > 0 and out["peak_rss_mb"] > 0


def _fake_study(folder, **summary):
    folder.mkdir(parents=True)
    xr.Dataset(attrs={"summary": json.dumps(summary)}).to_netcdf(folder / "convergence.nc")


def test_accuracy_matched_reads_a_convergence_result(tmp_path):
    _fake_study(tmp_path / "convergence" / "vehicles-noise-1", scenario="vehicles",
                noise_scale=1.0, reference_converged=True, ref_dt=1e-6,
                validated_dt={"euler-maruyama": 2e-5, "trapezoidal": 1e-3})
    got = bench.accuracy_matched("vehicles", 1.0, search_dirs=[tmp_path])
    # trapezoidal at 1e-3 costs 8/1e-3 = 8000 per second against 1/2e-5 = 50000
    assert got["method"] == "trapezoidal" and got["dt"] == 1e-3
    assert "convergence/vehicles-noise-1/convergence.nc" in got["source"]
    # measured costs decide: make the implicit step 100x dearer than the explicit one
    got = bench.accuracy_matched("vehicles", 1.0, search_dirs=[tmp_path],
                                 step_cost=lambda m, dt: 1.0 if m == "euler-maruyama" else 100.0)
    assert (got["method"], got["dt"]) == ("euler-maruyama", 2e-5)
    # another noise level or scenario: the documented default
    for args in (("vehicles", 0.5), ("numerical", 1.0)):
        d = bench.accuracy_matched(*args, search_dirs=[tmp_path])
        assert (d["method"], d["dt"]) == ("euler-maruyama", 1e-5)
        assert d["source"].startswith("documented default")


def test_accuracy_matched_without_a_validated_dt_uses_the_reference_check(tmp_path):
    _fake_study(tmp_path / "a", scenario="vehicles", noise_scale=0.0, reference_converged=True,
                ref_dt=1e-6, validated_dt={"euler-maruyama": None, "trapezoidal": None})
    got = bench.accuracy_matched("vehicles", 0.0, search_dirs=[tmp_path])
    assert (got["method"], got["dt"]) == ("euler-maruyama", 2e-6)
    assert "no dt of its grid validated" in got["source"]
    # a study whose reference did not converge says nothing
    _fake_study(tmp_path / "b", scenario="numerical", noise_scale=0.0,
                reference_converged=False, ref_dt=1e-6, validated_dt={"euler-maruyama": 1e-4})
    d = bench.accuracy_matched("numerical", 0.0, search_dirs=[tmp_path])
    assert (d["method"], d["dt"]) == ("euler-maruyama", 1e-5)


def test_counted_work_sees_each_equation_once_per_agent_step():
    w = bench.work_per_agent_step("vehicles", paths=4, steps=2)
    # one e* = tan(pi mu / 2) (eq. 12), one tanh (eq. 31) and one sqrt (eq. 33) per
    # follower and step; hundreds of flops; nothing counted twice when paths double
    assert w["tan"] == 1 and w["tanh"] == 1 and w["sqrt"] == 1
    assert 100 < w["flop"] < 2000 and w["div"] >= 5 and w["exp"] >= 1
    assert bench.work_per_agent_step("vehicles", paths=8, steps=1) == w
    # four fuzzy bases (eq. 8) of one exp per rule each, as the reference writes them
    P = len(load_scenario("vehicles").drift_basis.centers)
    assert w["exp"] == 4 * P


def test_counted_work_follows_the_code_not_a_table():
    """The count is the reference's own: edit a formula and the count moves with it; the
    sums over neighbours are counted on the graph's nonzeros (2 flops per edge per sum)."""
    w = bench.work_per_agent_step("vehicles", paths=2, steps=1)
    P = len(load_scenario("vehicles").drift_basis.centers)
    orig = peer.NumpyPeer._norm_sq

    def slower(self, sqdist):
        return orig(self, sqdist) * 1.0 + 0.0   # two more flops per basis and agent

    peer.NumpyPeer._norm_sq = slower
    try:
        w2 = bench.work_per_agent_step("vehicles", paths=2, steps=1)
    finally:
        peer.NumpyPeer._norm_sq = orig
    assert w2["flop"] == w["flop"] + 2 * 4 and w2["exp"] == w["exp"]
    # a ring of 8 followers: each follower has one neighbour (|E| = 8); the sums over
    # neighbours in eq. (11) (1 sum) and in the fuzzy inputs of eq. (22) (2 sums over P
    # rules) then cost 2 flops per edge each
    g = ring_with_cuts(8, cuts=(2, 6), leader_weight=1.0, leaders=(0,))
    sc = bench.scaling_scenario(g, horizon=1e-4)
    assert g.num_edges == 8
    wr = bench.work_per_agent_step(sc, paths=2, steps=1)
    per_agent_edges = g.num_edges / g.n
    assert wr["flop"] - w["flop"] == pytest.approx(2 * per_agent_edges * (1 + 2 * P))


def test_tiny_bench_has_every_key_with_finite_numbers(tmp_path):
    res = bench.run_bench(bench.TINY, log=lambda line: None)
    path = bench.write_bench_json(res, tmp_path / "bench.json")
    data = json.loads(path.read_text(encoding="utf-8"))
    for key in bench.REQUIRED_KEYS:
        v = bench.get_key(data, key)
        if isinstance(v, bool) or isinstance(v, str):
            continue
        if isinstance(v, (int, float)):
            assert math.isfinite(v), key
        else:
            assert v, key
    row = data["throughput"]["by_paths"][str(bench.TINY.throughput_paths[0])]
    for key in ("peer_numpy", "kernel_1thread", "kernel_2threads", "kernel_1thread_philox",
                "kernel_2threads_philox"):
        assert row[key]["agent_steps_per_s"] > 0 and row[key]["per_core"] > 0
    assert row["kernel_1thread_philox"]["noise"] == "philox"
    assert row["ratios"]["kernel_1thread_philox_over_numpy_per_core"] > 0
    if row["peer_jax"].get("available", True):
        assert row["peer_jax"]["agent_steps_per_s"] > 0 and row["peer_jax"]["compile_s"] > 0
        assert row["ratios"]["kernel_1thread_over_jax_per_core"] > 0
    else:
        assert "jax" in row["peer_jax"]["reason"]
        assert row["ratios"]["kernel_1thread_over_jax_per_core"] is None
    assert row["ratios"]["kernel_1thread_over_numpy_per_core"] > 0
    for key in ("W1", "W2", "W3"):
        d = data[key]
        assert d["wall_s"] > 0 and d["horizon"] == 20.0
        assert d["extrapolated"] == ("wall_s_extrapolated_from" in d)
    assert data["W2"]["paths"] == 1000 and data["W2"]["peak_rss_mb"] > 0
    assert data["W2_peer"]["extrapolated"] is True
    assert math.isclose(data["W2"]["speedup_vs_peer"],
                        data["W2_peer"]["wall_s_estimated"] / data["W2"]["wall_s"])
    wv = data["W2_validated"]
    assert (wv["method"], wv["dt"], wv["stages"]) == ("sk-rock", 2.0 ** -13, 8)
    assert wv["paths"] == 1000 and wv["wall_s"] > 0 and wv["noise"] == "philox"
    assert math.isclose(wv["speedup_vs_peer"],
                        data["W2_peer"]["wall_s_estimated"] / wv["wall_s"])
    assert all(set(c) >= {"method", "dt", "held"} for c in data["W4"]["candidates"])
    for kind in ("ring", "random"):
        rows = data["scaling"]["kinds"][kind]["rows"]
        assert [r["N"] for r in rows] == list(bench.TINY.scaling_sizes)
        assert all(r["held"] for r in rows)
    assert set(data["work"]["work_per_agent_step"]) == set(bench.OPS)
    assert "roofline" not in data and "no roofline" in data["work"]["no_roofline_reason"]
    P = bench.TINY.throughput_paths[0]
    expected = {f"kernel_pcg64_ge_10x_numpy_per_core_{P}_paths",
                f"kernel_philox_ge_10x_numpy_per_core_{P}_paths", "W2_wall_s_le_60",
                "speedup_vs_peer_ge_100", "scaling_exponent_le_1.05",
                "W2_validated_wall_s_le_60", "W2_validated_speedup_vs_peer_ge_100"}
    if row["peer_jax"].get("available", True):
        expected |= {f"kernel_pcg64_ge_5x_jax_per_core_{P}_paths",
                     f"kernel_philox_ge_5x_jax_per_core_{P}_paths"}
    assert set(data["goals"]) == expected


def test_bench_runs_only_the_parts_asked_for():
    res = bench.run_bench(bench.TINY, log=lambda line: None, parts=("work",))
    assert res["parts"] == ["work"] and "throughput" not in res and "W2" not in res
    assert res["goals"] == {}
    with pytest.raises(bench.ScenarioError, match="W2_peer needs W2"):
        bench.run_bench(bench.TINY, log=lambda line: None, parts=("W2_peer",))


def test_without_jax_the_jax_peer_is_skipped_with_the_reason(monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a, **k: None if name == "jax" else real(name, *a, **k))
    monkeypatch.delitem(sys.modules, "fuzzybct._bench.peer_jax", raising=False)
    mod, why = bench.load_jax_peer()
    assert mod is None and "fuzzybct[bench]" in why
    rep = bench.peer_agreement(cases=(("vehicles", 1.0),), seeds=(1,), paths=1, nsteps=20,
                               peers=("numpy", "jax"))
    assert rep["jax"] == {"available": False, "reason": why, "agree": None}
    assert rep["numpy"]["agree"]


def test_json_writes_non_finite_as_null(tmp_path):
    p = bench.write_bench_json({"a": math.inf, "b": [np.float64(np.nan), np.int64(3)],
                                "c": np.bool_(True)}, tmp_path / "x.json")
    assert json.loads(p.read_text()) == {"a": None, "b": [None, 3], "c": True}


def test_cli_refuses_too_few_repeats(capsys):
    from fuzzybct.cli import main

    rc = main(["bench", "--quick", "--repeats", "2"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
    assert err[0].startswith("error: --repeats = 2: must be >= 3")


@pytest.mark.parametrize("args, start", [
    (["--only", "W9"], "error: --only = 'W9': must be one of agreement"),
    (["--paths", "256,x"], "error: --paths = '256,x': must be comma-separated positive"),
])
def test_cli_refuses_unknown_parts_and_bad_paths(capsys, args, start):
    from fuzzybct.cli import main

    rc = main(["bench", "--quick", *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith(start)
