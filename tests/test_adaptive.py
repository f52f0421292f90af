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
    # 1024 paths: with 128 the ratios moved between 1.4 and 1.8 for the first decade when
    # only the partition changed (a step controller rule that keeps the same step counts);
    # at 1024 they are 1.90-1.93 and 2.7-2.9 under either rule
    lam, mu, T, P = -1.0, 1.0, 1.0, 1024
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
    # strictly decreasing by at least 1.5x per decade of rtol (measured 1.9x, 2.7x)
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


def test_a_step_cut_short_keeps_its_proposal_and_an_untested_one_is_not_grown():
    from fuzzybct._kernel.stepsize import accepted_step

    # a record cut a 1e-2 proposal to 1e-4, with a tiny error (fac = 5): the proposal
    # stays 1e-2 (it was multiplied by 5 at every such cut before, up to dt_max)
    assert accepted_step(1e-4, 1e-2, 5.0, 1, 1e-10, 20.0) == 1e-2
    # an uncut step grows by its factor
    assert accepted_step(1e-2, 1e-2, 5.0, 1, 1e-10, 20.0) == 5e-2
    # an error asking for less shrinks from the step that was tested, not the proposal
    assert accepted_step(1e-4, 1e-2, 0.5, 1, 1e-10, 20.0) == 5e-5
    # right after a rejection nothing is kept; dt_min and dt_max bound the result
    assert accepted_step(1e-4, 1e-2, 1.0, 0, 1e-10, 20.0) == 1e-4
    assert accepted_step(1e-9, 1e-9, 0.2, 1, 1e-9, 20.0) == 1e-9
    assert accepted_step(10.0, 10.0, 5.0, 1, 1e-10, 20.0) == 20.0


def test_a_shorter_horizon_takes_the_same_steps():
    """A run over [0, T_1] is the first part of a run over [0, T_2] bit for bit, though
    the default dt_max is the horizon.  Before the controller kept cut proposals as they
    were, records every 2^-12 s grew the proposal to dt_max, and this path of
    `numerical` at the printed noise parted at t = 0.093 s."""
    from fuzzybct.simulation import simulate

    kw = dict(paths=1, first_path=2, seed=0, dt=2 ** -17, noise_scale=1.0, rtol=1e-3,
              method="trapezoidal", record_every=2 ** -12, progress=False)
    a = simulate("numerical", horizon=0.125, **kw)
    b = simulate("numerical", horizon=0.1875, **kw)
    n = a.sizes["time"]
    assert b.sizes["time"] > n and b.accepted_steps.values[0] > a.accepted_steps.values[0]
    for v in ("x", "eta", "alpha_star", "theta_hat", "phi_hat", "u"):
        np.testing.assert_array_equal(a[v].values, b[v].values[:, :n])
