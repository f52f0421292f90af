"""The paper's claims measured on simulation results (Section VI, Theorem 1).

Every function here reads a result :class:`xarray.Dataset` (written by
:func:`fuzzybct.simulation.simulate`, or read back with
:func:`fuzzybct.io.load_result`) and returns numbers with a 95 % confidence
interval over the Monte Carlo paths; :func:`claim_cells` turns them into the
rows of the claims table of the reproduction report, one per claim of the
paper, each with a verdict.

=========  ==================================================================
claim      what is measured
=========  ==================================================================
``C1.i``   E max_{t >= T_s} |z_i1| per agent i (running statistic over every
           step), against sigma_inf (Section VI, "E(|z_i1|) < 0.05")
``C1.sup`` max_i sup_{t >= T_s} E|z_i1(t)| from the recorded samples (the
           paper's statement read literally)
``C2``     E max_{t >= T_s} ||e_breve(t)||, e_breve = y - S y_r, against
           sigma_inf sqrt(N) / hbar (eq. 41)
``C3``     the bipartition V1 = {1, 3, 4}, V2 = {2} seen in the outputs
           (Lemma 2)
``C4``     the actuator outputs inside the fault windows of eq. (42):
           omega_i1 = nu (TLOE), omega_i2 = rho u_i2 (PLOE), omega = u outside
``C5.w``   E max_{t in W} max_i |z_i1| for each fault window W
``C6.*``   transient metrics of the paper's FTPF against the comparison FTPF
           (R2): IAE of |z| on [0, T_s), peak |z| after the first fault
           onset, time after which max_i |z_i1| stays below 2 sigma_inf
``C7.*``   the largest |u|, |x|, Thetahat, varthetahat, phihat seen
           (objective (a), SGUUB)
``C8.j``   size of the compensation signals eta_ij late in the run against
           their transient peak (eq. 37: exponential convergence to 0)
``C9``     probability of leaving the funnel (or diverging) over the
           horizon, Wilson interval (objective (b), Remark 2)
=========  ==================================================================

Verdicts: ``holds`` (the 95 % interval lies on the claimed side of the bound
and no path left the funnel), ``fails`` (the interval lies on the other side,
or paths left the funnel / diverged), ``undecided`` (the interval contains
the bound, or paths stopped only at the adaptive step floor: a step underflow
is never a funnel exit and never "held"), ``n/a`` (the horizon does not reach the claim's time span).
With one path there is no interval and the point value decides.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import xarray as xr
from scipy import stats

from fuzzybct.stats import (CONFIDENCE, Estimate, fmt, mean_ci, path_status, stop_times,
                            wilson_interval)

__all__ = ["Estimate", "Cell", "CLAIMS", "PAPER_V1", "PAPER_V2", "fmt", "mean_ci",
           "wilson_interval", "path_status", "stop_times", "stopped_text", "stop_verdict",
           "paper_fault_windows", "max_z_after_settling",
           "sup_mean_abs_z", "tracking_error_after_settling", "observed_bipartition",
           "actuator_fault_check", "fault_window_tracking", "transient_metrics",
           "compare_transient", "signal_bounds", "eta_decay", "funnel_exit_probability",
           "stop_agreement", "stops_agree", "STOP_AGREEMENT", "claim_cells", "overall_verdict", "verdict_keyword", "TRANSIENT_NAMES",
           "TRANSIENT_MEASURED", "SIGNALS"]

PAPER_V1 = (1, 3, 4)
"""The paper's V1 (1-based): agents that follow y_r (Section VI, Lemma 2)."""
PAPER_V2 = (2,)
"""The paper's V2 (1-based): agents that follow -y_r."""
ETA_DECAY_RATIO = 0.01
"""C8 holds when the late size of eta_ij is below this fraction of its transient peak."""
ETA_LATE_FRACTION = 0.2
"""C8: "late" is the last fifth of the horizon (and t >= T_s)."""
SETTLE_FACTOR = 2.0
"""C6: the time after which max_i |z_i1| stays below SETTLE_FACTOR * sigma_inf."""
FAULT_PERIOD = 5.0
"""Eq. (42): windows [5 iota, 5 (iota + 1)), iota = 1, 3, 5, ..."""
FAULT_NU = 1.0
"""Eq. (42): nu_i1 = 1 (actuator 1 in TLOE)."""
FAULT_RHO = 0.5
"""Eq. (42): rho_i2 = 0.5 (actuator 2 in PLOE)."""


# ---------------------------------------------------------------------------
# the claims: the paper's words (quoted from the paper) and what is measured
# ---------------------------------------------------------------------------

_NUM, _VEH = "numerical", "vehicles"

