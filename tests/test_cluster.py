"""The Dask execution layer (fuzzybct._cluster) and sweeps on a real cluster.

A real scheduler and two workers run as separate processes on 127.0.0.1
(``python -m dask scheduler`` / ``python -m dask worker ADDRESS``, one thread and one
numba thread each, no nanny, so that a killed worker stays dead and the sweep must
finish on the other one).  The workers compile the kernel on their first task
(tens of seconds); every test of the module reuses them.

The tests that need compiled workers are marked slow (``pytest -m slow
tests/test_cluster.py``: a few minutes on two cores, mostly compilation); the
default suite runs the wiring through an external scheduler without compiling and
the block tests in this process.

The sweep is the one of test_sweep.py (vehicles with a funnel that settles within
the horizon, so that max_{t >= T_s} |z_i1| is finite and differs between paths),
with horizons long enough that one block takes a noticeable time.
"""

from __future__ import annotations

import copy
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import tomli_w
import xarray as xr

import fuzzybct.simulation as simmod
from fuzzybct import _cluster
from fuzzybct.cli import main
from fuzzybct.config import load_scenario
from fuzzybct.errors import ScenarioError
from fuzzybct.io import load_result
from fuzzybct.sweep import points_folder, run_sweep, summary_rows, summary_table

distributed = pytest.importorskip("distributed")

SRC = Path(__file__).resolve().parents[1] / "src"
_SIMULATE = simmod.simulate


def _base_dict() -> dict:
    d = copy.deepcopy(load_scenario("vehicles").raw)
    d["performance"].update({"rate": 1, "settling_time": 0.04, "sigma_inf": 0.7})
    return d


def _write_sweep(folder: Path, grid: dict, run: dict, name: str = "sweep.toml") -> Path:
    (folder / "base.toml").write_text(tomli_w.dumps(_base_dict()), encoding="utf-8")
    path = folder / name
    path.write_text(tomli_w.dumps({"scenario": "base.toml", "grid": grid, "run": run}),
                    encoding="utf-8")
    return path


# a 64-path point: blocks of 8, 16 and 64 paths
WIDE = ({"controller.k": [5]}, {"paths": 64, "horizon": 0.05, "dt": 1e-5, "seed": 7,
                                 "record_every": 0.01})
# 2 points x 4 paths, blocks of one path: 8 tasks of some tenths of a second each
LONG = ({"controller.k": [3, 8]}, {"paths": 4, "horizon": 0.4, "dt": 1e-5, "seed": 3,
                                    "record_every": 0.05})


def _no_times(ds: xr.Dataset) -> xr.Dataset:
    return ds.drop_vars(["wall_time_s"])


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(SRC) + os.pathsep + env.get("PYTHONPATH", "")
    env["NUMBA_NUM_THREADS"] = "1"
    env.pop("FUZZYBCT_SCHEDULER", None)
    return env


# --------------------------------------------------------------------------
# blocks of paths, in this process
# --------------------------------------------------------------------------

def test_blocks_tile_the_paths():
    assert _cluster.blocks(10, 4) == [(0, 4), (4, 4), (8, 2)]
    assert _cluster.blocks(3, None) == [(0, 3)]
    assert _cluster.blocks(3, 16) == [(0, 3)]
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ScenarioError, match="--paths-per-task"):
            _cluster.blocks(4, bad)


def test_a_path_has_the_same_seed_in_every_block():
    """SeedSequence(seed, spawn_key=(p,)) is SeedSequence(seed).spawn(n)[p], for any n > p."""
    for p in (0, 5, 63):
        a = np.random.SeedSequence(11).spawn(64)[p].generate_state(4)
        b = np.random.SeedSequence(11, spawn_key=(p,)).generate_state(4)
        np.testing.assert_array_equal(a, b)


@pytest.fixture(scope="module")
def reference_64():
    sc = load_scenario("vehicles")
    kw = {"seed": 3, "horizon": 0.05, "dt": 1e-5, "record_every": 0.01}
    ref = _SIMULATE(sc, paths=64, progress=False, **kw)
    return sc, kw, ref


