"""Actuator faults: the fault model of eq. (10) and the schedule of eq. (42).

Follower ``i`` has ``M_i`` actuators. Actuator ``h`` receives the command
``u_ih`` and delivers, by eq. (10),

.. math::

    \\omega_{ih}(t) = \\rho_{ih} u_{ih}(t) + \\nu_{ih},
    \\quad t \\in [t^s_{ih\\iota}, t^e_{ih\\iota}),
    \\qquad \\rho_{ih} \\nu_{ih} = 0,

and ``omega_ih = u_ih`` (``rho = 1``, ``nu = 0``) outside every fault window.
The three cases of eq. (10) are

* healthy: ``rho = 1``, ``nu = 0``;
* PLOE (partial loss of effectiveness): ``0 < rho < 1``, ``nu = 0``;
* TLOE (total loss of effectiveness): ``rho = 0``, the output is stuck at
  ``nu``.

Assumption 2 of the paper allows at most ``M - 1`` actuators of an agent to be
in TLOE at any time; :class:`FaultSchedule` refuses a schedule that breaks it.
The paper's simulations (eq. (42), ruling R11 of the design notes) use two
actuators per agent and the windows ``[5 iota, 5 (iota + 1))`` for
``iota = 1, 3, 5, ...``: actuator 1 in TLOE with ``nu = 1``, actuator 2 in PLOE
with ``rho = 0.5``; see :meth:`FaultSchedule.periodic_paper`.

Index conventions
-----------------
The Python API numbers agents and actuators from 0. Error messages, scenario
files and the records of :meth:`FaultSchedule.to_records` /
:meth:`FaultSchedule.from_records` number them from 1, as the paper does
(agent ``i = 1..N``, actuator ``h = 1..M_i``). Field paths in error messages
such as ``faults[2].rho`` use the 0-based position of the fault in the list
that was given (as a JSON path does).

Every refusal of bad input raises :class:`fuzzybct.errors.ScenarioError`.
"""

from __future__ import annotations

import math
import numbers
import operator
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from fuzzybct.errors import ScenarioError

__all__ = ["Fault", "FaultSchedule", "TLOE", "PLOE"]

#: Kind label of a window in total loss of effectiveness (``rho == 0``).
TLOE = "TLOE"
#: Kind label of a window in partial loss of effectiveness (``rho > 0``).
PLOE = "PLOE"

_RECORD_KEYS = ("agent", "actuator", "start", "end", "kind", "rho", "nu")
_MAX_PERIODIC_WINDOWS = 1_000_000


# --------------------------------------------------------------------------
# small validation helpers
# --------------------------------------------------------------------------

def _fmt(x: float) -> str:
    """Short, exact-enough text of a time or a gain for messages."""
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return f"{x:.15g}"


def _as_int(value: object, field: str, what: str) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise ScenarioError(f"{what} must be an integer", field=field, value=value)
    return operator.index(value)


def _as_real(value: object, field: str, what: str) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise ScenarioError(f"{what} must be a real number", field=field, value=value)
    x = float(value)
    if math.isnan(x):
        raise ScenarioError(f"{what} is NaN; a number is required",
                            field=field, value=value)
    return x + 0.0  # turn -0.0 into 0.0


def _window_text(start: float, end: float) -> str:
    return f"[{_fmt(start)}, {_fmt(end)})"