CLAIMS: dict[str, dict] = {
    "C1": {
        "title": "E|z_i1| < sigma_inf for t >= T_s, per agent",
        "quote": {
            _NUM: "From Fig. 3, it can be concluded that $E\\left(\\|z_{i1}\\|\\right) < 0.05$ "
                  "($\\forall t \\geq 0.8$).",
            _VEH: "From Fig. 11 and Fig. 12, it can be concluded that "
                  "$E\\left(\\|z_{i1}\\|\\right) < 0.05$ ($\\forall t \\geq 1.5$).",
        },
        "measured": "E max_{t >= T_s} |z_i1| over the paths (every step), 95 % CI",
        "bound": "sigma_inf",
    },
    "C1.sup": {
        "title": "sup_{t >= T_s} E|z_i1(t)| < sigma_inf (the statement read literally)",
        "quote": None,   # same words as C1
        "measured": "max over agents and recorded samples t >= T_s of the mean over paths "
                    "of |z_i1(t)|; CI of that mean at the worst sample",
        "bound": "sigma_inf",
    },
    "C2": {
        "title": "E||e_breve|| < sigma_inf sqrt(N) / hbar after T_s (eq. 41)",
        "quote": {
            _NUM: "Based on inequality (41), we can further obtain that "
                  "$E\\left(\\|\\tilde{e}\\|\\right) < 0.1$ ($\\forall t \\geq 0.8$).",
            _VEH: "Based on inequality (41), we can further obtain that "
                  "$E\\left(\\|\\check{e}\\|\\right) < 0.05$ ($\\forall t \\geq 1.5$).",
        },
        "measured": "E max_{t >= T_s} ||y - S y_r||_2 over the paths (recorded samples)",
        "bound": "sigma_inf sqrt(N) / hbar(L + B)",
    },
    "C3": {
        "title": "bipartition V1 = {1, 3, 4} follow y_r, V2 = {2} follow -y_r",
        "quote": {
            _NUM: "the bipartition of nodes $\\mathbb{V}_1 = \\{1, 3, 4\\}$ and "
                  "$\\mathbb{V}_2 = \\{2\\}$, which means that agents 1, 3, 4 can track the "
                  "leader signal and agent 2 can track the leader signal in an antisymmetric "
                  "direction.",
            _VEH: "The bipartite tracking trajectories of vehicles are shown in Fig. 10.",
        },
        "measured": "side of each agent after T_s: y_i nearer y_r or -y_r (max distance), "
                    "in how many paths the observed V1, V2 equal the paper's",
        "bound": "V1 = {1, 3, 4}, V2 = {2}",
    },
    "C4": {
        "title": "the actuators show TLOE and PLOE in the fault windows (eq. 42)",
        "quote": {
            _NUM: "Figs. 5-8 show the curves for the actuator inputs and outputs, and it can be "
                  "seen that the first and second actuators suffer TLOE and PLOE every 5 "
                  "seconds, respectively.",
            _VEH: "Figs. 13-16 show the curves of the actuator inputs and outputs, and it can "
                  "be seen that the first and second actuators suffer TLOE and PLOE every 5 "
                  "seconds, respectively.",
        },
        "measured": "share of recorded samples with omega_i1 = 1 (TLOE), omega_i2 = 0.5 u_i2 "
                    "(PLOE) inside [5, 10), [15, 20), ... and omega = u outside",
        "bound": "100 %",
    },
    "C5": {
        "title": "tracking survives the faults: max |z_i1| inside each fault window",
        "quote": {
            _NUM: "it can be concluded that agents suffering from stochastic disturbances and "
                  "actuator faults can still complete robust precision BCT tasks in a "
                  "predefined settling time.",
            _VEH: "we can conclude that all vehicles subject to stochastic disturbances and "
                  "actuator faults achieve finite-time robust precision BCT tasks.",
        },
        "measured": "E max_{t in window} max_i |z_i1| over the paths (recorded samples)",
        "bound": "sigma_inf",
    },
    "C6": {
        "title": "the improved FTPF improves the transient performance (vs the comparison "
                 "FTPF, R2)",
        "quote": {
            _NUM: "By comparing Fig. 3 and Fig. 4, we can see that the FTPF in this paper "
                  "improves the transient performance of MASs under the same conditions.",
            _VEH: "By comparing Fig. 11 and Fig. 12, it is not hard to conclude that the FTPF "
                  "in this paper improves the transient performance of vehicles systems under "
                  "identical conditions.",
        },
        "measured": "IAE sum_i int_0^T_s |z_i1| dt (every step); peak max_i |z_i1| in the "
                    "first fault window; time after which max_i |z_i1| < 2 sigma_inf "
                    "(recorded samples); paired difference paper - comparison",
        "bound": "paper's FTPF < comparison FTPF",
    },
    "C7": {
        "title": "all signals bounded (SGUUB in probability)",
        "quote": {
            _NUM: "(a) All signals of MASs are SGUUB in probability.",
            _VEH: "(a) All signals of MASs are SGUUB in probability.",
        },
        "measured": "E max |.| over the paths [CI]; the largest value over all paths",
        "bound": "finite, no path stopped",
    },
    "C8": {
        "title": "the compensation signals eta_ij decay (eq. 37)",
        "quote": {
            _NUM: "which indicates that the compensation signal $\\eta_{ij}$ can exponentially "
                  "converge to 0.",
            _VEH: "which indicates that the compensation signal $\\eta_{ij}$ can exponentially "
                  "converge to 0.",
        },
        "measured": "E max |eta_ij| over the last 20 % of the horizon (t >= T_s), and its "
                    "ratio to the peak on [0, T_s)",
        "bound": f"ratio < {ETA_DECAY_RATIO:g}",
    },
    "C9": {
        "title": "the funnel is never left (objective (b), Remark 2)",
        "quote": {
            _NUM: "Consequently, as long as $e_{i1}^*$ is bounded, inequality (13) can be "
                  "guaranteed to be true, thus ensuring that control objective (b) can be "
                  "achieved.",
            _VEH: "Consequently, as long as $e_{i1}^*$ is bounded, inequality (13) can be "
                  "guaranteed to be true, thus ensuring that control objective (b) can be "
                  "achieved.",
        },
        "measured": "share of paths that stopped over the horizon, Wilson 95 % interval, "
                    "with the three kinds apart: left the funnel (|z_i1| >= sigma), "
                    "diverged (integrator), step underflow (adaptive step below dt_min)",
        "bound": "0",
    },
}
"""The claims of the paper checked by the report: title, the paper's words
(per example, quoted from Section VI / Theorem 1 / Remark 2), what is measured
and the bound."""


# ---------------------------------------------------------------------------
# numbers with intervals
# ---------------------------------------------------------------------------

# ---------------------------------------------------------------------------
# reading a result
# ---------------------------------------------------------------------------

def _attr(ds: xr.Dataset, name: str, default=None):
    v = ds.attrs.get(name, default)
    return default if v is None else v


def _settling(ds: xr.Dataset) -> float:
    return float(_attr(ds, "settling_time", 0.0) or 0.0)


def _horizon(ds: xr.Dataset) -> float:
    return float(_attr(ds, "horizon", float(ds.time.values[-1])))


def _sigma_inf(ds: xr.Dataset) -> float:
    return float(_attr(ds, "sigma_inf", np.nanmin(ds.sigma.values)))


def _ptai(da: xr.DataArray) -> np.ndarray:
    """(path, time, agent[, last]) array."""
    order = [d for d in ("path", "time", "agent") if d in da.dims]
    rest = [d for d in da.dims if d not in order]
    return np.asarray(da.transpose(*order, *rest).values, dtype=float)


