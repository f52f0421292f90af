"""Maximum relative deviation of the kernel's vectorisable transcendentals from libm.

Run from a checkout: ``python benchmarks/fastmath_accuracy.py``.  Each function is
evaluated at random points (log-uniform where the range spans decades) over the range
the kernel uses it on and over the whole range it accepts; the deviation is
``|fast - libm| / |libm|`` (libm through NumPy).  The table is copied into
``docs/kernel.md``.
"""

from __future__ import annotations

import numba
import numpy as np

from fuzzybct._kernel.fastmath import FSIN_LIMIT, fcbrt, fexp, flog, fsin, ftan, ftanh


@numba.njit(error_model="numpy")
def _eval(which, x, out):
    for i in range(x.shape[0]):
        v = x[i]
        if which == 0:
            out[i] = fexp(v)
        elif which == 1:
            out[i] = flog(v)
        elif which == 2:
            out[i] = ftan(v)
        elif which == 3:
            out[i] = ftanh(v)
        elif which == 4:
            out[i] = fcbrt(v)
        else:
            out[i] = fsin(v)


def _logu(rng, lo, hi, n, signed=False):
    x = 10.0 ** rng.uniform(lo, hi, n)
    return x * rng.choice([-1.0, 1.0], n) if signed else x


def _multiples(rng, kmax, n):
    """Nonzero integers ``1 <= |k| < kmax`` (sin is 0 at k = 0, where a relative error
    has no meaning)."""
    k = np.round(rng.uniform(-kmax, kmax, n))
    return np.where(k == 0, 1.0, k)


def cases(n=2_000_000, seed=0):
    """``(name, which, libm function, range label, points)`` rows."""
    rng = np.random.default_rng(seed)
    half_pi = np.pi / 2
    return [
        ("exp", 0, np.exp, "kernel: [-60, 60] (fuzzy G, tanh)", rng.uniform(-60, 60, n)),
        ("exp", 0, np.exp, "all: [-708, 709]", rng.uniform(-708, 709, n)),
        ("log", 1, np.log, "all normal x > 0: [1e-300, 1e300]", _logu(rng, -300, 300, n)),
        ("tan", 2, np.tan, "kernel: pi/2 mu, |mu| < 1 - 1e-9",
         half_pi * rng.uniform(-1, 1, n) * (1 - 1e-9)),
        ("tan", 2, np.tan, "kernel, near the funnel: |mu| in [0.999, 1 - 1e-9]",
         half_pi * rng.uniform(0.999, 1 - 1e-9, n) * rng.choice([-1.0, 1.0], n)),
        ("tanh", 3, np.tanh, "all: [-30, 30]", rng.uniform(-30, 30, n)),
        ("tanh", 3, np.tanh, "small: 1e-12 .. 1", _logu(rng, -12, 0, n, signed=True)),
        ("cbrt", 4, np.cbrt, "kernel: xi, ||Phi||^2: [1e-8, 1e16]", _logu(rng, -8, 16, n)),
        ("cbrt", 4, np.cbrt, "all normal: [1e-300, 1e300], both signs",
         _logu(rng, -300, 300, n, signed=True)),
        ("sin", 5, np.sin, "kernel: [-10, 10] (the models' arguments)", rng.uniform(-10, 10, n)),
        ("sin", 5, np.sin, f"all: |x| < {FSIN_LIMIT:.0e}", rng.uniform(-FSIN_LIMIT, FSIN_LIMIT, n)),
        ("sin", 5, np.sin, "near k pi/2, 1 <= |k| < 6e4", _multiples(rng, 6e4, n) * half_pi
         * (1 + 1e-12 * rng.standard_normal(n))),
    ]


def main():
    print("| function | range | points | max relative deviation from libm |")
    print("|---|---|---|---|")
    for name, which, ref, label, x in cases():
        out = np.empty_like(x)
        _eval(which, x, out)
        r = ref(x)
        rel = np.abs(out - r) / np.abs(r)
        print(f"| {name} | {label} | {x.size:.0e} | {rel.max():.2e} |")


if __name__ == "__main__":
    main()
