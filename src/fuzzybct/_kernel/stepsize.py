"""Step-size control: a PI controller on the scheme's scaled error, and the breakpoints a step may not cross.

Controller (Gustafsson's PI form, as in Hairer and Wanner, Solving ODEs II, IV.2)::

    accepted (err <= 1):  h_new = h min(fmax, max(fmin, safety err^(-beta1 / k) err_prev^(beta2 / k)))
    rejected (err > 1):   h_new = h max(fmin, safety err^(-1 / k)),  no growth on the next step

with ``k`` the order of the error estimate in ``h`` (``err ~ h^k``: 2 without noise for
the theta schemes' estimate, 1 with multiplicative noise), ``beta1 = 0.7``, ``beta2 = 0.4``,
``safety = 0.9``, ``fmin = 0.2``, ``fmax = 5``.  ``dt_min`` / ``dt_max`` bound the step;
a step that would have to fall below ``dt_min`` stops the lane (status
``STEP_UNDERFLOW``, or ``FUNNEL_EXIT`` when the rejections came from the funnel edge).
"""

from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["pi_factor", "reject_factor", "breakpoints", "SAFETY", "FMIN", "FMAX", "BETA1", "BETA2"]

SAFETY = 0.9
FMIN = 0.2
FMAX = 5.0
BETA1 = 0.7
BETA2 = 0.4


@nb.njit(cache=True, inline="always")
def pi_factor(err, err_prev, k, fmax):
    """Growth factor after an accepted step with scaled error `err` (previous accepted: `err_prev`)."""
    e = max(err, 1e-10)
    ep = max(err_prev, 1e-10)
    fac = SAFETY * e ** (-BETA1 / k) * ep ** (BETA2 / k)
    return min(fmax, max(FMIN, fac))


@nb.njit(cache=True, inline="always")
def reject_factor(err, k):
    """Shrink factor after a step rejected for its error `err` (> 1)."""
    return max(FMIN, SAFETY * err ** (-1.0 / k))


def breakpoints(m, horizon: float) -> np.ndarray:
    """Times in ``(0, horizon)`` a step must end on: fault onsets/ends and ``T_s``.

    Parameters
    ----------
    m : KernelModel
        Reads ``bp`` (fault segments) and ``ts_settle``; the built-in leaders (sine,
        constant) are smooth and add none.
    horizon : float

    Returns
    -------
    ndarray
        Sorted, unique, followed by ``horizon`` and ``inf`` (sentinels).
    """
    pts = [float(b) for b in np.asarray(getattr(m, "bp", []), dtype=float)]
    ts = float(getattr(m, "ts_settle", 0.0))
    pts.append(ts)
    inner = sorted({p for p in pts if 0.0 < p < horizon and np.isfinite(p)})
    return np.array(inner + [float(horizon), np.inf])
