"""Scenario files: one schema, one loader, one place where bad values are refused.

A scenario is a TOML file with the tables ``[graph]``, ``[leader_signal]``,
``[performance]`` (and optionally ``[comparison_performance]``), ``[agents]``,
``[controller]``, ``[faults]`` and ``[simulation]``.  The built-in scenarios in
``fuzzybct/scenarios/`` are complete, commented examples.

Broadcasting rules (per-agent values)
-------------------------------------
* A scalar field (``delta = 4``) applies to every agent; a flat list of
  length N (``delta = [4, 4, 1, 1]``) gives one value per agent.
* A per-step field (``k``, ``lambda``, ``tau``): a scalar applies to every agent
  and step, a flat list of length N gives one value per agent (all steps), a
  list of lists gives per agent, per step (``k = [[4, 4], [4, 4], [12, 12], [12, 12]]``).
* A vector field (``input_gains``, ``x0``, ``params``, ``eps``): a flat list
  is the vector of every agent, a list of lists one vector per agent.

Agents and actuators are numbered from 1 in files (as in the paper); the
Python API numbers from 0.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import difflib
import math
import sys
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from fuzzybct.agents import AgentModel, _import_njit, builtin_model
from fuzzybct.errors import ScenarioError
from fuzzybct.faults import FaultSchedule
from fuzzybct.fuzzy import CENTERS_DIFFUSION, CENTERS_DRIFT, GaussianBasis
from fuzzybct.graph import SignedDigraph, consensus_error
from fuzzybct.integrators import method_id
from fuzzybct.performance import PerformanceFunction, performance_from_config

__all__ = [
    "Scenario",
    "ControllerParams",
    "LeaderSignal",
    "load_scenario",
    "builtin_scenarios",
    "parse_scenario",
    "schema_rows",
    "schema_text",
    "schema_json",
]

Num = Union[int, float]

MAX_PERIODIC_WINDOWS = 1000
"""Most fault windows per actuator that ``[faults.periodic]`` may create over the horizon."""
MAX_STAGES = 200
"""The most Chebyshev stages per step of ``"sk-rock"`` (``[simulation] stages``)."""


class _Base(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, populate_by_name=True)


def _f(default: Any = ..., *, d: str, units: str = "1", range: str | None = None,
       alias: str | None = None):
    """A schema field with its description, unit and allowed range (``fuzzybct schema``)."""
    extra = {"units": units}
    if range:
        extra["range"] = range
    kw = {"alias": alias} if alias else {}
    return Field(default, description=d, json_schema_extra=extra, **kw)


_S = "s"  # seconds


class GraphCfg(_Base):
    """``[graph]``: the signed digraph and the leader's links (Section II-A, eq. (11))."""

    leader: list[Num] = _f(d="b_i: weight of the link from the leader to follower i, one per "
                             "follower (0: no link; the sign sets the follower's group, "
                             "Lemma 2). Its length is the number of followers N.",
                           range="any real; at least one b_i != 0 (Assumption 1)")
    adjacency: list[list[Num]] | None = _f(
        None, d="A = [a_im], N x N: a_im != 0 when follower i receives from follower m "
                "(> 0 cooperative, < 0 antagonistic); give this or edges",
        range="a_ii = 0 (no self-loops); structurally balanced (Assumption 1)")
    edges: list[list[Num]] | None = _f(
        None, d="the same graph as a list of [i, m, a_im]: follower i receives from "
                "follower m with weight a_im (1-based agents); give this or adjacency",
        range="1 <= i, m <= N, i != m, a_im != 0")
    label: str = _f("", d="a label shown in figures and reports (e.g. how a missing figure "
                          "of the paper was reconstructed)", units="text")


class LeaderCfg(_Base):
    """``[leader_signal]``: the leader's output ``y_r(t)`` (bounded, with a bounded derivative)."""

    kind: Literal["sine", "constant", "function"] = _f(
        "sine", d="sine: y_r = amplitude sin(frequency t + phase) + offset; constant: "
                  "y_r = value; function: a numba function of your own", units="choice")
    amplitude: Num = _f(1.0, d="amplitude of the sine", units="output unit")
    frequency: Num = _f(1.0, d="angular frequency of the sine", units="rad/s")
    phase: Num = _f(0.0, d="phase of the sine", units="rad")
    offset: Num = _f(0.0, d="offset of the sine", units="output unit")
    value: Num = _f(0.0, d="the constant y_r for kind = constant", units="output unit")
    function: str | None = _f(None, d="'module:function' of a numba-compilable "
                                      "f(t) -> (y_r, dy_r/dt) for kind = function",
                              units="text")


class PerformanceCfg(_Base):
    """``[performance]``: the prescribed performance function sigma(t) (Lemma 4)."""

    kind: Literal["improved", "classic", "polynomial", "exponential"] = _f(
        "improved", d="improved: the paper's FTPF (Lemma 4); classic: the comparison FTPF "
                      "of refs [25]-[28] in its inferred form (docs/errata.md, item 2); "
                      "polynomial: (sigma0 - sigma_inf)(1 - t/T_s)^power + sigma_inf; "
                      "exponential: (sigma0 - sigma_inf) exp(-decay t) + sigma_inf",
        units="choice")
    sigma0: Num = _f(d="sigma(0), the funnel's initial width; every |z_i1(0)| must be "
                       "below it", units="output unit", range="> sigma_inf")
    sigma_inf: Num = _f(d="sigma_inf, the width after the settling time (the precision "
                          "bound of Theorem 1)", units="output unit", range="> 0")
    rate: Num | None = _f(None, d="varsigma of Lemma 4 (kind = improved)",
                          range=">= 1 (or > 0 with allow_rate_below_one)")
    settling_time: Num | None = _f(None, d="T_s, the prescribed settling time (improved, "
                                           "classic, polynomial)", units=_S, range="> 0")
    power: Num | None = _f(None, d="the power of kind = polynomial", range="> 1")
    decay: Num | None = _f(None, d="the decay rate l of kind = exponential", units="1/s",
                           range="> 0")
    allow_rate_below_one: bool = _f(False, d="accept varsigma < 1 (outside Lemma 4)",
                                    units="boolean")


class AgentsCfg(_Base):
    """``[agents]``: models, orders, gains and initial states of the followers (eq. (9))."""

    model: str | list[str] = _f(
        "numerical", d="built-in model (numerical, vehicle, chain) or 'module:function' "
                       "of your own numba dynamics(x, p, f, g); one for all or one per "
                       "follower", units="text")
    order: int | list[int] | None = _f(None, d="n_i, the number of states (default: the "
                                               "model's order)", units="count",
                                       range=">= 2")
    input_gains: list[Num] | list[list[Num]] | None = _f(
        None, d="l_ih, one per actuator h (their count is M_i); only their signs are "
                "known to the controller (Assumption 3)", range="!= 0")
    params: list[Num] | list[list[Num]] | None = _f(
        None, d="the model's parameter vector p (default: the model's)")
    noise_dim: int | list[int] | None = _f(None, d="r, the dimension of each follower's own "
                                                   "Brownian motion", units="count",
                                           range=">= 1")
    x0: list[Num] | list[list[Num]] = _f(d="initial state [x_i1(0), ..., x_in(0)]: one "
                                           "vector for all or one per follower",
                                         units="state units")
    additive_noise: bool | list[bool] | None = _f(
        None, d="whether the model's diffusion g is independent of the state (default: "
                "true for the vehicle, false for the others; a user's model says so here). "
                "With additive noise the implicit schemes' adaptive steps are rejected on "
                "their error estimate, as without noise")


_PerStep = Union[Num, list[Num], list[list[Num]]]
_PerAgent = Union[Num, list[Num]]


