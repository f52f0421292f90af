"""Every code block of README.md and docs/guide.md is executed (in a scratch folder).

Blocks run in document order and share one Python namespace per document, so that a
later block can read the file an earlier one wrote.  A block preceded by
``<!-- test: slow -->`` runs only with ``pytest -m slow``; ``<!-- test: setup -->``
(package installation) is checked with ``bash -n`` and against pyproject.toml, not run;
``<!-- test: matlab -->`` is checked against the ``.mat`` file an earlier block wrote.
A ``bash`` block may hold ``fuzzybct ...`` and ``python examples/<script>.py ...``
lines only: anything else fails the test, so that no block goes untested.
"""

from __future__ import annotations

import re
import runpy
import shlex
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest
import scipy.io
from markdown_it import MarkdownIt
from typer.testing import CliRunner

from fuzzybct.cli import app

ROOT = Path(__file__).resolve().parents[1]
DOCS = {"readme": ROOT / "README.md", "guide": ROOT / "docs" / "guide.md"}


def _blocks(path: Path):
    tokens = MarkdownIt("commonmark").parse(path.read_text(encoding="utf-8"))
    out = []
    for i, tok in enumerate(tokens):
        if tok.type != "fence":
            continue
        tag = ""
        if i > 0 and tokens[i - 1].type == "html_block":
            m = re.search(r"<!--\s*test:\s*(\w+)", tokens[i - 1].content)
            tag = m.group(1) if m else ""
        out.append({"lang": tok.info.strip(), "code": tok.content, "tag": tag,
                    "line": tok.map[0] + 1})
    return out


def _check_setup(block):
    subprocess.run(["bash", "-n"], input=block["code"], text=True, check=True)
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"][
        "optional-dependencies"]
    for extra in re.findall(r'\.\[(\w+)\]', block["code"]):
        assert extra in extras, extra


def _check_matlab(block, folder: Path):
    mats = list(folder.glob("*.mat"))
    assert mats, "the MATLAB block needs a .mat file written by an earlier block"
    mat = scipy.io.loadmat(mats[0], simplify_cells=True)
    for chain in re.findall(r"\br((?:\.\w+)+)", block["code"]):
        obj = mat
        for part in chain.strip(".").split("."):
            assert part in obj, f"r{chain}: no {part!r} in {mats[0].name}"
            obj = obj[part]


def _run_bash(block, monkeypatch):
    for raw in block["code"].splitlines():
        line = raw.split(" #")[0].strip()
        if not line:
            continue
        args = shlex.split(line)
        if args in ([".", ".venv/bin/activate"], ["source", ".venv/bin/activate"]):
            # the environment of the set-up block (python3 -m venv .venv); this test
            # runs in the interpreter that has fuzzybct installed
            assert "-m venv .venv" in DOCS["readme"].read_text(), line
            continue
        if args[0] == "fuzzybct":
            res = CliRunner().invoke(app, args[1:])
            assert res.exit_code == 0, f"{line}\n{res.output}"
        elif args[0] == "python" and len(args) > 1 and args[1].startswith("examples/"):
            monkeypatch.setattr(sys, "argv", args[1:])
            runpy.run_path(args[1], run_name="__main__")
        else:
            raise AssertionError(f"no way to test this line: {line!r}")


def _run_document(name, tmp_path, monkeypatch, *, slow: bool):
    shutil.copytree(ROOT / "examples", tmp_path / "examples",
                    ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path / "examples"))
    ns: dict = {"__name__": f"{name}_blocks"}
    ran = 0
    for block in _blocks(DOCS[name]):
        where = f"{DOCS[name].name}:{block['line']}"
        t0 = time.perf_counter()
        if block["tag"] == "setup":
            _check_setup(block)
        elif block["tag"] == "matlab" or block["lang"] == "matlab":
            _check_matlab(block, tmp_path)
        elif block["tag"] == "slow" and not slow:
            continue
        elif block["lang"] == "python":
            # from a real file, so that numba's cache=True finds the source
            src = tmp_path / f"_{name}_line{block['line']}.py"
            src.write_text(block["code"], encoding="utf-8")
            exec(compile(block["code"], str(src), "exec"), ns)  # noqa: S102
        elif block["lang"] in ("bash", "sh", "console"):
            _run_bash(block, monkeypatch)
        else:
            raise AssertionError(f"{where}: a {block['lang'] or 'plain'} block is not tested")
        print(f"{where}: {time.perf_counter() - t0:.1f} s")   # shown with pytest -s
        ran += 1
    return ran


