"""Each script of examples/ runs its ``--quick`` mode to finite statistics, and the
example of ``help(fuzzybct)`` holds over its horizon.

The examples run below the printed noise (the printed noise breaks the funnel of the
numerical example on every path, docs/results/verdicts.md); these tests hold them to
a result that means something: no NaN, and the healthy cases keep the funnel.
"""

from __future__ import annotations

import math
import re
import runpy
from pathlib import Path

import numpy as np
import pytest

import fuzzybct

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"


def _main(script):
    return runpy.run_path(str(EXAMPLES / script), run_name=f"example_{script[:-3]}")["main"]


def _held(ds):
    """Every path ran to the horizon inside the funnel, and max |z| after T_s is finite."""
    s = fuzzybct.summarize(ds)
    assert float(s.funnel_exit_probability) == 0.0
    assert float(s.divergence_probability) == 0.0
    assert float(s.step_underflow_probability) == 0.0
    z = s.max_abs_z_after_settling_mean.values
    assert np.all(np.isfinite(z)), z
    return s


def test_fault_severity_quick_is_finite_and_the_healthy_loop_holds(capsys):
    rows = _main("fault_severity.py")(["--quick"])
    out = capsys.readouterr().out
    assert "nan" not in out.lower(), out
    assert [r[0] for r in rows] == [1.0, 0.5, 0.2, 0.05]
    for rho, p_exit, p_div, z, u in rows:
        assert all(math.isfinite(v) for v in (p_exit, p_div, z, u)), (rho, out)
    healthy = rows[0]
    assert healthy[1] == 0.0 and healthy[2] == 0.0, out
    # inside sigma_inf = 0.05 after T_s, with the margin the funnel is there to give
    assert healthy[3] < 0.05, out
    # the loss of effectiveness shows in the input: a weaker actuator needs a larger one
    assert rows[-1][4] > healthy[4], out


def test_ring50_quick_is_finite_and_holds(capsys):
    ds = _main("ring50.py")(["--quick"])
    out = capsys.readouterr().out
    assert "nan" not in out.lower(), out
    assert float(ds.time[-1]) > 0.8                 # past T_s: the statistic is defined
    s = _held(ds)
    assert float(s.max_abs_z_after_settling_mean.max()) < 0.05, out


def test_own_agent_quick_is_finite_and_holds(capsys):
    ds = _main("own_agent.py")(["--quick"])
    out = capsys.readouterr().out
    assert "nan" not in out.lower(), out
    assert float(ds.time[-1]) > 0.8
    s = _held(ds)
    assert float(s.max_abs_z_after_settling_mean.max()) < 0.05, out


def test_the_example_of_help_fuzzybct_holds_over_its_horizon():
    block = re.search(r"::\n\n((?:    .*\n|\n)+)", fuzzybct.__doc__).group(1)
    code = "\n".join(line[4:] for line in block.splitlines())
    assert "fuzzybct.simulate(" in code
    ns: dict = {}
    exec(compile(code, "fuzzybct.__doc__", "exec"), ns)  # noqa: S102
    ds = ns["ds"]
    assert float(ds.time[-1]) > fuzzybct.load_scenario("numerical").performance.settling_time
    _held(ds)
