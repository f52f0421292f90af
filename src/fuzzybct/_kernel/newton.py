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


@nb.njit(cache=True)
def lu_factor(A, piv, ok, n, mask):
    """LU-factor ``A[:n, :n, l]`` in place for every lane with ``mask[l]``, partial pivoting.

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
    for l in range(L):
        if mask[l]:
            ok[l] = 1
    for k in range(n):
        # pivot row per lane
        for l in range(L):
            best = abs(A[k, k, l])
            p = k
            for r in range(k + 1, n):
                v = abs(A[r, k, l])
                if v > best:
                    best = v
                    p = r
            # a lane outside the mask keeps its earlier factors *and* pivots (its
            # factors are still solved with: overwriting its pivots with k made the
            # solve of one lane depend on which other lanes were refactored)
            piv[k, l] = p if mask[l] else piv[k, l]
            if mask[l] and not (best > 0.0 and best < np.inf):
                ok[l] = 0
        for l in range(L):
            p = piv[k, l]
            if mask[l] and p != k:
                for c in range(n):
                    tmp = A[k, c, l]
                    A[k, c, l] = A[p, c, l]
                    A[p, c, l] = tmp
        for r in range(k + 1, n):
            for l in range(L):
                if mask[l]:
                    d = A[k, k, l]
                    fac = A[r, k, l] / d if d != 0.0 else 0.0
                    A[r, k, l] = fac
                    for c in range(k + 1, n):
                        A[r, c, l] -= fac * A[k, c, l]


@nb.njit(cache=True)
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
    for k in range(n):
        for l in range(L):
            p = piv[k, l]
            if mask[l] and p != k:
                tmp = b[k, l]
                b[k, l] = b[p, l]
                b[p, l] = tmp
    for r in range(1, n):
        for c in range(r):
            for l in range(L):
                if mask[l]:
                    b[r, l] -= A[r, c, l] * b[c, l]
    for r in range(n - 1, -1, -1):
        for c in range(r + 1, n):
            for l in range(L):
                if mask[l]:
                    b[r, l] -= A[r, c, l] * b[c, l]
        for l in range(L):
            if mask[l]:
                b[r, l] = b[r, l] / A[r, r, l]
