"""Stiffness and feasibility diagnosis of a scenario, before anything long is run.

The closed loop of eqs. (11)-(34) stiffens without bound as ``|z_i1| -> sigma``
(``xi -> infinity``) and its gains grow like ``q_i^4 xi^4``: whether a run keeps the
funnel often depends on the integrator as much as on the design.  This module
measures, per follower and for the whole network,

* ``|u_i(0)|``, ``|z_i1(0)| / sigma(0)``, ``q_i`` and ``xi`` at ``sigma_inf``;
* the fastest mode of the drift's Jacobian (eigenvalue of largest modulus) at
  ``t = 0`` and, optionally, after a short noise-free run past ``T_s``;
* the step below which explicit Euler-Maruyama is linearly stable for those modes,
  ``h < min_k -2 Re(lambda_k) / |lambda_k|^2``;
* growing modes of the whole network that the followers' own blocks do not have
  (:func:`coupling_modes`): an instability made by the coupling between followers,
  which no per-agent figure shows;

and turns them into one-line recommendations, each with its reason.

The Jacobian is the one of the drift with the set-valued ``-lambda sgn(eta)``
terms of eqs. (17), (23) and (30) left out: their derivative is zero almost
everywhere, and a difference quotient across ``eta = 0`` (which is exactly where
every path starts) would report a spurious mode of size ``lambda / h``.  It is
computed by central differences with a relative step of ``eps^(1/3)`` per
state, the neighbours' states frozen for a follower's block.
"""

from __future__ import annotations

import copy
import math
import warnings
from dataclasses import dataclass, field

import numpy as np

from fuzzybct.config import Scenario, initial_consensus_error, load_scenario, parse_scenario
from fuzzybct.errors import ScenarioError

__all__ = ["AgentDiagnosis", "CouplingMode", "Diagnosis", "PairResonance", "coupling_modes",
           "coupling_modes_along", "compensator_pair_resonance", "diagnose",
           "drift_jacobian", "em_growth_rate", "explicit_stability_limit", "stiffness_along"]

_FD_REL = 6.055454452393343e-06  # eps ** (1 / 3): the step of central differences

_RUN_SAMPLES = 8  # records of the short run at which coupling modes are looked for

COUPLING_RATE_WARN = 2.0
"""Growth rate [1/s] (e-folding 0.5 s) from which a coupling mode gets a recommendation of
its own, at ``t = 0`` or at any sample of the short run (slower coupling modes get one line
together: the network is not reported as fine while it has any).

Calibrated on the built-in scenarios, noise off (``docs/results/coupled_vehicles_noise_off.md``):
the loops that fail had coupling modes of 3.7 .. 5.1 1/s at 3 or more samples
(``vehicles-cooperative``, ``vehicles-antagonistic``, ``numerical-antagonistic``), while
``numerical``, which holds over 20 s, shows 0.5 .. 0.72 1/s, ``numerical-antagonistic``
with k = 12 (which holds) 0.72 1/s, and with tau = 1e-3 (which holds) one mode of
10.6 1/s at a single sample.  Slower ones are still listed
(:attr:`Diagnosis.coupling_run`, the `check` output)."""


def _block_offsets(sc: Scenario) -> np.ndarray:
    lens = [3 * a.order + 2 for a in sc.agents]
    return np.concatenate([[0], np.cumsum(lens)]).astype(int)


def _without_sign_terms(sc: Scenario) -> Scenario:
    """The scenario with ``lambda = 1e-300`` (the a.e. Jacobian of the sgn terms is 0)."""
    raw = copy.deepcopy(sc.raw)
    raw.setdefault("controller", {})["lambda"] = 1e-300  # schema needs > 0; lambda / h ~ 1e-295
    return parse_scenario(raw, source=sc.source)


def drift_jacobian(scenario: Scenario, state, t: float, *,
                   agent: int | None = None) -> np.ndarray:
    """Jacobian of the closed loop's drift by central differences.

    Parameters
    ----------
    scenario : Scenario
        The scenario (the ``-lambda sgn(eta)`` terms are left out, see the module notes).
    state : ndarray, shape (n_state,)
        A path's state vector (blocks as in :func:`fuzzybct.controller.block_layout`).
    t : float
        Time [s].
    agent : int, optional
        0-based follower index: return the Jacobian of that follower's block with
        respect to its own block (neighbours frozen).  Default: the whole network.

    Returns
    -------
    ndarray, shape (m, m)
        ``m = 3 n_i + 2`` for one follower, ``n_state`` for the network.

    Raises
    ------
    ScenarioError
        When a perturbed state leaves the funnel in both directions (the Jacobian
        is not defined there).
    """
    return _jacobian(_without_sign_terms(scenario), state, t, agent)


