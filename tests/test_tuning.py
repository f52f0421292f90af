"""Tests of the tuner (fuzzybct.tuning, `fuzzybct tune`).

`numerical-antagonistic` with the printed gains loses the funnel at about 0.65 s
(DESIGN.md section 3, an independent prototype); with k = 12 for every agent, or
tau = 1e-3, it holds.  The tuner must find such a setting by itself.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from typer.testing import CliRunner

import fuzzybct.tuning as tunemod
from fuzzybct.cli import app
from fuzzybct.config import load_scenario
from fuzzybct.errors import ScenarioError
from fuzzybct.simulation import simulate
from fuzzybct.tuning import apply_params, parse_params, tune

RUN = dict(paths=1, noise_scale=0.0, horizon=1.5)  # noise off: the failure is deterministic


def _held(ds) -> bool:
    return bool(np.isnan(ds.funnel_exit_time).all() and np.isnan(ds.diverged_time).all())


def test_printed_gains_lose_the_funnel_and_the_tuner_finds_a_holding_k(tmp_path):
    sc = load_scenario("numerical-antagonistic")
    assert not _held(simulate(sc, progress=False, record_every=0.5, **RUN))
    res = tune(sc, "controller.k", "2:16", budget=6, seed=0, store=tmp_path / "store", **RUN)
    assert len(res.trials) == 6
    assert res.best is not None and res.best["feasible"]
    # the tuned setting, written to a file and simulated independently, holds
    path = tunemod.write_tuned(res, tmp_path / "tuned.toml", command="test")
    text = path.read_text()
    assert text.startswith("# Tuned by fuzzybct") and "held-out check" in text
    tuned = load_scenario(path)
    k = res.best["controller.k"]
    assert all(p.k == pytest.approx([k] * 2) for p in tuned.controller)
    assert _held(simulate(tuned, progress=False, record_every=0.5, seed=7, **RUN))
    # every infeasible trial has a k below the best feasible one (k is monotone here)
    infeasible = [t["controller.k"] for t in res.trials if not t["feasible"]]
    assert infeasible and max(infeasible) < min(
        t["controller.k"] for t in res.trials if t["feasible"])


def test_search_is_resumable_and_reproducible(tmp_path, monkeypatch):
    calls = []
    real = tunemod.evaluate

    def counting(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(tunemod, "evaluate", counting)
    kw = dict(budget=4, seed=3, store=tmp_path / "s", check_paths=0, **RUN)
    a = tune("numerical-antagonistic", "controller.k", "2:16", **kw)
    assert len(calls) == 4
    b = tune("numerical-antagonistic", "controller.k", "2:16", **kw)
    assert len(calls) == 4  # every trial read back from its point file
    assert [t["controller.k"] for t in a.trials] == [t["controller.k"] for t in b.trials]
    assert [t["score"] for t in a.trials] == [t["score"] for t in b.trials]
    # a damaged point file is recomputed, not trusted
    victim = sorted((tmp_path / "s").iterdir())[0]
    victim.write_text("{ not json")
    tune("numerical-antagonistic", "controller.k", "2:16", **kw)
    assert len(calls) == 5


def test_per_agent_parameters_and_log_scale():
    sc = load_scenario("numerical-antagonistic")
    (p,) = parse_params("controller.k[3]", "5:9", sc)
    assert p.agent == 3 and not p.log
    t2 = apply_params(sc, [p], [7.0])
    assert t2.controller[2].k == pytest.approx([7.0, 7.0])
    np.testing.assert_array_equal(t2.controller[0].k, sc.controller[0].k)
    (q,) = parse_params("controller.tau", None, sc)
    assert q.log and q.from_unit(0.0) == pytest.approx(q.low) and \
        q.from_unit(1.0) == pytest.approx(q.high)
    assert math.sqrt(q.low * q.high) == pytest.approx(q.from_unit(0.5))


@pytest.mark.parametrize("params, bounds, field", [
    ("", None, "--params"), ("k", None, "--params"), ("controller.k[9]", None, "--params"),
    ("nosuch.k", None, "--params"), ("controller.k", "3", "--bounds"),
    ("controller.k", "5:2", "--bounds"), ("controller.k,controller.tau", "1:2", "--bounds"),
    ("controller.width", None, "--bounds")])
def test_bad_parameters_are_refused_with_the_field(params, bounds, field):
    with pytest.raises(ScenarioError, match=field.replace("-", r"\-")):
        parse_params(params, bounds, load_scenario("numerical"))


def test_cli_tune_writes_scenario_table_and_figure(tmp_path):
    out = tmp_path / "t.toml"
    res = CliRunner().invoke(app, ["tune", "numerical-antagonistic", "--params",
                                   "controller.k", "--bounds", "2:16", "--budget", "4",
                                   "--paths", "1", "--noise-scale", "0", "--horizon", "1.5",
                                   "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert out.exists() and out.with_suffix(".csv").exists() and out.with_suffix(".png").exists()
    rows = out.with_suffix(".csv").read_text().splitlines()
    assert rows[0].startswith("controller.k,feasible") and len(rows) == 5
    again = CliRunner().invoke(app, ["tune", "numerical-antagonistic", "--out", str(out)])
    assert again.exit_code == 2 and "exists" in again.output


@pytest.mark.slow
def test_tuning_tau_alone_finds_a_holding_filter():
    """DESIGN.md section 3: tau = 1e-3 makes numerical-antagonistic hold."""
    res = tune("numerical-antagonistic", "controller.tau", "1e-4:0.05", budget=12, seed=1,
               paths=1, noise_scale=0.0, horizon=2.0)
    assert res.best is not None
    assert _held(simulate(res.scenario, paths=1, noise_scale=0.0, horizon=2.0, seed=5,
                          progress=False, record_every=0.5))


@pytest.mark.slow
def test_trials_on_a_local_dask_cluster_give_the_same_search(tmp_path):
    """The search does not depend on where its trials run (two Dask worker processes)."""
    from fuzzybct._cluster import Executor

    kw = dict(budget=4, seed=2, check_paths=0, **RUN)
    here = tune("numerical-antagonistic", "controller.k", "2:16", **kw)
    with Executor(2) as ex:
        there = tune("numerical-antagonistic", "controller.k", "2:16", executor=ex, **kw)
    assert [t["controller.k"] for t in here.trials] == [t["controller.k"] for t in there.trials]
    assert [t["score"] for t in here.trials] == [t["score"] for t in there.trials]
