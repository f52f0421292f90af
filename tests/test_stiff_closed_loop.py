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


def _states_in_the_high_gain_zone(m, x0, paths=4, t0=1.0):
    """States of `vehicles` at the printed noise after t0 s of fine EM (zbar_2 in the
    high-gain zone of eq. (33) on most paths)."""
    keys = path_keys(0, paths)
    r = simulate_lanes(m, keys, x0, t0, "euler-maruyama", adaptive=False, dt=2.0 ** -17,
                       lanes=paths)
    assert np.all(r["status"] == 0)
    return np.ascontiguousarray(r["x"])


def _theta_step(m, s, t0, h, dW, ws=None):
    from fuzzybct._kernel.rhs import rhs_network
    from fuzzybct._kernel.schemes.theta import theta_core, theta_workspace_rows

    ns, L = s.shape
    lmax = int(np.max(np.diff(m.boff)))
    f = np.zeros((ns, L))
    g = np.zeros((ns, m.rmax, L))
    rhs_network(m, np.full(L, t0), s, f, g, np.zeros((m.n_out, L)), np.zeros(L, np.int64))
    if ws is None:
        ws = np.zeros((theta_workspace_rows(ns, m.rmax, lmax, m.N), L))
    s_new = np.zeros((ns, L))
    info = np.zeros(L, np.int64)
    count = np.zeros(4, np.int64)
    theta_core(0.5, 1.0, m, np.full(L, t0), np.full(L, h), s, f, g, dW, np.ones(L, np.uint8), ws,
               s_new, np.zeros(L), info, count)
    return s_new, info, count, f, g, ws


@pytest.mark.slow
def test_newton_converges_in_the_high_gain_zone_at_large_steps(vehicles):
    # With the noise on, the chord Newton of the first version (Jacobian at the predictor,
    # refreshed only when an iteration contracted by less than 2, 10 iterations) left 7 of
    # these 8 steps unsolved at h = 2^-13 (it contracted by 0.1-0.25 and ran out of
    # iterations).
    m, x0 = vehicles
    s = _states_in_the_high_gain_zone(m, x0, paths=8)
    L = s.shape[1]
    t0, h = 1.0, 2.0 ** -13
    dW = np.sqrt(h) * np.random.default_rng(1).standard_normal((m.R, L))
    x1, info, count, f, g, ws = _theta_step(m, s, t0, h, dW)
    assert np.all(info == 0)
    _assert_solved(m, s, x1, f, g, dW, t0, h, ws)


def _assert_solved(m, s, x1, f, g, dW, t0, h, ws):
    """X1 of one trapezoidal step from (t0, s) solves the coupled equation (*) of
    :mod:`fuzzybct._kernel.schemes.theta` to the Newton tolerance in every block."""
    from fuzzybct._kernel.rhs import rhs_network
    from fuzzybct._kernel.schemes.theta import newton_tolerances, theta_jacobians

    ns, L = s.shape
    # X1 solves the trapezoidal equation (*) of the scheme to the Newton tolerance
    t1 = np.full(L, t0 + h) * (1 - 2.0 ** -52)
    f1 = np.zeros((ns, L))
    rhs_network(m, t1, x1, f1, np.zeros((ns, m.rmax, L)), np.zeros((m.n_out, L)),
                np.zeros(L, np.int64))
    c = s + 0.5 * h * f
    for i in range(m.N):
        for j in range(int(m.order[i])):
            a = m.boff[i] + j
            c[a] += m.noise_scale * np.einsum("rl,rl->l", g[a, :m.noff[i + 1] - m.noff[i]],
                                              dW[m.noff[i]:m.noff[i + 1]])
    def resid_at(X):
        fx = np.zeros((ns, L))
        rhs_network(m, t1, np.ascontiguousarray(X), fx, np.zeros((ns, m.rmax, L)),
                    np.zeros((m.n_out, L)), np.zeros(L, np.int64))
        return X - c - 0.5 * h * fx

    resid = x1 - c - 0.5 * h * f1
    # rows eta_j (with -gamma sgn(eta_j), eqs. 17, 23) that the step pinned at exactly 0
    # (sliding) solve the set-valued inclusion 0 in R(0): R(-0) <= 0 <= R(+0)
    pinned = np.zeros((ns, L), bool)
    for i in range(m.N):
        n = int(m.order[i])
        for r in range(m.boff[i] + 2 * n - 1, m.boff[i] + 3 * n - 1):
            pinned[r] = x1[r] == 0.0
            if pinned[r].any():
                xp, xm = x1.copy(), x1.copy()
                xp[r, pinned[r]] = 1e-250
                xm[r, pinned[r]] = -1e-250
                rp, rm = resid_at(xp)[r], resid_at(xm)[r]
                assert np.all((rm <= 1e-250)[pinned[r]] & (rp >= -1e-250)[pinned[r]])
    # the Newton correction that this residual still asks for, per block (neighbours at
    # their final values, as where the Gauss-Seidel sweeps stop), with the block Jacobians
    # the kernel last used, must be within the tolerance: x10 as in
    # tests/test_implicit_schemes.py (the tolerance bounds the last correction, or the
    # remaining error estimated from the contraction)
    lmax = int(np.max(np.diff(m.boff)))
    J = theta_jacobians(ws, ns, m.rmax, lmax, m.N)
    ntr, nta = newton_tolerances(m)
    for i in range(m.N):
        o, o1 = m.boff[i], m.boff[i + 1]
        for l in range(L):
            M = np.eye(o1 - o) - 0.5 * h * J[i, :o1 - o, :o1 - o, l]
            rr = resid[o:o1, l].copy()
            pin = pinned[o:o1, l]
            M[pin] = np.eye(o1 - o)[pin]       # a pinned row's correction is 0
            rr[pin] = 0.0
            d = np.linalg.solve(M, rr)
            tol = nta + ntr * np.abs(x1[o:o1, l])
            assert np.all(np.abs(d) <= 10 * tol), (i, l, np.max(np.abs(d) / tol))


