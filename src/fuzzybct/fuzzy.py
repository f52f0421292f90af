"""Gaussian fuzzy basis functions of the fuzzy logic system, eq. (8) (ruling R5).

Rule ``r`` (``r = 1..P``) uses the same centre ``c_r`` in every input
dimension and Gaussian memberships of one width ``w``:

    Phi_r(x) = prod_j exp(-(x_j - c_r)^2 / (2 w^2))
               / sum_r' prod_j exp(-(x_j - c_r')^2 / (2 w^2)).

Because the centre is shared by all dimensions,
``sum_j (x_j - c)^2 = d (m - c)^2 + (S2 - d m^2)`` with ``m = S1 / d``,
``S1 = sum_j x_j`` and ``S2 = sum_j x_j^2``. The second term is the same for
every rule and cancels in the normalisation, so

    Phi_r(x) = softmax_r( -d (m - c_r)^2 / (2 w^2) ),

a one-dimensional Gaussian basis of the input mean. Everything here is
computed in that form with the max-shift of log-sum-exp: the rule whose
centre ``c*`` is nearest to ``m`` gets log-weight exactly 0 and rule ``r``
gets ``-d ((m - c_r)^2 - (m - c*)^2) / (2 w^2)``, formed as
``-(c* - c_r) ((m - c_r) + (m - c*)) d / (2 w^2)`` (a finite negative number
or ``-inf``, never a difference of huge squares). So no input of finite mean
gives 0/0 or NaN, whatever the dimension ``d`` and however large the inputs
(``|x| = 1e300`` still picks the extreme centre).

Contents
--------
GaussianBasis
    The basis as a validated frozen object (numpy, any batch shape).
CENTERS_DRIFT, CENTERS_DIFFUSION
    The two centre sets of Section VI.
basis_norm_sq, basis_norm_sq_from_sums
    Compiled (numba) ``||Phi(x)||^2`` for the simulation kernel.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numba
import fuzzybct._numba_cache  # noqa: F401,E402 - before any cached function (stamps)
import numpy as np

from fuzzybct.errors import ScenarioError

__all__ = [
    "CENTERS_DRIFT",
    "CENTERS_DIFFUSION",
    "GaussianBasis",
    "basis_norm_sq",
    "basis_norm_sq_from_sums",
]

#: Centres of the first membership functions (drift approximators Phi_ij1), Section VI.
CENTERS_DRIFT = (-1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5)
#: Centres of the second membership functions (diffusion approximators Phi_ij2), Section VI.
CENTERS_DIFFUSION = (-2.0, -1.5, -0.5, 0.0, 0.5, 1.5, 2.0)


@dataclass(frozen=True)
class GaussianBasis:
    """Normalised Gaussian fuzzy basis ``Phi(x)`` of Eq. (8) (ruling R5).

    Parameters
    ----------
    centers : sequence of float
        Rule centres ``c_1..c_P`` (non-empty, finite, 1-D); rule ``r`` uses
        ``c_r`` in every input dimension. Stored as a tuple of floats.
    width : float, default 1.0
        Gaussian width ``w > 0`` of every membership
        ``exp(-(x_j - c_r)^2 / (2 w^2))``; ``1 / (2 w^2)`` must be a positive
        finite float.

    Raises
    ------
    ScenarioError
        Field ``fuzzy.centers`` or ``fuzzy.width`` for a bad value.

    Notes
    -----
    Computed as ``softmax_r(-d (m - c_r)^2 / (2 w^2))`` with ``m`` the mean of
    the ``d`` inputs (see the module docstring), which equals the product /
    sum of eq. (8) exactly in real arithmetic and never gives NaN for finite
    inputs.
    """

    centers: tuple
    width: float = 1.0

    def __post_init__(self):
        raw = self.centers
        try:
            arr = np.asarray(raw, dtype=np.float64)
        except (TypeError, ValueError):
            raise ScenarioError("must be a list of numbers", field="fuzzy.centers",
                                value=raw) from None
        if arr.ndim != 1:
            raise ScenarioError("must be a 1-D list of numbers", field="fuzzy.centers",
                                value=raw)
        if arr.size == 0:
            raise ScenarioError("must not be empty", field="fuzzy.centers", value=raw)
        if not np.all(np.isfinite(arr)):
            raise ScenarioError("must all be finite", field="fuzzy.centers", value=raw)
        w = self.width
        if isinstance(w, bool) or not isinstance(w, numbers.Real):
            raise ScenarioError("must be a real number", field="fuzzy.width", value=w)
        wf = float(w)
        if not (math.isfinite(wf) and wf > 0.0):
            raise ScenarioError("must be a finite number > 0", field="fuzzy.width", value=w)
        den = 2.0 * wf * wf
        if not (0.0 < den < math.inf and 0.0 < 1.0 / den < math.inf):
            raise ScenarioError("is too small or too large: 1/(2 width^2) must be a "
                                "positive finite float", field="fuzzy.width", value=w)
        object.__setattr__(self, "centers", tuple(float(c) for c in arr))
        object.__setattr__(self, "width", wf)

    @property
    def n_rules(self) -> int:
        """Number of rules ``P``."""
        return len(self.centers)

    @property
    def centers_array(self) -> np.ndarray:
        """Centres as a fresh float64 array (for compiled kernels)."""
        return np.array(self.centers, dtype=np.float64)

    @property
    def inv2w2(self) -> float:
        """``1 / (2 width^2)``, the argument of the compiled kernels."""
        return 1.0 / (2.0 * self.width * self.width)

    def _log_weights(self, X: np.ndarray) -> np.ndarray:
        """Max-shifted log-weights, shape ``(..., P)``; the largest is exactly 0."""
        d = X.shape[-1]
        c = self.centers_array
        if d == 0:  # empty product: every rule has weight 1
            return np.zeros(X.shape[:-1] + (c.size,))
        m = np.sum(X, axis=-1) / d
        if not np.all(np.isfinite(m)):  # the sum overflowed: sum x_j / d instead
            m = np.where(np.isfinite(m), m, np.sum(X / d, axis=-1))
        # nearest centre c*; a tie in floating point (m so large that m - c_r
        # rounds to the same value for several r) goes to the extreme centre
        # on m's side, which is the true nearest one
        dist = np.abs(m[..., None] - c)                     # (..., P)
        tied = dist == np.min(dist, axis=-1, keepdims=True)
        cstar = np.where(m >= 0.0,
                         np.max(np.where(tied, c, -np.inf), axis=-1),
                         np.min(np.where(tied, c, np.inf), axis=-1))[..., None]
        # (m - c)^2 - (m - c*)^2, from the difference of the centres
        delta = (cstar - c) * ((m[..., None] - c) + (m[..., None] - cstar))
        delta = np.where(c == cstar, 0.0, delta)
        k = d * self.inv2w2
        # clip rounding-level negatives (near ties) at 0 so that k = inf is safe
        lw = np.where(delta == 0.0, 0.0, np.minimum(0.0, -k * delta))
        return np.where(np.isfinite(m)[..., None], lw, np.nan)

    def __call__(self, X) -> np.ndarray:
        """Normalised basis ``Phi(X)`` (Eq. (8)).

        Parameters
        ----------
        X : array_like, shape (..., d)
            Inputs; the last axis is the input vector.

        Returns
        -------
        ndarray, shape (..., P)
            ``Phi``, non-negative, summing to 1 over the last axis. NaN only
            where an input is NaN or infinite.

        Raises
        ------
        ValueError
            If `X` is 0-dimensional.
        """
        X = np.asarray(X, dtype=np.float64)
        if X.ndim == 0:
            raise ValueError("X must have shape (..., d), got a scalar")
        with np.errstate(all="ignore"):
            e = np.exp(self._log_weights(X))
            return e / np.sum(e, axis=-1, keepdims=True)

    def norm(self, X, power: float = 2.0):
        """``||Phi(X)||^power`` (Euclidean norm over the rules).

        Used as ``||Phi_j1||^(4/3)`` and ``||Phi_j2||^2`` (ruling R5).

        Parameters
        ----------
        X : array_like, shape (..., d)
            Inputs.
        power : float, default 2.0
            Exponent of the norm.

        Returns
        -------
        float or ndarray, shape (...)
            ``(sum_r Phi_r^2)^(power/2)``; a float for a 1-D `X`.
        """
        X = np.asarray(X, dtype=np.float64)
        if X.ndim == 0:
            raise ValueError("X must have shape (..., d), got a scalar")
        with np.errstate(all="ignore"):
            e = np.exp(self._log_weights(X))
            nsq = np.sum(e * e, axis=-1) / np.sum(e, axis=-1) ** 2
            out = nsq ** (0.5 * power)
        return float(out) if out.ndim == 0 else out


@numba.njit(cache=True)
def _norm_sq_of_mean(m, k, centers, work):
    """``||Phi||^2`` for input mean `m` and ``k = d / (2 w^2)``; Phi into `work` if it fits."""
    p = centers.shape[0]
    # nearest centre c*, floating-point ties to the extreme centre on m's side
    dmin = np.inf
    cstar = np.nan
    for r in range(p):
        dist = abs(m - centers[r])
        c = centers[r]
        if dist < dmin:
            dmin = dist
            cstar = c
        elif dist == dmin and ((m >= 0.0 and c > cstar) or (m < 0.0 and c < cstar)):
            cstar = c
    if not dmin < np.inf:  # NaN or infinite mean
        if work.shape[0] >= p:
            work[:p] = np.nan
        return np.nan
    se = 0.0
    se2 = 0.0
    store = work.shape[0] >= p
    for r in range(p):
        c = centers[r]
        if c == cstar:
            e = 1.0
        else:
            delta = (cstar - c) * ((m - c) + (m - cstar))  # (m-c)^2 - (m-c*)^2
            if delta <= 0.0:  # rounding-level near tie
                e = 1.0
            else:
                e = np.exp(-k * delta)
        se += e
        se2 += e * e
        if store:
            work[r] = e
    if store:
        for r in range(p):
            work[r] /= se
    return se2 / (se * se)


@numba.njit(cache=True)
def basis_norm_sq_from_sums(s1, s2, d, centers, inv2w2):
    """``||Phi(x)||^2`` of Eq. (8) from the input sums (compiled).

    Parameters
    ----------
    s1 : float
        ``S1 = sum_j x_j`` (finite).
    s2 : float
        ``S2 = sum_j x_j^2``. Accepted for the kernel's interface but not
        used: it enters every rule's log-weight by the same amount and
        cancels exactly in the normalisation (module docstring), so drift in
        an incrementally updated ``S2`` cannot affect the result.
    d : int
        Input dimension (``d = 0`` gives the uniform basis, ``1/P``).
    centers : ndarray of float64, shape (P,)
        Rule centres.
    inv2w2 : float
        ``1 / (2 w^2)``, positive and finite (``GaussianBasis.inv2w2``).

    Returns
    -------
    float
        ``sum_r Phi_r^2``, in ``[1/P, 1]``; NaN if `s1` is not finite.
    """
    p = centers.shape[0]
    if d == 0:
        return 1.0 / p
    return _norm_sq_of_mean(s1 / d, d * inv2w2, centers, centers[:0])


@numba.njit(cache=True)
def basis_norm_sq(x, centers, inv2w2, work):
    """``||Phi(x)||^2`` of Eq. (8) for one input vector (compiled).

    Log-domain evaluation with one ``exp`` per rule: the log-weight of rule
    ``r`` is ``-d (m - c_r)^2 / (2 w^2)`` up to a common constant, with
    ``m = sum_j x_j / d``, shifted so that the largest is 0.

    Parameters
    ----------
    x : ndarray of float64, shape (d,)
        Input vector.
    centers : ndarray of float64, shape (P,)
        Rule centres.
    inv2w2 : float
        ``1 / (2 w^2)``, positive and finite.
    work : ndarray of float64, shape (>= P,)
        Scratch space; if it has at least ``P`` entries, ``work[:P]`` receives
        the normalised basis ``Phi(x)``. A zero-length array skips that.

    Returns
    -------
    float
        ``sum_r Phi_r(x)^2``, in ``[1/P, 1]``; NaN (and NaN in ``work``) if an
        input is NaN or infinite.
    """
    d = x.shape[0]
    p = centers.shape[0]
    if d == 0:
        if work.shape[0] >= p:
            for r in range(p):
                work[r] = 1.0 / p
        return 1.0 / p
    s1 = 0.0
    for j in range(d):
        s1 += x[j]
    m = s1 / d
    if not np.isfinite(m):  # the sum overflowed (or an input is not finite)
        m = 0.0
        for j in range(d):
            m += x[j] / d
    return _norm_sq_of_mean(m, d * inv2w2, centers, work)
