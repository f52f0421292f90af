"""An independent oracle for the control law (eqs. (11)-(34), DESIGN.md R3-R10).

The oracle below is written once more, in plain numpy, straight from the paper:
brute-force fuzzy bases (the product of eq. (8), no log-sum-exp, no factorised
sums), no shared helpers with the kernel.  The kernel's control inputs and
state derivatives must agree with it at a few hundred random states.
"""

from __future__ import annotations

import copy
import math
import tomllib

import numpy as np
import pytest

from fuzzybct.config import load_scenario, parse_scenario
from fuzzybct.controller import block_layout
from fuzzybct._kernel.layout import pack_arrays as _pack
from fuzzybct.simulation import closed_loop_rhs

# Relative agreement required.  Both sides evaluate the same formulas in a
# different order (the kernel factorises the Gaussian products, takes cbrt
# instead of **(1/3), ...); values reach 1e6 and terms cancel, so the absolute
# floor is relative to the largest entry of the compared vector.
RTOL = 1e-10


def phi(X, centers):
    """Eq. (8) with membership exp(-(x - c)^2 / 2) and rule r using c_r in every dimension."""
    X = np.asarray(X, float)
    w = np.array([np.prod(np.exp(-0.5 * (X - c) ** 2)) for c in centers])
    return w / w.sum()


