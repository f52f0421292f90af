"""The linear test SDE of the contract (``problem = 1``), in the kernel's right-hand-side signature.

``dX = (A X + a) dt + (sum_c (B_c X + b_c) dW_c)``, Ito, with ``X`` split into blocks
``boff[i]:boff[i+1]`` like the agents of the closed loop (``A``'s off-diagonal blocks
couple them, as the neighbours' states couple the followers), and block ``i`` driven by
its own noise columns ``noff[i]:noff[i+1]``.  Used to order-test every scheme with the
same step code that runs the closed loop (each registered scheme's ``step`` compiles
for this model's type through :mod:`fuzzybct._kernel.schemes.problems`), and to test
the block Gauss-Seidel/Newton solver on a problem whose implicit step has a closed form.
"""

from __future__ import annotations

from collections import namedtuple

import numba as nb
import numpy as np

__all__ = ["LinearModel", "linear_model", "rhs_network", "rhs_block"]

LinearModel = namedtuple("LinearModel", ["problem", "N", "ns", "R", "rmax", "n_out", "order",
                                         "boff", "noff", "noise_scale", "rtol", "atol",
                                         "lin_A", "lin_a", "lin_B", "lin_b"])
"""Constants of the linear test SDE (fields named as in the kernel's model)."""


def linear_model(A, a=None, B=None, b=None, *, boff=None, noff=None, noise_scale=1.0,
                 rtol=1e-3, atol=1e-6) -> LinearModel:
    """Build a :data:`LinearModel`.

    Parameters
    ----------
    A : array_like, shape (ns, ns)
    a : array_like, shape (ns,), optional
    B : array_like, shape (R, ns, ns), optional
        Multiplicative noise matrix of each noise column (zero if omitted).
    b : array_like, shape (ns, R), optional
        Additive noise (zero if omitted).
    boff : array_like of int, optional
        Block offsets (one block if omitted).
    noff : array_like of int, optional
        Noise-column offsets per block (all columns to the first block if omitted).
    noise_scale, rtol, atol : float

    Returns
    -------
    LinearModel
    """
    A = np.ascontiguousarray(A, dtype=np.float64)
    ns = A.shape[0]
    if A.shape != (ns, ns):
        raise ValueError(f"A has shape {A.shape}: must be square")
    R = 1 if B is None and b is None else (np.shape(B)[0] if B is not None else np.shape(b)[1])
    a = np.zeros(ns) if a is None else np.ascontiguousarray(a, dtype=np.float64)
    B = np.zeros((R, ns, ns)) if B is None else np.ascontiguousarray(B, dtype=np.float64)
    b = np.zeros((ns, R)) if b is None else np.ascontiguousarray(b, dtype=np.float64)
    boff = np.array([0, ns] if boff is None else boff, dtype=np.int64)
    if noff is None:
        noff = np.full(boff.size, R, dtype=np.int64)
        noff[0] = 0
    noff = np.array(noff, dtype=np.int64)
    N = boff.size - 1
    if noff.size != N + 1 or boff[-1] != ns:
        raise ValueError(f"boff {boff.tolist()} / noff {noff.tolist()}: must both have one entry "
                         f"per block plus one, boff ending at {ns}")
    rmax = int(max(1, np.diff(noff).max()))
    return LinearModel(1, N, ns, R, rmax, 4, np.diff(boff).astype(np.int64), boff, noff,
                       float(noise_scale), float(rtol), float(atol), A, a, B, b)


@nb.njit(cache=True, inline="always")
def _rows(m, r0, r1, t, s, f, g, o):
    ns, L = s.shape
    nb_ = m.boff.shape[0] - 1
    for r in range(r0, r1):
        for l in range(L):
            f[r - o, l] = m.lin_a[r]
        for j in range(ns):
            arj = m.lin_A[r, j]
            for l in range(L):
                f[r - o, l] += arj * s[j, l]
    # noise columns of the block that owns the rows
    blk = 0
    for i in range(nb_):
        if m.boff[i] <= r0 < m.boff[i + 1]:
            blk = i
    c0 = m.noff[blk]
    c1 = m.noff[blk + 1]
    for r in range(r0, r1):
        for c in range(c0, c1):
            for l in range(L):
                g[r - o, c - c0, l] = m.lin_b[r, c]
            for j in range(ns):
                bcj = m.lin_B[c, r, j]
                for l in range(L):
                    g[r - o, c - c0, l] += bcj * s[j, l]


@nb.njit(cache=True)
def rhs_network(m, t, s, f, g, out, status):
    """Drift ``f`` (ns, L) and diffusion ``g`` (ns, rmax, L) of the linear test SDE at ``(t, s)``."""
    for i in range(m.boff.shape[0] - 1):
        _rows(m, m.boff[i], m.boff[i + 1], t, s, f, g, 0)


@nb.njit(cache=True)
def rhs_block(m, i, t, s, fb, gb, out, status):
    """Block `i`'s drift and diffusion into ``fb[:nb]``, ``gb[:nb]`` (``nb`` = block size)."""
    _rows(m, m.boff[i], m.boff[i + 1], t, s, fb, gb, m.boff[i])

