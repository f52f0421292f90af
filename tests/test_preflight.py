"""Checks before compiling (``fuzzybct._preflight``), output names and the run summary.

Second hardening round. Every test here runs without compiling the kernel:
``_kernel_model`` (every lane kernel, explicit and implicit) is replaced by a
function that fails, so a check that came too late would show as that failure (and
would have cost minutes).
"""

from __future__ import annotations

import math
import os
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

import fuzzybct
import fuzzybct.simulation as simmod
from fuzzybct.cli import main
from fuzzybct.config import builtin_scenarios, load_scenario
from fuzzybct.errors import ScenarioError

BAD = Path(__file__).parent / "bad_inputs"
HOSTILE = BAD / "hostile"


def _pf():
    # imported in the tests, so that the command-line tests also run (and fail) on a
    # version without this module
    from fuzzybct import _preflight

    return _preflight


def outcome_lines(*args):
    from fuzzybct.cli import outcome_lines as lines

    return lines(*args)


@pytest.fixture(autouse=True)
def no_kernel(monkeypatch):
    def refuse(*a, **k):
        raise AssertionError("the kernel was compiled")

    monkeypatch.setattr(simmod, "_kernel_model", refuse)


def _must_not_run(*a, **k):
    raise AssertionError("simulated although the request should be refused first")


def _cli(argv, capsys):
    capsys.readouterr()
    rc = main(list(argv))
    return (rc, *capsys.readouterr())


def _error_line(rc, err) -> str:
    assert rc == 2, err
    lines = err.rstrip("\n").split("\n")
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in err, err
    return lines[0][len("error: "):]


def _fake_result(statuses=None, stop_time=None, stop_agent=None, n_agents=4):
    P = 1 if statuses is None else len(statuses)
    ds = xr.Dataset(
        {"y": (("path", "time"), np.zeros((P, 3))),
         "funnel_exit_time": (("path",), np.full(P, np.nan)),
         "diverged_time": (("path",), np.full(P, np.nan)),
         "max_abs_z_after_settling": (("path", "agent"), np.full((P, n_agents), 1e-3)),
         "max_abs_u": (("path", "agent"), np.full((P, n_agents), 1.0)),
         "iae_transient": (("path", "agent"), np.full((P, n_agents), 1e-2)),
         "max_abs_x": (("path", "agent"), np.full((P, n_agents), 1.0))},
        attrs={"fuzzybct_version": fuzzybct.__version__, "partial": 0, "dt": 1e-5,
               "method": "euler-maruyama", "wall_time_s": 0.1, "horizon": 20.0,
               "sigma_inf": 0.1, "settling_time": 0.8})
    if statuses is not None:
        ds["status"] = (("path",), np.asarray(statuses, dtype=np.int64))
        ds["stop_time"] = (("path",), np.asarray(stop_time, dtype=float))
        ds["stop_agent"] = (("path",), np.asarray(stop_agent, dtype=np.int64))
    return ds


# --------------------------------------------------------------------------
# outputs: never an input, never --out == --mat
# --------------------------------------------------------------------------

@pytest.mark.parametrize("how", ["same name", "symbolic link", "hard link", "other spelling"])
def test_an_output_is_never_the_scenario(tmp_path, monkeypatch, capsys, how):
    """Was: `run S.toml --out S.toml --overwrite` replaced the scenario by HDF5 bytes."""
    sc = tmp_path / "S.toml"
    shutil.copyfile(HOSTILE / "good.toml", sc)
    before = sc.read_bytes()
    out = {"same name": sc, "symbolic link": tmp_path / "link.nc",
           "hard link": tmp_path / "hard.nc", "other spelling": tmp_path / "." / "S.toml"}[how]
    if how == "symbolic link":
        out.symlink_to(sc)
    elif how == "hard link":
        os.link(sc, out)
    monkeypatch.setattr(simmod, "simulate", lambda *a, **k: _fake_result())
    rc, _, err = _cli(["run", str(sc), "--out", str(out), "--overwrite"], capsys)
    assert "is the input file" in _error_line(rc, err)
    assert sc.read_bytes() == before
    rc, _, err = _cli(["run", str(sc), "--out", str(tmp_path / "r.nc"), "--mat", str(out),
                       "--overwrite"], capsys)
    assert _error_line(rc, err).startswith("--mat = ")
    assert sc.read_bytes() == before and not (tmp_path / "r.nc").exists()


