"""Performance functions (funnels) and the error transformation of the paper.

A performance function ``sigma(t)`` bounds the bipartite consensus error,
``|z_i1(t)| < sigma(t)``. The paper's finite-time performance function (FTPF,
Definition 3, Lemma 4) reaches its final width ``sigma_inf`` at a preset
settling time ``T_s`` and stays there. The error transformation of eq. (12)
maps the constrained error ``z`` in ``(-sigma, sigma)`` to an unconstrained
``e* = tan(pi z / (2 sigma))``; eq. (15) needs its gain ``xi`` and the funnel
term ``beta``.

Classes
-------
ImprovedFTPF
    Lemma 4 (ruling R1): ``(s0 - sinf) exp(-k t / (Ts - t)) + sinf``.
ClassicFTPF
    The comparison FTPF of refs [25]-[28] as inferred in ruling R2 (k = 1).
PolynomialFTPF
    ``(s0 - sinf) (1 - t / Ts)^p + sinf`` (finite time, only ``C^(p-1)``).
ExponentialPPF
    The classic prescribed performance function ``(s0 - sinf) exp(-l t) + sinf``
    (never settles).

Contract for adding a performance function
------------------------------------------
Like scipy's ``OdeSolver``, :class:`PerformanceFunction` is meant to be
extended. A new kind must do the following.

1. Subclass :class:`PerformanceFunction` as a ``@dataclass(frozen=True)`` whose
   fields are the user's parameters. Validate every field in
   ``__post_init__`` and refuse bad values with
   :class:`fuzzybct.errors.ScenarioError` whose ``field`` is
   ``"performance.<name>"``, whose ``value`` is the offending value and whose
   message states the rule (use :func:`_check_real` and
   :func:`_check_levels`). Store the validated values as Python floats (use
   ``object.__setattr__``).
2. Provide the attributes ``sigma0`` (``sigma(0)``), ``sigma_inf`` (the final
   width, ``> 0``) and ``settling_time`` (the time from which
   ``sigma == sigma_inf`` exactly, or ``None`` if it never settles).
3. Implement ``_derivative(t, order)``: ``t`` is a float64 ndarray (any
   shape), ``order`` an int ``>= 0``; return an ndarray of the same shape with
   the ``order``-th time derivative (``order == 0`` is ``sigma`` itself). It
   must be analytic (no finite differences), return exactly ``sigma_inf``
   (order 0) and exactly ``0.0`` (order >= 1) for ``t >= settling_time``,
   propagate NaN, and never produce ``inf * 0`` or an overflow for finite
   ``t`` in ``[0, inf)`` where the true value is finite (work in the log
   domain where powers of small numbers meet exponentials). ``sigma(0)`` must
   equal ``sigma0`` exactly: use :func:`_amplitude` for ``sigma0 - sigma_inf``
   and return ``sigma0`` where the shape factor is exactly 1.
   Base-class methods ``__call__`` and ``derivative`` do the conversion of
   scalars and arrays.
4. Give the class a new integer class attribute ``kind_id``, a ``params``
   property returning a fresh float64 array in the layout
   ``[sigma0, sigma_inf, settling_time (inf if none), shape, amplitude]``, and
   extend :func:`ftpf_eval` (the compiled scalar evaluator that the simulation
   kernel calls) with the new ``kind_id``. ``ftpf_eval`` must agree with
   ``__call__`` and ``derivative(t, 1)`` to rounding.
5. Provide ``label`` (a short human-readable text for figure legends) and
   register the class under a lower-case name in ``_REGISTRY`` so that
   :func:`performance_from_config` can build it.
6. Add it to the hypothesis strategies (``ftpfs`` / ``any_pf``) and the
   parametrised lists of ``tests/test_performance.py``: Definition 3 where it
   applies, derivatives against finite differences, agreement with
   ``ftpf_eval``, refusals.

Conventions for ``t``
---------------------
``t < 0`` is not refused: the closed-form expression of ``[0, T_s)`` is
evaluated there (a smooth extension with ``sigma(t) > sigma0``); the
simulation never asks for it. ``t = +inf`` gives ``sigma_inf``; NaN gives
NaN; ``t = -inf`` gives NaN (FTPFs of Lemma 4's form) or ``inf``.
"""

