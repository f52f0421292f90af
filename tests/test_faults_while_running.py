"""Faults while running (issue "Hardening", item 3): Ctrl-C, kill -9, a full disk,
an unwritable folder and ``--overwrite``; SIGTERM, SIGHUP and two writers of one
file (second hardening round).

Decisions these tests pin down (see the docstring of fuzzybct.io):

* Ctrl-C during ``fuzzybct run`` ends the run at the next chunk boundary; what
  was simulated is written (``attrs["partial"] = 1``) and the exit status is 130.
* A first Ctrl-C while a file is being written is held back until the file is
  in place; a second one interrupts at once and the previous file stays.
* A writer killed outright never leaves a file under the final name: the
  previous file stays intact.  Its temporary ``.<name>.*.part`` file may stay
  behind and is not removed by later writes (it could belong to another
  process writing the same name at that moment).
* SIGTERM and SIGHUP during ``fuzzybct run`` are handled as Ctrl-C, with exit
  status 128 + the signal (143, 129); one that arrives while the result is
  written is held until the file is complete.
* A second ``fuzzybct run`` writing the same ``--out`` while the first runs is
  refused at once (``<out>.lock``), before any work; a killed writer's lock
  file does not block the next run.
* A full disk, a missing permission or a read-only file system is one line,
  ``output = '<file>': could not write the file (<reason>); nothing was written
  under this name``, and the command line exits with status 2.
"""

from __future__ import annotations

import errno
import hashlib
import os
import selectors
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

import fuzzybct
import fuzzybct.io as fio
import fuzzybct.simulation as simmod
from fuzzybct.errors import _short  # the value as error messages show it
from fuzzybct.cli import main
from fuzzybct.errors import ScenarioError
from fuzzybct.io import load_result, save_dataset


def _small(value: float, n: int = 2000) -> xr.Dataset:
    rng = np.random.default_rng(int(value * 1000))
    return xr.Dataset({"a": (("x",), rng.random(n) + value)},
                      attrs={"fuzzybct_version": fuzzybct.__version__, "partial": 0})


def _sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _one_line_error(rc: int, err: str) -> str:
    assert rc == 2, err
    lines = err.rstrip("\n").split("\n")
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in err, err
    return lines[0]


def _fake_simulate(*args, **kw):
    """Stands in for simulate() in command-line tests that only exercise the writing."""
    ds = _small(1.0)
    ds["funnel_exit_time"] = (("path",), [np.nan])
    ds["diverged_time"] = (("path",), [np.nan])
    ds["max_abs_z_after_settling"] = (("path", "agent"), [[1e-3, 2e-3]])
    ds["max_abs_u"] = (("path", "agent"), [[1.0, 2.0]])
    ds["iae_transient"] = (("path", "agent"), [[1e-2, 2e-2]])
    ds["max_abs_x"] = (("path", "agent"), [[1.0, 1.0]])
    ds.attrs.update({"dt": 1e-5, "method": "euler-maruyama", "wall_time_s": 0.1,
                     "horizon": 20.0, "sigma_inf": 0.05, "settling_time": 1.5})
    return ds


def _run_cli(argv, capsys):
    capsys.readouterr()
    rc = main(list(argv))
    return (rc, *capsys.readouterr())


# --------------------------------------------------------------------------
# Ctrl-C
# --------------------------------------------------------------------------

# `fuzzybct run` as the console script runs it (fuzzybct.cli.main), with a hook
# that announces each chunk of the simulation on stderr, so that the test knows
# when the first chunk is done without guessing the compilation time.
_ANNOUNCING_CLI = textwrap.dedent("""
    import sys
    import fuzzybct.simulation as simmod
    real, count = simmod.brownian_increments, [0]
    def announcing(*args, **kw):
        count[0] += 1
        print(f"test-hook: chunk {count[0]}", file=sys.stderr, flush=True)
        return real(*args, **kw)
    simmod.brownian_increments = announcing
    from fuzzybct.cli import main
    sys.exit(main(sys.argv[1:]))
""")


