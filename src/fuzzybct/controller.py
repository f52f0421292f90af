"""The fuzzy adaptive fault-tolerant controller of Section IV (eqs. (11)-(34)).

One follower's controller is a chain of ``n_i`` backstepping steps (R6-R10):

* step 1 works on the transformed error ``zeta_1 = e*`` (eqs. (12), (16)) and
  gives the virtual control ``alpha_1`` (eq. (22)) and compensator ``eta_1``
  (eq. (17));
* steps ``2 .. n-1`` give ``alpha_j`` (eqs. (26), (28), R7) and ``eta_j``
  (eq. (23), R9);
* step ``n`` gives the intermediate control ``ubar`` (eq. (31)), the law
  ``u_ih = sgn(l_ih) alphabar`` (eq. (33)) and the compensator ``eta_n``;
* three adaptive parameters per agent, whatever its order (eq. (34),
  Remark 3): ``Thetahat``, ``varthetahat``, ``phihat``;
* command filters ``tau alphastar' + alphastar = alpha`` (R10).

The coupling factor into step ``j`` is ``c_2 = xi q`` and ``c_j = 1`` for
``j >= 3``, with ``kappa_j = (27/256) c_j^4`` (R6).  When step 2 is the last one
(``n = 2``) its eta coupling is the printed ``1`` of eq. (31) and of the step-``n``
compensator, and ``kappa_2`` stays ``(27/256) (xi q)^4`` (R6 revised); the options
``controller.last_step = "r6"`` (eta coupling ``xi q``) and
``controller.last_step_kappa = "printed"`` (``kappa = 27/256``) keep the other readings.

Everything here is numba-compiled scalar code: the functions below are the
building blocks of :func:`_make_agent_rhs`, which assembles one follower's
closed-loop right-hand side for the simulation kernel.  What a controller may
use is exactly what its arguments are: its own state, its neighbours' states,
``y_r`` and ``ydot_r``, ``sigma`` and ``sigmadot``, and the signs of ``l_ih``.

Per-agent state block
---------------------
The simulation keeps, for follower ``i`` of order ``n``, the block::

    [x_1 .. x_n | alphastar_1 .. alphastar_{n-1} | eta_1 .. eta_n | Thetahat, varthetahat, phihat]

of length ``3 n + 2`` (see :func:`block_layout`).
"""

from __future__ import annotations

import math

import numba
import fuzzybct._numba_cache  # noqa: F401,E402 - before any cached function (stamps)
import numpy as np

from fuzzybct._kernel.fastmath import _fma
from fuzzybct.fuzzy import basis_norm_sq_from_sums

__all__ = [
    "block_layout",
    "error_transformation",
    "virtual_control_first",
    "virtual_control_middle",
    "intermediate_control",
    "fault_tolerant_law",
    "compensator_first",
    "compensator_middle",
    "compensator_last",
    "command_filter",
    "adaptive_laws",
    "young_weights",
]

KAPPA = 27.0 / 256.0  # 3^3 / 4^4 of Young's inequality (Lemma 6)


def block_layout(order: int) -> dict[str, slice]:
    """Slices of one follower's state block (see the module docstring).

    Parameters
    ----------
    order : int
        ``n_i >= 2``.

    Returns
    -------
    dict
        ``{"x", "alpha_star", "eta", "theta_hat", "vartheta_hat", "phi_hat"}``
        to slices (the last three of length 1).
    """
    n = order
    return {"x": slice(0, n), "alpha_star": slice(n, 2 * n - 1),
            "eta": slice(2 * n - 1, 3 * n - 1), "theta_hat": slice(3 * n - 1, 3 * n),
            "vartheta_hat": slice(3 * n, 3 * n + 1), "phi_hat": slice(3 * n + 1, 3 * n + 2)}


