"""Leader signals used by the tests (importable as "leaders:<name>")."""

import numba


@numba.njit
def step_at_10ms(t):
    """y_r jumps from 0 to 5 at t = 0.01 s: every follower leaves its funnel there."""
    return (0.0, 0.0) if t < 0.01 else (5.0, 0.0)