def _jacobian(sc: Scenario, state, t: float, agent: int | None) -> np.ndarray:
    """:func:`drift_jacobian` of a scenario whose sgn terms are already removed."""
    from fuzzybct.simulation import closed_loop_rhs

    s = np.array(state, dtype=float)
    boff = _block_offsets(sc)
    lo, hi = (0, s.size) if agent is None else (boff[agent], boff[agent + 1])
    m = hi - lo
    J = np.empty((m, m))
    for c in range(m):
        old = s[lo + c]
        h = _FD_REL * max(1.0, abs(old))
        s[lo + c] = old + h
        fp = closed_loop_rhs(sc, s, t)
        s[lo + c] = old - h
        fm = closed_loop_rhs(sc, s, t)
        s[lo + c] = old
        if fp["status"] == 1 or fm["status"] == 1:
            raise ScenarioError("the drift is not defined on both sides of this state "
                                "(a perturbation leaves the funnel)", field="state",
                                value=f"component {lo + c}")
        J[:, c] = (fp["drift"][lo:hi] - fm["drift"][lo:hi]) / (2.0 * h)
    return J


def explicit_stability_limit(eigenvalues) -> float:
    """Largest step for which explicit Euler is stable on the given modes.

    Parameters
    ----------
    eigenvalues : array_like of complex
        Eigenvalues ``lambda_k`` of the drift's Jacobian [1/s].

    Returns
    -------
    float
        ``min_k -2 Re(lambda_k) / |lambda_k|^2`` over the modes with
        ``Re(lambda_k) < 0`` [s] (``|1 + h lambda_k| < 1`` for every such mode);
        ``inf`` when there is none.  Modes with ``Re(lambda_k) >= 0`` grow for every
        step and are reported separately by :func:`diagnose`.
    """
    lam = np.asarray(eigenvalues, dtype=complex)
    stable = lam[lam.real < 0]
    if stable.size == 0:
        return math.inf
    return float(np.min(-2.0 * stable.real / np.abs(stable) ** 2))


def em_growth_rate(eigenvalue, dt: float) -> float:
    """Growth rate of explicit Euler on one mode: ``ln|1 + dt lambda| / dt``.

    Parameters
    ----------
    eigenvalue : complex
        ``lambda`` [1/s].
    dt : float
        Step [s].

    Returns
    -------
    float
        [1/s]; positive when explicit Euler amplifies the mode.
    """
    return float(math.log(abs(1.0 + dt * complex(eigenvalue))) / dt)


@dataclass(frozen=True)
class CouplingMode:
    """A growing mode of the network's Jacobian made by the coupling (see
    :func:`coupling_modes`).

    Attributes
    ----------
    time : float
        Time of the Jacobian [s].
    eigenvalue : complex
        The network's mode [1/s]; ``Re > 0`` (growing).
    agents : tuple of int
        1-based followers that carry it (eigenvector weight >= `min_weight` of the
        largest).
    weights : tuple of float
        Per follower, the norm of its block of the eigenvector over the largest one.
    own_rate : float
        Largest real part among those followers' own-block modes at the same state
        (neighbours frozen) [1/s]: smaller than ``eigenvalue.real`` by the margin of
        :func:`coupling_modes`.
    """

    time: float
    eigenvalue: complex
    agents: tuple
    weights: tuple
    own_rate: float

    @property
    def e_folding(self) -> float:
        """``1 / Re(lambda)`` [s]."""
        return 1.0 / self.eigenvalue.real

    def describe(self) -> str:
        """One line: the mode, where it lives and why it is the coupling's."""
        lam = self.eigenvalue
        per = (f", period {2.0 * math.pi / abs(lam.imag):.2g} s" if lam.imag else "")
        who = ", ".join(str(a) for a in self.agents)
        return (f"at t = {self.time:.4g} s the network has a growing mode "
                f"{lam.real:.3g}{lam.imag:+.3g}j 1/s (e-folding {self.e_folding:.2g} s{per}) "
                f"on agents {who}, whose own blocks grow at most at {self.own_rate:.3g} 1/s: "
                f"the coupling between them makes it")


def coupling_modes(scenario, state, t: float, *, margin: float = 2.0,
                   min_weight: float = 0.1) -> list:
    """Growing modes of the network that its followers' own blocks do not have.

    The frozen-time Jacobian of the whole network (the ``-lambda sgn(eta)`` terms left
    out, as :func:`drift_jacobian`) is compared with each follower's own block
    (neighbours frozen).  A network mode ``lambda`` with ``Re(lambda) > 0`` is a
    coupling mode when ``Re(lambda) > margin * max(0, r)``, ``r`` the largest growth
    rate of the blocks of the followers that carry it.  On a graph without edges
    between followers the network's Jacobian is block diagonal and there is none.

    A frozen-time linearisation of a time-varying loop is a local indication, not a
    proof of instability; it explains a failure that a simulation shows (an
    oscillation of the named followers that grows at about ``Re(lambda)``).

    Parameters
    ----------
    scenario : str, Path or Scenario
    state : ndarray, shape (n_state,)
        A path's state vector (as :func:`drift_jacobian`).
    t : float
        Time [s].
    margin : float
        How much faster than the followers' own blocks the mode must grow.
    min_weight : float
        Eigenvector weight (relative to the largest block) above which a follower
        carries the mode.

    Returns
    -------
    list of CouplingMode
        Fastest growing first; one entry per complex-conjugate pair.
    """
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    smooth = _without_sign_terms(sc)
    return _coupling_modes(smooth, np.asarray(state, dtype=float), float(t), margin,
                           min_weight)


