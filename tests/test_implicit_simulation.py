"""simulate() with the implicit schemes (trapezoidal, backward Euler) on the implicit lane loop.

Short horizons; the first test of a session compiles the implicit loop for the closed
loop (about a minute on an idle 2-core machine; numba caches it on disk afterwards).
"""

import sys
from pathlib import Path

import numpy as np
import pytest

import fuzzybct.simulation as simmod
from fuzzybct import simulate
from fuzzybct._kernel import status as kstatus
from fuzzybct._kernel.layout import pack_arrays
from fuzzybct.config import load_scenario
from fuzzybct.errors import ScenarioError

sys.path.insert(0, str(Path(__file__).parent))  # user_models, leaders

SHORT = dict(horizon=0.02, record_every=5e-3, progress=False)


@pytest.fixture(scope="module")
def adaptive_run():
    return simulate("vehicles", paths=3, seed=4, method="trapezoidal", noise_scale=1.0,
                    **SHORT)


def test_adaptive_run_returns_the_em_dataset(adaptive_run):
    ds = adaptive_run
    em = simulate("vehicles", paths=3, seed=4, dt=1e-5, noise_scale=1.0, **SHORT)
    assert set(em.data_vars) <= set(ds.data_vars)
    for name in em.data_vars:
        assert ds[name].dims == em[name].dims, name
        assert ds[name].shape == em[name].shape, name
    np.testing.assert_array_equal(ds.time.values, em.time.values)
    for key in ("horizon", "sigma_inf", "settling_time", "seed", "paths", "noise_scale"):
        assert ds.attrs[key] == em.attrs[key], key
    assert ds.attrs["method"] == "trapezoidal" and ds.attrs["adaptive"] == 1
    for key in ("accepted_steps", "rejected_steps", "rhs_evaluations",
                "jacobian_evaluations", "wall_time_s", "rtol", "atol", "dt_min", "dt_max"):
        assert key in ds.attrs, key
    assert ds.attrs["accepted_steps"] == int(ds.accepted_steps.sum()) > 0
    assert ds.attrs["rhs_evaluations"] > ds.attrs["accepted_steps"]
    # vehicles' noise is additive (g_2 = S / m): a step with err > 1 is rejected
    assert ds.attrs["rejects_on_error"] == 1
    # every path ran through; the record grid is complete and finite
    assert np.all(ds.status.values == kstatus.OK)
    assert np.all(np.isnan(ds.step_underflow_time.values))
    assert np.all(np.isfinite(ds.x.values[..., :2]))
    assert np.all(np.isfinite(ds.z.values)) and np.all(np.isfinite(ds.u.values))
    # the running statistics are there and positive (|u| ~ 1e3 at the stiff start)
    assert np.all(ds.max_abs_u.values > 1.0)
    assert np.all(ds.iae_transient.values > 0)
    assert np.all(ds.max_abs_x.values >= np.abs(ds.x.values[:, 0, :, 0]))


def test_recorded_states_are_the_grid_values(adaptive_run):
    """Steps land on the record times: the first sample is the initial state exactly."""
    ds = adaptive_run
    x0 = simmod.initial_state(load_scenario("vehicles"))
    pk = pack_arrays(load_scenario("vehicles"))
    for i in range(4):
        np.testing.assert_array_equal(ds.x.values[:, 0, i, :2],
                                      np.broadcast_to(x0[pk.block_off[i]:pk.block_off[i] + 2],
                                                      (3, 2)))


def test_a_tight_tolerance_with_additive_noise_gets_past_the_stiff_start():
    # vehicles-cooperative at the printed noise, rtol 1e-5: rejecting on err stopped every
    # path at t = 0 (six rejections from h0 = 1e-6 s to below dt_min) where the rule
    # without rejection ran; a retry below dt_min is not asked for, the step is accepted
    ds = simulate("vehicles-cooperative", paths=2, seed=0, method="trapezoidal", rtol=1e-5,
                  atol=1e-8, noise_scale=1.0, horizon=2.0 ** -8, record_every=2.0 ** -10,
                  dt=2.0 ** -17, progress=False)
    assert ds.attrs["rejects_on_error"] == 1
    assert np.all(ds.status.values == kstatus.OK)
    assert np.all(ds.rejected_steps.values > 0)


def test_paths_do_not_depend_on_first_path_lanes_or_chunks():
    sc = load_scenario("vehicles").replace(horizon=0.03, record_every=5e-3, noise_scale=1.0,
                                           method="trapezoidal")
    a = simulate(sc, paths=3, seed=2, progress=False)
    b = simulate(sc, paths=2, seed=2, first_path=1, progress=False)
    for name in ("x", "z", "u", "max_abs_z_after_settling", "max_abs_u", "iae_transient",
                 "max_abs_x", "accepted_steps", "rejected_steps"):
        np.testing.assert_array_equal(a[name].values[1:], b[name].values, err_msg=name)
    kw = dict(paths=3, seed=2, first_path=0, mu_clip=1.0, on_funnel_exit="stop",
              threads=None, progress=False)
    c = simmod._simulate_implicit(sc, lanes=1, chunk_records=1, **kw)
    np.testing.assert_array_equal(a.x.values, c.x.values)
    np.testing.assert_array_equal(a.iae_transient.values, c.iae_transient.values)