from __future__ import annotations

import math
import numbers
import dataclasses
from abc import ABC, abstractmethod
from dataclasses import dataclass
from functools import lru_cache
from typing import ClassVar

import numba
import fuzzybct._numba_cache  # noqa: F401,E402 - before any cached function (stamps)
import numpy as np

from fuzzybct.errors import ScenarioError

__all__ = [
    "KIND_IMPROVED",
    "KIND_CLASSIC",
    "KIND_POLYNOMIAL",
    "KIND_EXPONENTIAL",
    "PerformanceFunction",
    "ImprovedFTPF",
    "ClassicFTPF",
    "PolynomialFTPF",
    "ExponentialPPF",
    "ftpf_eval",
    "performance_from_config",
    "transform_error",
    "inverse_transform",
    "xi",
    "beta",
]

#: ``kind_id`` of :class:`ImprovedFTPF` (Lemma 4).
KIND_IMPROVED = 0
#: ``kind_id`` of :class:`ClassicFTPF` (ruling R2, k = 1).
KIND_CLASSIC = 1
#: ``kind_id`` of :class:`PolynomialFTPF`.
KIND_POLYNOMIAL = 2
#: ``kind_id`` of :class:`ExponentialPPF`.
KIND_EXPONENTIAL = 3


# --------------------------------------------------------------------------
# validation helpers
# --------------------------------------------------------------------------

def _check_real(name: str, value: object) -> float:
    """Return `value` as a finite float or raise ScenarioError for ``performance.<name>``."""
    field = f"performance.{name}"
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ScenarioError("must be a real number", field=field, value=value)
    v = float(value)
    if not math.isfinite(v):
        raise ScenarioError("must be a finite number", field=field, value=value)
    return v


def _check_levels(sigma0: object, sigma_inf: object) -> tuple[float, float]:
    """Validate ``sigma0 > sigma_inf > 0`` (Definition 3, Lemma 4)."""
    s0 = _check_real("sigma0", sigma0)
    sinf = _check_real("sigma_inf", sigma_inf)
    if not sinf > 0.0:
        raise ScenarioError(
            "must be > 0 (Definition 3: the final funnel width is positive)",
            field="performance.sigma_inf", value=sigma_inf)
    if not s0 > sinf:
        raise ScenarioError(
            f"must be < sigma0 = {s0!r} (Lemma 4 needs sigma0 > sigma_inf > 0)",
            field="performance.sigma_inf", value=sigma_inf)
    return s0, sinf


def _check_positive(name: str, value: object, rule: str) -> float:
    v = _check_real(name, value)
    if not v > 0.0:
        raise ScenarioError(rule, field=f"performance.{name}", value=value)
    return v


def _amplitude(sigma0: float, sigma_inf: float) -> float:
    """Amplitude ``A ~= sigma0 - sigma_inf`` with ``sigma_inf + A <= sigma0``.

    ``A`` is nudged by an ulp so that ``fl(sigma_inf + A) == sigma0`` where
    such an ``A`` exists (all but rare rounding ties, e.g.
    ``sigma0 = 1 + 2**-52``, ``sigma_inf = 2**-53``); otherwise the largest
    ``A`` with ``fl(sigma_inf + A) < sigma0``. Together with returning
    ``sigma0`` where the shape factor is exactly 1 (at ``t = 0``), this makes
    ``sigma(0) == sigma0`` exact and ``sigma`` non-increasing in floating
    point.
    """
    a = sigma0 - sigma_inf
    while sigma_inf + a > sigma0:
        a = math.nextafter(a, -math.inf)
    if sigma_inf + a < sigma0:
        up = math.nextafter(a, math.inf)
        if sigma_inf + up == sigma0:
            return up
    return a


def _as_float_array(t: object) -> tuple[np.ndarray, bool]:
    arr = np.asarray(t, dtype=np.float64)
    return arr, arr.ndim == 0


# --------------------------------------------------------------------------
# base class
# --------------------------------------------------------------------------