def test_out_equal_to_mat_is_refused_before_any_work(tmp_path, monkeypatch, capsys):
    """Was: the netCDF file was written, then a misleading "file exists" for --mat."""
    monkeypatch.setattr(simmod, "simulate", _must_not_run)
    x = tmp_path / "x.nc"
    rc, _, err = _cli(["run", "numerical", "--out", str(x), "--mat", str(x)], capsys)
    line = _error_line(rc, err)
    # a long temporary path is shortened in its middle: the start and the file name stay
    assert line.startswith(f"--mat = {str(x)[:10]!r}"[:-1])
    assert line.endswith("x.nc': is the same file as --out")
    if len(repr(str(x))) <= 80:
        assert line == f"--mat = {str(x)!r}: is the same file as --out"
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------
# simulate() refuses before compiling
# --------------------------------------------------------------------------

@pytest.mark.parametrize("scenario, kw, fragment", [
    ("numerical", {"seed": -1}, "seed = -1: the root seed must be an integer in 0 .. 2**63 - 1"),
    ("numerical", {"seed": 2 ** 63}, "seed = 9223372036854775808"),
    ("numerical", {"dt": 1e-12, "horizon": 0.5},
     "4 x 0.5 s / 1e-12 s = 2e12 agent-steps per path is above the limit of 1e09"),
    ("numerical", {"paths": 100_000_000}, "memory: the run needs about"),
    ("hostile/tiny_edge.toml", {}, "L + B is numerically singular"),
    ("hostile/nan_leader.toml", {"horizon": 2.0}, "non-finite value at t = 1 s"),
    ("hostile/nan_dynamics.toml", {}, "non-finite value at the initial state"),
], ids=["seed_negative", "seed_too_large", "steps", "memory", "tiny_edge", "nan_leader",
        "nan_dynamics"])
def test_simulate_refuses_before_compiling(monkeypatch, scenario, kw, fragment):
    monkeypatch.chdir(BAD)
    with pytest.raises(ScenarioError) as info:
        simmod.simulate(scenario, **kw)
    assert fragment in str(info.value)
    assert "\n" not in str(info.value)


def test_max_steps_lifts_the_step_limit_and_the_memory_check_remains():
    pf = _pf()
    sc = load_scenario("numerical").replace(dt=1e-12)
    with pytest.raises(ScenarioError, match="8e13 agent-steps per path"):
        pf.preflight(sc, paths=1, seed=0)
    # one record interval (1e-3 s = 1e9 steps) of increments per chunk: 32 GB a path
    with pytest.raises(ScenarioError, match="increments per chunk 29.8 GiB") as info:
        pf.preflight(sc, paths=1, seed=0, max_steps=math.inf)
    assert "lower --record-every" in str(info.value)
    with pytest.raises(ScenarioError, match="max_steps = 0"):
        pf.preflight(sc, paths=1, seed=0, max_steps=0)


def test_a_nan_leader_ending_after_the_horizon_is_accepted():
    pf = _pf()
    sc = load_scenario(HOSTILE / "nan_leader.toml").replace(horizon=0.9)
    assert pf.preflight(sc, paths=1, seed=0).warnings == []


@pytest.mark.parametrize("name", builtin_scenarios())
def test_every_builtin_scenario_passes(name):
    pf = _pf()
    plan = pf.preflight(load_scenario(name), paths=4, seed=2 ** 63 - 1)
    assert plan.warnings == [] and plan.agent_steps <= pf.DEFAULT_MAX_STEPS


def test_seed_range():
    pf = _pf()
    assert pf.check_seed(0) == 0 and pf.check_seed(np.int64(5)) == 5
    for bad in (-1, 2 ** 63, True, 1.0, "3"):
        with pytest.raises(ScenarioError, match="seed"):
            pf.check_seed(bad)


# --------------------------------------------------------------------------
# the memory estimate
# --------------------------------------------------------------------------

def test_memory_estimate_counts_the_recorded_samples():
    """numerical: 4 agents of order 2 (3 n + 2 = 8 state rows each), 2 actuators and 2
    noise columns each; 0.1 s at dt 1e-5 recorded every 1e-3 s: 101 samples."""
    pf = _pf()
    sc = load_scenario("numerical").replace(horizon=0.1)
    need, parts, _ = pf.memory_estimate(sc, 3, writes=True)
    per_sample = 4 * 8 + 2 * 4 + 2 * 8           # state, z and e*, u and omega
    assert parts["recorded samples"] == 8 * 3 * 101 * per_sample
    per_sample_ds = 4 * (2 + 1 + 2 + 3 + 2 * 2 + 1)  # x, alpha*, eta, 3 estimates, u, omega, e
    assert parts["result dataset"] == 8 * 3 * 101 * per_sample_ds
    assert need >= parts["recorded samples"] + parts["result dataset"]