def paper_fault_windows(horizon: float, period: float = FAULT_PERIOD) -> list[tuple[float, float]]:
    """The fault windows of eq. (42) that start before `horizon`.

    Parameters
    ----------
    horizon : float
    period : float
        5 s in the paper.

    Returns
    -------
    list of (start, end)
        ``[5 iota, 5 (iota + 1))`` for ``iota = 1, 3, 5, ...`` (R11).
    """
    out = []
    iota = 1
    while iota * period < horizon:
        out.append((iota * period, (iota + 1) * period))
        iota += 2
    return out


# ---------------------------------------------------------------------------
# C1, C2: precision after the settling time
# ---------------------------------------------------------------------------

def max_z_after_settling(ds: xr.Dataset) -> list[Estimate]:
    """C1: E max_{t >= T_s} |z_i1| per agent, over the paths that never stopped.

    Uses the running statistic ``max_abs_z_after_settling`` (every step, not
    only the recorded samples).

    Parameters
    ----------
    ds : xarray.Dataset

    Returns
    -------
    list of Estimate
        One per agent, in the order of ``ds.agent``; ``n = 0`` when no path
        that ran to the end reached T_s.
    """
    st = path_status(ds)
    v = np.asarray(ds.max_abs_z_after_settling.transpose("path", "agent").values, float)
    v = v[st["alive"]]
    return [mean_ci(v[:, i]) for i in range(v.shape[1])]


def _late_mask(ds: xr.Dataset) -> np.ndarray:
    return ds.time.values >= _settling(ds)


def sup_mean_abs_z(ds: xr.Dataset) -> Estimate:
    """C1 read literally: max_i sup_{t >= T_s} E|z_i1(t)| on the recorded samples.

    Parameters
    ----------
    ds : xarray.Dataset

    Returns
    -------
    Estimate
        The largest mean over the surviving paths of ``|z_i1(t)|`` over agents
        and recorded samples ``t >= T_s``, with the interval of that mean at
        the worst (sample, agent).
    """
    st = path_status(ds)
    late = _late_mask(ds)
    z = np.abs(_ptai(ds.z))[st["alive"]][:, late, :]
    if z.shape[0] == 0 or z.shape[1] == 0:
        return Estimate(float("nan"), float("nan"), float("nan"), 0)
    m = z.mean(axis=0)
    k, i = np.unravel_index(int(np.nanargmax(m)), m.shape)
    return mean_ci(z[:, k, i])


def tracking_error_after_settling(ds: xr.Dataset) -> tuple[Estimate, float]:
    """C2: E max_{t >= T_s} ||e_breve(t)||_2 and the bound of eq. (41).

    Parameters
    ----------
    ds : xarray.Dataset
        Needs ``bipartite_error`` (y_i - S_i y_r) and attrs ``sigma_inf`` and
        ``hbar``.

    Returns
    -------
    estimate : Estimate
        Over the surviving paths, recorded samples ``t >= T_s``.
    bound : float
        ``sigma_inf sqrt(N) / hbar`` (eq. 41).
    """
    st = path_status(ds)
    late = _late_mask(ds)
    e = _ptai(ds.bipartite_error)[st["alive"]][:, late, :]
    N = int(ds.sizes["agent"])
    bound = _sigma_inf(ds) * math.sqrt(N) / float(_attr(ds, "hbar", float("nan")))
    if e.shape[0] == 0 or e.shape[1] == 0:
        return Estimate(float("nan"), float("nan"), float("nan"), 0), bound
    norms = np.sqrt((e ** 2).sum(axis=2))
    return mean_ci(norms.max(axis=1)), bound


# ---------------------------------------------------------------------------
# C3: the bipartition
# ---------------------------------------------------------------------------

def observed_bipartition(ds: xr.Dataset) -> dict:
    """C3: which agents follow y_r and which follow -y_r after T_s.

    Agent i of a path is on the + side when ``max_{t >= T_s} |y_i - y_r|``
    is smaller than ``max_{t >= T_s} |y_i + y_r|``.

    Parameters
    ----------
    ds : xarray.Dataset

    Returns
    -------
    dict
        ``sides`` (paths x agents array of +1/-1 for the surviving paths),
        ``V1``, ``V2`` (1-based tuples, the sides seen in every surviving
        path; None when the paths disagree or none survived), ``n_agree``
        (paths whose sides equal the paper's V1 = {1, 3, 4}, V2 = {2}),
        ``n`` (surviving paths that reached T_s), ``gauge`` (the run's S of
        Lemma 2, 1-based tuple of +1/-1, or None), ``error`` (Estimate of
        max_{t >= T_s} max_i |y_i - S_i y_r| with the observed sides).
    """
    st = path_status(ds)
    late = _late_mask(ds)
    y = _ptai(ds.y)[st["alive"]][:, late, :]
    yr = np.asarray(ds.y_r.values, float)[late]
    agents = [int(a) for a in ds.agent.values]
    gauge = tuple(int(s) for s in ds.gauge.values) if "gauge" in ds.coords else None
    nan_est = Estimate(float("nan"), float("nan"), float("nan"), 0)
    if y.shape[0] == 0 or y.shape[1] == 0:
        return {"sides": np.zeros((0, len(agents))), "V1": None, "V2": None, "n_agree": 0,
                "n": 0, "gauge": gauge, "error": nan_est}
    dplus = np.abs(y - yr[None, :, None]).max(axis=1)
    dminus = np.abs(y + yr[None, :, None]).max(axis=1)
    sides = np.where(dplus <= dminus, 1, -1)
    paper = np.array([1 if a in PAPER_V1 else -1 for a in agents])
    n_agree = int((sides == paper[None, :]).all(axis=1).sum())
    same = (sides == sides[0][None, :]).all()
    V1 = tuple(a for a, s in zip(agents, sides[0]) if s > 0) if same else None
    V2 = tuple(a for a, s in zip(agents, sides[0]) if s < 0) if same else None
    err = np.abs(y - sides[:, None, :] * yr[None, :, None]).max(axis=(1, 2))
    return {"sides": sides, "V1": V1, "V2": V2, "n_agree": n_agree, "n": int(y.shape[0]),
            "gauge": gauge, "error": mean_ci(err)}


