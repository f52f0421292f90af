"""Tests of the tuner (fuzzybct.tuning, `fuzzybct tune`).

`numerical-antagonistic` under the r6 reading of the last step
(``controller.last_step = "r6"``) with the printed gains loses the funnel at about
0.57 s with the noise off (DESIGN.md section 3, an independent prototype); with k = 12
for every agent, or tau = 1e-3, it holds.  The tuner must find such a setting by itself.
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
TUNE = dict(RUN, confidence=0.0)  # one path: the rule is that it holds (no Wilson bound)


def _r6(folder) -> str:
    """`numerical-antagonistic` under the r6 reading, as a file in `folder`."""
    from importlib import resources

    text = (resources.files("fuzzybct.scenarios") / "numerical-antagonistic.toml").read_text()
    path = folder / "antagonistic_r6.toml"
    path.write_text(text.replace("[controller]\n", '[controller]\nlast_step = "r6"\n', 1))
    return str(path)


def _held(ds) -> bool:
    return bool(np.isnan(ds.funnel_exit_time).all() and np.isnan(ds.diverged_time).all())


def test_printed_gains_lose_the_funnel_and_the_tuner_finds_a_holding_k(tmp_path):
    sc = load_scenario(_r6(tmp_path))
    assert not _held(simulate(sc, progress=False, record_every=0.5, **RUN))
    res = tune(sc, "controller.k", "2:16", budget=6, seed=0, store=tmp_path / "store", **TUNE)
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
    kw = dict(budget=4, seed=3, store=tmp_path / "s", check_paths=0, **TUNE)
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
                                   "--paths", "1", "--confidence", "0", "--noise-scale", "0",
                                   "--horizon", "1.5", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert out.exists() and out.with_suffix(".csv").exists() and out.with_suffix(".png").exists()
    rows = out.with_suffix(".csv").read_text().splitlines()
    assert rows[0].startswith("controller.k,feasible") and len(rows) == 5
    again = CliRunner().invoke(app, ["tune", "numerical-antagonistic", "--out", str(out)])
    assert again.exit_code == 2 and "exists" in again.output


@pytest.mark.slow
def test_tuning_tau_alone_finds_a_holding_filter(tmp_path):
    """DESIGN.md section 3: tau = 1e-3 makes numerical-antagonistic (r6) hold."""
    res = tune(_r6(tmp_path), "controller.tau", "1e-4:0.05", budget=12, seed=1,
               paths=1, confidence=0.0, noise_scale=0.0, horizon=2.0)
    assert res.best is not None
    assert _held(simulate(res.scenario, paths=1, noise_scale=0.0, horizon=2.0, seed=5,
                          progress=False, record_every=0.5))


@pytest.mark.slow
def test_trials_on_a_local_dask_cluster_give_the_same_search(tmp_path):
    """The search does not depend on where its trials run (two Dask worker processes)."""
    from fuzzybct._cluster import Executor

    kw = dict(budget=4, seed=2, check_paths=0, **TUNE)
    here = tune("numerical-antagonistic", "controller.k", "2:16", **kw)
    with Executor(2) as ex:
        there = tune("numerical-antagonistic", "controller.k", "2:16", executor=ex, **kw)
    assert [t["controller.k"] for t in here.trials] == [t["controller.k"] for t in there.trials]
    assert [t["score"] for t in here.trials] == [t["score"] for t in there.trials]


def _fake_evaluate(fail_check: bool = False):
    """A stand-in for evaluate(): k >= 8 holds; with `fail_check` the check's seed fails."""
    def fake(sc, *, paths=2, seed=0, **kw):
        k = float(np.ravel(sc.controller[0].k)[0])
        ok = k >= 8.0 and not (fail_check and seed == 1)  # seed 1: the check's (0 + 1)
        return {"feasible": ok, "objective": 100.0 / k if ok else math.nan,
                "score": 100.0 / k if ok else 1.5e20, "n_exit": 0 if ok else paths,
                "n_diverged": 0, "n_failed": 0 if ok else paths,
                "p_keep_low": 0.96 if ok else 0.0, "survival": 1.0 if ok else 0.5,
                "first_failure": math.nan if ok else 0.4, "wall": 0.0}
    return fake


