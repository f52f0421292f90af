"""Tests of fuzzybct.config: the built-in scenarios, broadcasting, TOML round trip, replace."""

from __future__ import annotations

import copy
import tomllib
from importlib import resources

import numpy as np
import pytest

from fuzzybct.config import (ControllerParams, Scenario, builtin_scenarios, load_scenario,
                             parse_scenario)
from fuzzybct.errors import ScenarioError
from fuzzybct.faults import FaultSchedule
from fuzzybct.performance import ClassicFTPF, ImprovedFTPF

#: R13 / Section VI: what each built-in scenario must be.
EXPECTED = {
    # name: (hbar of L + B, b, off-diagonal a_im != 0 as {(i, m): a_im} 1-based, T_s, rate)
    "numerical": (1.0, [1, -1, 1, 1], {(3, 4): 1, (4, 3): 1}, 0.8, 4),
    "numerical-leader-only": (1.0, [1, -1, 1, 1], {}, 0.8, 4),
    "numerical-antagonistic": (1.0, [1, -1, 1, 1],
                               {(3, 4): 1, (4, 3): 1, (1, 2): -1, (2, 1): -1}, 0.8, 4),
    "vehicles": (2.0, [2, -2, 2, 2], {}, 1.5, 6),
    "vehicles-cooperative": (2.0, [2, -2, 2, 2], {(3, 4): 1, (4, 3): 1}, 1.5, 6),
    "vehicles-antagonistic": (2.0, [2, -2, 2, 2],
                              {(3, 4): 1, (4, 3): 1, (1, 2): -1, (2, 1): -1}, 1.5, 6),
}


def _raw(name: str) -> dict:
    text = (resources.files("fuzzybct.scenarios") / f"{name}.toml").read_text(encoding="utf-8")
    return tomllib.loads(text)


# --------------------------------------------------------------------------
# built-in scenarios
# --------------------------------------------------------------------------

def test_builtin_list():
    assert builtin_scenarios() == sorted(EXPECTED)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_builtin_loads_with_the_papers_facts(name):
    hbar, b, edges, ts, rate = EXPECTED[name]
    sc = load_scenario(name)
    assert isinstance(sc, Scenario)
    assert sc.name == name and sc.source == name
    assert sc.n_agents == 4
    assert [a.order for a in sc.agents] == [2, 2, 2, 2]
    assert [a.n_actuators for a in sc.agents] == [2, 2, 2, 2]
    # partition of Lemma 2 (R13): V1 = {1, 3, 4}, V2 = {2} (0-based in the API)
    assert sc.graph.partition == ([0, 2, 3], [1])
    assert list(sc.graph.gauge) == [1, -1, 1, 1]
    assert sc.graph.hbar == pytest.approx(hbar, rel=1e-9)
    np.testing.assert_array_equal(sc.graph.leader, b)
    want = np.zeros((4, 4))
    for (i, m), w in edges.items():
        want[i - 1, m - 1] = w
    np.testing.assert_array_equal(sc.graph.adjacency, want)
    # the funnel of Lemma 4 and the comparison FTPF (R2)
    assert isinstance(sc.performance, ImprovedFTPF)
    assert (sc.performance.sigma0, sc.performance.sigma_inf) == (1.05, 0.05)
    assert sc.performance.settling_time == ts and sc.performance.rate == rate
    assert isinstance(sc.comparison, ClassicFTPF)
    assert sc.comparison.settling_time == ts
    # eq. (42) over the 20 s horizon (R11, R15): two windows per actuator and agent
    assert sc.horizon == 20.0
    assert sc.faults == FaultSchedule.periodic_paper(4, 20.0)
    assert len(sc.controller) == 4 and all(isinstance(c, ControllerParams)
                                           for c in sc.controller)
    assert len(sc.drift_basis.centers) == 7 and len(sc.diffusion_basis.centers) == 7
    assert sc.reconstruction.startswith("R13")


def test_numerical_controller_as_printed():
    sc = load_scenario("numerical")
    ks = [c.k.tolist() for c in sc.controller]
    assert ks == [[4, 4], [4, 4], [12, 12], [12, 12]]
    c = sc.controller[0]
    assert c.tau.tolist() == [0.0125]
    np.testing.assert_array_equal(c.eps, [[0.5, 0.1, 0.5, 0.1]] * 2)
    assert (c.delta, c.delta_bar, c.Gamma, c.Gamma_bar, c.Psi, c.Psi_bar) == (
        4, 0.5, 4, 0.4, 5, 0.2)
    assert sc.agents[0].input_gains == (1.0, 2.0)
    assert [a.x0 for a in sc.agents] == [(0.1, 0.0), (-0.1, 0.0), (0.2, 0.0), (0.3, 0.0)]