# ---------------------------------------------------------------------------
# C4, C5: faults
# ---------------------------------------------------------------------------

def _in_windows(t: np.ndarray, windows) -> np.ndarray:
    on = np.zeros(t.shape, bool)
    for a, b in windows:
        on |= (t >= a) & (t < b)
    return on


def actuator_fault_check(ds: xr.Dataset, windows=None, *, nu: float = FAULT_NU,
                         rho: float = FAULT_RHO, rtol: float = 1e-9) -> dict:
    """C4: do the actuator outputs follow eq. (42)?

    Inside the windows actuator 1 must output ``omega = nu`` (TLOE) and
    actuator 2 ``omega = rho u`` (PLOE); outside, ``omega = u``.  The
    windows and values are the paper's (eq. 42), not read from the result,
    so a wrong fault schedule is caught too.

    Parameters
    ----------
    ds : xarray.Dataset
        Needs ``u`` and ``omega`` (path, time, agent, actuator).
    windows : list of (start, end), optional
        Default :func:`paper_fault_windows` of the horizon.
    nu, rho : float
        Eq. (42): 1 and 0.5.
    rtol : float
        Relative tolerance of the comparisons (``|d| <= rtol max(1, |ref|)``):
        the kernel computes ``rho u + nu`` in double precision.

    Returns
    -------
    dict
        For ``"tloe"``, ``"ploe"`` and ``"healthy"``: ``(matching, total)``
        sample counts over surviving samples (finite u); ``"windows"``: the
        windows used.
    """
    if windows is None:
        windows = paper_fault_windows(_horizon(ds))
    t = ds.time.values
    on = _in_windows(t, windows)
    u = _ptai(ds.u)
    om = _ptai(ds.omega)
    ok = np.isfinite(u) & np.isfinite(om)

    def count(mask, ref, h):
        ref = np.broadcast_to(np.asarray(ref, float), u.shape)[..., h]
        m = mask[None, :, None] & ok[..., h]
        close = np.abs(om[..., h] - ref) <= rtol * np.maximum(1.0, np.abs(ref))
        return int((m & close).sum()), int(m.sum())

    res = {"windows": list(windows)}
    res["tloe"] = count(on, nu, 0)
    res["ploe"] = count(on, rho * u, 1) if u.shape[-1] > 1 else (0, 0)
    hm, ht = 0, 0
    for h in range(u.shape[-1]):
        a, b = count(~on, u, h)
        hm, ht = hm + a, ht + b
    res["healthy"] = (hm, ht)
    return res


def fault_window_tracking(ds: xr.Dataset, windows=None) -> list[tuple[tuple[float, float], Estimate]]:
    """C5: E max_{t in W} max_i |z_i1| for every fault window W in the horizon.

    Parameters
    ----------
    ds : xarray.Dataset
    windows : list of (start, end), optional
        Default :func:`paper_fault_windows` of the horizon.

    Returns
    -------
    list of ((start, end), Estimate)
        Over the surviving paths and the recorded samples of the window
        (clipped to the horizon).
    """
    if windows is None:
        windows = paper_fault_windows(_horizon(ds))
    st = path_status(ds)
    t = ds.time.values
    z = np.abs(_ptai(ds.z))[st["alive"]]
    out = []
    for a, b in windows:
        m = (t >= a) & (t < b)
        if z.shape[0] == 0 or not m.any():
            out.append(((a, b), Estimate(float("nan"), float("nan"), float("nan"), 0)))
            continue
        out.append(((a, b), mean_ci(z[:, m, :].max(axis=(1, 2)))))
    return out


# ---------------------------------------------------------------------------
# C6: transient performance
# ---------------------------------------------------------------------------

def transient_metrics(ds: xr.Dataset) -> dict[str, np.ndarray]:
    """C6: per-path transient metrics (NaN where a path does not qualify).

    Parameters
    ----------
    ds : xarray.Dataset

    Returns
    -------
    dict of ndarray, one value per path
        ``"iae"``: ``sum_i int_0^{T_s} |z_i1| dt`` (running statistic
        ``iae_transient``; NaN for paths that stopped before T_s);
        ``"peak_fault"``: ``max_{t in [t_f, t_f + 5)} max_i |z_i1|`` after
        the first fault onset t_f of eq. (42) (NaN when the horizon ends
        before t_f or the path stopped);
        ``"settle"``: the first recorded time after which
        ``max_i |z_i1| < 2 sigma_inf`` at every later recorded sample (NaN
        for a path that stopped or never settled, and when the horizon ends
        before T_s).
    """
    st = path_status(ds)
    t = ds.time.values
    Ts = _settling(ds)
    sinf = _sigma_inf(ds)
    z = np.abs(_ptai(ds.z))
    P = z.shape[0]
    iae = np.asarray(ds.iae_transient.transpose("path", "agent").values, float).sum(axis=1)
    stop_time = stop_times(ds)
    iae = np.where(st["stopped"] & ~(stop_time >= Ts), np.nan, iae)
    if _horizon(ds) < Ts:
        iae[:] = np.nan
    wins = paper_fault_windows(_horizon(ds))
    peak = np.full(P, np.nan)
    if wins:
        a, b = wins[0]
        m = (t >= a) & (t < b)
        if m.any():
            peak = z[:, m, :].max(axis=(1, 2))
            peak[st["stopped"]] = np.nan
    settle = np.full(P, np.nan)
    zmax = z.max(axis=2)
    for p in range(P if _horizon(ds) >= Ts else 0):
        if st["stopped"][p]:
            continue
        above = np.flatnonzero(~(zmax[p] < SETTLE_FACTOR * sinf))
        if above.size == 0:
            settle[p] = float(t[0])
        elif above[-1] + 1 < t.size:
            settle[p] = float(t[above[-1] + 1])
    return {"iae": iae, "peak_fault": peak, "settle": settle}


