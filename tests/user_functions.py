"""User functions with defects for the hostile-input tests ("user_functions:<name>")."""

import math

import numba


@numba.njit
def nan_after_1s(t):
    """A leader signal y_r = sin t that returns NaN from t = 1 s on."""
    if t < 1.0:
        return math.sin(t), math.cos(t)
    return math.nan, 0.0


@numba.njit
def raises_after_half_second(t):
    """A leader signal that raises from t = 0.5 s on."""
    if t >= 0.5:
        raise ValueError("no leader after 0.5 s")
    return 0.0, 0.0


@numba.njit
def nan_dynamics(x, p, f, g):
    """Second-order dynamics whose drift is NaN at x_1 = 0.1 (log of a negative number)."""
    f[0] = math.log(0.1 - x[0]) if x[0] != 0.1 else math.nan
    f[1] = 0.0
    g[0, 0] = 0.0
    g[1, 0] = 0.0