@pytest.mark.parametrize("per_task", [8, 16, 64, 5])
def test_merged_blocks_are_bit_identical_to_one_call(reference_64, per_task):
    """Every variable (trajectories and running statistics per path) and attribute
    but the wall time; 5 does not divide 64 (a short last block)."""
    sc, kw, ref = reference_64
    with _cluster.Executor(1) as ex:
        (merged,) = _cluster.simulate_paths(ex, [{"scenario": sc, "paths": 64,
                                                  "simulate": kw}], per_task=per_task)
    a, b = ref.copy(), merged.copy()
    assert a.attrs.pop("wall_time_s") > 0 and b.attrs.pop("wall_time_s") > 0
    a.attrs.pop("rhs_evaluations", None), b.attrs.pop("rhs_evaluations", None)  # cost
    xr.testing.assert_identical(a, b)
    # the paths differ from one another (a merge that repeated a block would fail)
    z = merged.max_abs_z_after_settling.values
    assert len({tuple(r) for r in z}) == 64


def test_merge_refuses_blocks_that_do_not_tile(reference_64):
    sc, kw, ref = reference_64
    a = ref.isel(path=slice(0, 4)).assign_attrs(first_path=0)
    c = ref.isel(path=slice(8, 12)).assign_attrs(first_path=8)
    with pytest.raises(ValueError, match="expected 4"):
        _cluster.merge_paths([a, c])


def test_a_noise_study_in_blocks_equals_one_block_per_scale():
    from fuzzybct.studies.noise import noise_study

    kw = {"paths": 4, "dt": 1e-5, "horizon": 0.05, "seed": 2}
    whole = noise_study("vehicles", [0.0, 1.0], **kw)
    split = noise_study("vehicles", [0.0, 1.0], paths_per_task=1, **kw)
    for a, b in zip(whole, split):
        a, b = a.copy(), b.copy()
        a.attrs.pop("wall_time_s"), b.attrs.pop("wall_time_s")
        a.attrs.pop("rhs_evaluations", None), b.attrs.pop("rhs_evaluations", None)  # cost
        xr.testing.assert_identical(a, b)
    assert not np.array_equal(whole[1].y.values[0], whole[1].y.values[1])  # noisy paths differ
    with pytest.raises(ScenarioError, match="--paths-per-task"):
        noise_study("vehicles", [0.0], paths_per_task=0, **kw)


def test_the_topology_study_runs_its_candidates_as_tasks():
    from fuzzybct.studies.topologies import topology_study

    lines: list[str] = []
    res, meta = topology_study("vehicles", horizon=0.01, limit=2, workers=1, log=lines.append)
    assert [r.candidate.index for r in res] == [1, 2] and meta["simulated"] == 2
    assert sum(meta["counts"].values()) == 2
    assert sum(line.startswith("[") for line in lines) == 2
    with pytest.raises(ScenarioError, match="--workers"):
        topology_study("vehicles", limit=1, workers=0)


@pytest.fixture(scope="module")
def wide(tmp_path_factory):
    """The 64-path point swept in this process with blocks of 8, 16 and 64 paths."""
    folder = tmp_path_factory.mktemp("wide")
    path = _write_sweep(folder, *WIDE)
    out = {}
    for per_task in (8, 16, 64):
        stats: dict = {}
        ds = run_sweep(path, folder / f"w{per_task}.nc", workers=1, progress=False,
                       paths_per_task=per_task, stats=stats)
        out[per_task] = (ds, stats)
    return path, out


def test_a_64_path_point_in_blocks_of_8_16_64_gives_identical_results(wide):
    _, out = wide
    for per_task, n_blocks in ((8, 8), (16, 4), (64, 1)):
        ds, stats = out[per_task]
        assert stats["blocks"] == stats["computed"] == n_blocks and stats["reused"] == 0
        assert (ds.status.values == "ok").all()
        xr.testing.assert_identical(_no_times(ds), _no_times(out[64][0]))
    # not trivially equal: 64 distinct paths were averaged
    assert (out[8][0].paths_past_settling.values == 64).all()