TRANSIENT_NAMES = {
    "iae": "IAE sum_i int_0^T_s abs(z_i1) dt",
    "peak_fault": "peak max_i abs(z_i1) in the first fault window",
    "settle": "time after which max_i abs(z_i1) < 2 sigma_inf [s]",
}
"""C6: the metrics of :func:`transient_metrics`."""
TRANSIENT_MEASURED = {
    "iae": "E over the paths of the IAE (running statistic, every step)",
    "peak_fault": "E over the paths of max over [t_f, t_f + 5) and agents of abs(z_i1), "
                  "t_f = 5 s the first fault onset (recorded samples)",
    "settle": "E over the paths of the first recorded time after which every later sample "
              "has max_i abs(z_i1) < 2 sigma_inf",
}
"""C6: how each metric is measured."""


def _paired(ds_a: xr.Dataset, ds_b: xr.Dataset) -> bool:
    keys = ("seed", "dt", "noise_scale", "method", "brownian_substeps")
    return (ds_a.sizes["path"] == ds_b.sizes["path"]
            and all(ds_a.attrs.get(k) == ds_b.attrs.get(k) for k in keys))


def compare_transient(ds_paper: xr.Dataset, ds_comparison: xr.Dataset) -> list[dict]:
    """C6: the paper's FTPF against the comparison FTPF (R2), metric by metric.

    When both runs share seed, paths, dt, method and noise scale they share
    their Brownian paths, and the difference is taken path by path (paired);
    otherwise Welch's interval of the difference of the means is used.

    Parameters
    ----------
    ds_paper : xarray.Dataset
        Run with the improved FTPF (Lemma 4).
    ds_comparison : xarray.Dataset
        Run with ``ftpf="classic"``.

    Returns
    -------
    list of dict
        Per metric of :func:`transient_metrics`: ``metric``, ``name``,
        ``paper`` and ``comparison`` (Estimate), ``difference`` (Estimate of
        paper - comparison), ``paired`` (bool), ``verdict``: ``holds`` when
        the difference's interval lies below 0 (smaller is better for every
        metric), ``fails`` when above, ``undecided`` when it contains 0,
        ``n/a`` when a metric is undefined.
    """
    ma, mb = transient_metrics(ds_paper), transient_metrics(ds_comparison)
    paired = _paired(ds_paper, ds_comparison)
    rows = []
    for key in ("iae", "peak_fault", "settle"):
        a, b = ma[key], mb[key]
        ea, eb = mean_ci(a), mean_ci(b)
        if paired:
            diff = mean_ci(a - b)
        else:
            diff = _welch(a, b)
        rows.append({"metric": key, "name": TRANSIENT_NAMES[key], "paper": ea,
                     "comparison": eb, "difference": diff, "paired": paired,
                     "verdict": _sign_verdict(diff)})
    return rows


def _welch(a, b) -> Estimate:
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    a, b = a[np.isfinite(a)], b[np.isfinite(b)]
    if a.size == 0 or b.size == 0:
        return Estimate(float("nan"), float("nan"), float("nan"), 0)
    d = float(a.mean() - b.mean())
    n = min(a.size, b.size)
    if a.size < 2 or b.size < 2:
        return Estimate(d, float("nan"), float("nan"), 1)
    va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
    se = math.sqrt(va + vb)
    if se == 0:
        return Estimate(d, d, d, n)
    df = (va + vb) ** 2 / (va ** 2 / (a.size - 1) + vb ** 2 / (b.size - 1))
    half = float(stats.t.ppf(0.5 + CONFIDENCE / 2, df) * se)
    return Estimate(d, d - half, d + half, n)


def _sign_verdict(diff: Estimate) -> str:
    if diff.n == 0 or not math.isfinite(diff.value):
        return "n/a (metric undefined)"
    if diff.n == 1 or not math.isfinite(diff.lo):
        if diff.value < 0:
            return "holds (1 path, no CI)"
        return "fails (1 path, no CI)" if diff.value > 0 else "undecided (equal)"
    if diff.hi < 0:
        return "holds"
    if diff.lo > 0:
        return "fails (the comparison FTPF is better)"
    return "undecided (95 % CI of the difference contains 0)"


# ---------------------------------------------------------------------------
# C7: boundedness
# ---------------------------------------------------------------------------

SIGNALS = {"u": "max |u_ih|", "x": "max |x_ij|", "theta_hat": "max Thetahat_i",
           "vartheta_hat": "max varthetahat_i", "phi_hat": "max phihat_i"}


def signal_bounds(ds: xr.Dataset) -> dict[str, tuple[Estimate, float]]:
    """C7: the largest |u|, |x|, Thetahat, varthetahat, phihat seen.

    ``u`` and ``x`` use the running statistics ``max_abs_u`` and
    ``max_abs_x`` (every step); the adaptive estimates use the recorded
    samples.  All paths count (a stopped path's values up to its stop); the
    lower end of an interval is clipped at 0 (a maximum of an absolute value).

    Parameters
    ----------
    ds : xarray.Dataset

    Returns
    -------
    dict
        signal -> (Estimate of the per-path maximum, largest value over all
        paths).
    """
    out = {}
    for key in SIGNALS:
        if key == "u":
            per = np.asarray(ds.max_abs_u.values, float).max(axis=-1)
        elif key == "x":
            per = np.asarray(ds.max_abs_x.values, float).max(axis=-1)
        else:
            a = np.abs(_ptai(ds[key]))
            with np.errstate(invalid="ignore"):
                per = np.array([np.nanmax(row) if np.isfinite(row).any() else np.nan
                                for row in a.reshape(a.shape[0], -1)])
        est = mean_ci(per)
        if est.n > 1 and est.lo < 0:        # a maximum of |.| is >= 0
            est = Estimate(est.value, 0.0, est.hi, est.n)
        out[key] = (est, float(np.nanmax(per)) if np.isfinite(per).any() else float("nan"))
    return out


# ---------------------------------------------------------------------------
# C8: compensation signals
# ---------------------------------------------------------------------------