class PerformanceFunction(ABC):
    """Base class of performance functions ``sigma(t)``; see the module contract.

    Attributes
    ----------
    sigma0 : float
        ``sigma(0)``.
    sigma_inf : float
        Final width, ``> 0``.
    settling_time : float or None
        Time from which ``sigma == sigma_inf`` exactly; ``None`` if never.
    kind_id : int
        Identifier of the kind for :func:`ftpf_eval`.
    params : ndarray of float64, shape (5,)
        ``[sigma0, sigma_inf, settling_time or inf, shape, amplitude]`` for
        :func:`ftpf_eval`.
    label : str
        Short human-readable description for figure legends.
    """

    kind_id: ClassVar[int] = -1
    sigma0: float
    sigma_inf: float

    def __call__(self, t):
        """Evaluate ``sigma(t)``.

        Parameters
        ----------
        t : float or array_like
            Time(s) in seconds.

        Returns
        -------
        float or ndarray
            ``sigma(t)``; a float for scalar `t`, else an array of ``t``'s shape.
        """
        return self.derivative(t, 0)

    def derivative(self, t, order: int = 1):
        """Analytic time derivative ``d^order sigma / dt^order``.

        Parameters
        ----------
        t : float or array_like
            Time(s) in seconds.
        order : int, default 1
            Derivative order, ``>= 0`` (0 gives ``sigma`` itself).

        Returns
        -------
        float or ndarray
            The derivative; a float for scalar `t`, else an array of ``t``'s shape.

        Raises
        ------
        ValueError
            If `order` is not an integer ``>= 0``.
        """
        if isinstance(order, bool) or not isinstance(order, numbers.Integral) or order < 0:
            raise ValueError(f"order must be an integer >= 0, got {order!r}")
        arr, scalar = _as_float_array(t)
        with np.errstate(all="ignore"):
            out = self._derivative(arr, int(order))
        return float(out) if scalar else out

    @abstractmethod
    def _derivative(self, t: np.ndarray, order: int) -> np.ndarray:
        """Order-`order` derivative on a float64 array (see contract item 3)."""

    @property
    @abstractmethod
    def params(self) -> np.ndarray:
        """Parameter vector for :func:`ftpf_eval` (see contract item 4)."""

    @property
    @abstractmethod
    def label(self) -> str:
        """Human-readable text for figure legends."""


# --------------------------------------------------------------------------
# FTPFs of the form A exp(-k t / (Ts - t)) + sinf
# --------------------------------------------------------------------------

@lru_cache(maxsize=None)
def _ftpf_coefficients(order: int) -> tuple[int, ...]:
    """Integer coefficients ``b_j`` of the FTPF derivative polynomial.

    With ``u = Ts - t``, ``w = 1/u``, ``a = k Ts`` and ``s = k t / u``,
    ``d^n/dt^n exp(-s) = exp(-s) w^n sum_{j=1..n} b_{n,j} (a w)^j`` for
    ``n >= 1``, with ``b_{0,0} = 1`` and
    ``b_{n+1,j} = (n + j) b_{n,j} - b_{n,j-1}`` (from ``d/dt = w^2 d/dw``).
    Returns ``(b_{n,0}, ..., b_{n,n})``.
    """
    b = [1]
    for n in range(order):
        nxt = [0] * (n + 2)
        for j in range(n + 2):
            cur = b[j] if j <= n else 0
            prev = b[j - 1] if j >= 1 else 0
            nxt[j] = (n + j) * cur - prev
        b = nxt
    return tuple(b)