def _coupling_modes(smooth: Scenario, s, t, margin, min_weight, J=None) -> list:
    boff = _block_offsets(smooth)
    N = len(boff) - 1
    if J is None:
        J = _jacobian(smooth, s.copy(), t, None)
    ev, V = np.linalg.eig(J)
    own = [float(np.max(np.linalg.eigvals(J[boff[i]:boff[i + 1], boff[i]:boff[i + 1]]).real))
           for i in range(N)]
    out = []
    for k in np.argsort(-ev.real):
        lam = complex(ev[k])
        if not lam.real > 0:
            break
        if lam.imag < 0:
            continue  # one of each conjugate pair
        v = np.abs(V[:, k])
        w = np.array([np.linalg.norm(v[boff[i]:boff[i + 1]]) for i in range(N)])
        w = w / w.max()
        carriers = [i for i in range(N) if w[i] >= min_weight]
        rate = max(own[i] for i in carriers)
        if lam.real > margin * max(0.0, rate):
            out.append(CouplingMode(time=t, eigenvalue=lam,
                                    agents=tuple(i + 1 for i in carriers),
                                    weights=tuple(float(x) for x in w), own_rate=rate))
    return out


@dataclass(frozen=True)
class PairResonance:
    """The reduced model of two order-2 followers that read each other (see
    :func:`compensator_pair_resonance`).

    Attributes
    ----------
    agents : tuple of int
        The two 1-based followers ``(i, m)``.
    last_step : str
        The reading of the last step it was computed for (``controller.last_step``).
    coupling : tuple of float
        The eta coupling ``c`` of each agent's last step: ``xi q`` (``"r6"``) or 1.
    peak_gain : float
        ``max_w |(a_im / q_i)(1 - P_i(j w)) (a_mi / q_m)(1 - P_m(j w))|``: above 1 the
        pair is predicted to oscillate and grow.
    peak_frequency : float
        The ``w`` of that peak [rad/s].
    gains : tuple of float
        Per agent, ``max_w |1 - P(j w)|`` against which ``q / |a|`` is the threshold of a
        pair of equal agents.
    thresholds : tuple of float
        ``q_i / |a_im|`` and ``q_m / |a_mi|``.
    """

    agents: tuple
    last_step: str
    coupling: tuple
    peak_gain: float
    peak_frequency: float
    gains: tuple
    thresholds: tuple

    @property
    def resonates(self) -> bool:
        """True when the reduced model predicts a growing oscillation (peak gain > 1)."""
        return self.peak_gain > 1.0

    def describe(self) -> str:
        """One line: the prediction and its reason."""
        i, m = self.agents
        if self.resonates:
            return (f"agents {i} and {m}: the compensator pair resonates at "
                    f"~{self.peak_frequency:.3g} rad/s (~xi q: the r6 reading of the last "
                    f"step, controller.last_step = 'r6'); the reduced model's loop gain is "
                    f"{self.peak_gain:.3g} > 1 (max |1 - P| = {self.gains[0]:.3g} against "
                    f"q/|a| = {self.thresholds[0]:.3g}): expect a growing oscillation of "
                    f"this pair as the funnel closes; the printed reading "
                    f"(last_step = 'printed') removes it"
                    if self.last_step == "r6" else
                    f"agents {i} and {m}: the reduced model of their compensator pair has "
                    f"loop gain {self.peak_gain:.3g} > 1 at ~{self.peak_frequency:.3g} rad/s "
                    f"(max |1 - P| = {self.gains[0]:.3g} against q/|a| = "
                    f"{self.thresholds[0]:.3g}): expect a growing oscillation of this pair")
        return (f"agents {i} and {m}: the reduced model of their compensator pair has loop "
                f"gain {self.peak_gain:.3g} < 1 (peak at ~{self.peak_frequency:.3g} rad/s)")


def _one_minus_p(w, k1, k2, tau, xi_q, c):
    """``1 - P(j w)`` of the reduced model of :func:`compensator_pair_resonance`."""
    s = 1j * w
    d = (s + k1 + 1.0) * (s + k2 + 1.0)
    return 1.0 - (s * tau / (1.0 + s * tau)) * d / (d + c * xi_q)