def _default_signals():
    # a shell may start background jobs with SIGINT ignored (Python then never raises
    # KeyboardInterrupt), and nohup starts them with SIGHUP ignored, which the CLI
    # respects (it leaves an ignored signal ignored): the child starts as from a terminal
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_DFL)


def _wait_for(proc, text: str, limit_s: float) -> str:
    """Read proc's stderr until a line contains `text` (or the process ends)."""
    seen = []
    sel = selectors.DefaultSelector()
    sel.register(proc.stderr, selectors.EVENT_READ)
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        if not sel.select(timeout=1.0):
            if proc.poll() is not None:
                break
            continue
        line = proc.stderr.readline()
        if not line:
            break
        seen.append(line)
        if text in line:
            return "".join(seen)
    proc.kill()
    raise AssertionError(f"never saw {text!r}; stderr so far: {''.join(seen)[-2000:]}")


def test_ctrl_c_during_run_writes_the_partial_result(tmp_path):
    """vehicles, 1 path, 20 s at dt = 1e-5: two chunks of about 1e6 steps; Ctrl-C in
    the second chunk keeps the first (about 10.5 s) and NaN after it."""
    out = tmp_path / "r.nc"
    proc = subprocess.Popen(
        # the hook announces each chunk's NumPy draw of its increments: pcg64 ones
        [sys.executable, "-c", _ANNOUNCING_CLI, "run", "vehicles", "--horizon", "20",
         "--dt", "1e-5", "--noise", "pcg64", "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=_default_signals, cwd=tmp_path)
    try:
        # the compilation (~20 s, more on a loaded machine) comes before chunk 1
        _wait_for(proc, "test-hook: chunk 2", limit_s=400)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr
    assert "PARTIAL (interrupted)" in stdout and f"wrote {out}" in stdout.replace("\n", "")
    assert "Traceback" not in stderr
    ds = load_result(out)
    assert ds.attrs["partial"] == 1
    y = ds.y.isel(path=0, agent=0).values
    done = np.isfinite(y)
    n = int(done.sum())
    assert 0 < n < y.size
    assert done[:n].all() and np.isnan(y[n:]).all()  # finite, then trailing NaN
    assert 1.5 < float(ds.time[n - 1]) < 19.0
    assert np.isfinite(ds.max_abs_z_after_settling.values).all()  # past T_s = 1.5 s


def test_ctrl_c_while_writing_is_held_back_until_the_file_is_complete(tmp_path, monkeypatch):
    out = tmp_path / "x.nc"
    real = fio._write_bytes

    def interrupted_write(tmp, data):
        real(tmp, data[: len(data) // 2])
        signal.raise_signal(signal.SIGINT)  # Ctrl-C in the middle of the write
        real(tmp, data)

    monkeypatch.setattr(fio, "_write_bytes", interrupted_write)
    ds = _small(2.0)
    with pytest.raises(KeyboardInterrupt):
        save_dataset(ds, out)
    xr.testing.assert_identical(load_result(out), ds)  # written in full first
    assert list(tmp_path.iterdir()) == [out]


def test_a_second_ctrl_c_interrupts_the_write_and_keeps_the_old_file(tmp_path, monkeypatch):
    out = tmp_path / "x.nc"
    first = _small(1.0)
    save_dataset(first, out)
    before = _sha(out)
    real = fio._write_bytes

    def twice_interrupted(tmp, data):
        real(tmp, data[: len(data) // 2])
        signal.raise_signal(signal.SIGINT)
        signal.raise_signal(signal.SIGINT)
        raise AssertionError("the second Ctrl-C did not interrupt")

    monkeypatch.setattr(fio, "_write_bytes", twice_interrupted)
    with pytest.raises(KeyboardInterrupt):
        save_dataset(_small(2.0), out, overwrite=True)
    assert _sha(out) == before
    assert list(tmp_path.iterdir()) == [out]  # the temporary file is removed
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


# --------------------------------------------------------------------------
# kill -9 in the middle of a write
# --------------------------------------------------------------------------

_KILLED_WRITER = textwrap.dedent("""
    import sys, time
    import numpy as np, xarray as xr
    import fuzzybct, fuzzybct.io as fio
    real = fio._write_bytes
    def half_then_hang(tmp, data):
        real(tmp, data[: len(data) // 2])
        print("half written", tmp, flush=True)
        time.sleep(600)
    fio._write_bytes = half_then_hang
    rng = np.random.default_rng(1)
    ds = xr.Dataset({"a": (("x",), rng.random(2_000_000))},
                    attrs={"fuzzybct_version": fuzzybct.__version__})
    fio.save_dataset(ds, sys.argv[1], overwrite=True)
""")


def test_sigkill_during_a_write_leaves_the_previous_file_intact(tmp_path):
    out = tmp_path / "x.nc"
    first = _small(1.0)
    save_dataset(first, out)
    before = _sha(out)
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_WRITER, str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("half written"), proc.stderr.read()
        part = Path(line.split(" ", 2)[2].strip())
        assert part.stat().st_size > 0
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    assert _sha(out) == before
    xr.testing.assert_identical(load_result(out), first)
    # the debris: the half-written temporary file, never under the final name
    debris = sorted(p.name for p in tmp_path.iterdir() if p != out)
    assert debris == [part.name] and part.name.startswith(".x.nc.") and part.name.endswith(
        ".part")
    with pytest.raises(ScenarioError, match="not a readable netCDF file"):
        load_result(part)
    # a later write replaces the file and leaves the debris alone (see the docstring)
    second = _small(3.0)
    save_dataset(second, out, overwrite=True)
    xr.testing.assert_identical(load_result(out), second)
    assert part.exists()


# --------------------------------------------------------------------------
# a full disk
# --------------------------------------------------------------------------

def _full_disk_after_half(monkeypatch):
    real = fio._write_bytes

    def full(tmp, data):
        real(tmp, data[: len(data) // 2])
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(fio, "_write_bytes", full)


def test_full_disk_is_one_clear_error_and_no_file(tmp_path, monkeypatch):
    _full_disk_after_half(monkeypatch)
    out = tmp_path / "x.nc"
    with pytest.raises(ScenarioError) as info:
        save_dataset(_small(1.0), out)
    msg = str(info.value)
    assert msg == (f"output = {_short(str(out))}: could not write the file (No space left on "
                   "device); nothing was written under this name")
    assert list(tmp_path.iterdir()) == []


def test_full_disk_keeps_the_previous_file(tmp_path, monkeypatch):
    out = tmp_path / "x.nc"
    save_dataset(_small(1.0), out)
    before = _sha(out)
    _full_disk_after_half(monkeypatch)
    with pytest.raises(ScenarioError, match="No space left on device"):
        save_dataset(_small(2.0), out, overwrite=True)
    assert _sha(out) == before and list(tmp_path.iterdir()) == [out]


def test_full_disk_on_the_command_line(tmp_path, monkeypatch, capsys):
    _full_disk_after_half(monkeypatch)
    monkeypatch.setattr(simmod, "simulate", _fake_simulate)
    out = tmp_path / "r.nc"
    rc, _, err = _run_cli(["run", "vehicles", "--out", str(out)], capsys)
    line = _one_line_error(rc, err)
    assert _short(str(out)) in line and "No space left on device" in line
    assert list(tmp_path.iterdir()) == []


def test_an_hdf5_error_text_is_reduced_to_its_reason():
    exc = OSError("Can't close file (file write failed: time = Sun, filename = '/x/.a.nc.q.part',"
                  " file descriptor = 3, errno = 28, error message = 'No space left on device',"
                  " buf = 0x5, total write size = 2048)")
    assert fio._reason(exc) == "No space left on device"


@pytest.fixture
def tiny_tmpfs():
    """A 256 KiB tmpfs (root only): a real full disk."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    where = Path(tempfile.mkdtemp(prefix="fuzzybct-full-"))
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(where)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        where.rmdir()
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", str(where)], check=False)
        where.rmdir()


def test_a_really_full_disk(tiny_tmpfs):
    """1.6 MB of random numbers onto 256 KiB, in a child process: a broken HDF5 file
    object once crashed the interpreter there (segmentation fault at exit)."""
    script = textwrap.dedent("""
        import sys, numpy as np, xarray as xr, fuzzybct
        from fuzzybct.io import save_dataset
        from fuzzybct.errors import ScenarioError
        ds = xr.Dataset({"a": (("x",), np.random.default_rng(0).random(200_000))},
                        attrs={"fuzzybct_version": fuzzybct.__version__})
        try:
            save_dataset(ds, sys.argv[1])
        except ScenarioError as err:
            print(err)
    """)
    out = tiny_tmpfs / "x.nc"
    r = subprocess.run([sys.executable, "-c", script, str(out)], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stderr == ""
    assert r.stdout.strip() == (f"output = {_short(str(out))}: could not write the file (No space "
                                "left on device); nothing was written under this name")
    assert list(tiny_tmpfs.iterdir()) == []


# --------------------------------------------------------------------------
# an unwritable folder
# --------------------------------------------------------------------------

@pytest.fixture
def unwritable_folder(tmp_path):
    """A folder this process may not write to: a read-only tmpfs for root (who may
    write to any mode-0555 folder), a mode-0555 folder for anyone else."""
    if os.geteuid() != 0:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        try:
            yield ro
        finally:
            ro.chmod(0o755)
        return
    ro = Path(tempfile.mkdtemp(prefix="fuzzybct-ro-"))
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(ro)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        ro.rmdir()
        pytest.skip(f"cannot mount a read-only tmpfs here: {r.stderr.strip()}")
    try:
        yield ro
    finally:
        subprocess.run(["umount", str(ro)], check=False)
        ro.rmdir()


def test_unwritable_output_folder(unwritable_folder, monkeypatch, capsys):
    """`run` refuses a folder it cannot write to before simulating anything."""
    out = unwritable_folder / "x.nc"

    def must_not_run(*a, **k):
        raise AssertionError("simulated although the output would be refused")

    monkeypatch.setattr(simmod, "simulate", must_not_run)
    rc, _, err = _run_cli(["run", "vehicles", "--out", str(out)], capsys)
    assert _one_line_error(rc, err) == f"error: --out = {_short(str(out))}: the folder is not writable"
    with pytest.raises(ScenarioError, match="the folder is not writable"):
        save_dataset(_small(1.0), out)
    assert list(unwritable_folder.iterdir()) == []


def test_permission_refused_at_the_write_is_one_clear_error(tmp_path, monkeypatch):
    """A folder that looks writable (os.access) but refuses the file (ACLs, root on
    an immutable folder): the temporary file cannot even be created."""
    def refuse(*args, **kw):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES))

    monkeypatch.setattr(fio.tempfile, "mkstemp", refuse)
    with pytest.raises(ScenarioError) as info:
        save_dataset(_small(1.0), tmp_path / "x.nc")
    assert str(info.value) == (f"output = {_short(str(tmp_path / 'x.nc'))}: could not write the "
                               "file (Permission denied); nothing was written under this name")


# --------------------------------------------------------------------------
# --overwrite
# --------------------------------------------------------------------------

def test_an_existing_file_is_kept_without_overwrite(tmp_path):
    out = tmp_path / "x.nc"
    save_dataset(_small(1.0), out)
    before = _sha(out)
    with pytest.raises(ScenarioError, match="file exists; pass --overwrite"):
        save_dataset(_small(2.0), out)
    assert _sha(out) == before
    second = _small(2.0)
    save_dataset(second, out, overwrite=True)
    xr.testing.assert_identical(load_result(out), second)
    assert list(tmp_path.iterdir()) == [out]
    umask = os.umask(0)
    os.umask(umask)
    assert out.stat().st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's 0600


def test_overwrite_never_replaces_a_directory(tmp_path):
    (tmp_path / "d.nc").mkdir()
    with pytest.raises(ScenarioError, match="is a directory"):
        save_dataset(_small(1.0), tmp_path / "d.nc", overwrite=True)


def test_run_refuses_an_existing_file_before_simulating(tmp_path, monkeypatch, capsys):
    out = tmp_path / "r.nc"
    save_dataset(_small(1.0), out)
    before = _sha(out)

    def must_not_run(*a, **k):
        raise AssertionError("simulated although the output would be refused")

    monkeypatch.setattr(simmod, "simulate", must_not_run)
    rc, _, err = _run_cli(["run", "vehicles", "--out", str(out)], capsys)
    assert "file exists; pass --overwrite" in _one_line_error(rc, err)
    assert _sha(out) == before
    # with --overwrite the file is replaced
    monkeypatch.setattr(simmod, "simulate", _fake_simulate)
    rc, stdout, err = _run_cli(["run", "vehicles", "--out", str(out), "--overwrite"], capsys)
    assert rc == 0, err
    xr.testing.assert_identical(load_result(out), _fake_simulate())
    assert list(tmp_path.iterdir()) == [out]


# --------------------------------------------------------------------------
# SIGTERM and SIGHUP (second hardening round): like Ctrl-C, with 128 + signal
# --------------------------------------------------------------------------

# `fuzzybct run` with simulate() replaced by a stand-in that behaves as the
# driver does between chunks (a KeyboardInterrupt ends it with the finished part
# kept), announcing its chunks on stderr; no kernel is compiled, so the test
# takes seconds. The real driver is exercised by the slow test below.
_STAND_IN_CLI = textwrap.dedent("""
    import sys, time
    import numpy as np, xarray as xr
    import fuzzybct, fuzzybct.simulation as simmod

    def stand_in(sc, *, paths, seed, **kw):
        y = np.full(400, np.nan)
        partial = 0
        try:
            for k in range(400):
                y[k] = float(k)
                print(f"test-hook: chunk {k + 1}", file=sys.stderr, flush=True)
                time.sleep(0.05)
        except KeyboardInterrupt:
            partial = 1
        return xr.Dataset(
            {"y": (("path", "time"), y[None, :]),
             "funnel_exit_time": (("path",), [np.nan]),
             "diverged_time": (("path",), [np.nan]),
             "max_abs_z_after_settling": (("path", "agent"), [[1e-3]]),
             "max_abs_u": (("path", "agent"), [[1.0]]),
             "iae_transient": (("path", "agent"), [[1e-2]]),
             "max_abs_x": (("path", "agent"), [[1.0]])},
            attrs={"fuzzybct_version": fuzzybct.__version__, "partial": partial, "dt": 1e-5,
                   "method": "euler-maruyama", "wall_time_s": 0.1, "horizon": 20.0,
                   "sigma_inf": 0.05, "settling_time": 1.5})

    simmod.simulate = stand_in
    from fuzzybct.cli import main
    sys.exit(main(sys.argv[1:]))
""")


def _start(script, args, cwd):
    return subprocess.Popen([sys.executable, "-c", script, *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=_default_signals,
                            cwd=cwd)


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGHUP, 129)],
                         ids=["SIGTERM", "SIGHUP"])
def test_sigterm_and_sighup_write_the_partial_result(tmp_path, sig, code):
    """Was: SIGTERM ended the run silently with 143 (killed) and no file."""
    out = tmp_path / "r.nc"
    proc = _start(_STAND_IN_CLI, ["run", "numerical", "--out", str(out)], tmp_path)
    try:
        _wait_for(proc, "test-hook: chunk 3", limit_s=120)
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == code, stderr
    assert f"PARTIAL (interrupted) by {sig.name}:" in stdout, stdout
    assert f"wrote {out}" in stdout.replace("\n", "") and "Traceback" not in stderr
    ds = load_result(out)
    assert ds.attrs["partial"] == 1
    y = ds.y.values[0]
    n = int(np.isfinite(y).sum())
    assert 3 <= n < y.size and np.isfinite(y[:n]).all() and np.isnan(y[n:]).all()
    assert [p.name for p in tmp_path.iterdir()] == ["r.nc"]  # the lock file is gone


def test_sigterm_while_the_file_is_written_is_held_until_it_is_complete(tmp_path, monkeypatch,
                                                                         capsys):
    """A SIGTERM after the run, during the write: the complete file, then exit 143."""
    out = tmp_path / "r.nc"
    real = fio._write_bytes

    def terminated_write(tmp, data):
        real(tmp, data[: len(data) // 2])
        if signal.getsignal(signal.SIGTERM) in (signal.SIG_DFL, signal.SIG_IGN, None):
            raise AssertionError("no SIGTERM handler during the write")  # would kill pytest
        signal.raise_signal(signal.SIGTERM)  # held back by the handler of `run`
        real(tmp, data)

    monkeypatch.setattr(fio, "_write_bytes", terminated_write)
    monkeypatch.setattr(simmod, "simulate", _fake_simulate)
    rc, stdout, err = _run_cli(["run", "vehicles", "--out", str(out)], capsys)
    assert rc == 143, err
    assert "complete: 1 path(s)" in stdout and "SIGTERM arrived after the run" in err
    xr.testing.assert_identical(load_result(out), _fake_simulate())
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # restored


@pytest.mark.slow
def test_sigterm_during_a_real_run_writes_the_partial_result(tmp_path):
    """The real driver (compiles the kernel: minutes on a loaded machine): as the
    Ctrl-C test above, with SIGTERM and exit status 143."""
    out = tmp_path / "r.nc"
    proc = _start(_ANNOUNCING_CLI, ["run", "vehicles", "--horizon", "20", "--dt", "1e-5",
                                    "--noise", "pcg64", "--out", str(out)], tmp_path)
    try:
        _wait_for(proc, "test-hook: chunk 2", limit_s=900)
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, stderr
    assert "PARTIAL (interrupted) by SIGTERM:" in stdout and "Traceback" not in stderr
    ds = load_result(out)
    assert ds.attrs["partial"] == 1
    done = np.isfinite(ds.y.isel(path=0, agent=0).values)
    n = int(done.sum())
    assert 0 < n < done.size and done[:n].all()


# --------------------------------------------------------------------------
# two writers of one output file
# --------------------------------------------------------------------------

def _must_not_run(*a, **k):
    raise AssertionError("simulated although the output is held by another run")


def test_a_second_writer_is_refused_at_once(tmp_path, monkeypatch, capsys):
    """Was: both ran; the loser's result (106 s of work) was thrown away after its run."""
    out = tmp_path / "r.nc"
    first = _start(_STAND_IN_CLI, ["run", "numerical", "--out", str(out)], tmp_path)
    try:
        _wait_for(first, "test-hook: chunk 2", limit_s=120)  # it holds r.nc.lock now
        monkeypatch.setattr(simmod, "simulate", _must_not_run)
        rc, _, err = _run_cli(["run", "numerical", "--out", str(out)], capsys)
        line = _one_line_error(rc, err)
        assert f"--out = {_short(str(out))}: is being written by process {first.pid}" in line
        assert "choose another name" in line
        # --overwrite does not take the name from the running writer either
        rc, _, err = _run_cli(["run", "numerical", "--out", str(out), "--overwrite"], capsys)
        assert "is being written by process" in _one_line_error(rc, err)
        assert not out.exists()
        first.send_signal(signal.SIGTERM)
        first.communicate(timeout=60)
    finally:
        if first.poll() is None:
            first.kill()
    assert first.returncode == 143
    assert load_result(out).attrs["partial"] == 1  # the first writer's file, intact
    # the name is free again once the first writer is gone
    monkeypatch.setattr(simmod, "simulate", _fake_simulate)
    rc, _, err = _run_cli(["run", "numerical", "--out", str(out), "--overwrite"], capsys)
    assert rc == 0, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.nc"]


_LOCK_AND_HANG = textwrap.dedent("""
    import sys, time
    from fuzzybct.io import output_lock
    with output_lock(sys.argv[1]):
        print("locked", flush=True)
        time.sleep(600)
""")


def test_the_lock_of_a_killed_writer_is_taken_over(tmp_path, monkeypatch, capsys):
    """kill -9 leaves r.nc.lock behind, but not the lock: the next run proceeds."""
    out = tmp_path / "r.nc"
    proc = subprocess.Popen([sys.executable, "-c", _LOCK_AND_HANG, str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "locked", proc.stderr.read()
        with pytest.raises(ScenarioError, match=f"is being written by process {proc.pid}"):
            with fio.output_lock(out):
                pass
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert fio.lock_path(out).exists()  # debris of the killed writer
    monkeypatch.setattr(simmod, "simulate", _fake_simulate)
    rc, _, err = _run_cli(["run", "numerical", "--out", str(out)], capsys)
    assert rc == 0, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.nc"]


def test_a_refused_run_releases_its_lock(tmp_path, monkeypatch, capsys):
    """A run that fails after taking the lock (here: at the write) leaves no lock."""
    out = tmp_path / "r.nc"
    _full_disk_after_half(monkeypatch)
    monkeypatch.setattr(simmod, "simulate", _fake_simulate)
    rc, _, err = _run_cli(["run", "numerical", "--out", str(out)], capsys)
    assert "No space left on device" in _one_line_error(rc, err)
    assert list(tmp_path.iterdir()) == []
    with fio.output_lock(out):  # free
        pass


_COMPILING_CLI = textwrap.dedent("""
    import sys, time
    import fuzzybct.simulation as simmod

    def compiling(*args, **kw):  # a signal during the compilation, before any step
        print("test-hook: compiling", file=sys.stderr, flush=True)
        time.sleep(60)
        raise AssertionError("not interrupted")

    simmod.simulate = compiling
    from fuzzybct.cli import main
    sys.exit(main(sys.argv[1:]))
""")


def test_sigterm_before_the_first_step_is_one_line_and_no_file(tmp_path):
    out = tmp_path / "r.nc"
    proc = _start(_COMPILING_CLI, ["run", "numerical", "--out", str(out)], tmp_path)
    try:
        _wait_for(proc, "test-hook: compiling", limit_s=120)
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, stderr
    assert stderr.splitlines() == [f"error: interrupted by SIGTERM before the result was "
                                   f"written; nothing was written under {out}"]
    assert list(tmp_path.iterdir()) == []  # no result, no lock file


@pytest.mark.parametrize("argv", [["sweep", "vehicles_gains", "--workers", "1"],
                                  ["tune", "numerical", "--budget", "2"]])
def test_sweep_and_tune_refuse_a_second_writer_at_once(tmp_path, capsys, argv):
    """A result (and its resumable folder of points or trials) has one writer."""
    from fuzzybct.io import output_lock

    out = tmp_path / ("g.nc" if argv[0] == "sweep" else "t.toml")
    with output_lock(out):
        rc, _, err = _run_cli(argv + ["--out", str(out)], capsys)
    assert "is being written by process" in _one_line_error(rc, err)
    assert not out.exists()


def test_an_ignored_sighup_stays_ignored_during_a_run():
    """``nohup fuzzybct run ...``: the run must not take over the SIGHUP that nohup
    ignores (a hang-up then ends nothing), while SIGTERM still gets the handler; both
    dispositions are restored afterwards."""
    from fuzzybct.cli import _Signals

    before_hup = signal.signal(signal.SIGHUP, signal.SIG_IGN)
    before_term = signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        with _Signals() as s:
            assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
            assert signal.getsignal(signal.SIGTERM) == s._handle
        assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    finally:
        signal.signal(signal.SIGHUP, before_hup)
        signal.signal(signal.SIGTERM, before_term)