@pytest.mark.parametrize("name", sorted(DOCS))
def test_code_blocks_run(name, tmp_path, monkeypatch):
    assert _run_document(name, tmp_path, monkeypatch, slow=False) >= 3


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(DOCS))
def test_code_blocks_run_including_the_slow_ones(name, tmp_path, monkeypatch):
    _run_document(name, tmp_path, monkeypatch, slow=True)


def test_the_guide_covers_every_task():
    text = DOCS["guide"].read_text()
    for heading in ("Install", "Reproduce the paper", "Read a result", "your own scenario",
                    "third-order", "networkx", "Faults", "method and dt",
                    "Monte Carlo, sweeps, a cluster", "claims table"):
        assert re.search(rf"^## \d+\. .*{re.escape(heading)}", text, re.M | re.I), heading


def test_readme_is_short_and_starts_with_the_set_up():
    text = DOCS["readme"].read_text()
    assert len(text.splitlines()) <= 80
    first = _blocks(DOCS["readme"])[:2]
    assert [b["tag"] for b in first] == ["setup", "setup"]
    assert "docs/guide.md" in text
    for img in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text):
        assert (ROOT / img).is_file(), img


def test_the_dynamics_shown_in_the_guide_are_those_of_the_example():
    shown = next(b["code"] for b in _blocks(DOCS["guide"]) if "def third_order" in b["code"])
    module = (ROOT / "examples" / "my_agents.py").read_text()
    for line in shown.splitlines():
        assert line.strip() in module, line


@pytest.mark.parametrize("script", ["own_agent.py", "ring50.py", "fault_severity.py"])
def test_each_example_is_run_by_the_guide(script):
    assert f"python examples/{script} --quick" in DOCS["guide"].read_text()


def test_the_readme_first_run_activates_the_venv_and_gives_finite_statistics(tmp_path,
                                                                            monkeypatch):
    """The first run used to end at 0.05 s, before T_s = 0.8 s: its precision statistic
    was NaN; and it used a bare ``fuzzybct`` without saying to activate the venv."""
    import numpy as np

    from fuzzybct.config import load_scenario

    blocks = _blocks(DOCS["readme"])
    shell = next(b for b in blocks if b["lang"] == "bash" and "fuzzybct run" in b["code"])
    lines = [ln.strip() for ln in shell["code"].splitlines() if ln.strip()]
    assert lines[0] == ". .venv/bin/activate"
    t_s = load_scenario("numerical").performance.settling_time
    run = next(ln for ln in lines if ln.startswith("fuzzybct run numerical"))
    assert float(re.search(r"--horizon (\S+)", run).group(1)) > t_s
    code = next(b for b in blocks if b["lang"] == "python" and "summarize" in b["code"])
    monkeypatch.chdir(tmp_path)
    src = tmp_path / "_first_run.py"
    src.write_text(code["code"], encoding="utf-8")
    ns: dict = {"__name__": "readme_first_run"}
    exec(compile(code["code"], str(src), "exec"), ns)  # noqa: S102
    s = ns["s"]
    assert np.isfinite(s.max_abs_z_after_settling_mean.values).all()
    sigma_inf = load_scenario("numerical").performance.sigma_inf
    assert (s.max_abs_z_after_settling_mean.values < sigma_inf).all()   # Theorem 1
    assert "/reproduce/" in (ROOT / ".gitignore").read_text().splitlines()
