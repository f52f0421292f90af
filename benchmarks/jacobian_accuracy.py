"""How good the implicit schemes' difference Jacobian is, against an exact one.

The drift-implicit schemes (``fuzzybct._kernel.schemes.theta``) difference each
follower's block Jacobian forwards (step ``1.49e-8 max(1, |x|)``).  The issue that asked
for them allows finite differences only where they are measured to be as good as an exact
Jacobian.  This script measures that against the exact Jacobian of the same drift by
forward-mode automatic differentiation: ``jax.jacfwd`` of the JAX peer's drift
(``benchmarks/peer_jax.py``, eqs. (9)-(34) for one path, agreeing with the kernel to
1e-9), block by block, at states of ``vehicles`` at the printed noise after ``t0`` s of
fine explicit EM (where ``zbar_2`` sits in the high-gain zone of eq. (33) on most paths)
and at random relative perturbations of them.  Printed per set of states: the median and
the largest relative (Frobenius) error of the kernel's block Jacobian, and the largest
relative error of one column (the worst-resolved direction).

Run from a checkout with the ``bench`` extra (``pip install -e ".[bench]"``)::

    python benchmarks/jacobian_accuracy.py [--paths 16] [--t0 1.0 2.0]

The ``-lambda sgn(eta)`` terms have derivative 0 for both (the kernel differences a
``sgn`` row away from 0; no state here has an ``eta`` at exactly 0).
"""

from __future__ import annotations

import argparse

import numpy as np

from fuzzybct._bench.peer_jax import JaxPeer, jax, jnp
from fuzzybct._kernel.layout import pack
from fuzzybct._kernel.loop_adaptive import simulate_lanes  # noqa: E402
from fuzzybct._kernel.rhs import rhs_network  # noqa: E402
from fuzzybct._kernel.rng import path_keys  # noqa: E402
from fuzzybct._kernel.schemes.theta import (theta_core, theta_jacobians,  # noqa: E402
                                            theta_workspace_rows)
from fuzzybct.config import load_scenario  # noqa: E402
from fuzzybct.simulation import initial_state  # noqa: E402


def kernel_jacobians(m, s, t0, h=1e-12):
    """The kernel's block Jacobians at ``(t0 + h, s)``: one trapezoidal step of ``h``
    without noise differences every block once (its first Newton iteration)."""
    ns, L = s.shape
    lmax = int(np.max(np.diff(m.boff)))
    f = np.zeros((ns, L))
    g = np.zeros((ns, m.rmax, L))
    rhs_network(m, np.full(L, t0), s, f, g, np.zeros((m.n_out, L)), np.zeros(L, np.int64))
    ws = np.zeros((theta_workspace_rows(ns, m.rmax, lmax, m.N), L))
    info = np.zeros(L, np.int64)
    count = np.zeros(4, np.int64)
    theta_core(0.5, 1.0, m, np.full(L, t0), np.full(L, h), s, f, g, np.zeros((m.R, L)),
               np.ones(L, np.uint8), ws, np.zeros((ns, L)), np.zeros(L), info, count)
    if not np.all(info == 0) or count[1] != m.N:
        raise RuntimeError(f"the step did not difference every block once: info {info}, "
                           f"Jacobians {count[1]}")
    return theta_jacobians(ws, ns, m.rmax, lmax, m.N)


def exact_jacobians(sc, peer, s, t):
    """``jax.jacfwd`` of the peer's drift per lane: blocks ``(N, 8, 8, L)``."""
    N = peer.N
    sig = float(sc.performance(t))
    dsig = float(sc.performance.derivative(t, 1))
    yr, ydr = (float(v) for v in sc.leader(t))
    rho, nu = sc.faults.rho_nu(t)
    rho = jnp.asarray(rho[:, :peer.M])
    nu = jnp.asarray(nu[:, :peer.M])
    jac = jax.jit(jax.jacfwd(lambda S: peer.drift(S, sig, dsig, yr, ydr, rho, nu)[0]))
    L = s.shape[1]
    out = np.zeros((N, 8, 8, L))
    for lane in range(L):
        S = jnp.asarray(s[:, lane].reshape(N, 8).T)      # kernel blocks -> peer (8, N)
        J = np.asarray(jac(S))                           # (8, N, 8, N)
        for i in range(N):
            out[i, :, :, lane] = J[:, i, :, i]
    return out


def compare(Jk, Je):
    """Relative Frobenius error per block and lane, and the worst column's."""
    N, n, _, L = Je.shape
    rel, col = [], []
    for i in range(N):
        for lane in range(L):
            A = Jk[i, :n, :n, lane]
            B = Je[i, :, :, lane]
            rel.append(np.linalg.norm(A - B) / np.linalg.norm(B))
            cn = np.linalg.norm(B, axis=0)
            ok = cn > 0
            col.append(np.max(np.linalg.norm(A - B, axis=0)[ok] / cn[ok]))
    return np.array(rel), np.array(col)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--paths", type=int, default=16)
    ap.add_argument("--t0", type=float, nargs="+", default=[1.0, 2.0])
    ap.add_argument("--perturb", type=float, nargs="+", default=[1e-3, 1e-2])
    args = ap.parse_args(argv)
    sc = load_scenario("vehicles")
    m = pack(sc, noise_scale=1.0, mu_clip=1.0)
    peer = JaxPeer(sc)
    rng = np.random.default_rng(11)
    print("| states | blocks | median rel. error | largest | largest of one column |")
    print("|---|---|---|---|---|")
    for t0 in args.t0:
        r = simulate_lanes(m, path_keys(0, args.paths), initial_state(sc), t0,
                           "euler-maruyama", adaptive=False, dt=2.0 ** -17, lanes=args.paths)
        base = np.ascontiguousarray(r["x"])
        ok = r["status"] == 0
        for eps in [0.0] + list(args.perturb):
            s = np.ascontiguousarray((base * (1 + eps * rng.standard_normal(base.shape)))[:, ok])
            h = 1e-12
            Jk = kernel_jacobians(m, s, t0, h)
            Je = exact_jacobians(sc, peer, s, (t0 + h) * (1 - 2.0 ** -52))
            rel, col = compare(Jk, Je)
            label = f"EM 2^-17 s at t = {t0:g} s" + (f", x (1 + {eps:g} N(0,1))" if eps else "")
            print(f"| {label} | {rel.size} | {np.median(rel):.2e} | {rel.max():.2e} | "
                  f"{col.max():.2e} |")


if __name__ == "__main__":
    main()
