"""Lane-wise small dense linear algebra for the Newton solves of the implicit schemes.

Each lane ``l`` has its own ``n x n`` matrix ``A[:, :, l]`` (lanes innermost, as
everywhere in the kernel).  :func:`lu_factor` factors all lanes at once with partial
pivoting (row swaps done with selects, so the lane loop has no per-lane branch), and
:func:`lu_solve` solves with the factors.  ``n`` is a follower block (``3 n_i + 2``
states, 5 .. 14 for the built-in scenarios), so the ``O(n^3)`` cost per lane is small
next to the right-hand-side evaluations of a finite-difference Jacobian.
"""

from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["lu_factor", "lu_solve"]


@nb.njit(cache=True, error_model="numpy")
def lu_factor(A, piv, ok, n, mask):
    """LU-factor ``A[:n, :n, l]`` in place for every lane with ``mask[l]``, partial pivoting.

    Every loop over the lanes is innermost and branch-free (the pivot search, the row
    swap and the masked updates are selects), so that it vectorises; each lane sees the
    operations of the textbook elimination in the same order (the first largest
    ``|A[r, k]|`` as pivot, ``l_rk = a_rk / a_kk``, ``a_rc -= l_rk a_kc``), so its factors do
    not depend on the other lanes or on the lane count.

    Parameters
    ----------
    A : ndarray of float64, shape (>= n, >= n, L)
        Overwritten with ``L`` (unit lower, below the diagonal) and ``U`` where `mask`.
    piv : ndarray of int64, shape (>= n, L)
        ``piv[k, l]``: the row swapped with row ``k`` at elimination step ``k``.
    ok : ndarray of uint8, shape (L,)
        Set to 0 where a pivot is exactly zero or not finite (singular), 1 otherwise
        (lanes without `mask` are left as they are).
    n : int
    mask : ndarray of uint8, shape (L,)
    """
    L = A.shape[2]
    best = np.empty(L)      # the one scratch row (the pivots go straight into piv)
    for l in range(L):
        ok[l] = 1 if mask[l] else ok[l]
    for k in range(n):
        # pivot row per lane: the first row with the largest |A[r, k]|; a lane outside
        # the mask keeps its earlier factors *and* pivots (its factors are still solved
        # with: overwriting its pivots with k made the solve of one lane depend on which
        # other lanes were refactored)
        for l in range(L):
            best[l] = abs(A[k, k, l])
            piv[k, l] = k if mask[l] else piv[k, l]
        for r in range(k + 1, n):
            for l in range(L):
                v = abs(A[r, k, l])
                gt = mask[l] != 0 and v > best[l]
                best[l] = v if gt else best[l]
                piv[k, l] = r if gt else piv[k, l]
        nsw = 0
        for l in range(L):
            bad = mask[l] != 0 and not (best[l] > 0.0 and best[l] < np.inf)
            ok[l] = 0 if bad else ok[l]
            nsw += 1 if (mask[l] and piv[k, l] != k) else 0
        if nsw > 0:     # swap row k with row piv[k, l] in each lane of the mask
            for c in range(n):
                for l in range(L):
                    pr = piv[k, l] if mask[l] else k
                    a = A[k, c, l]
                    b = A[pr, c, l]
                    A[pr, c, l] = a
                    A[k, c, l] = b
        for r in range(k + 1, n):
            for l in range(L):
                d = A[k, k, l]
                f = A[r, k, l] / d
                f = f if d != 0.0 else 0.0
                A[r, k, l] = f if mask[l] else A[r, k, l]
            # A[r, k] now holds the multiplier in the lanes of the mask (the others
            # compute with their old entry and keep their row)
            for c in range(k + 1, n):
                for l in range(L):
                    v = A[r, c, l] - A[r, k, l] * A[k, c, l]
                    A[r, c, l] = v if mask[l] else A[r, c, l]


@nb.njit(cache=True, error_model="numpy")
def lu_solve(A, piv, n, b, mask):
    """Solve ``A x = b`` in place (``b[:n, l]`` becomes ``x``) for every lane with ``mask[l]``.

    Parameters
    ----------
    A, piv : ndarray
        Factors from :func:`lu_factor`.
    n : int
    b : ndarray of float64, shape (>= n, L)
    mask : ndarray of uint8, shape (L,)
    """
    L = b.shape[1]
    # branch-free over the lanes (selects), as lu_factor
    for k in range(n):
        for l in range(L):
            p = piv[k, l] if mask[l] else k
            u = b[k, l]
            v = b[p, l]
            b[p, l] = u
            b[k, l] = v
    for r in range(1, n):
        for c in range(r):
            for l in range(L):
                v = b[r, l] - A[r, c, l] * b[c, l]
                b[r, l] = v if mask[l] else b[r, l]
    for r in range(n - 1, -1, -1):
        for c in range(r + 1, n):
            for l in range(L):
                v = b[r, l] - A[r, c, l] * b[c, l]
                b[r, l] = v if mask[l] else b[r, l]
        for l in range(L):
            v = b[r, l] / A[r, r, l]
            b[r, l] = v if mask[l] else b[r, l]
