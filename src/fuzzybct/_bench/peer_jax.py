"""A JAX implementation of the closed loop: the second peer of the benchmark.

A plain port of :mod:`fuzzybct._bench.peer_numpy` to JAX, written the
way a competent JAX user would in an afternoon: the drift of eqs. (8)-(34) (DESIGN.md
R3-R10) for **one** path (arrays of shape ``(N,)``, ``(P, N)`` for the P fuzzy rules,
``(N, M)`` for the actuators), one explicit Euler-Maruyama step of that path, the step
``jax.vmap``-ped over the paths and ``jax.lax.scan``-ned over the steps of a chunk, the
whole chunk under ``jax.jit``, in float64 (``jax_enable_x64``).  Nothing is tuned by
hand that the NumPy peer does not get either: the same formulas in the same order, the
funnel, leader and fault tables computed on the host per chunk (as the NumPy peer
does), the Brownian increments drawn on the host by the kernel's own generator.

Scope: that of the NumPy peer (followers of order 2, one scalar Brownian motion per
follower, one built-in model ``vehicle`` or ``numerical`` for all agents, any number M
of actuators, explicit Euler-Maruyama in the Ito sense, funnel-exit policy "stop").

JAX is an optional dependency (the ``bench`` extra, ``pip install fuzzybct[bench]``);
importing this module without it raises ImportError.  By default XLA is asked for one
CPU thread (``XLA_FLAGS``, set before JAX is imported, unless the caller has set
``XLA_FLAGS`` already), so that the peer is measured per core like the NumPy peer.
"""

from __future__ import annotations

import math
import os
import sys
import time

import numpy as np

if "jax" not in sys.modules and "XLA_FLAGS" not in os.environ:
    os.environ["XLA_FLAGS"] = ("--xla_cpu_multi_thread_eigen=false "
                               "intra_op_parallelism_threads=1")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from jax import lax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from fuzzybct.integrators import brownian_increments  # noqa: E402

__all__ = ["JaxPeer", "simulate_peer_jax"]

KAPPA = 27.0 / 256.0  # (R6) kappa_j = (27/256) c_j^4


def _numpy_peer():
    """:mod:`fuzzybct._bench.peer_numpy` (its parameter set-up and tables are shared)."""
    from fuzzybct._bench import peer_numpy

    return peer_numpy


