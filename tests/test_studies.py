"""Tests of the noise study and the topology study (fuzzybct.studies.noise/topologies)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fuzzybct import cli
from fuzzybct.simulation import simulate
from fuzzybct.config import load_scenario
from fuzzybct.errors import ScenarioError
from fuzzybct.graph import SignedDigraph
from fuzzybct.studies import noise as ns
from fuzzybct.studies import topologies as tp
from fuzzybct import analysis as an
from test_analysis import make_result

# --- topologies: the enumeration ------------------------------------------------


def _key(c):
    return (c.adjacency, c.leader)


def test_forced_signs_give_the_same_graphs_as_every_sign():
    """Reduced space: 3 followers, all 3^9 sign patterns against the forced-sign shortcut."""
    x0 = [0.1, -0.1, 0.2]
    forced = tp.enumerate_candidates(x0, gauge=(1, -1, 1), signs="forced")
    every = tp.enumerate_candidates(x0, gauge=(1, -1, 1), signs="all")
    assert {_key(c) for c in forced} == {_key(c) for c in every}
    assert len(forced) > 0
    for c in forced:     # each one satisfies the text, checked with the graph module
        g = SignedDigraph(np.array(c.adjacency), c.leader).validate()
        assert g.partition == ([0, 2], [1])
        assert abs(g.hbar - 1.0) <= 1e-9
        z0 = g.q * np.array(x0) - np.array(c.adjacency) @ np.array(x0)
        assert (np.abs(z0) < 1.05).all()


def test_known_graphs_in_and_out_of_the_reduced_space():
    x0 = [0.1, -0.1, 0.2]
    keys = {_key(c) for c in tp.enumerate_candidates(x0, gauge=(1, -1, 1), signs="all")}
    none = ((0, 0, 0), (0, 0, 0), (0, 0, 0))
    assert (none, (1.0, -1.0, 1.0)) in keys                      # leader-only
    # cooperative pair 1 <-> 3: L + B = [[2, 0, -1], [0, 1, 0], [-1, 0, 2]], eigenvalues 1, 1, 3
    pair13 = ((0, 0, 1), (0, 0, 0), (1, 0, 0))
    assert (pair13, (1.0, -1.0, 1.0)) in keys
    # a_13 alone: the block [[2, -1], [0, 1]] has hbar = sqrt(3 - sqrt(5)) = 0.874, not 1
    assert (((0, 0, 1), (0, 0, 0), (0, 0, 0)), (1.0, -1.0, 1.0)) not in keys
    wrong = ((0, 1, 0), (1, 0, 0), (0, 0, 0))                     # a_12 = +1: breaks V2 = {2}
    assert all(k[0] != wrong for k in keys)
    no_leader_2 = (none, (1.0, 0.0, 1.0))                         # agent 2 unreachable
    assert no_leader_2 not in keys


def test_numerical_count_matches_the_independent_prototype():
    cands = tp.candidates_for("numerical")
    assert len(cands) == 152            # DESIGN.md section 3 (independent prototype)
    keys = {_key(c) for c in cands}
    for name in ("numerical", "numerical-leader-only", "numerical-antagonistic"):
        g = load_scenario(name).graph
        key = (tuple(tuple(int(v) for v in r) for r in np.asarray(g.adjacency)),
               tuple(float(v) for v in g.leader))
        assert key in keys, name
    assert all(abs(c.hbar - 1.0) <= 1e-9 for c in cands)


def test_vehicles_builtins_are_candidates():
    keys = {_key(c) for c in tp.candidates_for("vehicles")}
    for name in ("vehicles", "vehicles-cooperative", "vehicles-antagonistic"):
        g = load_scenario(name).graph
        key = (tuple(tuple(int(v) for v in r) for r in np.asarray(g.adjacency)),
               tuple(float(v) for v in g.leader))
        assert key in keys, name


def test_enumeration_refuses_bad_options():
    with pytest.raises(ScenarioError):
        tp.enumerate_candidates([0.1, 0.2], gauge=(1, -1, 1))
    with pytest.raises(ScenarioError):
        tp.enumerate_candidates([0.1, 0.2], gauge=(1, -1), signs="some")
    with pytest.raises(ScenarioError):
        tp.candidates_for("boats")


# --- topologies: simulation ---------------------------------------------------------

def test_leader_only_candidate_holds_and_a_coupled_vehicle_one_is_too_stiff():
    num = tp.candidates_for("numerical")
    leader_only = next(c for c in num if c.edges == "none")
    r = tp.simulate_candidate("numerical", leader_only, dt=1e-5, horizon=0.9)
    assert r.status == "holds" and math.isnan(r.stop_time)
    assert 0 < r.zmax < 0.05 and r.umax > 0
    veh = tp.candidates_for("vehicles")
    coop = next(c for c in veh if c.edges == "a_34 = +1, a_43 = +1")
    r = tp.simulate_candidate("vehicles", coop, dt=1e-5, horizon=0.05)
    assert r.status == "too stiff"
    assert r.stop_time < 0.05 and r.dt == pytest.approx(1e-6)
    assert "dt = 1e-05 diverged" in r.retry and "dt = 1e-06: diverged" in r.retry


def test_implicit_topology_runs_name_the_coupling_mode():
    """The adaptive trapezoidal rule runs the vehicle graph that explicit EM finds "too
    stiff" (a_34 = a_43 = 1): under the r6 reading of the last step it names the growing
    mode its edge makes, under the default reading none (docs/results/topologies_r6.md);
    the built-in `numerical` graph holds with none above the threshold."""
    import tomllib

    from fuzzybct.config import parse_scenario

    veh = tp.candidates_for("vehicles")
    coop = next(c for c in veh if c.edges == "a_34 = +1, a_43 = +1")
    d = tomllib.loads(load_scenario("vehicles").to_toml())
    d["controller"]["last_step"] = "r6"
    r = tp.simulate_candidate(parse_scenario(d), coop, horizon=1.0, method="trapezoidal")
    assert r.status == "holds" and r.extra["steps"] > 0
    assert "on agents 3, 4" in r.extra["coupling"]
    r = tp.simulate_candidate("vehicles", coop, horizon=1.0, method="trapezoidal")
    assert r.status == "holds" and r.extra["coupling"] == ""
    num = tp.candidates_for("numerical")
    r = tp.simulate_candidate("numerical", next(c for c in num if c.index == 89),
                              horizon=1.0, method="trapezoidal")
    assert r.status == "holds" and r.extra["coupling"] == ""
    with pytest.raises(ScenarioError, match="multiple"):
        tp.simulate_candidate("numerical", num[0], horizon=0.1 + 1e-6, method="trapezoidal")
    with pytest.raises(ScenarioError, match="method"):
        tp.simulate_candidate("numerical", num[0], horizon=0.1, method="rk4")


def test_implicit_topology_markdown_and_graph_numbers(tmp_path):
    from fuzzybct.cli import _graph_numbers

    cands = tp.candidates_for("numerical")[:2]
    res = [tp.TopologyResult(cands[0], "holds", float("nan"), 1e-3, 200.0, float("nan"),
                             extra={"coupling": "", "steps": 10}),
           tp.TopologyResult(cands[1], "step underflow", 0.7, float("nan"), 1e4, float("nan"),
                             extra={"coupling": "6.9+59.8j 1/s on agents 1, 2 at 0.461 s",
                                    "steps": 64819})]
    meta = {"example": "numerical", "count": 152, "simulated": 2, "dt": 1e-5, "horizon": 1.5,
            "retry_horizon": 1.5, "stiff_time": 0.05, "wall": 3.0, "method": "trapezoidal",
            "rtol": 1e-3, "counts": {"holds": 1, "step underflow": 1}, "base": "numerical",
            "leader_weight": 1.0, "hbar": 1.0}
    files = tp.write_topologies(res, meta, tmp_path)
    assert files["markdown"].name == "topologies_numerical_trapezoidal.md"
    md = files["markdown"].read_text()
    assert "| step underflow | 1 |" in md and "adaptive trapezoidal rule at rtol 0.001" in md
    assert "of those that did not hold: 1 of 1" in md and "| 64819 | 6.9+59.8j" in md
    assert _graph_numbers("3,5,9-11") == [3, 5, 9, 10, 11]
    assert _graph_numbers(f"step underflow@{files['csv']}") == [2]
    for bad in ("3,x", f"diverged@{files['csv']}", f"holds@{tmp_path / 'none.csv'}"):
        with pytest.raises(ScenarioError, match="--only"):
            _graph_numbers(bad)
    with pytest.raises(ScenarioError, match="--only"):
        tp.topology_study("numerical", indices=[999])


def test_topology_markdown_counts(tmp_path):
    cands = tp.candidates_for("numerical")[:2]
    res = [tp.TopologyResult(cands[0], "holds", float("nan"), 1e-3, 200.0, 1e-5,
                             builtin="numerical-leader-only"),
           tp.TopologyResult(cands[1], "left the funnel", 0.6, float("nan"), 1e4, 1e-6)]
    meta = {"example": "numerical", "count": 152, "simulated": 2, "dt": 1e-5, "horizon": 1.5,
            "retry_horizon": 1.5, "stiff_time": 0.05, "wall": 3.0,
            "counts": {"holds": 1, "left the funnel": 1}, "base": "numerical",
            "leader_weight": 1.0, "hbar": 1.0}
    files = tp.write_topologies(res, meta, tmp_path)
    md = files["markdown"].read_text()
    assert "**152**" in md and "| holds | 1 |" in md and "| left the funnel | 1 |" in md
    assert "built-in `numerical-leader-only`" in md
    assert files["csv"].read_text().count("\n") == 3
    with pytest.raises(ScenarioError):
        tp.write_topologies(res, meta, tmp_path)                     # exists, no overwrite


def _table(tmp_path, name, rows, method="euler-maruyama", rtol=1e-3, dt_min=1e-10,
           horizon=None):
    """A topology table of (index, status, stop) rows written by write_topologies."""
    cands = {c.index: c for c in tp.candidates_for("numerical")}
    implicit = method != "euler-maruyama"
    res = [tp.TopologyResult(cands[i], status, stop, float("nan"), 1.0,
                             float("nan") if implicit else 1e-5,
                             retry=tp.implicit_run_text(method, rtol, dt_min, horizon)
                             if implicit
                             else "", extra={"coupling": mode, "steps": 5} if implicit else {})
           for i, status, stop, mode in rows]
    meta = {"example": "numerical", "count": 152, "simulated": len(res), "dt": 1e-5,
            "horizon": 1.5, "retry_horizon": 1.5, "stiff_time": 0.05, "wall": 1.0,
            "method": method, "rtol": rtol, "counts": {}, "base": "numerical",
            "leader_weight": 1.0, "hbar": 1.0}
    return tp.write_topologies(res, meta, tmp_path, stem=name)["csv"]


def test_rerun_decisions_take_the_tightest_run_and_test_two_tolerances(tmp_path):
    """Graphs explicit EM left diverged / too stiff, rerun implicitly: the outcome is the
    tightest tolerance's, confirmed when the two tightest agree by 5 ms + 3 % (a looser
    pair that agrees does not count), a lower dt_min is not a second tolerance, a graph
    not rerun is counted apart."""
    nan = float("nan")
    explicit = _table(tmp_path, "ex", [(1, "holds", nan, ""), (2, "diverged", 0.5, ""),
                                       (3, "diverged", 0.6, ""), (4, "diverged", 0.4, ""),
                                       (5, "too stiff", 0.01, ""), (6, "too stiff", 0.0, "")])
    loose = _table(tmp_path, "a", [(2, "step underflow", 0.70, "3+40j 1/s on agents 1, 2"),
                                   (3, "step underflow", 0.60, ""), (5, "holds", nan, ""),
                                   (4, "step underflow", 0.30, "")],
                   method="trapezoidal", rtol=1e-3)
    tight = _table(tmp_path, "b", [(2, "step underflow", 0.72, ""),    # 20 ms: agrees
                                   (3, "step underflow", 0.70, ""),    # 100 ms: does not
                                   (5, "holds", nan, ""), (4, "step underflow", 0.30, "")],
                   method="trapezoidal", rtol=1e-4)
    tighter = _table(tmp_path, "d", [(4, "step underflow", 0.50, "")], method="trapezoidal",
                     rtol=1e-5)                  # moves #4's stop: 1e-3 and 1e-4 do not count
    floor = _table(tmp_path, "c", [(5, "step underflow", 0.2, "")], method="trapezoidal",
                   rtol=1e-3, dt_min=1e-14)
    ex = tp.read_topology_csv(explicit)
    assert [r["index"] for r in ex] == [1, 2, 3, 4, 5, 6] and ex[0]["rtol"] is None
    runs = [r for p in (loose, tight, tighter, floor) for r in tp.read_topology_csv(p)]
    assert runs[0]["rtol"] == 1e-3 and runs[4]["rtol"] == 1e-4 and runs[-1]["dt_min"] == 1e-14
    groups = {g["explicit"]: g for g in tp.rerun_decisions(ex, runs)}
    assert list(groups) == ["diverged", "too stiff"]
    d = groups["diverged"]
    assert (d["graphs"], d["rerun"], d["indices"]) == (3, 3, [2, 3, 4])
    assert d["outcomes"] == {"step underflow": 3} and d["stops"] == [0.72, 0.70, 0.50]
    assert (d["checked"], d["agree"]) == (3, 1)
    assert d["coupling"] == 0                         # the deciding (tight) run names none
    s = groups["too stiff"]
    assert (s["graphs"], s["rerun"], s["outcomes"]) == (2, 1, {"holds": 1})
    assert (s["checked"], s["agree"], s["holding"]) == (1, 1, [5])
    md = tp.reruns_markdown(explicit, [loose, tight, tighter, floor], readings=["doc.md"])
    assert "| diverged | 3 | 3 | step underflow 3 | 0.5 .. 0.72 (median 0.7) | 3 | 1 | 0 |" in md
    assert "| too stiff | 2 | 1 | holds 1 | - | 1 | 1 | 0 |" in md
    assert ("Graphs that hold: #1 by explicit EM; #5 of the rerun graphs (over the "
            "horizons of their tables).") in md
    assert "Not rerun: 1 too stiff." in md and "`doc.md`" in md
    # the same settings over a longer horizon take the same steps and go further: #5 stops
    longer = _table(tmp_path, "e", [(5, "step underflow", 2.5, "")], method="trapezoidal",
                    rtol=1e-4, horizon=20.0)
    r = tp.read_topology_csv(longer)[0]
    assert r["horizon"] == 20.0 and r["rtol"] == 1e-4 and runs[0]["horizon"] is None
    groups = {g["explicit"]: g for g in tp.rerun_decisions(ex, runs + [r])}
    s = groups["too stiff"]
    assert (s["outcomes"], s["stops"], s["holding"]) == ({"step underflow": 1}, [2.5], [])
    assert (s["checked"], s["agree"]) == (1, 0)   # 1e-4 over 20 s against 1e-3's hold
    assert tp.reruns_markdown(explicit, [explicit]) == ""     # explicit rows are no reruns
    (tmp_path / "bad.csv").write_text("index,status\n1,holds\n")
    with pytest.raises(ScenarioError, match="topology table"):
        tp.read_topology_csv(tmp_path / "bad.csv")
    with pytest.raises(ScenarioError, match="cannot read"):
        tp.read_topology_csv(tmp_path / "none.csv")


def test_rerun_decisions_of_a_study_run_by_an_implicit_rule(tmp_path):
    """A study run by the trapezoidal rule (the vehicles one) is its graphs' first
    tolerance: a rerun at a second one confirms or moves a stop, and a graph that held in
    the study and was not rerun is not counted as rerun."""
    nan = float("nan")
    study = _table(tmp_path, "study", [(1, "holds", nan, ""), (2, "step underflow", 0.70, ""),
                                       (3, "step underflow", 0.60, "")],
                   method="trapezoidal", rtol=1e-3, dt_min=1e-14)
    tight = _table(tmp_path, "tight", [(2, "step underflow", 0.72, ""),   # 20 ms: agrees
                                       (3, "holds", nan, "")],
                   method="trapezoidal", rtol=1e-4, dt_min=1e-14)
    groups = tp.rerun_decisions(tp.read_topology_csv(study), tp.read_topology_csv(tight))
    assert [g["explicit"] for g in groups] == ["step underflow"]
    g = groups[0]
    assert (g["graphs"], g["rerun"], g["checked"], g["agree"]) == (2, 2, 2, 1)
    assert g["outcomes"] == {"step underflow": 1, "holds": 1} and g["holding"] == [3]
    md = tp.reruns_markdown(study, [tight])
    assert "| the study | graphs |" in md and "explicit EM" not in md
    assert "Graphs that hold: #1 by the study; #3 of the rerun graphs" in md
    assert "`study.csv`" in md and "`tight.csv`" in md
    assert tp.reruns_markdown(study, []) == ""                # no rerun, no table

# --- noise study ------------------------------------------------------------------

def test_noise_row_counts_and_flags_divergence():
    ds = make_result(exit_t=[np.nan, 1.0, np.nan, np.nan], div_t=[np.nan, np.nan, 2.0, np.nan])
    r = ns.noise_row(ds)
    assert (r.exited, r.diverged, r.paths) == (1, 1, 4)
    assert r.p_exit[0] == 0.25 and r.p_div[0] == 0.25
    assert r.zmax.n == 2 and r.zmax.value == pytest.approx(0.03)
    assert "divergence ended 1/4 paths" in r.flag
    clean = ns.noise_row(make_result(exit_t=[np.nan, 1.0, np.nan, np.nan]))
    assert clean.flag == ""


def test_noise_row_keeps_the_three_failure_kinds_apart(tmp_path):
    # 8 paths of an adaptive implicit stand-in: 3 ok, 1 funnel exit at 1.0, 2 divergences
    # at 2.0 and 4.0, 2 step underflows at 3.0 and 6.0
    nan = np.nan
    ds = make_result(paths=8, exit_t=[nan, nan, nan, 1.0, nan, nan, nan, nan],
                     div_t=[nan, nan, nan, nan, 2.0, 4.0, nan, nan],
                     under_t=[nan, nan, nan, nan, nan, nan, 3.0, 6.0])
    r = ns.noise_row(ds)
    assert (r.exited, r.diverged, r.underflow, r.paths) == (1, 2, 2, 8)
    assert r.p_exit == pytest.approx(an.wilson_interval(1, 8))
    assert r.p_div == pytest.approx(an.wilson_interval(2, 8))
    assert r.p_under == pytest.approx(an.wilson_interval(2, 8))
    assert (r.median_exit, r.median_div, r.median_under) == pytest.approx((1.0, 3.0, 4.5))
    assert (r.method, r.rtol, r.atol, r.steps) == ("trapezoidal", 1e-3, 1e-6, 1000.0)
    assert "divergence ended 2/8" in r.flag and "step underflow ended 2/8" in r.flag
    assert r.zmax.n == 3                                  # only the paths that held
    md = ns.noise_markdown([r])
    head = [c.strip() for c in md.splitlines()[0].strip("|").split("|")]
    cells = [c.strip() for c in md.splitlines()[2].strip("|").split("|")]
    got = dict(zip(head, cells))
    assert (got["left the funnel"], got["diverged"], got["step underflow"]) == \
        ("1/8", "2/8", "2/8")
    assert (got["median exit [s]"], got["median divergence [s]"],
            got["median underflow [s]"]) == ("1", "3", "4.5")
    assert (got["rtol"], got["atol"], got["dt [s]"]) == ("0.001", "1e-06", "adaptive")
    text = ns.noise_summary([r])
    assert "2/8 step underflow" in text and "neither as funnel exits" in text
    # at the printed noise, a row that only the integrator ended is no verdict on the funnel
    only = ns.noise_row(make_result(under_t=[nan, 0.3, nan, nan]))
    only = ns.NoiseRow(**{**only.__dict__, "scale": 1.0})
    text = ns.noise_summary([only])
    assert "neither confirms nor refutes" in text and "does not reproduce" not in text
    em = ns.noise_row(make_result(div_t=[nan, 0.4, nan, nan]))
    assert math.isnan(em.rtol) and em.underflow == 0
    assert em.steps == pytest.approx((3 * 20 + 0.4) / 4 / 1e-5)   # the stopped path ran 0.4 s
    files = ns.write_noise([ds, make_result(div_t=[nan, 0.4, nan, nan])], tmp_path)
    import csv
    rows = list(csv.DictReader(files["csv"].open()))
    by = {row["method"]: row for row in rows}
    assert by["trapezoidal"]["underflow"] == "2" and by["trapezoidal"]["diverged"] == "2"
    assert by["trapezoidal"]["exited"] == "1" and float(by["trapezoidal"]["rtol"]) == 1e-3
    assert float(by["trapezoidal"]["median_under"]) == 4.5
    assert by["euler-maruyama"]["diverged"] == "1" and by["euler-maruyama"]["underflow"] == "0"
    # two methods at the same scale: two result files, not one overwriting the other
    assert len({p.name for p in files["results"]}) == 2
    # and one figure whose legend (a column per method) sits below the panels, not on them
    fig = ns.noise_figure(ns.noise_rows([ds, make_result(div_t=[nan, 0.4, nan, nan])]))
    left = fig.axes[0]
    assert left.get_legend() is None and len(fig.legends) == 1
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert len(labels) == 6 and sum("trapezoidal" in t for t in labels) == 3
    one = ns.noise_figure([r])
    assert one.axes[0].get_legend() is not None and not one.legends


def test_noise_study_passes_method_and_tolerances(monkeypatch):
    from fuzzybct import _cluster

    seen = []

    def fake(ex, runs, **kw):
        seen.extend(runs)
        return []

    monkeypatch.setattr(_cluster, "simulate_paths", fake)
    ns.noise_study("numerical", [0.1, 1.0], paths=2, method="trapezoidal", rtol=1e-4,
                   atol=1e-7, horizon=1.0, executor=object())
    assert [r["simulate"]["noise_scale"] for r in seen] == [0.1, 1.0]
    assert all(r["simulate"]["method"] == "trapezoidal" and r["simulate"]["rtol"] == 1e-4
               and r["simulate"]["atol"] == 1e-7 for r in seen)


def test_noise_study_reads_the_tree_and_whole_records_when_asked(monkeypatch):
    # the EM rows of docs/results/noise_numerical.md read the Brownian tree at 2^-17 s,
    # which does not divide 0.01 s: the default sampling is 0.01 s in whole steps
    from fuzzybct import _cluster

    seen = []
    monkeypatch.setattr(_cluster, "simulate_paths", lambda ex, runs, **kw: seen.extend(runs) or [])
    ns.noise_study("numerical", [0.3], paths=2, dt=2.0 ** -17, horizon=1.0, noise="tree",
                   executor=object())
    kw = seen[0]["simulate"]
    assert kw["noise"] == "tree"
    assert kw["record_every"] == 1310 * 2.0 ** -17          # floor(0.01 / 2^-17) steps
    seen.clear()
    ns.noise_study("numerical", [0.3], paths=2, horizon=1.0, executor=object())
    assert seen[0]["simulate"]["noise"] == "philox"  # the default: the kernel's own
    assert seen[0]["simulate"]["record_every"] == pytest.approx(0.01, rel=1e-12)
    seen.clear()
    ns.noise_study("numerical", [0.3], paths=2, horizon=1.0, noise="philox", executor=object())
    assert seen[0]["simulate"]["noise"] == "philox"
    with pytest.raises(ScenarioError, match="--noise = 'sobol'.*'pcg64', 'philox', 'tree'"):
        ns.noise_study("numerical", [0.3], noise="sobol", executor=object())


def test_tiny_noise_study_on_the_tree_reproduces_simulate():
    res = ns.noise_study("numerical", [0.3], paths=2, dt=2.0 ** -16, horizon=0.25,
                         noise="tree", record_every=2.0 ** -7)
    ref = simulate("numerical", paths=2, dt=2.0 ** -16, horizon=0.25, noise_scale=0.3,
                   noise="tree", record_every=2.0 ** -7, progress=False)
    np.testing.assert_array_equal(res[0].x.values, ref.x.values)
    assert res[0].attrs["noise"] == "tree"
    assert "Brownian tree" in ns._step_text(ns.noise_row(res[0]))


def test_parse_scales():
    assert ns.parse_scales("0.01, 0.1,1") == [0.01, 0.1, 1.0]
    for bad in ("", "a,b", "-1", "nan"):
        with pytest.raises(ScenarioError):
            ns.parse_scales(bad)


def test_tiny_noise_study(tmp_path):
    res = ns.noise_study("numerical", [0.01, 1.0], paths=2, dt=1e-5, horizon=0.9)
    rows = ns.noise_rows(res)
    assert [r.scale for r in rows] == [0.01, 1.0]
    assert all(r.dt == 1e-5 for r in rows)
    for r, ds in zip(rows, res):
        assert r.exited == int(np.isfinite(ds.funnel_exit_time.values).sum())
        assert r.diverged == int(np.isfinite(ds.diverged_time.values).sum())
        assert bool(r.flag) == (r.diverged > 0)
    assert rows[0].exited == rows[0].diverged == 0                  # noise 0.01 holds at 1e-5
    assert rows[0].zmax.n == 2 and rows[0].zmax.value < 0.05
    assert rows[1].exited + rows[1].diverged == 2                   # the printed noise does not
    md = ns.noise_markdown(rows, scenario="numerical")
    assert md.count("| 1e-05 |") == 2
    files = ns.write_noise(res, tmp_path)
    assert files["png"].is_file() and len(files["results"]) == 2
    assert "noise_scale" in files["csv"].read_text()


def test_cli_study_noise_refuses_bad_scales(capsys):
    rc = cli.main(["study", "noise", "numerical", "--scales", "0.1,x"])
    assert rc == 2
    assert capsys.readouterr().err.startswith("error: ")


def test_cli_study_noise_passes_the_tolerances(tmp_path, capsys):
    # the bad rtol reaches the scenario's check (one line naming the field), which it only
    # can if the flag is passed through to simulate
    rc = cli.main(["study", "noise", "numerical", "--scales", "0.1", "--method", "trapezoidal",
                   "--rtol", "-1", "--paths", "1", "--horizon", "0.1",
                   "--out", str(tmp_path / "n")])
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "simulation.rtol = -1" in err


def test_cli_study_topologies_refuses_unknown_example(tmp_path, capsys):
    rc = cli.main(["study", "topologies", "boats", "--out", str(tmp_path)])
    assert rc == 2
    assert "error: " in capsys.readouterr().err


def test_explicit_rows_of_the_stiff_study_read_the_references_trees():
    """The study's `sk_rock` rows run in the explicit kernel (`simulate(noise="tree")`); EM
    through that path and through the study's lane loop gives the same bits, so those
    rows are on the reference's Brownian paths."""
    from fuzzybct._kernel.loop_adaptive import simulate_lanes
    from fuzzybct._kernel.rng import path_keys
    from fuzzybct.studies.stiff_convergence import _explicit_run, _model

    sc = load_scenario("vehicles")
    m, x0 = _model(sc, 1.0)
    hz, dt = 2.0 ** -6, 2.0 ** -17
    a = simulate_lanes(m, path_keys(0, 3), x0, hz, "euler-maruyama", adaptive=False, dt=dt,
                       lanes=16)
    b = _explicit_run(sc, method="euler-maruyama", dt=dt, stages=0, paths=3, seed=0,
                      horizon=hz, noise_scale=1.0, lanes=16, boff=m.boff)
    rows = m.boff[:-1]
    assert np.all(np.isfinite(a["x"][rows]))
    np.testing.assert_array_equal(a["x"][rows], b["x"][rows])
    np.testing.assert_array_equal(a["status"], b["status"])
    c = _explicit_run(sc, method="sk-rock", dt=2.0 ** -13, stages=8, paths=3, seed=0,
                      horizon=hz, noise_scale=1.0, lanes=16, boff=m.boff)
    err = np.abs(c["x"][rows] - a["x"][rows]).max() / np.abs(a["x"][rows]).max()
    assert 0 < err < 1e-2


