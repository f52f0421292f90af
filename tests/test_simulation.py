"""Closed-loop simulation: deterministic limits, faults, bipartition, reproducibility,
funnel-exit and divergence policies, partial runs."""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

import fuzzybct.simulation as simmod
from fuzzybct.config import load_scenario, parse_scenario
from fuzzybct.simulation import on_manifold, simulate

sys.path.insert(0, str(Path(__file__).parent))
from test_controller import _chain3_scenario, _mixed_scenario  # noqa: E402


def _no_faults(name):
    d = tomllib.loads(load_scenario(name).to_toml())
    d.pop("faults", None)
    return parse_scenario(d)


@pytest.fixture(scope="module")
def vehicles_det():
    """vehicles, noise off, no faults, 3 s (T_s = 1.5 s) at dt = 1e-5."""
    return simulate(_no_faults("vehicles"), horizon=3.0, dt=1e-5, noise_scale=0.0,
                    progress=False)


def test_vehicles_deterministic_funnel_holds(vehicles_det):
    ds = vehicles_det
    assert np.all(np.isnan(ds.funnel_exit_time)) and np.all(np.isnan(ds.diverged_time))
    z = np.abs(ds.z.isel(path=0)).values
    assert np.all(z < ds.sigma.values[:, None])
    # "far inside sigma_inf after T_s": a tenth of it, over every step (not only samples);
    # the independent prototype of DESIGN.md saw about 4e-4.
    zmax = ds.max_abs_z_after_settling.isel(path=0).values
    assert np.all(zmax < 0.1 * ds.attrs["sigma_inf"])
    assert np.all(zmax > 0)


def test_bipartition(vehicles_det):
    """V1 = {1, 3, 4} track +y_r, V2 = {2} tracks -y_r (Lemma 2)."""
    ds = vehicles_det
    assert list(ds.gauge.values) == [1, -1, 1, 1]
    late = ds.time >= 2.0
    y = ds.y.isel(path=0).sel(time=late)
    yr = ds.y_r.sel(time=late)
    for agent, sign in zip(ds.agent.values, (1, -1, 1, 1)):
        err = np.abs(y.sel(agent=agent) - sign * yr).max()
        assert err < 0.01, agent
        # and not the other way round: y_r itself is far from 0 here
        assert np.abs(y.sel(agent=agent) + sign * yr).max() > 0.3
    np.testing.assert_allclose(ds.bipartite_error.isel(path=0).values,
                               ds.y.isel(path=0).values - np.outer(ds.y_r, ds.gauge), atol=0)


@pytest.mark.parametrize("make", [_chain3_scenario, _mixed_scenario], ids=["chain3", "mixed"])
def test_higher_order_deterministic_funnel_holds(make):
    """Order 3 (and a mixed 2/3 network): needs the fast filter behind step 2 and a start
    on the virtual-control manifold, see docs/errata.md."""
    sc = on_manifold(make())
    ds = simulate(sc, horizon=1.0, dt=1e-6, noise_scale=0.0, record_every=1e-3,
                  progress=False)
    assert np.isnan(ds.funnel_exit_time.item()) and np.isnan(ds.diverged_time.item())
    assert np.all(np.abs(ds.z.isel(path=0)).values < ds.sigma.values[:, None])
    assert np.all(ds.max_abs_z_after_settling.isel(path=0).values < 0.2 * 0.05)


def test_actuator_faults_in_window():
    """Eq. (42): in [5, 10) actuator 1 outputs nu = 1 exactly, actuator 2 outputs 0.5 u."""
    ds = simulate("vehicles", horizon=5.3, dt=1e-5, noise_scale=0.0, record_every=1e-3,
                  progress=False)
    t = ds.time.values
    u = ds.u.isel(path=0).values
    om = ds.omega.isel(path=0).values
    inside = (t >= 5.0) & (t < 10.0)
    assert inside.sum() > 200 and (~inside).sum() > 4000
    assert np.all(om[inside, :, 0] == 1.0)
    np.testing.assert_array_equal(om[inside, :, 1], 0.5 * u[inside, :, 1])
    np.testing.assert_array_equal(om[~inside], u[~inside])
    # the commanded inputs are not trivially equal to the outputs inside the window
    assert np.abs(u[inside, :, 0] - 1.0).max() > 1e-3
    assert np.isnan(ds.funnel_exit_time.item())


def test_same_seed_same_result_and_threads_and_chunks_do_not_matter():
    kw = dict(paths=3, horizon=0.05, dt=1e-5, noise_scale=0.3, seed=11, progress=False)
    a = simulate("vehicles", threads=1, **kw)
    b = simulate("vehicles", threads=2, **kw)
    c = simulate("vehicles", threads=2, chunk_steps=700, **kw)
    d = simulate("vehicles", **{**kw, "seed": 12})
    for var in ("x", "z", "u", "theta_hat", "phi_hat"):
        np.testing.assert_array_equal(a[var].values, b[var].values)
        np.testing.assert_array_equal(a[var].values, c[var].values)
    assert not np.array_equal(a.x.values, d.x.values)
    # path p does not depend on how many paths are run with it
    e = simulate("vehicles", **{**kw, "paths": 1})
    np.testing.assert_array_equal(e.x.isel(path=0).values, a.x.isel(path=0).values)