def _ftpf_derivative(t: np.ndarray, order: int, sigma0: float, sigma_inf: float,
                     amp: float, ts: float, rate: float) -> np.ndarray:
    """``d^order/dt^order [amp exp(-rate t/(ts - t)) + sigma_inf]``, 0 / sinf for t >= ts.

    Every term ``b_j exp(-s) w^n (a w)^j`` is evaluated as
    ``sign(b_j) exp(log|b_j| + n log w + j log(a w) - s)``, and the sum as
    ``sign(S) exp(e_max + log|A S|)`` with ``S = sum_j sign(b_j) exp(e_j -
    e_max)``. So the powers of ``1/(Ts - t)`` never overflow, ``inf * 0``
    never occurs as ``t -> Ts``, and a true value beyond the float range comes
    out as ``+-inf``, not NaN.
    """
    out = np.full(t.shape, sigma_inf if order == 0 else 0.0)
    before = ~(t >= ts)  # includes NaN, which then propagates
    if not np.any(before):
        return out
    tb = t[before]
    u = ts - tb                     # > 0 exactly for tb < ts (gradual underflow)
    s = rate * tb / u
    if order == 0:
        e = np.exp(-s)
        out[before] = np.where(e == 1.0, sigma0, sigma_inf + amp * e)
        return out
    lu = np.log(u)
    la = math.log(rate) + math.log(ts)   # log(a), a = rate * ts
    law = la - lu                         # log(a w)
    terms = [(math.copysign(1.0, bj), math.log(abs(bj)) + order * (-lu) + j * law - s)
             for j, bj in enumerate(_ftpf_coefficients(order)) if bj != 0]
    # factor out the largest term: amp * sum = sign * exp(emax + log|amp * S|)
    emax = terms[0][1]
    for _, e in terms[1:]:
        emax = np.maximum(emax, e)
    dead = emax == -np.inf                # every term underflows (s = inf)
    shift = np.where(dead, 0.0, emax)
    acc = np.zeros_like(tb)
    for sign, e in terms:
        acc += sign * np.exp(e - shift)
    acc *= amp
    val = np.copysign(np.exp(shift + np.log(np.abs(acc))), acc)
    out[before] = np.where(dead, 0.0, val)
    return out


class _RationalExpFTPF(PerformanceFunction):
    """Shared code of the FTPFs ``A exp(-k t/(Ts - t)) + sinf`` (k = ``rate``)."""

    settling_time: float
    rate: float

    def _derivative(self, t, order):
        return _ftpf_derivative(t, order, self.sigma0, self.sigma_inf, self._amp,
                                self.settling_time, self.rate)

    @property
    def params(self) -> np.ndarray:
        return np.array([self.sigma0, self.sigma_inf, self.settling_time,
                         self.rate, self._amp], dtype=np.float64)

    @property
    def _amp(self) -> float:
        return _amplitude(self.sigma0, self.sigma_inf)


@dataclass(frozen=True)
class ImprovedFTPF(_RationalExpFTPF):
    r"""The paper's improved finite-time performance function (Lemma 4, ruling R1).

    .. math::

        \sigma(t) = (\sigma_0 - \sigma_\infty)\, e^{-\varsigma t / (T_s - t)}
                    + \sigma_\infty \quad (0 \le t < T_s), \qquad
        \sigma(t) = \sigma_\infty \quad (t \ge T_s).

    The printed exponent ``varsigma (1 - Ts / (Ts - t))`` equals
    ``-varsigma t / (Ts - t)``.

    Parameters
    ----------
    sigma0 : float
        Initial width ``sigma(0)``; ``> sigma_inf``.
    sigma_inf : float
        Final width, ``> 0``.
    rate : float
        The paper's ``varsigma``; ``>= 1`` (Lemma 4).
    settling_time : float
        ``T_s > 0``; ``sigma == sigma_inf`` exactly for ``t >= T_s``.
    allow_rate_below_one : bool, default False
        Accept ``0 < rate < 1`` (still an FTPF mathematically, but outside the
        range of Lemma 4).

    Raises
    ------
    ScenarioError
        If a parameter is not finite or breaks ``sigma0 > sigma_inf > 0``,
        ``settling_time > 0`` or ``rate >= 1`` (``> 0`` with the flag).

    Notes
    -----
    Every derivative is analytic: with ``u = Ts - t``, ``w = 1/u``,
    ``a = rate Ts``, ``d^n sigma/dt^n = A exp(-rate t/u) w^n
    sum_j b_{n,j} (a w)^j`` with integer ``b`` (:func:`_ftpf_coefficients`),
    evaluated in the log domain; all derivatives tend to 0 as ``t -> Ts``
    (Lemma 4) and are exactly 0 for ``t >= Ts``.

    References
    ----------
    Lemma 4 and Definition 3 of the paper; ruling R1 of DESIGN.md.
    """

    sigma0: float
    sigma_inf: float
    rate: float
    settling_time: float
    allow_rate_below_one: bool = False

    kind_id: ClassVar[int] = KIND_IMPROVED

    def __post_init__(self):
        s0, sinf = _check_levels(self.sigma0, self.sigma_inf)
        ts = _check_positive("settling_time", self.settling_time,
                             "must be > 0 (Lemma 4: the settling time T_s)")
        if not isinstance(self.allow_rate_below_one, (bool, np.bool_)):
            raise ScenarioError("must be true or false",
                                field="performance.allow_rate_below_one",
                                value=self.allow_rate_below_one)
        rate = _check_real("rate", self.rate)
        if self.allow_rate_below_one:
            if not rate > 0.0:
                raise ScenarioError("must be > 0", field="performance.rate",
                                    value=self.rate)
        elif not rate >= 1.0:
            raise ScenarioError(
                "must be >= 1 (Lemma 4: varsigma >= 1; set "
                "allow_rate_below_one to accept 0 < rate < 1)",
                field="performance.rate", value=self.rate)
        object.__setattr__(self, "sigma0", s0)
        object.__setattr__(self, "sigma_inf", sinf)
        object.__setattr__(self, "settling_time", ts)
        object.__setattr__(self, "rate", rate)
        object.__setattr__(self, "allow_rate_below_one", bool(self.allow_rate_below_one))

    @property
    def label(self) -> str:
        return (f"improved FTPF (Lemma 4), rate={self.rate:g}, "
                f"Ts={self.settling_time:g} s")


