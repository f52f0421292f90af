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
        # multiplicative noise: err never rejects a step (unsolved steps would, none here)
        assert r["rejected"].sum() == 0
        errs.append(np.mean(np.abs(r["x"][0] - exact)))
    # strictly decreasing by at least 1.5x per decade of rtol (measured ~2.2x, ~2.5x)
    assert errs[0] > 1.5 * errs[1] > 2.25 * errs[2]
    assert errs[2] < 0.03


def test_additive_noise_rejects_on_err_and_converges_on_ornstein_uhlenbeck():
    # dX = lam X dt + b dW: with additive noise err > 1 rejects the step (a partition that
    # looks at the path's own increments); the pathwise error against fine EM on the same
    # tree still falls with rtol, and E X_T^2 stays the reference's (no lost Ito term, as
    # on GBM above with rejection)
    lam, b, T, P = -4.0, 1.0, 1.0, 512
    keys = path_keys(7, P)
    ref = simulate_lanes(linear_model([[lam]], b=[[b]]), keys, np.ones(1), T, "euler-maruyama",
                         adaptive=False, dt=2.0 ** -16, lanes=64)["x"][0]
    exact2 = math.exp(2 * lam * T) + b * b * (math.exp(2 * lam * T) - 1) / (2 * lam)
    se = np.std(ref ** 2) / math.sqrt(P)
    assert abs(np.mean(ref ** 2) - exact2) < 3 * se      # the reference itself
    errs = []
    for rtol in (1e-2, 1e-3, 1e-4):
        m = linear_model([[lam]], b=[[b]], rtol=rtol, atol=rtol)
        r = simulate_lanes(m, keys, np.ones(1), T, "trapezoidal", adaptive=True, lanes=64)
        assert np.all(r["status"] == 0)
        assert r["rejected"].sum() > 0                     # err rejects
        x = r["x"][0]
        errs.append(np.mean(np.abs(x - ref)))
        assert abs(np.mean(x ** 2) - np.mean(ref ** 2)) < 0.25 * se + 0.02 * exact2 * (rtol / 1e-2)
    # measured 0.0135, 0.0029, 0.0006 (2048 paths): at least 3x per decade
    assert errs[0] > 3 * errs[1] > 9 * errs[2]
    # the same without rejection (the multiplicative-noise rule) is allowed too and
    # rejects nothing on err
    m = linear_model([[lam]], b=[[b]], rtol=1e-3, atol=1e-3)
    r = simulate_lanes(m, keys, np.ones(1), T, "trapezoidal", adaptive=True, lanes=64,
                       reject_on_err=False)
    assert r["rejected"].sum() == 0


def test_additive_noise_of_the_linear_test_sde():
    from fuzzybct._kernel.layout import pack
    from fuzzybct._kernel.loop_adaptive import additive_noise
    from fuzzybct.config import load_scenario

    assert additive_noise(linear_model([[-1.0]], b=[[1.0]]))
    assert not additive_noise(linear_model([[-1.0]], B=[[[0.5]]]))
    # a closed-loop model is decided from its scenario (tests/test_config.py), never here
    assert not additive_noise(pack(load_scenario("vehicles"), noise_scale=1.0, mu_clip=1.0))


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