@numba.njit(cache=True, error_model="numpy", inline="always")
def _agent_consensus_error(q_i, y_i, sum_ay, b_i, y_r):
    """Eq. (11): ``z_i1 = q_i y_i - sum_m a_im y_m - b_i y_r`` (R3) of one agent, in the
    lane loop (the vectorised form is :func:`fuzzybct.graph.consensus_error`).

    Parameters
    ----------
    q_i : float
        ``sum_m |a_im| + |b_i|``.
    y_i : float
        Own output.
    sum_ay : float
        ``sum_m a_im y_m`` over the neighbours (signed weights).
    b_i : float
        Signed leader weight.
    y_r : float
        Leader output.

    Returns
    -------
    float
    """
    return q_i * y_i - sum_ay - b_i * y_r


@numba.njit(cache=True, error_model="numpy", inline="always")
def error_transformation(mu):
    """Eqs. (12), (15), R4: from ``mu = z / sigma`` to ``e*`` and ``xi sigma``.

    Parameters
    ----------
    mu : float
        ``z_i1 / sigma``, ``|mu| < 1``; note ``(2/pi) arctan(e*) = mu``.

    Returns
    -------
    e_star : float
        ``tan(pi mu / 2)``.
    xi_sigma : float
        ``xi sigma = pi (1 + e*^2) / 2`` (divide by sigma for ``xi`` of eq. (15)).
    """
    e = math.tan(0.5 * math.pi * mu)
    return e, 0.5 * math.pi * (1.0 + e * e)


@numba.njit(cache=True, error_model="numpy", inline="always")
def virtual_control_first(zeta1, zbar1, xi, q, b, ydot_r, mu, dsigma, k1, w1, w2, w3, w4,
                          theta_hat, n11, n12):
    """Eq. (22): the first virtual control ``alpha_i1``.

    Parameters
    ----------
    zeta1, zbar1 : float
        ``zeta_i1 = e*`` and ``zbar_i1 = zeta_i1 - eta_i1``.
    xi, q, b : float
        ``xi_i`` (eq. (15)), ``q_i``, ``b_i``.
    ydot_r, mu, dsigma : float
        Leader derivative, ``(2/pi) arctan(e*)`` and ``sigmadot``.
    k1 : float
        ``k_i1``.
    w1, w2, w3, w4 : float
        Young's-inequality weights of eqs. (19)-(20), precomputed from the
        design parameters (see :func:`young_weights`):
        ``(3/4) eps_i11^(4/3)``, ``(3/4) eps_i12^(4/3)``, ``(3/4) eps_i13^2``,
        ``(3/4) eps_i14^2``.
    theta_hat : float
        ``Thetahat_i``.
    n11, n12 : float
        ``||Phi_i11||^(4/3)`` and ``||Phi_i12||^2``.

    Returns
    -------
    alpha1 : float
    delta1 : float
        ``Delta_i1 / delta_i`` (the step's share of the adaptive law (34)).
    """
    xi13 = np.cbrt(xi)
    xi3 = xi * xi * xi
    inner = (b * ydot_r + mu * dsigma
             - w1 * zbar1 * xi13 * theta_hat * n11
             - w3 * zbar1 * xi3 * theta_hat * n12
             - 0.75 * zbar1 * xi13
             - w2 * zbar1 * xi13
             - w4 * zbar1 * xi3)
    alpha = -(k1 + 1.0) / (xi * q) * zeta1 + inner / q
    z4 = zbar1 * zbar1 * zbar1 * zbar1
    delta1 = w1 * z4 * xi * xi13 * n11 + w3 * z4 * xi3 * xi * n12
    return alpha, delta1