class ControllerCfg(_Base):
    """``[controller]``: design parameters under the paper's names (eqs. (16)-(34))."""

    k: _PerStep = _f(d="k_ij, the backstepping gains of eqs. (16)-(33), per agent and step",
                     range="> 0")
    eps: list[Num] | list[list[Num]] = _f(
        [0.5, 0.1, 0.5, 0.1], d="[varepsilon_ij1 .. varepsilon_ij4], the Young's-inequality "
                                "weights of eqs. (19)-(20)", range="> 0, four values")
    tau: _PerStep = _f(d="tau_ij, time constants of the command filters behind steps "
                         "1 .. n-1 (n-1 per agent); order 3 or more needs a fast filter "
                         "behind step 2 (docs/errata.md, item 10)", units=_S, range="> 0")
    lambda_: _PerStep = _f(0.01, alias="lambda", d="lambda_ij of the compensators "
                                                   "(17), (23)", range="> 0")
    delta: _PerAgent = _f(d="delta_i of the adaptive law (34) for Thetahat", range="> 0")
    delta_bar: _PerAgent = _f(d="deltabar_i of (34) (leakage of Thetahat)", range="> 0")
    Gamma: _PerAgent = _f(d="Gamma_i of (34) for varthetahat", range="> 0")
    Gamma_bar: _PerAgent = _f(d="Gammabar_i of (34) (leakage of varthetahat)", range="> 0")
    Psi: _PerAgent = _f(d="Psi_i of (34) for phihat", range="> 0")
    Psi_bar: _PerAgent = _f(d="Psibar_i of (34) (leakage of phihat)", range="> 0")
    eps_tanh: _PerAgent = _f(d="epsilon_i of the tanh term of eq. (31)", range="> 0")
    eps_u: _PerAgent = _f(d="varepsilon_in5 of the control law (33)", range="> 0")
    theta_hat0: _PerAgent = _f(1.0, d="Thetahat_i(0)")
    vartheta_hat0: _PerAgent = _f(1.0, d="varthetahat_i(0)")
    phi_hat0: _PerAgent = _f(1.0, d="phihat_i(0)")
    centers_drift: list[Num] = _f(list(CENTERS_DRIFT), d="centres of the Gaussian "
                                                         "membership functions of the drift "
                                                         "approximators (eq. (8))",
                                  range="at least one")
    centers_diffusion: list[Num] = _f(list(CENTERS_DIFFUSION), d="centres of the diffusion "
                                                                 "approximators (eq. (8))",
                                      range="at least one")
    width: Num = _f(1.0, d="width of every Gaussian membership function (eq. (8))",
                    range="> 0")
    last_step: Literal["printed", "r6"] = _f(
        "printed", d="agents of order 2, the eta coupling of the last step: 'printed' "
                     "uses -eta_1 in eta_2' and +eta_1 in ubar (eq. (31), R6 revised); "
                     "'r6' the earlier ruling xi q eta_1 (comparison only: its compensator "
                     "pair resonates at ~xi q, docs/errata.md)", units="choice")
    last_step_kappa: Literal["xi-q", "printed"] = _f(
        "xi-q", d="agents of order 2, kappa of the last step: 'xi-q' = (27/256)(xi q)^4, "
                  "which dominates step 1's cross term (eq. (26), R6); 'printed' = 27/256 "
                  "(eq. (31) as printed)", units="choice")


class PeriodicCfg(_Base):
    """``[faults.periodic]``: the schedule of eq. (42) on every agent."""

    period: Num = _f(5.0, d="on [period (2j-1), 2 period j), j = 1, 2, ...: actuator 1 "
                            "in TLOE, actuator 2 in PLOE (eq. (42))", units=_S, range="> 0")
    nu: Num = _f(1.0, d="nu: the output of the actuator in TLOE (omega = nu)",
                 units="input unit")
    rho: Num = _f(0.5, d="rho: the effectiveness of the actuator in PLOE (omega = rho u)",
                  range="0 < rho <= 1")


class WindowCfg(_Base):
    """One ``[[faults.windows]]`` entry (eq. (10)); agent and actuator 1-based.

    Without ``end`` the fault is permanent.
    """

    agent: int = _f(d="the follower (1-based)", units="index", range="1 .. N")
    actuator: int = _f(d="the actuator h of that follower (1-based)", units="index",
                       range="1 .. M_i")
    start: Num = _f(d="start of the window", units=_S, range=">= 0")
    end: Num | None = _f(None, d="end of the window (absent: permanent)", units=_S,
                         range="> start")
    kind: Literal["TLOE", "PLOE"] = _f(d="TLOE: total loss, omega = nu; PLOE: partial "
                                         "loss, omega = rho u (eq. (10)); at most M_i - 1 "
                                         "actuators of a follower in TLOE at once "
                                         "(Assumption 2)", units="choice")
    rho: Num | None = _f(None, d="effectiveness for PLOE", range="0 < rho <= 1")
    nu: Num | None = _f(None, d="stuck output for TLOE", units="input unit")


class FaultsCfg(_Base):
    """``[faults]``: either ``periodic`` (eq. (42)), explicit ``windows``, or none."""

    periodic: PeriodicCfg | None = _f(None, d="the periodic schedule of eq. (42)",
                                      units="table")
    windows: list[WindowCfg] = _f([], d="explicit fault windows (eq. (10))", units="tables")


RTOL_RANGE = "0 < rtol < 1"
"""A relative tolerance of 1 or more accepts any step (the error may be as large as
the state): refused (:func:`check_tolerance`)."""
ATOL_RANGE = "0 < atol < 1"
"""An absolute tolerance of 1 or more (in the states' units, which are O(1) on the
paper's examples) accepts steps whose error is as large as the funnel: refused."""


def check_tolerance(value: float | None, field_name: str, name: str = "rtol") -> None:
    """Refuse a tolerance of the adaptive steps outside (0, 1), naming the field.

    Parameters
    ----------
    value : float or None
        The tolerance (None: not given, nothing to check).
    field_name : str
        The field or option to name in the error (``simulation.rtol``, ``--rtol``).
    name : {"rtol", "atol"}
        Which tolerance (for the reason in the message).

    Raises
    ------
    ScenarioError
        For a value that is not a finite number in (0, 1).
    """
    if value is None:
        return
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(
        value, bool) and math.isfinite(value) and 0.0 < value < 1.0
    if not ok:
        what = ("a relative tolerance: 1 or more accepts any step" if name == "rtol" else
                "an absolute tolerance in the states' units: 1 or more accepts an error as "
                "large as the funnel")
        raise ScenarioError(f"must be a finite number > 0 and < 1 ({what}; 1e-3 .. 1e-6 "
                            "is usual)", field=field_name, value=value)