def oracle_network(sc, s, t):
    """Drift of every block, u and omega, written from the paper (not from the kernel)."""
    pk = _pack(sc)
    A = sc.graph.adjacency
    bvec = sc.graph.leader
    N = sc.n_agents
    c1 = sc.drift_basis.centers
    c2 = sc.diffusion_basis.centers
    perf = sc.performance
    sigma = float(perf(t))
    dsigma = float(perf.derivative(t, 1))
    amp, freq = sc.leader.amplitude, sc.leader.frequency
    y_r = amp * math.sin(freq * t)
    ydot_r = amp * freq * math.cos(freq * t)
    rho, nu = sc.faults.rho_nu(t)
    blocks = []
    for i in range(N):
        lay = block_layout(sc.agents[i].order)
        blocks.append({k: s[pk.block_off[i]:pk.block_off[i + 1]][v] for k, v in lay.items()})
    drift = np.zeros_like(s)
    u_all, om_all = [], []
    for i in range(N):
        ag, cp, B = sc.agents[i], sc.controller[i], blocks[i]
        n = ag.order
        x, astar, eta = B["x"], B["alpha_star"], B["eta"]
        Th, vth, ph = B["theta_hat"][0], B["vartheta_hat"][0], B["phi_hat"][0]
        nbrs = [m for m in range(N) if A[i, m] != 0]
        q = sum(abs(A[i, m]) for m in range(N)) + abs(bvec[i])
        # eq. (11)
        z = sum(abs(A[i, m]) * (x[0] - np.sign(A[i, m]) * blocks[m]["x"][0]) for m in nbrs) \
            + abs(bvec[i]) * (x[0] - np.sign(bvec[i]) * y_r)
        # eq. (12), (15)
        es = math.tan(math.pi * z / (2 * sigma))
        xi = math.pi * (1 + es ** 2) / (2 * sigma)
        mu = 2 / math.pi * math.atan(es)
        zeta = np.empty(n)
        zbar = np.empty(n)
        alpha = np.empty(n)
        astar_dot = np.empty(max(n - 1, 1))
        zeta[0] = es
        zbar[0] = zeta[0] - eta[0]
        X11 = [x[0]] + [blocks[m]["x"][0] for m in nbrs] + [blocks[m]["x"][1] for m in nbrs]
        X12 = [x[0]] + [blocks[m]["x"][0] for m in nbrs]
        N11 = np.linalg.norm(phi(X11, c1)) ** (4 / 3)
        N12 = np.linalg.norm(phi(X12, c2)) ** 2
        e = cp.eps[0]
        k = cp.k
        # eq. (22)
        alpha[0] = (-(k[0] + 1) / (xi * q) * zeta[0] + (1 / q) * (
            bvec[i] * ydot_r + mu * dsigma
            - 3 * e[0] ** (4 / 3) / 4 * zbar[0] * xi ** (1 / 3) * Th * N11
            - 3 * e[2] ** 2 / 4 * zbar[0] * xi ** 3 * Th * N12
            - 3 / 4 * zbar[0] * xi ** (1 / 3)
            - 3 * e[1] ** (4 / 3) / 4 * zbar[0] * xi ** (1 / 3)
            - 3 * e[3] ** 2 / 4 * zbar[0] * xi ** 3))
        Delta = (3 * cp.delta * e[0] ** (4 / 3) / 4 * zbar[0] ** 4 * xi ** (4 / 3) * N11
                 + 3 * cp.delta * e[2] ** 2 / 4 * zbar[0] ** 4 * xi ** 4 * N12)
        astar_dot[0] = (alpha[0] - astar[0]) / cp.tau[0]   # R10
        eta_dot = np.empty(n)
        # eq. (17)
        eta_dot[0] = (-(k[0] + 1) * eta[0] + xi * q * (astar[0] - alpha[0]) + xi * q * eta[1]
                      - cp.lam[0] * xi * q * np.sign(eta[0]))
        for j in range(1, n):           # paper's step j + 1
            cj = xi * q if j == 1 else 1.0                 # R6
            kap = 27 / 256 * cj ** 4
            c_eta = cj
            if j == n - 1 == 1:
                # n = 2, the last step is step 2 (R6 revised): the printed compensator and
                # eq. (31) couple eta_1 with 1 (the r6 reading: xi q); kappa_2 of eq. (26)
                # is (27/256)(xi q)^4 (the printed reading: 27/256)
                c_eta = xi * q if cp.last_step == "r6" else 1.0
                kap = 27 / 256 * (xi * q) ** 4 if cp.last_step_kappa == "xi-q" else 27 / 256
            zeta[j] = x[j] - astar[j - 1]                  # eq. (16)
            zbar[j] = zeta[j] - eta[j]
            Nj1 = np.linalg.norm(phi(x[:j + 1], c1)) ** (4 / 3)
            Nj2 = np.linalg.norm(phi(x[:j + 1], c2)) ** 2
            e = cp.eps[j]
            Delta += (3 * cp.delta * e[0] ** (4 / 3) / 4 * zbar[j] ** 4 * Nj1
                      + 3 * cp.delta * e[2] ** 2 / 4 * zbar[j] ** 4 * Nj2)
            if j < n - 1:
                # eqs. (26), (28) as R7
                alpha[j] = (-(k[j] + 1) * zeta[j] + astar_dot[j - 1]
                            - 3 * e[0] ** (4 / 3) / 4 * zbar[j] * Th * Nj1
                            - 3 * e[2] ** 2 / 4 * zbar[j] * Th * Nj2
                            - 3 * e[1] ** (4 / 3) / 4 * zbar[j] - 3 * e[3] ** 2 / 4 * zbar[j]
                            - 3 / 4 * zbar[j] - kap * zbar[j] - cj * eta[j - 1])
                astar_dot[j] = (alpha[j] - astar[j]) / cp.tau[j]
                # eq. (23) / R9
                eta_dot[j] = (-(k[j] + 1) * eta[j] + (astar[j] - alpha[j]) - cj * eta[j - 1]
                              + eta[j + 1] - cp.lam[j] * np.sign(eta[j]))
            else:
                # eq. (31) with kappa_n, c_n (R8)
                ubar = ((k[j] + 1) * zeta[j] + 3 * e[0] ** (4 / 3) / 4 * zbar[j] * Th * Nj1
                        + 3 * e[1] ** (4 / 3) / 4 * zbar[j] + 3 * e[2] ** 2 / 4 * zbar[j] * Th * Nj2
                        + 3 * e[3] ** 2 / 4 * zbar[j] + kap * zbar[j] - astar_dot[j - 1]
                        + c_eta * eta[j - 1] + vth * math.tanh(zbar[j] ** 3 / cp.eps_tanh))
                eta_dot[j] = (-(k[j] + 1) * eta[j] - c_eta * eta[j - 1]
                              - cp.lam[j] * np.sign(eta[j]))
        zn = zbar[n - 1]
        # eq. (33)
        abar = -zn ** 3 * ph ** 2 * ubar ** 2 / math.sqrt(zn ** 6 * ph ** 2 * ubar ** 2
                                                          + cp.eps_u ** 2)
        l = np.asarray(ag.input_gains)
        u = np.sign(l) * abar
        M = len(l)
        omega = rho[i, :M] * u + nu[i, :M]                 # eq. (10)
        # eq. (34)
        dTh = Delta - cp.delta_bar * Th
        dvth = cp.Gamma * zn ** 3 * math.tanh(zn ** 3 / cp.eps_tanh) - cp.Gamma_bar * vth
        dph = cp.Psi * zn ** 3 * ubar - cp.Psi_bar * ph
        # eq. (9)
        f, _ = ag.drift_diffusion(x)
        dx = np.empty(n)
        dx[:-1] = x[1:] + f[:-1]
        dx[-1] = np.dot(l, omega) + f[-1]
        blk = np.concatenate([dx, astar_dot[:n - 1], eta_dot, [dTh, dvth, dph]])
        drift[pk.block_off[i]:pk.block_off[i + 1]] = blk
        u_all.append(u)
        om_all.append(omega)
    return drift, np.concatenate(u_all), np.concatenate(om_all)


