"""Units follow each follower's model: a vehicle in a mixed network is in m and N."""

from __future__ import annotations

import copy
import tomllib

import numpy as np
import pytest
import xarray as xr

from fuzzybct import plotting, stats
from fuzzybct._metadata import annotate
from fuzzybct._outcome import agent_units, model_units, per_agent
from fuzzybct.config import load_scenario, parse_scenario


def _mixed_scenario():
    """Four followers: numerical, chain (order 3), vehicle, chain."""
    d = copy.deepcopy(tomllib.loads(load_scenario("numerical").to_toml()))
    d["name"] = "mixed"
    d["agents"] = {"model": ["numerical", "chain", "vehicle", "chain"],
                   "order": [2, 3, 2, 3],
                   "params": [[0.2, 0.2, 0.2, 0.2, 6.0], [0.1, 0.05, 0.05],
                              [0.5, 0.5, 0.02, 10.0, 0.1], [0.1, 0.05, 0.05]],
                   "input_gains": [[1.0, 2.0], [1.0, -2.0], [2.0, 2.0], [-1.0, 3.0]],
                   "x0": [[0.1, 0.0], [-0.1, 0.0, 0.0], [0.2, 0.0], [0.3, 0.0, 0.0]]}
    d["controller"]["k"] = [[4, 4], [4, 5, 6], [12, 12], [12, 12, 12]]
    d["controller"]["tau"] = [[0.0125], [0.0125, 1e-4], [0.014], [0.0125, 1e-4]]
    return parse_scenario(d)


def _result(sc, paths=2, n_time=11):
    """A synthetic result of `sc` with the variables whose units depend on the models."""
    N, M, n = sc.n_agents, 2, max(a.order for a in sc.agents)
    t = np.linspace(0.0, 1.0, n_time)
    d3 = ("path", "time", "agent")
    rng = np.random.default_rng(0)
    return xr.Dataset(
        {"y": (d3, rng.normal(size=(paths, n_time, N))),
         "z": (d3, 0.01 * rng.normal(size=(paths, n_time, N))),
         "y_r": (("time",), np.sin(t)), "sigma": (("time",), 1.0 + 0 * t),
         "x": (d3 + ("state",), rng.normal(size=(paths, n_time, N, n))),
         "u": (d3 + ("actuator",), rng.normal(size=(paths, n_time, N, M))),
         "omega": (d3 + ("actuator",), rng.normal(size=(paths, n_time, N, M))),
         "iae_transient": (("path", "agent"), np.ones((paths, N))),
         "max_abs_z_after_settling": (("path", "agent"), np.ones((paths, N))),
         "max_abs_u": (("path", "agent"), np.ones((paths, N))),
         "funnel_exit_time": (("path",), np.full(paths, np.nan)),
         "diverged_time": (("path",), np.full(paths, np.nan))},
        coords={"path": np.arange(paths), "time": t, "agent": np.arange(1, N + 1),
                "actuator": np.arange(1, M + 1), "state": np.arange(1, n + 1),
                "gauge": ("agent", np.asarray(sc.graph.gauge, np.int64))},
        attrs={"scenario": sc.name, "scenario_toml": sc.to_toml(), "settling_time": 0.5,
               "sigma_inf": 0.05, "horizon": 1.0, "dt": 1e-5, "method": "euler-maruyama"})


def test_each_agent_of_a_mixed_network_has_its_models_units():
    ds = annotate(_result(_mixed_scenario()))
    assert [u["output"] for u in agent_units(ds)] == ["1", "1", "m", "1"]
    for name, unit in (("y", "m"), ("z", "m"), ("iae_transient", "m s"), ("u", "N"),
                       ("omega", "N"), ("max_abs_u", "N"), ("x", "m, m/s")):
        per = ds[name].attrs["units_per_agent"].split("; ")
        assert per[2] == unit, name   # the vehicle, agent 3
        assert all(u == ("s" if name == "iae_transient" else "1")
                   for i, u in enumerate(per) if i != 2), name
    assert ds.y.attrs["units"] == "1 (agents 1, 2, 4); m (agent 3)"
    assert ds.u.attrs["units"] == "1 (agents 1, 2, 4); N (agent 3)"
    assert ds.funnel_exit_time.attrs["units"] == "s"
    assert "units_per_agent" not in ds.y_r.attrs   # no agent dimension: one text
    assert model_units(ds) == ("1 (agents 1, 2, 4); m (agent 3)",
                               "1 (agents 1, 2, 4); N (agent 3)")
    s = stats.summarize(ds)
    assert s.max_abs_u.attrs["units"] == "1 (agents 1, 2, 4); N (agent 3)"


@pytest.mark.parametrize("scenario, y, u, x", [("vehicles", "m", "N", "m, m/s"),
                                               ("numerical", "1", "1", "1")])
def test_one_model_networks_have_one_unit(scenario, y, u, x):
    ds = annotate(_result(load_scenario(scenario)))
    assert (ds.y.attrs["units"], ds.u.attrs["units"], ds.x.attrs["units"]) == (y, u, x)
    assert ds.iae_transient.attrs["units"] == ("m s" if y == "m" else "s")
    assert "units_per_agent" not in ds.y.attrs


def test_figures_label_a_mixed_network_per_agent():
    ds = annotate(_result(_mixed_scenario()))
    fig = plotting.plot_outputs(ds)
    assert fig.axes[0].get_ylabel() == "output $y_i$ [- (agents 1, 2, 4); m (agent 3)]"
    assert plotting.plot_actuators(ds, 3).axes[0].get_ylabel().endswith("[N]")  # the vehicle
    assert plotting.plot_actuators(ds, 2).axes[0].get_ylabel().endswith("[-]")


def test_per_agent_text():
    assert per_agent(["m", "m"]) == "m"
    assert per_agent(["m", "1", "m"]) == "m (agents 1, 3); 1 (agent 2)"
    assert per_agent([]) == "1"
