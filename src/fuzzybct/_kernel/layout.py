"""The kernel's typed view of a scenario: :class:`KernelModel` (contract section 1).

Every constant the right-hand side and the schemes read travels in one
namedtuple with named fields (numba types it as a ``NamedTuple``), built in
Python by :func:`pack`.  Every field has one fixed numba type whatever the
scenario (int64 / float64 scalars, C-contiguous int64 / float64 arrays), so that
the compiled kernel is cached on disk once and reused for every scenario.
"""

from __future__ import annotations

from collections import namedtuple
from dataclasses import dataclass

import numpy as np

from fuzzybct.agents import BUILTIN_MODELS
from fuzzybct.controller import block_layout, young_weights
from fuzzybct.errors import ScenarioError

__all__ = ["KernelModel", "PackedArrays", "pack_arrays", "pack", "linear_problem", "PROBLEM_CLOSED_LOOP", "PROBLEM_LINEAR"]

PROBLEM_CLOSED_LOOP = 0
PROBLEM_LINEAR = 1

_FIELDS = (
    # selection and sizes
    "problem", "N", "ns", "R", "rmax", "M", "nmax", "n_out",
    # block offsets (per agent): state, actuators, noise, parameters, steps
    "order", "boff", "aoff", "noff", "poff", "soff", "model",
    # signed digraph (CSR of a_im), q_i, b_i
    "indptr", "indices", "weights", "q", "b",
    # design parameters per step (index soff[i] + j) and per agent
    "k", "w", "lam", "tau", "adapt",
    # actuators: sgn(l_ih), l_ih; dynamics parameters (flat)
    "sgn_l", "l_gain", "pflat",
    # fuzzy bases (eq. 8): centres, 1/(2w^2), half-grid tables
    "c1", "c2", "inv2w2", "halfgrid", "h1", "h2", "k1tab", "k2tab", "hmax", "hpoly",
    # faults (eq. 10) as piecewise-constant segments
    "bp", "rho", "nu",
    # performance function and leader
    "perf_kind", "perf_params", "leader_kind", "leader_params",
    # run options
    "noise_scale", "mu_clip", "ts_settle", "rtol", "atol", "stages",
    # linear test SDE dX = (A X + a) dt + sum_c (B_c X + b_c) dW_c (problem 1);
    # lin_B (R, ns, ns), lin_b (ns, R), as fuzzybct._kernel.testproblem.LinearModel
    "lin_A", "lin_a", "lin_B", "lin_b",
)

KernelModel = namedtuple("KernelModel", _FIELDS)
KernelModel.__doc__ = """Constants of one kernel run (see :mod:`fuzzybct._kernel`, section 1).

``out`` rows of the right-hand side (``n_out = 2 N + 2 M + 2`` rows): ``z`` (N),
``e_star`` (N), ``u`` (M), ``omega`` (M), a saturation flag (1 where some agent's
``|z / sigma|`` was clipped), the agent concerned by a status event (-1: none).
"""


def _i(a):
    return np.ascontiguousarray(np.asarray(a, dtype=np.int64).reshape(-1))


def _f(a, ndim=1):
    arr = np.asarray(a, dtype=np.float64)
    if ndim == 1:
        arr = arr.reshape(-1)
    return np.ascontiguousarray(arr)


_EMPTY2 = np.zeros((1, 1))
_EMPTY_POLY = np.zeros((2, 1, 2, 9))


def halfgrid_polys(h1, h2, k1tab, k2tab):
    """Coefficients of the half-grid fuzzy norms as two polynomials (R5, eq. (8)).

    With ``G = exp(S1 / (2 w^2))`` the basis sums are ``sum_r K_r G^(h_r) = G^-4 P(G)`` and
    ``sum_r K_r^2 G^(2 h_r) = G^-8 Q(G^2)``, ``P`` and ``Q`` of degree 8 with the
    coefficients ``P_j = sum_{h_r = j - 4} K_r`` and ``Q_j = sum_{h_r = j - 4} K_r^2``; so
    ``||Phi||^2 = Q(G^2) / P(G)^2``: two Horner evaluations and one division per basis,
    no negative powers (the kernel's ``_norms``).  Positive coefficients and ``G > 0``
    make every term positive (no cancellation); the kernel uses this form while
    ``4 |log G| < 60``, so ``P(G)^2`` and ``Q(G^2)`` stay below ``e^240``.

    Returns
    -------
    ndarray, shape (2, D, 2, 9)
        ``[basis (X_i1 / X_i2 centres), dimension d, P / Q, power j]``.
    """
    D = k1tab.shape[0]
    out = np.zeros((2, D, 2, 9))
    for which, (hs, tab) in enumerate(((h1, k1tab), (h2, k2tab))):
        for d in range(D):
            for r, h in enumerate(np.asarray(hs, np.int64)):
                out[which, d, 0, h + 4] += tab[d, r]
                out[which, d, 1, h + 4] += tab[d, r] ** 2
    return out