@dataclass(frozen=True)
class ClassicFTPF(_RationalExpFTPF):
    r"""Comparison FTPF: inferred form of refs [25]-[28] (ruling R2).

    .. math::

        \sigma(t) = (\sigma_0 - \sigma_\infty)\, e^{1 - T_s / (T_s - t)}
                    + \sigma_\infty \quad (0 \le t < T_s), \qquad
        \sigma_\infty \quad (t \ge T_s),

    i.e. :class:`ImprovedFTPF` with ``rate = 1`` fixed. The references were
    not available; this form is an inference from the paper's Remark 1 and
    Figs. 4 and 12, and is labelled so.

    Parameters
    ----------
    sigma0 : float
        Initial width ``sigma(0)``; ``> sigma_inf``.
    sigma_inf : float
        Final width, ``> 0``.
    settling_time : float
        ``T_s > 0``.

    Raises
    ------
    ScenarioError
        If a parameter is not finite or breaks ``sigma0 > sigma_inf > 0`` or
        ``settling_time > 0``.

    References
    ----------
    Lemma 4 with ``varsigma = 1``; ruling R2 of DESIGN.md (inferred form of
    refs [25]-[28]).
    """

    sigma0: float
    sigma_inf: float
    settling_time: float

    kind_id: ClassVar[int] = KIND_CLASSIC
    rate: ClassVar[float] = 1.0

    def __post_init__(self):
        s0, sinf = _check_levels(self.sigma0, self.sigma_inf)
        ts = _check_positive("settling_time", self.settling_time,
                             "must be > 0 (the settling time T_s)")
        object.__setattr__(self, "sigma0", s0)
        object.__setattr__(self, "sigma_inf", sinf)
        object.__setattr__(self, "settling_time", ts)

    @property
    def label(self) -> str:
        return (f"classic FTPF (inferred form of refs [25]-[28]), "
                f"Ts={self.settling_time:g} s")


# --------------------------------------------------------------------------
# polynomial FTPF and exponential PPF
# --------------------------------------------------------------------------

