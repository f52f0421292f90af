"""The implicit and adaptive schemes on the closed loop (needs the lane kernel's right-hand side).

Short horizons, but the first run compiles the lane kernel's right-hand side and the
implicit step for it (minutes on a busy 2-core machine), hence ``slow``.
"""

import numpy as np
import pytest

pytest.importorskip("fuzzybct._kernel.rhs")
pytest.importorskip("fuzzybct._kernel.layout")

from fuzzybct._kernel.layout import pack  # noqa: E402
from fuzzybct._kernel.loop_adaptive import simulate_lanes  # noqa: E402
from fuzzybct._kernel.rng import path_keys  # noqa: E402
from fuzzybct.config import load_scenario  # noqa: E402
from fuzzybct.simulation import initial_state  # noqa: E402


@pytest.fixture(scope="module")
def vehicles():
    sc = load_scenario("vehicles")
    return pack(sc, noise_scale=1.0, mu_clip=1.0), initial_state(sc)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["trapezoidal", "backward-euler"])
def test_implicit_runs_agree_with_fine_em_on_the_same_paths(vehicles, method):
    m, x0 = vehicles
    keys = path_keys(3, 4)
    T = 0.02                                   # the stiff start (inputs ~1e5 at t = 0)
    ref = simulate_lanes(m, keys, x0, T, "euler-maruyama", adaptive=False, dt=2.0 ** -21,
                         lanes=4)
    assert np.all(ref["status"] == 0)
    fixed = simulate_lanes(m, keys, x0, T, method, adaptive=False, dt=2.0 ** -16, lanes=4)
    adapt = simulate_lanes(m._replace(rtol=1e-4, atol=1e-7), keys, x0, T, method,
                           adaptive=True, lanes=4)
    for r in (fixed, adapt):
        assert np.all(r["status"] == 0)
        y = r["x"][m.boff[:-1]]
        yr = ref["x"][m.boff[:-1]]
        # outputs within 2 % of the output range (0.1 .. 0.3) of the fine reference
        assert np.max(np.abs(y - yr)) < 2e-2 * 0.3
    # the adaptive run takes far fewer steps than the fine fixed one
    assert adapt["accepted"].mean() < fixed["accepted"].mean()
