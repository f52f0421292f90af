"""How each path of a result ended, and the units of its models.

The layer under both :mod:`fuzzybct.stats` (the Monte Carlo summaries) and
:mod:`fuzzybct._metadata` (the units and notes on every variable): both read a
result's path status and its models' units from here.
"""

from __future__ import annotations

import tomllib

import numpy as np
import xarray as xr

from fuzzybct._kernel import status as _status

__all__ = ["path_status", "nan_note", "model_units", "agent_units", "per_agent", "MODEL_UNITS"]

MODEL_UNITS: dict[str, dict[str, str]] = {
    "vehicle": {"output": "m", "input": "N", "states": "m, m/s"},
}
"""Units of a built-in model, by its name in ``[agents] model``: its output ``y = x_1``,
its actuator inputs and its states ``x_1, x_2, ...``.  A model not listed (the
dimensionless ``numerical`` and ``chain``, a user's ``module:function``) has ``"1"``."""

_DIMENSIONLESS = {"output": "1", "input": "1", "states": "1"}


def path_status(ds: xr.Dataset) -> dict:
    """Which paths ran to the horizon, left the funnel, diverged or hit the step floor.

    Parameters
    ----------
    ds : xarray.Dataset
        A result of :func:`fuzzybct.simulate`.  Uses the per-path ``status``
        codes (:mod:`fuzzybct._kernel.status`) when present, else derives
        them from ``funnel_exit_time``, ``diverged_time`` and
        ``step_underflow_time`` (NaN = never).

    Returns
    -------
    dict
        ``n`` (paths), boolean arrays ``exited`` (left the funnel, status 1),
        ``diverged`` (the integrator's failures: diverged, non-finite leader or
        dynamics, statuses 2, 4, 5), ``underflow`` (the adaptive step fell below
        ``dt_min``, status 3: neither a funnel exit nor a divergence, and never
        a path that held), ``stopped`` (any of the three) and ``alive``
        (status ok), and the counts ``n_exited``, ``n_diverged``,
        ``n_underflow``, ``n_stopped``.
    """
    n = int(ds.sizes["path"]) if "path" in ds.sizes else 1
    if "status" in ds and ds["status"].dims == ("path",):
        code = np.asarray(ds["status"].values).astype(np.int64)
        ex = code == _status.FUNNEL_EXIT
        uf = code == _status.STEP_UNDERFLOW
        dv = (code != _status.OK) & ~ex & ~uf
    else:
        def _hit(name):
            return (np.isfinite(np.asarray(ds[name].values, float)) if name in ds
                    else np.zeros(n, bool))
        ex = _hit("funnel_exit_time")
        uf = _hit("step_underflow_time") & ~ex
        dv = _hit("diverged_time") & ~ex & ~uf
    st = ex | dv | uf
    return {"n": n, "exited": ex, "diverged": dv, "underflow": uf, "stopped": st,
            "alive": ~st, "n_exited": int(ex.sum()), "n_diverged": int(dv.sum()),
            "n_underflow": int(uf.sum()), "n_stopped": int(st.sum())}


def nan_note(ds: xr.Dataset, st: dict) -> str:
    """Why a precision statistic after ``T_s`` is NaN, or ``""``.

    Parameters
    ----------
    ds : xarray.Dataset
        A result of :func:`fuzzybct.simulate`.
    st : dict
        Its :func:`path_status`.

    Returns
    -------
    str
        The note, or ``""`` when the statistic is not NaN for a known reason.
    """
    ts = ds.attrs.get("settling_time")
    hz = ds.attrs.get("horizon")
    if ts is not None and hz is not None and float(hz) < float(ts):
        return (f"NaN: the horizon {float(hz):g} s ends before the settling time "
                f"T_s = {float(ts):g} s; run with a horizon > T_s")
    if st["n"] and not (~st["stopped"]).any():
        under = (f", {st['n_underflow']} hit the step floor" if st.get("n_underflow")
                 else "")
        return (f"NaN: no path ran to the horizon ({st['n_exited']} of {st['n']} left the "
                f"funnel, {st['n_diverged']} diverged{under})")
    return ""


def agent_units(ds: xr.Dataset) -> list[dict[str, str]]:
    """The units of each follower of a result, from its model.

    Parameters
    ----------
    ds : xarray.Dataset
        A result of :func:`fuzzybct.simulate` (reads ``attrs["scenario_toml"]``: one
        ``[agents] model`` for every follower, or a list of one per follower).

    Returns
    -------
    list of dict
        One ``{"output", "input", "states"}`` per follower, in agent order, from
        :data:`MODEL_UNITS` (``"1"`` for a model not listed there).  Empty when the
        result has no ``agent`` dimension and no list of models.
    """
    try:
        models = tomllib.loads(ds.attrs.get("scenario_toml", "")).get("agents", {}).get(
            "model", "numerical")
    except (tomllib.TOMLDecodeError, AttributeError):
        models = "numerical"
    n = int(ds.sizes["agent"]) if "agent" in ds.sizes else None
    if not isinstance(models, list):
        models = [models] * (n if n is not None else 1)
    if n is not None and len(models) != n:   # not this result's scenario: say nothing
        models = ["numerical"] * n
    return [dict(MODEL_UNITS.get(m, _DIMENSIONLESS)) if isinstance(m, str)
            else dict(_DIMENSIONLESS) for m in models]


def per_agent(units: list[str]) -> str:
    """One ``units`` text for a variable whose agents have the units `units`.

    Parameters
    ----------
    units : list of str
        The unit of each follower, in agent order (agent ``i`` is ``units[i - 1]``).

    Returns
    -------
    str
        The unit when all agree (``"m"``), else each unit with its agents, in order of
        first appearance: ``"1 (agents 1, 2, 4); m (agent 3)"``.
    """
    if not units:
        return "1"
    if len(set(units)) == 1:
        return units[0]
    groups: dict[str, list[int]] = {}
    for i, u in enumerate(units, start=1):
        groups.setdefault(u, []).append(i)
    return "; ".join(f"{u} (agent{'s' * (len(a) > 1)} {', '.join(map(str, a))})"
                     for u, a in groups.items())


def model_units(ds: xr.Dataset) -> tuple[str, str]:
    """The output and input units of a result's models.

    Parameters
    ----------
    ds : xarray.Dataset
        A result of :func:`fuzzybct.simulate` (reads ``attrs["scenario_toml"]``).

    Returns
    -------
    tuple of str
        ``("m", "N")`` when every follower is a vehicle, ``("1", "1")`` when every
        follower is dimensionless, and in a mixed network each unit with its agents
        (:func:`per_agent`, e.g. ``"1 (agents 1, 2, 4); m (agent 3)"``).
    """
    units = agent_units(ds)
    return (per_agent([u["output"] for u in units]),
            per_agent([u["input"] for u in units]))
