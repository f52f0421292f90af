"""The JAX peer of the benchmark (:mod:`fuzzybct._bench.peer_jax`): correctness only.

Skipped where JAX is absent (it is the optional extra ``bench``).  Checked: on the
same Brownian increments the JAX peer reproduces the kernel's recorded trajectory
(state, inputs, consensus errors) over a short horizon, a JAX peer fed another
agent's increments does not, a path that leaves the funnel stops at the same step
as the kernel's, and the peer refuses what it does not implement.  No timing.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("jax")

from fuzzybct._bench import bench
from fuzzybct.config import load_scenario  # noqa: E402
from fuzzybct.integrators import brownian_increments  # noqa: E402
from fuzzybct.simulation import simulate  # noqa: E402

peer_jax, _why = bench.load_jax_peer()
if peer_jax is None:  # jax importable by name but broken
    pytest.skip(_why, allow_module_level=True)

# Tolerance and its reason: bench.AGREEMENT_RTOL (same formulas in another order and
# XLA's own exp/tan/tanh/cbrt: ~1e-16 per evaluation, carried by the stable loop over
# the run; a wrong gain, index or noise column gives 1e-6 .. 1).
RTOL = bench.AGREEMENT_RTOL
DT = 1e-5
STEPS = 300


@pytest.fixture(scope="module", autouse=True)
def _compiled_kernel():
    """Compile the kernel once (15-60 s, machine-dependent), as setup of the first test."""
    simulate("vehicles", paths=1, horizon=1e-4, dt=DT, record_every=1e-4, progress=False)


def _kernel(sc, seed, noise, paths=2, steps=STEPS):
    # the peers' increments: each path's NumPy PCG64 stream (noise="pcg64")
    return simulate(sc, paths=paths, seed=seed, dt=DT, horizon=steps * DT, record_every=DT,
                    noise_scale=noise, progress=False, noise="pcg64")


@pytest.mark.parametrize("name, noise, seed", [("vehicles", 1.0, 3), ("numerical", 0.1, 5)])
def test_jax_peer_reproduces_kernel_on_same_increments(name, noise, seed):
    sc = load_scenario(name)
    ds = _kernel(sc, seed, noise)
    r = peer_jax.simulate_peer_jax(sc, paths=2, seed=seed, nsteps=STEPS, dt=DT,
                                   noise_scale=noise)
    k = bench._kernel_state(ds)
    assert k.shape == r.state.shape
    assert np.all(np.isfinite(k)) and np.all(np.isnan(r.stop_time))
    assert bench._rel_dev(k, r.state, axes=(1,)) < RTOL
    assert bench._rel_dev(ds.u.values, r.u, axes=(1,)) < RTOL
    assert bench._rel_dev(ds.z.values, r.z, axes=(1,)) < RTOL
    # the last recorded state is the final state
    np.testing.assert_array_equal(r.state[:, -1], r.final)
    # the noise really acts: the run differs from the noise-free one by far more than RTOL
    r0 = peer_jax.simulate_peer_jax(sc, paths=2, seed=seed, nsteps=STEPS, dt=DT,
                                    noise_scale=0.0)
    assert bench._rel_dev(k, r0.state, axes=(1,)) > 1e-5


def test_jax_peer_with_the_wrong_agents_increments_disagrees():
    sc = load_scenario("vehicles")
    seed = 4
    ds = _kernel(sc, seed, 1.0)
    dW = brownian_increments(bench.load_peer().generators_for(seed, 2), STEPS, sc.n_agents, DT)
    jp = peer_jax.JaxPeer(sc)
    good = peer_jax.simulate_peer_jax(jp, paths=2, seed=seed, nsteps=STEPS, dt=DT, dW=dW)
    bad = peer_jax.simulate_peer_jax(jp, paths=2, seed=seed, nsteps=STEPS, dt=DT,
                                     dW=np.roll(dW, 1, axis=2))
    k = bench._kernel_state(ds)
    assert bench._rel_dev(k, good.state, axes=(1,)) < RTOL
    assert bench._rel_dev(k, bad.state, axes=(1,)) > 1e-4


def test_jax_peer_stops_a_path_where_the_kernel_does():
    """At noise scale 10 two of four ``numerical`` paths blow up within 300 steps (seed 7):
    the JAX peer stops the same paths at the same step as the NumPy peer, and records the
    same values (NaN from the stop on); the kernel stops the same paths."""
    sc = load_scenario("numerical")
    steps, noise = 300, 10.0
    ds = _kernel(sc, 7, noise, paths=4, steps=steps)
    r = peer_jax.simulate_peer_jax(sc, paths=4, seed=7, nsteps=steps, dt=DT, noise_scale=noise,
                                   chunk_steps=128)   # several chunks, a shorter last one
    rn = bench.load_peer().simulate_peer(sc, paths=4, seed=7, nsteps=steps, dt=DT,
                                         noise_scale=noise)
    stop_k = np.fmin(ds.funnel_exit_time.values, ds.diverged_time.values)
    assert np.isfinite(stop_k).any() and not np.isfinite(stop_k).all()
    np.testing.assert_array_equal(np.isfinite(r.stop_time), np.isfinite(stop_k))
    np.testing.assert_array_equal(r.stop_time, rn.stop_time)
    assert bench._rel_dev(rn.state, r.state, axes=(1,)) < RTOL   # NaN at the same places
    # The kernel rejects the step that produces the non-finite state and files the stop
    # (as divergence) at that step's start; the peers take it and stop at the next step's
    # funnel check: one step apart.  Before that the records agree.
    assert np.nanmax(np.abs(r.stop_time - stop_k)) <= DT * (1 + 1e-9)
    k_first = int(round(np.nanmin(stop_k) / DT))
    assert bench._rel_dev(bench._kernel_state(ds)[:, :k_first], r.state[:, :k_first],
                          axes=(1,)) < RTOL


def test_bench_agreement_report_includes_the_jax_peer():
    rep = bench.peer_agreement(cases=(("numerical", 0.1),), seeds=(2,), paths=1, nsteps=200,
                               peers=("jax",))
    assert rep["jax"]["available"] and rep["jax"]["agree"]
    assert rep["jax"]["max_rel_dev"] < RTOL and rep["jax"]["cases"][0]["same_stops"]


def test_jax_peer_refuses_what_it_does_not_implement():
    sys.path.insert(0, str(Path(__file__).parent))
    from test_controller import _chain3_scenario

    with pytest.raises(ValueError, match="order 2"):
        peer_jax.JaxPeer(_chain3_scenario())
