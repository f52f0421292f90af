"""Adaptive steps on the virtual Brownian tree (linear test SDE): convergence with the tolerance."""

import math

import numpy as np
import pytest

from fuzzybct._kernel.brownian import value_at
from fuzzybct._kernel.loop_adaptive import simulate_lanes
from fuzzybct._kernel.rng import path_keys
from fuzzybct._kernel.testproblem import linear_model


def test_adaptive_converges_on_geometric_brownian_motion():
    # X_T = exp((lam - mu^2/2) T + mu W_T) on the same tree; a step controller that
    # rejected on the dW-dependent estimate stalled at 0.13 here for every rtol
    lam, mu, T, P = -1.0, 1.0, 1.0, 128
    keys = path_keys(5, P)
    exact = np.exp((lam - mu ** 2 / 2) * T + mu * value_at(keys, 0, T))
    errs = []
    for rtol in (1e-2, 1e-3, 1e-4):
        m = linear_model([[lam]], B=[[[mu]]], rtol=rtol, atol=rtol)
        r = simulate_lanes(m, keys, np.ones(1), T, "trapezoidal", adaptive=True)
        assert np.all(r["status"] == 0)
        errs.append(np.mean(np.abs(r["x"][0] - exact)))
    # strictly decreasing by at least 1.5x per decade of rtol (measured ~2.2x, ~2.5x)
    assert errs[0] > 1.5 * errs[1] > 2.25 * errs[2]
    assert errs[2] < 0.03


@pytest.mark.parametrize("method", ["backward-euler", "trapezoidal"])
def test_adaptive_meets_the_tolerance_on_a_stiff_deterministic_problem(method):
    # x' = A x with eigenvalues -1 and -1e5: explicit steps would need h < 2e-5
    A = np.array([[-1.0, 1.0], [0.0, -1e5]])
    m = linear_model(A, rtol=1e-6, atol=1e-9, noise_scale=0.0)
    T = 2.0
    x0 = np.array([1.0, 1.0])
    r = simulate_lanes(m, path_keys(0, 1), x0, T, method, adaptive=True, h0=1e-7)
    w, V = np.linalg.eig(A)
    exact = (V @ np.diag(np.exp(w * T)) @ np.linalg.solve(V, x0)).real
    assert r["status"][0] == 0
    n = r["accepted"][0]
    # error-per-step control on a contractive problem: the global error is at most the
    # sum of the local errors, n steps x the local tolerance
    assert abs(r["x"][0, 0] - exact[0]) < n * (1e-9 + 1e-6 * abs(exact[0]))
    assert n < 20000                         # far fewer than the 1e5 explicit steps


def test_same_inputs_give_bit_identical_results():
    m = linear_model([[-2.0]], B=[[[0.7]]], rtol=1e-3, atol=1e-3)
    keys = path_keys(9, 20)
    a = simulate_lanes(m, keys, np.ones(1), 1.0, "backward-euler", adaptive=True, lanes=8)
    b = simulate_lanes(m, keys, np.ones(1), 1.0, "backward-euler", adaptive=True, lanes=4)
    assert np.array_equal(a["x"], b["x"])
    assert np.array_equal(a["accepted"], b["accepted"])


def test_bad_arguments_name_the_field():
    m = linear_model([[-1.0]])
    with pytest.raises(ValueError, match="method"):
        simulate_lanes(m, path_keys(0, 1), np.ones(1), 1.0, "rk4", adaptive=True)
    with pytest.raises(ValueError, match="dt"):
        simulate_lanes(m, path_keys(0, 1), np.ones(1), 1.0, "trapezoidal", adaptive=False)
    with pytest.raises(ValueError, match="horizon"):
        simulate_lanes(m, path_keys(0, 1), np.ones(1), 1e5, "trapezoidal", adaptive=True)