_EMPTY3 = np.zeros((1, 1, 1))


@dataclass
class PackedArrays:
    """A scenario as flat arrays (the kernel's view).

    Attributes
    ----------
    C : tuple
        Constants passed to the per-agent right-hand side.
    block_off : ndarray
        Offset of each agent's state block in a path's state vector.
    act_off, noise_off : ndarray
        Offsets into the actuator and noise vectors.
    n_state, n_act, n_noise : int
        Total sizes.
    s0 : ndarray
        Initial state vector of a path.
    """

    C: tuple
    block_off: np.ndarray
    act_off: np.ndarray
    noise_off: np.ndarray
    n_state: int
    n_act: int
    n_noise: int
    s0: np.ndarray
    orders: np.ndarray
    breakpoints: np.ndarray
    rho: np.ndarray
    nu: np.ndarray
    perf_kind: int
    perf_params: np.ndarray
    leader_kind: int
    leader_params: np.ndarray


def pack_arrays(sc) -> PackedArrays:
    """Flatten a :class:`~fuzzybct.config.Scenario` for the kernel.

    Parameters
    ----------
    sc : fuzzybct.config.Scenario

    Returns
    -------
    PackedArrays
    """
    N = sc.n_agents
    orders = np.array([a.order for a in sc.agents], dtype=np.int64)
    block_len = 3 * orders + 2
    boff = np.concatenate([[0], np.cumsum(block_len)]).astype(np.int64)
    nact = np.array([a.n_actuators for a in sc.agents], dtype=np.int64)
    aoff = np.concatenate([[0], np.cumsum(nact)]).astype(np.int64)
    nnoise = np.array([a.noise_dim for a in sc.agents], dtype=np.int64)
    noff = np.concatenate([[0], np.cumsum(nnoise)]).astype(np.int64)
    dyn = [BUILTIN_MODELS[k].dynamics for k in sorted(BUILTIN_MODELS)]
    model = np.empty(N, dtype=np.int64)
    for i, a in enumerate(sc.agents):
        if a.dynamics not in dyn:
            dyn.append(a.dynamics)
        model[i] = dyn.index(a.dynamics)
    plens = np.array([len(a.params) for a in sc.agents], dtype=np.int64)
    poff = np.concatenate([[0], np.cumsum(plens)]).astype(np.int64)
    pflat = np.array([v for a in sc.agents for v in a.params] or [0.0], dtype=float)
    indptr, indices, weights = sc.graph.csr()
    soff = np.concatenate([[0], np.cumsum(orders)]).astype(np.int64)
    ctl = sc.controller
    k_all = np.concatenate([c.k for c in ctl]).astype(float)
    eps_all = np.ascontiguousarray(young_weights(np.concatenate([c.eps for c in ctl])))
    lam_all = np.concatenate([c.lam for c in ctl]).astype(float)
    # tau has n-1 entries per agent; pad to n so that the step offsets are shared
    tau_all = np.concatenate([np.append(c.tau, np.nan) for c in ctl]).astype(float)
    adapt = np.array([[c.delta, c.delta_bar, c.Gamma, c.Gamma_bar, c.Psi, c.Psi_bar,
                       c.eps_tanh, c.eps_u, float(c.last_step == "r6"),
                       float(c.last_step_kappa == "xi-q")] for c in ctl], dtype=float)
    sgn_l = np.concatenate([a.input_signs for a in sc.agents]).astype(float)
    l_all = np.concatenate([np.asarray(a.input_gains, float) for a in sc.agents])
    deg = np.diff(np.asarray(indptr))
    dmax = int(max(1 + 2 * (deg.max() if deg.size else 0), orders.max())) + 1
    fz = _pack_fuzzy(sc, dmax)
    C = (orders, boff, aoff, noff, poff, model, np.asarray(indptr, np.int64),
         np.asarray(indices, np.int64), np.asarray(weights, float),
         np.asarray(sc.graph.q, float), np.asarray(sc.graph.leader, float),
         k_all, eps_all, lam_all, tau_all, soff, adapt, sgn_l, l_all, pflat) + fz
    # initial state: x(0); alphastar(0) = alpha(0) (R10) is set by the kernel's init
    s0 = np.zeros(int(boff[-1]))
    for i, a in enumerate(sc.agents):
        lay = block_layout(a.order)
        blk = s0[boff[i]:boff[i + 1]]
        blk[lay["x"]] = a.x0
        blk[lay["theta_hat"]] = ctl[i].theta_hat0
        blk[lay["vartheta_hat"]] = ctl[i].vartheta_hat0
        blk[lay["phi_hat"]] = ctl[i].phi_hat0
    bp, rho, nu = sc.faults.piecewise()
    M = int(aoff[-1])
    rho_f = np.zeros((len(bp) - 1, M))
    nu_f = np.zeros((len(bp) - 1, M))
    for i in range(N):
        for h in range(nact[i]):
            rho_f[:, aoff[i] + h] = rho[:, i, h]
            nu_f[:, aoff[i] + h] = nu[:, i, h]
    return PackedArrays(C=C, block_off=boff, act_off=aoff, noise_off=noff, n_state=int(boff[-1]),
                  n_act=M, n_noise=int(noff[-1]), s0=s0, orders=orders,
                  breakpoints=np.asarray(bp, float), rho=rho_f, nu=nu_f,
                  perf_kind=int(sc.performance.kind_id),
                  perf_params=np.asarray(sc.performance.params, float),
                  leader_kind=sc.leader.kind_id, leader_params=sc.leader.params)


