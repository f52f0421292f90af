"""A vectorised NumPy implementation of the closed loop: the peer of the benchmark.

This is the closed loop of eqs. (8)-(34) (DESIGN.md R3-R10) written the way a
competent NumPy user would write it, without numba: every quantity is an array
of shape ``(paths, N)`` (``(P, paths, N)`` for the P fuzzy rules, rules first so
that sums over the rules add contiguous arrays; ``(paths, N, M)`` for the
actuators) and one time step is about a hundred whole-array operations.
Time-dependent signals that are the same for every path (the funnel
``sigma(t)``, the leader ``y_r(t)``, the fault segment) are tabulated once per
chunk of steps.

Scope: followers of order 2 (the paper's two examples), one scalar Brownian
motion per follower (R12), built-in dynamics ``vehicle`` or ``numerical``
(one model for all agents, per-agent parameters allowed), explicit
Euler-Maruyama in the Ito sense, and the funnel-exit policy ``"stop"`` (a path
stops at its first step with ``|z_i1| >= sigma``, as in
:func:`fuzzybct.simulation.simulate`).

The fuzzy bases use the textbook form of eq. (8): the weight of rule ``r`` is
``exp(-sum_j (x_j - c_r)^2 / (2 w^2))`` and the basis is the weight divided by
the sum over the rules.  (The kernel evaluates the same function through the
input mean, see :mod:`fuzzybct.fuzzy`; the two agree to rounding while the
exponent stays above the underflow limit of about -700, that is for states of
modest size, which is what a stable closed loop has.)

The peer is driven by externally supplied Brownian increments; :func:`simulate_peer`
draws them exactly as the kernel's driver does (one ``PCG64`` generator per
path spawned from ``SeedSequence(seed)``, via
:func:`fuzzybct.integrators.brownian_increments`), so that both see the same
Brownian path for the same seed.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from fuzzybct.config import Scenario, load_scenario
from fuzzybct.integrators import brownian_increments

__all__ = ["NumpyPeer", "simulate_peer", "generators_for"]

KAPPA = 27.0 / 256.0  # (R6) kappa_j = (27/256) c_j^4


def generators_for(seed: int, paths: int) -> list:
    """One ``numpy.random.Generator`` per path, as :func:`fuzzybct.simulation.simulate` makes them.

    Parameters
    ----------
    seed : int
        Root of ``numpy.random.SeedSequence``.
    paths : int

    Returns
    -------
    list of numpy.random.Generator
    """
    return [np.random.Generator(np.random.PCG64(s))
            for s in np.random.SeedSequence(seed).spawn(paths)]


@dataclass
class PeerResult:
    """Output of :meth:`NumpyPeer.run`.

    Attributes
    ----------
    state : ndarray, shape (paths, n_rec, N, 8)
        Recorded per-agent states in the kernel's block order for ``n = 2``:
        ``[x_1, x_2, alphastar_1, eta_1, eta_2, Thetahat, varthetahat, phihat]``
        (NaN after a path stopped).
    u : ndarray, shape (paths, n_rec, N, M)
        Commanded inputs (eq. (33)) at the recorded steps.
    z : ndarray, shape (paths, n_rec, N)
        Consensus errors ``z_i1`` (eq. (11)) at the recorded steps.
    times : ndarray, shape (n_rec,)
    stop_time : ndarray, shape (paths,)
        Time of the step at which a path left the funnel (or became
        non-finite), NaN if never.
    final : ndarray, shape (paths, N, 8)
        State after the last step.
    wall_s : float
        Seconds spent in the stepping loop (drawing increments included).
    """

    state: np.ndarray
    u: np.ndarray
    z: np.ndarray
    times: np.ndarray
    stop_time: np.ndarray
    final: np.ndarray
    wall_s: float


class NumpyPeer:
    """The closed loop of one scenario, vectorised over paths with NumPy.

    Parameters
    ----------
    scenario : Scenario or str
        A loaded scenario or a built-in name.  Every follower must have order
        2 and noise dimension 1, and all followers must use the same built-in
        model (``vehicle`` or ``numerical``).

    Raises
    ------
    ValueError
        For a scenario outside that scope.
    """

    def __init__(self, scenario):
        sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
        self.sc = sc
        N = sc.n_agents
        if any(a.order != 2 for a in sc.agents):
            raise ValueError("the NumPy peer handles followers of order 2 only")
        if any(a.noise_dim != 1 for a in sc.agents):
            raise ValueError("the NumPy peer handles one Brownian motion per follower only")
        models = {a.name for a in sc.agents}
        if len(models) != 1 or not models <= {"vehicle", "numerical"}:
            raise ValueError(f"the NumPy peer handles one built-in model (vehicle or "
                             f"numerical) for all agents, got {sorted(models)}")
        self.model = models.pop()
        Ms = {a.n_actuators for a in sc.agents}
        if len(Ms) != 1:
            raise ValueError("the NumPy peer needs the same number of actuators on every agent")
        self.N = N
        self.M = Ms.pop()
        g = sc.graph
        A = np.asarray(g.adjacency, dtype=float)        # signed a_im
        self.A = A
        self.Abin = (A != 0).astype(float)              # neighbour indicator (fuzzy inputs)
        self.b = np.asarray(g.leader, dtype=float)      # signed b_i
        self.q = np.abs(A).sum(axis=1) + np.abs(self.b)  # q_i (R3)
        ctl = sc.controller
        k = np.array([c.k for c in ctl], dtype=float)    # (N, 2)
        eps = np.array([c.eps for c in ctl], dtype=float)  # (N, 2, 4)
        # Young's-inequality weights (3/4) eps^(4/3), (3/4) eps^(4/3), (3/4) eps^2, (3/4) eps^2
        w = np.empty_like(eps)
        w[..., 0] = 0.75 * eps[..., 0] ** (4.0 / 3.0)
        w[..., 1] = 0.75 * eps[..., 1] ** (4.0 / 3.0)
        w[..., 2] = 0.75 * eps[..., 2] ** 2
        w[..., 3] = 0.75 * eps[..., 3] ** 2
        self.k1, self.k2 = k[:, 0], k[:, 1]
        self.w1, self.w2 = w[:, 0], w[:, 1]              # (N, 4) per step
        self.lam1 = np.array([c.lam[0] for c in ctl], float)
        self.lam2 = np.array([c.lam[1] for c in ctl], float)
        self.tau1 = np.array([c.tau[0] for c in ctl], float)
        self.delta = np.array([c.delta for c in ctl], float)
        self.delta_bar = np.array([c.delta_bar for c in ctl], float)
        self.Gamma = np.array([c.Gamma for c in ctl], float)
        self.Gamma_bar = np.array([c.Gamma_bar for c in ctl], float)
        self.Psi = np.array([c.Psi for c in ctl], float)
        self.Psi_bar = np.array([c.Psi_bar for c in ctl], float)
        self.eps_tanh = np.array([c.eps_tanh for c in ctl], float)
        self.eps_u = np.array([c.eps_u for c in ctl], float)
        self.l = np.array([a.input_gains for a in sc.agents], float)     # (N, M), plant only
        self.sgn_l = np.sign(self.l)                                     # all the controller knows
        self.params = np.array([a.params for a in sc.agents], float)     # (N, 5)
        if sc.drift_basis.width != sc.diffusion_basis.width:
            raise ValueError("both fuzzy bases must share one width")
        self.inv2w2 = 1.0 / (2.0 * sc.drift_basis.width ** 2)
        self.c1 = np.asarray(sc.drift_basis.centers, float)
        self.c2 = np.asarray(sc.diffusion_basis.centers, float)
        self.x0 = np.array([a.x0 for a in sc.agents], float)             # (N, 2)
        self.th0 = np.array([[c.theta_hat0, c.vartheta_hat0, c.phi_hat0] for c in ctl], float)
        # the reading of the last step (n = 2, R6 revised): eta coupling 1 or xi q, kappa_2
        self.r6 = np.array([c.last_step == "r6" for c in ctl])
        self.kap_xq = np.array([c.last_step_kappa == "xi-q" for c in ctl])

    # -- pieces of one step ------------------------------------------------------

    def _norm_sq(self, sqdist):
        """``||Phi||^2`` of eq. (8) from the per-rule squared distances ``sum_j (x_j - c_r)^2``."""
        wts = np.exp(-self.inv2w2 * sqdist)           # (P_rules, paths, N)
        s = wts.sum(axis=0)
        return (wts * wts).sum(axis=0) / (s * s)

    def _plant(self, x1, x2):
        """``f_1, f_2, g_1, g_2`` of eq. (9) for the built-in models (arrays (paths, N))."""
        p = self.params
        if self.model == "vehicle":
            f1 = np.zeros_like(x1)
            f2 = -(p[:, 1] / p[:, 0]) * x2 - p[:, 2] * p[:, 3]
            g1 = np.zeros_like(x1)
            g2 = np.broadcast_to(p[:, 4] / p[:, 0], x1.shape)
        else:
            f1 = p[:, 0] * x1
            f2 = p[:, 1] * x1 * x2
            g1 = p[:, 2] * np.sin(p[:, 4] * x1)
            g2 = p[:, 3] * np.sin(p[:, 4] * x1 * x2)
        return f1, f2, g1, g2

    def drift(self, S, sigma, dsigma, y_r, ydot_r, rho, nu):
        """Drift of every state and the plant's diffusion, for all paths at once.

        Parameters
        ----------
        S : ndarray, shape (8, paths, N)
            ``[x_1, x_2, alphastar_1, eta_1, eta_2, Thetahat, varthetahat, phihat]``.
        sigma, dsigma, y_r, ydot_r : float
            Funnel, its derivative, leader output and derivative at this time.
        rho, nu : ndarray, shape (N, M)
            Actuator fault parameters of eq. (10) at this time.

        Returns
        -------
        dS : ndarray, shape (8, paths, N)
        g1, g2 : ndarray, shape (paths, N)
            Diffusion of ``x_1`` and ``x_2`` (before the noise scale).
        z : ndarray, shape (paths, N)
            ``z_i1`` (eq. (11)).
        mu : ndarray, shape (paths, N)
            ``z_i1 / sigma``; the step is valid where ``|mu| < 1``.
        u : ndarray, shape (paths, N, M)
        """
        x1, x2, a1, e1, e2, Th, vth, ph = S
        q, b = self.q, self.b
        c1, c2 = self.c1, self.c2
        # eq. (11)
        z = q * x1 - x1 @ self.A.T - b * y_r
        mu = z / sigma
        with np.errstate(all="ignore"):
            # eqs. (12), (15)
            es = np.tan(0.5 * math.pi * mu)
            xi = 0.5 * math.pi * (1.0 + es * es) / sigma
            xiq = xi * q
            # fuzzy inputs (R5): X_i11 = [x_i1, x_m1, x_m2], X_i12 = [x_i1, x_m1] (m the
            # neighbours of i), xbar_i2 = [x_i1, x_i2]; rules first, shape (P_rules, paths, N),
            # so that the sums over the rules add contiguous arrays and the sums over the
            # neighbours are one matrix product
            d11 = (x1 - c1[:, None, None]) ** 2
            d21 = (x2 - c1[:, None, None]) ** 2
            d12 = (x1 - c2[:, None, None]) ** 2
            d22 = (x2 - c2[:, None, None]) ** 2
            AbT = self.Abin.T
            N11 = np.cbrt(self._norm_sq(d11 + (d11 + d21) @ AbT) ** 2)   # ||Phi||^(4/3)
            N12 = self._norm_sq(d12 + d12 @ AbT)                        # ||Phi||^2
            N21 = np.cbrt(self._norm_sq(d11 + d21) ** 2)
            N22 = self._norm_sq(d12 + d22)
            # step 1: eq. (22), eq. (17), R10
            w = self.w1
            zb1 = es - e1
            xi13 = np.cbrt(xi)
            xi3 = xi * xi * xi
            inner = (b * ydot_r + mu * dsigma
                     - w[:, 0] * zb1 * xi13 * Th * N11
                     - w[:, 2] * zb1 * xi3 * Th * N12
                     - 0.75 * zb1 * xi13 - w[:, 1] * zb1 * xi13 - w[:, 3] * zb1 * xi3)
            alpha1 = -(self.k1 + 1.0) / (xi * q) * es + inner / q
            zb1_2 = zb1 * zb1
            zb1_4 = zb1_2 * zb1_2
            dsum = w[:, 0] * zb1_4 * xi * xi13 * N11 + w[:, 2] * zb1_4 * xi3 * xi * N12
            a1dot = (alpha1 - a1) / self.tau1
            e1dot = (-(self.k1 + 1.0) * e1 + xiq * (a1 - alpha1) + xiq * e2
                     - self.lam1 * xiq * np.sign(e1))
            # step 2 = n: eq. (31) with + c eta_1 (c = 1 printed, xi q under r6) and
            # kappa_2 = (27/256) (xi q)^4 (eq. (26)) or 27/256 (printed); compensator (R9)
            w = self.w2
            zeta2 = x2 - a1
            zb2 = zeta2 - e2
            c_eta = np.where(self.r6, xiq, 1.0)
            ck = np.where(self.kap_xq, xiq, 1.0)
            ck2 = ck * ck
            kappa = KAPPA * (ck2 * ck2)
            zb2_3 = zb2 * zb2 * zb2
            th = np.tanh(zb2_3 / self.eps_tanh)
            ubar = ((self.k2 + 1.0) * zeta2 + w[:, 0] * zb2 * Th * N21 + w[:, 1] * zb2
                    + w[:, 2] * zb2 * Th * N22 + w[:, 3] * zb2 + kappa * zb2
                    - a1dot + c_eta * e1 + vth * th)
            e2dot = -(self.k2 + 1.0) * e2 - c_eta * e1 - self.lam2 * np.sign(e2)
            zb2_4 = zb2_3 * zb2
            dsum = dsum + w[:, 0] * zb2_4 * N21 + w[:, 2] * zb2_4 * N22
            # eq. (33): fault-tolerant law, u_ih = sgn(l_ih) alphabar; eq. (10)
            pu2 = ph * ph * ubar * ubar
            abar = -zb2_3 * pu2 / np.sqrt(zb2_3 * zb2_3 * pu2 + self.eps_u ** 2)
            u = self.sgn_l * abar[..., None]
            omega = rho * u + nu
            # eq. (34)
            dTh = self.delta * dsum - self.delta_bar * Th
            dvth = self.Gamma * zb2_3 * th - self.Gamma_bar * vth
            dph = self.Psi * zb2_3 * ubar - self.Psi_bar * ph
            # eq. (9)
            f1, f2, g1, g2 = self._plant(x1, x2)
            dx1 = x2 + f1
            dx2 = (self.l * omega).sum(axis=-1) + f2
        dS = np.stack([dx1, dx2, a1dot, e1dot, e2dot, dTh, dvth, dph])
        return dS, g1, g2, z, mu, u

    # -- the run -----------------------------------------------------------------

    def initial_state(self, paths: int) -> np.ndarray:
        """``S(0)``, shape (8, paths, N).

        ``x(0)`` and the initial estimates from the scenario, ``eta = 0`` and
        ``alphastar_1(0) = alpha_1(0)`` (R10).

        Parameters
        ----------
        paths : int
        """
        S = np.zeros((8, paths, self.N))
        S[0] = self.x0[:, 0]
        S[1] = self.x0[:, 1]
        S[5:8] = self.th0.T[:, None, :]
        sc = self.sc
        sig = float(sc.performance(0.0))
        dsig = float(sc.performance.derivative(0.0, 1))
        yr, ydr = (float(v) for v in sc.leader(0.0))
        rho, nu = sc.faults.rho_nu(0.0)
        # the filter drift is (alpha_1 - alphastar_1) / tau_1: step alphastar_1 onto
        # alpha_1 until the drift is exactly 0 (as the kernel does; one step leaves a
        # rounding error that would decide sgn(eta_1) after the first step)
        for _ in range(5):
            dS = self.drift(S, sig, dsig, yr, ydr, rho[:, :self.M], nu[:, :self.M])[0]
            if not np.any(dS[2] != 0.0):
                break
            S[2] = S[2] + self.tau1 * dS[2]
        return S

    def run(self, S, dW, dt, *, k0: int = 0, noise_scale: float = 1.0,
            record_every: int = 1, tables=None, out=None):
        """Advance ``S`` in place by ``dW.shape[1]`` explicit Euler-Maruyama steps.

        ``X_{k+1} = X_k + f(X_k, t_k) dt + noise_scale * g(X_k, t_k) dW_k``.

        Parameters
        ----------
        S : ndarray, shape (8, paths, N)
            State, modified in place.
        dW : ndarray, shape (paths, nsteps, N)
            Brownian increments (agent ``i`` uses column ``i``).
        dt : float
        k0 : int
            Index of the first step (``t = (k0 + kk) dt``).
        noise_scale : float
        record_every : int
            Record every this many steps (step ``k`` with ``k % record_every == 0``).
        tables : dict, optional
            Output of :meth:`tables` covering the steps; made here if omitted.
        out : dict, optional
            ``{"state", "u", "z", "stop_time", "alive"}`` buffers to fill (see
            :func:`simulate_peer`); recording is skipped if omitted.
        """
        P, nsteps, _ = dW.shape
        tb = tables if tables is not None else self.tables(k0, nsteps, dt)
        alive = out["alive"] if out is not None else np.ones(P, dtype=bool)
        stop_time = out["stop_time"] if out is not None else np.full(P, np.nan)
        M = self.M
        for kk in range(nsteps):
            k = k0 + kk
            seg = tb["seg"][kk]
            dS, g1, g2, z, mu, u = self.drift(S, tb["sigma"][kk], tb["dsigma"][kk],
                                              tb["y_r"][kk], tb["ydot_r"][kk],
                                              tb["rho"][seg], tb["nu"][seg])
            if out is not None and k % record_every == 0:
                r = k // record_every
                out["state"][:, r] = np.where(alive[:, None, None], S.transpose(1, 2, 0), np.nan)
                out["u"][:, r] = np.where(alive[:, None, None], u[..., :M], np.nan)
                out["z"][:, r] = np.where(alive[:, None], z, np.nan)
            ok = np.abs(mu) < 1.0
            if not ok.all():
                left = alive & ~ok.all(axis=1)
                stop_time[left] = k * dt
                alive &= ~left
                dS[:, ~alive] = 0.0
                g1 = np.where(alive[:, None], g1, 0.0)
                g2 = np.where(alive[:, None], g2, 0.0)
            dWk = dW[:, kk]
            S += dS * dt
            S[0] += noise_scale * (g1 * dWk)
            S[1] += noise_scale * (g2 * dWk)
        return alive, stop_time

    def tables(self, k0: int, nsteps: int, dt: float) -> dict:
        """Per-step funnel, leader and fault-segment tables for steps ``k0 .. k0 + nsteps - 1``."""
        sc = self.sc
        t = (k0 + np.arange(nsteps)) * dt
        yr, ydr = sc.leader(t)
        bp, rho, nu = sc.faults.piecewise()
        seg = np.searchsorted(bp, t, side="right") - 1
        return {"sigma": sc.performance(t), "dsigma": sc.performance.derivative(t, 1),
                "y_r": yr, "ydot_r": ydr, "seg": seg,
                "rho": rho[:, :, :self.M], "nu": nu[:, :, :self.M]}


def simulate_peer(scenario, *, paths: int, seed: int, nsteps: int, dt: float,
                  noise_scale: float = 1.0, record_every: int = 1,
                  chunk_steps: int = 2000, dW=None) -> PeerResult:
    """Run the NumPy peer for `nsteps` explicit Euler-Maruyama steps.

    Parameters
    ----------
    scenario : Scenario or str
    paths, seed : int
        Path ``p`` draws its increments from ``SeedSequence(seed).spawn(paths)[p]``
        (as :func:`fuzzybct.simulation.simulate` does).
    nsteps : int
        Steps to take; ``t`` runs over ``0, dt, ..., nsteps dt``.
    dt : float
    noise_scale : float
    record_every : int
        Recording stride in steps; the state is recorded at steps ``0,
        record_every, ...`` up to ``nsteps`` inclusive.
    chunk_steps : int
        Increments are drawn this many steps at a time.
    dW : ndarray, shape (paths, nsteps, N), optional
        Use these increments instead of drawing them.

    Returns
    -------
    PeerResult
    """
    peer = scenario if isinstance(scenario, NumpyPeer) else NumpyPeer(scenario)
    N, M = peer.N, peer.M
    n_rec = nsteps // record_every + 1
    out = {"state": np.full((paths, n_rec, N, 8), np.nan),
           "u": np.full((paths, n_rec, N, M), np.nan),
           "z": np.full((paths, n_rec, N), np.nan),
           "stop_time": np.full(paths, np.nan), "alive": np.ones(paths, dtype=bool)}
    gens = generators_for(seed, paths) if dW is None else None
    S = peer.initial_state(paths)
    t0 = time.perf_counter()
    k0 = 0
    while k0 < nsteps and out["alive"].any():
        n = min(chunk_steps, nsteps - k0)
        # the same draws as the kernel: each generator is read sequentially, so drawing
        # the steps chunk by chunk gives the same increments however they are split
        inc = brownian_increments(gens, n, N, dt) if dW is None else dW[:, k0:k0 + n]
        peer.run(S, inc, dt, k0=k0, noise_scale=noise_scale, record_every=record_every,
                 out=out)
        k0 += n
    if k0 == nsteps:
        _record_last(peer, S, nsteps, dt, record_every, out)
    wall = time.perf_counter() - t0
    return PeerResult(state=out["state"], u=out["u"], z=out["z"],
                      times=np.arange(n_rec) * record_every * dt,
                      stop_time=out["stop_time"], final=S.transpose(1, 2, 0).copy(),
                      wall_s=wall)


def _record_last(peer, S, k, dt, record_every, out):
    if k % record_every:
        return
    tb = peer.tables(k, 1, dt)
    _, _, _, z, mu, u = peer.drift(S, tb["sigma"][0], tb["dsigma"][0], tb["y_r"][0],
                                   tb["ydot_r"][0], tb["rho"][tb["seg"][0]],
                                   tb["nu"][tb["seg"][0]])
    alive = out["alive"]
    r = k // record_every
    out["state"][:, r] = np.where(alive[:, None, None], S.transpose(1, 2, 0), np.nan)
    out["u"][:, r] = np.where(alive[:, None, None], u, np.nan)
    out["z"][:, r] = np.where(alive[:, None], z, np.nan)