def _check_fault(agent: object, actuator: object, start: object, end: object,
                 rho: object, nu: object, *, where: str, base: int
                 ) -> tuple[int, int, float, float, float, float]:
    """Validate the six numbers of one fault; return them 0-based and typed.

    ``base`` is the number of the first agent/actuator in the input (0 for the
    API, 1 for records/files); ``where`` prefixes the field paths.
    """
    a = _as_int(agent, f"{where}.agent", "the agent index")
    if a < base:
        raise ScenarioError(
            f"the agent index must be >= {base} (agents are numbered from "
            f"{base} {'in the API' if base == 0 else 'in scenario files'})",
            field=f"{where}.agent", value=agent)
    h = _as_int(actuator, f"{where}.actuator", "the actuator index")
    if h < base:
        raise ScenarioError(
            f"the actuator index must be >= {base} (actuators are numbered from "
            f"{base} {'in the API' if base == 0 else 'in scenario files'})",
            field=f"{where}.actuator", value=actuator)
    a -= base
    h -= base
    ctx = f"(fault of agent {a + 1}, actuator {h + 1})"
    s = _as_real(start, f"{where}.start", f"the fault start {ctx}")
    if math.isinf(s) or s < 0.0:
        raise ScenarioError(
            f"the fault start must be finite and >= 0 {ctx}",
            field=f"{where}.start", value=start)
    e = _as_real(end, f"{where}.end", f"the fault end {ctx}")
    if not s < e:
        raise ScenarioError(
            f"the fault window [start, end) must have start < end; start = "
            f"{_fmt(s)} {ctx}", field=f"{where}.end", value=end)
    r = _as_real(rho, f"{where}.rho", f"rho {ctx}")
    if not 0.0 <= r <= 1.0:
        raise ScenarioError(
            f"rho must lie in [0, 1] (eq. (10)) {ctx}",
            field=f"{where}.rho", value=rho)
    n = _as_real(nu, f"{where}.nu", f"nu {ctx}")
    if math.isinf(n):
        raise ScenarioError(f"nu must be finite {ctx}", field=f"{where}.nu",
                            value=nu)
    # rho * nu == 0 of eq. (10); tested factor by factor so that a product
    # that underflows to 0 cannot slip through.
    if r != 0.0 and n != 0.0:
        raise ScenarioError(
            f"eq. (10) requires rho * nu = 0: a faulty actuator is either "
            f"partially effective (PLOE, nu = 0) or stuck (TLOE, rho = 0); "
            f"here rho = {_fmt(r)} {ctx}", field=f"{where}.nu", value=nu)
    return a, h, s, e, r, n


# --------------------------------------------------------------------------
# Fault
# --------------------------------------------------------------------------

@dataclass(frozen=True)
class Fault:
    """One fault window of one actuator, eq. (10).

    On ``start <= t < end`` the actuator delivers ``omega = rho * u + nu``.

    Parameters
    ----------
    agent : int
        Follower index, 0-based (the paper's agent ``i`` is ``agent + 1``).
    actuator : int
        Actuator index within the agent, 0-based (the paper's ``h`` is
        ``actuator + 1``).
    start : float
        Fault onset ``t^s``; finite and ``>= 0``. The window includes it.
    end : float
        Fault end ``t^e > start``; may be ``inf`` (permanent fault). The
        window excludes it: at ``t = end`` the actuator is healthy again
        (unless another window starts there).
    rho : float
        Remaining effectiveness, in ``[0, 1]`` (eq. (10)).
    nu : float
        Stuck output (bias), finite. Eq. (10) requires ``rho * nu = 0``.

    Raises
    ------
    ScenarioError
        If an index is not a non-negative integer, a number is NaN,
        ``start`` is negative or infinite, ``start >= end``, ``rho`` lies
        outside ``[0, 1]``, ``nu`` is infinite, or ``rho * nu != 0``.

    See Also
    --------
    Fault.ploe, Fault.tloe : constructors for the two faulty modes.

    Notes
    -----
    A window with ``rho = 1`` and ``nu = 0`` is allowed and is the same as a
    healthy actuator; its :attr:`kind` is ``"PLOE"``. A window with
    ``rho = 0`` and ``nu = 0`` (an actuator stuck at zero, physically
    meaningful although the paper's TLOE has ``nu != 0``) is allowed; its
    kind is ``"TLOE"`` and it counts for Assumption 2.

    Examples
    --------
    >>> Fault.tloe(agent=0, actuator=0, start=5.0, end=10.0, nu=1.0)
    Fault(agent=0, actuator=0, start=5.0, end=10.0, rho=0.0, nu=1.0)
    """

    agent: int
    actuator: int
    start: float
    end: float
    rho: float
    nu: float

    def __post_init__(self) -> None:
        values = _check_fault(self.agent, self.actuator, self.start, self.end,
                              self.rho, self.nu, where="fault", base=0)
        for name, v in zip(("agent", "actuator", "start", "end", "rho", "nu"),
                           values):
            object.__setattr__(self, name, v)

    @classmethod
    def ploe(cls, agent: int, actuator: int, start: float, end: float,
             rho: float) -> "Fault":
        """A partial loss of effectiveness (PLOE): ``omega = rho * u``.

        Parameters
        ----------
        agent, actuator : int
            0-based indices.
        start, end : float
            The window ``[start, end)``; ``end`` may be ``inf``.
        rho : float
            Remaining effectiveness in ``(0, 1]``. The paper's PLOE has
            ``0 < rho < 1``; ``rho = 1`` is accepted and means healthy.

        Returns
        -------
        Fault
            The fault, with ``nu = 0``.

        Raises
        ------
        ScenarioError
            If ``rho`` is not in ``(0, 1]`` (``rho = 0`` is TLOE: use
            :meth:`tloe`), or for any rule of :class:`Fault`.
        """
        r = _as_real(rho, "fault.rho", "rho of a PLOE fault")
        if not 0.0 < r <= 1.0:
            raise ScenarioError(
                "a PLOE fault needs 0 < rho <= 1 (eq. (10); rho = 0 is TLOE, "
                f"use Fault.tloe) (fault of agent {_one_based(agent)}, "
                f"actuator {_one_based(actuator)})",
                field="fault.rho", value=rho)
        return cls(agent, actuator, start, end, r, 0.0)

    @classmethod
    def tloe(cls, agent: int, actuator: int, start: float, end: float,
             nu: float) -> "Fault":
        """A total loss of effectiveness (TLOE): ``omega = nu`` whatever ``u``.

        Parameters
        ----------
        agent, actuator : int
            0-based indices.
        start, end : float
            The window ``[start, end)``; ``end`` may be ``inf``.
        nu : float
            The stuck output, finite. The paper's TLOE has ``nu != 0``;
            ``nu = 0`` (stuck at zero) is accepted.

        Returns
        -------
        Fault
            The fault, with ``rho = 0``.

        Raises
        ------
        ScenarioError
            For any rule of :class:`Fault`.
        """
        return cls(agent, actuator, start, end, 0.0, nu)

    @property
    def kind(self) -> str:
        """``"TLOE"`` if ``rho == 0``, else ``"PLOE"``."""
        return TLOE if self.rho == 0.0 else PLOE

    def active(self, t: float) -> bool:
        """Whether the window ``[start, end)`` contains time ``t``.

        Parameters
        ----------
        t : float
            Time [s].

        Returns
        -------
        bool
        """
        return self.start <= t < self.end