class SimulationCfg(_Base):
    """``[simulation]``: defaults for :func:`fuzzybct.simulate`."""

    horizon: Num = _f(20.0, d="simulated time; round(horizon / dt) steps, which must be a "
                              "whole number", units=_S, range="> 0, a whole multiple of dt")
    dt: Num = _f(1e-5, d="time step of the integrator (explicit EM needs 1e-5 or less on the "
                         "paper's examples: docs/results/)", units=_S,
                 range="0 < dt <= horizon")
    noise_scale: Num = _f(1.0, d="multiplies every diffusion term (1: the scenario's noise, "
                                 "0: deterministic)", range=">= 0")
    record_every: Num = _f(1e-3, d="sampling interval of the stored time series (running "
                                   "statistics use every step); a shorter horizon given "
                                   "alone (--horizon, simulate(horizon=)) lowers it to the "
                                   "horizon", units=_S,
                           range="a whole multiple of dt, <= horizon")
    method: str = _f("euler-maruyama", d="integration scheme: one of fuzzybct.METHODS",
                     units="choice")
    adaptive: bool = _f(True, d="implicit methods: adaptive steps (PI controller on the "
                                "embedded error estimate); false: fixed steps of dt",
                        units="switch")
    rtol: Num = _f(1e-4, d="implicit methods, adaptive: relative tolerance of the local "
                           "error estimate (1e-3 was 7 % off on vehicles, 1e-4 within "
                           "0.26 %: docs/results/stiff_convergence.md); fixed or adaptive, "
                           "Newton stops at 0.01 of it", range=RTOL_RANGE)
    atol: Num = _f(1e-6, d="implicit methods, adaptive: absolute tolerance of the local "
                           "error estimate, in the states' units; fixed or adaptive, Newton "
                           "stops at 0.01 of it", range=ATOL_RANGE)
    dt_min: Num = _f(1e-10, d="implicit methods: smallest step; a path whose step must fall "
                              "below it stops (status step_underflow, or funnel_exit at a "
                              "located crossing)", units=_S, range="> 0, < dt_max")
    dt_max: Num | None = _f(None, d="implicit methods, adaptive: largest step (default: "
                                    "no bound below the horizon)", units=_S,
                            range="> dt_min")
    stages: int = _f(10, d="method sk-rock: Chebyshev stages per step (right-hand-side "
                           "evaluations); stable for dt |lambda| up to about 1.93 stages^2 "
                           "(10 was validated on vehicles at dt = 2^-13 s; the need grows "
                           "with the noise, there 2 stages held without noise and 7 at the "
                           "printed noise: docs/results/stiff_convergence.md)", units="count",
                     range=f"1 .. {MAX_STAGES}")


class ScenarioCfg(_Base):
    """The whole scenario file."""

    name: str = _f(d="the scenario's name (used in file names and titles)", units="text")
    description: str = _f("", d="one line on what the scenario is", units="text")
    graph: GraphCfg = _f(d="the signed digraph", units="table")
    leader_signal: LeaderCfg = _f(LeaderCfg(), d="the leader's output y_r", units="table")
    performance: PerformanceCfg = _f(d="the controller's funnel sigma(t)", units="table")
    comparison_performance: PerformanceCfg | None = _f(
        None, d="a second funnel for comparison runs (ftpf = classic)", units="table")
    agents: AgentsCfg = _f(d="the followers", units="table")
    controller: ControllerCfg = _f(d="the design parameters", units="table")
    faults: FaultsCfg = _f(FaultsCfg(), d="actuator faults", units="table")
    simulation: SimulationCfg = _f(SimulationCfg(), d="simulation defaults", units="table")


def _plural(text: str) -> str:
    if text.startswith("list of "):
        return "lists of " + text[len("list of "):]
    return {"number": "numbers", "integer": "integers", "string": "strings",
            "table": "tables"}.get(text, text)


def _type_text(annotation) -> str:
    """A field's type in words ("number or list of numbers")."""
    simple = {int: "integer", float: "number", str: "string", bool: "boolean"}
    if annotation in simple:
        return simple[annotation]
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return "table"
    origin = get_origin(annotation)
    args = get_args(annotation)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin is list:
        inner = _type_text(args[0])
        return "array of tables" if inner == "table" else f"list of {_plural(inner)}"
    if args:  # a union; None means optional (said by "optional")
        members = [a for a in args if a is not type(None)]
        if int in members and float in members:
            members = [float if a is int else a for a in members if a is not float]
        return " or ".join(dict.fromkeys(_type_text(a) for a in members))
    return str(annotation)


def schema_rows() -> list[dict]:
    """Every field of the scenario schema, in file order.

    Returns
    -------
    list of dict
        One per field: ``key`` (dotted, as in a file: ``"graph.edges"``),
        ``type`` (in words), ``required``, ``default``, ``units``, ``range``
        and ``description``.
    """
    rows: list[dict] = []

    def walk(model: type[BaseModel], prefix: str) -> None:
        for name, fld in model.model_fields.items():
            key = prefix + (fld.alias or name)
            extra = fld.json_schema_extra or {}
            sub = _inner_model(fld.annotation)
            default = None if fld.is_required() else fld.default
            if isinstance(default, BaseModel):
                default = None
            typ = _type_text(fld.annotation)
            if key == "simulation.method":
                from fuzzybct.integrators import METHODS

                typ = "one of " + ", ".join(repr(m) for m in METHODS)
            rows.append({"key": key, "type": typ,
                         "required": fld.is_required(), "default": default,
                         "units": extra.get("units", ""), "range": extra.get("range", ""),
                         "description": fld.description or ""})
            if sub is not None:
                walk(sub, key + ("[]." if get_origin(fld.annotation) is list else "."))

    walk(ScenarioCfg, "")
    return rows


def schema_text() -> str:
    """The scenario schema as text: one entry per field (``fuzzybct schema``).

    Returns
    -------
    str
        Field, type, default or "required", unit, range and description.
    """
    lines = ["Scenario file schema (TOML). Per-agent fields take one value for all "
             "followers or a list of N; per-step fields also a list of lists (per agent, "
             "per step). Agents and actuators are numbered from 1.", ""]
    for r in schema_rows():
        if r["type"] == "table" or r["type"].endswith("tables"):
            lines.append(f"[{r['key']}]  {r['description']}"
                         + ("  (required)" if r["required"] else ""))
            continue
        head = f"  {r['key']} : {r['type']}"
        head += ", required" if r["required"] else (
            f", default {r['default']!r}" if r["default"] is not None else ", optional")
        lines.append(head)
        info = r["description"]
        tail = []
        if r["units"] and r["units"] not in ("choice", "text", "boolean"):
            tail.append(f"unit: {r['units']}")
        if r["range"]:
            tail.append(f"range: {r['range']}")
        if tail:
            info += " [" + "; ".join(tail) + "]"
        lines.append("      " + info)
    return "\n".join(lines) + "\n"


def schema_json() -> dict:
    """The JSON schema of a scenario file (for editors that validate TOML).

    Returns
    -------
    dict
        Draft 2020-12 JSON schema; each property carries ``description``,
        ``units`` and, where there is one, ``range``.
    """
    return ScenarioCfg.model_json_schema(by_alias=True)


# ---------------------------------------------------------------------------
# Validated, immutable objects the rest of the package uses
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class LeaderSignal:
    """The leader's output ``y_r`` and its derivative (bounded, known to followers).

    Parameters
    ----------
    kind : {"sine", "constant", "function"}
    amplitude, frequency, phase, offset : float
        ``y_r = amplitude sin(frequency t + phase) + offset`` for ``"sine"``.
    value : float
        ``y_r = value`` for ``"constant"``.
    function : str or None
        ``"module:function"`` of a numba-compilable ``f(t) -> (y_r, ydot_r)``.
    """

    kind: str = "sine"
    amplitude: float = 1.0
    frequency: float = 1.0
    phase: float = 0.0
    offset: float = 0.0
    value: float = 0.0
    function: str | None = None

    @property
    def kind_id(self) -> int:
        """0 sine, 1 constant, 2 user function (kernel code)."""
        return {"sine": 0, "constant": 1, "function": 2}[self.kind]

    @property
    def params(self) -> np.ndarray:
        """Kernel parameter vector ``[A, w, phase, offset]`` or ``[value, 0, 0, 0]``."""
        if self.kind == "constant":
            return np.array([self.value, 0.0, 0.0, 0.0])
        return np.array([self.amplitude, self.frequency, self.phase, self.offset], float)

    def compiled_function(self):
        """The user's numba function for ``kind == "function"``, else None."""
        if self.kind != "function":
            return None
        return _import_njit(self.function, "leader_signal.function")

    def __call__(self, t):
        """Return ``(y_r(t), ydot_r(t))`` as arrays."""
        t = np.asarray(t, dtype=float)
        if self.kind == "sine":
            arg = self.frequency * t + self.phase
            return (self.amplitude * np.sin(arg) + self.offset,
                    self.amplitude * self.frequency * np.cos(arg))
        if self.kind == "constant":
            return np.full_like(t, self.value), np.zeros_like(t)
        fn = self.compiled_function()
        out = [fn(float(s)) for s in np.ravel(t)]
        y = np.array([o[0] for o in out]).reshape(t.shape)
        yd = np.array([o[1] for o in out]).reshape(t.shape)
        return y, yd