@numba.njit(cache=True, error_model="numpy", inline="always")
def virtual_control_middle(zeta, zbar, astar_dot_prev, eta_prev, c, k, w1, w2, w3, w4,
                           theta_hat, n1, n2):
    """Eqs. (26) (step 2) and (28) (steps 3 .. n-1), in the form of R7.

    ``alpha_j = -(k_j+1) zeta_j + alphastar'_{j-1} - (3/4) eps_j1^(4/3) zbar Thetahat N_j1
    - (3/4) eps_j3^2 zbar Thetahat N_j2 - (3/4) eps_j2^(4/3) zbar - (3/4) eps_j4^2 zbar
    - (3/4) zbar - kappa_j zbar - c_j eta_{j-1}``.

    Parameters
    ----------
    zeta, zbar : float
        ``zeta_ij = x_ij - alphastar_i(j-1)`` and ``zbar_ij = zeta_ij - eta_ij``.
    astar_dot_prev : float
        ``alphastar'_{j-1}`` from the command filter (R10).
    eta_prev : float
        ``eta_{j-1}``.
    c : float
        Coupling factor ``c_j`` (R6).
    k : float
        ``k_ij``.
    w1, w2, w3, w4 : float
        ``(3/4) eps_ij1^(4/3)``, ``(3/4) eps_ij2^(4/3)``, ``(3/4) eps_ij3^2``,
        ``(3/4) eps_ij4^2`` (:func:`young_weights`).
    theta_hat, n1, n2 : float
        ``Thetahat_i``, ``||Phi_ij1||^(4/3)``, ``||Phi_ij2||^2``.

    Returns
    -------
    alpha : float
    delta_j : float
        ``Delta`` share of this step divided by ``delta_i``.
    """
    kappa = KAPPA * c * c * c * c
    alpha = (-(k + 1.0) * zeta + astar_dot_prev
             - w1 * zbar * theta_hat * n1
             - w3 * zbar * theta_hat * n2
             - w2 * zbar - w4 * zbar - 0.75 * zbar
             - kappa * zbar - c * eta_prev)
    z4 = zbar * zbar * zbar * zbar
    return alpha, w1 * z4 * n1 + w3 * z4 * n2


@numba.njit(cache=True, error_model="numpy", inline="always")
def intermediate_control(zeta, zbar, astar_dot_prev, eta_prev, c, c_kappa, k, w1, w2, w3,
                         w4, theta_hat, vartheta_hat, eps_tanh, n1, n2):
    """Eq. (31): the intermediate control ``ubar_i`` (with ``kappa_n``, ``c_n``, R8).

    Parameters
    ----------
    zeta, zbar : float
        ``zeta_in`` and ``zbar_in``.
    astar_dot_prev, eta_prev : float
        ``alphastar'_{n-1}`` and ``eta_{n-1}``.
    c : float
        The eta coupling ``c_n`` of ``+ c_n eta_{n-1}`` (eq. (31) prints 1; R6 revised).
    c_kappa : float
        ``kappa_n = (27/256) c_kappa^4`` (eq. (26): ``xi q`` when step 2 is the last, R6).
    k : float
        ``k_in``.
    w1, w2, w3, w4 : float
        ``(3/4) eps_in1^(4/3)``, ``(3/4) eps_in2^(4/3)``, ``(3/4) eps_in3^2``,
        ``(3/4) eps_in4^2`` (:func:`young_weights`).
    theta_hat, vartheta_hat : float
        Adaptive estimates.
    eps_tanh : float
        ``epsilon_i``.
    n1, n2 : float
        ``||Phi_in1||^(4/3)``, ``||Phi_in2||^2``.

    Returns
    -------
    ubar : float
    tanh_term : float
        ``tanh(zbar^3 / epsilon_i)``.
    delta_n : float
        ``Delta`` share of the last step divided by ``delta_i``.
    """
    kappa = KAPPA * c_kappa * c_kappa * c_kappa * c_kappa
    zb3 = zbar * zbar * zbar
    th = math.tanh(zb3 / eps_tanh)
    ubar = ((k + 1.0) * zeta + w1 * zbar * theta_hat * n1 + w2 * zbar
            + w3 * zbar * theta_hat * n2 + w4 * zbar
            + kappa * zbar - astar_dot_prev + c * eta_prev + vartheta_hat * th)
    z4 = zb3 * zbar
    return ubar, th, w1 * z4 * n1 + w3 * z4 * n2


@numba.njit(cache=True, error_model="numpy", inline="always")
def fault_tolerant_law(zbar, phi_hat, ubar, eps_u):
    """Eq. (33): ``alphabar = -zbar^3 phihat^2 ubar^2 / sqrt(zbar^6 phihat^2 ubar^2 + eps^2)``.

    The actuator command is ``u_ih = sgn(l_ih) alphabar``.

    Parameters
    ----------
    zbar, phi_hat, ubar, eps_u : float

    Returns
    -------
    float
        ``alphabar_in``.
    """
    zb3 = zbar * zbar * zbar
    pu2 = phi_hat * phi_hat * ubar * ubar
    return -zb3 * pu2 / math.sqrt(zb3 * zb3 * pu2 + eps_u * eps_u)