def test_fixed_step_trapezoidal_agrees_with_fine_em_on_the_same_tree():
    """The same Brownian path (each path's tree) and a refinement of the implicit step.

    Noise on, 7.8 ms from the stiff start (inputs ~1e3 .. 1e4 at t = 0).  The largest
    difference of the recorded outputs to EM at 2**-20 s must fall as the trapezoidal
    step shrinks from 2**-14 to 2**-17 s (both schemes converge to the same strong
    solution).  Measured: 1.25e-5 and 2.7e-6 (EM at the same steps: 1.2e-4 and 2.0e-5;
    the outputs span 0.4).  The vehicles' noise is additive (constant g), so both schemes
    have strong order 1: EM at 2**-20 is then about 2.0e-5 / 8 ~ 2.5e-6 from the strong
    solution, the size of the measured difference, and the bound 1e-5 at 2**-17 (4x the
    measured value) leaves room for that error of the reference rather than testing it.
    """
    sc = load_scenario("vehicles").replace(dt=2.0 ** -20, horizon=2.0 ** -7,
                                           record_every=2.0 ** -9, noise_scale=1.0)
    ref = simulate(sc, paths=2, seed=1, dt=2.0 ** -20, noise="tree", progress=False)
    errs = []
    for k in (14, 17):
        tr = simulate(sc, paths=2, seed=1, dt=2.0 ** -k, method="trapezoidal",
                      adaptive=False, progress=False)
        assert np.all(tr.status.values == 0)
        errs.append(float(np.max(np.abs(tr.y.values - ref.y.values))))
    assert errs[1] < errs[0]
    assert errs[1] < 1e-5


def test_step_underflow_is_told_apart():
    # dt_min = 1e-4 with rtol 1e-9: the stiff start needs far smaller steps
    ds = simulate("vehicles", paths=2, method="trapezoidal", noise_scale=0.0, rtol=1e-9,
                  atol=1e-12, dt_min=1e-4, **SHORT)
    assert np.all(ds.status.values == kstatus.STEP_UNDERFLOW)
    assert np.all(np.isfinite(ds.step_underflow_time.values))
    assert np.all(np.isnan(ds.funnel_exit_time.values))
    assert np.all(np.isnan(ds.diverged_time.values))
    np.testing.assert_array_equal(ds.step_underflow_time.values, ds.stop_time.values)


@pytest.mark.slow  # a user leader: compiles the implicit loop of a generated kernel (minutes)
def test_funnel_exit_is_located_with_z_beyond_sigma():
    """A leader jump of 5 at t = 0.01 s (not a breakpoint of the loop: a user function)
    puts every |z_i1| above sigma.  The implicit loop refines the step that crosses it
    until it is below dt_min, ends the path with one explicit step there, and records a
    funnel exit within 4 dt_min after 0.01 s whose state has |z| >= sigma."""
    import tomllib

    from fuzzybct._kernel import loop_adaptive  # noqa: F401
    from fuzzybct._kernel.rng import path_keys
    from fuzzybct.config import parse_scenario

    d = tomllib.loads(load_scenario("vehicles").to_toml())
    d["leader_signal"] = {"kind": "function", "function": "leaders:step_at_10ms"}
    sc = parse_scenario(d).replace(horizon=0.015, record_every=3e-3, noise_scale=0.0,
                                   method="trapezoidal")
    ds = simulate(sc, paths=2, progress=False)
    assert np.all(ds.status.values == kstatus.FUNNEL_EXIT)
    np.testing.assert_array_equal(ds.funnel_exit_time.values, ds.stop_time.values)
    t_exit = ds.funnel_exit_time.values
    assert np.all((t_exit > 0.01) & (t_exit <= 0.01 + 4 * sc.dt_min))
    assert np.all(ds.stop_agent.values >= 1)
    assert np.all(np.isnan(ds.diverged_time.values))
    assert np.all(np.isnan(ds.step_underflow_time.values))
    # the same run through the loop: its final state is the state at the stop
    mod, m = simmod._kernel_model(sc, noise_scale=0.0, mu_clip=1.0)
    la = simmod._adaptive_module(mod)
    run = la.LaneRun(m._replace(rtol=sc.rtol, atol=sc.atol), path_keys(0, 2),
                     simmod.initial_state(sc), sc.horizon, "trapezoidal", adaptive=True,
                     dt_min=sc.dt_min, lanes=2, rec_t=ds.time.values)
    run.advance(sc.horizon)
    np.testing.assert_array_equal(run.per_path("stop_time"), t_exit)
    X = run.state()
    for p in range(2):
        r = simmod.closed_loop_rhs(sc, X[:, p], float(t_exit[p]))
        assert r["status"] == 1
        i = int(ds.stop_agent.values[p]) - 1
        assert abs(r["z"][i]) >= float(sc.performance(float(t_exit[p])))