@dataclass(frozen=True)
class ControllerParams:
    """Design parameters of one follower's controller (eqs. (16)-(34)).

    Arrays are indexed by step ``j = 0 .. n-1`` (the paper's ``j = 1 .. n``).

    Parameters
    ----------
    k : ndarray, shape (n,)
        ``k_ij > 0``.
    eps : ndarray, shape (n, 4)
        ``varepsilon_ij1 .. varepsilon_ij4 > 0`` (Young's-inequality weights).
    lam : ndarray, shape (n,)
        ``lambda_ij > 0`` of the compensators (17), (23).
    tau : ndarray, shape (n - 1,)
        Command-filter time constants ``tau_ij > 0`` (R10).
    delta, delta_bar, Gamma, Gamma_bar, Psi, Psi_bar : float
        Adaptive-law gains of eq. (34), all > 0.
    eps_tanh : float
        ``epsilon_i`` of eq. (31).
    eps_u : float
        ``varepsilon_in5`` of eq. (33).
    theta_hat0, vartheta_hat0, phi_hat0 : float
        Initial estimates (R15).
    last_step : {"printed", "r6"}
        For ``n = 2``: the eta coupling ``c`` of the last step, ``eta_2' = ... - c eta_1``
        and ``ubar = ... + c eta_1`` (eq. (31)); ``"printed"``: ``c = 1`` (R6 revised),
        ``"r6"``: ``c = xi q`` (the earlier ruling).
    last_step_kappa : {"xi-q", "printed"}
        For ``n = 2``: ``kappa_2 = (27/256) (xi q)^4`` (eq. (26), R6) or ``27/256``
        (eq. (31) as printed).
    """

    k: np.ndarray
    eps: np.ndarray
    lam: np.ndarray
    tau: np.ndarray
    delta: float
    delta_bar: float
    Gamma: float
    Gamma_bar: float
    Psi: float
    Psi_bar: float
    eps_tanh: float
    eps_u: float
    theta_hat0: float = 1.0
    vartheta_hat0: float = 1.0
    phi_hat0: float = 1.0
    last_step: str = "printed"
    last_step_kappa: str = "xi-q"


@dataclass(frozen=True)
class Scenario:
    """A validated scenario: everything :func:`fuzzybct.simulation` needs.

    Build it with :func:`load_scenario`; change it with :meth:`replace`.

    Parameters
    ----------
    name, description : str
        The scenario's name and one-line description.
    graph : SignedDigraph
        Signed weights ``a_im`` and ``b_i`` (eq. (11)).
    leader : LeaderSignal
        The leader's output ``y_r``.
    performance : PerformanceFunction
        The funnel used by the controller.
    comparison : PerformanceFunction or None
        The comparison FTPF (R2), used for ``ftpf="classic"``.
    agents : tuple of AgentModel
        One per follower (eq. (9)).
    controller : tuple of ControllerParams
        One per follower (eqs. (16)-(34)).
    drift_basis, diffusion_basis : GaussianBasis
        Fuzzy bases of eq. (8).
    faults : FaultSchedule
        Actuator fault windows (eq. (10)).
    horizon, dt, record_every : float
        Simulated time, time step and sampling interval [s].
    noise_scale : float
        Multiplies every diffusion term (1 = the scenario's noise).
    method : str
        Integration scheme (:data:`fuzzybct.METHODS`).
    adaptive : bool
        Implicit methods: adaptive steps (else fixed steps of ``dt``).
    rtol, atol : float
        Tolerances of the adaptive steps.
    dt_min, dt_max : float
        Step bounds of the implicit methods (``dt_max`` None: the horizon).
    stages : int
        Chebyshev stages per step of ``"sk-rock"``.
    raw : dict
        The scenario as a TOML-ready dict (with every override applied).
    source : str
        Where it was loaded from.
    """

    name: str
    description: str
    graph: SignedDigraph
    leader: LeaderSignal
    performance: PerformanceFunction
    comparison: PerformanceFunction | None
    agents: tuple[AgentModel, ...]
    controller: tuple[ControllerParams, ...]
    drift_basis: GaussianBasis
    diffusion_basis: GaussianBasis
    faults: FaultSchedule
    horizon: float
    dt: float
    noise_scale: float
    record_every: float
    method: str
    raw: dict
    source: str
    adaptive: bool = True
    rtol: float = 1e-4
    atol: float = 1e-6
    dt_min: float = 1e-10
    dt_max: float | None = None
    stages: int = 10

    @property
    def n_agents(self) -> int:
        """Number of followers N."""
        return self.graph.n

    @property
    def reconstruction(self) -> str:
        """Label of the topology reconstruction (R13), or empty."""
        return self.raw.get("graph", {}).get("label", "")

    def to_toml(self) -> str:
        """The scenario as TOML text (loads back to an equal scenario)."""
        import tomli_w

        return tomli_w.dumps(self.raw)

    def replace(self, *, dt=None, horizon=None, noise_scale=None, record_every=None,
                method=None, ftpf: str | None = None, rtol=None, atol=None, dt_min=None,
                dt_max=None, adaptive=None, stages=None) -> "Scenario":
        """Return a copy with simulation settings or the funnel changed.

        Parameters
        ----------
        dt, horizon, noise_scale, record_every : float, optional
            A `horizon` given without `record_every` that is shorter than the
            scenario's ``record_every`` lowers it to the horizon (an explicit
            ``record_every`` above the horizon is refused).
        method : str, optional
        rtol, atol, dt_min, dt_max : float, optional
        adaptive : bool, optional
        stages : int, optional
            Chebyshev stages of ``"sk-rock"``.
        ftpf : {"improved", "classic"}, optional
            ``"classic"`` makes the comparison FTPF (R2) the controller's funnel.

        Returns
        -------
        Scenario
        """
        if method is not None:
            method_id(method)  # refuse an unknown scheme under the field "method"
        raw = copy.deepcopy(self.raw)
        sim = raw.setdefault("simulation", {})
        for key, val in (("dt", dt), ("horizon", horizon), ("noise_scale", noise_scale),
                         ("record_every", record_every), ("method", method),
                         ("rtol", rtol), ("atol", atol), ("dt_min", dt_min),
                         ("dt_max", dt_max), ("adaptive", adaptive), ("stages", stages)):
            if val is not None:
                sim[key] = val
        if horizon is not None and record_every is None:
            # a shorter horizon given alone: record at most once per horizon (t = 0 and
            # the end) rather than refuse the scenario's own record_every
            rec = float(sim.get("record_every", SimulationCfg.model_fields["record_every"]
                                .default))
            if rec > float(horizon):
                sim["record_every"] = horizon
        if ftpf is not None:
            if ftpf not in ("improved", "classic"):
                raise ScenarioError("must be 'improved' (the paper's FTPF) or 'classic' "
                                    "(the comparison FTPF, R2)", field="ftpf", value=ftpf)
            if ftpf == "classic":
                comp = raw.get("comparison_performance")
                if comp is None:
                    perf = raw["performance"]
                    comp = {"kind": "classic", "sigma0": perf["sigma0"],
                            "sigma_inf": perf["sigma_inf"],
                            "settling_time": perf.get("settling_time")}
                raw["comparison_performance"] = dict(raw["performance"])
                raw["performance"] = comp
        return parse_scenario(raw, source=self.source)