@numba.njit(cache=True, error_model="numpy", inline="always")
def _sgn(v):
    return 1.0 if v > 0.0 else (-1.0 if v < 0.0 else 0.0)


@numba.njit(cache=True, error_model="numpy", inline="always")
def compensator_first(eta1, eta2, astar1, alpha1, xi_q, k1, lam1):
    """Eq. (17): ``eta_1' = -(k_1+1) eta_1 + xi q (alphastar_1 - alpha_1) + xi q eta_2
    - lambda_1 xi q sgn(eta_1)``."""
    return (-(k1 + 1.0) * eta1 + xi_q * (astar1 - alpha1) + xi_q * eta2
            - lam1 * xi_q * _sgn(eta1))


@numba.njit(cache=True, error_model="numpy", inline="always")
def compensator_middle(eta, eta_prev, eta_next, astar, alpha, c, k, lam):
    """Eq. (23) and its step-``o`` form (R9): ``eta_j' = -(k_j+1) eta_j +
    (alphastar_j - alpha_j) - c_j eta_{j-1} + eta_{j+1} - lambda_j sgn(eta_j)``."""
    return -(k + 1.0) * eta + (astar - alpha) - c * eta_prev + eta_next - lam * _sgn(eta)


@numba.njit(cache=True, error_model="numpy", inline="always")
def compensator_last(eta, eta_prev, c, k, lam):
    """Step ``n`` compensator (R9): ``eta_n' = -(k_n+1) eta_n - c_n eta_{n-1}
    - lambda_n sgn(eta_n)``."""
    return -(k + 1.0) * eta - c * eta_prev - lam * _sgn(eta)


@numba.njit(cache=True, error_model="numpy", inline="always")
def command_filter(alpha, astar, tau):
    """R10: first-order command filter ``tau alphastar' + alphastar = alpha``; returns
    ``alphastar'`` (used by the next step, no numerical differentiation)."""
    return (alpha - astar) / tau


@numba.njit(cache=True, error_model="numpy", inline="always")
def adaptive_laws(delta_sum, zbar_n, ubar, tanh_term, theta_hat, vartheta_hat, phi_hat,
                  delta, delta_bar, gamma, gamma_bar, psi, psi_bar):
    """Eq. (34): the three adaptive laws.

    ``Thetahat' = Delta_n - deltabar Thetahat`` with ``Delta_n = delta * delta_sum``,
    ``varthetahat' = Gamma zbar^3 tanh(zbar^3/eps) - Gammabar varthetahat``,
    ``phihat' = Psi zbar^3 ubar - Psibar phihat``.

    Returns
    -------
    tuple of float
        The three derivatives.
    """
    zb3 = zbar_n * zbar_n * zbar_n
    return (delta * delta_sum - delta_bar * theta_hat,
            gamma * zb3 * tanh_term - gamma_bar * vartheta_hat,
            psi * zb3 * ubar - psi_bar * phi_hat)


def young_weights(eps):
    """Young's-inequality weights ``[(3/4) e1^(4/3), (3/4) e2^(4/3), (3/4) e3^2, (3/4) e4^2]``.

    Parameters
    ----------
    eps : array_like, shape (..., 4)
        ``varepsilon_ij1 .. varepsilon_ij4`` of eqs. (19)-(20).

    Returns
    -------
    ndarray, shape (..., 4)
    """
    e = np.asarray(eps, dtype=float)
    return 0.75 * np.stack([e[..., 0] ** (4.0 / 3.0), e[..., 1] ** (4.0 / 3.0),
                            e[..., 2] ** 2, e[..., 3] ** 2], axis=-1)