def compensator_pair_resonance(scenario, i: int, m: int, *,
                               sigma: float | None = None) -> PairResonance:
    """Reduced model of the step-1/step-2 compensator pair of two followers that read
    each other (R6 revised, ``docs/errata.md``).

    After ``T_s`` the step-1 loop of an order-2 follower is quasi-static; the command
    filter gives ``alphastar - alpha = -(s tau / (1 + s tau)) alpha`` and the
    compensators (eq. (17) and the last step's) are
    ``[eta_1; eta_2]' = [[-(k_1+1), xi q], [-c, -(k_2+1)]] [eta_1; eta_2]
    + [xi q (alphastar - alpha); 0]``, with ``c`` the eta coupling of the last step
    (1 as printed, ``xi q`` under the ``"r6"`` reading).  Eliminating them gives
    ``x_2 = alpha (1 - P(s))`` with
    ``P = (s tau / (1 + s tau)) (s+k_1+1)(s+k_2+1) / ((s+k_1+1)(s+k_2+1) + c xi q)``.
    Each follower's output follows its neighbour's through ``a / q`` (eq. (11)), so the
    pair is predicted to oscillate and grow when the loop gain
    ``max_w |(a_im/q_i)(1 - P_i)(a_mi/q_m)(1 - P_m)|`` exceeds 1 (a small-gain test of a
    frozen-time reduction: evidence, not proof).  Under ``"r6"`` ``c = xi q`` makes a
    resonator at ``w ~ xi q`` with quality ``xi q / (2 (k + 1))``, growing like
    ``1 / sigma``; with ``c = 1`` the resonance sits near ``sqrt(xi q)`` and is damped.

    Parameters
    ----------
    scenario : str, Path or Scenario
    i, m : int
        0-based followers with ``a_im != 0`` and ``a_mi != 0``, both of order 2.
    sigma : float, optional
        The funnel width at which ``xi = pi / (2 sigma)`` (``z = 0``) is taken; default
        ``sigma_inf``.

    Returns
    -------
    PairResonance

    Raises
    ------
    ScenarioError
        When the two followers do not read each other or are not of order 2.
    """
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    A = np.asarray(sc.graph.adjacency, dtype=float)
    if not (A[i, m] != 0 and A[m, i] != 0):
        raise ScenarioError("the reduced model needs two followers that read each other "
                            "(a_im != 0 and a_mi != 0)", field="graph.adjacency",
                            value=[int(i) + 1, int(m) + 1])
    for a in (i, m):
        if sc.agents[a].order != 2:
            raise ScenarioError("the reduced model is the one of order-2 followers",
                                field="agents.order", value=sc.agents[a].order)
    sig = float(sc.performance.sigma_inf) if sigma is None else float(sigma)
    xi = math.pi / (2.0 * sig)
    q = np.asarray(sc.graph.q, dtype=float)
    w = np.logspace(-1.0, 5.0, 60001)
    parts, cs, gains, ths = [], [], [], []
    for a, b in ((i, m), (m, i)):
        cp = sc.controller[a]
        xq = xi * q[a]
        c = xq if cp.last_step == "r6" else 1.0
        g = _one_minus_p(w, float(cp.k[0]), float(cp.k[1]), float(cp.tau[0]), xq, c)
        parts.append(g * A[a, b] / q[a])
        cs.append(float(c))
        gains.append(float(np.abs(g).max()))
        ths.append(float(q[a] / abs(A[a, b])))
    loop = np.abs(parts[0] * parts[1])
    k = int(np.argmax(loop))
    reading = sc.controller[i].last_step
    return PairResonance(agents=(int(i) + 1, int(m) + 1), last_step=reading,
                         coupling=tuple(cs), peak_gain=float(loop[k]),
                         peak_frequency=float(w[k]), gains=tuple(gains),
                         thresholds=tuple(ths))


def pair_resonances(sc: Scenario) -> list:
    """:func:`compensator_pair_resonance` of every reciprocal pair of order-2 followers."""
    A = np.asarray(sc.graph.adjacency, dtype=float)
    out = []
    for i in range(sc.n_agents):
        for m in range(i + 1, sc.n_agents):
            if (A[i, m] != 0 and A[m, i] != 0 and sc.agents[i].order == 2
                    and sc.agents[m].order == 2):
                out.append(compensator_pair_resonance(sc, i, m))
    return out


@dataclass(frozen=True)
class AgentDiagnosis:
    """The diagnosis of one follower.

    Attributes
    ----------
    agent : int
        1-based follower number.
    order : int
        ``n_i``.
    q : float
        ``q_i`` of eq. (11).
    u0 : float
        ``max_h |u_ih(0)|`` (eq. (33)).
    z0_ratio : float
        ``|z_i1(0)| / sigma(0)``: 1 or more is outside the funnel.
    xi_inf : float
        ``xi`` of eq. (15) at ``z = 0``, ``sigma = sigma_inf``: ``pi / (2 sigma_inf)``.
    fastest0 : complex
        Eigenvalue of largest modulus of the block's Jacobian at ``t = 0`` [1/s].
    limit0 : float
        Explicit Euler-Maruyama stability limit of the block at ``t = 0`` [s].
    growing0 : float
        Largest real part among the block's modes at ``t = 0`` [1/s].
    fastest_late, limit_late : complex, float or None
        The same after the short run past ``T_s`` (None when not run).
    manifold_gap : float
        ``max_j |x_i,j+1(0) - alphastar_ij(0)|`` (0 on the virtual-control manifold).
    """

    agent: int
    order: int
    q: float
    u0: float
    z0_ratio: float
    xi_inf: float
    fastest0: complex
    limit0: float
    growing0: float
    fastest_late: complex | None = None
    limit_late: float | None = None
    manifold_gap: float = 0.0