@pytest.mark.parametrize("kw, field", [
    (dict(rtol=0.0), "simulation.rtol"),
    (dict(atol=-1.0), "simulation.atol"),
    (dict(dt_min=1e-3, dt_max=1e-4), "simulation.dt_max"),
    (dict(method="implicit-em"), "method"),
])
def test_bad_implicit_options_are_one_line(kw, field, monkeypatch):
    monkeypatch.setattr(simmod, "_kernel_model", None)   # refused before any compile
    with pytest.raises(ScenarioError) as info:
        simulate("vehicles", horizon=0.001, **kw)
    msg = str(info.value)
    assert field in msg and "\n" not in msg
    if "method" in kw:
        assert "'trapezoidal'" in msg and "retired" in msg


def test_implicit_method_refuses_brownian_substeps():
    with pytest.raises(ScenarioError, match="brownian_substeps"):
        simulate("vehicles", horizon=0.001, method="trapezoidal", brownian_substeps=2)


def _user_vehicles(bad_agent=None, nan_below=None, additive=True):
    """vehicles with its dynamics given as a user function (a generated kernel package);
    agent `bad_agent` (0-based) has a NaN drift, everywhere or where its position is
    below `nan_below`."""
    import tomllib

    from fuzzybct.config import parse_scenario

    d = tomllib.loads(load_scenario("vehicles").to_toml())
    n = len(d["agents"]["x0"])
    d["agents"]["model"] = "user_models:vehicle_copy"
    d["agents"]["order"] = 2
    d["agents"]["noise_dim"] = 1
    if additive:
        d["agents"]["additive_noise"] = True      # as the built-in vehicle's g_2 = S / m
    bad = 1.0 if nan_below is None else -float(nan_below)
    d["agents"]["params"] = [[0.5, 0.5, 0.02, 10.0, 0.1, bad if i == bad_agent else 0.0]
                             for i in range(n)]
    return parse_scenario(d)


def test_user_model_packages_route_the_implicit_schemes_to_their_own_rhs():
    """Without compiling: the generated package's implicit loop is its own module, and
    the block right-hand side its schemes call is the generated package's (which calls
    the user's dynamics), not the built-in one."""
    import numba

    from fuzzybct._kernel import compile as kcompile

    sc = _user_vehicles()
    mod, m = simmod._kernel_model(sc, noise_scale=1.0, mu_clip=1.0)
    pkg = mod.__name__.rsplit(".", 1)[0]
    assert pkg != "fuzzybct._kernel"
    la = simmod._adaptive_module(mod)
    assert la.__name__ == pkg + ".loop_adaptive"
    import importlib

    problems = importlib.import_module(pkg + ".schemes.problems")
    assert la.theta_core.py_func.__module__ == pkg + ".schemes.theta"
    for gen in (problems._block_rhs, problems._network_rhs):
        impl = gen(numba.typeof(m), *([None] * (7 if gen is problems._block_rhs else 6)))
        called = [c.cell_contents for c in impl.__closure__]
        assert [getattr(c, "py_func", c).__module__ for c in called] == [pkg + ".rhs"]
    assert kcompile.builtin_id(sc.agents[0].dynamics) is None