@numba.njit(cache=True, error_model="numpy", inline="always")
def halfgrid_norm_sq(g, krow, hs):
    """``||Phi||^2`` of eq. (8) for centres on a half-integer grid, with no ``exp``.

    With one centre per rule in every dimension the basis depends on the input
    only through ``S1 = sum_j x_j`` (the ``S2`` part cancels, see
    :mod:`fuzzybct.fuzzy`).  For centres ``c_r = h_r / 2`` with integer
    ``|h_r| <= 4`` the rule weights factor as ``G^(h_r) K_r`` with
    ``G = exp(S1 / (2 w^2))`` (one ``exp``, shared by every basis on the same
    input) and ``K_r = exp(-d c_r^2 / (2 w^2))`` (a table per input dimension ``d``).
    So ``sum_r K_r G^(h_r) = G^-4 P(G)`` and ``sum_r K_r^2 G^(2 h_r) = G^-8 Q(G^2)``
    with the degree-8 polynomials ``P_j = sum_{h_r = j - 4} K_r``,
    ``Q_j = sum_{h_r = j - 4} K_r^2``, and ``||Phi||^2 = Q(G^2) / P(G)^2``: Horner's
    rule with fused multiply-adds, positive terms only, no negative powers.  The
    kernel evaluates the same polynomials with coefficients tabulated once
    (:func:`fuzzybct._kernel.layout.halfgrid_polys`), in the same order, so the two
    agree bit for bit at the same ``G``.

    Parameters
    ----------
    g : float
        ``G``; the caller keeps ``4 |log G|`` small (fallback otherwise).
    krow : ndarray, shape (P,)
        ``K_r`` for the input's dimension.
    hs : ndarray of int64, shape (P,)
        ``h_r = 2 c_r``, each in ``-4 .. 4``.

    Returns
    -------
    float
    """
    pc = np.zeros(9)
    qc = np.zeros(9)
    for r in range(hs.shape[0]):
        j = hs[r] + 4
        pc[j] += krow[r]
        qc[j] += krow[r] ** 2
    return horner9(qc, g * g) / horner9(pc, g) ** 2


@numba.njit(cache=True, error_model="numpy", inline="always")
def horner9(c, x):
    """``sum_j c[j] x^j``, ``j = 0 .. 8``, by Horner's rule with fused multiply-adds."""
    p = c[8]
    p = _fma(p, x, c[7])
    p = _fma(p, x, c[6])
    p = _fma(p, x, c[5])
    p = _fma(p, x, c[4])
    p = _fma(p, x, c[3])
    p = _fma(p, x, c[2])
    p = _fma(p, x, c[1])
    return _fma(p, x, c[0])


HALFGRID_LOG_LIMIT = 60.0
"""The half-grid path is used while ``|S1| / (2 w^2) * max|h_r| < 60``, every
``|h_r| <= 4`` and the table covers the dimension; otherwise the log-domain
evaluation of :func:`fuzzybct.fuzzy.basis_norm_sq_from_sums` is used."""


@numba.njit(cache=True, error_model="numpy", inline="always")
def fuzzy_norm_pair(s1, d, fz, want1, want2):
    """``(||Phi_1||^2, ||Phi_2||^2)`` of the drift and diffusion bases on one input.

    Parameters
    ----------
    s1 : float
        Sum of the input vector's entries.
    d : int
        Input dimension.
    fz : tuple
        ``(c1, c2, inv2w2, halfgrid, h1, h2, k1tab, k2tab)`` from the packed scenario.
    want1, want2 : bool
        Which of the two norms to compute (the other is returned as 0).

    Returns
    -------
    n1sq, n2sq : float
    """
    c1, c2, inv2w2, halfgrid, h1, h2, k1tab, k2tab, hmax = fz
    a = inv2w2 * s1
    n1 = 0.0
    n2 = 0.0
    if halfgrid and d < k1tab.shape[0] and abs(a) * hmax < HALFGRID_LOG_LIMIT:
        g = math.exp(a)
        if want1:
            n1 = halfgrid_norm_sq(g, k1tab[d], h1)
        if want2:
            n2 = halfgrid_norm_sq(g, k2tab[d], h2)
    else:
        if want1:
            n1 = basis_norm_sq_from_sums(s1, 0.0, d, c1, inv2w2)
        if want2:
            n2 = basis_norm_sq_from_sums(s1, 0.0, d, c2, inv2w2)
    return n1, n2