@dataclass(frozen=True)
class Diagnosis:
    """The diagnosis of a scenario (see :func:`diagnose`).

    Attributes
    ----------
    scenario : str
        Its name.
    dt, method : float, str
        The scenario's step [s] and scheme.
    agents : tuple of AgentDiagnosis
    network_fastest0 : complex or None
        Fastest mode of the whole network's Jacobian at ``t = 0`` (None when the
        network is too large for a dense Jacobian).
    network_limit0 : float or None
        Its explicit Euler-Maruyama limit [s].
    late_time : float or None
        Time of the late Jacobian [s] (None when the short run was not made).
    late_note : str
        Why the short run was skipped or how it ended.
    coupling0, coupling_run : tuple of CouplingMode
        Growing modes made by the coupling between followers (:func:`coupling_modes`)
        at ``t = 0``, and at 8 samples of the short run spread evenly up to
        ``late_time`` (fastest first; empty when none, or when the network is too
        large for a dense Jacobian).  A run that fails is sampled before it fails.
    recommendations : tuple of str
        One line each: what to do and why.
    pairs : tuple of PairResonance
        The reduced model of every reciprocal pair of order-2 followers
        (:func:`compensator_pair_resonance`, at ``sigma_inf``).
    """

    scenario: str
    dt: float
    method: str
    agents: tuple
    network_fastest0: complex | None
    network_limit0: float | None
    late_time: float | None = None
    late_note: str = ""
    coupling0: tuple = field(default_factory=tuple)
    coupling_run: tuple = field(default_factory=tuple)
    recommendations: tuple = field(default_factory=tuple)
    pairs: tuple = field(default_factory=tuple)


def _state_at(ds, sc: Scenario, k: int, path: int = 0) -> np.ndarray:
    """Rebuild the state vector of path (position) `path` at record ``k`` of a result."""
    from fuzzybct.controller import block_layout

    boff = _block_offsets(sc)
    s = np.empty(boff[-1])
    p = int(path)
    for i, a in enumerate(sc.agents):
        n = a.order
        lay = block_layout(n)
        blk = np.empty(3 * n + 2)
        blk[lay["x"]] = ds["x"].values[p, k, i, :n]
        blk[lay["alpha_star"]] = ds["alpha_star"].values[p, k, i, :n - 1]
        blk[lay["eta"]] = ds["eta"].values[p, k, i, :n]
        blk[lay["theta_hat"]] = ds["theta_hat"].values[p, k, i]
        blk[lay["vartheta_hat"]] = ds["vartheta_hat"].values[p, k, i]
        blk[lay["phi_hat"]] = ds["phi_hat"].values[p, k, i]
        s[boff[i]:boff[i + 1]] = blk
    return s


def _fastest(eigs) -> complex:
    eigs = np.asarray(eigs, dtype=complex)
    return complex(eigs[np.argmax(np.abs(eigs))])


def _round_down(h: float) -> float:
    """``h`` rounded down to one significant digit (a step to print)."""
    if not math.isfinite(h) or h <= 0:
        return h
    e = math.floor(math.log10(h))
    return math.floor(h / 10 ** e) * 10 ** e