def _one_based(index: object) -> object:
    try:
        return operator.index(index) + 1
    except TypeError:
        return index


# --------------------------------------------------------------------------
# FaultSchedule
# --------------------------------------------------------------------------

def _check_n_agents(n_agents: object) -> int:
    n = _as_int(n_agents, "n_agents", "the number of agents")
    if n < 1:
        raise ScenarioError("there must be at least one agent",
                            field="n_agents", value=n_agents)
    return n


def _check_n_actuators(n_actuators: object, n_agents: int,
                       minimum: int = 1) -> tuple[int, ...]:
    if isinstance(n_actuators, numbers.Integral) and not isinstance(
            n_actuators, (bool, np.bool_)):
        counts = [n_actuators] * n_agents
        fields = ["n_actuators"] * n_agents
    else:
        if isinstance(n_actuators, (str, bytes, Mapping)) or not isinstance(
                n_actuators, (Iterable, np.ndarray)):
            raise ScenarioError(
                "n_actuators must be an integer or one integer per agent",
                field="n_actuators", value=n_actuators)
        counts = list(n_actuators)
        if len(counts) != n_agents:
            raise ScenarioError(
                f"n_actuators must give one count per agent: {n_agents} "
                f"agents, {len(counts)} counts",
                field="n_actuators", value=n_actuators)
        fields = [f"n_actuators[{i}]" for i in range(n_agents)]
    out = []
    for i, (m, field) in enumerate(zip(counts, fields)):
        mi = _as_int(m, field, f"the number of actuators of agent {i + 1}")
        if mi < minimum:
            raise ScenarioError(
                f"agent {i + 1} needs at least {minimum} actuator"
                f"{'s' if minimum > 1 else ''} (M_i >= {minimum})",
                field=field, value=m)
        out.append(mi)
    return tuple(out)