@pytest.mark.slow  # compiles the implicit loop of a generated kernel (minutes)
def test_user_model_runs_the_implicit_schemes():
    kw = dict(paths=2, seed=2, horizon=0.01, record_every=5e-3, noise_scale=0.3,
              method="trapezoidal", progress=False)
    ref = simulate(load_scenario("vehicles"), **kw)
    good = simulate(_user_vehicles(), **kw)
    # the user copy is the built-in vehicle with the same arithmetic (a loop that called
    # the built-in kernel's stub for a user id would see f = 0 and another trajectory)
    np.testing.assert_array_equal(good.x.values, ref.x.values)
    np.testing.assert_array_equal(good.accepted_steps.values, ref.accepted_steps.values)
    # both reject on err (the copy declares its noise additive, as the built-in vehicle's);
    # without the declaration a user's model is not assumed additive, and does not
    assert ref.attrs["rejects_on_error"] == 1 and good.attrs["rejects_on_error"] == 1
    plain = simulate(_user_vehicles(additive=False), **kw)
    assert plain.attrs["rejects_on_error"] == 0
    # its NaN drift (p[5] > 0, agent 3) reaches the implicit loop: status 5 at t = 0
    # (simulate() refuses it before compiling; the loop is called directly)
    from fuzzybct._kernel.rng import path_keys

    bad = _user_vehicles(bad_agent=2)
    mod, m = simmod._kernel_model(bad, noise_scale=0.3, mu_clip=1.0)
    la = simmod._adaptive_module(mod)
    run = la.LaneRun(m, path_keys(2, 2), simmod.initial_state(_user_vehicles()), 0.01,
                     "trapezoidal", adaptive=True, lanes=2)
    run.advance(0.01)
    assert np.all(run.per_path("status") == kstatus.NONFINITE_DYNAMICS)
    assert np.all(run.per_path("stop_time") == 0.0)
    assert np.all(run.per_path("stop_agent") == 2)        # 0-based inside the kernel
    # a drift that turns NaN only on the way (agent 3's position falls from 0.3 to 0.264
    # over these 10 ms) is first met inside a Newton solve: the step reports status 5
    # with the agent, which the dataset names (1-based), not agent 0 or none
    late = simulate(_user_vehicles(bad_agent=2, nan_below=0.285), **kw)
    assert late.status.values.tolist() == [kstatus.NONFINITE_DYNAMICS] * 2
    assert np.all((late.stop_time.values > 0.0) & (late.stop_time.values < 0.01))
    assert late.stop_agent.values.tolist() == [3, 3]


def test_ctrl_c_keeps_the_finished_part(monkeypatch):
    from fuzzybct._kernel import loop_adaptive as la

    real, calls = la.LaneRun.advance, [0]

    def interrupted(self, t_stop):
        calls[0] += 1
        if calls[0] == 4:          # the compile call, then two chunks, then Ctrl-C
            raise KeyboardInterrupt
        real(self, t_stop)

    monkeypatch.setattr(la.LaneRun, "advance", interrupted)
    ds = simulate("vehicles", paths=2, method="trapezoidal", noise_scale=0.0,
                  horizon=0.01, record_every=1e-3, progress=False)
    assert ds.attrs["partial"] == 1
    # chunks of one record (11 records // 200 -> 1): t = 0, 1, 2 ms are recorded
    assert np.all(np.isfinite(ds.y.values[:, :3]))
    assert np.all(np.isnan(ds.y.values[:, 3:]))


def test_cli_run_and_check_take_the_implicit_flags(tmp_path):
    from typer.testing import CliRunner

    from fuzzybct.cli import app
    from fuzzybct.io import load_result

    out = tmp_path / "r.nc"
    res = CliRunner().invoke(app, ["run", "vehicles", "--method", "trapezoidal", "--fixed-step",
                                   "--dt", "1e-5", "--dt-min", "1e-9", "--horizon", "0.002",
                                   "--record-every", "1e-3", "--noise-scale", "0",
                                   "--out", str(out)])
    assert res.exit_code == 0, res.output
    text = " ".join(res.output.split())
    assert "method = trapezoidal" in text and "implicit steps, fixed dt 1e-05 s" in text
    ds = load_result(out)
    assert ds.attrs["adaptive"] == 0 and ds.attrs["dt_min"] == 1e-9
    assert int(ds.accepted_steps.values[0]) == 200
    res = CliRunner().invoke(app, ["check", "vehicles", "--method", "trapezoidal", "--rtol",
                                   "1e-4", "--atol", "1e-8", "--dt-max", "1e-3",
                                   "--no-diagnose"])
    assert res.exit_code == 0, res.output


@pytest.mark.slow  # about a minute: one path of a coupled network over 1 s at the printed noise
def test_a_sliding_row_of_an_antagonistic_cycle_does_not_stop_the_solver():
    """`vehicles-antagonistic` at the printed noise, path 14 of seed 0: with the pinned
    sgn rows tested exactly at the converged point, this path stopped with step underflow
    at 0.957 s while the loop was calm (|z_i1| / sigma <= 0.16, |u| <= 104), eta_11 of the
    antagonistic cycle 1 <-> 2 on its sgn surface.  Tested to within the Newton tolerance
    it runs on, and eta_11 keeps sliding (docs/results/coupled_vehicles_noise_off.md)."""
    ds = simulate("vehicles-antagonistic", paths=1, first_path=14, seed=0, dt=2**-17,
                  horizon=1.0, method="trapezoidal", rtol=1e-3, record_every=2**-10,
                  progress=False)
    assert np.isnan(ds.step_underflow_time.values[0])
    assert np.isnan(ds.funnel_exit_time.values[0]) and np.isnan(ds.diverged_time.values[0])
    assert np.isfinite(ds.z.values[0, -1]).all()
    late = ds.time.values > 0.9
    assert np.abs(ds.eta.values[0, late, 0, 0]).min() < 1e-4   # agent 1 on its sgn surface