def test_a_corrupted_or_truncated_block_is_detected_and_recomputed(wide, tmp_path,
                                                                   monkeypatch):
    """Interrupt a sweep after 3 of its 8 blocks, damage two stored blocks (one value
    changed inside a valid HDF5 file, one file cut in half), rerun: exactly those two
    and the 5 missing blocks are computed, and the result is the uninterrupted one."""
    path, out = wide
    calls = []

    def interrupted(sc, **kw):
        calls.append(kw["first_path"])
        ds = _SIMULATE(sc, **kw)
        if len(calls) == 4:
            ds.attrs["partial"] = 1   # what simulate() returns after a Ctrl-C
        return ds

    monkeypatch.setattr(simmod, "simulate", interrupted)
    res = tmp_path / "r.nc"
    with pytest.raises(KeyboardInterrupt):
        run_sweep(path, res, workers=1, progress=False, paths_per_task=8)
    stored = sorted((points_folder(res) / "blocks").rglob("*.nc"))
    assert len(stored) == 3
    with h5py.File(stored[0], "r+") as f:
        f["max_abs_u"][0, 0] = f["max_abs_u"][0, 0] * (1 + 1e-15) + 1e-300
    data = stored[1].read_bytes()
    stored[1].write_bytes(data[: len(data) // 2])
    calls.clear()
    monkeypatch.setattr(simmod, "simulate", lambda sc, **kw: (calls.append(kw["first_path"]),
                                                              _SIMULATE(sc, **kw))[1])
    stats: dict = {}
    ds = run_sweep(path, res, workers=1, progress=False, paths_per_task=8, stats=stats)
    assert stats == {**stats, "blocks": 8, "reused": 1, "computed": 7}
    assert sorted(calls) == sorted({0, 8, 16, 24, 32, 40, 48, 56} - {_first(stored[2])})
    xr.testing.assert_identical(_no_times(ds), _no_times(out[8][0]))
    # the point is finished: its blocks are gone, its file is intact
    assert not (points_folder(res) / "blocks").exists() or not any(
        (points_folder(res) / "blocks").rglob("*.nc"))


def _first(block_file: Path) -> int:
    return int(re.match(r"paths(\d+)-", block_file.name).group(1))


def test_sweep_summary_table_and_figures(wide, tmp_path, capsys):
    path, out = wide
    ds = out[16][0]
    header, rows = summary_rows(ds)
    assert header[0] == "controller.k" and len(rows) == 1
    z = ds.max_abs_z_after_settling_mean.values[0]
    a = int(np.nanargmax(z))
    assert rows[0][0] == "5" and rows[0][3].startswith(f"{z[a]:.4g} [")
    assert f"(agent {a + 1})" in rows[0][3]
    assert "| controller.k |" in summary_table(ds)
    rc = main(["sweep-summary", str(tmp_path.parent / "x.nc")])
    assert rc == 2
    res = tmp_path / "w16.nc"
    res.write_bytes((path.parent / "w16.nc").read_bytes())
    rc = main(["sweep-summary", str(res), "--out", str(tmp_path / "summary")])
    assert rc == 0
    names = sorted(p.name for p in (tmp_path / "summary").iterdir())
    assert names == ["sweep_controller_k.pdf", "sweep_controller_k.png", "sweep_summary.csv",
                     "sweep_summary.md"]


# --------------------------------------------------------------------------
# a real scheduler and two workers as separate processes
# --------------------------------------------------------------------------

def _wait(cond, timeout: float, what: str, every: float = 0.05):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        v = cond()
        if v:
            return v
        time.sleep(every)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """``dask scheduler`` and two ``dask worker`` processes on 127.0.0.1 (killed at the end,
    even on failure), warmed up while this process computes the references."""
    folder = tmp_path_factory.mktemp("cluster")
    sched_file = folder / "scheduler.json"
    procs: list[subprocess.Popen] = []
    client = None
    logs = []
    try:
        log = open(folder / "scheduler.log", "wb")
        logs.append(log)
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", "0",
             "--no-dashboard", "--scheduler-file", str(sched_file)],
            env=_env(), stdout=log, stderr=subprocess.STDOUT, cwd=folder))
        _wait(lambda: sched_file.is_file() and sched_file.stat().st_size > 0, 60,
              "the scheduler file")
        address = json.loads(sched_file.read_text())["address"]
        workers = []
        for k in range(2):
            log = open(folder / f"worker{k}.log", "wb")
            logs.append(log)
            p = subprocess.Popen(
                [sys.executable, "-m", "dask", "worker", address, "--nthreads", "1",
                 "--nworkers", "1", "--no-nanny", "--no-dashboard", "--name", f"w{k}",
                 "--local-directory", str(folder / f"w{k}")],
                env=_env(), stdout=log, stderr=subprocess.STDOUT, cwd=folder)
            procs.append(p)
            workers.append(p)
        client = distributed.Client(address, timeout=30, set_as_default=False)
        client.wait_for_workers(2, timeout=120)
        pids = client.run(os.getpid)
        assert sorted(pids.values()) == sorted(p.pid for p in workers)
        yield {"address": address, "client": client, "pids": pids, "folder": folder,
               "procs": procs}
    finally:
        if client is not None:
            client.close(timeout=10)
        for p in reversed(procs):
            _stop(p)
        for f in logs:
            f.close()


