"""Brownian paths that can be refined consistently: a virtual Brownian tree per path and noise column.

The path
--------
Every path (key from :func:`fuzzybct._kernel.rng.path_keys`) and noise column ``r`` has
one standard Brownian motion ``W_r`` on ``[0, T_TREE]`` (``T_TREE = 2**12`` s, the same
for every horizon, so a run over 5 s and one over 20 s see the same path on ``[0, 5]``),
defined by its values at the dyadic nodes ``j T_TREE / 2**l`` (Levy's construction,
as in the virtual Brownian tree of diffrax):

- ``W(0) = 0``, ``W(T_TREE) = sqrt(T_TREE) Z(0, 0)``;
- for an interval ``[a, b]`` of level ``l`` (width ``w = T_TREE / 2**l``) with index
  ``i``, the midpoint value is the Brownian bridge sample
  ``W((a + b) / 2) = (W(a) + W(b)) / 2 + sqrt(w) / 2 Z(l + 1, 2 i + 1)``;
- between the nodes of the deepest level ``DEPTH = 48`` (width ``2**-36`` s, 1.5e-11 s)
  ``W`` is linear.

``Z(l, j)`` is :func:`~fuzzybct._kernel.rng.normal` of the path's key with stream
``TAG | (r << 8) | l`` and counter ``j``, so ``W_r(t)`` is a pure function of (key, r, t):
the same value whatever the order of the queries, the block size or the step sizes that
asked for it.  Consequently a fixed-step run at ``dt``, one at ``dt / 2**k`` and an
adaptive run all see the same path, and the increments of a refined step add up to the
coarse increment (to rounding, being differences of the same values).  Below the leaf
width (1.5e-11 s) the path is piecewise linear, not Brownian: increments over steps of
``h`` carry a relative variance defect of order ``1.5e-11 / h`` at most (1.5e-4 at
``h = 1e-7``); steps are never that small in practice.

Cost
----
A *walker* caches, per noise column and lane, the chain of intervals from the root to
the last query, so a query only descends from the deepest cached interval that contains
the new time.  For a fixed step ``dt = 2**-m`` (a dyadic step) each step costs about two
normals amortised (every tree node on the grid's level is drawn once); for a step
that is not dyadic, each grid time ``k dt`` lies off the nodes and the descent goes to
the leaf level, about ``DEPTH - 12 - log2(1 / dt)`` normals a step (about 20 at
``dt = 1e-5``).  Adaptive steps cost about the same as non-dyadic ones.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from fuzzybct._kernel.rng import normal

__all__ = ["T_TREE", "DEPTH", "LEAF", "stream_of", "new_walker", "walker_init", "walker_value",
           "increments", "grid_increments", "value_at"]

T_TREE = 4096.0
"""Span of every tree (s); horizons must not exceed it."""
DEPTH = 48
"""Deepest level of the tree; the path is linear between its nodes."""
LEAF = T_TREE / 2.0 ** DEPTH
"""Width of the deepest intervals (2**-36 s)."""
_TAG = np.uint64(0x42) << np.uint64(56)
_SQRT_T = math.sqrt(T_TREE)


@nb.njit(cache=True, inline="always")
def stream_of(r, level):
    """The rng stream of tree level `level` of noise column `r`."""
    return _TAG | (np.uint64(r) << np.uint64(8)) | np.uint64(level)


def new_walker(R: int, L: int):
    """Allocate the walker cache of `R` noise columns and `L` lanes.

    Returns
    -------
    tuple (idx, val, dep)
        ``idx (DEPTH + 1, R, L)`` int64 interval index per level, ``val (2, DEPTH + 1, R,
        L)`` float64 values at the interval ends, ``dep (R, L)`` int64 deepest cached
        level.  Call :func:`walker_init` before use.
    """
    return (np.zeros((DEPTH + 1, R, L), dtype=np.int64),
            np.zeros((2, DEPTH + 1, R, L)),
            np.zeros((R, L), dtype=np.int64))


@nb.njit(cache=True)
def walker_init(keys, idx, val, dep):
    """Reset the walker of every (column, lane) to the root interval ``[0, T_TREE]``.

    Parameters
    ----------
    keys : ndarray of uint64, shape (L, 2)
        The lanes' path keys.
    idx, val, dep : ndarray
        The cache from :func:`new_walker`.
    """
    R, L = dep.shape
    for r in range(R):
        s0 = stream_of(r, 0)
        for l in range(L):
            idx[0, r, l] = 0
            val[0, 0, r, l] = 0.0
            val[1, 0, r, l] = _SQRT_T * normal(keys[l, 0], keys[l, 1], s0, np.uint64(0))
            dep[r, l] = 0


@nb.njit(cache=True)
def walker_value(keys, r, l, t, idx, val, dep):
    """``W_r(t)`` of lane `l`, using and updating the lane's cached chain of intervals.

    Parameters
    ----------
    keys : ndarray of uint64, shape (L, 2)
    r, l : int
        Noise column and lane.
    t : float
        Time in ``[0, T_TREE]``.
    idx, val, dep : ndarray
        The walker (:func:`new_walker`, :func:`walker_init`).

    Returns
    -------
    float
    """
    lev = dep[r, l]
    w = T_TREE / 2.0 ** lev
    while lev > 0:
        a = idx[lev, r, l] * w
        if a <= t <= a + w:
            break
        lev -= 1
        w *= 2.0
    k0 = keys[l, 0]
    k1 = keys[l, 1]
    while True:
        i = idx[lev, r, l]
        a = i * w
        wa = val[0, lev, r, l]
        wb = val[1, lev, r, l]
        if t == a:
            dep[r, l] = lev
            return wa
        if t == a + w:
            dep[r, l] = lev
            return wb
        if lev == DEPTH:
            dep[r, l] = lev
            return wa + (t - a) / w * (wb - wa)
        m = a + 0.5 * w
        z = normal(k0, k1, stream_of(r, lev + 1), np.uint64(2 * i + 1))
        wm = 0.5 * (wa + wb) + 0.5 * math.sqrt(w) * z
        lev += 1
        w *= 0.5
        if t < m:
            idx[lev, r, l] = 2 * i
            val[0, lev, r, l] = wa
            val[1, lev, r, l] = wm
        else:
            idx[lev, r, l] = 2 * i + 1
            val[0, lev, r, l] = wm
            val[1, lev, r, l] = wb


@nb.njit(cache=True)
def increments(keys, ta, tb, active, idx, val, dep, dW):
    """``dW[r, l] = W_r(tb[l]) - W_r(ta[l])`` for every active lane (0 for masked lanes).

    Parameters
    ----------
    keys : ndarray of uint64, shape (L, 2)
    ta, tb : ndarray of float64, shape (L,)
        Each lane's step ends.
    active : ndarray of uint8, shape (L,)
    idx, val, dep : ndarray
        The walker.
    dW : ndarray of float64, shape (R, L)
        Written in place.
    """
    R, L = dW.shape
    for r in range(R):
        for l in range(L):
            if active[l]:
                wa = walker_value(keys, r, l, ta[l], idx, val, dep)
                dW[r, l] = walker_value(keys, r, l, tb[l], idx, val, dep) - wa
            else:
                dW[r, l] = 0.0


@nb.njit(cache=True)
def grid_increments(keys, k0, dt, idx, val, dep, out):
    """Increments of the fixed grid ``t_k = k dt``: ``out[j, r, l] = W_r(t_{k0+j+1}) - W_r(t_{k0+j})``.

    Parameters
    ----------
    keys : ndarray of uint64, shape (L, 2)
    k0 : int
        Index of the first grid time.
    dt : float
        The step (``2**-m`` makes each step cost about two normals).
    idx, val, dep : ndarray
        The walker.
    out : ndarray of float64, shape (nsteps, R, L)
    """
    n, R, L = out.shape
    for r in range(R):
        for l in range(L):
            w0 = walker_value(keys, r, l, k0 * dt, idx, val, dep)
            for j in range(n):
                w1 = walker_value(keys, r, l, (k0 + j + 1) * dt, idx, val, dep)
                out[j, r, l] = w1 - w0
                w0 = w1


def value_at(keys: np.ndarray, r: int, t: float) -> np.ndarray:
    """``W_r(t)`` of every path in `keys` from a fresh walker (tests and diagnostics).

    Parameters
    ----------
    keys : ndarray of uint64, shape (L, 2)
    r : int
    t : float

    Returns
    -------
    ndarray, shape (L,)
    """
    if not 0.0 <= t <= T_TREE:
        raise ValueError(f"t = {t}: must lie in [0, {T_TREE}]")
    L = keys.shape[0]
    w = new_walker(r + 1, L)
    walker_init(keys, *w)
    return np.array([walker_value(keys, r, l, float(t), *w) for l in range(L)])