@dataclass(frozen=True)
class PolynomialFTPF(PerformanceFunction):
    r"""Polynomial finite-time performance function (ruling R2, for comparison).

    .. math::

        \sigma(t) = (\sigma_0 - \sigma_\infty)(1 - t/T_s)^p + \sigma_\infty
        \quad (0 \le t < T_s), \qquad \sigma_\infty \quad (t \ge T_s).

    Parameters
    ----------
    sigma0 : float
        Initial width; ``> sigma_inf``.
    sigma_inf : float
        Final width, ``> 0``.
    settling_time : float
        ``T_s > 0``.
    power : int, default 3
        Integer ``p >= 1`` (a float with an integer value is accepted).

    Raises
    ------
    ScenarioError
        If a parameter is not finite, breaks ``sigma0 > sigma_inf > 0`` or
        ``settling_time > 0``, or `power` is not an integer ``>= 1``.

    Notes
    -----
    This is only ``C^(p-1)``, not smooth as Definition 3 asks: derivatives of
    order ``< p`` tend to 0 at ``Ts``; the derivative of order ``p`` is the
    constant ``A p! (-1/Ts)^p`` on ``[0, Ts)`` and jumps to 0 at ``Ts``
    (right-continuous convention: the value at ``t = Ts`` is 0); orders
    ``> p`` are 0 on both sides (``p = 1`` gives a jump of ``dsigma/dt``).
    Non-integer ``p`` is refused because the derivatives of order ``> p``
    would then be unbounded as ``t -> Ts``.
    """

    sigma0: float
    sigma_inf: float
    settling_time: float
    power: int = 3

    kind_id: ClassVar[int] = KIND_POLYNOMIAL

    def __post_init__(self):
        s0, sinf = _check_levels(self.sigma0, self.sigma_inf)
        ts = _check_positive("settling_time", self.settling_time,
                             "must be > 0 (the settling time T_s)")
        p = _check_real("power", self.power)
        if p != math.floor(p) or p < 1:
            raise ScenarioError("must be an integer >= 1", field="performance.power",
                                value=self.power)
        object.__setattr__(self, "sigma0", s0)
        object.__setattr__(self, "sigma_inf", sinf)
        object.__setattr__(self, "settling_time", ts)
        object.__setattr__(self, "power", int(p))

    def _derivative(self, t, order):
        p, ts = self.power, self.settling_time
        out = np.full(t.shape, self.sigma_inf if order == 0 else 0.0)
        before = ~(t >= ts)
        if order > p or not np.any(before):
            return out
        base = 1.0 - t[before] / ts        # in [0, 1] for 0 <= t < ts
        amp = _amplitude(self.sigma0, self.sigma_inf)
        if order == 0:
            shape = base ** p
            out[before] = np.where(shape == 1.0, self.sigma0, self.sigma_inf + amp * shape)
            return out
        coef = float(math.perm(p, order)) * (-1.0 / ts) ** order
        out[before] = amp * coef * base ** (p - order)
        return out

    @property
    def params(self) -> np.ndarray:
        return np.array([self.sigma0, self.sigma_inf, self.settling_time,
                         float(self.power), _amplitude(self.sigma0, self.sigma_inf)],
                        dtype=np.float64)

    @property
    def label(self) -> str:
        return f"polynomial FTPF, power={self.power}, Ts={self.settling_time:g} s"


@dataclass(frozen=True)
class ExponentialPPF(PerformanceFunction):
    r"""Classic exponential prescribed performance function (ruling R2).

    .. math::

        \sigma(t) = (\sigma_0 - \sigma_\infty) e^{-l t} + \sigma_\infty .

    It only approaches ``sigma_inf`` asymptotically: ``settling_time`` is
    ``None``.

    Parameters
    ----------
    sigma0 : float
        Initial width; ``> sigma_inf``.
    sigma_inf : float
        Asymptotic width, ``> 0``.
    decay : float
        Rate ``l > 0`` in 1/s.

    Raises
    ------
    ScenarioError
        If a parameter is not finite or breaks ``sigma0 > sigma_inf > 0`` or
        ``decay > 0``.
    """

    sigma0: float
    sigma_inf: float
    decay: float

    kind_id: ClassVar[int] = KIND_EXPONENTIAL
    settling_time: ClassVar[None] = None

    def __post_init__(self):
        s0, sinf = _check_levels(self.sigma0, self.sigma_inf)
        lam = _check_positive("decay", self.decay, "must be > 0 (decay rate in 1/s)")
        object.__setattr__(self, "sigma0", s0)
        object.__setattr__(self, "sigma_inf", sinf)
        object.__setattr__(self, "decay", lam)

    def _derivative(self, t, order):
        amp = _amplitude(self.sigma0, self.sigma_inf)
        e = np.exp(-self.decay * t)
        if order == 0:
            return np.where(e == 1.0, self.sigma0, self.sigma_inf + amp * e)
        return amp * (-self.decay) ** order * e

    @property
    def params(self) -> np.ndarray:
        return np.array([self.sigma0, self.sigma_inf, np.inf, self.decay,
                         _amplitude(self.sigma0, self.sigma_inf)], dtype=np.float64)

    @property
    def label(self) -> str:
        return f"exponential PPF, decay={self.decay:g} 1/s"