def _chain3_scenario():
    base = tomllib.loads(load_scenario("numerical").to_toml())
    d = copy.deepcopy(base)
    d["name"] = "chain3"
    d["agents"] = {"model": "chain", "order": 3, "input_gains": [1.0, 2.0],
                   "x0": [[0.1, 0.0, 0.0], [-0.1, 0.0, 0.0], [0.2, 0.0, 0.0], [0.3, 0.0, 0.0]]}
    d["controller"]["k"] = [[4, 4, 4], [4, 4, 4], [12, 12, 12], [12, 12, 12]]
    # the filter behind step 2 must be fast: alpha_2 carries kappa_2 = (27/256) (xi q)^4
    d["controller"]["tau"] = [[0.0125, 1e-4]] * 4
    d["controller"]["lambda"] = [[0.01, 0.02, 0.03]] * 4
    return parse_scenario(d)


def _mixed_scenario():
    base = tomllib.loads(load_scenario("numerical").to_toml())
    d = copy.deepcopy(base)
    d["name"] = "mixed"
    d["agents"] = {"model": ["numerical", "chain", "vehicle", "chain"],
                   "order": [2, 3, 2, 3],
                   "params": [[0.2, 0.2, 0.2, 0.2, 6.0], [0.1, 0.05, 0.05],
                              [0.5, 0.5, 0.02, 10.0, 0.1], [0.1, 0.05, 0.05]],
                   "input_gains": [[1.0, 2.0], [1.0, -2.0], [2.0, 2.0], [-1.0, 3.0]],
                   "x0": [[0.1, 0.0], [-0.1, 0.0, 0.0], [0.2, 0.0], [0.3, 0.0, 0.0]]}
    d["controller"]["k"] = [[4, 4], [4, 5, 6], [12, 12], [12, 12, 12]]
    d["controller"]["tau"] = [[0.0125], [0.0125, 1e-4], [0.014], [0.0125, 1e-4]]
    return parse_scenario(d)


SCENARIOS = {
    "numerical": lambda: load_scenario("numerical"),
    "numerical-antagonistic": lambda: load_scenario("numerical-antagonistic"),
    "vehicles-antagonistic": lambda: load_scenario("vehicles-antagonistic"),
    "chain3": _chain3_scenario,
    "mixed": _mixed_scenario,
}