def eta_decay(ds: xr.Dataset, late_fraction: float = ETA_LATE_FRACTION) -> list[dict]:
    """C8: late size of the compensation signals eta_ij against their transient peak.

    Parameters
    ----------
    ds : xarray.Dataset
        Needs ``eta`` (path, time, agent, step).
    late_fraction : float
        The late part is the last `late_fraction` of the horizon, and
        ``t >= T_s``.

    Returns
    -------
    list of dict, one per step j
        ``step``; ``late`` (Estimate over the surviving paths of
        ``max_{late t, i} |eta_ij|``); ``peak`` (Estimate of
        ``max_{t < T_s, i} |eta_ij|``); ``ratio`` (late / peak of the means);
        ``window`` (the late time span).
    """
    st = path_status(ds)
    t = ds.time.values
    H = _horizon(ds)
    Ts = _settling(ds)
    t0 = max(Ts, (1.0 - late_fraction) * H)
    late = t >= t0
    early = t < Ts
    eta = np.abs(_ptai(ds.eta))[st["alive"]]
    out = []
    for j in range(eta.shape[-1]):
        e = eta[..., j]
        if e.shape[0] == 0 or not late.any() or not np.isfinite(e[:, late]).any():
            lt = Estimate(float("nan"), float("nan"), float("nan"), 0)
        else:
            lt = mean_ci(np.nanmax(e[:, late, :], axis=(1, 2)))
        if e.shape[0] == 0 or not early.any():
            pk = Estimate(float("nan"), float("nan"), float("nan"), 0)
        else:
            pk = mean_ci(np.nanmax(e[:, early, :], axis=(1, 2)))
        ratio = lt.value / pk.value if (lt.n and pk.n and pk.value > 0) else float("nan")
        out.append({"step": int(ds.step.values[j]) if "step" in ds.coords else j + 1,
                    "late": lt, "peak": pk, "ratio": ratio, "window": (t0, H)})
    return out


# ---------------------------------------------------------------------------
# C9: leaving the funnel
# ---------------------------------------------------------------------------

def funnel_exit_probability(ds: xr.Dataset) -> dict:
    """C9: share of paths that left the funnel, diverged or hit the step floor (Wilson).

    The three ways a path stops are kept apart (status codes of
    :mod:`fuzzybct._kernel.status`): it left the funnel (``|z_i1| >= sigma``,
    objective (b) of the paper broken), the integrator diverged (non-finite or
    huge state), or the adaptive step fell below ``dt_min`` (step underflow:
    the integrator gave up, which says nothing either way about the loop).

    Parameters
    ----------
    ds : xarray.Dataset

    Returns
    -------
    dict
        ``n``; ``exited``, ``diverged``, ``underflow``, ``stopped`` (counts);
        ``p_stop``, ``p_exit``, ``p_div``, ``p_under`` as ``(p, lo, hi)``
        (Wilson 95 %); ``median_stop_time`` over every stopped path and
        ``median_exit_time``, ``median_div_time``, ``median_under_time`` per
        kind (s, NaN when no such path).
    """
    st = path_status(ds)
    n = st["n"]
    stop_t = stop_times(ds)

    def med(mask):
        return float(np.nanmedian(stop_t[mask])) if mask.any() and \
            np.isfinite(stop_t[mask]).any() else float("nan")

    return {"n": n, "exited": st["n_exited"], "diverged": st["n_diverged"],
            "underflow": st["n_underflow"], "stopped": st["n_stopped"],
            "p_stop": wilson_interval(st["n_stopped"], n),
            "p_exit": wilson_interval(st["n_exited"], n),
            "p_div": wilson_interval(st["n_diverged"], n),
            "p_under": wilson_interval(st["n_underflow"], n),
            "median_stop_time": med(st["stopped"]),
            "median_exit_time": med(st["exited"]),
            "median_div_time": med(st["diverged"]),
            "median_under_time": med(st["underflow"])}


def _stop_kinds(ds: xr.Dataset) -> np.ndarray:
    st = path_status(ds)
    kind = np.full(st["n"], "ran to the horizon", dtype=object)
    kind[st["exited"]] = "left the funnel"
    kind[st["diverged"]] = "diverged"
    kind[st["underflow"]] = "step underflow"
    return kind


STOP_AGREEMENT = (5e-3, 0.03)
"""Default ``(atol, rtol)`` of :func:`stop_agreement` [s, 1]."""


def stops_agree(kind_a: str, time_a: float, kind_b: str, time_b: float, *,
                atol: float = STOP_AGREEMENT[0], rtol: float = STOP_AGREEMENT[1]) -> bool:
    """Whether two stops of one path (or graph) agree: the rule of :func:`stop_agreement`.

    Parameters
    ----------
    kind_a, kind_b : str
        How each run ended (``"ran to the horizon"`` or a stop's kind).
    time_a, time_b : float
        When [s] (ignored for a run that ran to the horizon).
    atol, rtol : float
        Two stops agree when their kinds are the same and
        ``|t_a - t_b| <= atol + rtol * max(t_a, t_b)``.

    Returns
    -------
    bool
        True also when both ran to the horizon.
    """
    if kind_a != kind_b:
        return False
    if kind_a == "ran to the horizon":
        return True
    return bool(abs(time_a - time_b) <= atol + rtol * max(time_a, time_b))


def stop_agreement(a: xr.Dataset, b: xr.Dataset, *, atol: float = STOP_AGREEMENT[0],
                   rtol: float = STOP_AGREEMENT[1]) -> list[dict]:
    """Per path, whether two runs on the same Brownian paths stop alike.

    A path's stop is the loop's, not the integrator's tolerance, when runs at
    two tolerances stop it the same way at about the same time; a stop that
    moves with the tolerance (or vanishes) is the solver's.  This is the test
    behind the verdicts of ``docs/results`` ("two tolerances agree").

    Parameters
    ----------
    a, b : xarray.Dataset
        Results of :func:`fuzzybct.simulate` of the same scenario, seed and
        paths (``first_path`` included), e.g. the adaptive trapezoidal rule
        at two ``rtol``.
    atol, rtol : float
        Two stops agree when their kinds are the same and
        ``|t_a - t_b| <= atol + rtol * max(t_a, t_b)`` [s]; two paths that
        both ran to the horizon agree.

    Returns
    -------
    list of dict
        One per path: ``path``, ``kind_a``, ``kind_b`` (``"ran to the horizon"``, ``"left
        the funnel"``, ``"diverged"``, ``"step underflow"``), ``time_a``,
        ``time_b`` (s, NaN for a path that ran to the horizon), ``difference`` (s) and
        ``agree`` (bool).

    Raises
    ------
    ValueError
        If the runs are not of the same scenario, seed and paths.
    """
    for key in ("scenario", "seed", "first_path"):
        va, vb = a.attrs.get(key), b.attrs.get(key)
        if va is not None and vb is not None and str(va) != str(vb):
            raise ValueError(f"stop_agreement: the runs differ in {key!r} ({va!r} and "
                             f"{vb!r}): they do not share their Brownian paths")
    na, nb_ = int(a.sizes.get("path", 1)), int(b.sizes.get("path", 1))
    if na != nb_:
        raise ValueError(f"stop_agreement: the runs have {na} and {nb_} paths")
    ka, kb = _stop_kinds(a), _stop_kinds(b)
    ta, tb = stop_times(a), stop_times(b)
    out = []
    for p in range(na):
        d = abs(float(ta[p]) - float(tb[p]))
        agree = stops_agree(str(ka[p]), float(ta[p]), str(kb[p]), float(tb[p]),
                            atol=atol, rtol=rtol)
        if ka[p] == kb[p] == "ran to the horizon":
            d = float("nan")
        out.append({"path": int(a["path"].values[p]) if "path" in a.coords else p,
                    "kind_a": str(ka[p]), "kind_b": str(kb[p]), "time_a": float(ta[p]),
                    "time_b": float(tb[p]), "difference": d, "agree": agree})
    return out


