"""The scenario schema documents itself, and the time grid is exact or refused."""

from __future__ import annotations

import copy
import json
import re
import tomllib
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from fuzzybct import ScenarioError
from fuzzybct.cli import app
from fuzzybct.config import (check_time_grid, load_scenario, parse_scenario, record_times,
                             schema_json, schema_rows, schema_text)

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "custom_network.toml"
SHIPPED = sorted((ROOT / "src" / "fuzzybct" / "scenarios").rglob("*.toml")) + sorted(
    (ROOT / "examples").glob("*.toml"))


# --------------------------------------------------------------------------
# the schema
# --------------------------------------------------------------------------

def test_every_field_has_a_description_and_a_unit():
    rows = schema_rows()
    assert len(rows) > 60
    for r in rows:
        assert len(r["description"]) > 8, r["key"]
        assert r["units"], r["key"]
    keys = {r["key"] for r in rows}
    assert {"graph.edges", "faults.windows[].kind", "agents.order", "controller.lambda",
            "simulation.record_every"} <= keys
    # the meaning of an edge is in the schema, not only in an error message
    edges = next(r for r in rows if r["key"] == "graph.edges")
    assert "follower i receives from follower m" in edges["description"]


def test_schema_command_prints_text_and_json():
    runner = CliRunner()
    res = runner.invoke(app, ["schema"])
    assert res.exit_code == 0
    assert "simulation.dt : number, default 1e-05" in res.output
    assert "unit: s" in res.output and "one of 'euler-maruyama'" in res.output
    res = runner.invoke(app, ["schema", "--json"])
    assert res.exit_code == 0
    js = json.loads(res.output)
    assert js == schema_json()
    sim = js["$defs"]["SimulationCfg"]["properties"]["dt"]
    assert sim["units"] == "s" and "description" in sim
    assert schema_text().count("\n") > 100


def _keys(obj, prefix=""):
    """Dotted keys of a parsed TOML document (array-of-table entries as ``key[]``)."""
    out = set()
    for k, v in obj.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.add(key)
            out |= _keys(v, key + ".")
        elif isinstance(v, list) and v and all(isinstance(e, dict) for e in v):
            out.add(key)
            for e in v:
                out |= _keys(e, key + "[].")
        else:
            out.add(key)
    return out


def test_the_annotated_example_uses_every_field_and_loads():
    data = tomllib.loads(EXAMPLE.read_text())
    used = _keys(data)
    every = {r["key"] for r in schema_rows()}
    # pairs that exclude each other (adjacency / edges, periodic / windows) and the
    # parameters of the FTPF kinds not chosen: given in comments, checked below
    alternatives = {"graph.adjacency", "faults.periodic", "faults.periodic.period",
                    "faults.periodic.nu", "faults.periodic.rho", "performance.power",
                    "performance.decay", "comparison_performance.rate",
                    "comparison_performance.decay",
                    "comparison_performance.allow_rate_below_one"}
    assert every - used - alternatives == set()
    text = EXAMPLE.read_text()
    for key in ("adjacency =", "[faults.periodic]", "period =", "nu =", "rho =", "decay ="):
        assert re.search(rf"^#.*{re.escape(key)}", text, re.M), key
    sc = load_scenario(EXAMPLE)
    assert sc.n_agents == 6 and {a.order for a in sc.agents} == {3}
    assert sorted(np.unique(sc.graph.gauge)) == [-1, 1]          # two groups
    assert len(sc.faults) >= 2 and sc.leader.kind == "function"


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_shipped_files_cite_only_what_ships(path):
    comments = "\n".join(line.split("#", 1)[1] for line in path.read_text().splitlines()
                         if "#" in line)
    assert "DESIGN" not in comments
    assert not re.search(r"\bR\d+\b", comments), path.name


# --------------------------------------------------------------------------
# the time grid
# --------------------------------------------------------------------------

def _with_sim(**sim):
    d = tomllib.loads(load_scenario("numerical").to_toml())
    d = copy.deepcopy(d)
    d["simulation"].update(sim)
    return d


@pytest.mark.parametrize("sim,field,nearest", [
    # dt does not divide the horizon: the run used to end early (0.0099 for 0.01)
    ({"horizon": 0.01, "dt": 3e-4}, "simulation.horizon", "horizon = 0.0099 or 0.0102"),
    # record_every below dt used to be raised to dt silently
    ({"horizon": 0.01, "dt": 1e-5, "record_every": 1e-6}, "simulation.record_every",
     "1e-05 or 2e-05"),
    # record_every not a multiple of dt used to be rounded (0.0012300000000000002)
    ({"horizon": 0.01, "dt": 1e-5, "record_every": 0.0012345}, "simulation.record_every",
     "0.00123 or 0.00124"),
])
def test_a_grid_that_cannot_be_followed_is_refused_with_the_nearest_values(sim, field,
                                                                           nearest):
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(_with_sim(**sim))
    assert exc.value.field == field
    assert "nearest valid" in str(exc.value) and nearest in str(exc.value)


def test_the_refusal_reaches_simulate_overrides():
    from fuzzybct.simulation import simulate

    with pytest.raises(ScenarioError, match="simulation.record_every"):
        simulate("numerical", horizon=0.01, dt=1e-5, record_every=1e-6)


def test_valid_grids_pass():
    assert check_time_grid(20.0, 1e-5, 1e-3) == 2_000_000
    assert check_time_grid(0.99, 3e-5, 3e-3) == 33_000
    assert check_time_grid(0.01, 1e-5, 0.01) == 1000  # once per horizon: t = 0 and the end


def test_a_record_interval_longer_than_the_horizon_is_refused():
    # it used to store t = 0 only, without a word
    with pytest.raises(ScenarioError, match=r"simulation.record_every = 1.0: is longer than "
                                            r"the horizon = 0.01 s: only t = 0 would be "
                                            r"stored"):
        check_time_grid(0.01, 1e-5, 1.0)
    with pytest.raises(ScenarioError, match=r"simulation.record_every = 0.5: is longer"):
        load_scenario("numerical").replace(record_every=0.5, horizon=0.01)
    # a shorter horizon alone lowers the scenario's own interval to it
    sc = load_scenario("numerical").replace(horizon=1e-4)
    assert sc.record_every == 1e-4 and sc.horizon == 1e-4
    assert load_scenario("numerical").replace(horizon=0.5).record_every == 1e-3


@pytest.mark.parametrize("key, value", [("rtol", 5), ("rtol", 1.0), ("rtol", 0),
                                        ("rtol", 1e300), ("atol", 1.0),
                                        ("atol", -1e-6), ("atol", 0)])
def test_tolerances_outside_zero_one_are_refused_with_the_reason(key, value):
    with pytest.raises(ScenarioError) as info:
        load_scenario("numerical").replace(method="trapezoidal", **{key: value})
    msg = str(info.value)
    assert f"simulation.{key} = {value!r}: must be a finite number > 0 and < 1" in msg
    assert ("relative" if key == "rtol" else "absolute") + " tolerance" in msg
    # the schema says the same range
    assert f"0 < {key} < 1" in schema_text()


def test_recorded_times_are_the_decimal_grid():
    # the old k * stride * dt missed 10481 of these 20001 decimal times (0.3 ->
    # 0.30000000000000004), so ds.sel(time=0.3) raised KeyError
    t = record_times(20001, 100, 1e-5)
    want = np.array([float(f"{k / 1000:.3f}") for k in range(20001)])
    np.testing.assert_array_equal(t, want)
    assert np.flatnonzero(t == 1.0).tolist() == [1000]