class JaxPeer:
    """The closed loop of one scenario in JAX: a per-path step, vmapped and scanned.

    Parameters
    ----------
    scenario : Scenario or str
        As for :class:`peer_numpy.NumpyPeer` (whose checks and parameter arrays are
        reused: order-2 followers, one noise column each, one built-in model).

    Raises
    ------
    ValueError
        For a scenario outside that scope.
    """

    def __init__(self, scenario):
        np_peer = _numpy_peer().NumpyPeer(scenario)
        self.np_peer = np_peer
        self.sc = np_peer.sc
        self.N, self.M, self.model = np_peer.N, np_peer.M, np_peer.model
        c = {k: jnp.asarray(getattr(np_peer, k)) for k in (
            "A", "Abin", "b", "q", "k1", "k2", "w1", "w2", "lam1", "lam2", "tau1", "delta",
            "delta_bar", "Gamma", "Gamma_bar", "Psi", "Psi_bar", "eps_tanh", "eps_u", "l",
            "sgn_l", "params", "c1", "c2", "r6", "kap_xq")}
        c["inv2w2"] = float(np_peer.inv2w2)
        self.c = c
        self._chunks = {}
        self._drift_all = jax.jit(jax.vmap(self.drift, in_axes=(0, None, None, None, None,
                                                                None, None)))

    # -- one path ----------------------------------------------------------------

    def _norm_sq(self, sqdist):
        """``||Phi||^2`` of eq. (8) from the per-rule squared distances (shape (P, N))."""
        wts = jnp.exp(-self.c["inv2w2"] * sqdist)
        s = wts.sum(axis=0)
        return (wts * wts).sum(axis=0) / (s * s)

    def _plant(self, x1, x2):
        """``f_1, f_2, g_1, g_2`` of eq. (9) for the built-in models (arrays (N,))."""
        p = self.c["params"]
        if self.model == "vehicle":
            f1 = jnp.zeros_like(x1)
            f2 = -(p[:, 1] / p[:, 0]) * x2 - p[:, 2] * p[:, 3]
            g1 = jnp.zeros_like(x1)
            g2 = jnp.broadcast_to(p[:, 4] / p[:, 0], x1.shape)
        else:
            f1 = p[:, 0] * x1
            f2 = p[:, 1] * x1 * x2
            g1 = p[:, 2] * jnp.sin(p[:, 4] * x1)
            g2 = p[:, 3] * jnp.sin(p[:, 4] * x1 * x2)
        return f1, f2, g1, g2

    def drift(self, S, sigma, dsigma, y_r, ydot_r, rho, nu):
        """Drift of one path, eqs. (9)-(34): the NumPy peer's ``drift`` for shape (8, N).

        Parameters
        ----------
        S : array, shape (8, N)
            ``[x_1, x_2, alphastar_1, eta_1, eta_2, Thetahat, varthetahat, phihat]``.
        sigma, dsigma, y_r, ydot_r : float
        rho, nu : array, shape (N, M)
            Actuator fault parameters of eq. (10).

        Returns
        -------
        dS : array (8, N)
        g1, g2, z, mu : arrays (N,)
        u : array (N, M)
        """
        c = self.c
        x1, x2, a1, e1, e2, Th, vth, ph = S
        q, b = c["q"], c["b"]
        c1, c2 = c["c1"], c["c2"]
        z = q * x1 - c["A"] @ x1 - b * y_r                     # eq. (11)
        mu = z / sigma
        es = jnp.tan(0.5 * math.pi * mu)                       # eqs. (12), (15)
        xi = 0.5 * math.pi * (1.0 + es * es) / sigma
        xiq = xi * q
        # fuzzy inputs (R5), rules first: (P, N); the sums over the neighbours are a
        # product with the neighbour indicator
        d11 = (x1 - c1[:, None]) ** 2
        d21 = (x2 - c1[:, None]) ** 2
        d12 = (x1 - c2[:, None]) ** 2
        d22 = (x2 - c2[:, None]) ** 2
        AbT = c["Abin"].T
        N11 = jnp.cbrt(self._norm_sq(d11 + (d11 + d21) @ AbT) ** 2)   # ||Phi||^(4/3)
        N12 = self._norm_sq(d12 + d12 @ AbT)                        # ||Phi||^2
        N21 = jnp.cbrt(self._norm_sq(d11 + d21) ** 2)
        N22 = self._norm_sq(d12 + d22)
        # step 1: eq. (22), eq. (17), R10
        w = c["w1"]
        zb1 = es - e1
        xi13 = jnp.cbrt(xi)
        xi3 = xi * xi * xi
        inner = (b * ydot_r + mu * dsigma
                 - w[:, 0] * zb1 * xi13 * Th * N11
                 - w[:, 2] * zb1 * xi3 * Th * N12
                 - 0.75 * zb1 * xi13 - w[:, 1] * zb1 * xi13 - w[:, 3] * zb1 * xi3)
        alpha1 = -(c["k1"] + 1.0) / (xi * q) * es + inner / q
        zb1_2 = zb1 * zb1
        zb1_4 = zb1_2 * zb1_2
        dsum = w[:, 0] * zb1_4 * xi * xi13 * N11 + w[:, 2] * zb1_4 * xi3 * xi * N12
        a1dot = (alpha1 - a1) / c["tau1"]
        e1dot = (-(c["k1"] + 1.0) * e1 + xiq * (a1 - alpha1) + xiq * e2
                 - c["lam1"] * xiq * jnp.sign(e1))
        # step 2 = n: eq. (31) with + c eta_1 (c = 1 printed, xi q under r6) and
        # kappa_2 = (27/256) (xi q)^4 (eq. (26)) or 27/256 (printed); compensator (R9)
        w = c["w2"]
        zeta2 = x2 - a1
        zb2 = zeta2 - e2
        c_eta = jnp.where(c["r6"], xiq, 1.0)
        ck = jnp.where(c["kap_xq"], xiq, 1.0)
        ck2 = ck * ck
        kappa = KAPPA * (ck2 * ck2)
        zb2_3 = zb2 * zb2 * zb2
        th = jnp.tanh(zb2_3 / c["eps_tanh"])
        ubar = ((c["k2"] + 1.0) * zeta2 + w[:, 0] * zb2 * Th * N21 + w[:, 1] * zb2
                + w[:, 2] * zb2 * Th * N22 + w[:, 3] * zb2 + kappa * zb2
                - a1dot + c_eta * e1 + vth * th)
        e2dot = -(c["k2"] + 1.0) * e2 - c_eta * e1 - c["lam2"] * jnp.sign(e2)
        zb2_4 = zb2_3 * zb2
        dsum = dsum + w[:, 0] * zb2_4 * N21 + w[:, 2] * zb2_4 * N22
        # eq. (33): fault-tolerant law, u_ih = sgn(l_ih) alphabar; eq. (10)
        pu2 = ph * ph * ubar * ubar
        abar = -zb2_3 * pu2 / jnp.sqrt(zb2_3 * zb2_3 * pu2 + c["eps_u"] ** 2)
        u = c["sgn_l"] * abar[:, None]
        omega = rho * u + nu
        # eq. (34)
        dTh = c["delta"] * dsum - c["delta_bar"] * Th
        dvth = c["Gamma"] * zb2_3 * th - c["Gamma_bar"] * vth
        dph = c["Psi"] * zb2_3 * ubar - c["Psi_bar"] * ph
        # eq. (9)
        f1, f2, g1, g2 = self._plant(x1, x2)
        dx1 = x2 + f1
        dx2 = (c["l"] * omega).sum(axis=-1) + f2
        dS = jnp.stack([dx1, dx2, a1dot, e1dot, e2dot, dTh, dvth, dph])
        return dS, g1, g2, z, mu, u

    def step(self, S, alive, stop, dWk, k, sigma, dsigma, y_r, ydot_r, rho, nu, dt,
             noise_scale):
        """One explicit Euler-Maruyama step of one path (``X + f dt + g dW``).

        A path whose ``|z_i1| >= sigma`` for some follower stops (policy "stop"): its
        stop time is ``k dt``, and its state no longer moves.

        Returns
        -------
        S, alive, stop : the advanced carry
        rec : (state (N, 8), u (N, M), z (N,)) before the step, NaN if not alive
        """
        dS, g1, g2, z, mu, u = self.drift(S, sigma, dsigma, y_r, ydot_r, rho, nu)
        rec = (jnp.where(alive, S.T, jnp.nan), jnp.where(alive, u, jnp.nan),
               jnp.where(alive, z, jnp.nan))
        ok = jnp.all(jnp.abs(mu) < 1.0)
        stop = jnp.where(alive & ~ok, k * dt, stop)
        alive = alive & ok
        dS = jnp.where(alive, dS, 0.0)
        g1 = jnp.where(alive, g1, 0.0)
        g2 = jnp.where(alive, g2, 0.0)
        S = S + dS * dt
        S = S.at[0].add(noise_scale * (g1 * dWk))
        S = S.at[1].add(noise_scale * (g2 * dWk))
        return S, alive, stop, rec

    # -- chunks of steps -----------------------------------------------------------

    def _chunk_fn(self, record: bool):
        """The jitted chunk: ``lax.scan`` over steps of the step ``vmap``-ped over paths."""
        key = bool(record)
        if key in self._chunks:
            return self._chunks[key]
        vstep = jax.vmap(self.step, in_axes=(0, 0, 0, 0, None, None, None, None, None, None,
                                             None, None, None))

        def chunk(S, alive, stop, dW, k, sigma, dsigma, y_r, ydot_r, seg, rho_tab, nu_tab,
                  dt, noise_scale):
            def body(carry, xs):
                S, alive, stop = carry
                dWk, kk, sg, dsg, yr, ydr, sk = xs
                S, alive, stop, rec = vstep(S, alive, stop, dWk, kk, sg, dsg, yr, ydr,
                                            rho_tab[sk], nu_tab[sk], dt, noise_scale)
                return (S, alive, stop), (rec if record else None)

            return lax.scan(body, (S, alive, stop),
                            (dW, k, sigma, dsigma, y_r, ydot_r, seg))

        fn = jax.jit(chunk)
        self._chunks[key] = fn
        return fn

    def _args(self, S, alive, stop, dW, k0, dt, noise_scale, tables=None):
        n = dW.shape[1]
        tb = tables if tables is not None else self.np_peer.tables(k0, n, dt)
        return (S, alive, stop, jnp.asarray(np.ascontiguousarray(np.swapaxes(dW, 0, 1))),
                jnp.asarray(k0 + np.arange(n), dtype=jnp.float64),
                jnp.asarray(tb["sigma"]), jnp.asarray(tb["dsigma"]), jnp.asarray(tb["y_r"]),
                jnp.asarray(tb["ydot_r"]), jnp.asarray(tb["seg"]), jnp.asarray(tb["rho"]),
                jnp.asarray(tb["nu"]), jnp.float64(dt), jnp.float64(noise_scale))

    def compile(self, paths: int, nsteps: int, dt: float, *, record: bool = False) -> float:
        """Compile the chunk for `paths` x `nsteps` ahead; returns the seconds it took.

        Parameters
        ----------
        paths, nsteps : int
        dt : float
        record : bool
        """
        S = jnp.asarray(self.initial_state(paths))
        args = self._args(S, jnp.ones(paths, bool), jnp.full(paths, jnp.nan),
                          np.zeros((paths, nsteps, self.N)), 0, dt, 1.0)
        t0 = time.perf_counter()
        self._chunk_fn(record).lower(*args).compile()
        # the AOT compilation above does not fill jit's cache: one call does (and
        # compiles nothing more once the shapes are known)
        jax.block_until_ready(self._chunk_fn(record)(*args))
        return time.perf_counter() - t0

    def initial_state(self, paths: int) -> np.ndarray:
        """``S(0)``, shape (paths, 8, N), with ``alphastar_1(0) = alpha_1(0)`` exactly (R10).

        As the NumPy peer: ``alphastar_1`` is stepped onto ``alpha_1`` until the
        filter drift, evaluated by this peer's own drift, is exactly 0.

        Parameters
        ----------
        paths : int
        """
        sc = self.sc
        S = np.zeros((paths, 8, self.N))
        S[:, 0] = self.np_peer.x0[:, 0]
        S[:, 1] = self.np_peer.x0[:, 1]
        S[:, 5:8] = self.np_peer.th0.T[None]
        sig = float(sc.performance(0.0))
        dsig = float(sc.performance.derivative(0.0, 1))
        yr, ydr = (float(v) for v in sc.leader(0.0))
        rho, nu = sc.faults.rho_nu(0.0)
        rho = jnp.asarray(rho[:, :self.M])
        nu = jnp.asarray(nu[:, :self.M])
        tau1 = np.asarray(self.np_peer.tau1)
        for _ in range(5):
            dS = np.asarray(self._drift_all(jnp.asarray(S), sig, dsig, yr, ydr, rho, nu)[0])
            if not np.any(dS[:, 2] != 0.0):
                break
            S[:, 2] = S[:, 2] + tau1 * dS[:, 2]
        return S