def diagnose(scenario, *, after_settling: bool = True, max_steps: int = 2_000_000,
             max_dense: int = 400) -> Diagnosis:
    """Diagnose stiffness and feasibility of a scenario.

    Parameters
    ----------
    scenario : str, Path or Scenario
        A built-in name, a TOML file or a loaded scenario.
    after_settling : bool
        Also make a short noise-free run to ``min(T_s + 0.25, horizon)`` and take the
        Jacobian at its last finite sample: explicit Euler-Maruyama at a stable step,
        or, when that would need more than `max_steps` steps, the adaptive
        trapezoidal rule (rtol 1e-3; the run and how it ended are in ``late_note``).
    max_steps : int
        Step budget of the explicit run.
    max_dense : int
        Largest ``n_state`` for which the whole network's Jacobian is formed.

    Returns
    -------
    Diagnosis
    """
    from fuzzybct.integrators import METHODS
    from fuzzybct.simulation import closed_loop_rhs, initial_state

    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    smooth = _without_sign_terms(sc)
    s0 = initial_state(sc)
    boff = _block_offsets(sc)
    rhs0 = closed_loop_rhs(sc, s0, 0.0)
    z0 = np.abs(initial_consensus_error(sc))
    sigma0 = float(sc.performance(0.0))
    xi_inf = math.pi / (2.0 * float(sc.performance.sigma_inf))
    q = np.asarray(sc.graph.q, dtype=float)
    u0 = np.abs(np.asarray(rhs0["u"], dtype=float))
    act = np.concatenate([[0], np.cumsum([a.n_actuators for a in sc.agents])]).astype(int)

    blocks0 = []
    for i in range(sc.n_agents):
        if rhs0["status"] == 1:
            blocks0.append(None)
            continue
        blocks0.append(np.linalg.eigvals(_jacobian(smooth, s0, 0.0, i)))
    net_fast = net_lim = None
    coupling0 = coupling_run = ()
    if rhs0["status"] != 1 and boff[-1] <= max_dense:
        J0 = _jacobian(smooth, s0, 0.0, None)
        eig = np.linalg.eigvals(J0)
        net_fast, net_lim = _fastest(eig), explicit_stability_limit(eig)
        coupling0 = tuple(_coupling_modes(smooth, s0, 0.0, 2.0, 0.1, J=J0))

    # ---- the short run past T_s (noise off, explicit EM at a stable step)
    late_eigs = [None] * sc.n_agents
    late_time = None
    late_note = "not requested"
    ts = sc.performance.settling_time
    if after_settling and rhs0["status"] != 1:
        lim = min([explicit_stability_limit(e) for e in blocks0 if e is not None]
                  + ([net_lim] if net_lim is not None else []))
        t_end = min((float(ts) if ts else 0.0) + 0.25, sc.horizon)
        h = min(sc.dt, 0.5 * lim)
        n = int(math.ceil(t_end / h))
        ds, how = _short_run(sc, t_end, n, h, max_steps)
        ok = np.isfinite(ds["z"].values[0]).all(axis=-1)
        k = int(np.nonzero(ok)[0][-1]) if ok.any() else 0
        late_time = float(ds["time"].values[k])
        stop = [f"{what} at {float(ds[var][0]):.4g} s" for var, what in (
            ("funnel_exit_time", "left the funnel"), ("diverged_time", "diverged"),
            ("step_underflow_time", "step underflow")) if var in ds
            and np.isfinite(ds[var][0])]
        stop = " and ".join(stop)
        late_note = f"{how} to t = {late_time:.4g} s" + (f" ({stop})" if stop else "")
        s_late = _state_at(ds, sc, k)
        if closed_loop_rhs(sc, s_late, late_time)["status"] != 1:
            for i in range(sc.n_agents):
                late_eigs[i] = np.linalg.eigvals(_jacobian(smooth, s_late, late_time, i))
        if boff[-1] <= max_dense:
            coupling_run = tuple(coupling_modes_along(sc, ds))

    agents = []
    for i, a in enumerate(sc.agents):
        e0 = blocks0[i]
        gap = 0.0
        for j in range(1, a.order):
            gap = max(gap, abs(s0[boff[i] + j] - s0[boff[i] + a.order + j - 1]))
        agents.append(AgentDiagnosis(
            agent=i + 1, order=a.order, q=float(q[i]),
            u0=float(u0[act[i]:act[i + 1]].max()) if act[i + 1] > act[i] else 0.0,
            z0_ratio=float(z0[i] / sigma0), xi_inf=xi_inf,
            fastest0=_fastest(e0) if e0 is not None else complex(math.nan),
            limit0=explicit_stability_limit(e0) if e0 is not None else math.nan,
            growing0=float(np.max(e0.real)) if e0 is not None else math.nan,
            fastest_late=_fastest(late_eigs[i]) if late_eigs[i] is not None else None,
            limit_late=(explicit_stability_limit(late_eigs[i])
                        if late_eigs[i] is not None else None),
            manifold_gap=float(gap)))
    recs = _recommend(sc, agents, net_lim, net_fast, METHODS)
    pairs = tuple(pair_resonances(sc))
    for pr in pairs:
        if pr.resonates:
            recs.append(pr.describe())
    slow = [cm for cm in coupling0 + coupling_run if cm.eigenvalue.real < COUPLING_RATE_WARN]
    if slow and not any(cm.eigenvalue.real >= COUPLING_RATE_WARN
                        for cm in coupling0 + coupling_run):
        top = max(slow, key=lambda cm: cm.eigenvalue.real)
        recs.append(f"the network has coupling modes up to {top.eigenvalue.real:.3g} 1/s "
                    f"(agents {', '.join(str(a) for a in top.agents)} at t = {top.time:.4g} s), "
                    f"slower than the {COUPLING_RATE_WARN:g} 1/s from which they are flagged: "
                    f"confirm with a run over the horizon")
    for cm, seen in _persistent_coupling(coupling0, coupling_run):
        why = [pr for pr in pairs if pr.resonates and set(pr.agents) <= set(cm.agents)]
        mech = (f" (the reduced model names the mechanism: agents {why[0].agents[0]} and "
                f"{why[0].agents[1]}'s compensator pair resonates at "
                f"~{why[0].peak_frequency:.3g} rad/s"
                + (", the r6 reading" if why[0].last_step == "r6" else "") + ")"
                if why else "")
        recs.append(f"{cm.describe()}{seen}{mech}; expect an oscillation of agents "
                    f"{', '.join(str(a) for a in cm.agents)} that grows at about that rate "
                    f"whatever the integrator: "
                    + ("use controller.last_step = 'printed', or " if any(
                        sc.controller[a - 1].last_step == "r6" for a in cm.agents) else "")
                    + "weaken those edges or retune those agents ('fuzzybct tune'), and "
                      "confirm with a run")
    return Diagnosis(scenario=sc.name, dt=float(sc.dt), method=sc.method, agents=tuple(agents),
                     network_fastest0=net_fast, network_limit0=net_lim, late_time=late_time,
                     late_note=late_note, coupling0=coupling0, coupling_run=coupling_run,
                     recommendations=tuple(recs), pairs=pairs)


def coupling_modes_along(scenario, ds, *, samples: int = _RUN_SAMPLES) -> list:
    """The coupling modes of path 0 of a result at `samples` records spread evenly up to
    its last finite one (so a run that failed is sampled before it failed).

    Parameters
    ----------
    scenario : str, Path or Scenario
        The scenario the result was simulated from.
    ds : xarray.Dataset
        A result of :func:`fuzzybct.simulation.simulate` (path 0 is used).
    samples : int
        How many records to look at.

    Returns
    -------
    list of CouplingMode
        Fastest growing first (:func:`coupling_modes` at each sample).
    """
    from fuzzybct.simulation import closed_loop_rhs

    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    ok = np.isfinite(ds["z"].values[0]).all(axis=-1)
    k = int(np.nonzero(ok)[0][-1]) if ok.any() else 0
    if k == 0:
        return []
    smooth = _without_sign_terms(sc)
    found = []
    for kk in sorted({max(1, round(k * j / samples)) for j in range(1, samples + 1)}):
        tk = float(ds["time"].values[kk])
        sk = _state_at(ds, sc, kk)
        if closed_loop_rhs(sc, sk, tk)["status"] == 1:
            continue
        try:
            found += _coupling_modes(smooth, sk, tk, 2.0, 0.1)
        except ScenarioError:  # a difference step leaves the funnel: no Jacobian there
            continue
    return sorted(found, key=lambda c: -c.eigenvalue.real)


