"""The explicit stabilised scheme "sk-rock" on the closed loop (its orders on the linear
test SDE are tested with every explicit scheme in test_schemes.py).

- the stages setting travels from the scenario and the keyword to the kernel;
- on the same Brownian path (the kernel's counter-based increments, summed over
  substeps), its error against fine explicit EM falls with the step as first order;
- it is stable at steps where explicit EM is not, on the stiff linear test SDE through
  the same time loop (test_schemes.py), and a bad stage count is refused by name.
"""

from __future__ import annotations

import numpy as np
import pytest

from fuzzybct.config import load_scenario
from fuzzybct.errors import ScenarioError
from fuzzybct.simulation import simulate

FINE = 18  # reference EM at 2^-18 s


def _run(method, k, stages=None, horizon=0.25, paths=4):
    kw = {} if stages is None else {"stages": stages}
    return simulate("vehicles", paths=paths, seed=3, horizon=horizon, dt=2.0 ** -k,
                    record_every=2.0 ** -6, method=method, noise="philox",
                    brownian_substeps=2 ** (FINE - k), threads=1, progress=False, **kw)


def test_stages_reach_the_kernel_and_the_dataset():
    sc = load_scenario("vehicles")
    assert sc.stages == 10
    assert sc.replace(stages=7).stages == 7
    ds = _run("sk-rock", 12, stages=7, horizon=2.0 ** -6, paths=1)
    assert ds.attrs["method"] == "sk-rock" and ds.attrs["stages"] == 7
    # 7 evaluations a step (the loop's own evaluation at each step point is counted apart)
    n = round(2.0 ** -6 / 2.0 ** -12)
    assert ds.attrs["rhs_evaluations"] == 7 * n + (n + 1)


def test_a_stage_count_out_of_range_is_refused_by_name():
    with pytest.raises(ScenarioError) as info:
        simulate("vehicles", method="sk-rock", stages=0, horizon=0.01, progress=False)
    assert info.value.field == "simulation.stages"


def test_error_against_fine_em_falls_with_the_step_on_the_same_brownian_path():
    ref = _run("euler-maruyama", FINE)
    assert np.all(ref.status.values == 0)
    errs = []
    for k in (13, 14, 15):
        ds = _run("sk-rock", k, stages=10)
        assert np.all(ds.status.values == 0)
        # the states at the common record times (every 2^-6 s)
        d = np.abs(ds.x.values - ref.x.values)
        errs.append(float(np.nanmax(d) / np.nanmax(np.abs(ref.x.values))))
    # first order: halving the step at least 1.6x smaller an error
    assert errs[0] > 1.6 * errs[1] > 1.6 ** 2 * errs[2], errs
    assert errs[2] < 1e-2, errs
