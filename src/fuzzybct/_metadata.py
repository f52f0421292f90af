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
from fuzzybct._outcome import model_units, nan_note, path_status

__all__ = ["annotate", "mat_metadata", "VARIABLES"]

# name -> (units, long_name, description).  "OUT" / "IN" are replaced by the output
# and input units of the scenario's models ("1" unless every follower is a vehicle).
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
    "x": ("1", "follower state", "x_ij in the model's units (vehicles: x_i1 in m, x_i2 in "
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

    A per-path statistic that no path could compute (the horizon ends before
    ``T_s``, or every path stopped before it) also gets a ``note`` saying why.

    Parameters
    ----------
    ds : xarray.Dataset
        A result of :func:`fuzzybct.simulate`.

    Returns
    -------
    xarray.Dataset
        `ds` itself.
    """
    out_u, in_u = model_units(ds)
    for name in list(ds.variables):
        if name not in VARIABLES:
            continue
        units, long_name, desc = VARIABLES[name]
        units = units.replace("OUT", out_u).replace("IN", in_u)
        if units.startswith("1 ") and units != "1":
            units = units[2:]
        ds[name].attrs.update({"units": units, "long_name": long_name,
                               "description": desc})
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