def stiffness_along(scenario, ds, *, path: int = 0, start: float | None = None,
                    stop: float | None = None):
    """The drift's fastest mode and explicit Euler-Maruyama's stability limit at every
    record of one path of a result: what tells an explicit run's divergence from the
    loop's own failure.

    Run the path with an implicit method (A-stable: it follows the loop through modes
    far faster than its step), then read the explicit limit along that trajectory.  An
    explicit run of the same Brownian path that diverges where this limit has fallen
    below its step diverged by its own instability; one that diverges where the limit is
    far above its step, or at the same time whatever its step, is the loop's failure
    (``docs/results/noise_numerical.md``, "Printed noise: the loop's failure told from
    the integrator's").  The Jacobian is that of :func:`drift_jacobian` (the whole
    network, central differences, the ``sgn`` terms left out).

    Parameters
    ----------
    scenario : str, Path or Scenario
        The scenario the result was simulated from (its own ``noise_scale`` does not
        enter: the drift has none).
    ds : xarray.Dataset
        A result of :func:`fuzzybct.simulation.simulate`.
    path : int
        Position of the path along the ``path`` dimension (not its label).
    start, stop : float, optional
        Only the records with ``start <= time <= stop`` [s] (default: all).

    Returns
    -------
    xarray.Dataset
        Over the selected records (``time``): ``fastest_real``, ``fastest_imag``
        (the eigenvalue of largest modulus [1/s]), ``explicit_limit`` (the largest
        step for which explicit Euler is stable on every decaying mode [s],
        :func:`explicit_stability_limit`), ``max_growth_rate`` (the largest real part
        [1/s]: a positive one is a locally growing mode), ``max_abs_u`` and
        ``max_z_over_sigma`` (over the agents).  NaN at records whose state is not
        finite or where a difference step leaves the funnel.

    Raises
    ------
    ScenarioError
        When `path` is outside the result or `start` > `stop`.
    """
    import xarray as xr

    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    npaths = int(ds.sizes["path"])
    p = int(path)
    if not 0 <= p < npaths:
        raise ScenarioError(f"path = {path}: the result has {npaths} path(s) "
                            f"(positions 0 .. {npaths - 1})")
    if start is not None and stop is not None and start > stop:
        raise ScenarioError(f"start = {start} > stop = {stop}: no record can lie between")
    t = ds["time"].values
    sel = np.ones(t.shape, bool)
    if start is not None:
        sel &= t >= start
    if stop is not None:
        sel &= t <= stop
    ks = np.nonzero(sel)[0]
    out = {name: np.full(ks.size, np.nan) for name in
           ("fastest_real", "fastest_imag", "explicit_limit", "max_growth_rate",
            "max_abs_u", "max_z_over_sigma")}
    smooth = _without_sign_terms(sc)
    sig = np.broadcast_to(ds["sigma"].values, t.shape)
    for j, k in enumerate(ks):
        s = _state_at(ds, sc, int(k), p)
        if not np.all(np.isfinite(s)):
            continue
        out["max_abs_u"][j] = float(np.max(np.abs(ds["u"].values[p, k])))
        out["max_z_over_sigma"][j] = float(np.max(np.abs(ds["z"].values[p, k])) / sig[k])
        try:
            lam = np.linalg.eigvals(_jacobian(smooth, s, float(t[k]), None))
        except ScenarioError:  # a difference step leaves the funnel: no Jacobian there
            continue
        f = _fastest(lam)
        out["fastest_real"][j] = f.real
        out["fastest_imag"][j] = f.imag
        out["explicit_limit"][j] = explicit_stability_limit(lam)
        out["max_growth_rate"][j] = float(np.max(lam.real))
    units = {"fastest_real": "1/s", "fastest_imag": "1/s", "explicit_limit": "s",
             "max_growth_rate": "1/s", "max_abs_u": "", "max_z_over_sigma": "1"}
    res = xr.Dataset({k: ("time", v, {"units": units[k]}) for k, v in out.items()},
                     coords={"time": t[ks]})
    # the path's index among its seed's paths (a run with first_path = a labels its
    # paths 0, 1, ... and records a)
    res.attrs.update(scenario=sc.name, path=int(ds["path"].values[p])
                     + int(ds.attrs.get("first_path", 0)),
                     jacobian="whole network, central differences, sgn terms left out")
    return res