def _random_state(sc, rng):
    """A random network state that lies inside the funnel at a random time."""
    pk = _pack(sc)
    for _ in range(1000):
        t = float(rng.uniform(0.0, 12.0))
        s = np.empty(pk.n_state)
        for i, a in enumerate(sc.agents):
            lay = block_layout(a.order)
            blk = np.empty(3 * a.order + 2)
            blk[lay["x"]] = rng.normal(0, 0.4, a.order)
            blk[lay["alpha_star"]] = rng.normal(0, 2.0, a.order - 1)
            blk[lay["eta"]] = rng.normal(0, 0.05, a.order)
            blk[3 * a.order - 1:] = rng.uniform(0.2, 3.0, 3)
            s[pk.block_off[i]:pk.block_off[i + 1]] = blk
        # put every y_i near S_i y_r so that z lies inside the funnel
        yr = sc.leader.amplitude * math.sin(sc.leader.frequency * t)
        sig = float(sc.performance(t))
        for i in range(sc.n_agents):
            s[pk.block_off[i]] = sc.graph.gauge[i] * yr + rng.normal(0, 0.1 * sig)
        out = closed_loop_rhs(sc, s, t)
        if out["status"] == 0:
            return s, t, out
    raise AssertionError("no state inside the funnel found")


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_kernel_matches_oracle(name):
    sc = SCENARIOS[name]()
    rng = np.random.default_rng(12345)
    n_checked = 0
    for _ in range(60):
        s, t, out = _random_state(sc, rng)
        drift, u, om = oracle_network(sc, s, t)
        scale = max(1.0, np.abs(drift).max())
        np.testing.assert_allclose(out["drift"], drift, rtol=RTOL, atol=RTOL * scale)
        np.testing.assert_allclose(out["u"], u, rtol=RTOL, atol=RTOL * max(1.0, np.abs(u).max()))
        np.testing.assert_allclose(out["omega"], om, rtol=RTOL,
                                   atol=RTOL * max(1.0, np.abs(om).max()))
        n_checked += 1
    assert n_checked == 60


def _reading(sc, last_step, kappa):
    d = tomllib.loads(sc.to_toml())
    d["controller"]["last_step"] = last_step
    d["controller"]["last_step_kappa"] = kappa
    return parse_scenario(d)


@pytest.mark.parametrize("last_step, kappa", [("printed", "xi-q"), ("r6", "xi-q"),
                                              ("printed", "printed"), ("r6", "printed")])
@pytest.mark.parametrize("name", ["numerical-antagonistic", "mixed"])
def test_kernel_matches_oracle_under_every_reading_of_the_last_step(name, last_step, kappa):
    """Each reading of the n = 2 last step (R6 revised) is the same in kernel and oracle.

    ``mixed`` has agents of order 2 and 3, so the order-3 agents check that the options
    leave ``n >= 3`` alone."""
    sc = _reading(SCENARIOS[name](), last_step, kappa)
    assert all(c.last_step == last_step and c.last_step_kappa == kappa
               for c in sc.controller)
    rng = np.random.default_rng(2024)
    for _ in range(15):
        s, t, out = _random_state(sc, rng)
        drift, u, _ = oracle_network(sc, s, t)
        scale = max(1.0, np.abs(drift).max())
        np.testing.assert_allclose(out["drift"], drift, rtol=RTOL, atol=RTOL * scale)
        np.testing.assert_allclose(out["u"], u, rtol=RTOL, atol=RTOL * max(1.0, np.abs(u).max()))


def test_the_readings_of_the_last_step_differ():
    """The options act: the four readings give four different drifts at one state, and
    only in the order-2 agents' eta_2 (eta coupling) or in every input (kappa, ubar)."""
    sc = load_scenario("numerical-antagonistic")
    s, t, _ = _random_state(sc, np.random.default_rng(7))
    out = {(a, b): closed_loop_rhs(_reading(sc, a, b), s, t)["drift"]
           for a in ("printed", "r6") for b in ("xi-q", "printed")}
    keys = list(out)
    for i in range(len(keys)):
        for j in range(i + 1, len(keys)):
            assert not np.allclose(out[keys[i]], out[keys[j]], rtol=1e-9, atol=0), (keys[i],
                                                                                     keys[j])
    # the eta coupling alone: same kappa, r6 against printed, differ in eta_2' of every agent
    pk = _pack(sc)
    lay = block_layout(2)
    d = out[("r6", "xi-q")] - out[("printed", "xi-q")]
    for i in range(sc.n_agents):
        blk = d[pk.block_off[i]:pk.block_off[i + 1]]
        assert blk[lay["eta"]][1] != 0.0
        assert np.all(blk[lay["x"]][:1] == 0.0)  # x_1' = x_2 + f_1 does not see it