# --------------------------------------------------------------------------
# compiled scalar evaluator
# --------------------------------------------------------------------------

@numba.njit(cache=True)
def ftpf_eval(kind_id, params, t):
    """``(sigma(t), dsigma/dt(t))`` of a performance function, for compiled kernels.

    Parameters
    ----------
    kind_id : int
        ``PerformanceFunction.kind_id``: 0 improved FTPF (Lemma 4), 1 classic
        FTPF (R2), 2 polynomial FTPF, 3 exponential PPF.
    params : ndarray of float64, shape (5,)
        ``PerformanceFunction.params``, laid out
        ``[sigma0, sigma_inf, T, shape, A]`` with ``A`` the amplitude
        ``~= sigma0 - sigma_inf`` (see :func:`_amplitude`) and, per kind,

        - 0, 1: ``T = Ts``, ``shape = rate`` (1.0 for kind 1);
        - 2: ``T = Ts``, ``shape = power`` (integer-valued);
        - 3: ``T = inf`` (unused), ``shape = decay``.
    t : float
        Time in seconds.

    Returns
    -------
    sigma : float
        ``sigma(t)`` (Lemma 4 for kinds 0 and 1).
    dsigma : float
        ``d sigma / dt``; exactly 0 for ``t >= Ts`` (kinds 0-2).

    Raises
    ------
    ValueError
        For an unknown `kind_id`.
    """
    sinf = params[1]
    ts = params[2]
    shape = params[3]
    amp = params[4]
    if kind_id == 0 or kind_id == 1:
        if t >= ts:
            return sinf, 0.0
        u = ts - t
        s = shape * t / u
        lu = np.log(u)
        law = (np.log(shape) + np.log(ts)) - lu
        e = np.exp(-s)
        sigma = params[0] if e == 1.0 else sinf + amp * e
        # the single term of order 1, as in the Python classes:
        # -exp(log w + log(a w) - s + log A)
        dsigma = -np.exp(((0.0 + (-lu)) + law - s) + np.log(amp))
        return sigma, dsigma
    elif kind_id == 2:
        if t >= ts:
            return sinf, 0.0
        base = 1.0 - t / ts
        pw = base ** shape
        sigma = params[0] if pw == 1.0 else sinf + amp * pw
        dsigma = amp * (shape * (-1.0 / ts)) * base ** (shape - 1.0)
        return sigma, dsigma
    elif kind_id == 3:
        e = np.exp(-shape * t)
        sigma = params[0] if e == 1.0 else sinf + amp * e
        return sigma, amp * (-shape) * e
    raise ValueError("ftpf_eval: unknown kind_id")


# --------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------

_REGISTRY: dict[str, type[PerformanceFunction]] = {
    "improved": ImprovedFTPF,
    "classic": ClassicFTPF,
    "polynomial": PolynomialFTPF,
    "exponential": ExponentialPPF,
}


