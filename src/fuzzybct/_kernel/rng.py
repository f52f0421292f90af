"""Counter-based standard normals (Philox4x32-10 and Box-Muller), a pure function of (key, counter).

A path ``p`` of a run with seed ``seed`` owns the 128-bit key
``SeedSequence(seed).spawn(paths)[p].generate_state(2, np.uint64)`` (the same as
``SeedSequence(seed, spawn_key=(p,))``), see :func:`path_keys`.  Every normal of the
path is then a pure function of that key, a 64-bit *stream* (which use of the random
numbers: a noise dimension, a tree level, ...) and a 64-bit *counter*, so results do not
depend on thread count, block size, chunking or the order in which values are asked for.

Construction
------------
One Philox4x32-10 block (Salmon, Moraes, Dror and Shaw, "Parallel random numbers: as
easy as 1, 2, 3", SC 2011) with

- the 64-bit Philox key = ``key0`` (split into two 32-bit words, low word first);
- the 128-bit counter = ``(counter_lo32, counter_hi32, w_lo32, w_hi32)`` with
  ``w = key1 XOR stream``,

gives four 32-bit words; ``(word0, word1)`` and ``(word2, word3)`` make two uniforms
``u = (floor(word_a / 2^5) 2^26 + floor(word_b / 2^6) + 1/2) / 2^53`` in ``(0, 1)``
(53 random bits, never 0 or 1), and Box-Muller turns them into two independent standard
normals ``sqrt(-2 ln u1) cos(2 pi u2)``, ``sqrt(-2 ln u1) sin(2 pi u2)``.  Distinct
``(key0, key1 ^ stream, counter)`` give distinct Philox inputs, hence (Philox being a
bijection of the counter for a fixed key) unrelated outputs.  Two paths collide only if
their ``key0`` agree (probability about ``paths^2 / 2^65``).

All arithmetic is on ``uint64`` (32 x 32 -> 64 bit products), branch-free, so the loop
over lanes in :func:`fill_normals` can vectorise.  The API (:func:`philox4x32`,
:func:`normal_pair`, :func:`normal`, :func:`fill_normals`, :func:`path_keys`) is frozen:
other kernel modules copy and rely on it.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from .fastmath import _fma, _sincos_small, flog

__all__ = ["philox4x32", "normal_pair", "normal", "fill_normals", "path_keys",
           "sincos_2pi", "normal_pair_lanes", "GRID_TAG", "grid_normals"]

_M0 = np.uint64(0xD2511F53)
_M1 = np.uint64(0xCD9E8D57)
_W0 = np.uint64(0x9E3779B9)
_W1 = np.uint64(0xBB67AE85)
_MASK32 = np.uint64(0xFFFFFFFF)
_S32 = np.uint64(32)
_S5 = np.uint64(5)
_S6 = np.uint64(6)
_TWO26 = 67108864.0
_INV53 = 1.0 / 9007199254740992.0
_TWOPI = 6.283185307179586


@nb.njit(cache=True, inline="always")
def philox4x32(c0, c1, c2, c3, k0, k1):
    """Philox4x32-10 block: four 32-bit counter words and two key words -> four words.

    Parameters
    ----------
    c0, c1, c2, c3, k0, k1 : uint64
        Counter and key words, each below ``2**32``.

    Returns
    -------
    tuple of 4 uint64
        The output words, each below ``2**32``.
    """
    for _ in range(10):
        p0 = _M0 * c0
        p1 = _M1 * c2
        hi0 = p0 >> _S32
        lo0 = p0 & _MASK32
        hi1 = p1 >> _S32
        lo1 = p1 & _MASK32
        c0 = hi1 ^ c1 ^ k0
        c1 = lo1
        c2 = hi0 ^ c3 ^ k1
        c3 = lo0
        k0 = (k0 + _W0) & _MASK32
        k1 = (k1 + _W1) & _MASK32
    return c0, c1, c2, c3


@nb.njit(cache=True, inline="always")
def normal_pair(key0, key1, stream, counter):
    """Two independent standard normals, a pure function of (key, stream, counter).

    Parameters
    ----------
    key0, key1 : uint64
        The path's 128-bit key (:func:`path_keys`).
    stream : uint64
        Which use of the numbers (noise dimension, tree level, ...).
    counter : uint64
        Index inside the stream.

    Returns
    -------
    (float, float)
    """
    w = key1 ^ stream
    r0, r1, r2, r3 = philox4x32(counter & _MASK32, counter >> _S32, w & _MASK32, w >> _S32,
                                key0 & _MASK32, key0 >> _S32)
    u1 = ((r0 >> _S5) * _TWO26 + (r1 >> _S6) + 0.5) * _INV53
    u2 = ((r2 >> _S5) * _TWO26 + (r3 >> _S6) + 0.5) * _INV53
    rad = np.sqrt(-2.0 * np.log(u1))
    ang = _TWOPI * u2
    return rad * np.cos(ang), rad * np.sin(ang)


@nb.njit(cache=True, inline="always")
def normal(key0, key1, stream, counter):
    """One standard normal: the first of :func:`normal_pair` at the same arguments."""
    z0, _ = normal_pair(key0, key1, stream, counter)
    return z0


@nb.njit(cache=True)
def fill_normals(keys, stream, counter0, out):
    """``out[j, l] = normal_pair(keys[l], stream, counter0 + j // 2)[j % 2]`` for every lane.

    Parameters
    ----------
    keys : ndarray of uint64, shape (L, 2)
        One key per lane.
    stream : uint64
    counter0 : uint64
        First counter.
    out : ndarray of float64, shape (n, L)
        Filled in place; ``n`` may be odd (the last pair's second value is dropped).
    """
    n, L = out.shape
    for j in range(0, n, 2):
        c = counter0 + np.uint64(j // 2)
        for l in range(L):
            z0, z1 = normal_pair(keys[l, 0], keys[l, 1], stream, c)
            out[j, l] = z0
            if j + 1 < n:
                out[j + 1, l] = z1


_TWOPI_HI = 6.283185307179586
_TWOPI_LO = 2.4492935982947064e-16  # 2 pi - _TWOPI_HI


@nb.njit(cache=True, error_model="numpy", inline="always")
def sincos_2pi(u):
    """``(sin 2 pi u, cos 2 pi u)`` for ``0 <= u <= 1``, branch-free (vectorisable).

    ``v = u - round(4 u) / 4`` is exact, ``r = 2 pi v`` lies in ``[-pi/4, pi/4]``;
    the quadrant ``round(4 u) mod 4`` rotates ``(sin r, cos r)`` by selects.
    """
    k = np.floor(4.0 * u + 0.5)
    v = u - 0.25 * k
    r = _fma(_TWOPI_HI, v, _TWOPI_LO * v)
    sn, cs = _sincos_small(r)
    q = np.int64(k)
    swap = (q & 1) == 1
    a = cs if swap else sn
    b = sn if swap else cs
    # quadrants 0..3: (sn, cs), (cs, -sn), (-sn, -cs), (-cs, sn)
    return a * (1.0 - np.float64(q & 2)), b * (1.0 - np.float64((q + 1) & 2))


@nb.njit(cache=True, error_model="numpy", inline="always")
def normal_pair_lanes(key0, key1, stream, counter):
    """:func:`normal_pair`'s construction with vectorisable ``log`` and ``sin``/``cos``
    (:mod:`fuzzybct._kernel.fastmath`, :func:`sincos_2pi`) instead of libm's.

    The same Philox block and uniforms as :func:`normal_pair`, so the two functions
    agree to a few ulps (not bit for bit); a loop over lanes calling this one
    vectorises.  Used for the kernel's ``"philox"`` increments (:func:`grid_normals`).
    """
    w = key1 ^ stream
    r0, r1, r2, r3 = philox4x32(counter & _MASK32, counter >> _S32, w & _MASK32, w >> _S32,
                                key0 & _MASK32, key0 >> _S32)
    u1 = ((r0 >> _S5) * _TWO26 + (r1 >> _S6) + 0.5) * _INV53
    u2 = ((r2 >> _S5) * _TWO26 + (r3 >> _S6) + 0.5) * _INV53
    rad = np.sqrt(-2.0 * flog(u1))
    sn, cs = sincos_2pi(u2)
    return rad * cs, rad * sn


GRID_TAG = np.uint64(0x47) << np.uint64(56)
"""Stream tag of the fixed-grid increments (``"philox"``); the Brownian tree uses 0x42."""


@nb.njit(cache=True, error_model="numpy", _nrt=False)
def grid_normals(k0, k1, k, sub, scale, out):
    """Step `k` of the ``"philox"`` increments, every lane.

    ``out[r, l] = scale * sum_j Z_r(k sub + j)`` over the `sub` substeps ``j`` (the kernel
    passes ``scale = sqrt(dt / sub)``: the increment itself; ``1 / sqrt(sub)`` gives
    standard normals), where
    ``Z_r(c)`` is half ``r % 2`` of :func:`normal_pair_lanes` of lane ``l``'s key, stream
    ``GRID_TAG | (r // 2)`` and counter ``c``: a pure function of (path key, noise
    column, step), so results do not depend on threads, lanes, blocks or chunks, and
    ``sub`` substeps of ``dt / sub`` add up to the increments of a run at ``dt`` with the
    same keys and ``sub`` times the steps (to rounding).

    Parameters
    ----------
    k0, k1 : ndarray of uint64, shape (L,)
        The two words of each lane's key, each contiguous (a strided ``(L, 2)`` key
        array keeps the lane loop from vectorising: 13 against 4 ns a normal).
    k : int
        Step index (``t_k = k dt``).
    sub : int
        Substeps per step (``brownian_substeps``).
    scale : float
        Factor of the sums.
    out : ndarray, shape (R', L)
        ``R'`` even (the noise columns rounded up to even: the second half of the last
        pair is written to the extra row).
    """
    R, L = out.shape
    for c in range(0, R - 1, 2):
        stream = GRID_TAG | np.uint64(c // 2)
        oa = out[c]
        ob = out[c + 1]
        # the sum from 0.0 in the order of the substeps, times `scale` with the last one
        # (times 1.0, exact, before): one pass over the rows at ``sub = 1``, not three
        for j in range(sub):
            cnt = np.uint64(k * sub + j)
            fac = scale if j == sub - 1 else 1.0
            if j == 0:
                for l in range(L):
                    z0, z1 = normal_pair_lanes(k0[l], k1[l], stream, cnt)
                    oa[l] = (0.0 + z0) * fac
                    ob[l] = (0.0 + z1) * fac
            else:
                for l in range(L):
                    z0, z1 = normal_pair_lanes(k0[l], k1[l], stream, cnt)
                    oa[l] = (oa[l] + z0) * fac
                    ob[l] = (ob[l] + z1) * fac


def path_keys(seed: int, start: int, stop: int | None = None) -> np.ndarray:
    """Keys of paths ``start .. stop-1`` of a run with `seed` (paths ``0 .. start-1`` if `stop` is None).

    Path ``p`` gets ``SeedSequence(seed, spawn_key=(p,)).generate_state(2, np.uint64)``,
    which is ``SeedSequence(seed).spawn(paths)[p]``'s state, so a chunk of paths can be
    keyed without the others.

    Parameters
    ----------
    seed : int
        Non-negative run seed.
    start, stop : int

    Returns
    -------
    ndarray of uint64, shape (stop - start, 2)
    """
    if stop is None:
        start, stop = 0, start
    if int(seed) < 0:
        raise ValueError(f"seed = {seed}: must be a non-negative integer")
    if not 0 <= start <= stop:
        raise ValueError(f"paths {start}..{stop}: need 0 <= start <= stop")
    out = np.empty((stop - start, 2), dtype=np.uint64)
    for k, p in enumerate(range(start, stop)):
        out[k] = np.random.SeedSequence(int(seed), spawn_key=(p,)).generate_state(2, np.uint64)
    return out
