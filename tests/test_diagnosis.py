"""Tests of the stiffness and feasibility diagnosis (fuzzybct.diagnosis, `fuzzybct check`)."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from typer.testing import CliRunner

from fuzzybct.cli import app
from fuzzybct.config import load_scenario
from fuzzybct.diagnosis import (diagnose, drift_jacobian, em_growth_rate,
                                explicit_stability_limit)
from fuzzybct.simulation import closed_loop_rhs, initial_state


def _reading(name, last_step="r6"):
    """A built-in scenario under another reading of the n = 2 last step (R6 revised)."""
    import tomllib

    from fuzzybct.config import parse_scenario

    d = tomllib.loads(load_scenario(name).to_toml())
    d["controller"]["last_step"] = last_step
    return parse_scenario(d)


@pytest.mark.parametrize("lam", [-1e4, -737 + 2.2e4j, -3.5 + 907j, -0.1 - 5j])
def test_stability_limit_is_where_euler_stops_contracting(lam):
    h = explicit_stability_limit([lam, -1.0])
    # |1 + h lambda| = 1 at the limit: just below it contracts, just above it grows
    assert abs(1 + 0.999 * h * lam) < 1.0 < abs(1 + 1.001 * h * lam)
    assert em_growth_rate(lam, 0.999 * h) < 0 < em_growth_rate(lam, 1.001 * h)


def test_stability_limit_ignores_growing_modes_and_is_inf_without_stable_ones():
    assert explicit_stability_limit([0.5, 2j]) == math.inf
    assert explicit_stability_limit([0.5, -2.0]) == pytest.approx(1.0)


def test_block_jacobian_predicts_directional_derivative():
    """J v from the column differences must match a difference along a random v
    (a different set of evaluations): tolerance 1e-5 relative, the truncation error
    of central differences at the eps^(1/3) step on gains of order 1e5."""
    sc = load_scenario("vehicles")
    s = initial_state(sc)
    rng = np.random.default_rng(3)
    i = 2
    o, L = 16, 8  # agent 3's block (blocks of 3 n + 2 = 8 states)
    J = drift_jacobian(sc, s, 0.3, agent=i)
    v = rng.standard_normal(L)
    eps = 1e-6
    # the sgn(eta) terms are removed in the diagnosis; remove them here the same way
    from fuzzybct.diagnosis import _without_sign_terms
    smooth = _without_sign_terms(sc)
    sp, sm = s.copy(), s.copy()
    sp[o:o + L] += eps * v
    sm[o:o + L] -= eps * v
    d = (closed_loop_rhs(smooth, sp, 0.3)["drift"][o:o + L]
         - closed_loop_rhs(smooth, sm, 0.3)["drift"][o:o + L]) / (2 * eps)
    np.testing.assert_allclose(J @ v, d, rtol=1e-5, atol=1e-5 * np.abs(d).max())


def test_vehicles_start_matches_the_independent_prototype():
    """DESIGN.md section 4 (an independent prototype): at t = 0 agent 3 of `vehicles`
    has a mode near -737 +- 2.2e4j; EM needs dt < 3e-6 there."""
    d = diagnose("vehicles", after_settling=False)
    lam = d.agents[2].fastest0
    assert lam.real == pytest.approx(-737, rel=0.02)
    assert abs(lam.imag) == pytest.approx(2.2e4, rel=0.02)
    assert 2.5e-6 < d.agents[2].limit0 < 3.5e-6


def test_cooperative_vehicles_recommend_a_tiny_first_step():
    """Issue: the diagnosis must recommend, for `vehicles-cooperative`, a step below
    1e-8 at the start (its explicit limit is 3e-9 at t = 0, DESIGN.md section 4)."""
    d = diagnose("vehicles-cooperative", after_settling=False)
    assert 2.5e-9 < d.network_limit0 < 3.5e-9
    rec = [r for r in d.recommendations if r.startswith("explicit EM: use dt <=")]
    assert rec, d.recommendations
    step = float(re.search(r"dt <= ([0-9.e+-]+) s", rec[0]).group(1))
    assert step < 1e-8


def test_start_near_the_funnel_edge_is_named():
    sc = load_scenario("numerical")
    raw = dict(sc.raw)
    # agent 4 starts at |z_41(0)| = 0.4: sigma(0) = 0.42 puts it at 95 % of the funnel
    raw["performance"] = dict(raw["performance"], sigma0=0.42)
    from fuzzybct.config import parse_scenario
    edge = parse_scenario(raw, source="test")
    d = diagnose(edge, after_settling=False)
    assert d.agents[3].z0_ratio == pytest.approx(0.4 / 0.42)
    assert [r for r in d.recommendations if "near the funnel edge" in r] == [
        r for r in d.recommendations if r.startswith("agent 4: starts near")]
    assert any(r.startswith("agent 4: starts near the funnel edge") for r in d.recommendations)


def test_late_jacobian_after_settling_is_stiffer():
    """After T_s the funnel is at sigma_inf and the fastest mode of every block is real
    and of order 1e4 (DESIGN.md section 4 measured -1.5e4 .. -3.8e4 on vehicles)."""
    d = diagnose("numerical", after_settling=True)
    assert d.late_time is not None and d.late_time >= 0.8
    for a in d.agents:
        assert abs(a.fastest_late) > 10 * abs(a.fastest0)
        assert a.limit_late < a.limit0


def test_check_prints_the_diagnosis():
    res = CliRunner().invoke(app, ["check", "vehicles-cooperative", "--at-start-only"])
    assert res.exit_code == 0, res.output
    assert "stiffness diagnosis" in res.output
    assert "dt <= 1e-09 s" in res.output
    res = CliRunner().invoke(app, ["check", "vehicles", "--no-diagnose"])
    assert res.exit_code == 0 and "stiffness diagnosis" not in res.output


def test_coupling_modes_are_the_networks_not_the_blocks():
    """On a given Jacobian: a growing mode of one block alone is not a coupling mode;
    two decaying blocks coupled into a growing pair are, carried by both."""
    from fuzzybct.diagnosis import _coupling_modes, _without_sign_terms

    sc = _without_sign_terms(load_scenario("vehicles"))
    n = 8                                           # 3 n_i + 2 states per follower
    J = -np.eye(4 * n)
    J[2 * n, 2 * n] = 5.0                           # agent 3 grows on its own
    assert _coupling_modes(sc, None, 0.0, 2.0, 0.1, J=J) == []
    J[2 * n, 2 * n] = -1.0
    # agents 3 and 4: each block decays at -1, the pair x' = [[-1, 3], [3, -1]] x grows at +2
    J[2 * n, 3 * n] = J[3 * n, 2 * n] = 3.0
    modes = _coupling_modes(sc, None, 0.5, 2.0, 0.1, J=J)
    assert len(modes) == 1
    cm = modes[0]
    assert cm.agents == (3, 4) and cm.time == 0.5
    assert cm.eigenvalue.real == pytest.approx(2.0) and cm.own_rate == pytest.approx(-1.0)
    assert cm.weights[0] == 0.0 and cm.weights[2] == pytest.approx(1.0)
    assert _coupling_modes(sc, None, 0.5, 2.0, 0.1, J=J * np.where(J > 0, 0.3, 1.0)) == []


def test_the_coupled_vehicles_oscillate_at_the_coupling_mode():
    """`vehicles-cooperative` (a_34 = a_43 = 1), noise off: the diagnosis after 1 s finds
    a growing mode of agents 3 and 4 that their own blocks do not have, and the run shows
    it: |z_31| oscillates with the half period pi / Im(lambda) and growing peaks, while
    `vehicles` (the same agents, no coupling) stays at 1e-3 of sigma."""
    from fuzzybct.simulation import simulate

    sc = _reading("vehicles-cooperative", "r6").replace(horizon=1.0)
    d = diagnose(sc, after_settling=True)
    assert d.late_time == pytest.approx(1.0)
    assert "trapezoidal" in d.late_note
    assert d.coupling_run, d.late_note
    cm = d.coupling_run[0]
    assert cm.agents == (3, 4)
    assert 1.0 < cm.eigenvalue.real < 20.0 and cm.own_rate < 0.0
    assert any("agents 3, 4" in r and "coupling" in r and "the r6 reading" in r
               and "last_step = 'printed'" in r for r in d.recommendations)
    # at t = 0 agent 3 grows on its own: a growing mode, but not the coupling's
    assert d.agents[2].growing0 > 0 and d.coupling0 == ()

    ds = simulate(sc, paths=1, dt=2**-17, horizon=1.25, noise_scale=0.0,
                  method="trapezoidal", rtol=1e-3, record_every=2**-10, progress=False)
    t = ds.time.values
    r = np.abs(ds.z.values[0, :, 2]) / ds.sigma.values
    w = np.nonzero((t >= 0.95) & (t <= 1.25))[0]
    peaks = [k for k in w if r[k] > r[k - 1] and r[k] >= r[k + 1] and r[k] > 0.1]
    assert len(peaks) >= 6
    half = np.median(np.diff(t[peaks]))
    assert half == pytest.approx(math.pi / cm.eigenvalue.imag, rel=0.15)
    assert np.all(np.diff(r[peaks]) > 0)
    base = simulate("vehicles", paths=1, dt=2**-17, horizon=1.25, noise_scale=0.0,
                    method="trapezoidal", rtol=1e-3, record_every=2**-10, progress=False)
    rb = np.abs(base.z.values[0, :, 2]) / base.sigma.values
    assert np.nanmax(rb[w]) < 0.02 < r[peaks[0]]


def test_every_fast_coupling_mode_is_recommended_on():
    """From COUPLING_RATE_WARN up a coupling mode gets its own recommendation, also when
    one sample of the run shows it (a user's 5-follower network with +2.44 1/s at one
    sample was reported fine, then failed on every path)."""
    from fuzzybct.diagnosis import COUPLING_RATE_WARN, CouplingMode, _persistent_coupling

    def cm(t, rate, agents):
        return CouplingMode(time=t, eigenvalue=complex(rate, 50.0), agents=agents,
                            weights=(1.0, 1.0), own_rate=-0.2)

    fast = COUPLING_RATE_WARN * 5
    got = _persistent_coupling((), (cm(0.4, fast, (1, 2)),))                # seen once
    assert [c.agents for c, _ in got] == [(1, 2)] and "1 of the run's 8" in got[0][1]
    assert _persistent_coupling((), (cm(0.4, 0.7, (3, 4)), cm(0.8, 0.7, (3, 4)))) == []
    assert _persistent_coupling((), (cm(0.4, COUPLING_RATE_WARN, (3, 4)),))  # the threshold
    run = (cm(0.8, 4.0, (3, 4)), cm(0.6, 3.0, (3, 4)), cm(0.6, fast, (1, 2)))
    got = _persistent_coupling((), tuple(sorted(run, key=lambda c: -c.eigenvalue.real)))
    assert [(c.agents, c.eigenvalue.real) for c, _ in got] == [((1, 2), fast), ((3, 4), 4.0)]
    assert "2 of the run's 8 samples" in got[1][1]
    assert _persistent_coupling((cm(0.0, fast, (1, 2)),), ())[0][0].time == 0.0


def test_the_reduced_model_predicts_the_r6_resonance_of_the_vehicles_pair():
    """Issue 38's reduced model of the compensator pair 3-4 of `vehicles-cooperative` at
    sigma_inf (an independent review computed max |1 - P| = 6.9 at ~xi q = 94 rad/s under
    the r6 reading against q / a = 3, and 1.0-1.1 near sqrt(xi q) ~ 10 rad/s with the
    printed coupling): a resonance under r6, none under the printed reading."""
    from fuzzybct.diagnosis import compensator_pair_resonance

    r6 = compensator_pair_resonance(_reading("vehicles-cooperative", "r6"), 2, 3)
    assert r6.agents == (3, 4) and r6.thresholds == (3.0, 3.0)
    assert r6.gains[0] == pytest.approx(6.9, abs=0.06)
    assert r6.peak_frequency == pytest.approx(math.pi / 0.1 * 3, rel=0.05)   # ~ xi q
    assert r6.resonates and r6.coupling[0] == pytest.approx(math.pi / 0.1 * 3)
    pr = compensator_pair_resonance(load_scenario("vehicles-cooperative"), 2, 3)
    assert pr.last_step == "printed" and pr.coupling == (1.0, 1.0)
    assert 1.0 <= pr.gains[0] <= 1.1 and 8.0 < pr.peak_frequency < 12.0
    assert not pr.resonates
    # numerical-antagonistic, pair 1-2 (q = 2, a = -1): 4.7 against 2 under r6
    n6 = compensator_pair_resonance(_reading("numerical-antagonistic", "r6"), 0, 1)
    assert n6.gains[0] == pytest.approx(4.7, abs=0.06) and n6.resonates
    assert not compensator_pair_resonance(load_scenario("numerical-antagonistic"), 0,
                                          1).resonates
    with pytest.raises(Exception, match="read each other"):
        compensator_pair_resonance(load_scenario("vehicles"), 2, 3)


def test_check_names_the_r6_resonance_and_not_under_the_printed_reading():
    d6 = diagnose(_reading("vehicles-cooperative", "r6"), after_settling=False)
    assert any("resonates" in r and "r6 reading" in r for r in d6.recommendations)
    d = diagnose("vehicles-cooperative", after_settling=False)
    assert d.pairs and not any("resonates" in r for r in d.recommendations)


def test_check_names_the_coupling_mode_of_numerical_antagonistic_under_r6(tmp_path):
    """Under the r6 reading it loses the funnel at about 0.65-0.72 s with the printed gains;
    its antagonistic pair 1-2 carries a growing mode of the network along the short run."""
    f = tmp_path / "na_r6.toml"
    f.write_text(_reading("numerical-antagonistic", "r6").to_toml())
    res = CliRunner().invoke(app, ["check", str(f)])
    assert res.exit_code == 0, res.output
    text = " ".join(res.output.split())
    assert "coupling mode (short run" in text
    assert re.search(r"on agents 1, 2 .*the coupling between them makes it", text)


def test_stiffness_along_reads_the_records_of_the_path_asked_for():
    """`stiffness_along` rebuilds each record's state of the path asked for: at t = 0 it
    gives the explicit limit of the Jacobian at the scenario's initial state, and path 1
    of a two-path result is path 0 of that result cut to path 1."""
    from fuzzybct.diagnosis import stiffness_along
    from fuzzybct.simulation import simulate

    sc = load_scenario("vehicles")
    ds = simulate(sc, paths=2, seed=3, dt=1e-5, horizon=2e-3, record_every=1e-3,
                  progress=False, noise="philox")
    st = stiffness_along(sc, ds, path=1)
    assert st.sizes["time"] == 3 and st.attrs["path"] == 1
    lam0 = np.linalg.eigvals(drift_jacobian(sc, initial_state(sc), 0.0))
    assert st.explicit_limit.values[0] == pytest.approx(explicit_stability_limit(lam0),
                                                        rel=1e-9)
    assert abs(complex(st.fastest_real[0], st.fastest_imag[0])) == pytest.approx(
        np.max(np.abs(lam0)), rel=1e-9)
    # the noise moved the two paths apart after t = 0: the records differ, and each is
    # read from its own path
    one = stiffness_along(sc, ds.isel(path=[1]), path=0, start=1e-3)
    np.testing.assert_array_equal(one.explicit_limit.values, st.explicit_limit.values[1:])
    other = stiffness_along(sc, ds, path=0, start=1e-3)
    assert not np.array_equal(other.max_abs_u.values, one.max_abs_u.values)
    np.testing.assert_array_equal(
        one.max_abs_u.values, np.abs(ds.u.values[1, 1:]).max(axis=(1, 2)))


def test_stiffness_along_refuses_a_path_outside_the_result():
    from fuzzybct.diagnosis import stiffness_along
    from fuzzybct.errors import ScenarioError
    from fuzzybct.simulation import simulate

    ds = simulate("vehicles", paths=1, dt=1e-5, horizon=1e-3, record_every=1e-3,
                  progress=False, noise="philox")
    with pytest.raises(ScenarioError, match=r"path = 1: the result has 1 path"):
        stiffness_along("vehicles", ds, path=1)
    with pytest.raises(ScenarioError, match=r"start = 0.5 > stop = 0.1"):
        stiffness_along("vehicles", ds, start=0.5, stop=0.1)