@pytest.mark.parametrize("bounds", [[], ["--bounds", "1:2"]])
def test_a_typo_in_params_is_refused_before_any_trial(tmp_path, monkeypatch, bounds):
    monkeypatch.setattr(tunemod, "evaluate", lambda *a, **k: pytest.fail("a trial ran"))
    out = tmp_path / "t.toml"
    res = CliRunner().invoke(app, ["tune", "numerical-antagonistic", "--params",
                                   "controller.kk", *bounds, "--out", str(out)])
    assert res.exit_code == 2, res.output
    assert "--params = 'controller.kk'" in res.output and "unknown key 'kk'" in res.output
    assert "did you mean 'k'" in res.output and "--bounds" not in res.output
    assert not out.with_suffix(".trials").exists()  # no trial was started


def test_too_few_paths_for_the_default_rule_are_refused():
    with pytest.raises(ScenarioError, match=r"--paths = 32: .*at least 52 paths"):
        tune("numerical-antagonistic", "controller.k", "2:16", paths=32)
    assert tunemod.keep_lower_bound(52, 52) >= 0.95 > tunemod.keep_lower_bound(51, 51)


def test_a_failed_held_out_check_exits_nonzero_and_leaves_no_file(tmp_path, monkeypatch):
    monkeypatch.setattr(tunemod, "evaluate", _fake_evaluate(fail_check=True))
    monkeypatch.setattr(tunemod, "explicit_limit", lambda sc: math.inf, raising=False)
    out = tmp_path / "t.toml"
    args = ["tune", "numerical-antagonistic", "--bounds", "2:16", "--budget", "4",
            "--out", str(out)]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 1, res.output
    assert "held-out check" in res.output and "FAILED" in res.output
    assert not out.exists()
    assert not out.with_suffix(".csv").exists() and not out.with_suffix(".png").exists()
    # a rerun is not refused for leftovers; an explicit option keeps the file under a
    # name that says the check failed
    again = CliRunner().invoke(app, args + ["--write-failed"])
    assert again.exit_code == 1 and "exists" not in again.output, again.output
    kept = tmp_path / "t.failed.toml"
    assert kept.read_text().startswith("# HELD-OUT CHECK FAILED") and not out.exists()


def test_the_tuned_file_edits_only_the_tuned_key_and_keeps_comments(tmp_path, monkeypatch):
    from importlib import resources

    monkeypatch.setattr(tunemod, "evaluate", _fake_evaluate())
    monkeypatch.setattr(tunemod, "explicit_limit", lambda sc: math.inf, raising=False)
    text = (resources.files("fuzzybct.scenarios") / "numerical-antagonistic.toml").read_text()
    text = text.replace("tau = 0.0125\n", "tau = 0.0125      # my own filter\n")
    user = tmp_path / "mine.toml"
    user.write_text(text)
    res = tune(str(user), "controller.k", "2:16", budget=4)
    written = tunemod.write_tuned(res, tmp_path / "tuned.toml", command="test").read_text()
    lines = written.splitlines()
    body, orig = lines[lines.index("") + 1:], text.splitlines()
    assert len(body) == len(orig) and "tau = 0.0125      # my own filter" in body
    changed = [(a, b) for a, b in zip(orig, body) if a != b]
    assert len(changed) == 1 and changed[0][0].startswith("k = [[4, 4]")
    assert float(changed[0][1].removeprefix("k = ")) == res.best["controller.k"]


def test_the_tuned_file_carries_the_settings_its_check_ran(tmp_path, monkeypatch):
    # explicit EM's limit below the trials' step: the file must switch to the adaptive
    # trapezoidal rule, and the held-out check must have run the file as written
    monkeypatch.setattr(tunemod, "explicit_limit", lambda sc: 1e-6)
    res = tune("numerical-antagonistic", "controller.k", "8:16", budget=2, paths=1,
               confidence=0.0, noise_scale=0.01, horizon=0.3, objective="max_u")
    assert res.passed and "stability limit" in res.note
    back = load_scenario(tunemod.write_tuned(res, tmp_path / "tuned.toml"))
    c = res.check
    assert (back.method, back.rtol, back.noise_scale) == ("trapezoidal", 1e-3, 0.01)
    assert (c["method"], c["dt"], c["rtol"], c["noise_scale"]) == (
        back.method, back.dt, back.rtol, back.noise_scale)
    again = tunemod.evaluate(back, objective="max_u", paths=c["paths"], seed=c["seed"],
                             horizon=c["horizon"], confidence=0.0)
    assert again["objective"] == c["objective"]