def _pack_fuzzy(sc, dmax: int) -> tuple:
    """Constants of the two fuzzy bases; half-grid tables when the centres allow them."""
    c1 = np.asarray(sc.drift_basis.centers, dtype=float)
    c2 = np.asarray(sc.diffusion_basis.centers, dtype=float)
    if sc.drift_basis.width != sc.diffusion_basis.width:
        raise ScenarioError("both fuzzy bases must share one Gaussian width",
                            field="controller.width")
    inv2w2 = 1.0 / (2.0 * sc.drift_basis.width ** 2)
    h1, h2 = 2.0 * c1, 2.0 * c2
    hmax = float(max(np.abs(h1).max(), np.abs(h2).max()))
    halfgrid = bool(np.all(h1 == np.round(h1)) and np.all(h2 == np.round(h2)) and hmax <= 4
                    and inv2w2 * dmax * (hmax / 2) ** 2 < 600)
    d = np.arange(dmax)[:, None]
    k1 = np.exp(-inv2w2 * d * c1[None, :] ** 2) if halfgrid else np.zeros((1, c1.size))
    k2 = np.exp(-inv2w2 * d * c2[None, :] ** 2) if halfgrid else np.zeros((1, c2.size))
    return (c1, c2, inv2w2, halfgrid, np.round(h1).astype(np.int64),
            np.round(h2).astype(np.int64), k1, k2, hmax)


