"""Every registered scheme through the same order tests (like diffrax's test_sde1 table),
run by the kernel's own time loop on the linear test SDE of the contract (problem 1), so
that the step code that runs the closed loop is the code under test:

- strong order on geometric Brownian motion (exact solution from W_T);
- strong and weak order on Ornstein-Uhlenbeck against a fine explicit reference on the
  same Brownian paths (weak: E[X_T] and E[X_T^2], common random numbers);
- stability on a stiff linear SDE (explicit: bounded inside the stability interval,
  diverged outside it; implicit: bounded far outside it).

Measured orders must lie in a band around the scheme's stated order.  The default suite
runs a short version; ``-m slow`` runs more paths and step sizes.
"""

from __future__ import annotations

import numpy as np
import pytest

from fuzzybct._kernel import loop, registry, schemes  # noqa: F401 - registers the schemes
from fuzzybct._kernel.layout import linear_problem
from fuzzybct.integrators import brownian_increments

# the schemes the fixed-step lane loop runs (loop.scheme_step); the implicit ones
# (backward-euler, trapezoidal) allocate their Newton workspace, so they run in the loop of
# fuzzybct._kernel.loop_adaptive and their orders are tested in test_implicit_schemes.py
# (strong 0.5 multiplicative, strong 1 additive, deterministic 1 and 2) and
# test_adaptive.py (stiff problems)
SCHEME_NAMES = sorted(n for n, s in registry.SCHEMES.items() if not s.implicit)


def _increments(paths, n, dt, substeps, seed, R=1):
    gens = [np.random.Generator(np.random.PCG64(s))
            for s in np.random.SeedSequence(seed).spawn(paths)]
    return brownian_increments(gens, n, R, dt, substeps)