def test_result_attributes_say_how_to_reproduce():
    ds = simulate("numerical", paths=2, horizon=0.01, dt=1e-5, noise_scale=0.5, seed=4,
                  progress=False)
    for key in ("scenario_toml", "seed", "method", "dt", "noise_scale", "fuzzybct_version"):
        assert key in ds.attrs
    sc = parse_scenario(tomllib.loads(ds.attrs["scenario_toml"]))
    again = simulate(sc, paths=2, seed=ds.attrs["seed"], progress=False)
    np.testing.assert_array_equal(again.x.values, ds.x.values)
    assert sc.noise_scale == 0.5 and sc.dt == 1e-5 and sc.horizon == 0.01


def test_funnel_exit_stop_policy():
    """A leader jump of 5 at t = 0.01 s puts every |z_i1| above sigma at once."""
    d = tomllib.loads(load_scenario("vehicles").to_toml())
    d["leader_signal"] = {"kind": "function", "function": "leaders:step_at_10ms"}
    sc = parse_scenario(d)
    ds = simulate(sc, paths=2, horizon=0.05, dt=1e-5, noise_scale=0.0, record_every=1e-5,
                  progress=False)
    np.testing.assert_allclose(ds.funnel_exit_time.values, 0.01, atol=1e-12)
    assert np.all(np.isnan(ds.diverged_time))
    t = ds.time.values
    z = ds.z.isel(path=0, agent=0).values
    assert np.all(np.isfinite(z[t < 0.01 - 1e-9]))
    assert np.all(np.isnan(z[t > 0.01 + 1e-9]))
    # the exit step itself records the offending z (beyond sigma) and no e*
    k = int(np.argmin(np.abs(t - 0.01)))
    assert abs(z[k]) >= ds.sigma.values[k] and np.isnan(ds.e_star.values[0, k, 0])


def test_noise_reaches_every_agent():
    kw = dict(horizon=0.02, dt=1e-5, progress=False, seed=3)
    a = simulate("numerical", noise_scale=0.0, **kw)
    b = simulate("numerical", noise_scale=0.1, **kw)
    for i in range(4):
        for j in range(2):
            assert not np.allclose(a.x.values[0, -1, i, j], b.x.values[0, -1, i, j],
                                   rtol=0, atol=1e-9), (i, j)


def test_funnel_exit_saturate_policy_counts_events():
    d = tomllib.loads(load_scenario("vehicles").to_toml())
    d["leader_signal"] = {"kind": "function", "function": "leaders:step_at_10ms"}
    sc = parse_scenario(d)
    margin = 1e-3
    ds = simulate(sc, paths=1, horizon=0.012, dt=1e-5, noise_scale=0.0, record_every=1e-5,
                  on_funnel_exit="saturate", saturation_margin=margin, progress=False)
    assert np.all(np.isnan(ds.funnel_exit_time))
    n_after = int(np.sum(ds.time.values >= 0.01 - 1e-12))
    # every step from the jump on is clipped (until the path diverges, if it does)
    assert ds.saturation_events.item() >= 1
    assert ds.saturation_events.item() <= n_after
    es = ds.e_star.values
    assert np.nanmax(np.abs(es)) <= np.tan(np.pi / 2 * (1 - margin)) * (1 + 1e-9)
    assert np.nanmax(np.abs(es)) > 100  # the clip was reached


def test_divergence_stops_the_path_and_keeps_the_rest():
    """Explicit EM at dt = 3e-5 diverges on `numerical` near t = 0.79 s (DESIGN.md)."""
    ds = simulate("numerical", paths=2, horizon=0.99, dt=3e-5, record_every=3e-3,
                  noise_scale=0.0, progress=False)  # whole numbers of steps of 3e-5
    td = ds.diverged_time.values
    assert np.all(np.isfinite(td)) and np.all((td > 0.5) & (td < 1.0))
    early = ds.time < 0.5
    assert np.all(np.isfinite(ds.x.isel(path=0).sel(time=early, state=1)))


def test_ctrl_c_keeps_what_is_done(monkeypatch):
    calls = {"n": 0}
    real = simmod.brownian_increments

    def interrupting(*args, **kw):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(*args, **kw)

    monkeypatch.setattr(simmod, "brownian_increments", interrupting)
    # the interrupt comes from the NumPy draw of the third chunk's (pcg64) increments
    ds = simulate("vehicles", paths=2, horizon=0.5, dt=1e-5, noise_scale=0.1,
                  chunk_steps=1000, progress=False, noise="pcg64")
    assert ds.attrs["partial"] == 1
    done = np.isfinite(ds.x.isel(path=0, agent=0, state=0)).values
    assert done[:20].all() and not done[-1]
    assert done.sum() == 20  # two chunks of 1000 steps, sampled every 100 steps


def test_bad_options_are_refused():
    from fuzzybct.errors import ScenarioError

    with pytest.raises(ScenarioError, match="paths"):
        simulate("vehicles", paths=0)
    with pytest.raises(ScenarioError, match="on_funnel_exit"):
        simulate("vehicles", on_funnel_exit="ignore")
    with pytest.raises(ScenarioError, match="method"):
        simulate("vehicles", method="rk4", horizon=0.001)