# ---------------------------------------------------------------------------
# Loading
# ---------------------------------------------------------------------------


def builtin_scenarios() -> list[str]:
    """Names of the built-in scenarios (the paper's examples and R13 variants)."""
    files = resources.files("fuzzybct.scenarios")
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load and validate a scenario by built-in name or file path.

    Parameters
    ----------
    name_or_path : str or Path
        A built-in name (see :func:`builtin_scenarios`) or a TOML file.

    Returns
    -------
    Scenario

    Raises
    ------
    ScenarioError
        For a missing file, a TOML syntax error (with line and column), an
        unknown key (with the closest valid key), a wrong type or any value
        that breaks a rule of the paper; the message names the file.
    """
    text, source = _read(name_or_path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"TOML syntax error: {exc}", source=source) from None
    return parse_scenario(data, source=source)


_RESULT_MAGIC = (b"\x89HDF\r\n\x1a\n", b"CDF\x01", b"CDF\x02", b"CDF\x05",
                 b"MATLAB 5.0 MAT-file", b"MATLAB 7.3 MAT-file")
"""The first bytes of netCDF-4 / HDF5, classic netCDF and MATLAB files (results)."""


def _read(name_or_path) -> tuple[str, str]:
    path = Path(name_or_path)
    if path.suffix != ".toml" and not path.exists():
        name = str(name_or_path)
        files = resources.files("fuzzybct.scenarios")
        res = files / f"{name}.toml"
        if res.is_file():
            return res.read_text(encoding="utf-8"), name
        close = difflib.get_close_matches(name, builtin_scenarios(), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ScenarioError(f"no such file or built-in scenario{hint}; built-in: "
                            f"{', '.join(builtin_scenarios())}", source=name)
    try:
        raw = path.read_bytes()
        if raw.startswith(_RESULT_MAGIC):
            raise ScenarioError("this is a result file (netCDF / HDF5 or MATLAB), not a "
                                "scenario (TOML); open it with fuzzybct.load_result or "
                                "`fuzzybct plot`", source=str(path))
        if raw.startswith((b"\xff\xfe", b"\xfe\xff")):
            raise ScenarioError("the file is UTF-16 (it starts with a UTF-16 byte-order mark); "
                                "save it as UTF-8", source=str(path))
        return raw.decode("utf-8-sig"), str(path)  # a UTF-8 byte-order mark is accepted
    except FileNotFoundError:
        raise ScenarioError("file not found", source=str(path)) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"cannot read file ({exc})", source=str(path)) from None


def parse_scenario(data: dict, source: str = "<dict>") -> Scenario:
    """Validate a scenario given as a dict (the parsed TOML).

    Parameters
    ----------
    data : dict
    source : str
        Named in error messages.

    Returns
    -------
    Scenario

    Raises
    ------
    ScenarioError
    """
    try:
        with _beside(source):
            return _parse(data, source)
    except ScenarioError as err:
        if err.source is None:
            raise err.with_source(source) from None
        raise


@contextlib.contextmanager
def _beside(source: str):
    """Let ``"module:function"`` name a module next to the scenario file (then PYTHONPATH)."""
    folder = Path(source).parent if source.endswith(".toml") else None
    added = folder is not None and folder.is_dir() and str(folder.resolve()) not in sys.path
    if added:
        sys.path.append(str(folder.resolve()))
    try:
        yield
    finally:
        if added:
            sys.path.remove(str(folder.resolve()))


def _parse(data: dict, source: str) -> Scenario:
    if not isinstance(data, dict):
        raise ScenarioError("a scenario must be a TOML table")
    _check_finite(data, "")
    try:
        cfg = ScenarioCfg.model_validate(data)
    except ValidationError as exc:
        raise _pydantic_to_error(exc, data) from None

    # graph ------------------------------------------------------------------
    g = cfg.graph
    n = len(g.leader)
    if n < 1:
        raise ScenarioError("needs at least one follower", field="graph.leader", value=g.leader)
    if (g.adjacency is None) == (g.edges is None) and g.edges is not None:
        raise ScenarioError("give either adjacency or edges, not both", field="graph")
    if g.edges is not None:
        edges = []
        for e, row in enumerate(g.edges):
            if len(row) != 3 or any(float(v) != int(v) for v in row[:2]):
                raise ScenarioError("each edge is [i, m, a_im] with 1-based agents i, m",
                                    field=f"graph.edges[{e}]", value=row)
            i, m = int(row[0]), int(row[1])
            if not (1 <= i <= n and 1 <= m <= n):
                raise ScenarioError(f"agent numbers must lie in 1..{n}",
                                    field=f"graph.edges[{e}]", value=row)
            edges.append((i - 1, m - 1, float(row[2])))
        graph = SignedDigraph.from_edges(n, edges, g.leader)
    else:
        adj = g.adjacency if g.adjacency is not None else [[0.0] * n for _ in range(n)]
        if len(adj) != n and {len(r) for r in adj} == {len(adj)}:
            raise ScenarioError(f"b needs one entry b_i per follower: graph.adjacency is "
                                f"{len(adj)} x {len(adj)} (N = {len(adj)}) but graph.leader "
                                f"has {n} entries", field="graph.leader", value=g.leader)
        if len(adj) != n or any(len(r) != n for r in adj):
            raise ScenarioError(f"adjacency must be square N x N with N = {n} "
                                f"(len(graph.leader)); got {len(adj)} rows of lengths "
                                f"{[len(r) for r in adj]}", field="graph.adjacency", value=adj)
        graph = SignedDigraph(np.asarray(adj, dtype=float), np.asarray(g.leader, dtype=float))
    graph.validate()

    # leader -----------------------------------------------------------------
    ls = cfg.leader_signal
    if ls.kind == "function" and not ls.function:
        raise ScenarioError("kind = 'function' needs function = 'module:function'",
                            field="leader_signal.function")
    leader = LeaderSignal(ls.kind, float(ls.amplitude), float(ls.frequency), float(ls.phase),
                          float(ls.offset), float(ls.value), ls.function)
    if ls.kind == "function":
        _import_user(ls.function, "leader_signal.function")  # a bad name is refused now

    # performance --------------------------------------------------------------
    performance = _performance(cfg.performance, "performance")
    comparison = (_performance(cfg.comparison_performance, "comparison_performance")
                  if cfg.comparison_performance is not None else None)

    # agents -----------------------------------------------------------------
    agents = _agents(cfg.agents, n)
    controller = _controller(cfg.controller, agents)
    ctl = cfg.controller
    drift_basis = _basis(ctl.centers_drift, ctl.width, "controller.centers_drift")
    diffusion_basis = _basis(ctl.centers_diffusion, ctl.width, "controller.centers_diffusion")

    # simulation ---------------------------------------------------------------
    sim = cfg.simulation
    horizon = float(sim.horizon)
    if horizon <= 0:
        raise ScenarioError("the horizon must be > 0", field="simulation.horizon", value=horizon)
    dt = float(sim.dt)
    if not 0 < dt <= horizon:
        raise ScenarioError(f"dt must satisfy 0 < dt <= horizon = {horizon}",
                            field="simulation.dt", value=dt)
    if sim.noise_scale < 0:
        raise ScenarioError("the noise scale must be >= 0", field="simulation.noise_scale",
                            value=sim.noise_scale)
    if sim.record_every <= 0:
        raise ScenarioError("must be > 0", field="simulation.record_every",
                            value=sim.record_every)
    check_time_grid(horizon, dt, float(sim.record_every))
    try:
        method_id(sim.method)
    except ScenarioError as err:
        raise ScenarioError(err.rule, field="simulation.method", value=sim.method) from None
    for key in ("rtol", "atol"):
        check_tolerance(getattr(sim, key), f"simulation.{key}", key)
    for key in ("dt_min",):
        val = getattr(sim, key)
        if not (math.isfinite(val) and val > 0):
            raise ScenarioError("must be a finite number > 0", field=f"simulation.{key}",
                                value=val)
    if sim.dt_max is not None:
        if not (math.isfinite(sim.dt_max) and sim.dt_max > 0):
            raise ScenarioError("must be a finite number > 0", field="simulation.dt_max",
                                value=sim.dt_max)
        if sim.dt_min >= sim.dt_max:
            raise ScenarioError(f"must exceed simulation.dt_min = {sim.dt_min:g}",
                                field="simulation.dt_max", value=sim.dt_max)
    if not 1 <= sim.stages <= MAX_STAGES:
        raise ScenarioError(f"must be an integer in 1 .. {MAX_STAGES} (the Chebyshev stages "
                            "of method sk-rock)", field="simulation.stages", value=sim.stages)

    # faults -----------------------------------------------------------------
    n_act = [a.n_actuators for a in agents]
    f = cfg.faults
    if f.periodic is not None and f.windows:
        raise ScenarioError("give either periodic or windows, not both", field="faults")
    if f.periodic is not None:
        p = f.periodic
        if len(set(n_act)) != 1 or n_act[0] < 2:
            raise ScenarioError("the periodic schedule of eq. (42) needs the same M >= 2 "
                                f"actuators on every agent; agents.input_gains gives M_i = "
                                f"{n_act}", field="faults.periodic")
        if p.period > 0 and horizon / p.period > 2 * MAX_PERIODIC_WINDOWS:
            # each window is an object: a long horizon would make loading take minutes
            raise ScenarioError(
                f"horizon / period = {horizon / p.period:.6g} would give more than "
                f"{MAX_PERIODIC_WINDOWS} fault windows per actuator (simulation.horizon = "
                f"{horizon:g}); lengthen the period or shorten the horizon",
                field="faults.periodic.period", value=p.period)
        try:
            faults = FaultSchedule.periodic_paper(n, horizon, period=float(p.period),
                                                  nu=float(p.nu), rho=float(p.rho),
                                                  n_actuators=n_act[0])
        except ScenarioError as err:
            # the fault module names bare fields ("period", "fault.rho")
            key = (err.field or "").split(".")[-1]
            raise _refield(err, f"faults.periodic.{key}" if key else "faults.periodic",
                           err.rule.replace(", use Fault.tloe", "")) from None
    elif f.windows:
        records = [w.model_dump(exclude_none=True) for w in f.windows]
        try:
            faults = FaultSchedule.from_records(records, n, n_act)
        except ScenarioError as err:
            # "faults[k].start" -> "faults.windows[k].start" (k is the 0-based entry)
            field = err.field or "faults.windows"
            if field.startswith("faults["):
                field = "faults.windows" + field[len("faults"):]
            raise _refield(err, field) from None
    else:
        faults = FaultSchedule.healthy(n, n_act)

    scenario = Scenario(
        name=cfg.name, description=cfg.description, graph=graph, leader=leader,
        performance=performance, comparison=comparison, agents=tuple(agents),
        controller=tuple(controller), drift_basis=drift_basis,
        diffusion_basis=diffusion_basis, faults=faults, horizon=horizon, dt=dt,
        noise_scale=float(sim.noise_scale), record_every=float(sim.record_every),
        method=sim.method, raw=copy.deepcopy(data), source=source,
        adaptive=bool(sim.adaptive), rtol=float(sim.rtol), atol=float(sim.atol),
        dt_min=float(sim.dt_min), dt_max=None if sim.dt_max is None else float(sim.dt_max),
        stages=int(sim.stages))
    _check_initial_funnel(scenario)
    return scenario


def _check_initial_funnel(sc: Scenario) -> None:
    """|z_i1(0)| < sigma(0), required by eq. (12)."""
    if sc.leader.kind == "function":
        # the user's function runs here for the first time: refuse any failure now
        try:
            y0, yd0 = (float(np.asarray(v)) for v in sc.leader(0.0))
        except Exception as exc:  # noqa: BLE001 - numba typing errors, bad returns, ...
            raise ScenarioError(
                f"calling it at t = 0 failed ({_brief(exc)}); it must be a "
                "numba-compilable f(t) -> (y_r, ydot_r)", field="leader_signal.function",
                value=sc.leader.function) from None
        if not (math.isfinite(y0) and math.isfinite(yd0)):
            raise ScenarioError(f"f(0) = ({y0}, {yd0}) is not finite",
                                field="leader_signal.function", value=sc.leader.function)
    z0 = initial_consensus_error(sc)
    s0 = float(sc.performance(0.0))
    for i, z in enumerate(z0):
        if not abs(z) < s0:
            raise ScenarioError(
                f"agent {i + 1} starts outside the funnel: |z_{i + 1},1(0)| = {abs(z):.6g} "
                f">= sigma(0) = {s0:.6g} (eq. (12) needs |z_i1(0)| < sigma(0))",
                field="agents.x0", value=list(sc.agents[i].x0))


GRID_RTOL = 1e-9
"""Relative tolerance of the time-grid rule (:func:`check_time_grid`)."""


def _multiple(value: float, step: float) -> int | None:
    """``value / step`` when it is a whole number within :data:`GRID_RTOL`, else None."""
    k = round(value / step)
    return k if k >= 1 and abs(k * step - value) <= GRID_RTOL * value else None


def _nearest(value: float, step: float) -> str:
    k = max(1, math.floor(value / step))
    vals = sorted({_g(k * step), _g((k + 1) * step)})
    return " or ".join(vals)


def _g(x: float) -> str:
    """Shortest text that reads back as the same float."""
    return repr(float(f"{x:.12g}"))


def check_time_grid(horizon: float, dt: float, record_every: float) -> int:
    """The time-grid rule: refuse a grid that the run could not follow exactly.

    The run takes ``n = round(horizon / dt)`` steps of ``dt`` and records every
    ``m = round(record_every / dt)``-th state, at the times ``t_k = k m dt``
    (built from integers).  Rather than change either value silently:

    * ``n dt`` must equal ``horizon`` within a relative 1e-9, else refused
      with the nearest valid horizons and step sizes;
    * ``m dt`` must equal ``record_every`` within a relative 1e-9 (a whole
      multiple of dt, at least dt), else refused with the nearest valid
      values;
    * ``record_every`` must not exceed ``horizon`` (else only ``t = 0`` would be
      stored).

    Parameters
    ----------
    horizon : float
        Simulated time [s], > 0.
    dt : float
        Time step [s], ``0 < dt <= horizon``.
    record_every : float
        Sampling interval [s], > 0, at most `horizon`.

    Returns
    -------
    int
        The number of steps ``n``.

    Raises
    ------
    ScenarioError
        Naming ``simulation.horizon`` or ``simulation.record_every``.
    """
    n = _multiple(horizon, dt)
    if n is None:
        k = max(1, math.floor(horizon / dt))
        dts = sorted({_g(horizon / k), _g(horizon / (k + 1))})
        raise ScenarioError(
            f"horizon / dt = {horizon / dt:.10g} is not a whole number of steps "
            f"(dt = {_g(dt)}); nearest valid: horizon = {_nearest(horizon, dt)}, or dt = "
            f"{' or '.join(dts)}", field="simulation.horizon", value=horizon)
    if _multiple(record_every, dt) is None:
        raise ScenarioError(
            f"must be a whole multiple of dt = {_g(dt)} (record_every / dt = "
            f"{record_every / dt:.10g}); nearest valid: {_nearest(record_every, dt)}",
            field="simulation.record_every", value=record_every)
    if record_every > horizon * (1 + GRID_RTOL):
        raise ScenarioError(
            f"is longer than the horizon = {_g(horizon)} s: only t = 0 would be stored; "
            f"give a record_every <= {_g(horizon)} (the running statistics use every step "
            "either way)", field="simulation.record_every", value=record_every)
    return n


def record_times(n_samples: int, stride: int, dt: float) -> np.ndarray:
    """The recorded times ``t_k = k stride dt`` built from integers.

    When ``1 / dt`` is a whole number ``q`` (``dt = 1e-5``: ``q = 100000``),
    ``t_k = (k stride) / q``, the float nearest to the exact time, so that
    ``ds.sel(time=1.0)`` finds the sample at 1 s; else ``(k stride) dt``.

    Parameters
    ----------
    n_samples : int
        Number of samples (``k = 0 .. n_samples - 1``).
    stride : int
        Steps between samples.
    dt : float
        Time step [s].

    Returns
    -------
    ndarray of float, shape (n_samples,)
    """
    steps = np.arange(n_samples, dtype=np.int64) * int(stride)
    q = round(1.0 / dt)
    if q >= 1 and abs(q * dt - 1.0) <= GRID_RTOL:
        return steps / float(q)
    return steps * float(dt)


def initial_consensus_error(sc: Scenario) -> np.ndarray:
    """``z_i1(0)`` of eq. (11) for every agent."""
    y0 = np.array([a.x0[0] for a in sc.agents])
    yr0, _ = sc.leader(0.0)
    return consensus_error(sc.graph, y0, float(yr0))


def _performance(p: PerformanceCfg, name: str) -> PerformanceFunction:
    kw = {k: float(v) for k, v in p.model_dump(exclude_none=True).items()
          if k not in ("kind", "allow_rate_below_one")}
    if p.kind == "improved":
        kw["allow_rate_below_one"] = p.allow_rate_below_one
    try:
        return performance_from_config(p.kind, **kw)
    except ScenarioError as err:
        field = err.field or name
        if not field.startswith(name):
            field = f"{name}.{field.split('.')[-1]}"
        raise ScenarioError(err.rule, field=field,
                            **({"value": err.value} if err.has_value else {})) from None
    except TypeError as exc:
        raise ScenarioError(f"wrong or missing parameters for kind {p.kind!r} ({exc})",
                            field=name) from None


def _basis(centers, width, field):
    if len(centers) == 0:
        raise ScenarioError("fuzzy centres must not be empty (eq. (8) needs P >= 1 rules)",
                            field=field, value=list(centers))
    if width <= 0:
        raise ScenarioError("the Gaussian width must be > 0", field="controller.width",
                            value=width)
    try:
        return GaussianBasis(np.asarray(centers, dtype=float), width=float(width))
    except ScenarioError as err:
        # fuzzy.py names its own fields ("fuzzy.width", "fuzzy.centers")
        key = (err.field or "").split(".")[-1]
        raise _refield(err, "controller.width" if key == "width" else field) from None


def _import_user(spec: str, field: str):
    """Import and compile a user's ``"module:function"``; any failure is a ScenarioError."""
    try:
        return _import_njit(spec, field)
    except ScenarioError:
        raise
    except Exception as exc:  # noqa: BLE001 - numba refuses builtins, bad code, ...
        raise ScenarioError(f"cannot compile it with numba.njit ({_brief(exc)})",
                            field=field, value=spec) from None