def _persistent_coupling(at0, run):
    """The coupling modes worth a recommendation: the fastest at ``t = 0`` if it grows
    at :data:`COUPLING_RATE_WARN` or more, and per set of carrying followers the fastest
    of the run that does, with the number of the run's samples that show one."""
    out = []
    if at0 and at0[0].eigenvalue.real >= COUPLING_RATE_WARN:
        out.append((at0[0], ""))
    groups: dict = {}
    for cm in run:  # fastest first
        if cm.eigenvalue.real >= COUPLING_RATE_WARN:
            groups.setdefault(cm.agents, []).append(cm)
    for agents, modes in groups.items():
        times = {m.time for m in modes}
        out.append((modes[0], f" (such a mode at {len(times)} of the run's "
                              f"{_RUN_SAMPLES} samples)"))
    return out


def _short_run(sc: Scenario, t_end: float, n: int, h: float, max_steps: int):
    """The noise-free run of :func:`diagnose` to `t_end`: explicit EM in `n` steps of
    about `h`, or the adaptive trapezoidal rule when `n` exceeds `max_steps`."""
    from fuzzybct._preflight import PreflightWarning
    from fuzzybct.simulation import simulate

    with warnings.catch_warnings():
        # the run ends at T_s + 0.25: say nothing of faults that start after it
        warnings.simplefilter("ignore", PreflightWarning)
        if n <= max_steps:
            h = t_end / n
            rec = max(1, n // 50)
            ds = simulate(sc, paths=1, dt=h, horizon=n * h, noise_scale=0.0,
                          method="euler-maruyama", record_every=rec * h, progress=False)
            return ds, f"noise-free explicit EM at dt = {h:.3g} s"
        nrec = 64  # explicit EM is out of budget: the adaptive trapezoidal rule
        ds = simulate(sc, paths=1, dt=t_end / (nrec * 64), horizon=t_end, noise_scale=0.0,
                      method="trapezoidal", adaptive=True, rtol=1e-3,
                      record_every=t_end / nrec, progress=False)
        return ds, (f"noise-free adaptive trapezoidal rule, rtol 1e-3 (explicit EM would "
                    f"need {n:.3g} steps at the stable step {h:.2g} s)")


def _recommend(sc: Scenario, agents, net_lim, net_fast, methods) -> list[str]:
    """One line per finding: what to do, and why."""
    recs = []
    from fuzzybct.integrators import IMPLICIT_METHODS

    stiff = [m for m in methods if m in IMPLICIT_METHODS]
    for a in agents:
        if a.z0_ratio > 0.9:  # (>= 1 is refused when the scenario is loaded)
            recs.append(f"agent {a.agent}: starts near the funnel edge (|z_i1(0)| / sigma(0) = "
                        f"{a.z0_ratio:.3g}): xi(0) is large, expect a stiff start")
        if a.order >= 3 and a.manifold_gap > 1.0:
            recs.append(f"agent {a.agent}: consider a start on the virtual-control manifold "
                        f"(fuzzybct.simulation.on_manifold; it changes x_i2(0)..x_in(0)): "
                        f"x_i,j+1(0) is {a.manifold_gap:.3g} away from alphastar_ij(0), and "
                        f"the cubic and quartic adaptive laws of eq. (34) amplify zbar_in(0)")
        if a.growing0 > 0:
            recs.append(f"agent {a.agent}: the frozen-time linearisation at t = 0 has a "
                        f"growing mode (Re lambda = {a.growing0:.3g} 1/s, e-folding "
                        f"{1.0 / a.growing0:.2g} s): the start is locally unstable, an "
                        f"accurate scheme reproduces that growth")
    cands = [(a.limit0, a.fastest0, f"agent {a.agent}") for a in agents
             if math.isfinite(a.limit0)]
    if net_lim is not None and math.isfinite(net_lim):
        cands.append((net_lim, net_fast, "the network"))
    if cands:
        lim, lam, where = min(cands, key=lambda c: c[0])
        if sc.dt > lim:
            rate = em_growth_rate(lam, sc.dt)
            alt = (f", or an implicit method solved to convergence ({', '.join(stiff)})"
                   if stiff else "")
            ts = float(sc.performance.settling_time or sc.horizon)
            if rate * min(ts, sc.horizon) < 1.0:
                recs.append(f"explicit EM at dt = {sc.dt:.3g} s is weakly unstable at t = 0 "
                            f"({where}: limit {lim:.2g} s, growth {rate:.2g} 1/s, less than one "
                            f"e-folding over T_s): acceptable if that mode is transient; "
                            f"confirm with 'fuzzybct study convergence' or use "
                            f"dt <= {_round_down(0.5 * lim):.1g} s")
            else:
                recs.append(f"explicit EM: use dt <= {_round_down(0.5 * lim):.1g} s at the "
                            f"start{alt}: the explicit stability limit at t = 0 is {lim:.2g} s "
                            f"({where}), below the scenario's dt = {sc.dt:.3g} s (EM growth "
                            f"{rate:.2g} 1/s there)")
        else:
            recs.append(f"explicit EM at dt = {sc.dt:.3g} s is linearly stable at t = 0 "
                        f"(limit {lim:.2g} s, {where}); confirm the step with "
                        f"'fuzzybct study convergence'")
    late = [a.limit_late for a in agents if a.limit_late is not None]
    if late and min(late) < sc.dt:
        recs.append(f"after T_s the explicit limit falls to {min(late):.2g} s, below "
                    f"dt = {sc.dt:.3g} s: the loop stiffens as the funnel narrows")
    return recs