def test_vehicles_model_as_printed():
    sc = load_scenario("vehicles")
    a = sc.agents[0]
    assert a.name == "vehicle" and a.input_gains == (2.0, 2.0)
    assert a.params == (0.5, 0.5, 0.02, 10.0, 0.1)
    assert [c.k.tolist() for c in sc.controller] == [[5, 5]] * 4


def test_load_by_path_names_the_file(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text((resources.files("fuzzybct.scenarios") / "numerical.toml")
                    .read_text(encoding="utf-8"))
    sc = load_scenario(path)
    assert sc.source == str(path)
    assert load_scenario(str(path)).graph.hbar == 1.0


# --------------------------------------------------------------------------
# broadcasting rules
# --------------------------------------------------------------------------

def _with(**controller) -> Scenario:
    raw = _raw("numerical")
    raw["controller"].update(controller)
    return parse_scenario(raw)


def test_scalar_broadcasts_to_every_agent_and_step():
    sc = _with(k=7, tau=0.02, **{"lambda": 0.5}, delta=3, Psi_bar=0.7)
    for c in sc.controller:
        assert c.k.tolist() == [7.0, 7.0]
        assert c.lam.tolist() == [0.5, 0.5]
        assert c.tau.tolist() == [0.02]          # n - 1 command filters
        assert c.delta == 3.0 and c.Psi_bar == 0.7
        assert isinstance(c.delta, float)


def test_flat_list_is_per_agent():
    sc = _with(k=[1, 2, 3, 4], tau=[0.1, 0.2, 0.3, 0.4], delta=[5, 6, 7, 8],
               eps_u=[0.1, 0.2, 0.3, 0.4])
    assert [c.k.tolist() for c in sc.controller] == [[1, 1], [2, 2], [3, 3], [4, 4]]
    assert [c.tau.tolist() for c in sc.controller] == [[0.1], [0.2], [0.3], [0.4]]
    assert [c.delta for c in sc.controller] == [5, 6, 7, 8]
    assert [c.eps_u for c in sc.controller] == [0.1, 0.2, 0.3, 0.4]


def test_list_of_lists_is_per_agent_per_step():
    sc = _with(k=[[1, 2], [3, 4], [5, 6], [7, 8]],
               **{"lambda": [[0.1, 0.2], [0.3], [0.4, 0.5], [0.6, 0.7]]})
    assert [c.k.tolist() for c in sc.controller] == [[1, 2], [3, 4], [5, 6], [7, 8]]
    # a row of one value applies to every step of that agent
    assert [c.lam.tolist() for c in sc.controller] == [[0.1, 0.2], [0.3, 0.3], [0.4, 0.5],
                                                       [0.6, 0.7]]
    assert all(c.k.dtype == float for c in sc.controller)


def test_vector_fields_flat_and_per_agent():
    sc = _with(eps=[[1, 2, 3, 4], [5, 6, 7, 8], [1, 1, 1, 1], [2, 2, 2, 2]])
    assert sc.controller[1].eps.shape == (2, 4)
    np.testing.assert_array_equal(sc.controller[1].eps, [[5, 6, 7, 8]] * 2)
    sc = _with(eps=[0.4, 0.3, 0.2, 0.1])
    for c in sc.controller:
        np.testing.assert_array_equal(c.eps, [[0.4, 0.3, 0.2, 0.1]] * 2)
    raw = _raw("numerical")
    raw["agents"]["input_gains"] = [[1, 2], [1, -2], [3, 4], [0.5, 0.5]]
    sc = parse_scenario(raw)
    assert [a.input_gains for a in sc.agents] == [(1, 2), (1, -2), (3, 4), (0.5, 0.5)]
    assert sc.agents[1].input_signs.tolist() == [1, -1]


@pytest.mark.parametrize("field, value, fragment", [
    ("k", [1, 2, 3], "N = 4"),
    ("k", [[1, 2], [3, 4], [5, 6]], "N = 4"),
    ("k", [[1, 2, 3], [3, 4], [5, 6], [7, 8]], "needs 2 values"),
    ("tau", [[0.1, 0.2], [0.1], [0.1], [0.1]], "needs 1 values"),
    ("delta", [1, 2], "N = 4"),
    ("eps", [[1, 2, 3, 4]] * 3, "N = 4"),
])
def test_broadcast_length_errors(field, value, fragment):
    with pytest.raises(ScenarioError, match=fragment) as info:
        _with(**{field: value})
    assert info.value.field == f"controller.{field}"


# --------------------------------------------------------------------------
# TOML round trip and replace
# --------------------------------------------------------------------------

def _same(a: Scenario, b: Scenario) -> None:
    assert (a.name, a.description, a.reconstruction) == (b.name, b.description, b.reconstruction)
    np.testing.assert_array_equal(a.graph.adjacency, b.graph.adjacency)
    np.testing.assert_array_equal(a.graph.leader, b.graph.leader)
    assert a.leader == b.leader
    assert a.performance == b.performance and a.comparison == b.comparison
    assert a.agents == b.agents
    assert len(a.controller) == len(b.controller)
    for ca, cb in zip(a.controller, b.controller):
        for f in ("k", "eps", "lam", "tau"):
            np.testing.assert_array_equal(getattr(ca, f), getattr(cb, f))
        for f in ("delta", "delta_bar", "Gamma", "Gamma_bar", "Psi", "Psi_bar", "eps_tanh",
                  "eps_u", "theta_hat0", "vartheta_hat0", "phi_hat0"):
            assert getattr(ca, f) == getattr(cb, f)
    np.testing.assert_array_equal(a.drift_basis.centers, b.drift_basis.centers)
    np.testing.assert_array_equal(a.diffusion_basis.centers, b.diffusion_basis.centers)
    assert a.faults == b.faults
    assert (a.horizon, a.dt, a.noise_scale, a.record_every, a.method) == (
        b.horizon, b.dt, b.noise_scale, b.record_every, b.method)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_to_toml_round_trips(name):
    sc = load_scenario(name)
    text = sc.to_toml()
    back = parse_scenario(tomllib.loads(text))
    _same(sc, back)
    assert back.to_toml() == text


def test_to_toml_round_trips_after_replace():
    sc = load_scenario("numerical").replace(dt=2e-6, horizon=3.0, ftpf="classic")
    _same(sc, parse_scenario(tomllib.loads(sc.to_toml())))


def test_replace_dt_and_ftpf():
    sc = load_scenario("numerical")
    new = sc.replace(dt=2e-6, ftpf="classic")
    assert new.dt == 2e-6 and sc.dt == 1e-5          # the original is unchanged
    assert isinstance(new.performance, ClassicFTPF)   # the comparison FTPF drives the loop
    assert new.performance == sc.comparison
    assert isinstance(new.comparison, ImprovedFTPF)   # ... and the paper's one is kept
    assert new.comparison == sc.performance
    assert new.raw["simulation"]["dt"] == 2e-6
    assert new.raw["performance"]["kind"] == "classic"
    # everything else is the same
    assert (new.horizon, new.noise_scale, new.method) == (sc.horizon, sc.noise_scale, sc.method)
    assert new.agents == sc.agents and new.faults == sc.faults
    np.testing.assert_array_equal(new.graph.adjacency, sc.graph.adjacency)


def test_replace_improved_and_none_change_nothing():
    sc = load_scenario("vehicles")
    same = sc.replace(ftpf="improved")
    assert same.performance == sc.performance and same.comparison == sc.comparison
    _same(sc.replace(), sc)


def test_replace_horizon_recomputes_the_fault_schedule():
    sc = load_scenario("numerical").replace(horizon=7.0)
    assert sc.horizon == 7.0
    assert sc.faults == FaultSchedule.periodic_paper(4, 7.0)
    assert sc.faults.windows(0, 0) == [(5.0, 10.0, "TLOE")]


def test_replace_classic_without_comparison_table():
    raw = _raw("numerical")
    del raw["comparison_performance"]
    sc = parse_scenario(raw).replace(ftpf="classic")
    assert isinstance(sc.performance, ClassicFTPF)
    assert (sc.performance.sigma0, sc.performance.sigma_inf, sc.performance.settling_time) == (
        1.05, 0.05, 0.8)


@pytest.mark.parametrize("kw, field", [
    ({"ftpf": "fancy"}, "ftpf"),
    ({"method": "rk4"}, "method"),
    ({"dt": 0.0}, "simulation.dt"),
    ({"dt": 30.0}, "simulation.dt"),
    ({"horizon": -1.0}, "simulation.horizon"),
    ({"noise_scale": -0.5}, "simulation.noise_scale"),
    ({"record_every": 0.0}, "simulation.record_every"),
    ({"stages": 0}, "simulation.stages"),
    ({"stages": 201}, "simulation.stages"),
])
def test_replace_refuses_bad_values(kw, field):
    with pytest.raises(ScenarioError) as info:
        load_scenario("numerical").replace(**kw)
    assert info.value.field == field
    assert repr(next(iter(kw.values()))) in str(info.value)


def test_parse_does_not_keep_a_reference_to_the_input():
    raw = _raw("numerical")
    sc = parse_scenario(raw)
    raw["simulation"]["dt"] = 1.0
    assert sc.raw["simulation"]["dt"] == 1e-5


# --------------------------------------------------------------------------
# a heterogeneous network
# --------------------------------------------------------------------------

HETERO = """
name = "hetero"
description = "order-2 numerical and vehicle agents with an order-3 chain"

[graph]
leader = [1, -1, 1]
edges = [[3, 2, -1], [1, 3, 0.5]]

[leader_signal]
kind = "constant"
value = 0.0

[performance]
sigma0 = 1.05
sigma_inf = 0.05
rate = 4
settling_time = 0.8

[agents]
model = ["numerical", "vehicle", "chain"]
order = [2, 2, 3]
params = [[0.2, 0.2, 0.2, 0.2, 6.0], [0.5, 0.5, 0.02, 10.0, 0.1], [0.1, 0.05, 0.05]]
input_gains = [[1, 2], [2, 2], [1, -1]]
noise_dim = [1, 1, 2]
x0 = [[0.1, 0.0], [-0.1, 0.0], [0.2, 0.0, 0.0]]

[controller]
k = [[4, 4], [5, 5], [3, 4, 5]]
tau = [[0.01], [0.02], [0.01, 0.03]]
lambda = [0.01, 0.01, 0.02]
eps = [[0.5, 0.1, 0.5, 0.1], [0.5, 0.1, 0.5, 0.1], [0.4, 0.1, 0.4, 0.1]]
eps_tanh = 0.1
eps_u = [0.1, 0.2, 0.3]
delta = [4, 1, 2]
delta_bar = 0.5
Gamma = [4, 1, 2]
Gamma_bar = 0.4
Psi = [5, 1, 2]
Psi_bar = 0.2

[[faults.windows]]
agent = 3
actuator = 1
start = 5.0
end = 10.0
kind = "TLOE"
nu = 1.0

[[faults.windows]]
agent = 3
actuator = 2
start = 2.0
kind = "PLOE"
rho = 0.5

[simulation]
horizon = 2.0
dt = 1e-5
"""


def _hetero_raw() -> dict:
    return tomllib.loads(HETERO)


def test_heterogeneous_scenario_loads():
    sc = parse_scenario(_hetero_raw(), source="hetero.toml")
    assert sc.n_agents == 3
    assert [a.name for a in sc.agents] == ["numerical", "vehicle", "chain"]
    # only the vehicle's diffusion (g_2 = S / m) is independent of the state
    assert [a.additive_noise for a in sc.agents] == [False, True, False]
    assert [a.order for a in sc.agents] == [2, 2, 3]
    assert [a.noise_dim for a in sc.agents] == [1, 1, 2]
    assert sc.agents[2].x0 == (0.2, 0.0, 0.0)
    assert sc.agents[2].input_signs.tolist() == [1, -1]
    assert [c.k.tolist() for c in sc.controller] == [[4, 4], [5, 5], [3, 4, 5]]
    assert [c.tau.tolist() for c in sc.controller] == [[0.01], [0.02], [0.01, 0.03]]
    assert [c.lam.tolist() for c in sc.controller] == [[0.01] * 2, [0.01] * 2, [0.02] * 3]
    assert sc.controller[2].eps.shape == (3, 4)
    assert [c.delta for c in sc.controller] == [4, 1, 2]
    assert [c.eps_u for c in sc.controller] == [0.1, 0.2, 0.3]
    # graph from edges: a_32 = -1 (antagonistic: 2 is in the other group), a_13 = 0.5
    assert sc.graph.adjacency[2, 1] == -1 and sc.graph.adjacency[0, 2] == 0.5
    assert sc.graph.partition == ([0, 2], [1])
    # the explicit windows: one TLOE at a time, a permanent PLOE (no end)
    assert len(sc.faults) == 2
    assert sc.faults.windows(2, 1) == [(2.0, float("inf"), "PLOE")]
    # round trip
    _same(sc, parse_scenario(tomllib.loads(sc.to_toml())))


def test_heterogeneous_per_agent_order_mismatch_is_refused():
    raw = _hetero_raw()
    raw["agents"]["x0"][2] = [0.2, 0.0]
    with pytest.raises(ScenarioError, match=r"length 3.*agent 3") as info:
        parse_scenario(raw)
    assert info.value.field == "agents.x0"
    raw = _hetero_raw()
    raw["controller"]["k"][2] = [3, 4]
    with pytest.raises(ScenarioError, match=r"agent 3 \(order 3\) needs 3 values"):
        parse_scenario(raw)


def test_parse_names_the_source():
    raw = _raw("numerical")
    raw["simulation"]["dt"] = -1.0
    with pytest.raises(ScenarioError) as info:
        parse_scenario(copy.deepcopy(raw), source="here.toml")
    assert str(info.value).startswith("here.toml: simulation.dt = -1.0: ")
    assert info.value.source == "here.toml"


# --------------------------------------------------------------------------
# user functions ("module:function")
# --------------------------------------------------------------------------

USER_MODULE = """
import numpy as np

def leader(t):
    return 0.5 * np.sin(2.0 * t), np.cos(2.0 * t)

def leader_scalar(t):
    return 1.0

def leader_nan(t):
    return np.nan, 0.0

def dynamics(x, p, f, g):
    for j in range(x.shape[0]):
        f[j] = p[0] * x[j]
        g[j, 0] = 0.0
"""


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    (tmp_path / "fuzzybct_user_mod.py").write_text(USER_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield "fuzzybct_user_mod"
    import sys
    sys.modules.pop("fuzzybct_user_mod", None)


def test_user_leader_and_model_load(user_module):
    raw = _raw("numerical")
    raw["leader_signal"] = {"kind": "function", "function": f"{user_module}:leader"}
    raw["agents"].update(model=f"{user_module}:dynamics", order=2, params=[0.1])
    sc = parse_scenario(raw)
    y, yd = sc.leader(np.array([0.0, 0.25]))
    np.testing.assert_allclose(y, 0.5 * np.sin([0.0, 0.5]))
    np.testing.assert_allclose(yd, np.cos([0.0, 0.5]))
    f, g = sc.agents[0].drift_diffusion([1.0, 2.0])
    np.testing.assert_allclose(f, [0.1, 0.2])
    assert sc.agents[0].params == (0.1,)


@pytest.mark.parametrize("fn, fragment", [
    ("leader_scalar", "t = 0 failed"),
    ("leader_nan", "not finite"),
    ("no_such_function", "has no function"),
])
def test_user_leader_errors(user_module, fn, fragment):
    raw = _raw("numerical")
    raw["leader_signal"] = {"kind": "function", "function": f"{user_module}:{fn}"}
    with pytest.raises(ScenarioError, match=fragment) as info:
        parse_scenario(raw)
    assert info.value.field == "leader_signal.function"


def test_user_model_needs_order_and_gains(user_module):
    raw = _raw("numerical")
    raw["agents"]["model"] = f"{user_module}:dynamics"
    with pytest.raises(ScenarioError, match="needs 'order'"):
        parse_scenario(raw)
    raw["agents"]["order"] = 2
    del raw["agents"]["input_gains"]
    with pytest.raises(ScenarioError, match="needs 'input_gains'"):
        parse_scenario(raw)


def test_additive_noise_is_declared_per_agent_and_checked_for_built_ins():
    from fuzzybct.simulation import rejects_on_error

    assert all(a.additive_noise for a in load_scenario("vehicles").agents)
    assert not any(a.additive_noise for a in load_scenario("numerical").agents)
    assert rejects_on_error(load_scenario("vehicles"), 1.0)
    assert not rejects_on_error(load_scenario("numerical"), 1.0)
    assert rejects_on_error(load_scenario("numerical"), 0.0)      # no noise: always
    # a vehicle may be run without rejection (false), never a numerical agent with it
    raw = tomllib.loads(load_scenario("vehicles").to_toml())
    raw["agents"]["additive_noise"] = False
    assert not rejects_on_error(parse_scenario(raw), 1.0)
    raw = tomllib.loads(load_scenario("numerical").to_toml())
    raw["agents"]["additive_noise"] = [True, False, False, False]
    with pytest.raises(ScenarioError) as info:
        parse_scenario(raw)
    assert info.value.field == "agents.additive_noise"
    assert "depends on the state" in str(info.value)
