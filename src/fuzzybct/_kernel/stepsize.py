"""Step-size control: a PI controller on the scheme's scaled error, and the breakpoints a step may not cross.

Controller (Gustafsson's PI form, as in Hairer and Wanner, Solving ODEs II, IV.2)::

    accepted (err <= 1):  h_new = h min(fmax, max(fmin, safety err^(-beta1 / k) err_prev^(beta2 / k)))
    rejected (err > 1):   h_new = h max(fmin, safety err^(-1 / k)),  no growth on the next step

with ``k`` the order of the error estimate in ``h`` (``err ~ h^k``: 2 without noise for
the theta schemes' estimate, 1 with multiplicative noise), ``beta1 = 0.7``, ``beta2 = 0.4``,
``safety = 0.9``, ``fmin = 0.2``, ``fmax = 5``.  ``h`` in these formulas is the step
just taken: where a breakpoint cut the step short, the proposal it was cut from is kept
when the taken step would give less, and is not grown itself (:func:`accepted_step`).
``dt_min`` / ``dt_max`` bound the step;
a step that would have to fall below ``dt_min`` stops the lane (status
``STEP_UNDERFLOW``, or ``FUNNEL_EXIT`` when the rejections came from the funnel edge).
"""

from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["pi_factor", "reject_factor", "accepted_step", "breakpoints", "SAFETY", "FMIN", "FMAX", "BETA1", "BETA2"]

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


@nb.njit(cache=True, inline="always")
def accepted_step(taken, proposed, fac, grow, dt_min, dt_max):
    """The next proposed step after an accepted one.

    Parameters
    ----------
    taken : float
        The step just accepted (the proposal, or less where a breakpoint cut it short).
    proposed : float
        The proposal it was taken from.
    fac : float
        :func:`pi_factor` of its error (or :func:`reject_factor` where a step over the
        tolerance was accepted, under multiplicative noise).
    grow : int
        0 right after a rejection: then the proposal is not kept either.
    dt_min, dt_max : float

    Returns
    -------
    float
        ``taken fac``, or the untouched `proposed` where that is larger and the error
        allows growth (``fac >= 1``), within ``[dt_min, dt_max]``.  So a step cut short by
        a breakpoint (a record time, a fault onset) does not shrink the proposal, an
        untested proposal is never grown (it used to be multiplied by ``fac`` at every
        cut step, up to ``dt_max``), and a step whose error asks for less (``fac < 1``)
        shrinks from the step that was tested.  A consequence: with the default
        ``dt_max`` (the horizon), a run over ``[0, T_1]`` takes the same steps as the first
        part of a run over ``[0, T_2]`` (a proposal is only ever capped where it exceeds
        the remaining horizon, and no step is taken from it there).
    """
    hn = taken * fac
    if grow != 0 and fac >= 1.0 and proposed > hn:
        hn = proposed
    return max(dt_min, min(dt_max, hn))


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
