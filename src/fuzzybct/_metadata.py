"""Units, names in words and equations on every variable of a result.

:func:`annotate` is applied to every result of :func:`fuzzybct.simulate`, so
that the netCDF file says what each number means (CF ``units``,
``long_name``) and where it comes from (``description`` with the paper's
equation); :func:`mat_metadata` carries the same into the ``.mat`` file.
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from fuzzybct._kernel import status as _status
from fuzzybct._outcome import agent_units, nan_note, path_status, per_agent

__all__ = ["annotate", "mat_metadata", "VARIABLES"]

# name -> (units, long_name, description).  "OUT" / "IN" / "STATES" are replaced by the
# output, input and state units of each follower's model (fuzzybct._outcome.MODEL_UNITS).
VARIABLES: dict[str, tuple[str, str, str]] = {
    "time": ("s", "time", "simulated time t_k = k * record_every, built from integers"),
    "path": ("1", "Monte Carlo path", "path p uses the random stream SeedSequence(seed)"
                                       ".spawn(paths)[p]"),
    "agent": ("1", "follower", "follower i = 1 .. N (as in the paper)"),
    "actuator": ("1", "actuator", "actuator h = 1 .. M_i of a follower (eq. 10)"),
    "state": ("1", "state index", "state j = 1 .. n_i of a follower (eq. 9)"),
    "step": ("1", "backstepping step", "step j = 1 .. n_i of the design (eqs. 16-33)"),
    "filter": ("1", "command filter", "filter j = 1 .. n_i - 1 behind step j"),
    "gauge": ("1", "group sign S_i", "S_i = +1 follows y_r, -1 follows -y_r (Lemma 2)"),
    "y": ("OUT", "follower output", "y_i = x_i1 (eq. 9)"),
    "x": ("STATES", "follower state", "x_ij in the model's units (vehicles: x_i1 in m, x_i2 in "
                                 "m/s), eq. (9)"),
    "y_r": ("OUT", "leader output", "y_r(t), bounded with a bounded derivative"),
    "z": ("OUT", "bipartite consensus error", "z_i1 = q_i y_i - sum_m a_im y_m - b_i y_r "
                                              "(eq. 11)"),
    "sigma": ("OUT", "performance function", "sigma(t), the funnel |z_i1| < sigma "
                                              "(Lemma 4)"),
    "e_star": ("1", "transformed error", "e*_i1 = tan(pi z_i1 / (2 sigma)) (eq. 12)"),
    "u": ("IN", "commanded actuator input", "u_ih of the control law (eq. 33)"),
    "omega": ("IN", "actuator output", "omega_ih = rho u_ih or nu under faults (eq. 10)"),
    "eta": ("1", "compensation signal", "eta_ij of the compensators (eqs. 17, 23)"),
    "alpha_star": ("1", "command-filter output", "alphastar_ij, filtered virtual control "
                                                 "(tau alphastar' + alphastar = alpha)"),
    "theta_hat": ("1", "adaptive estimate Thetahat", "Thetahat_i (eq. 34)"),
    "vartheta_hat": ("1", "adaptive estimate varthetahat", "varthetahat_i (eq. 34)"),
    "phi_hat": ("1", "adaptive estimate phihat", "phihat_i (eq. 34)"),
    "bipartite_error": ("OUT", "bipartite tracking error", "y_i - S_i y_r (eq. 40)"),
    "funnel_exit_time": ("s", "time the path left the funnel",
                         "first step with |z_i1| >= sigma for some i; NaN: never"),
    "diverged_time": ("s", "time the path diverged",
                      "first step with a non-finite state or |state| > 1e12; NaN: never"),
    "step_underflow_time": ("s", "time the step fell below dt_min",
                            "implicit methods: the step a path needed fell below dt_min "
                            "(status step_underflow); NaN: never"),
    "accepted_steps": ("1", "accepted steps", "implicit methods: steps accepted on the path"),
    "rejected_steps": ("1", "rejected steps", "implicit methods: steps rejected (error "
                                              "estimate, funnel edge, unsolved Newton)"),
    "saturation_events": ("1", "clipped steps", "steps with |z / sigma| clipped "
                                                "(on_funnel_exit = saturate)"),
    "status": ("1", "path status", "how the path ended: " + ", ".join(
        f"{i} {n}" for i, n in enumerate(_status.NAMES))),
    "stop_time": ("s", "time the path stopped", "time of the event that ended the path "
                                                "(status != 0); NaN: ran to the horizon"),
    "stop_agent": ("1", "follower concerned by the stop",
                   "follower (1-based) whose |z_i1| reached sigma or whose function returned "
                   "a non-finite value; 0: none"),
    "max_abs_z_after_settling": ("OUT", "largest |z_i1| after the settling time",
                                 "max over every step t >= T_s of |z_i1| (Theorem 1: "
                                 "below sigma_inf)"),
    "max_abs_u": ("IN", "largest |u_ih|", "max over every step and actuator of |u_ih| "
                                          "(eq. 33)"),
    "iae_transient": ("OUT s", "integral of |z_i1| before the settling time",
                      "int_0^min(T_s, end) |z_i1| dt over every step"),
    "max_abs_x": ("1", "largest |x_ij|", "max over every step and state of |x_ij| "
                                         "(objective (a), SGUUB)"),
}


def annotate(ds: xr.Dataset) -> xr.Dataset:
    """Put ``units``, ``long_name`` and ``description`` on every variable, in place.

    The units follow each follower's model (:data:`fuzzybct._outcome.MODEL_UNITS`):
    in a mixed network a variable's ``units`` names each unit with its agents
    (``"1 (agents 1, 2, 4); m (agent 3)"``) and ``units_per_agent`` lists them in
    agent order, separated by ``"; "``.  A per-path statistic that no path could
    compute (the horizon ends before ``T_s``, or every path stopped before it) also
    gets a ``note`` saying why.

    Parameters
    ----------
    ds : xarray.Dataset
        A result of :func:`fuzzybct.simulate`.

    Returns
    -------
    xarray.Dataset
        `ds` itself.
    """
    models = agent_units(ds) or [{"output": "1", "input": "1", "states": "1"}]
    for name in list(ds.variables):
        if name not in VARIABLES:
            continue
        template, long_name, desc = VARIABLES[name]
        each = [_units_of(template, m) for m in models]
        ds[name].attrs.update({"units": per_agent(each), "long_name": long_name,
                               "description": desc})
        if len(set(each)) > 1 and "agent" in ds[name].dims:
            ds[name].attrs["units_per_agent"] = "; ".join(each)   # agent i: the i-th
        else:
            ds[name].attrs.pop("units_per_agent", None)
    if "status" in ds:
        ds["status"].attrs.setdefault("flag_values", np.arange(len(_status.NAMES),
                                                               dtype=np.int8))
        ds["status"].attrs.setdefault("flag_meanings", " ".join(_status.NAMES))
    st = path_status(ds)
    for name in ("max_abs_z_after_settling", "iae_transient"):
        if name in ds and np.isnan(ds[name].values).all():
            note = nan_note(ds, st) or "NaN: no path reached the time span of this statistic"
            ds[name].attrs["note"] = note
    return ds


def _units_of(template: str, model: dict[str, str]) -> str:
    """A variable's units for one follower: `template` with its model's units."""
    units = (template.replace("STATES", model["states"]).replace("OUT", model["output"])
             .replace("IN", model["input"]))
    if units.startswith("1 ") and units != "1":   # "1 s" -> "s"
        units = units[2:]
    return units


def mat_metadata(ds: xr.Dataset) -> dict:
    """The variables' units, long names and descriptions as MATLAB structs.

    Parameters
    ----------
    ds : xarray.Dataset
        An annotated result.

    Returns
    -------
    dict
        ``{"units": {...}, "long_names": {...}, "descriptions": {...}}``, one
        field per variable (``savemat`` writes each dict as a struct).
    """
    out: dict[str, dict[str, str]] = {"units": {}, "long_names": {}, "descriptions": {}}
    for name in ds.variables:
        attrs = ds[name].attrs
        out["units"][name] = str(attrs.get("units", ""))
        out["long_names"][name] = str(attrs.get("long_name", ""))
        out["descriptions"][name] = str(attrs.get("description", "")) + (
            f" ({attrs['note']})" if "note" in attrs else "")
    return out