class FaultSchedule:
    """All fault windows of all actuators of a network, eqs. (10) and (42).

    Parameters
    ----------
    faults : iterable of Fault
        The fault windows (0-based agent/actuator). Their order does not
        matter except in error messages (``faults[k]`` is the ``k``-th, from 0).
    n_agents : int
        Number of followers ``N >= 1``.
    n_actuators : int or sequence of int
        ``M`` for every agent, or one ``M_i >= 1`` per agent (heterogeneous).

    Raises
    ------
    ScenarioError
        If ``n_agents < 1``, some ``M_i < 1``, an entry is not a
        :class:`Fault`, an index is out of range, two windows of the same
        actuator overlap, or Assumption 2 is broken: at some time more than
        ``M_i - 1`` actuators of agent ``i`` are in TLOE (``rho == 0``). That
        message names the agent (1-based) and the time at which the overlap
        starts.

    Notes
    -----
    Arrays returned by :meth:`rho_nu` and :meth:`piecewise` have shape
    ``(n_agents, M_max)`` per time, ``M_max = max_i M_i``. An agent with
    ``M_i < M_max`` gets padding entries ``rho = 0, nu = 0`` for its
    nonexistent actuators ``h >= M_i``, so they deliver ``omega = 0`` whatever
    the command; a kernel should never read them.

    Windows are half-open ``[start, end)``: a window ``[5, 10)`` is faulty at
    ``t = 5.0`` and healthy at ``t = 10.0``. Two windows of one actuator may
    touch (``[5, 10)`` and ``[10, 15)``) but not overlap.

    The schedule is immutable; two schedules are equal when they have the
    same agents, actuator counts and set of faults.
    """

    def __init__(self, faults: Iterable[Fault], n_agents: int,
                 n_actuators: int | Sequence[int]):
        self._n_agents = _check_n_agents(n_agents)
        self._n_actuators = _check_n_actuators(n_actuators, self._n_agents)
        if isinstance(faults, (str, bytes, Mapping)) or not isinstance(
                faults, Iterable):
            raise ScenarioError("faults must be a list of Fault",
                                field="faults", value=faults)
        faults = tuple(faults)
        for k, f in enumerate(faults):
            if not isinstance(f, Fault):
                raise ScenarioError(
                    "each fault must be a fuzzybct.faults.Fault "
                    "(use FaultSchedule.from_records for dicts)",
                    field=f"faults[{k}]", value=f)
            self._check_indices(f, k)
        self._faults = faults
        self._check_overlaps()
        self._check_assumption_2()
        self._piecewise_cache: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._extended: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    # -- validation ---------------------------------------------------------

    def _check_indices(self, f: Fault, k: int) -> None:
        n = self._n_agents
        if f.agent >= n:
            raise ScenarioError(
                f"agent {f.agent + 1} does not exist: the network has {n} "
                f"agent{'s' if n > 1 else ''} (1..{n}; API indices 0..{n - 1})",
                field=f"faults[{k}].agent", value=f.agent)
        m = self._n_actuators[f.agent]
        if f.actuator >= m:
            raise ScenarioError(
                f"actuator {f.actuator + 1} of agent {f.agent + 1} does not "
                f"exist: the agent has M = {m} actuator{'s' if m > 1 else ''} "
                f"(1..{m}; API indices 0..{m - 1})",
                field=f"faults[{k}].actuator", value=f.actuator)

    def _check_overlaps(self) -> None:
        order = sorted(range(len(self._faults)),
                       key=lambda k: (self._faults[k].agent,
                                      self._faults[k].actuator,
                                      self._faults[k].start))
        for prev, cur in zip(order, order[1:]):
            p, c = self._faults[prev], self._faults[cur]
            if (p.agent, p.actuator) == (c.agent, c.actuator) and c.start < p.end:
                raise ScenarioError(
                    f"window {_window_text(c.start, c.end)} of agent "
                    f"{c.agent + 1}, actuator {c.actuator + 1} overlaps window "
                    f"{_window_text(p.start, p.end)} (faults[{prev}]) of the "
                    f"same actuator; windows of one actuator must not overlap",
                    field=f"faults[{cur}].start", value=c.start)

    def _check_assumption_2(self) -> None:
        for i in range(self._n_agents):
            m = self._n_actuators[i]
            events = []  # (time, +1 start / -1 end, fault position)
            for k, f in enumerate(self._faults):
                if f.agent == i and f.rho == 0.0:
                    events.append((f.start, 1, k))
                    if not math.isinf(f.end):
                        events.append((f.end, -1, k))
            # at equal times ends come first: [a, b) and [b, c) do not overlap
            events.sort(key=lambda e: (e[0], e[1]))
            active: set[int] = set()
            for t, step, k in events:
                if step < 0:
                    active.discard(k)
                    continue
                active.add(k)
                if len(active) > m - 1:
                    acts = sorted(self._faults[j].actuator + 1 for j in active)
                    raise ScenarioError(
                        f"Assumption 2 is broken: agent {i + 1} has "
                        f"{len(active)} of its M = {m} actuators in TLOE "
                        f"(actuator{'s' if len(acts) > 1 else ''} "
                        f"{', '.join(map(str, acts))}) at t = "
                        f"{_fmt(t)}; at most M - 1 = {m - 1} may be in TLOE "
                        f"at any time",
                        field=f"faults[{k}].start", value=t)

    # -- constructors -------------------------------------------------------

    @classmethod
    def healthy(cls, n_agents: int,
                n_actuators: int | Sequence[int]) -> "FaultSchedule":
        """A schedule without faults: ``omega = u`` for all time.

        Parameters
        ----------
        n_agents : int
            Number of followers ``N >= 1``.
        n_actuators : int or sequence of int
            ``M`` for every agent or one ``M_i >= 1`` per agent.

        Returns
        -------
        FaultSchedule
        """
        return cls((), n_agents, n_actuators)

    @classmethod
    def periodic_paper(cls, n_agents: int, horizon: float, period: float = 5.0,
                       nu: float = 1.0, rho: float = 0.5,
                       n_actuators: int | Sequence[int] = 2) -> "FaultSchedule":
        """The fault schedule of the paper's simulations, eq. (42) (R11).

        On the windows ``[period * iota, period * (iota + 1))`` for
        ``iota = 1, 3, 5, ...`` while ``period * iota < horizon`` (with the
        defaults: ``[5, 10)``, ``[15, 20)``, ...) every agent's actuator 1
        (index 0) is in TLOE with output ``nu`` and its actuator 2 (index 1)
        in PLOE with effectiveness ``rho``; healthy otherwise. The last
        window is not cut at ``horizon``.

        Parameters
        ----------
        n_agents : int
            Number of followers ``N >= 1``.
        horizon : float
            End of the simulation, finite and ``>= 0``; windows starting at
            or after it are left out.
        period : float, optional
            Window length and spacing, ``> 0`` (paper: 5 s).
        nu : float, optional
            TLOE output of actuator 1 (paper: ``nu_i1 = 1``).
        rho : float, optional
            PLOE effectiveness of actuator 2, in ``(0, 1]`` (paper:
            ``rho_i2 = 0.5``).
        n_actuators : int or sequence of int, optional
            ``M`` (or ``M_i`` per agent), each ``>= 2`` (paper: 2); actuators
            beyond the second stay healthy.

        Returns
        -------
        FaultSchedule

        Raises
        ------
        ScenarioError
            If ``horizon`` or ``period`` is NaN, infinite or out of range,
            some ``M_i < 2``, or for any rule of :class:`Fault`.

        Examples
        --------
        >>> s = FaultSchedule.periodic_paper(4, horizon=20.0)
        >>> s.windows(0, 0)
        [(5.0, 10.0, 'TLOE'), (15.0, 20.0, 'TLOE')]
        """
        n = _check_n_agents(n_agents)
        counts = _check_n_actuators(n_actuators, n, minimum=2)
        hz = _as_real(horizon, "horizon", "the horizon")
        if math.isinf(hz) or hz < 0.0:
            raise ScenarioError("the horizon must be finite and >= 0",
                                field="horizon", value=horizon)
        p = _as_real(period, "period", "the fault period")
        if math.isinf(p) or p <= 0.0:
            raise ScenarioError("the fault period must be finite and > 0",
                                field="period", value=period)
        if hz / p > 2 * _MAX_PERIODIC_WINDOWS:
            raise ScenarioError(
                f"horizon / period = {_fmt(hz / p)} would give more than "
                f"{_MAX_PERIODIC_WINDOWS} windows per actuator",
                field="period", value=period)
        faults = []
        iota = 1
        while p * iota < hz:
            start, end = p * iota, p * (iota + 1)
            for i in range(n):
                faults.append(Fault.tloe(i, 0, start, end, nu))
                faults.append(Fault.ploe(i, 1, start, end, rho))
            iota += 2
        return cls(faults, n, counts)

    @classmethod
    def from_records(cls, records: Iterable[Mapping[str, object]],
                     n_agents: int,
                     n_actuators: int | Sequence[int]) -> "FaultSchedule":
        """Build a schedule from plain records, as read from a scenario file.

        Parameters
        ----------
        records : iterable of mapping
            One mapping per fault window with the keys

            ``agent``, ``actuator`` : int
                **1-based**, as in the paper and in scenario files.
            ``start`` : float
                Onset, finite, ``>= 0``.
            ``end`` : float, optional
                End (excluded), ``> start``; ``inf`` or absent means
                permanent.
            ``kind`` : {"TLOE", "PLOE"}
                ``"TLOE"``: ``rho`` must be 0 (default 0) and ``nu`` is
                required. ``"PLOE"``: ``rho`` in ``(0, 1]`` is required and
                ``nu`` must be 0 (default 0).
            ``rho``, ``nu`` : float
                As in eq. (10).

            Other keys are refused.
        n_agents : int
            Number of followers.
        n_actuators : int or sequence of int
            ``M`` or one ``M_i`` per agent.

        Returns
        -------
        FaultSchedule

        Raises
        ------
        ScenarioError
            Field paths are ``faults[k].<key>`` with ``k`` the 0-based
            position of the record; values are echoed as written (1-based
            indices). Use :meth:`ScenarioError.with_source` to name the file.

        See Also
        --------
        to_records : the inverse.
        """
        n = _check_n_agents(n_agents)
        counts = _check_n_actuators(n_actuators, n)
        if isinstance(records, (str, bytes, Mapping)) or not isinstance(
                records, Iterable):
            raise ScenarioError("faults must be a list of records (tables)",
                                field="faults", value=records)
        faults = []
        for k, rec in enumerate(records):
            where = f"faults[{k}]"
            if not isinstance(rec, Mapping):
                raise ScenarioError("a fault record must be a table (mapping)",
                                    field=where, value=rec)
            unknown = sorted(str(key) for key in rec if key not in _RECORD_KEYS)
            if unknown:
                raise ScenarioError(
                    f"unknown key(s) {', '.join(unknown)}; a fault record has "
                    f"the keys {', '.join(_RECORD_KEYS)}",
                    field=f"{where}.{unknown[0]}", value=rec[unknown[0]])
            for key in ("agent", "actuator", "start", "kind"):
                if key not in rec:
                    raise ScenarioError(f"a fault record needs the key '{key}'",
                                        field=f"{where}.{key}")
            kind = rec["kind"]
            if kind == TLOE:
                if "nu" not in rec:
                    raise ScenarioError("a TLOE record needs the key 'nu'",
                                        field=f"{where}.nu")
                rho_v, nu_v = rec.get("rho", 0.0), rec["nu"]
            elif kind == PLOE:
                if "rho" not in rec:
                    raise ScenarioError("a PLOE record needs the key 'rho'",
                                        field=f"{where}.rho")
                rho_v, nu_v = rec["rho"], rec.get("nu", 0.0)
            else:
                raise ScenarioError("kind must be \"TLOE\" or \"PLOE\"",
                                    field=f"{where}.kind", value=kind)
            a, h, s, e, r, nu_f = _check_fault(
                rec["agent"], rec["actuator"], rec["start"],
                rec.get("end", math.inf), rho_v, nu_v, where=where, base=1)
            ctx = f"(fault of agent {a + 1}, actuator {h + 1})"
            if kind == TLOE and r != 0.0:
                raise ScenarioError(f"a TLOE fault has rho = 0 (eq. (10)) {ctx}",
                                    field=f"{where}.rho", value=rho_v)
            if kind == PLOE and r == 0.0:
                raise ScenarioError(
                    f"a PLOE fault needs 0 < rho <= 1 (eq. (10); rho = 0 is "
                    f"TLOE) {ctx}", field=f"{where}.rho", value=rho_v)
            if a >= n:
                raise ScenarioError(
                    f"agent {a + 1} does not exist: the network has agents "
                    f"1..{n}", field=f"{where}.agent", value=rec["agent"])
            if h >= counts[a]:
                raise ScenarioError(
                    f"actuator {h + 1} of agent {a + 1} does not exist: the "
                    f"agent has actuators 1..{counts[a]}",
                    field=f"{where}.actuator", value=rec["actuator"])
            faults.append(Fault(a, h, s, e, r, nu_f))
        return cls(faults, n, counts)

    # -- properties ---------------------------------------------------------

    @property
    def faults(self) -> tuple[Fault, ...]:
        """The fault windows, in the order given."""
        return self._faults

    @property
    def n_agents(self) -> int:
        """Number of followers ``N``."""
        return self._n_agents

    @property
    def n_actuators(self) -> tuple[int, ...]:
        """Number of actuators ``M_i`` of each agent."""
        return self._n_actuators

    @property
    def m_max(self) -> int:
        """``max_i M_i``: the last axis of every array this class returns."""
        return max(self._n_actuators)

    def _sorted_faults(self) -> list[Fault]:
        return sorted(self._faults, key=lambda f: (f.agent, f.actuator, f.start))

    def __len__(self) -> int:
        return len(self._faults)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, FaultSchedule):
            return NotImplemented
        return (self._n_agents == other._n_agents
                and self._n_actuators == other._n_actuators
                and self._sorted_faults() == other._sorted_faults())

    def __hash__(self) -> int:
        return hash((self._n_agents, self._n_actuators,
                     tuple(self._sorted_faults())))

    def __repr__(self) -> str:
        return (f"FaultSchedule(<{len(self._faults)} faults>, "
                f"n_agents={self._n_agents}, n_actuators={list(self._n_actuators)})")

    # -- evaluation -----------------------------------------------------------

    def _base_state(self) -> tuple[np.ndarray, np.ndarray]:
        n, m = self._n_agents, self.m_max
        rho = np.ones((n, m))
        nu = np.zeros((n, m))
        for i, mi in enumerate(self._n_actuators):
            rho[i, mi:] = 0.0  # padding: nonexistent actuators deliver 0
        return rho, nu

    def rho_nu(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The fault parameters ``(rho, nu)`` of eq. (10) at time ``t``.

        Parameters
        ----------
        t : float
            Time (a real scalar, not NaN). Before the first fault (also for
            ``t < 0``) every actuator is healthy.

        Returns
        -------
        rho, nu : ndarray of float64, shape (n_agents, M_max)
            ``rho = 1, nu = 0`` for a healthy actuator; the fault's values
            inside a window ``start <= t < end``; ``rho = 0, nu = 0`` for
            the padding entries of agents with fewer than ``M_max``
            actuators.

        Raises
        ------
        ScenarioError
            If ``t`` is not a real scalar or is NaN.
        """
        if isinstance(t, np.ndarray) and t.ndim == 0:
            t = t[()]
        tt = _as_real(t, "t", "the time")
        rho, nu = self._base_state()
        for f in self._faults:
            if f.start <= tt < f.end:
                rho[f.agent, f.actuator] = f.rho
                nu[f.agent, f.actuator] = f.nu
        return rho, nu

    def piecewise(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The schedule as a piecewise-constant table, for compiled kernels.

        Returns
        -------
        breakpoints : ndarray of float64, shape (K + 1,)
            Strictly increasing; ``breakpoints[0] == 0.0`` and
            ``breakpoints[-1] == inf``. The interior points are the fault
            starts and (finite) ends.
        rho, nu : ndarray of float64, shape (K, n_agents, M_max)
            On ``breakpoints[k] <= t < breakpoints[k + 1]`` the fault state
            is ``rho[k], nu[k]``, exactly as :meth:`rho_nu` gives it
            (windows are half-open, so ``[5, 10)`` is faulty at 5.0 and
            healthy at 10.0).

        Notes
        -----
        A kernel keeps a segment index ``k`` and advances it while
        ``t >= breakpoints[k + 1]``. The arrays are fresh C-contiguous copies
        and may be modified by the caller.
        """
        if self._piecewise_cache is None:
            pts = {0.0}
            for f in self._faults:
                pts.add(f.start)
                if not math.isinf(f.end):
                    pts.add(f.end)
            bp = np.array(sorted(pts) + [math.inf], dtype=np.float64)
            k_count = bp.size - 1
            base_rho, base_nu = self._base_state()
            rho = np.repeat(base_rho[None], k_count, axis=0)
            nu = np.repeat(base_nu[None], k_count, axis=0)
            for f in self._faults:
                # start and finite end are breakpoints: the window covers
                # segments k with f.start <= bp[k] < f.end
                k0 = int(np.searchsorted(bp, f.start, side="left"))
                k1 = (k_count if math.isinf(f.end)
                      else int(np.searchsorted(bp, f.end, side="left")))
                rho[k0:k1, f.agent, f.actuator] = f.rho
                nu[k0:k1, f.agent, f.actuator] = f.nu
            self._piecewise_cache = (bp, rho, nu)
        bp, rho, nu = self._piecewise_cache
        return bp.copy(), rho.copy(), nu.copy()

    def actuator_output(self, u: np.ndarray, t: float | np.ndarray) -> np.ndarray:
        """The actuator map ``u -> omega`` of eq. (10), vectorised.

        Parameters
        ----------
        u : array_like, shape (..., n_agents, M_max)
            Actuator commands ``u_ih``. Padding entries (``h >= M_i``) are
            ignored.
        t : float or array_like, shape (...)
            Time(s), not NaN; either a scalar or an array that broadcasts
            against the leading dimensions ``u.shape[:-2]`` (e.g. one time
            per sample of a batch, or a time grid for a single ``u``).

        Returns
        -------
        omega : ndarray of float64
            ``rho(t) * u + nu(t)`` with the broadcast shape of ``t`` and
            ``u``. Where ``rho == 0`` (TLOE, padding) the output is exactly
            ``nu`` whatever ``u`` is, even ``inf`` or NaN: a stuck actuator
            ignores its command. A healthy actuator returns ``u`` exactly.

        Raises
        ------
        ScenarioError
            If ``u`` does not end in ``(n_agents, M_max)``, ``t`` contains
            NaN, or ``t`` does not broadcast against ``u.shape[:-2]``.
        """
        uu = np.asarray(u, dtype=np.float64)
        shape = (self._n_agents, self.m_max)
        if uu.ndim < 2 or uu.shape[-2:] != shape:
            raise ScenarioError(
                f"the commands must have shape (..., n_agents, M_max) = "
                f"(..., {shape[0]}, {shape[1]})", field="u.shape",
                value=uu.shape)
        tt = np.asarray(t, dtype=np.float64)
        if np.isnan(tt).any():
            raise ScenarioError("the time is NaN; a number is required",
                                field="t", value=t)
        try:
            np.broadcast_shapes(tt.shape, uu.shape[:-2])
        except ValueError:
            raise ScenarioError(
                f"t must be a scalar or broadcast against the leading "
                f"dimensions of u {uu.shape[:-2]}", field="t.shape",
                value=tt.shape) from None
        bp, rho_tab, nu_tab = self._extended_table()
        k = np.searchsorted(bp, tt, side="right") - 1
        rho = rho_tab[k]
        nu = nu_tab[k]
        with np.errstate(invalid="ignore", over="ignore"):
            omega = rho * uu + nu
        # rho == 0 (TLOE, padding): exactly nu, even for u = inf or NaN
        return np.where(rho == 0.0, nu, omega)

    def _extended_table(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`piecewise` with a healthy segment ``[-inf, 0)`` in front."""
        if self._extended is None:
            bp, rho, nu = self.piecewise()
            base_rho, base_nu = self._base_state()
            self._extended = (np.concatenate(([-math.inf], bp)),
                              np.concatenate((base_rho[None], rho)),
                              np.concatenate((base_nu[None], nu)))
        return self._extended

    # -- export ---------------------------------------------------------------

    def windows(self, agent: int, actuator: int) -> list[tuple[float, float, str]]:
        """The fault windows of one actuator, for plotting.

        Parameters
        ----------
        agent, actuator : int
            0-based indices.

        Returns
        -------
        list of (start, end, kind)
            Sorted by ``start``; ``kind`` is ``"TLOE"`` (``rho == 0``) or
            ``"PLOE"``; ``end`` may be ``inf``.

        Raises
        ------
        ScenarioError
            If an index is out of range.
        """
        a = _as_int(agent, "agent", "the agent index")
        if not 0 <= a < self._n_agents:
            raise ScenarioError(
                f"no such agent: API indices are 0..{self._n_agents - 1}",
                field="agent", value=agent)
        h = _as_int(actuator, "actuator", "the actuator index")
        if not 0 <= h < self._n_actuators[a]:
            raise ScenarioError(
                f"no such actuator of agent {a + 1}: API indices are "
                f"0..{self._n_actuators[a] - 1}", field="actuator", value=actuator)
        return [(f.start, f.end, f.kind) for f in self._sorted_faults()
                if f.agent == a and f.actuator == h]

    def to_records(self) -> list[dict[str, object]]:
        """The faults as plain records, with 1-based agent/actuator numbers.

        Returns
        -------
        list of dict
            One dict per fault, sorted by agent, actuator and start, with the
            keys ``agent``, ``actuator`` (int, **1-based** as in scenario
            files), ``start``, ``end`` (float; ``inf`` for a permanent fault),
            ``kind`` (``"TLOE"`` or ``"PLOE"``), ``rho`` and ``nu`` (float).
            :meth:`from_records` reads them back.
        """
        return [{"agent": f.agent + 1, "actuator": f.actuator + 1,
                 "start": f.start, "end": f.end, "kind": f.kind,
                 "rho": f.rho, "nu": f.nu} for f in self._sorted_faults()]