def stopped_text(st: dict) -> str:
    """The stopped paths of :func:`path_status` in words, each kind apart.

    Parameters
    ----------
    st : dict
        A result of :func:`path_status`.

    Returns
    -------
    str
        e.g. ``"1/4 left the funnel, 1/4 diverged, 2/4 step underflow"`` (kinds
        with no path are left out; ``""`` when no path stopped).
    """
    n = st["n"]
    parts = [f"{st[k]}/{n} {w}" for k, w in (("n_exited", "left the funnel"),
                                              ("n_diverged", "diverged"),
                                              ("n_underflow", "step underflow"))
             if st.get(k, 0)]
    return ", ".join(parts)


def stop_verdict(st: dict) -> str | None:
    """The verdict that stopped paths impose on a claim, or ``None`` if none stopped.

    A path that left the funnel or diverged makes the claim fail.  A path that
    only hit the step floor (step underflow) decides nothing: the claim is
    ``undecided``, never ``holds``.

    Parameters
    ----------
    st : dict
        A result of :func:`path_status`.

    Returns
    -------
    str or None
    """
    if st["n_exited"] or st["n_diverged"]:
        return f"fails ({stopped_text(st)})"
    if st.get("n_underflow", 0):
        return (f"undecided ({st['n_underflow']}/{st['n']} paths stopped at the step floor "
                "dt_min: the integrator gave up, neither held nor failed)")
    return None


# ---------------------------------------------------------------------------
# verdicts and cells
# ---------------------------------------------------------------------------

@dataclass(frozen=True)
class Cell:
    """One claim measured on one run: a cell of the claims table.

    Attributes
    ----------
    claim : str
        Row id (``"C1.2"``, ``"C7.u"``, ...).
    run : str
        Run id.
    text : str
        The measured value as printed (mean [95 % CI] and context).
    verdict : str
        ``holds``, ``fails (...)``, ``undecided (...)`` or ``n/a (...)``.
    value : float
        The main number (NaN if none), for machine use.
    extra : dict
        Further numbers for the report (interval ends, counts); not compared.
    """

    claim: str
    run: str
    text: str
    verdict: str
    value: float = float("nan")
    extra: dict = field(default_factory=dict, compare=False)


def verdict_keyword(verdict: str) -> str:
    """First word of a verdict: ``holds``, ``fails``, ``undecided`` or ``n/a``.

    Parameters
    ----------
    verdict : str

    Returns
    -------
    str
    """
    return verdict.split(" ", 1)[0] if verdict else "n/a"


def _upper_verdict(est: Estimate, bound: float, st: dict, *, needs_settling=True,
                   reached: bool = True) -> str:
    """``value < bound`` over surviving paths; stopped paths make the claim fail."""
    k, n = st["n_stopped"], st["n"]
    if not reached:
        return "n/a (horizon ends before T_s)" if needs_settling else "n/a (outside the horizon)"
    if k:
        return stop_verdict(st)
    if est.n == 0 or not math.isfinite(est.value):
        return "n/a (no value)"
    if est.n == 1 or not math.isfinite(est.hi):
        return ("holds (1 path, no CI)" if est.value < bound else "fails (1 path, no CI)")
    if est.hi < bound:
        return "holds"
    if est.lo >= bound:
        return "fails"
    return "undecided (95 % CI contains the bound)"


def _reached(ds: xr.Dataset, t: float) -> bool:
    return _horizon(ds) >= t