def performance_from_config(kind: str, **params) -> PerformanceFunction:
    """Build a performance function from its name and parameters.

    Parameters
    ----------
    kind : str
        ``"improved"`` (:class:`ImprovedFTPF`), ``"classic"``
        (:class:`ClassicFTPF`), ``"polynomial"`` (:class:`PolynomialFTPF`) or
        ``"exponential"`` (:class:`ExponentialPPF`).
    **params
        The class's parameters by name.

    Returns
    -------
    PerformanceFunction

    Raises
    ------
    ScenarioError
        For an unknown `kind` (field ``performance.kind``), an unknown or
        missing parameter (field ``performance.<name>``) or a bad value.
    """
    cls = _REGISTRY.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise ScenarioError(f"must be one of {', '.join(sorted(_REGISTRY))}",
                            field="performance.kind", value=kind)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for name in params:
        if name not in fields:
            raise ScenarioError(
                f"is not a parameter of the {kind!r} performance function "
                f"(accepted: {', '.join(fields)})",
                field=f"performance.{name}", value=params[name])
    for name, f in fields.items():
        if (name not in params and f.default is dataclasses.MISSING
                and f.default_factory is dataclasses.MISSING):
            raise ScenarioError(f"is required by the {kind!r} performance function",
                                field=f"performance.{name}")
    return cls(**params)


# --------------------------------------------------------------------------
# error transformation, eqs. (12) and (15)
# --------------------------------------------------------------------------

def _ret(x: np.ndarray):
    return float(x) if np.ndim(x) == 0 else x


def transform_error(z, sigma):
    """Transformed error ``e* = tan(pi z / (2 sigma))`` (Eq. (12), ruling R4).

    Eq. (12) writes ``z = sigma (2/pi) arctan(e*)``; this is its inverse.

    Parameters
    ----------
    z : float or array_like
        Consensus error ``z_i1``.
    sigma : float or array_like
        Funnel width ``sigma(t) > 0`` (broadcast against `z`).

    Returns
    -------
    float or ndarray
        ``e*``; NaN where ``|z| >= sigma`` (outside the funnel, where eq. (12)
        has no solution) or where an input is NaN. No exception is raised:
        the caller decides what a funnel exit means.
    """
    z = np.asarray(z, dtype=np.float64)
    sigma = np.asarray(sigma, dtype=np.float64)
    with np.errstate(all="ignore"):
        e = np.tan((np.pi / 2.0) * (z / sigma))
        e = np.where(np.abs(z) < sigma, e, np.nan)
    return _ret(e)


def inverse_transform(e_star, sigma):
    """Consensus error from the transformed error, ``z = sigma (2/pi) arctan(e*)`` (Eq. (12)).

    Parameters
    ----------
    e_star : float or array_like
        Transformed error ``e*`` (``+-inf`` map to ``+-sigma``).
    sigma : float or array_like
        Funnel width ``sigma(t)``.

    Returns
    -------
    float or ndarray
        ``z = sigma mu(e*)`` with ``mu(e*) = (2/pi) arctan(e*)``.
    """
    e = np.asarray(e_star, dtype=np.float64)
    sigma = np.asarray(sigma, dtype=np.float64)
    return _ret(sigma * ((2.0 / np.pi) * np.arctan(e)))


def xi(e_star, sigma):
    """Gain ``xi = pi (1 + e*^2) / (2 sigma)`` of Eq. (15) (ruling R4).

    ``xi = d e* / d z`` at fixed ``sigma``.

    Parameters
    ----------
    e_star : float or array_like
        Transformed error ``e*``.
    sigma : float or array_like
        Funnel width ``sigma(t) > 0``.

    Returns
    -------
    float or ndarray
        ``xi``.
    """
    e = np.asarray(e_star, dtype=np.float64)
    sigma = np.asarray(sigma, dtype=np.float64)
    return _ret(np.pi * (1.0 + e * e) / (2.0 * sigma))


def beta(e_star, dsigma):
    """Funnel term ``beta = (2/pi) arctan(e*) dsigma/dt`` of Eq. (15).

    With it, ``de* = xi (dz - beta dt)`` (ordinary calculus, see ruling R16).

    Parameters
    ----------
    e_star : float or array_like
        Transformed error ``e*``.
    dsigma : float or array_like
        ``d sigma / dt``.

    Returns
    -------
    float or ndarray
        ``beta``.
    """
    e = np.asarray(e_star, dtype=np.float64)
    ds = np.asarray(dsigma, dtype=np.float64)
    return _ret((2.0 / np.pi) * np.arctan(e) * ds)