@pytest.fixture(scope="module")
def warm_cluster(cluster):
    """The cluster with the kernel compiled in both workers (started at once, so that
    it runs in parallel with this process's reference)."""
    cluster["warm"] = [cluster["client"].submit(
        _cluster.warm_up, "vehicles", workers=[a], pure=False, allow_other_workers=False)
        for a in cluster["pids"]]
    return cluster


def test_an_unreachable_scheduler_is_one_line_error():
    ex = _cluster.Executor(1, "tcp://127.0.0.1:9", connect_timeout=1)
    with pytest.raises(ScenarioError, match=r"--scheduler = 'tcp://127.0.0.1:9': cannot "
                                            r"connect to the Dask scheduler"):
        with ex:
            pass


def test_failing_points_come_back_from_external_workers(cluster, tmp_path):
    """The wiring through --scheduler without compiling: points made invalid after
    validation fail in the workers' scenario parser, each with its own error."""
    import dataclasses

    from fuzzybct.sweep import load_sweep

    path = _write_sweep(tmp_path, {"controller.k": [3, 8]}, {"paths": 3, "horizon": 0.05,
                                                            "dt": 1e-5})
    sw = load_sweep(path)
    broken = []
    for i, p in enumerate(sw.points):
        scenario = copy.deepcopy(p.scenario)
        scenario["controller"]["tau"] = -(i + 1.0)
        broken.append(dataclasses.replace(p, scenario=scenario))
    sw = dataclasses.replace(sw, points=tuple(broken))
    lines: list[str] = []
    stats: dict = {}
    ds = run_sweep(sw, tmp_path / "out.nc", scheduler=cluster["address"], progress=False,
                   paths_per_task=1, log=lines.append, stats=stats)
    assert f"dask: scheduler {cluster['address']}, 2 worker(s) now" in lines
    assert stats["blocks"] == stats["computed"] == 6
    assert (ds.status.values == "failed").all()
    for i, p in enumerate(sw.points):
        err = str(ds.error.values[p.index])
        assert err.startswith("ScenarioError: ") and f"controller.tau = -{i + 1}.0" in err


@pytest.fixture(scope="module")
def long_reference(tmp_path_factory):
    folder = tmp_path_factory.mktemp("long")
    path = _write_sweep(folder, *LONG)
    ds = run_sweep(path, folder / "ref.nc", workers=1, progress=False, paths_per_task=4)
    assert (ds.status.values == "ok").all()
    return path, ds


def _compile_seconds(cluster) -> list[float]:
    return [f.result(timeout=600) for f in cluster["warm"]]


