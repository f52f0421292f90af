"""User functions for the kernel tests (importable as "user_models:<name>")."""

import math

import numba


@numba.njit
def vehicle_copy(x, p, f, g):
    """The built-in vehicle (eq. 43) as a user model; ``p[5] > 0`` makes ``f`` NaN, and
    ``p[5] < 0`` makes it NaN where the position is below ``-p[5]``."""
    f[0] = 0.0
    f[1] = -(p[1] / p[0]) * x[1] - p[2] * p[3]
    if p[5] > 0.0 or (p[5] < 0.0 and x[0] < -p[5]):
        f[1] = math.nan
    g[0, 0] = 0.0
    g[1, 0] = p[4] / p[0]


@numba.njit
def nan_after_20ms(t):
    """The vehicles' leader 0.8 sin(t) until t = 0.02 s, NaN from then on."""
    if t >= 0.02:
        return math.nan, 0.0
    return 0.8 * math.sin(t), 0.8 * math.cos(t)