def test_memory_refusal_names_the_estimate_and_what_reduces_it(monkeypatch):
    pf = _pf()
    monkeypatch.setattr(pf, "available_memory", lambda: 2 ** 30)
    sc = load_scenario("numerical")
    pf.preflight(sc, paths=1, seed=0, writes=True)  # 26 MiB: fits
    with pytest.raises(ScenarioError) as info:
        pf.preflight(sc, paths=100, seed=0, writes=True)
    msg = str(info.value)
    # by hand: 100 paths x 20001 samples x 8 B; the peak is the dataset (52 values a
    # sample) and its encoded file (52 + 8 values) held together, + 2 KiB a path:
    # 8 * 100 * 20001 * (52 + 60) + 100 * 2048 = 1.7923e9 B = 1.67 GiB
    assert msg.startswith("numerical: memory: the run needs about 1.67 GiB")
    assert "GiB of memory (recorded samples" in msg and "but about 1 GiB is available" in msg
    assert msg.endswith("reduce --paths, shorten --horizon or raise --record-every")
    # simulate() alone does not encode a file: samples and dataset together,
    # 8 * 100 * 20001 * (56 + 52) + 100 * 2048 = 1.728e9 B = 1.61 GiB
    with pytest.raises(ScenarioError, match="needs about 1.61 GiB"):
        pf.preflight(sc, paths=100, seed=0)


def test_available_memory_is_known_here():
    pf = _pf()
    have = pf.available_memory()
    assert have is None or have > 0


# --------------------------------------------------------------------------
# check and run apply the same validation
# --------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["tiny_edge", "nan_leader", "sine_overflow", "nan_dynamics",
                                  "leader_raises"])
def test_check_and_run_refuse_alike(name, monkeypatch, capsys, tmp_path):
    """Was: `check` ended in a traceback on an edge weight 1e-300 that `run` accepted."""
    monkeypatch.chdir(BAD)
    monkeypatch.setattr(simmod, "simulate", _must_not_run)
    f = f"hostile/{name}.toml"
    rc, _, err = _cli(["check", f, "--no-diagnose"], capsys)
    from_check = _error_line(rc, err)
    rc, _, err = _cli(["run", f, "--out", str(tmp_path / "r.nc")], capsys)
    assert _error_line(rc, err) == from_check
    assert list(tmp_path.iterdir()) == []


def test_check_prints_hbar_of_an_accepted_graph(monkeypatch, capsys):
    monkeypatch.chdir(BAD)
    rc, out, err = _cli(["check", "hostile/good.toml", "--no-diagnose"], capsys)
    assert rc == 0 and err == ""
    assert "hbar(L + B) = 1" in out


# --------------------------------------------------------------------------
# encoding and fault windows after the horizon
# --------------------------------------------------------------------------

def test_a_byte_order_mark_is_accepted(monkeypatch, capsys):
    """Was: 'TOML syntax error: Invalid statement (at line 1, column 1)'."""
    assert (HOSTILE / "bom.toml").read_bytes().startswith(b"\xef\xbb\xbf")
    bom = load_scenario(HOSTILE / "bom.toml")
    assert bom.raw == load_scenario(HOSTILE / "good.toml").raw
    monkeypatch.chdir(BAD)
    rc, out, err = _cli(["check", "hostile/bom.toml", "--no-diagnose"], capsys)
    assert rc == 0 and err == "" and "scenario numerical" in out