def _brief(exc: BaseException, limit: int = 200) -> str:
    """``"Type: first line of the message"``, shortened (numba's messages run to pages)."""
    lines = str(exc).strip().splitlines()
    text = f"{type(exc).__name__}: {lines[0] if lines else ''}".rstrip(": ")
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _per_agent(value, n, field, kind=float):
    """Broadcast a scalar or flat list to a list of N values."""
    if isinstance(value, list):
        if len(value) != n:
            raise ScenarioError(f"a per-agent list must have N = {n} entries", field=field,
                                value=value)
        return [kind(v) for v in value]
    return [kind(value)] * n


def _vector_per_agent(value, n, field):
    """A flat list is every agent's vector; a list of lists one per agent."""
    if value is None:
        return [None] * n
    if len(value) > 0 and isinstance(value[0], list):
        if len(value) != n:
            raise ScenarioError(f"a per-agent list of vectors must have N = {n} entries",
                                field=field, value=value)
        return [tuple(float(v) for v in row) for row in value]
    return [tuple(float(v) for v in value)] * n


def _per_step(value, n_agents, orders, length, field):
    """Broadcast to per agent, per step arrays of the given lengths."""
    out = []
    if isinstance(value, list) and value and isinstance(value[0], list):
        if len(value) != n_agents:
            raise ScenarioError(f"a per-agent list must have N = {n_agents} entries",
                                field=field, value=value)
        for i, row in enumerate(value):
            want = length(orders[i])
            if len(row) == 1:
                row = row * want
            if len(row) != want:
                raise ScenarioError(f"agent {i + 1} (order {orders[i]}) needs {want} values "
                                    "(one per step)", field=field, value=row)
            out.append(np.asarray(row, dtype=float))
        return out
    per_agent = _per_agent(value, n_agents, field)
    return [np.full(length(orders[i]), v) for i, v in enumerate(per_agent)]


