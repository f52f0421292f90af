"""reproduce's time estimate says what it is, and the README's figure is the measured one."""

from __future__ import annotations

import re
from pathlib import Path

from fuzzybct import report

README = Path(__file__).resolve().parents[1] / "README.md"


def test_the_estimate_is_not_called_a_bound_and_names_the_measurements():
    last = report.plan_lines(report.default_plan(4))[-1]
    assert last.startswith("estimated total: about ")
    assert "upper bound" not in last and "not a bound" in last
    assert f"{report.MEASURED_QUIET_S / 60:.1f} min on a quiet 2-core machine" in last
    assert f"{report.MEASURED_LOADED_S / 60:.1f} min on 2 cores shared with other jobs" in last
    assert "upper bound" not in report.estimate_seconds.__doc__
    # conservative on a quiet machine: the estimate of 2 cores covers the measured run
    est = report.estimate_seconds(report.default_plan(4), cores=2)
    assert sum(est.values()) >= report.MEASURED_QUIET_S
    assert report.MEASURED_LOADED_S > report.MEASURED_QUIET_S


def test_the_readme_gives_the_measured_times():
    text = " ".join(README.read_text().split())
    m = re.search(r"about (\d+) minutes on a quiet 2-core machine, (\d+) with its cores "
                  r"shared by other jobs", text)
    assert m, "the README's set-up gives no time of reproduce"
    assert int(m.group(1)) == int(report.MEASURED_QUIET_S / 60 + 0.5)
    assert int(m.group(2)) == int(report.MEASURED_LOADED_S / 60 + 0.5)
    assert "about 11 minutes on 2 cores" not in text