# --- the readings of the last step (fuzzybct.studies.last_step) -----------------------


def test_last_step_readings_set_the_controller_options():
    from fuzzybct.studies import last_step as lst

    for name, (step, kappa) in lst.READINGS.items():
        sc = lst.reading_scenario("numerical-antagonistic", name)
        assert {c.last_step for c in sc.controller} == {step}
        assert {c.last_step_kappa for c in sc.controller} == {kappa}
    g = lst.reading_scenario("numerical#25", "R6")       # a topology-study graph
    assert "candidate-25" in g.name and g.controller[0].last_step == "r6"
    with pytest.raises(ScenarioError):
        lst.reading_scenario("numerical", "M9")
    with pytest.raises(ScenarioError):
        lst.reading_scenario("numerical#100000", "M2")


def test_last_step_cell_on_a_short_horizon(tmp_path):
    """Two tolerances over 2^-5 s (noise off): both run to the horizon and agree; the
    markdown and the JSON round trip carry the cell."""
    from fuzzybct.studies import last_step as lst

    lines = []
    cells = lst.last_step_study(["numerical-antagonistic"], ["M2", "R6"], horizon=2.0 ** -5,
                                log=lines.append)
    assert [c.reading for c in cells] == ["M2", "R6"] and len(lines) == 4
    for c in cells:
        assert c.decided and len(c.runs) == 2
        assert [r.rtol for r in c.runs] == [1e-3, 1e-4]
        assert c.runs[-1].kinds == ["ran to the horizon"]
        assert math.isnan(c.runs[-1].z_after[0])         # the horizon ends before T_s
        assert 0 < c.runs[-1].z_peak[0] < 1
    md = lst.last_step_markdown(cells)
    assert "| `numerical-antagonistic` |" in md and "agree (0.001 / 0.0001" in md
    files = lst.write_last_step(cells, tmp_path, header="# t\n\n")
    back = lst.read_last_step(files["json"])
    assert [b.runs[-1].steps for b in back] == [c.runs[-1].steps for c in cells]
    with pytest.raises(ScenarioError):
        lst.last_step_cell("numerical", "M2", horizon=0.05)   # not on the 2^-17 s grid