def _make_agent_rhs(dynamics_dispatch):
    """Build the numba function that evaluates one follower's closed loop.

    Parameters
    ----------
    dynamics_dispatch : numba function
        ``dispatch(model_id, x, p, f, g)`` calling the agent's dynamics.

    Returns
    -------
    numba function
        ``agent_rhs(i, s, t_sigma, dsigma, y_r, ydot_r, C, rho, nu, mu_clip,
        drift, diff, u, omega, fbuf, gbuf) -> (status, z, e_star)``.
        It writes the drift of agent ``i``'s state block into ``drift`` (length
        ``3 n + 2``), the diffusion rows of its plant into ``diff`` (``n x r``,
        not yet scaled by the noise scale), the commands ``u`` and actuator
        outputs ``omega``.  ``status`` is 0 (fine), 1 (``|z| >= sigma``; with
        ``mu_clip < 1`` the ratio was clipped instead and the status is 2).

    Notes
    -----
    ``C`` is the tuple of packed constants built by ``fuzzybct.simulation``.
    """

    @numba.njit(cache=False, error_model="numpy", inline="always")
    def agent_rhs(i, s, sigma, dsigma, y_r, ydot_r, C, rho, nu, mu_clip,
                  drift, diff, u, omega, fbuf, gbuf):
        (order, boff, aoff, noff, poff, model, indptr, indices, weights, qv, bv,
         k_all, eps_all, lam_all, tau_all, soff, adapt, sgn_l, l_all, pflat,
         c1, c2, inv2w2, halfgrid, h1, h2, k1tab, k2tab, hmax) = C
        fz = (c1, c2, inv2w2, halfgrid, h1, h2, k1tab, k2tab, hmax)
        n = order[i]
        o = boff[i]
        q = qv[i]
        b = bv[i]
        # ---- eq. (11): consensus error from own and neighbours' outputs
        sum_ay = 0.0
        s1n = 0.0  # sums over neighbours' x_m1 and x_m2 for the fuzzy inputs (R5)
        s1n2 = 0.0
        deg = indptr[i + 1] - indptr[i]
        for e in range(indptr[i], indptr[i + 1]):
            m = indices[e]
            om = boff[m]
            ym = s[om]
            sum_ay += weights[e] * ym
            s1n += ym
            s1n2 += s[om + 1]
        x1 = s[o]
        z = _agent_consensus_error(q, x1, sum_ay, b, y_r)
        mu = z / sigma
        status = 0
        if not (abs(mu) < 1.0):
            if mu_clip < 1.0:
                status = 2
                mu = mu_clip if mu > 0 else -mu_clip
            else:
                return 1, z, np.nan
        # ---- eqs. (12), (15): transformed error
        e_star, xi_sigma = error_transformation(mu)
        xi = xi_sigma / sigma
        xi_q = xi * q
        so = soff[i]
        # ---- fuzzy norms for step 1 (R5): X_i12 = [x_i1, x_m1], X_i11 = [.., x_m2]
        s1 = x1 + s1n
        _, n12 = fuzzy_norm_pair(s1, 1 + deg, fz, False, True)
        n11, _ = fuzzy_norm_pair(s1 + s1n2, 1 + 2 * deg, fz, True, False)
        n11 = np.cbrt(n11 * n11)
        eta1 = s[o + 2 * n - 1]
        theta_hat = s[o + 3 * n - 1]
        vartheta_hat = s[o + 3 * n]
        phi_hat = s[o + 3 * n + 1]
        zbar1 = e_star - eta1
        alpha1, dsum = virtual_control_first(
            e_star, zbar1, xi, q, b, ydot_r, mu, dsigma, k_all[so], eps_all[so, 0],
            eps_all[so, 1], eps_all[so, 2], eps_all[so, 3], theta_hat, n11, n12)
        astar = s[o + n]
        astar_dot = command_filter(alpha1, astar, tau_all[so])
        drift[n] = astar_dot
        drift[2 * n - 1] = compensator_first(eta1, s[o + 2 * n], astar, alpha1, xi_q,
                                             k_all[so], lam_all[so])
        # running sums over xbar_ij = [x_i1 .. x_ij] for steps j >= 2 (R5)
        sx1 = x1
        ubar = 0.0
        tanh_term = 0.0
        zbar_n = 0.0
        for j in range(1, n):
            xj = s[o + j]
            sx1 += xj
            nj1, nj2 = fuzzy_norm_pair(sx1, j + 1, fz, True, True)
            nj1 = np.cbrt(nj1 * nj1)
            zeta = xj - s[o + n + j - 1]           # eq. (16)
            etaj = s[o + 2 * n - 1 + j]
            zbar = zeta - etaj
            eta_prev = s[o + 2 * n - 2 + j]
            c = xi_q if j == 1 else 1.0            # R6: c_2 = xi q, c_j = 1 (j >= 3)
            sj = so + j
            if j < n - 1:
                alpha, dj = virtual_control_middle(
                    zeta, zbar, astar_dot, eta_prev, c, k_all[sj], eps_all[sj, 0],
                    eps_all[sj, 1], eps_all[sj, 2], eps_all[sj, 3], theta_hat, nj1, nj2)
                astar_j = s[o + n + j]
                drift[2 * n - 1 + j] = compensator_middle(
                    etaj, eta_prev, s[o + 2 * n + j], astar_j, alpha, c, k_all[sj], lam_all[sj])
                astar_dot = command_filter(alpha, astar_j, tau_all[sj])
                drift[n + j] = astar_dot
            else:
                # n = 2 (j = 1): eq. (31)'s + eta_1 unless the r6 reading; kappa_2 by
                # eq. (26) unless the printed one (R6 revised)
                c_eta = c if (j > 1 or adapt[i, 8] != 0.0) else 1.0
                c_kap = c if (j > 1 or adapt[i, 9] != 0.0) else 1.0
                ubar, tanh_term, dj = intermediate_control(
                    zeta, zbar, astar_dot, eta_prev, c_eta, c_kap, k_all[sj], eps_all[sj, 0],
                    eps_all[sj, 1], eps_all[sj, 2], eps_all[sj, 3], theta_hat,
                    vartheta_hat, adapt[i, 6], nj1, nj2)
                drift[2 * n - 1 + j] = compensator_last(etaj, eta_prev, c_eta, k_all[sj],
                                                        lam_all[sj])
                zbar_n = zbar
            dsum += dj
        # ---- eq. (33): fault-tolerant law; eq. (10): actuator outputs
        alphabar = fault_tolerant_law(zbar_n, phi_hat, ubar, adapt[i, 7])
        a0 = aoff[i]
        inp = 0.0
        for h in range(aoff[i + 1] - a0):
            uh = sgn_l[a0 + h] * alphabar
            u[h] = uh
            wh = rho[a0 + h] * uh + nu[a0 + h]
            omega[h] = wh
            inp += l_all[a0 + h] * wh
        # ---- eq. (34): adaptive laws
        d0, d1, d2 = adaptive_laws(dsum, zbar_n, ubar, tanh_term, theta_hat, vartheta_hat,
                                   phi_hat, adapt[i, 0], adapt[i, 1], adapt[i, 2],
                                   adapt[i, 3], adapt[i, 4], adapt[i, 5])
        drift[3 * n - 1] = d0
        drift[3 * n] = d1
        drift[3 * n + 1] = d2
        # ---- eq. (9): the plant
        r = noff[i + 1] - noff[i]
        xs = s[o:o + n]
        f = fbuf[:n]
        g = gbuf[:n, :r]
        dynamics_dispatch(model[i], xs, pflat[poff[i]:poff[i + 1]], f, g)
        for j in range(n - 1):
            drift[j] = s[o + j + 1] + f[j]
        drift[n - 1] = inp + f[n - 1]
        for j in range(n):
            for rr in range(r):
                diff[j, rr] = g[j, rr]
        return status, z, e_star

    return agent_rhs