@pytest.mark.slow
def test_the_kernels_difference_jacobian_matches_a_second_order_reference(vehicles):
    # The Jacobian is by forward differences; it counts as exact for Newton only where it
    # is measured to be as good: here against one-sided second-order differences (never
    # across eta = 0) at random states around the high-gain zone.
    from fuzzybct._kernel.rhs import rhs_block
    from fuzzybct._kernel.schemes.theta import theta_jacobians

    m, x0 = vehicles
    s0 = _states_in_the_high_gain_zone(m, x0, paths=4)
    ns, L = s0.shape
    lmax = int(np.max(np.diff(m.boff)))
    rng = np.random.default_rng(11)
    s = np.ascontiguousarray(s0 * (1 + 1e-3 * rng.standard_normal(s0.shape)))
    t0, h = 1.0, 1e-9        # a tiny step: one Newton iteration, the Jacobian at (t0+h, s)
    _, info, count, _, _, ws = _theta_step(m, s, t0, h, np.zeros((m.R, L)))
    assert np.all(info == 0) and count[1] == m.N
    J = theta_jacobians(ws, ns, m.rmax, lmax, m.N)
    ts = np.full(L, t0 + h) * (1 - 2.0 ** -52)

    def fblk(i, X):
        fb = np.zeros((lmax, L))
        rhs_block(m, i, ts, np.ascontiguousarray(X), fb, np.zeros((lmax, m.rmax, L)),
                  np.zeros((m.n_out, L)), np.zeros(L, np.int64))
        return fb

    for i in range(m.N):
        o = m.boff[i]
        nb_ = m.boff[i + 1] - o
        f0 = fblk(i, s)
        ref = np.zeros((nb_, nb_, L))
        for q in range(nb_):
            x = s[o + q]
            d = 1e-6 * np.maximum(1, np.abs(x)) * np.where(x < 0, -1.0, 1.0)
            X1, X2 = s.copy(), s.copy()
            X1[o + q] += d
            X2[o + q] += 2 * d
            ref[:, q] = (-3 * f0 + 4 * fblk(i, X1) - fblk(i, X2)) / (2 * d)
        for l in range(L):
            rel = np.linalg.norm(J[i, :nb_, :nb_, l] - ref[:, :, l]) / np.linalg.norm(ref[:, :, l])
            # measured 4e-8 median, 6e-7 worst over 128 block states; the reference itself
            # is good to ~3e-8 (two steps agree); 1e-5 leaves a margin of 15 and would
            # still catch a wrong column (an error of order 1)
            assert rel < 1e-5, (i, l, rel)


def test_one_sweep_solves_an_acyclic_network_in_topological_order():
    """Where nobody reads a block after it (acyclic eq. (11) digraph), one Gauss-Seidel
    sweep in topological order solves the coupled step: agent 1 reads agent 3, agent 3
    reads agent 4, so the order is 2, 4, 3, 1 (0-based 1, 3, 2, 0), and the step solves
    (*) in every block with the neighbours at their final values."""
    import tomllib

    import numba

    from fuzzybct._kernel.schemes.problems import sweep_order
    from fuzzybct.config import parse_scenario

    @numba.njit
    def order(m):
        perm = np.zeros(m.N, np.int64)
        one = sweep_order(m, perm)
        return perm, one

    d = tomllib.loads(load_scenario("vehicles").to_toml())
    d["graph"]["adjacency"] = [[0, 0, 1, 0], [0, 0, 0, 0], [0, 0, 0, 1], [0, 0, 0, 0]]
    d["graph"].pop("edges", None)
    sc = parse_scenario(d)
    m = pack(sc, noise_scale=1.0, mu_clip=1.0)
    perm, one = order(m)
    assert perm.tolist() == [1, 3, 2, 0] and one
    # a cycle (numerical: agents 3 and 4 read each other) keeps the index order and sweeps
    cyc = pack(load_scenario("numerical"), noise_scale=1.0, mu_clip=1.0)
    perm, one = order(cyc)
    assert perm.tolist() == [0, 1, 2, 3] and not one
    # states after 0.02 s of the adaptive trapezoidal rule (with the neighbours' outputs
    # in eq. (11) this loop is as stiff at t = 0 as vehicles-cooperative: EM diverges)
    r = simulate_lanes(m._replace(rtol=1e-3), path_keys(0, 4), initial_state(sc), 0.02,
                       "trapezoidal", adaptive=True, lanes=4)
    assert np.all(r["status"] == 0)
    s = np.ascontiguousarray(r["x"])
    # a step that Newton solves from all four states: from the states of the present step
    # controller, lane 1's Newton does not converge at 2^-13 s (the loop would reject
    # that step and retry at a quarter; the states of the controller before it solved
    # there), and the claim here is the sweep's, not Newton's reach.  At 2^-14 s this
    # network is also where Newton's stopping test was found to take unconverged
    # iterates (28x and 46x the Newton tolerance off the root, block 3, the x_2 row):
    # the check below failed before the test required the estimate of the error left
    t0, h = 0.02, 2.0 ** -14
    dW = np.sqrt(h) * np.random.default_rng(2).standard_normal((m.R, 4))
    x1, info, count, f, g, ws = _theta_step(m, s, t0, h, dW)
    assert np.all(info == 0)
    assert np.any(x1 != s)
    _assert_solved(m, s, x1, f, g, dW, t0, h, ws)