def test_a_fault_window_after_the_horizon_is_a_warning(monkeypatch, capsys, tmp_path):
    """Was: accepted silently."""
    pf = _pf()
    monkeypatch.chdir(BAD)
    expected = ("warning: hostile/windows.toml: faults.windows[1] (agent 2, actuator 2, PLOE) "
                "starts at 30 s, at or after the horizon = 20 s: it never acts")
    rc, out, err = _cli(["check", "hostile/windows.toml", "--no-diagnose"], capsys)
    assert rc == 0 and err.splitlines() == [expected]
    sc = load_scenario("hostile/windows.toml")
    with pytest.warns(pf.PreflightWarning, match=r"faults.windows\[1\]"):
        pf.preflight(sc, paths=1, seed=0, warn=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert pf.preflight(sc.replace(horizon=40.0), paths=1, seed=0).warnings == []
    # run: printed once, before the run
    monkeypatch.setattr(simmod, "simulate", lambda *a, **k: _fake_result())
    rc, out, err = _cli(["run", "hostile/windows.toml", "--out", str(tmp_path / "r.nc")],
                        capsys)
    assert rc == 0 and err.splitlines() == [expected]


# --------------------------------------------------------------------------
# the run summary: statuses of the kernel, with time and function name
# --------------------------------------------------------------------------

def test_the_summary_names_a_nonfinite_user_function():
    """Kernel statuses (fuzzybct._kernel.status): 4 nonfinite_leader, 5 nonfinite_dynamics."""
    sc = load_scenario(HOSTILE / "nan_leader.toml")  # loads; the run would be refused
    ds = _fake_result(statuses=[0, 4, 4, 1, 5], stop_time=[np.nan, 1.25, 1.0, 0.5, 0.75],
                      stop_agent=[0, 0, 0, 3, 2])  # 1-based, 0: none
    lines = outcome_lines(ds, sc)
    assert lines[0] == ("paths by status: ok: 1/5, funnel_exit: 1/5, nonfinite_leader: 2/5, "
                        "nonfinite_dynamics: 1/5")
    assert lines[1] == ("nonfinite_leader: 2/5 path(s), first at t = 1 s (path 2): the leader "
                        "function 'user_functions:nan_after_1s' returned a non-finite value")
    assert lines[2] == ("nonfinite_dynamics: 1/5 path(s), first at t = 0.75 s (path 4): the "
                        "dynamics 'numerical' of agent 2 returned a non-finite value")


def test_run_prints_the_statuses(monkeypatch, capsys, tmp_path):
    ds = _fake_result(statuses=[5], stop_time=[0.5], stop_agent=[4])
    monkeypatch.setattr(simmod, "simulate", lambda *a, **k: ds)
    rc, out, err = _cli(["run", "numerical", "--out", str(tmp_path / "r.nc")], capsys)
    assert rc == 0, err
    assert ("nonfinite_dynamics: 1/1 path(s), first at t = 0.5 s (path 0): the dynamics "
            "'numerical' of agent 4 returned a non-finite value") in out.replace("\n", " ")
    assert "funnel exits" not in out


def test_without_statuses_the_summary_counts_exits_and_divergences():
    assert outcome_lines(_fake_result()) == ["funnel exits: 0/1, diverged: 0/1"]


def test_an_unexpected_exception_is_one_line_without_debug(monkeypatch, capsys, tmp_path):
    def broken(*a, **k):
        raise TypeError("unsupported operand\ntype(s)")

    monkeypatch.setattr(simmod, "simulate", broken)
    argv = ["run", "numerical", "--out", str(tmp_path / "r.nc")]
    rc, _, err = _cli(argv, capsys)
    assert rc == 1
    assert err.splitlines() == ["error: unexpected TypeError: unsupported operand type(s) (a bug "
                                "in fuzzybct; run with --debug for the traceback)"]
    with pytest.raises(TypeError):
        main(["--debug", *argv])
    assert list(tmp_path.iterdir()) == []  # the lock is released


def test_an_adaptive_implicit_run_is_not_counted_in_steps_of_dt():
    # adaptive steps lie between dt_min and dt_max: dt (1e-12 here) is not the run's step,
    # and the implicit driver keeps no increments, so neither check may refuse on dt
    pf = _pf()
    sc = load_scenario("numerical").replace(dt=1e-12, horizon=0.5, record_every=0.5,
                                            method="trapezoidal", adaptive=True)
    plan = pf.preflight(sc, paths=1, seed=0)
    assert plan.memory_bytes < 2 ** 30
    # fixed implicit steps of dt are counted as before
    with pytest.raises(ScenarioError, match="2e12 agent-steps per path"):
        pf.preflight(sc.replace(adaptive=False), paths=1, seed=0)
    # the fewest steps of an adaptive run: N x horizon / dt_max
    with pytest.raises(ScenarioError, match=r"dt_max = 4 x 0.5 s / 1e-12 s = 2e12 agent-steps"):
        pf.preflight(sc.replace(dt_min=1e-13, dt_max=1e-12), paths=1, seed=0)


def test_a_leader_faster_than_the_step_resolves_is_warned():
    from fuzzybct._preflight import LEADER_RAD_PER_STEP, check_scenario
    from fuzzybct.config import load_scenario, parse_scenario

    sc = load_scenario("numerical")
    assert not [w for w in check_scenario(sc) if "leader_signal" in w]
    raw = sc.raw
    raw["leader_signal"]["frequency"] = 1e6   # 10 rad a step at dt = 1e-5 s
    fast = parse_scenario(raw, source="fast.toml")
    notes = [w for w in check_scenario(fast) if "leader_signal.frequency" in w]
    assert len(notes) == 1
    assert notes[0].startswith("fast.toml: leader_signal.frequency = 1e06 rad/s advances "
                               "10 rad in one step (dt = 1e-05 s")
    assert "lower dt to 1e-07 s or less" in notes[0]
    # just resolved: no warning
    raw["leader_signal"]["frequency"] = 0.9 * LEADER_RAD_PER_STEP / 1e-5
    assert not [w for w in check_scenario(parse_scenario(raw)) if "leader_signal" in w]
