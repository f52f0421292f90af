"""Tests of fuzzybct.faults: eq. (10), Assumption 2 and the schedule of eq. (42)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fuzzybct.errors import ScenarioError
from fuzzybct.faults import Fault, FaultSchedule


# --------------------------------------------------------------------------
# the paper's schedule, eq. (42) / R11
# --------------------------------------------------------------------------

@pytest.fixture
def paper():
    return FaultSchedule.periodic_paper(4, horizon=20.0)


def test_periodic_paper_windows_horizon_20(paper):
    for i in range(4):
        assert paper.windows(i, 0) == [(5.0, 10.0, "TLOE"), (15.0, 20.0, "TLOE")]
        assert paper.windows(i, 1) == [(5.0, 10.0, "PLOE"), (15.0, 20.0, "PLOE")]
    assert len(paper) == 16
    assert paper.n_actuators == (2, 2, 2, 2)


def test_periodic_paper_window_count_follows_horizon():
    assert FaultSchedule.periodic_paper(1, horizon=5.0).windows(0, 0) == []
    assert FaultSchedule.periodic_paper(1, horizon=5.5).windows(0, 0) == [
        (5.0, 10.0, "TLOE")]
    # 5 iota < horizon: iota = 5 starts at 25, so horizon 25 has two windows
    assert len(FaultSchedule.periodic_paper(1, horizon=25.0).windows(0, 1)) == 2
    assert len(FaultSchedule.periodic_paper(1, horizon=25.01).windows(0, 1)) == 3


@pytest.mark.parametrize("t", [5.0, 5.000001, 7.3, 9.999999, 15.0, 19.5])
def test_periodic_paper_output_inside_window(paper, t):
    rng = np.random.default_rng(1)
    u = rng.normal(scale=1e3, size=(4, 2))
    u[0, 0] = 1e300  # a TLOE actuator ignores even a huge command
    omega = paper.actuator_output(u, t)
    assert np.all(omega[:, 0] == 1.0)          # TLOE: exactly nu
    assert np.all(omega[:, 1] == 0.5 * u[:, 1])  # PLOE: exactly rho * u


def test_tloe_output_ignores_inf_and_nan_commands(paper):
    u = np.array([[np.inf, 1.0], [np.nan, 2.0], [-np.inf, 3.0], [0.0, 4.0]])
    omega = paper.actuator_output(u, 6.0)
    assert np.all(omega[:, 0] == 1.0)
    assert np.array_equal(omega[:, 1], [0.5, 1.0, 1.5, 2.0])


@pytest.mark.parametrize("t", [0.0, 4.999, 10.0, 12.0, 14.999999, 20.0, 1e6, -1.0])
def test_periodic_paper_output_healthy_outside_windows(paper, t):
    u = np.random.default_rng(2).normal(size=(4, 2))
    assert np.array_equal(paper.actuator_output(u, t), u)
    rho, nu = paper.rho_nu(t)
    assert np.all(rho == 1.0) and np.all(nu == 0.0)


def test_window_start_is_faulty_and_end_is_healthy(paper):
    rho, nu = paper.rho_nu(5.0)
    assert np.all(rho[:, 0] == 0.0) and np.all(nu[:, 0] == 1.0)
    assert np.all(rho[:, 1] == 0.5) and np.all(nu[:, 1] == 0.0)
    rho, nu = paper.rho_nu(10.0)
    assert np.all(rho == 1.0) and np.all(nu == 0.0)
    rho, _ = paper.rho_nu(np.nextafter(10.0, 0.0))
    assert np.all(rho[:, 0] == 0.0)


def test_periodic_paper_parameters():
    s = FaultSchedule.periodic_paper(2, horizon=12.0, period=2.0, nu=-3.0,
                                     rho=0.25, n_actuators=[2, 3])
    assert s.windows(1, 0) == [(2.0, 4.0, "TLOE"), (6.0, 8.0, "TLOE"),
                               (10.0, 12.0, "TLOE")]
    assert s.windows(1, 2) == []
    rho, nu = s.rho_nu(2.0)
    assert np.array_equal(rho, [[0.0, 0.25, 0.0], [0.0, 0.25, 1.0]])
    assert np.array_equal(nu, [[-3.0, 0.0, 0.0], [-3.0, 0.0, 0.0]])


@pytest.mark.parametrize("kw, field, text", [
    (dict(horizon=math.inf), "horizon", "finite"),
    (dict(horizon=math.nan), "horizon", "NaN"),
    (dict(horizon=20.0, period=0.0), "period", "> 0"),
    (dict(horizon=20.0, n_actuators=1), "n_actuators", "at least 2 actuators"),
    (dict(horizon=20.0, rho=0.0), "fault.rho", "0 < rho <= 1"),
    (dict(horizon=20.0, rho=1.5), "fault.rho", "0 < rho <= 1"),
])
def test_periodic_paper_refusals(kw, field, text):
    with pytest.raises(ScenarioError) as err:
        FaultSchedule.periodic_paper(4, **kw)
    assert err.value.field == field
    assert text in str(err.value)


# --------------------------------------------------------------------------
# piecewise table vs. pointwise evaluation
# --------------------------------------------------------------------------

def _messy_schedule():
    """Heterogeneous M, touching windows, a permanent fault, a fault at 0."""
    faults = [
        Fault.tloe(0, 0, 0.0, 1.5, nu=2.0),
        Fault.ploe(0, 0, 1.5, 3.0, rho=0.3),      # touches the previous one
        Fault.ploe(0, 1, 1.0, 2.0, rho=0.9),
        Fault.tloe(1, 2, 0.25, math.inf, nu=0.0),  # stuck at zero, permanent
        Fault.ploe(1, 0, 0.7, 0.8, rho=1.0),      # rho = 1: "healthy PLOE"
        Fault.ploe(2, 0, 3.0, 4.0, rho=0.125),   # M = 1: no TLOE allowed
        Fault(2, 0, 5.0, 6.0, rho=0.75, nu=0.0),
        Fault(1, 1, 5.0, 6.0, rho=0.0, nu=7.5),  # two TLOE of M = 3 at once
    ]
    return FaultSchedule(faults, n_agents=3, n_actuators=[2, 3, 1])


@pytest.mark.parametrize("make", [
    _messy_schedule,
    lambda: FaultSchedule.periodic_paper(4, horizon=40.0),
    lambda: FaultSchedule.healthy(2, [1, 3]),
])
def test_piecewise_agrees_with_rho_nu(make):
    s = make()
    bp, rho_t, nu_t = s.piecewise()
    assert bp.dtype == np.float64 and rho_t.dtype == np.float64
    assert bp[0] == 0.0 and bp[-1] == math.inf
    assert np.all(np.diff(bp) > 0)
    assert rho_t.shape == nu_t.shape == (bp.size - 1, s.n_agents, s.m_max)
    rng = np.random.default_rng(3)
    finite = bp[np.isfinite(bp)]
    times = np.concatenate([
        rng.uniform(0.0, finite[-1] + 2.0, size=300),
        finite,                                   # the breakpoints themselves
        np.nextafter(finite, -np.inf)[1:],        # just before each of them
        [finite[-1] + 1e9],
    ])
    for t in times:
        k = int(np.searchsorted(bp, t, side="right")) - 1
        assert bp[k] <= t < bp[k + 1]
        rho, nu = s.rho_nu(float(t))
        assert np.array_equal(rho_t[k], rho), t
        assert np.array_equal(nu_t[k], nu), t
    # the vectorised map uses the same table: compare it with rho_nu too
    u = rng.normal(size=(times.size, s.n_agents, s.m_max))
    omega = s.actuator_output(u, times)
    for j, t in enumerate(times):
        rho, nu = s.rho_nu(float(t))
        assert np.array_equal(omega[j], rho * u[j] + nu), t


def test_piecewise_breakpoints_of_messy_schedule():
    bp, rho, nu = _messy_schedule().piecewise()
    assert np.array_equal(bp, [0.0, 0.25, 0.7, 0.8, 1.0, 1.5, 2.0, 3.0, 4.0,
                               5.0, 6.0, np.inf])
    assert rho[0, 0, 0] == 0.0 and nu[0, 0, 0] == 2.0   # [0, 0.25)
    assert rho[5, 0, 0] == 0.3 and nu[5, 0, 0] == 0.0   # [1.5, 2)
    assert np.all(rho[1:, 1, 2] == 0.0) and rho[0, 1, 2] == 1.0


def test_piecewise_returns_copies():
    s = FaultSchedule.periodic_paper(2, horizon=20.0)
    bp, rho, nu = s.piecewise()
    rho[:] = 42.0
    bp[:] = 0.0
    bp2, rho2, _ = s.piecewise()
    assert bp2[-1] == math.inf and rho2.max() == 1.0
    assert np.array_equal(s.actuator_output(np.ones((2, 2)), 1.0), np.ones((2, 2)))


def test_actuator_output_broadcasting():
    s = FaultSchedule.periodic_paper(2, horizon=20.0)
    u = np.ones((2, 2))
    grid = np.array([0.0, 5.0, 10.0])
    out = s.actuator_output(u, grid)            # a time grid for one u
    assert out.shape == (3, 2, 2)
    assert np.array_equal(out[:, 0, :], [[1, 1], [1, 0.5], [1, 1]])
    batch = np.ones((3, 4, 2, 2))
    tt = np.broadcast_to(grid[:, None], (3, 4))
    assert s.actuator_output(batch, tt).shape == (3, 4, 2, 2)
    assert s.actuator_output(batch, 6.0).shape == (3, 4, 2, 2)
    with pytest.raises(ScenarioError) as err:
        s.actuator_output(np.ones((2, 3)), 0.0)
    assert err.value.field == "u.shape" and "(..., 2, 2)" in str(err.value)
    with pytest.raises(ScenarioError) as err:
        s.actuator_output(batch, np.zeros(5))
    assert err.value.field == "t.shape"
    with pytest.raises(ScenarioError, match="NaN"):
        s.actuator_output(u, np.nan)


# --------------------------------------------------------------------------
# refusals
# --------------------------------------------------------------------------

def test_assumption_2_two_tloe_actuators_with_m_2():
    faults = [Fault.tloe(1, 0, 2.0, 8.0, nu=1.0),
              Fault.tloe(1, 1, 5.0, 9.0, nu=-1.0)]
    with pytest.raises(ScenarioError) as err:
        FaultSchedule(faults, n_agents=3, n_actuators=2)
    msg = str(err.value)
    assert "Assumption 2" in msg
    assert "agent 2 " in msg                 # 1-based: API agent 1
    assert "t = 5;" in msg                   # the start of the overlap
    assert "actuators 1, 2" in msg and "at most M - 1 = 1" in msg
    assert err.value.field == "faults[1].start" and err.value.value == 5.0


def test_assumption_2_time_is_overlap_start_not_first_window():
    faults = [Fault.tloe(0, 1, 7.25, 9.0, nu=1.0),
              Fault.tloe(0, 0, 1.0, 3.0, nu=1.0),
              Fault.tloe(0, 0, 8.5, 12.0, nu=1.0)]
    with pytest.raises(ScenarioError) as err:
        FaultSchedule(faults, n_agents=1, n_actuators=2)
    assert "agent 1 " in str(err.value) and "t = 8.5;" in str(err.value)


def test_assumption_2_permits_touching_and_ploe_overlap():
    # touching TLOE windows do not overlap; PLOE does not count
    FaultSchedule([Fault.tloe(0, 0, 0.0, 5.0, nu=1.0),
                   Fault.tloe(0, 1, 5.0, 10.0, nu=1.0),
                   Fault.ploe(0, 0, 5.0, 10.0, rho=0.1)], 1, 2)
    # M = 3: two TLOE at once is fine, three is not
    two = [Fault.tloe(0, 0, 0.0, 5.0, nu=1.0), Fault.tloe(0, 1, 1.0, 5.0, nu=1.0)]
    FaultSchedule(two, 1, 3)
    with pytest.raises(ScenarioError, match=r"agent 1 .* at t = 2; at most M - 1 = 2"):
        FaultSchedule(two + [Fault.tloe(0, 2, 2.0, math.inf, nu=0.0)], 1, 3)


def test_assumption_2_single_actuator_agent_admits_no_tloe():
    with pytest.raises(ScenarioError, match=r"agent 2 has 1 of its M = 1 .* t = 0;"):
        FaultSchedule([Fault.tloe(1, 0, 0.0, 1.0, nu=0.0)], 2, [2, 1])
    FaultSchedule([Fault.ploe(1, 0, 0.0, 1.0, rho=0.5)], 2, [2, 1])


def test_overlapping_windows_on_one_actuator():
    faults = [Fault.ploe(0, 1, 5.0, 17.0, rho=0.5),
              Fault.ploe(2, 1, 5.0, 17.0, rho=0.5),
              Fault.ploe(0, 1, 15.0, 20.0, rho=0.2)]
    with pytest.raises(ScenarioError) as err:
        FaultSchedule(faults, n_agents=3, n_actuators=2)
    msg = str(err.value)
    assert err.value.field == "faults[2].start"
    assert ("window [15, 20) of agent 1, actuator 2 overlaps window [5, 17) "
            "(faults[0])") in msg
    assert "must not overlap" in msg
    # identical starts are an overlap too; a permanent window blocks later ones
    with pytest.raises(ScenarioError, match="overlaps"):
        FaultSchedule([Fault.ploe(0, 0, 1.0, 2.0, 0.5),
                       Fault.ploe(0, 0, 1.0, 1.5, 0.5)], 1, 2)
    with pytest.raises(ScenarioError, match=r"overlaps window \[1, inf\)"):
        FaultSchedule([Fault.ploe(0, 0, 1.0, math.inf, 0.5),
                       Fault.ploe(0, 0, 100.0, 101.0, 0.5)], 1, 2)


@pytest.mark.parametrize("kwargs, field, text", [
    (dict(rho=1.5, nu=0.0), "fault.rho", "rho must lie in [0, 1] (eq. (10))"),
    (dict(rho=-0.1, nu=0.0), "fault.rho", "rho must lie in [0, 1]"),
    (dict(rho=0.5, nu=1.0), "fault.nu", "requires rho * nu = 0"),
    (dict(rho=1e-200, nu=1e-200), "fault.nu", "requires rho * nu = 0"),
    (dict(rho=math.nan, nu=0.0), "fault.rho", "NaN"),
    (dict(rho=0.0, nu=math.nan), "fault.nu", "NaN"),
    (dict(rho=0.0, nu=math.inf), "fault.nu", "nu must be finite"),
    (dict(start=math.nan), "fault.start", "NaN"),
    (dict(end=math.nan), "fault.end", "NaN"),
    (dict(start=3.0, end=3.0), "fault.end", "start < end"),
    (dict(start=4.0, end=3.0), "fault.end", "start < end"),
    (dict(start=-1.0), "fault.start", "finite and >= 0"),
    (dict(start=math.inf, end=math.inf), "fault.start", "finite and >= 0"),
    (dict(agent=-1), "fault.agent", "must be >= 0"),
    (dict(actuator=-2), "fault.actuator", "must be >= 0"),
    (dict(agent=1.0), "fault.agent", "must be an integer"),
    (dict(agent=True), "fault.agent", "must be an integer"),
    (dict(rho="0.5"), "fault.rho", "must be a real number"),
])
def test_fault_refusals(kwargs, field, text):
    args = dict(agent=2, actuator=0, start=1.0, end=2.0, rho=0.0, nu=1.0)
    args.update(kwargs)
    with pytest.raises(ScenarioError) as err:
        Fault(**args)
    assert err.value.field == field
    assert text in str(err.value)
    assert "\n" not in str(err.value)
    if field not in ("fault.agent", "fault.actuator"):
        assert "(fault of agent 3, actuator 1)" in str(err.value)  # 1-based


def test_fault_normalises_and_classifies():
    f = Fault(np.int64(1), 0, 1, np.float64(2.5), -0.0, 3)
    assert (f.agent, f.start, f.end, f.rho, f.nu) == (1, 1.0, 2.5, 0.0, 3.0)
    assert type(f.agent) is int and type(f.start) is float
    assert math.copysign(1.0, f.rho) == 1.0
    assert f.kind == "TLOE" and Fault.tloe(0, 0, 0, 1, nu=0.0).kind == "TLOE"
    assert Fault.ploe(0, 0, 0, 1, rho=1.0).kind == "PLOE"
    assert f.active(1.0) and not f.active(2.5)
    with pytest.raises(ScenarioError, match=r"0 < rho <= 1 .* use Fault.tloe"):
        Fault.ploe(0, 0, 0.0, 1.0, rho=0.0)
    with pytest.raises(AttributeError):
        f.rho = 0.5  # frozen


@pytest.mark.parametrize("fault, field, text", [
    (Fault.tloe(4, 0, 0.0, 1.0, 1.0), "faults[1].agent",
     "agent 5 does not exist: the network has 4 agents"),
    (Fault.tloe(1, 2, 0.0, 1.0, 1.0), "faults[1].actuator",
     "actuator 3 of agent 2 does not exist: the agent has M = 2 actuators"),
    (Fault.tloe(3, 1, 0.0, 1.0, 1.0), "faults[1].actuator",
     "actuator 2 of agent 4 does not exist: the agent has M = 1 actuator"),
])
def test_bad_indices(fault, field, text):
    ok = Fault.ploe(0, 0, 0.0, 1.0, 0.5)
    with pytest.raises(ScenarioError) as err:
        FaultSchedule([ok, fault], n_agents=4, n_actuators=[2, 2, 3, 1])
    assert err.value.field == field
    assert text in str(err.value)


@pytest.mark.parametrize("n_agents, n_actuators, field, text", [
    (0, 2, "n_agents", "at least one agent"),
    (2, 0, "n_actuators", "agent 1 needs at least 1 actuator (M_i >= 1)"),
    (3, [2, 0, 1], "n_actuators[1]", "agent 2 needs at least 1 actuator"),
    (3, [2, 2], "n_actuators", "one count per agent: 3 agents, 2 counts"),
    (2, [2, 1.5], "n_actuators[1]", "must be an integer"),
    (2, "2", "n_actuators", "an integer or one integer per agent"),
])
def test_bad_sizes(n_agents, n_actuators, field, text):
    with pytest.raises(ScenarioError) as err:
        FaultSchedule.healthy(n_agents, n_actuators)
    assert err.value.field == field
    assert text in str(err.value)


def test_non_fault_entries_refused():
    with pytest.raises(ScenarioError) as err:
        FaultSchedule([{"agent": 1}], 1, 2)
    assert err.value.field == "faults[0]" and "from_records" in str(err.value)


# --------------------------------------------------------------------------
# heterogeneous M_i
# --------------------------------------------------------------------------

def test_heterogeneous_actuator_counts():
    s = FaultSchedule([Fault.tloe(0, 0, 1.0, 2.0, nu=4.0),
                       Fault.tloe(2, 3, 1.0, 2.0, nu=-4.0),
                       Fault.tloe(2, 1, 1.5, 2.0, nu=1.0),
                       Fault.tloe(2, 0, 1.5, 3.0, nu=1.0)],
                      n_agents=3, n_actuators=np.array([2, 1, 4]))
    assert s.n_actuators == (2, 1, 4) and s.m_max == 4
    rho, nu = s.rho_nu(0.0)
    # healthy actuators rho = 1; padding (nonexistent actuators) rho = nu = 0
    assert np.array_equal(rho, [[1, 1, 0, 0], [1, 0, 0, 0], [1, 1, 1, 1]])
    assert np.all(nu == 0.0)
    u = np.full((3, 4), 5.0)
    assert np.array_equal(s.actuator_output(u, 0.0),
                          [[5, 5, 0, 0], [5, 0, 0, 0], [5, 5, 5, 5]])
    assert np.array_equal(s.actuator_output(u, 1.75),
                          [[4, 5, 0, 0], [5, 0, 0, 0], [1, 1, 5, -4]])
    assert s.windows(2, 3) == [(1.0, 2.0, "TLOE")]
    with pytest.raises(ScenarioError, match="no such actuator of agent 2"):
        s.windows(1, 1)
    with pytest.raises(ScenarioError, match="no such agent"):
        s.windows(3, 0)
    # agent 3 with M = 4 may have 3 TLOE at once, not 4
    with pytest.raises(ScenarioError, match=r"agent 3 has 4 of its M = 4 .* t = 1.5;"):
        FaultSchedule(list(s.faults) + [Fault.tloe(2, 2, 0.5, 1.6, nu=0.0)],
                      3, [2, 1, 4])


# --------------------------------------------------------------------------
# records
# --------------------------------------------------------------------------

def test_records_round_trip():
    for s in (_messy_schedule(), FaultSchedule.periodic_paper(4, horizon=40.0),
              FaultSchedule.healthy(3, [1, 2, 3])):
        recs = s.to_records()
        back = FaultSchedule.from_records(recs, s.n_agents, list(s.n_actuators))
        assert back == s and hash(back) == hash(s)
        assert back.to_records() == recs
        for k in range(len(s.piecewise())):
            assert np.array_equal(back.piecewise()[k], s.piecewise()[k])


def test_records_are_one_based():
    s = FaultSchedule([Fault.tloe(1, 0, 5.0, math.inf, nu=2.0)], 2, 2)
    assert s.to_records() == [{"agent": 2, "actuator": 1, "start": 5.0,
                               "end": math.inf, "kind": "TLOE", "rho": 0.0,
                               "nu": 2.0}]
    back = FaultSchedule.from_records(
        [{"agent": 2, "actuator": 1, "start": 5.0, "kind": "TLOE", "nu": 2.0}],
        2, 2)
    assert back == s  # end defaults to inf, rho to 0 for TLOE
    assert back != FaultSchedule([Fault.tloe(0, 0, 5.0, math.inf, nu=2.0)], 2, 2)


@pytest.mark.parametrize("change, field, text", [
    (dict(agent=0), "faults[0].agent", "must be >= 1"),
    (dict(agent=3), "faults[0].agent", "agent 3 does not exist"),
    (dict(actuator=3), "faults[0].actuator", "actuator 3 of agent 1 does not exist"),
    (dict(kind="tloe"), "faults[0].kind", 'kind must be "TLOE" or "PLOE"'),
    (dict(kind="PLOE", rho=0.0, nu=0.0), "faults[0].rho", "a PLOE fault needs"),
    (dict(kind="TLOE", rho=0.5, nu=0.0), "faults[0].rho", "a TLOE fault has rho = 0"),
    (dict(rho=2.0), "faults[0].rho", "rho must lie in [0, 1]"),
    (dict(start=math.nan), "faults[0].start", "NaN"),
    (dict(colour="red"), "faults[0].colour", "unknown key(s) colour"),
])
def test_from_records_refusals(change, field, text):
    rec = {"agent": 1, "actuator": 1, "start": 1.0, "end": 2.0,
           "kind": "PLOE", "rho": 0.5, "nu": 0.0}
    rec.update(change)
    good = {"agent": 2, "actuator": 2, "start": 0.0, "kind": "PLOE", "rho": 0.5}
    with pytest.raises(ScenarioError) as err:
        FaultSchedule.from_records([rec, good], 2, 2)
    assert err.value.field == field
    assert text in str(err.value)


def test_from_records_missing_keys_and_position():
    good = {"agent": 1, "actuator": 1, "start": 0.0, "kind": "PLOE", "rho": 0.5}
    with pytest.raises(ScenarioError) as err:
        FaultSchedule.from_records([good, {"agent": 1, "actuator": 2,
                                           "kind": "TLOE", "nu": 1.0}], 1, 2)
    assert err.value.field == "faults[1].start" and "needs the key 'start'" in str(err.value)
    with pytest.raises(ScenarioError, match="TLOE record needs the key 'nu'"):
        FaultSchedule.from_records([{"agent": 1, "actuator": 1, "start": 0.0,
                                     "kind": "TLOE"}], 1, 2)
    with pytest.raises(ScenarioError) as err:
        FaultSchedule.from_records([good, {"agent": 1, "actuator": 2, "start": 0.0,
                                           "kind": "TLOE", "nu": 1.0},
                                    {"agent": 1, "actuator": 1, "start": 3.0,
                                     "kind": "TLOE", "nu": 1.0}], 1, 2)
    # a permanent PLOE on actuator 1 overlaps the later TLOE on it
    assert err.value.field == "faults[2].start" and "overlaps" in str(err.value)
    err2 = err.value.with_source("scenario.toml")
    assert str(err2).startswith("scenario.toml: faults[2].start = 3.0: ")