def _agents(a: AgentsCfg, n: int) -> list[AgentModel]:
    models = _per_agent(a.model, n, "agents.model", kind=str)
    orders = _per_agent(a.order, n, "agents.order", kind=int) if a.order is not None else [None] * n
    gains = _vector_per_agent(a.input_gains, n, "agents.input_gains")
    params = _vector_per_agent(a.params, n, "agents.params")
    noise = _per_agent(a.noise_dim, n, "agents.noise_dim", kind=int) if a.noise_dim is not None else [None] * n
    x0 = _vector_per_agent(a.x0, n, "agents.x0")
    add = (_per_agent(a.additive_noise, n, "agents.additive_noise", kind=bool)
           if a.additive_noise is not None else [None] * n)
    out = []
    for i in range(n):
        try:
            out.append(_agent(models[i], orders[i], gains[i], params[i], noise[i], x0[i],
                              add[i]))
        except ScenarioError as err:
            if f"agent {i + 1}" in err.rule:
                raise
            raise _refield(err, err.field, f"{err.rule} (agent {i + 1})") from None
    return out


def _agent(name, order, l, p, r, x0, add=None) -> AgentModel:
    """One agent from its broadcast entries; ``None`` means the model's default."""
    if ":" in name:
        add = bool(add) if add is not None else False
        dyn = _import_user(name, "agents.model")
        if order is None:
            raise ScenarioError("a user model needs 'order'", field="agents.order")
        p = p or ()
        r = r if r is not None else 1
        if l is None:
            raise ScenarioError("a user model needs 'input_gains'", field="agents.input_gains")
    else:
        b = builtin_model(name)
        order = order if order is not None else (b.order or 2)
        if b.order is not None and order != b.order:
            raise ScenarioError(f"model {name!r} has order {b.order}", field="agents.order",
                                value=order)
        p = p if p is not None else b.params
        if len(p) != len(b.params):
            raise ScenarioError(f"model {name!r} takes {len(b.params)} params "
                                f"{list(b.param_names)}", field="agents.params", value=list(p))
        l = l if l is not None else b.input_gains
        r = r if r is not None else b.noise_dim
        if add and not b.additive_noise:
            raise ScenarioError(f"model {name!r} has a diffusion that depends on the state",
                                field="agents.additive_noise", value=True)
        add = b.additive_noise if add is None else bool(add)
        dyn = b.dynamics
    return AgentModel(name=name, dynamics=dyn, order=int(order),
                      input_gains=tuple(float(v) for v in l),
                      params=tuple(float(v) for v in p), noise_dim=int(r),
                      x0=tuple(x0), additive_noise=add, field_prefix="agents")


