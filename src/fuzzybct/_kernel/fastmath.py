"""Branch-free, vectorisable exp, log, sin, tan, tanh and cbrt for the lane loops.

The llvmlite wheels have no vector math library (SVML), so a call to libm's
``exp`` inside a loop over lanes keeps that loop scalar.  The functions here are
straight-line polynomial code (range reduction through the float's exponent
bits, selects instead of branches), which LLVM inlines and vectorises.  Their
maximum relative deviation from libm over the ranges the kernel uses is measured
by ``benchmarks/fastmath_accuracy.py`` and stated in ``docs/kernel.md``
(target below 1e-12; the polynomials are truncated far below that, at about
1e-17, so the error is rounding in the evaluation).

No fastmath flags are used: the functions keep IEEE semantics for the kernel's
finite arguments; NaN arguments give NaN (checked by a select), so that a
non-finite state is still detected downstream.
"""

from __future__ import annotations

import math

import numba
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

__all__ = ["fexp", "flog", "fsin", "ftan", "ftanh", "fcbrt", "FSIN_LIMIT"]

_OPTS = dict(cache=True, error_model="numpy", inline="never")


@intrinsic
def _f2i(typingctx, x):
    """Reinterpret the bits of a float64 as an int64."""
    if not isinstance(x, types.Float):
        return None

    def codegen(context, builder, sig, args):
        return builder.bitcast(args[0], ir.IntType(64))

    return types.int64(types.float64), codegen


@intrinsic
def _i2f(typingctx, x):
    """Reinterpret the bits of an int64 as a float64."""
    if not isinstance(x, types.Integer):
        return None

    def codegen(context, builder, sig, args):
        return builder.bitcast(args[0], ir.DoubleType())

    return types.float64(types.int64), codegen


@intrinsic
def _fma(typingctx, a, b, c):
    """``a * b + c`` with one rounding (IEEE fused multiply-add, ``llvm.fma``): the same
    bits on every machine, one ``vfmadd`` instruction where the CPU has FMA (a library
    call where it has none), and it vectorises.  Used only in the polynomial (Horner)
    evaluations below, whose error bounds it can only tighten."""
    if not all(isinstance(x, types.Float) for x in (a, b, c)):
        return None

    def codegen(context, builder, sig, args):
        d = ir.DoubleType()
        fn = builder.module.declare_intrinsic("llvm.fma", [d], ir.FunctionType(d, [d, d, d]))
        return builder.call(fn, args)

    return types.float64(types.float64, types.float64, types.float64), codegen


_LN2_HI = 6.93147180369123816490e-01
_LN2_LO = 1.90821492927058770002e-10
_INV_LN2 = 1.44269504088896338700e+00
_SHIFTER = 6755399441055744.0  # 1.5 * 2^52: adding it rounds to an integer


@numba.njit(**_OPTS)
def fexp(x):
    """``exp(x)``: Cody-Waite reduction ``x = k ln2 + r``, ``|r| <= ln2/2``, Taylor to r^13.

    Arguments are clamped to ``[-708, 709]`` (the kernel never needs
    subnormal or infinite results); NaN gives NaN.
    """
    xc = min(max(x, -708.0), 709.0)
    kf = (xc * _INV_LN2 + _SHIFTER) - _SHIFTER
    r = (xc - kf * _LN2_HI) - kf * _LN2_LO
    p = 1.0 / 6227020800.0
    p = _fma(p, r, 1.0 / 479001600.0)
    p = _fma(p, r, 1.0 / 39916800.0)
    p = _fma(p, r, 1.0 / 3628800.0)
    p = _fma(p, r, 1.0 / 362880.0)
    p = _fma(p, r, 1.0 / 40320.0)
    p = _fma(p, r, 1.0 / 5040.0)
    p = _fma(p, r, 1.0 / 720.0)
    p = _fma(p, r, 1.0 / 120.0)
    p = _fma(p, r, 1.0 / 24.0)
    p = _fma(p, r, 1.0 / 6.0)
    p = _fma(p, r, 0.5)
    p = _fma(p, r, 1.0)
    p = _fma(p, r, 1.0)
    k = numba.int64(kf)
    scale = _i2f((k + 1023) << 52)
    out = p * scale
    return out if x == x else x


_SQRT_HALF_BITS = 0x3FE6A09E667F3BCD  # bits of sqrt(1/2)