@pytest.mark.slow
def test_a_sweep_through_an_external_scheduler_equals_one_process(warm_cluster, long_reference,
                                                                  tmp_path, capsys,
                                                                  monkeypatch):
    cluster = warm_cluster
    path, ref = long_reference
    compile_s = _compile_seconds(cluster)
    assert all(s > 0 for s in compile_s)
    print(f"kernel compilation per worker: {', '.join(f'{s:.1f} s' for s in compile_s)}")
    monkeypatch.setenv("FUZZYBCT_SCHEDULER", cluster["address"])   # as --scheduler
    capsys.readouterr()
    rc = main(["sweep", str(path), "--out", str(tmp_path / "c.nc"), "--paths-per-task", "2"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert f"dask: scheduler {cluster['address']}, 2 worker(s)" in err
    assert "blocks: 4 computed, 0 reused of 4" in out
    ds = load_result(tmp_path / "c.nc")
    xr.testing.assert_identical(_no_times(ds), _no_times(ref))
    # each worker compiled once (in the warm-up), not again for the sweep's tasks
    compiled = cluster["client"].run(_cluster.compile_report)
    assert sorted(compiled) == sorted(cluster["pids"])
    assert all(len(v) == 1 for v in compiled.values()), compiled


def _cli(path, out, address, per_task="1") -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "fuzzybct.cli", "sweep", str(path), "--out", str(out),
         "--scheduler", address, "--paths-per-task", per_task],
        env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _idle(client) -> bool:
    return not any(client.processing().values())


@pytest.mark.slow
def test_sigkill_of_the_client_then_a_rerun_computes_only_the_missing_blocks(
        warm_cluster, long_reference, tmp_path):
    cluster = warm_cluster
    path, ref = long_reference
    _compile_seconds(cluster)
    client = cluster["client"]
    out = tmp_path / "k.nc"
    blocks = points_folder(out) / "blocks"
    proc = _cli(path, out, cluster["address"])
    try:
        _wait(lambda: proc.poll() is not None or len(list(blocks.rglob("*.nc"))) >= 2, 300,
              "two stored blocks")
        assert proc.poll() is None, "the sweep finished before it could be killed"
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
    # the scheduler drops the dead client's tasks
    _wait(lambda: _idle(client), 60, "the scheduler to drop the dead client's tasks")
    finished = [p for p in points_folder(out).glob("*.nc")]
    stored = sorted(blocks.rglob("*.nc")) if blocks.is_dir() else []
    unfinished_stored = [b for b in stored if not (points_folder(out) /
                                                    f"{b.parent.name}.nc").exists()]
    n_todo = (2 - len(finished)) * 4
    assert 0 < 4 * len(finished) + len(unfinished_stored) < 8   # killed half-way
    proc = _cli(path, out, cluster["address"])
    try:
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
    assert proc.returncode == 0, stderr
    m = re.search(r"blocks: (\d+) computed, (\d+) reused of (\d+)", stdout)
    assert m, stdout
    assert (int(m[1]), int(m[2]), int(m[3])) == (
        n_todo - len(unfinished_stored), len(unfinished_stored), n_todo)
    print(f"client SIGKILLed with {len(finished)} point(s) and {len(unfinished_stored)} "
          f"block(s) of unfinished points stored; the rerun: {m[0]}")
    xr.testing.assert_identical(_no_times(load_result(out)), _no_times(ref))


@pytest.mark.slow
def test_killing_a_worker_during_a_sweep_it_still_completes_identically(
        warm_cluster, long_reference, tmp_path):
    """SIGKILL one of the two workers while it holds a block; the scheduler gives the
    block to the other worker (runs last: the killed worker stays dead)."""
    cluster = warm_cluster
    path, ref = long_reference
    _compile_seconds(cluster)
    client = cluster["client"]
    out = tmp_path / "w.nc"
    proc = _cli(path, out, cluster["address"])
    try:
        def busy():
            held = {a: [k for k in keys if str(k).startswith("sweep-block-")]
                    for a, keys in client.processing().items()}
            return next(((a, k) for a, k in held.items() if k), None)

        victim, keys = _wait(busy, 300, "a worker holding a block")
        time.sleep(0.1)
        assert proc.poll() is None, "the sweep finished before a worker could be killed"
        os.kill(cluster["pids"][victim], signal.SIGKILL)
        print(f"SIGKILLed worker {victim} (pid {cluster['pids'][victim]}) holding {keys}")
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
    assert proc.returncode == 0, stderr
    assert "blocks: 8 computed, 0 reused of 8" in stdout
    _wait(lambda: len(client.scheduler_info(n_workers=-1)["workers"]) == 1, 60,
          "the scheduler to drop the killed worker")
    xr.testing.assert_identical(_no_times(load_result(out)), _no_times(ref))


def test_the_convergence_study_on_the_layer_equals_the_study_in_this_process():
    """The convergence study runs on the execution layer too: blocks of 1 path give the
    same table (every statistic, per path included) as the runs in this process."""
    from fuzzybct.studies.convergence import convergence_study

    kw = dict(methods=["euler-maruyama"], dts=[2e-5], ref_dt=1e-5, paths=2, horizon=0.02,
              record_every=0.01, seed=4)
    here = convergence_study("numerical", **kw).table
    with _cluster.Executor(1) as ex:
        there = convergence_study("numerical", executor=ex, paths_per_task=1, **kw).table
    drop = [v for v in here.data_vars if "wall" in v]
    a, b = here.drop_vars(drop), there.drop_vars(drop)
    for t in (a, b):
        for k in ("summary", "total_wall_time_s"):
            t.attrs.pop(k, None)
    xr.testing.assert_identical(a, b)


# --------------------------------------------------------------------------
# scheduler addresses: checked at once, a refused port fails fast
# --------------------------------------------------------------------------

@pytest.mark.parametrize("given, expect", [
    ("tcp://127.0.0.1:8786", "tcp://127.0.0.1:8786"),
    ("127.0.0.1:8786", "tcp://127.0.0.1:8786"),
    ("tls://sched.example.org:8786", "tls://sched.example.org:8786"),
    ("tcp://[::1]:8786", "tcp://[::1]:8786"),
    (" TCP://host:1 ", "tcp://host:1"),
])
def test_a_scheduler_address_is_parsed(given, expect):
    assert _cluster.parse_scheduler(given) == expect


@pytest.mark.parametrize("given, rule", [
    ("garbage", "is not a scheduler address"),
    ("http://127.0.0.1:8787", "is a web address"),
    ("tcp://127.0.0.1", "is not a scheduler address"),
    ("tcp://127.0.0.1:abc", "no valid port"),
    ("tcp://127.0.0.1:0", "no valid port"),
    ("ftp://host:21", "has the scheme 'ftp'"),
    ("tcp://host:8786/path", "is not a scheduler address"),
])
def test_a_malformed_scheduler_address_is_refused_with_the_expected_form(given, rule):
    with pytest.raises(ScenarioError) as info:
        _cluster.Executor(1, given)   # at construction: before anything starts
    msg = str(info.value)
    assert msg.startswith(f"--scheduler = {given!r}: ") and rule in msg
    assert "tcp://HOST:PORT" in msg


def test_a_malformed_scheduler_variable_is_named_and_refused_with_status_2(
        tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("FUZZYBCT_SCHEDULER", "garbage")
    monkeypatch.setattr(simmod, "simulate", _no_simulate)
    path = _write_sweep(tmp_path, *WIDE)
    capsys.readouterr()
    rc = main(["sweep", str(path), "--out", str(tmp_path / "out.nc")])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.strip().splitlines() == [
        "error: $FUZZYBCT_SCHEDULER = 'garbage': is not a scheduler address; expected "
        "tcp://HOST:PORT (or tls://HOST:PORT), e.g. tcp://127.0.0.1:8786"]
    assert not list(tmp_path.glob("out*"))
    # the API reads the variable too, and names it
    with pytest.raises(ScenarioError, match=r"^\$FUZZYBCT_SCHEDULER = 'garbage'"):
        _cluster.Executor(1)


def _no_simulate(*args, **kw):
    raise AssertionError("simulated although the scheduler address was refused")


def test_a_refused_port_fails_within_seconds_without_a_traceback(tmp_path, capfd):
    path = _write_sweep(tmp_path, *WIDE)
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "fuzzybct.cli", "sweep", str(path), "--out",
         str(tmp_path / "out.nc"), "--scheduler", "tcp://127.0.0.1:1"],
        capture_output=True, text=True, env=_env(), timeout=120)
    wall = time.perf_counter() - t0
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and "__del__" not in proc.stderr
    assert proc.stderr.strip().splitlines()[-1:] == [
        "error: --scheduler = 'tcp://127.0.0.1:1': cannot connect to the Dask scheduler: "
        "connection refused (nothing listens on that port; start one with `python -m dask "
        "scheduler`)"]
    assert wall < 15, f"{wall:.1f} s"   # the interpreter's start and imports included