def _controller(c: ControllerCfg, agents: list[AgentModel]) -> list[ControllerParams]:
    n = len(agents)
    orders = [a.order for a in agents]
    k = _per_step(c.k, n, orders, lambda o: o, "controller.k")
    lam = _per_step(c.lambda_, n, orders, lambda o: o, "controller.lambda")
    tau = _per_step(c.tau, n, orders, lambda o: o - 1, "controller.tau")
    eps = _vector_per_agent(c.eps, n, "controller.eps")
    scal = {name: _per_agent(getattr(c, name), n, f"controller.{name}")
            for name in ("delta", "delta_bar", "Gamma", "Gamma_bar", "Psi", "Psi_bar",
                         "eps_tanh", "eps_u", "theta_hat0", "vartheta_hat0", "phi_hat0")}
    out = []
    for i in range(n):
        e = np.asarray(eps[i], dtype=float)
        if e.size != 4:
            raise ScenarioError("eps holds the four weights [eps_j1, eps_j2, eps_j3, eps_j4] "
                                "of eqs. (19)-(20)", field="controller.eps",
                                value=[float(v) for v in e])
        for name, arr in (("k", k[i]), ("lambda", lam[i]), ("tau", tau[i]), ("eps", e)):
            bad = arr[~(arr > 0)]
            if bad.size:
                raise ScenarioError(f"{name} must be > 0 (agent {i + 1})",
                                    field=f"controller.{name}", value=float(bad[0]))
        for name in ("delta", "delta_bar", "Gamma", "Gamma_bar", "Psi", "Psi_bar",
                     "eps_tanh", "eps_u"):
            v = scal[name][i]
            if not v > 0:
                raise ScenarioError(f"must be > 0 (agent {i + 1})", field=f"controller.{name}",
                                    value=v)
        out.append(ControllerParams(
            k=k[i], eps=np.tile(e, (orders[i], 1)), lam=lam[i], tau=tau[i],
            last_step=c.last_step, last_step_kappa=c.last_step_kappa,
            **{name: scal[name][i] for name in scal}))
    return out


# ---------------------------------------------------------------------------
# Error reporting
# ---------------------------------------------------------------------------


def _check_finite(obj, path):
    if isinstance(obj, float) and not math.isfinite(obj):
        raise ScenarioError("NaN and infinity are not allowed", field=path or "<root>", value=obj)
    if isinstance(obj, int) and not isinstance(obj, bool) and abs(obj) > _INT_LIMIT:
        raise ScenarioError(f"integer out of range (|value| must be <= {_INT_LIMIT})",
                            field=path or "<root>", value=obj)
    if isinstance(obj, dict):
        for k, v in obj.items():
            _check_finite(v, f"{path}.{k}" if path else str(k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            _check_finite(v, f"{path}[{i}]")


_INT_LIMIT = 2 ** 63 - 1  # TOML integers are 64-bit signed


def _refield(err: ScenarioError, field: str | None, rule: str | None = None) -> ScenarioError:
    """The same error under another field name (and optionally another rule text)."""
    kw = {"value": err.value} if err.has_value else {}
    return ScenarioError(rule if rule is not None else err.rule, field=field,
                         source=err.source, **kw)


def _model_at(loc) -> tuple[type[BaseModel] | None, list[str]]:
    """Walk the schema along a pydantic error location; return the last model and the path."""
    model: type[BaseModel] | None = ScenarioCfg
    names: list[str] = []
    for part in loc:
        if model is None:
            break
        if isinstance(part, int):
            if names:
                names[-1] = f"{names[-1]}[{part}]"
            continue
        fields = {(f.alias or k): f for k, f in model.model_fields.items()}
        if part not in fields:
            break
        names.append(part)
        model = _inner_model(fields[part].annotation)
    return model, names


def _inner_model(annotation):
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    if get_origin(annotation) is not None:
        for arg in get_args(annotation):
            found = _inner_model(arg)
            if found is not None:
                return found
    return None


def _pydantic_to_error(exc: ValidationError, data=None) -> ScenarioError:
    errors = exc.errors()
    # a misspelt key also makes the real key "missing": report the misspelling first
    unknown = [e for e in errors if e["type"] == "extra_forbidden"]
    first = unknown[0] if unknown else errors[0]
    loc = first["loc"]
    if first["type"] == "extra_forbidden":
        parent, names = _model_at(loc[:-1])
        key = loc[-1]
        valid = sorted((f.alias or k) for k, f in parent.model_fields.items()) if parent else []
        close = difflib.get_close_matches(str(key), valid, n=1, cutoff=0.5)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        where = ".".join(names) or "top level"
        return ScenarioError(f"unknown key {key!r} in [{where}]{hint} (valid keys: "
                             f"{', '.join(valid)})", field=".".join(names + [str(key)]))
    _, names = _model_at(loc)
    field = ".".join(names) or ".".join(str(p) for p in loc)
    if first["type"] == "missing":
        return ScenarioError("required key is missing", field=field)
    # a union reports one error per member: summarise the errors at this field
    same = [e for e in errors if _model_at(e["loc"])[1] == names]
    expected = {_expected(e) for e in same}
    if "a number" in expected:
        expected.discard("an integer")  # Num = int | float: "a number" says it all
    rule = f"wrong type or value: expected {' or '.join(sorted(expected))}"
    tails = {_index_tail(e["loc"]) for e in same}
    if len(tails) == 1:
        # every member failed at the same element: name it (graph.adjacency[2][3])
        return ScenarioError(rule, field=field + tails.pop(), value=first.get("input"))
    # the members disagree on where it failed: show the whole field
    value = _lookup(data, names)
    kw = {} if value is _NOT_FOUND else {"value": value}
    return ScenarioError(rule, field=field, **kw)


_NOT_FOUND = object()


def _index_tail(loc) -> str:
    """List indices of a location below the last schema field ("[2][3]"); union tags skipped."""
    model: type[BaseModel] | None = ScenarioCfg
    tail = ""
    for part in loc:
        if model is not None and not isinstance(part, int):
            fields = {(f.alias or k): f for k, f in model.model_fields.items()}
            if part not in fields:
                break
            model = _inner_model(fields[part].annotation)
            tail = ""
        elif model is None and isinstance(part, int):
            tail += f"[{part}]"
    return tail


def _lookup(data, names):
    """The value at a dotted path of _model_at ("faults.windows[0].nu") in the raw data."""
    obj = data
    for name in names:
        key, _, rest = name.partition("[")
        if not isinstance(obj, dict) or key not in obj:
            return _NOT_FOUND
        obj = obj[key]
        for idx in filter(None, rest.replace("]", "").split("[")):
            if not isinstance(obj, list) or int(idx) >= len(obj):
                return _NOT_FOUND
            obj = obj[int(idx)]
    return obj


def _expected(err) -> str:
    t = err["type"]
    return {
        "float_type": "a number", "int_type": "an integer", "string_type": "a string",
        "list_type": "a list", "bool_type": "a boolean (true/false)", "dict_type": "a table",
        "model_type": "a table",
        "literal_error": "one of " + str((err.get("ctx") or {}).get("expected",
                                                                   "the allowed values")),
        "int_from_float": "an integer", "model_attributes_type": "a table",
    }.get(t, err.get("msg", t))


def _dataclass_fields(obj) -> list[str]:  # pragma: no cover - helper for docs
    return [f.name for f in dataclasses.fields(obj)]