def simulate_peer_jax(scenario, *, paths: int, seed: int, nsteps: int, dt: float,
                      noise_scale: float = 1.0, record: bool = True,
                      chunk_steps: int = 2000, dW=None):
    """Run the JAX peer for `nsteps` explicit Euler-Maruyama steps.

    Parameters
    ----------
    scenario : Scenario, str or JaxPeer
    paths, seed : int
        Path ``p`` draws its increments from ``SeedSequence(seed).spawn(paths)[p]``
        (as :func:`fuzzybct.simulation.simulate` and the NumPy peer do).
    nsteps : int
    dt : float
    noise_scale : float
    record : bool
        Record every step (and the final state) if True; otherwise only the final
        state is returned (``state``, ``u``, ``z`` are then None).
    chunk_steps : int
        Increments are drawn, and the jitted scan runs, this many steps at a time (a
        shorter last chunk compiles once more).
    dW : ndarray, shape (paths, nsteps, N), optional
        Use these increments instead of drawing them.

    Returns
    -------
    peer_numpy.PeerResult
        ``wall_s``: seconds of the stepping loop, drawing the increments included,
        compilation excluded when the chunk was compiled ahead (:meth:`JaxPeer.compile`).
    """
    np_mod = _numpy_peer()
    peer = scenario if isinstance(scenario, JaxPeer) else JaxPeer(scenario)
    N, M = peer.N, peer.M
    gens = np_mod.generators_for(seed, paths) if dW is None else None
    S = jnp.asarray(peer.initial_state(paths))
    alive = jnp.ones(paths, bool)
    stop = jnp.full(paths, jnp.nan)
    fn = peer._chunk_fn(record)
    recs = []
    t0 = time.perf_counter()
    k0 = 0
    while k0 < nsteps and bool(np.any(np.asarray(alive))):
        n = min(chunk_steps, nsteps - k0)
        inc = brownian_increments(gens, n, N, dt) if dW is None else dW[:, k0:k0 + n]
        (S, alive, stop), rec = fn(*peer._args(S, alive, stop, inc, k0, dt, noise_scale))
        if record:
            recs.append(rec)
        k0 += n
    jax.block_until_ready(S)
    wall = time.perf_counter() - t0
    S_np = np.asarray(S)
    alive_np = np.asarray(alive)
    state = u = z = None
    if record:
        state = np.concatenate([np.asarray(r[0]) for r in recs], axis=0).swapaxes(0, 1)
        u = np.concatenate([np.asarray(r[1]) for r in recs], axis=0).swapaxes(0, 1)
        z = np.concatenate([np.asarray(r[2]) for r in recs], axis=0).swapaxes(0, 1)
        last_s = np.full((paths, 1, N, 8), np.nan)
        last_u = np.full((paths, 1, N, M), np.nan)
        last_z = np.full((paths, 1, N), np.nan)
        if k0 == nsteps:
            tb = peer.np_peer.tables(nsteps, 1, dt)
            sg = tb["seg"][0]
            _, _, _, zz, _, uu = peer._drift_all(S, tb["sigma"][0], tb["dsigma"][0],
                                                 tb["y_r"][0], tb["ydot_r"][0],
                                                 jnp.asarray(tb["rho"][sg]),
                                                 jnp.asarray(tb["nu"][sg]))
            a = alive_np
            last_s[:, 0] = np.where(a[:, None, None], S_np.swapaxes(1, 2), np.nan)
            last_u[:, 0] = np.where(a[:, None, None], np.asarray(uu), np.nan)
            last_z[:, 0] = np.where(a[:, None], np.asarray(zz), np.nan)
        n_rec = nsteps + 1
        state = _pad(np.concatenate([state, last_s], axis=1), n_rec)
        u = _pad(np.concatenate([u, last_u], axis=1), n_rec)
        z = _pad(np.concatenate([z, last_z], axis=1), n_rec)
    return np_mod.PeerResult(state=state, u=u, z=z, times=np.arange(nsteps + 1) * dt,
                             stop_time=np.asarray(stop), final=S_np.swapaxes(1, 2).copy(),
                             wall_s=wall)


def _pad(a, n):
    """`a` along axis 1 filled with NaN to length `n` (a run whose paths all stopped)."""
    if a.shape[1] >= n:
        return a[:, :n]
    pad = np.full((a.shape[0], n - a.shape[1]) + a.shape[2:], np.nan)
    return np.concatenate([a, pad], axis=1)