@numba.njit(**_OPTS)
def flog(x):
    """``log(x)`` for finite ``x > 0``: ``x = 2^e m``, ``m`` in ``[sqrt(1/2), sqrt(2))``,
    ``log m = 2 atanh(s)``, ``s = (m-1)/(m+1)``, odd series to s^23.

    ``x <= 0`` or NaN give NaN (normal-range arguments only: subnormals are
    not needed by the kernel).
    """
    bits = _f2i(x)
    # shift so that the mantissa lands in [sqrt(1/2), sqrt(2))
    d = bits - _SQRT_HALF_BITS
    e = d >> 52
    mb = bits - (e << 52)
    m = _i2f(mb)
    s = (m - 1.0) / (m + 1.0)
    s2 = s * s
    p = 2.0 / 23.0
    p = _fma(p, s2, 2.0 / 21.0)
    p = _fma(p, s2, 2.0 / 19.0)
    p = _fma(p, s2, 2.0 / 17.0)
    p = _fma(p, s2, 2.0 / 15.0)
    p = _fma(p, s2, 2.0 / 13.0)
    p = _fma(p, s2, 2.0 / 11.0)
    p = _fma(p, s2, 2.0 / 9.0)
    p = _fma(p, s2, 2.0 / 7.0)
    p = _fma(p, s2, 2.0 / 5.0)
    p = _fma(p, s2, 2.0 / 3.0)
    # log m = 2 s + s^3 p
    lm = 2.0 * s + s * s2 * p
    ef = numba.float64(e)
    out = ef * _LN2_HI + (ef * _LN2_LO + lm)
    return out if x > 0.0 else math.nan


_PIO2_HI = 1.57079632679489655800e+00
_PIO2_LO = 6.12323399573676603587e-17


@numba.njit(**_OPTS)
def _sincos_small(y):
    """``(sin y, cos y)`` for ``|y| <= pi/4`` (Taylor to y^19 and y^20)."""
    y2 = y * y
    ps = -1.0 / 121645100408832000.0
    ps = _fma(ps, y2, 1.0 / 355687428096000.0)
    ps = _fma(ps, y2, -1.0 / 1307674368000.0)
    ps = _fma(ps, y2, 1.0 / 6227020800.0)
    ps = _fma(ps, y2, -1.0 / 39916800.0)
    ps = _fma(ps, y2, 1.0 / 362880.0)
    ps = _fma(ps, y2, -1.0 / 5040.0)
    ps = _fma(ps, y2, 1.0 / 120.0)
    ps = _fma(ps, y2, -1.0 / 6.0)
    sn = y + y * y2 * ps
    pc = 1.0 / 2432902008176640000.0
    pc = _fma(pc, y2, -1.0 / 6402373705728000.0)
    pc = _fma(pc, y2, 1.0 / 20922789888000.0)
    pc = _fma(pc, y2, -1.0 / 87178291200.0)
    pc = _fma(pc, y2, 1.0 / 479001600.0)
    pc = _fma(pc, y2, -1.0 / 3628800.0)
    pc = _fma(pc, y2, 1.0 / 40320.0)
    pc = _fma(pc, y2, -1.0 / 720.0)
    pc = _fma(pc, y2, 1.0 / 24.0)
    pc = _fma(pc, y2, -0.5)
    cs = 1.0 + y2 * pc
    return sn, cs


@numba.njit(**_OPTS)
def ftan(x):
    """``tan(x)`` for ``|x| < pi/2`` (the kernel's ``tan(pi mu / 2)``, ``|mu| < 1``).

    For ``|x| > pi/4`` the complement ``y = pi/2 - |x|`` is formed in two parts
    (the first subtraction is exact) and ``tan x = sgn(x) cos y / sin y``.
    """
    ax = abs(x)
    big = ax > 0.7853981633974483
    y = (_PIO2_HI - ax) + _PIO2_LO
    yy = y if big else ax
    sn, cs = _sincos_small(yy)
    # one division of selected operands (not a select of two divisions): the same bits,
    # half the divider's work
    num = cs if big else sn
    den = sn if big else cs
    t = num / den
    return t if x >= 0.0 else -t


# pi/2 in three parts (fdlibm's pio2_1, pio2_2, pio2_2t): the first two have 33
# significant bits, so k * part is exact for |k| < 2^20
_PIO2_1 = 1.57079632673412561417e+00
_PIO2_2 = 6.07710050630396597660e-11
_PIO2_2T = 2.02226624879595063154e-21
_TWO_OVER_PI = 6.36619772367581382433e-01
FSIN_LIMIT = 1.0e5
"""Largest ``|x|`` for which :func:`fsin` is valid; a lane loop sends larger (and
non-finite) arguments to libm's ``sin`` in a pass of its own."""


