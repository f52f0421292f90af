"""``fuzzybct warmup`` names each kernel as it compiles it, and its seconds when done."""

from __future__ import annotations

import inspect
import re

from fuzzybct import _warmup, simulation
from fuzzybct.cli import main


def test_warm_names_each_kernel_before_it_runs_and_times_it():
    lines: list[str] = []
    seen: list[list[str]] = []
    steps = [("first kernel", lambda: seen.append(list(lines))),
             ("second kernel", lambda: seen.append(list(lines)))]
    total = _warmup.warm(lines.append, steps=steps)
    assert seen == [["[1/2] first kernel ..."],
                    ["[1/2] first kernel ...", lines[1], "[2/2] second kernel ..."]]
    assert re.fullmatch(r"\[1/2\] first kernel: \d+\.\d s", lines[1])
    assert re.fullmatch(r"\[2/2\] second kernel: \d+\.\d s", lines[3])
    assert len(lines) == 4 and total >= 0.0


def test_cli_warmup_prints_each_kernel_as_it_goes(monkeypatch, capsys):
    printed_before: list[str] = []

    def step():
        printed_before.append(capsys.readouterr().out)
    monkeypatch.setattr(_warmup, "STEPS", [("loop A", step), ("loop B", step)])
    capsys.readouterr()
    assert main(["warmup"]) == 0
    out = "".join(printed_before) + capsys.readouterr().out
    assert printed_before[0].strip() == "[1/2] loop A ..."   # before it compiled
    assert "[2/2] loop B ..." in printed_before[1]
    lines = out.strip().splitlines()
    assert [ln.split(":")[0] for ln in lines[:4]] == [
        "[1/2] loop A ...", "[1/2] loop A", "[2/2] loop B ...", "[2/2] loop B"]
    assert re.fullmatch(r"kernel ready \(\d+\.\d s\)", lines[-1])


def test_the_steps_are_the_kernels_of_simulation_warmup():
    def methods(src):
        return sorted(set(re.findall(r'method="([^"]+)"', src)))
    ours = "".join(inspect.getsource(step) for _, step in _warmup.STEPS)
    theirs = inspect.getsource(simulation.warmup)
    assert methods(ours) == methods(theirs) == ["sk-rock", "trapezoidal"]
    for call in ("closed_loop_rhs(", "simulate(sc, paths=1, horizon=sc.dt, progress=False)"):
        assert call in ours and call in theirs
    assert len(_warmup.STEPS) == 4