def _run(scheme, m, x0, dt, n, dW, L=16):
    """Final states ``(paths, d)`` and statuses after `n` steps through ``loop.run_chunk``."""
    P = dW.shape[0]
    d = m.ns
    nb = -(-P // L)
    Pp = nb * L
    S = np.zeros((nb, d, L))
    S[:] = np.asarray(x0, float)[None, :, None]
    active = np.zeros((nb, L), np.int64)
    active.reshape(-1)[:P] = 1
    status = np.zeros((nb, L), np.int64)
    stop_time = np.full((nb, L), np.nan)
    stop_agent = np.full((nb, L), -1, np.int64)
    sat = np.zeros((nb, L), np.int64)
    stats = np.zeros((nb, 4, 1, L))
    count = np.zeros((nb, 4), np.int64)
    dWp = np.zeros((Pp, n + 1, m.R))
    dWp[:P, :n] = dW
    rec_s = np.full((Pp, 2, d), np.nan)
    rec_o = np.full((Pp, 2, 2), np.nan)
    shape = scheme.workspace(d, m.rmax, m.R, L, d)
    loop.run_chunk(m, loop.scheme_token(scheme.id), S, active, status, stop_time, stop_agent, sat, stats, count, 0,
                   n + 1, n, dt, dWp, n, rec_s, rec_o, int(np.prod(shape)) // L, 0,
                   np.zeros((Pp, 2), np.uint64), 1)
    return S.transpose(0, 2, 1).reshape(Pp, d)[:P], status.reshape(-1)[:P]


def _slope(dts, errs):
    return float(np.polyfit(np.log(dts), np.log(errs), 1)[0])


def _sizes(slow):
    # (paths, step sizes 2^-k): the band below is set for the short version
    return (2000, [2.0 ** -k for k in range(3, 9)]) if slow else (400, [2.0 ** -k for k in (3, 4, 5, 6, 7)])


@pytest.fixture(params=[False, pytest.param(True, marks=pytest.mark.slow)], ids=["short", "full"])
def slow(request):
    return request.param


@pytest.mark.parametrize("name", SCHEME_NAMES)
def test_strong_order_on_gbm(name, slow):
    sc = registry.get_scheme(name)
    a, b, T = 1.0, 0.8, 1.0
    m = linear_problem([[a]], B=[[[b]]])
    paths, dts = _sizes(slow)
    finest = min(dts)
    errs = []
    for dt in dts:
        n = int(round(T / dt))
        dW = _increments(paths, n, dt, int(round(dt / finest)), seed=1)
        x, st = _run(sc, m, [1.0], dt, n, dW)
        assert np.all(st == 0)
        exact = np.exp((a - 0.5 * b * b) * T + b * dW[:, :, 0].sum(axis=1))
        errs.append(np.mean(np.abs(x[:, 0] - exact)))
    order = _slope(dts, errs)
    # band +-0.15 around the stated order, as diffrax's test_sde for a few hundred paths
    assert abs(order - sc.strong_order) < 0.15, (name, order, errs)


def _ou_reference(m, dts, paths, seed, ref_factor=16):
    """Finest-level increments and the EM reference on them (dt_min / ref_factor)."""
    T = 1.0
    fine = min(dts) / ref_factor
    n_f = int(round(T / fine))
    dW_f = _increments(paths, n_f, fine, 1, seed)
    em = registry.get_scheme("euler-maruyama")
    x_ref, st = _run(em, m, [1.0], fine, n_f, dW_f)
    assert np.all(st == 0)
    return dW_f, x_ref[:, 0], fine


@pytest.mark.parametrize("name", SCHEME_NAMES)
def test_strong_and_weak_order_on_ou(name, slow):
    sc = registry.get_scheme(name)
    lam, b = -2.0, 0.5
    m = linear_problem([[lam]], b=[[b]])
    paths, dts = _sizes(slow)
    dW_f, x_ref, fine = _ou_reference(m, dts, paths, seed=2)
    strong, weak = [], []
    for dt in dts:
        k = int(round(dt / fine))
        n = dW_f.shape[1] // k
        dW = dW_f.reshape(paths, n, k, 1).sum(axis=2)  # the same Brownian paths
        x, st = _run(sc, m, [1.0], dt, n, dW)
        assert np.all(st == 0)
        strong.append(np.mean(np.abs(x[:, 0] - x_ref)))
        weak.append(abs(np.mean(x[:, 0]) - np.mean(x_ref))
                    + abs(np.mean(x[:, 0] ** 2) - np.mean(x_ref ** 2)))
    s_order, w_order = _slope(dts, strong), _slope(dts, weak)
    # additive noise: the strong order is at least the general one (EM: 1 instead of 0.5)
    assert s_order > sc.strong_order - 0.15, (name, s_order, strong)
    # weak order: band +-0.25 (the weak error is a difference of sample means)
    assert abs(w_order - sc.weak_order) < 0.25, (name, w_order, weak)


def _stability_interval(name, m):
    """``L``: the explicit scheme `name` is stable for real ``lam h`` in ``[-L, 0]``."""
    if name == "sk-rock":
        from fuzzybct._kernel.schemes.sk_rock import stability_interval
        return stability_interval(int(m.stages))
    return 2.0  # Euler-Maruyama


@pytest.mark.parametrize("name", SCHEME_NAMES)
def test_stability_on_a_stiff_linear_sde(name):
    """dX = lam X dt + 0.1 X dW with lam = -1e4: EM is stable for lam h in (-2, 0),
    SK-ROCK with s stages for lam h in (-L_s, 0), L_s about 1.93 s^2."""
    sc = registry.get_scheme(name)
    lam = -1.0e4
    m = linear_problem([[lam]], B=[[[0.1]]])
    paths = 32
    Ls = _stability_interval(name, m)
    for lh, expect_bounded in ((-0.75 * Ls, True), (-1.5 * Ls, sc.implicit),
                               (-100.0, sc.implicit or Ls > 100.0)):
        dt = lh / lam
        n = 2000
        dW = _increments(paths, n, dt, 1, seed=3)
        x, st = _run(sc, m, [1.0], dt, n, dW)
        if expect_bounded:
            assert np.all(st == 0) and np.all(np.abs(x) < 1.0), (name, lh)
        else:
            assert np.all(st == 2), (name, lh)  # status DIVERGED: |x| > 1e12