def pack(sc, *, noise_scale: float, mu_clip: float, dyn_ids=None) -> KernelModel:
    """Build the :class:`KernelModel` of a scenario (problem 0, the closed loop).

    Parameters
    ----------
    sc : fuzzybct.config.Scenario
    noise_scale : float
        Multiplies every diffusion (``[simulation] noise_scale``).
    mu_clip : float
        1: no clipping of ``z / sigma`` (policy "stop"); below 1: the clip level
        (policy "saturate").
    dyn_ids : sequence of int, optional
        Kernel model id of each agent (see :mod:`fuzzybct._kernel.compile`);
        default: built-in ids only.

    Returns
    -------
    KernelModel
    """
    pk = pack_arrays(sc)
    (orders, boff, aoff, noff, poff, _model, indptr, indices, weights, qv, bv,
     k_all, eps_all, lam_all, tau_all, soff, adapt, sgn_l, l_all, pflat,
     c1, c2, inv2w2, halfgrid, h1, h2, k1tab, k2tab, hmax) = pk.C
    if dyn_ids is None:
        from fuzzybct._kernel.compile import builtin_id
        dyn_ids = [builtin_id(a.dynamics) for a in sc.agents]
    N = int(orders.shape[0])
    rmax = int(max(1, (np.diff(noff)).max()))
    M = int(aoff[-1])
    ts = sc.performance.settling_time
    tau_all = np.where(np.isnan(tau_all), 1.0, tau_all)  # the padding entry is never read
    return KernelModel(
        problem=PROBLEM_CLOSED_LOOP, N=N, ns=int(boff[-1]), R=int(noff[-1]), rmax=rmax, M=M,
        nmax=int(orders.max()), n_out=2 * N + 2 * M + 2,
        order=_i(orders), boff=_i(boff), aoff=_i(aoff), noff=_i(noff), poff=_i(poff),
        soff=_i(soff), model=_i(dyn_ids),
        indptr=_i(indptr), indices=_i(indices), weights=_f(weights), q=_f(qv), b=_f(bv),
        k=_f(k_all), w=_f(eps_all, 2), lam=_f(lam_all), tau=_f(tau_all), adapt=_f(adapt, 2),
        sgn_l=_f(sgn_l), l_gain=_f(l_all), pflat=_f(pflat),
        c1=_f(c1), c2=_f(c2), inv2w2=float(inv2w2), halfgrid=int(bool(halfgrid)),
        h1=_i(h1), h2=_i(h2), k1tab=_f(k1tab, 2), k2tab=_f(k2tab, 2), hmax=float(hmax),
        hpoly=halfgrid_polys(h1, h2, k1tab, k2tab) if halfgrid else _EMPTY_POLY,
        bp=_f(pk.breakpoints), rho=_f(pk.rho, 2), nu=_f(pk.nu, 2),
        perf_kind=int(pk.perf_kind), perf_params=_f(pk.perf_params),
        leader_kind=int(pk.leader_kind), leader_params=_f(pk.leader_params),
        noise_scale=float(noise_scale), mu_clip=float(mu_clip),
        ts_settle=float(ts) if ts is not None else 0.0, rtol=1e-3, atol=1e-6,
        stages=int(sc.stages),  # read by "sk-rock" only
        lin_A=_EMPTY2, lin_a=np.zeros(1), lin_B=_EMPTY3, lin_b=_EMPTY2,
    )


def linear_problem(A, a=None, B=None, b=None, *, rtol: float = 1e-3,
                   atol: float = 1e-6, stages: int = 10) -> KernelModel:
    """The linear test SDE ``dX = (A X + a) dt + sum_c (B_c X + b_c) dW_c`` (problem 1,
    one block, ``R`` noise columns), for the order tests of every scheme through the
    same time loop and step code as the closed loop.

    Parameters
    ----------
    A : array_like, shape (d, d)
    a : array_like, shape (d,), optional
    B : array_like, shape (R, d, d), optional
    b : array_like, shape (d, R), optional
    rtol, atol : float
        Tolerances for schemes with an error estimate.
    stages : int
        Stages of the ``"sk-rock"`` scheme.

    Returns
    -------
    KernelModel
    """
    A = _f(np.atleast_2d(A), 2)
    d = A.shape[0]
    R = 1 if B is None and b is None else (np.shape(B)[0] if B is not None else np.shape(b)[1])
    a = np.zeros(d) if a is None else _f(a)
    B = np.zeros((R, d, d)) if B is None else _f(np.reshape(B, (R, d, d)), 3)
    b = np.zeros((d, R)) if b is None else _f(np.reshape(b, (d, R)), 2)
    z1 = np.zeros(1)
    zi = np.zeros(1, np.int64)
    return KernelModel(
        problem=PROBLEM_LINEAR, N=1, ns=d, R=R, rmax=R, M=0, nmax=d, n_out=4,
        order=_i([d]), boff=_i([0, d]), aoff=_i([0, 0]), noff=_i([0, R]), poff=_i([0, 0]),
        soff=_i([0]), model=_i([0]), indptr=_i([0, 0]), indices=zi, weights=z1, q=z1, b=z1,
        k=z1, w=np.zeros((1, 4)), lam=z1, tau=np.ones(1), adapt=np.zeros((1, 10)),
        sgn_l=z1, l_gain=z1, pflat=z1, c1=z1, c2=z1, inv2w2=1.0, halfgrid=0, h1=zi, h2=zi,
        k1tab=_EMPTY2, k2tab=_EMPTY2, hmax=0.0, hpoly=_EMPTY_POLY, bp=_f([0.0, np.inf]), rho=np.ones((1, 1)),
        nu=np.zeros((1, 1)), perf_kind=3, perf_params=_f([1.0, 1.0, np.inf, 0.0, 0.0]),
        leader_kind=1, leader_params=np.zeros(4), noise_scale=1.0, mu_clip=1.0,
        ts_settle=0.0, rtol=float(rtol), atol=float(atol), stages=int(stages),
        lin_A=A, lin_a=a, lin_B=B, lin_b=b,
    )