def test_the_reading_of_the_last_step_round_trips_through_files_and_results(tmp_path):
    """``controller.last_step`` is read from a scenario file, written back by ``to_toml``,
    and named in a result (its attributes and its stored scenario), also after netCDF."""
    import xarray as xr

    from fuzzybct.config import load_scenario as load
    from fuzzybct.simulation import simulate

    sc = load("vehicles")
    assert sc.controller[0].last_step == "printed"           # the default (R6 revised)
    assert sc.controller[0].last_step_kappa == "xi-q"
    text = sc.to_toml().replace("[controller]", '[controller]\nlast_step = "r6"', 1)
    f = tmp_path / "r6.toml"
    f.write_text(text)
    sc6 = load(f)
    assert {c.last_step for c in sc6.controller} == {"r6"}
    assert load_scenario_text(sc6.to_toml()).controller[0].last_step == "r6"
    ds = simulate(sc6, paths=1, horizon=2e-4, dt=1e-5, record_every=1e-4, progress=False)
    ds.to_netcdf(tmp_path / "r6.nc")
    back = xr.open_dataset(tmp_path / "r6.nc")
    assert back.attrs["last_step"] == "r6" and back.attrs["last_step_kappa"] == "xi-q"
    assert load_scenario_text(back.attrs["scenario_toml"]).controller[0].last_step == "r6"
    back.close()
    bad = text.replace('last_step = "r6"', 'last_step = "r7"')
    f.write_text(bad)
    from fuzzybct.errors import ScenarioError

    with pytest.raises(ScenarioError, match="last_step"):
        load(f)


def load_scenario_text(text):
    return parse_scenario(tomllib.loads(text))


def test_oracle_detects_a_wrong_gain():
    """The comparison is sharp: one changed design parameter is detected."""
    sc = load_scenario("numerical")
    d = tomllib.loads(sc.to_toml())
    d["controller"]["Psi"] = 5.000001
    sc2 = parse_scenario(d)
    rng = np.random.default_rng(1)
    s, t, _ = _random_state(sc, rng)
    drift_k = closed_loop_rhs(sc2, s, t)["drift"]
    drift_o, _, _ = oracle_network(sc, s, t)
    assert not np.allclose(drift_k, drift_o, rtol=RTOL, atol=RTOL * np.abs(drift_o).max())


def test_diffusion_rows_are_the_plant_g_only():
    sc = load_scenario("numerical")
    rng = np.random.default_rng(3)
    s, t, out = _random_state(sc, rng)
    pk = _pack(sc)
    D = out["diffusion"]
    for i, a in enumerate(sc.agents):
        o = pk.block_off[i]
        _, g = a.drift_diffusion(s[o:o + a.order])
        np.testing.assert_allclose(D[o:o + a.order, pk.noise_off[i]:pk.noise_off[i + 1]], g,
                                   rtol=1e-14)
        # controller states carry no noise; other agents' Brownian motions do not enter
        assert np.all(D[o + a.order:pk.block_off[i + 1]] == 0)
        mask = np.ones(D.shape[1], bool)
        mask[pk.noise_off[i]:pk.noise_off[i + 1]] = False
        assert np.all(D[o:o + a.order][:, mask] == 0)


def test_controller_uses_only_signs_of_input_gains():
    """Assumption 3: scaling |l_ih| changes the plant, never the command u."""
    sc = load_scenario("numerical")
    d = tomllib.loads(sc.to_toml())
    d["agents"]["input_gains"] = [3.0, 0.5]
    sc2 = parse_scenario(d)
    rng = np.random.default_rng(7)
    s, t, out = _random_state(sc, rng)
    out2 = closed_loop_rhs(sc2, s, t)
    np.testing.assert_array_equal(out["u"], out2["u"])
    assert not np.array_equal(out["drift"], out2["drift"])
