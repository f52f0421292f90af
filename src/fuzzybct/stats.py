"""One statistics layer: intervals, path status and the Monte Carlo reducer.

Every number with an interval in fuzzybct (the claims table of the report,
the summaries of a sweep, the analysis functions) comes from here, so that the
same result always gives the same statistic.

The rule for paths that stopped
-------------------------------
A path *stopped* when it left the funnel (``|z_i1| >= sigma``, the run stops
there under ``on_funnel_exit = "stop"``) or when it diverged (a state became
non-finite or larger than ``1e12``).  The rule, applied everywhere:

* **Means over paths** (precision, tracking error, transient measures) are
  taken over the paths that ran to the horizon (status ``ok``): they are
  *conditional* on the path staying inside the funnel.  Stopped paths are
  never averaged in, not even their values before the stop.
* **Stopped paths are counted** instead: the share of paths that left the
  funnel and the share that diverged are reported with a Wilson interval
  beside every mean (a mean over 3 of 8 paths says so).
* A mean over no path, or a statistic whose time span the horizon does not
  reach (``horizon < T_s``), is NaN *with a note* saying why
  (:func:`summarize` puts it in the variable's ``note`` attribute).

Intervals: Student-t for means (``scipy.stats.t``), Wilson score for
proportions (``scipy.stats.binomtest(...).proportion_ci(method="wilson")``);
both two-sided at :data:`CONFIDENCE`.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np
import xarray as xr
from scipy import stats as _sps

from fuzzybct._outcome import model_units, nan_note, path_status
from fuzzybct.errors import ScenarioError

__all__ = ["CONFIDENCE", "RULE", "Estimate", "mean_ci", "wilson_interval", "path_status",
           "stop_times",
           "summarize", "fmt"]

CONFIDENCE = 0.95
"""Two-sided level of every interval."""

RULE = ("means are over the paths that ran to the horizon (status ok); paths that left the "
        "funnel or diverged are not averaged but counted (funnel_exit_probability, "
        "divergence_probability, Wilson intervals)")
"""The rule for stopped paths, in one sentence (stored in every summary's attributes)."""


def fmt(x) -> str:
    """Format a number: 3 significant digits, ``n/a`` for NaN.

    Parameters
    ----------
    x : float
        The number.

    Returns
    -------
    str
        ``"0.0123"``, ``"inf"``, ``"n/a"``.
    """
    x = float(x)
    if math.isnan(x):
        return "n/a"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return f"{x:.3g}"


@dataclass(frozen=True)
class Estimate:
    """A mean over paths with its confidence interval.

    Parameters
    ----------
    value : float
        The mean (NaN when no path contributed).
    lo, hi : float
        The interval (NaN with fewer than two paths).
    n : int
        Number of paths used.
    """

    value: float
    lo: float
    hi: float
    n: int

    def text(self) -> str:
        """``"value [lo, hi]"``, ``"value (1 path)"`` or ``"n/a"``."""
        if self.n == 0 or not math.isfinite(self.value):
            return fmt(self.value) if self.n else "n/a"
        if self.n == 1 or not (math.isfinite(self.lo) and math.isfinite(self.hi)):
            return f"{fmt(self.value)} (1 path)" if self.n == 1 else fmt(self.value)
        return f"{fmt(self.value)} [{fmt(self.lo)}, {fmt(self.hi)}]"


def mean_ci(values, confidence: float = CONFIDENCE) -> Estimate:
    """Mean and Student-t confidence interval of the non-NaN entries of `values`.

    Parameters
    ----------
    values : array_like
        One value per path; NaN entries are left out.
    confidence : float
        Two-sided level (default 0.95).

    Returns
    -------
    Estimate
        ``mean +- t_{n-1} s / sqrt(n)``; the interval is NaN for ``n < 2`` or
        when a value is infinite.
    """
    v = np.asarray(values, dtype=float).ravel()
    v = v[~np.isnan(v)]
    n = int(v.size)
    if n == 0:
        return Estimate(math.nan, math.nan, math.nan, 0)
    m = float(v.mean())
    if n == 1 or not np.isfinite(v).all():
        return Estimate(m, math.nan, math.nan, n)
    half = float(_sps.t.ppf(0.5 + confidence / 2, n - 1) * v.std(ddof=1) / math.sqrt(n))
    return Estimate(m, m - half, m + half, n)


def wilson_interval(k: int, n: int, confidence: float = CONFIDENCE
                    ) -> tuple[float, float, float]:
    """Proportion ``k / n`` and its Wilson score interval (``scipy.stats.binomtest``).

    Parameters
    ----------
    k : int
        Successes (here: paths that left the funnel, or diverged).
    n : int
        Trials (paths), ``n >= 1``.
    confidence : float
        Two-sided level.

    Returns
    -------
    p, lo, hi : float
        ``k / n`` and the interval: the two roots ``p`` of
        ``(k / n - p)^2 = z^2 p (1 - p) / n``.

    Raises
    ------
    ScenarioError
        If ``n < 1`` or ``k`` is not in ``0..n``.
    """
    if int(n) != n or int(k) != k or n < 1 or not 0 <= k <= n:
        raise ScenarioError("needs n >= 1 and 0 <= k <= n", field="k/n", value=(k, n))
    ci = _sps.binomtest(int(k), int(n)).proportion_ci(confidence_level=confidence,
                                                       method="wilson")
    return k / n, max(0.0, float(ci.low)), min(1.0, float(ci.high))


def stop_times(ds: xr.Dataset) -> np.ndarray:
    """Per path, the time its run stopped (NaN for a path that ran to the horizon).

    Uses ``stop_time`` when present, else the earliest of ``funnel_exit_time``,
    ``diverged_time`` and ``step_underflow_time``.

    Parameters
    ----------
    ds : xarray.Dataset

    Returns
    -------
    numpy.ndarray
        Shape ``(paths,)``.
    """
    st = path_status(ds)
    if "stop_time" in ds:
        t = np.asarray(ds["stop_time"].values, float).copy()
    else:
        t = np.full(st["n"], np.nan)
        for name in ("funnel_exit_time", "diverged_time", "step_underflow_time"):
            if name in ds:
                t = np.fmin(t, np.asarray(ds[name].values, float))
    t[st["alive"]] = np.nan
    return t


def summarize(ds: "xr.Dataset | str | os.PathLike") -> xr.Dataset:
    """Monte Carlo summaries of one result, under the one rule of this module.

    Parameters
    ----------
    ds : xarray.Dataset, str or path
        A result of :func:`fuzzybct.simulate` (needs ``max_abs_z_after_settling``
        and ``max_abs_u`` per (path, agent), ``funnel_exit_time`` and
        ``diverged_time`` or ``status`` per path), or the file of one
        (opened with :func:`fuzzybct.io.load_result`).

    Returns
    -------
    xarray.Dataset
        Per agent: ``max_abs_z_after_settling_mean`` (mean over the paths that
        ran to the horizon of ``max_{t >= T_s} |z_i1|``, the quantity bounded
        by ``sigma_inf`` in Theorem 1) with its 95 % Student-t interval
        ``..._ci95_low`` / ``..._ci95_high`` (NaN for fewer than two paths),
        ``max_abs_z_after_settling_worst`` (max over those paths),
        ``paths_past_settling`` (the number of paths averaged) and
        ``max_abs_u`` (max over every path and step of ``|u_ih|``, eq. (33):
        a stopped path's inputs before the stop count, they are what an
        actuator saw).  Scalars: ``funnel_exit_probability``,
        ``divergence_probability`` and ``step_underflow_probability`` (the
        adaptive step fell below ``dt_min``: neither kind, the run decided
        nothing; 0 for fixed steps), each with its 95 % Wilson interval, and
        ``wall_time_s``.  A NaN statistic carries a ``note`` attribute saying
        why; ``attrs["rule"]`` states the rule (:data:`RULE`).

    Raises
    ------
    ScenarioError
        For a file that is not a result of a run (a sweep's summaries among them).
    """
    if isinstance(ds, (str, os.PathLike)):
        from fuzzybct.io import load_result

        ds = load_result(ds)
    if "max_abs_z_after_settling" not in ds or "path" not in ds.sizes:
        what = ("a sweep result: its points are summarised already (fuzzybct "
                "sweep-summary)" if "point_digest" in ds else "not the result of a run")
        source = str(ds.encoding.get("source", ""))
        raise ScenarioError(f"{what}; summarize takes a result of fuzzybct.simulate",
                            field="ds", **({"value": source} if source else {}))
    st = path_status(ds)
    z = np.asarray(ds["max_abs_z_after_settling"].transpose("path", "agent").values, float)
    P, N = z.shape
    z = np.where(st["alive"][:, None], z, np.nan)
    ests = [mean_ci(z[:, i]) for i in range(N)]
    mean = np.array([e.value for e in ests])
    lo = np.array([e.lo for e in ests])
    hi = np.array([e.hi for e in ests])
    n = np.array([e.n for e in ests], dtype=np.int64)
    with np.errstate(invalid="ignore"):
        worst = np.array([np.nanmax(z[:, i]) if n[i] else np.nan for i in range(N)])
    u = np.asarray(ds["max_abs_u"].transpose("path", ...).values, dtype=float)
    u = u.reshape(P, N, -1) if u.ndim >= 2 else u.reshape(P, 1, 1)
    with np.errstate(invalid="ignore"):
        umax = np.array([np.nanmax(u[:, i]) if np.isfinite(u[:, i]).any() else np.nan
                         for i in range(u.shape[1])])
    pe, pe_lo, pe_hi = wilson_interval(st["n_exited"], P)
    pd, pd_lo, pd_hi = wilson_interval(st["n_diverged"], P)
    pu, pu_lo, pu_hi = wilson_interval(st["n_underflow"], P)
    note = nan_note(ds, st)
    out_u, in_u = model_units(ds)   # the models' output and input units ("1", or m and N)
    zattrs = {"units": out_u}
    if note and np.isnan(mean).all():
        zattrs["note"] = note
    a = ("agent",)
    level = f"{CONFIDENCE:.0%}".replace("%", " %")
    out = xr.Dataset(
        {
            "max_abs_z_after_settling_mean": (a, mean, {
                "long_name": "mean over the paths that ran to the horizon of "
                             "max_{t >= T_s} |z_i1| (Theorem 1)", **zattrs}),
            "max_abs_z_after_settling_ci95_low": (a, lo, {
                "long_name": f"lower end of the {level} Student-t interval of the mean",
                **zattrs}),
            "max_abs_z_after_settling_ci95_high": (a, hi, {
                "long_name": f"upper end of the {level} Student-t interval of the mean",
                **zattrs}),
            "max_abs_z_after_settling_worst": (a, worst, {
                "long_name": "max over the paths that ran to the horizon of "
                             "max_{t >= T_s} |z_i1|", **zattrs}),
            "paths_past_settling": (a, n, {
                "long_name": "paths averaged: ran to the horizon and reached T_s",
                "units": "1"}),
            "max_abs_u": (a, umax, {"long_name": "max over paths and steps of |u_ih| "
                                                 "(eq. 33)", "units": in_u}),
            "funnel_exit_probability": ((), pe, {
                "long_name": "fraction of paths with |z_i1| >= sigma at some step",
                "units": "1"}),
            "funnel_exit_probability_ci95_low": ((), pe_lo, {
                "long_name": f"{level} Wilson interval, low", "units": "1"}),
            "funnel_exit_probability_ci95_high": ((), pe_hi, {
                "long_name": f"{level} Wilson interval, high", "units": "1"}),
            "divergence_probability": ((), pd, {
                "long_name": "fraction of paths that diverged (state non-finite or > 1e12, "
                             "or another numerical stop)", "units": "1"}),
            "divergence_probability_ci95_low": ((), pd_lo, {
                "long_name": f"{level} Wilson interval, low", "units": "1"}),
            "divergence_probability_ci95_high": ((), pd_hi, {
                "long_name": f"{level} Wilson interval, high", "units": "1"}),
            "step_underflow_probability": ((), pu, {
                "long_name": "fraction of paths stopped because the adaptive step fell "
                             "below dt_min (neither a funnel exit nor a divergence)",
                "units": "1"}),
            "step_underflow_probability_ci95_low": ((), pu_lo, {
                "long_name": f"{level} Wilson interval, low", "units": "1"}),
            "step_underflow_probability_ci95_high": ((), pu_hi, {
                "long_name": f"{level} Wilson interval, high", "units": "1"}),
            "wall_time_s": ((), float(ds.attrs.get("wall_time_s", np.nan)), {
                "long_name": "wall time of the simulation (compilation excluded)",
                "units": "s"}),
        },
        coords={"agent": np.arange(1, N + 1)},
        attrs={"rule": RULE, "confidence": CONFIDENCE},
    )
    return out