def test_a_server_that_never_answers_times_out_without_a_traceback(capfd):
    import socket

    with socket.socket() as srv:   # takes the connection, never speaks Dask
        srv.bind(("127.0.0.1", 0))
        srv.listen(4)
        address = f"tcp://127.0.0.1:{srv.getsockname()[1]}"
        t0 = time.perf_counter()
        with pytest.raises(ScenarioError, match=r"no answer within 1 s: is it the address "
                                                r"of a Dask scheduler\?"):
            with _cluster.Executor(1, address, connect_timeout=1):
                pass
        assert time.perf_counter() - t0 < 6
    import gc

    gc.collect()
    err = capfd.readouterr().err
    assert "Traceback" not in err and "__del__" not in err


def _always_fails(sc, **kw):
    raise RuntimeError("boom: not simulated in this test")


def test_the_default_sweep_runs_in_this_process_without_distributed(tmp_path, monkeypatch,
                                                                   capsys):
    """A plain install has no ``distributed``: the default (no --workers) runs the points
    in this process and says so in one line, instead of refusing."""
    import sys

    from fuzzybct import _cluster

    monkeypatch.setitem(sys.modules, "distributed", None)   # import distributed fails
    assert not _cluster.has_distributed()
    lines = []
    assert _cluster.Executor(None, log=lines.append).workers == 1
    assert len(lines) == 1 and "'distributed' is not installed" in lines[0]
    path = _write_sweep(tmp_path, {"controller.k": [3, 8], "performance.sigma_inf": [0.7, 0.9]},
                        WIDE[1])
    monkeypatch.setattr(simmod, "simulate", _always_fails)
    capsys.readouterr()
    rc = main(["sweep", str(path), "--out", str(tmp_path / "r.nc")])
    out, err = capsys.readouterr()
    assert rc == 1, err   # every point failed (by the patched simulate), none refused
    assert "4 point(s), 4 failed" in out
    assert sum("running in this process: the package 'distributed' is not installed" in line
               for line in err.splitlines()) == 1
    # an explicit --workers 2 still needs it, and says so
    rc = main(["sweep", str(path), "--out", str(tmp_path / "r2.nc"), "--workers", "2"])
    assert rc == 2 and "needs the package 'distributed'" in capsys.readouterr().err


def test_the_warm_up_run_keeps_its_own_warnings_to_itself(monkeypatch, recwarn):
    """The two-step compile run ends long before any fault window: its "never acts"
    warnings are not the task's (sweeps printed them, with a source line)."""
    import warnings

    from fuzzybct._preflight import PreflightWarning

    def fake(sc, **kw):
        warnings.warn("faults.windows[0] starts after the horizon = 2e-05 s: it never acts",
                      PreflightWarning)

    monkeypatch.setattr(simmod, "simulate", fake)
    monkeypatch.setattr(_cluster, "_COMPILED", {})
    assert _cluster.warm_up(load_scenario("vehicles")) >= 0
    assert not [w for w in recwarn if issubclass(w.category, PreflightWarning)]