def claim_cells(ds: xr.Dataset, run: str) -> list[Cell]:
    """Every claim of :data:`CLAIMS` measured on one result.

    Parameters
    ----------
    ds : xarray.Dataset
        A result.
    run : str
        The run's id (put into every cell).

    Returns
    -------
    list of Cell
        In table order: C1.<agent>..., C1.sup, C2, C3, C4, C5.<window>...,
        C6.iae, C6.peak_fault, C6.settle (the values of this run; the
        comparison's verdict comes from :func:`compare_transient`), C7.<signal>...,
        C8.<step>..., C9.
    """
    st = path_status(ds)
    sinf = _sigma_inf(ds)
    Ts = _settling(ds)
    reached = _reached(ds, Ts)
    cells: list[Cell] = []
    agents = [int(a) for a in ds.agent.values]
    for a, est in zip(agents, max_z_after_settling(ds)):
        cells.append(Cell(f"C1.{a}", run, est.text(), _upper_verdict(est, sinf, st,
                                                                     reached=reached),
                          est.value))
    est = sup_mean_abs_z(ds)
    cells.append(Cell("C1.sup", run, est.text(), _upper_verdict(est, sinf, st, reached=reached),
                      est.value))
    est, bound = tracking_error_after_settling(ds)
    cells.append(Cell("C2", run, f"{est.text()} (bound {fmt(bound)})",
                      _upper_verdict(est, bound, st, reached=reached), est.value,
                      {"bound": bound}))
    bp = observed_bipartition(ds)
    if not reached:
        cells.append(Cell("C3", run, "n/a", "n/a (horizon ends before T_s)"))
    elif bp["n"] == 0:
        cells.append(Cell("C3", run, "no surviving path", stop_verdict(st)))
    else:
        seen = (f"V1 = {_set(bp['V1'])}, V2 = {_set(bp['V2'])}" if bp["V1"] is not None
                else "the paths disagree")
        text = (f"{seen}; {bp['n_agree']}/{bp['n']} paths as the paper; "
                f"max |y_i - S_i y_r| = {bp['error'].text()}")
        if st["n_stopped"]:
            verdict = stop_verdict(st)
        else:
            verdict = "holds" if bp["n_agree"] == bp["n"] else \
                f"fails ({bp['n'] - bp['n_agree']}/{bp['n']} paths on other sides)"
        cells.append(Cell("C3", run, text, verdict, float(bp["n_agree"])))
    fc = actuator_fault_check(ds)
    if not fc["windows"]:
        cells.append(Cell("C4", run, "n/a", "n/a (horizon ends before the first fault, 5 s)"))
    else:
        parts = []
        good = True
        for key, what in (("tloe", "TLOE omega_i1 = 1"), ("ploe", "PLOE omega_i2 = 0.5 u_i2"),
                          ("healthy", "healthy omega = u")):
            m, n = fc[key]
            parts.append(f"{what}: {m}/{n}")
            good &= n > 0 and m == n
        cells.append(Cell("C4", run, "; ".join(parts), "holds" if good else
                          "fails (outputs differ from eq. (42))",
                          float(fc["tloe"][0] + fc["ploe"][0])))
    for (a, b), est in fault_window_tracking(ds, paper_fault_windows(max(_horizon(ds), 10.0))):
        inside = _horizon(ds) > a
        cells.append(Cell(f"C5.{a:g}", run, est.text() if inside else "n/a",
                          _upper_verdict(est, sinf, st, needs_settling=False, reached=inside),
                          est.value))
    tm = transient_metrics(ds)
    for key in ("iae", "peak_fault", "settle"):
        est = mean_ci(tm[key])
        cells.append(Cell(f"C6.{key}", run, est.text(), "see the FTPF comparison", est.value))
    for key, (est, mx) in signal_bounds(ds).items():
        if st["n_diverged"]:
            verdict = f"fails ({st['n_diverged']}/{st['n']} paths diverged)"
        elif st["n_exited"]:
            verdict = f"fails ({st['n_exited']}/{st['n']} paths left the funnel: e* unbounded)"
        elif st["n_underflow"]:
            verdict = stop_verdict(st)
        elif math.isfinite(mx):
            verdict = f"holds (on [0, {fmt(_horizon(ds))}] s)"
        else:
            verdict = "n/a (no value)"
        cells.append(Cell(f"C7.{key}", run, f"{est.text()}; largest {fmt(mx)}", verdict,
                          est.value, {"max": mx}))
    for row in eta_decay(ds):
        lt, pk = row["late"], row["peak"]
        if not reached or lt.n == 0:
            why = "n/a (horizon ends before T_s)" if not reached else (
                stop_verdict(st) if st["n_stopped"] else "n/a (no value)")
            cells.append(Cell(f"C8.{row['step']}", run, "n/a", why))
            continue
        text = (f"{lt.text()} on [{fmt(row['window'][0])}, {fmt(row['window'][1])}] s; "
                f"peak {pk.text()}; ratio {fmt(row['ratio'])}")
        if st["n_stopped"]:
            verdict = stop_verdict(st)
        elif row["ratio"] < ETA_DECAY_RATIO:
            verdict = "holds"
        else:
            verdict = f"fails (stays at {fmt(100 * row['ratio'])} % of its peak: bounded, " \
                      "not decaying to 0)"
        cells.append(Cell(f"C8.{row['step']}", run, text, verdict, lt.value,
                          {"ratio": row["ratio"]}))
    fe = funnel_exit_probability(ds)
    p, lo, hi = fe["p_stop"]
    text = (f"left the funnel {fe['exited']}/{fe['n']}, diverged {fe['diverged']}/{fe['n']}, "
            f"step underflow {fe['underflow']}/{fe['n']}; P = {fmt(p)} "
            f"[{fmt(lo)}, {fmt(hi)}]")
    if fe["stopped"]:
        text += "; median stop at " + ", ".join(
            f"{fmt(fe[key])} s ({what})" for key, cnt, what in (
                ("median_exit_time", "exited", "funnel"), ("median_div_time", "diverged",
                                                           "divergence"),
                ("median_under_time", "underflow", "underflow")) if fe[cnt])
        if fe["exited"] or fe["diverged"]:
            verdict = f"fails ({stopped_text(st)})"
        else:
            verdict = stop_verdict(st)
    else:
        verdict = f"holds (P <= {fmt(hi)} at 95 %)"
    cells.append(Cell("C9", run, text, verdict, p, {"lo": lo, "hi": hi}))
    return cells


def _set(agents) -> str:
    return "{" + ", ".join(str(a) for a in agents) + "}"


def overall_verdict(verdicts: dict[str, str]) -> str:
    """Combine one claim's verdicts over several runs into one sentence.

    Parameters
    ----------
    verdicts : dict
        run id -> verdict (as in :class:`Cell`).

    Returns
    -------
    str
        ``holds`` / ``fails`` / ``undecided`` / ``n/a`` when every applicable
        run agrees, else ``holds only for <runs>; fails for <runs>; ...``.
    """
    groups: dict[str, list[str]] = {}
    for run, v in verdicts.items():
        groups.setdefault(verdict_keyword(v), []).append(run)
    applicable = {k: v for k, v in groups.items() if k not in ("n/a", "see")}
    if not applicable:
        return "n/a"
    if len(applicable) == 1:
        (k, runs), = applicable.items()
        return f"{k} ({len(runs)} run{'s' if len(runs) > 1 else ''})"
    parts = []
    for k, lead in (("holds", "holds only for"), ("fails", "fails for"),
                    ("undecided", "undecided for")):
        if k in applicable:
            parts.append(f"{lead} {', '.join(applicable[k])}")
    return "; ".join(parts)
