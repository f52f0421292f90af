"""The catalogue of malformed inputs in ``tests/bad_inputs/`` (issue "Hardening").

Every case of ``tests/bad_inputs/cases.toml`` is either a scenario file with one
defect or a command line. For each one the CLI must exit with status 2 and
print exactly one line, ``error: <message>``, on stderr (no traceback), and the
message must contain every fragment listed under ``expect``. For a file case the
API (:func:`fuzzybct.config.load_scenario`) must raise
:class:`fuzzybct.ScenarioError` (a :class:`ValueError`) with the same message.

The CLI runs in-process (``fuzzybct.cli.main``) with ``tests/bad_inputs`` as the
working directory, so that file names in messages are the short relative ones.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import fuzzybct
import fuzzybct.simulation as simmod
from fuzzybct.cli import main
from fuzzybct.config import load_scenario
from fuzzybct.errors import ScenarioError

BAD = Path(__file__).parent / "bad_inputs"
CASES = tomllib.loads((BAD / "cases.toml").read_text(encoding="utf-8"))["case"]


def _subst(arg: str, tmp: Path) -> str:
    return arg.replace("{tmp}", str(tmp))


def _run_cli(argv, capsys) -> tuple[int, str, str]:
    capsys.readouterr()  # drop anything printed before
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def _one_error_line(rc: int, err: str) -> str:
    assert rc == 2, f"exit status {rc}, stderr: {err!r}"
    assert "Traceback" not in err
    lines = err.rstrip("\n").split("\n")
    assert len(lines) == 1, f"expected one line on stderr, got {len(lines)}: {err!r}"
    assert lines[0].startswith("error: "), lines[0]
    return lines[0][len("error: "):]


# --------------------------------------------------------------------------
# the manifest itself
# --------------------------------------------------------------------------

def test_catalogue_is_large_and_consistent():
    names = [c["name"] for c in CASES]
    assert len(names) >= 45
    assert len(set(names)) == len(names), "case names must be unique"
    for c in CASES:
        assert ("file" in c) != ("argv" in c), c["name"]
        assert c["expect"] and all(isinstance(e, str) and e for e in c["expect"]), c["name"]
    listed = {c["file"] for c in CASES if "file" in c}
    on_disk = {p.name for p in BAD.glob("*.toml")} - {"cases.toml"}
    assert listed == on_disk, "every bad input file is listed exactly once"
    assert sum("argv" in c for c in CASES) >= 10


def test_catalogue_covers_the_hardening_list():
    """The kinds of defect the issue asks for are all present."""
    text = " ".join(" ".join(c["expect"]) + " " + c.get("what", "") for c in CASES)
    for fragment in ("TOML syntax error", "did you mean 'sigma_inf'", "expected a number",
                     "square", "graph.leader", "agents.x0", "NaN and infinity",
                     "controller.k", "controller.tau", "controller.eps", "controller.delta",
                     "controller.lambda", "performance.rate", "performance.sigma_inf",
                     "performance.settling_time", "simulation.dt", "simulation.horizon",
                     "self-loop", "frustrated cycle", "spanning tree", "outside the funnel",
                     "Assumption 2", "0 < rho <= 1", "rho * nu = 0", "l_2", "agents.order",
                     "must not be empty", "leader_signal.function", "unknown model",
                     "did you mean 'numerical'", "required key is missing",
                     "folder does not exist", "--overwrite", "ftpf", "method",
                     "paths = 0", "noise_scale"):
        assert fragment in text, fragment


# --------------------------------------------------------------------------
# every case
# --------------------------------------------------------------------------

@pytest.mark.parametrize("case", CASES, ids=[c["name"] for c in CASES])
def test_bad_input(case, capsys, monkeypatch, tmp_path):
    monkeypatch.chdir(BAD)
    # every case is refused before the kernel is compiled (seconds, not minutes)
    monkeypatch.setattr(simmod, "_kernel_model", _no_kernel)  # the lane kernels
    for name in case.get("setup_files", []):
        Path(_subst(name, tmp_path)).touch()
    copies = [(BAD / a, Path(_subst(b, tmp_path))) for a, b in case.get("setup_copies", [])]
    for src, dst in copies:
        shutil.copyfile(src, dst)
    if "file" in case:
        argv = ["check", case["file"]]
    else:
        argv = [_subst(a, tmp_path) for a in case["argv"]]
    rc, out, err = _run_cli(argv, capsys)
    msg = _one_error_line(rc, err)
    missing = [e for e in case["expect"] if _subst(e, tmp_path) not in msg]
    assert not missing, f"{missing} not in message: {msg!r}"
    assert "pydantic" not in msg.lower() and "Input should be" not in msg
    if "file" in case:
        assert case["file"] in msg, "the message names the file"
        with pytest.raises(ScenarioError) as info:
            load_scenario(case["file"])
        assert isinstance(info.value, ValueError)
        assert str(info.value) == msg
        assert "\n" not in str(info.value)
    # nothing was simulated or written
    assert not list(tmp_path.glob("out*"))
    for src, dst in copies:
        assert dst.read_bytes() == src.read_bytes(), f"{dst.name} was changed"


def _no_kernel(*args, **kw):
    raise AssertionError("the kernel was compiled for an input that should be refused first")


def test_scenario_error_is_exported():
    assert fuzzybct.ScenarioError is ScenarioError
    assert issubclass(ScenarioError, ValueError)


# --------------------------------------------------------------------------
# --debug and the real console script
# --------------------------------------------------------------------------

def test_debug_flag_reraises(monkeypatch, capsys):
    monkeypatch.chdir(BAD)
    with pytest.raises(ScenarioError, match="performance.sigma0 = nan"):
        main(["--debug", "check", "nan_sigma0.toml"])


def _console_script() -> list[str]:
    exe = Path(sys.executable).with_name("fuzzybct")
    if exe.exists():
        return [str(exe)]
    return [sys.executable, "-m", "fuzzybct.cli"]


def test_console_script_exit_status_and_traceback():
    env = dict(os.environ, COLUMNS="40")  # a narrow terminal must not wrap the line
    cmd = _console_script()
    plain = subprocess.run([*cmd, "check", "unknown_key_sigma_infty.toml"], cwd=BAD,
                           capture_output=True, text=True, env=env, timeout=120)
    assert plain.returncode == 2
    lines = plain.stderr.rstrip("\n").split("\n")
    assert len(lines) == 1 and "Traceback" not in plain.stderr
    assert lines[0] == "error: " + str(_error_of("unknown_key_sigma_infty.toml"))
    debug = subprocess.run([*cmd, "--debug", "check", "unknown_key_sigma_infty.toml"],
                           cwd=BAD, capture_output=True, text=True, env=env, timeout=120)
    assert debug.returncode != 0
    assert "Traceback" in debug.stderr and "ScenarioError" in debug.stderr


def _error_of(path: str) -> ScenarioError:
    cwd = os.getcwd()
    os.chdir(BAD)
    try:
        load_scenario(path)
    except ScenarioError as err:
        return err
    finally:
        os.chdir(cwd)
    raise AssertionError(f"{path} loaded without an error")


def test_the_cli_knows_the_noise_sources_of_simulate():
    from fuzzybct import cli

    assert cli._NOISE_SOURCES == simmod.NOISE_SOURCES


@pytest.mark.parametrize("as_path", [False, True])
def test_a_long_path_keeps_its_file_name(as_path):
    """A path is shortened in the middle, so the message still names the file."""
    long = "/tmp/" + "x" * 120 + "/existing.nc"
    msg = str(ScenarioError("file exists", field="--out", value=Path(long) if as_path else long))
    assert "existing.nc" in msg and "..." in msg
    assert msg.startswith("--out = ") and msg.endswith(": file exists")
    assert len(msg) < len(long)


@pytest.mark.parametrize("magic", [b"\x89HDF\r\n\x1a\n", b"CDF\x01", b"MATLAB 5.0 MAT-file"])
def test_a_result_file_given_as_a_scenario_says_so(magic, tmp_path, capsys):
    path = tmp_path / "mynet.nc"
    path.write_bytes(magic + bytes(range(256)) * 4)   # not UTF-8 past the signature
    rc, out, err = _run_cli(["check", str(path)], capsys)
    msg = _one_error_line(rc, err)   # it was "'utf-8' codec can't decode byte 0x89"
    assert msg.startswith(str(path) + ": this is a result file")
    assert "not a scenario (TOML)" in msg and "utf-8" not in msg
    with pytest.raises(ScenarioError, match="this is a result file"):
        load_scenario(path)


def test_a_summary_of_many_agents_is_bounded():
    import numpy as np

    from fuzzybct.cli import AGENTS_LISTED, _per_agent

    few = _per_agent([0.1, 0.25])
    assert few == "agent 1: 0.1, agent 2: 0.25"
    values = np.linspace(0.0, 1.0, 10_000)
    values[5] = np.nan
    text = _per_agent(values)   # the summary of a 10 000-agent run was one 169 KB line
    assert len(text) < 200 and "agent 10000" in text and "NaN for 1 of them" in text
    assert text.startswith("over 10000 agents: largest 1 (agent 10000), median 0.5")
    assert len(_per_agent(np.ones(AGENTS_LISTED)).split(", ")) == AGENTS_LISTED