@numba.njit(**_OPTS)
def fsin(x):
    """``sin(x)`` for ``|x| < FSIN_LIMIT``: ``x = k pi/2 + r``, ``|r| <= pi/4`` (Cody-Waite
    in three parts, ``k`` rounded with the shifter), then ``sin r``, ``cos r``, ``-sin r``
    or ``-cos r`` by ``k mod 4`` (selects) from the series of ``_sincos_small``.

    Outside ``|x| < FSIN_LIMIT`` (and for NaN) the result is not ``sin(x)``: callers test
    the argument and use libm there (the built-in models' dynamics do).
    """
    kf = (x * _TWO_OVER_PI + _SHIFTER) - _SHIFTER
    r = ((x - kf * _PIO2_1) - kf * _PIO2_2) - kf * _PIO2_2T
    sn, cs = _sincos_small(r)
    q = numba.int64(kf) & 3
    v = cs if (q & 1) != 0 else sn
    return -v if q >= 2 else v


@numba.njit(**_OPTS)
def ftanh(x):
    """``tanh(x) = em / (em + 2)`` with ``em = expm1(2|x|)`` (``|x|`` clamped at 20, where
    tanh is 1 in double precision): one Cody-Waite reduction ``2|x| = k ln2 + r``,
    ``|r| <= ln2/2``, ``expm1(r)`` by its Taylor series to ``r^14``, then ``em = 2^k
    expm1(r) + (2^k - 1)`` (exact scaling, no cancellation: for ``k = 0`` it is
    ``expm1(r)`` itself); one polynomial and one division, no branch."""
    ax = abs(x)
    y = 2.0 * min(ax, 20.0)
    kf = (y * _INV_LN2 + _SHIFTER) - _SHIFTER
    r = (y - kf * _LN2_HI) - kf * _LN2_LO
    p = 1.0 / 87178291200.0
    p = _fma(p, r, 1.0 / 6227020800.0)
    p = _fma(p, r, 1.0 / 479001600.0)
    p = _fma(p, r, 1.0 / 39916800.0)
    p = _fma(p, r, 1.0 / 3628800.0)
    p = _fma(p, r, 1.0 / 362880.0)
    p = _fma(p, r, 1.0 / 40320.0)
    p = _fma(p, r, 1.0 / 5040.0)
    p = _fma(p, r, 1.0 / 720.0)
    p = _fma(p, r, 1.0 / 120.0)
    p = _fma(p, r, 1.0 / 24.0)
    p = _fma(p, r, 1.0 / 6.0)
    p = _fma(p, r, 0.5)
    p = _fma(p, r, 1.0)
    em1 = p * r
    scale = _i2f((numba.int64(kf) + 1023) << 52)
    em = scale * em1 + (scale - 1.0)
    t = em / (em + 2.0)
    t = t if x == x else x
    return t if x >= 0.0 else -t


@numba.njit(**_OPTS)
def fcbrt(x):
    """``cbrt(x)`` for finite normal ``x``: a bit-level first guess of ``|x|^(-1/3)``,
    three division-free Newton steps ``y <- y (4 - |x| y^3) / 3``, then
    ``c = |x| y^2`` and one Newton step ``c + (|x| / c^2 - c) / 3`` (0 gives 0, NaN
    gives NaN).

    The guess is 3.4 % off at most; the Newton steps take that to 2.4e-3, 1.1e-5 and
    2.6e-10 (measured over 3e6 points of [1e-300, 1e300]), and the last step on ``c``
    squares the error again, below the rounding of the result (with three steps or four
    the largest deviation from libm in ``benchmarks/fastmath_accuracy.py`` is the same,
    2.22e-16)."""
    ax = abs(x)
    bits = _f2i(ax)
    # |x|^(-1/3): negate and divide the exponent by 3 (magic constant of the classic
    # inverse-cube-root first guess).  bits / 3 through a double (the low bits lost
    # there do not move the guess's error): a 64-bit integer division has no vector
    # instruction, a conversion to double and back does (AVX-512DQ)
    third = numba.int64(numba.float64(bits) * (1.0 / 3.0))
    y = _i2f(0x553EF0FF289DD796 - third)
    for _ in range(3):
        y3 = y * y * y
        y = y * _fma(-ax, y3, 4.0) * (1.0 / 3.0)
    c = ax * y * y
    c = c + (ax / (c * c) - c) * (1.0 / 3.0)
    c = c if ax > 0.0 else 0.0
    c = c if x == x else x
    return c if x >= 0.0 else -c
