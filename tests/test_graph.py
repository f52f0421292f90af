"""Tests of fuzzybct.graph: Section II.A, Lemmas 1-2, Eqs. (11), (40)-(41)."""

from __future__ import annotations

import itertools
import pickle

import networkx as nx
import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fuzzybct.errors import ScenarioError
from fuzzybct.graph import (
    LEADER,
    SignedDigraph,
    random_balanced,
    ring_with_cuts,
)


# --------------------------------------------------------------------------
# independent oracles (do not use the code under test)
# --------------------------------------------------------------------------

def min_sv(g: SignedDigraph) -> float:
    A = np.asarray(g.adjacency)
    M = np.diag(np.abs(A).sum(axis=1)) - A + np.diag(np.abs(g.leader))
    return float(np.linalg.svd(M, compute_uv=False).min())


def gauge_ok(A, b, S) -> bool:
    """S_i S_m a_im >= 0 for all edges and S_i b_i >= 0 (Lemma 2)."""
    A = sp.csr_array(A).tocoo()
    S = np.asarray(S)
    return (set(np.unique(S)) <= {-1.0, 1.0}
            and bool(np.all(S[A.row] * S[A.col] * A.data >= 0))
            and bool(np.all(S * np.asarray(b) >= 0)))


def brute_force_balanced(A: np.ndarray, b: np.ndarray) -> bool:
    n = len(b)
    return any(gauge_ok(A, b, np.array(s, float))
               for s in itertools.product([-1.0, 1.0], repeat=n))


def cycle_sign(g: SignedDigraph, cycle: list) -> float:
    """Product of edge signs along `cycle`, checking that it is a cycle."""
    A = g.adjacency_sparse()
    b = g.leader
    assert len(cycle) >= 2
    assert len(set(map(str, cycle))) == len(cycle), "nodes repeat"

    def a(i, m):
        return float(A[i, m])

    if len(cycle) == 2 and LEADER not in cycle:
        u, v = cycle
        assert a(u, v) != 0 and a(v, u) != 0
        return float(np.sign(a(u, v)) * np.sign(a(v, u)))
    prod = 1.0
    for u, v in zip(cycle, cycle[1:] + cycle[:1]):
        if LEADER in (u, v):
            f = v if u == LEADER else u
            assert b[f] != 0, f"no leader edge to {f}"
            prod *= np.sign(b[f])
        else:
            signs = {np.sign(a(u, v)), np.sign(a(v, u))} - {0.0}
            assert len(signs) == 1, f"pair {u},{v}: signs {signs}"
            prod *= signs.pop()
    return prod


def certify(g: SignedDigraph) -> None:
    """Either the gauge is valid or the frustrated cycle is negative."""
    if g.is_structurally_balanced:
        assert g.frustrated_cycle() is None
        assert gauge_ok(g.adjacency_sparse(), g.leader, g.gauge)
    else:
        cyc = g.frustrated_cycle()
        assert cycle_sign(g, cyc) < 0
        with pytest.raises(ScenarioError, match="structural balance"):
            g.validate()
        with pytest.raises(ScenarioError, match="frustrated cycle"):
            g.gauge


def paper_numerical():
    A = np.zeros((4, 4))
    A[2, 3] = A[3, 2] = 1.0
    return A, np.array([1.0, -1.0, 1.0, 1.0])


# --------------------------------------------------------------------------
# the paper's reconstructions (DESIGN R13)
# --------------------------------------------------------------------------

def test_numerical_reconstruction():
    A, b = paper_numerical()
    g = SignedDigraph(A, b).validate()
    assert g.is_structurally_balanced and g.has_leader_spanning_tree
    assert g.partition == ([0, 2, 3], [1])
    np.testing.assert_array_equal(g.gauge, [1, -1, 1, 1])
    assert abs(g.hbar - 1.0) < 1e-12
    assert abs(g.bound(0.05) - 0.1) < 1e-12
    np.testing.assert_array_equal(g.q, [1, 1, 2, 2])
    np.testing.assert_array_equal(g.laplacian, np.diag([0, 0, 1, 1]) - A)
    np.testing.assert_array_equal(g.leader_matrix, np.eye(4))
    eig = np.sort(np.linalg.eigvals(g.laplacian + g.leader_matrix).real)
    np.testing.assert_allclose(eig, [1, 1, 1, 3], atol=1e-12)


def test_vehicles_leader_only():
    g = SignedDigraph(np.zeros((4, 4)), [2, -2, 2, 2]).validate()
    assert g.partition == ([0, 2, 3], [1])
    assert abs(g.hbar - 2.0) < 1e-12
    assert abs(g.bound(0.05) - 0.05) < 1e-12
    assert g.num_edges == 0


def test_numerical_antagonistic():
    A, b = paper_numerical()
    A[0, 1] = A[1, 0] = -1.0
    g = SignedDigraph(A, b).validate()
    assert g.is_structurally_balanced
    assert g.partition == ([0, 2, 3], [1])
    L = np.diag(np.abs(A).sum(axis=1)) - A
    ref = np.linalg.svd(L + np.diag(np.abs(b)), compute_uv=False).min()
    assert abs(g.hbar - ref) < 1e-12
    assert abs(g.min_singular_value("sparse") - ref) < 1e-10
    np.testing.assert_array_equal(g.q, [2, 2, 2, 2])


# --------------------------------------------------------------------------
# Assumption 1 violations and refusals
# --------------------------------------------------------------------------

def test_unbalanced_triangle():
    A = np.zeros((3, 3))
    A[1, 0] = 1.0    # 1 -> 2
    A[2, 1] = 1.0    # 2 -> 3
    A[0, 2] = -1.0   # 3 -> 1 antagonistic: odd cycle
    g = SignedDigraph(A, [1.0, 0.0, 0.0])
    assert g.has_leader_spanning_tree
    assert not g.is_structurally_balanced
    cyc = g.frustrated_cycle()
    assert sorted(cyc) == [0, 1, 2]
    assert cycle_sign(g, cyc) < 0
    with pytest.raises(ScenarioError, match="structural balance") as err:
        g.validate()
    assert "1 -> 2 -> 3 -> 1" in str(err.value)
    assert "odd number of antagonistic edges" in str(err.value)
    with pytest.raises(ScenarioError):
        g.partition


def test_unbalanced_through_leader_and_two_cycle():
    # leader -> 1 (+), leader -> 2 (+), 1 -> 2 (-): odd cycle through leader
    g = SignedDigraph([[0, 0], [-1, 0]], [1, 1])
    assert g.frustrated_cycle() == [LEADER, 0, 1]
    assert cycle_sign(g, g.frustrated_cycle()) < 0
    with pytest.raises(ScenarioError, match="leader -> 1 -> 2 -> leader"):
        g.validate()
    # a_12 = 1, a_21 = -1: a frustrated 2-cycle
    g = SignedDigraph([[0, 1], [-1, 0]], [1, 0])
    assert g.frustrated_cycle() == [0, 1]
    assert cycle_sign(g, [0, 1]) < 0


def test_no_spanning_tree():
    A = np.zeros((4, 4))
    A[2, 0] = 1.0          # 1 -> 3 ; agents 2 and 4 unreachable
    A[1, 3] = -1.0         # 4 -> 2, but 4 is not reached
    g = SignedDigraph(A, [1, 0, 0, 0])
    assert not g.has_leader_spanning_tree
    assert g.unreachable_followers() == [1, 3]
    with pytest.raises(ScenarioError) as err:
        g.validate()
    msg = str(err.value)
    assert "Assumption 1 (spanning tree rooted at the leader)" in msg
    assert "followers [2, 4] (1-based) are not reachable from the leader" in msg
    assert "structural balance" not in msg
    # balanced still: component {2, 4} not linked to the leader: agent 2 +1
    np.testing.assert_array_equal(g.gauge, [1, 1, 1, -1])
    # direction matters: reversing 1 -> 3 into 3 -> 1 leaves 3 unreachable
    g2 = SignedDigraph(A.T, [1, 0, 0, 0])
    assert g2.unreachable_followers() == [1, 2, 3]
    # agent 4 hears nobody: row 4 of L + B is zero, Lemma 1 fails
    assert g.hbar < 1e-12
    with pytest.raises(ScenarioError, match="singular"):
        g.bound(0.05)


def test_both_violations_are_named():
    A = np.zeros((4, 4))
    A[1, 0] = 1.0
    A[2, 1] = 1.0
    A[0, 2] = -1.0
    g = SignedDigraph(A, [1, 0, 0, 0])
    with pytest.raises(ScenarioError) as err:
        g.validate()
    assert "followers [4] (1-based)" in str(err.value)
    assert "structural balance" in str(err.value)


def test_self_loop_refused():
    A = np.zeros((4, 4))
    A[2, 2] = 1.0
    with pytest.raises(ScenarioError) as err:
        SignedDigraph(A, [1, 1, 1, 1])
    assert "self-loop a_33 = 1.0" in str(err.value)
    assert "no self-loops" in str(err.value)
    assert err.value.field == "graph.adjacency"
    with pytest.raises(ScenarioError, match="self-loop"):
        SignedDigraph.from_edges(3, [(1, 1, 2.0)], [1, 0, 0])
    with pytest.raises(ScenarioError, match="self-loop"):
        SignedDigraph(sp.csr_array(A), [1, 1, 1, 1])


def test_shape_and_finite_refusals():
    with pytest.raises(ScenarioError, match="square") as err:
        SignedDigraph(np.zeros((3, 4)), [1, 1, 1])
    assert err.value.field == "graph.adjacency"
    with pytest.raises(ScenarioError, match="square"):
        SignedDigraph(np.zeros(3), [1, 1, 1])
    with pytest.raises(ScenarioError, match=r"shape \(3,\)") as err:
        SignedDigraph(np.zeros((3, 3)), [1, 1])
    assert err.value.field == "graph.leader"
    A = np.zeros((3, 3))
    A[0, 1] = np.nan
    with pytest.raises(ScenarioError) as err:
        SignedDigraph(A, [1, 1, 1])
    assert "non-finite weight a_12 = nan" in str(err.value)
    assert err.value.field == "graph.adjacency"
    A[0, 1] = np.inf
    with pytest.raises(ScenarioError, match="non-finite"):
        SignedDigraph(sp.coo_array(A), [1, 1, 1])
    with pytest.raises(ScenarioError, match="b_2 = nan") as err:
        SignedDigraph(np.zeros((3, 3)), [1, np.nan, 1])
    assert err.value.field == "graph.leader"
    with pytest.raises(ScenarioError, match="at least one follower"):
        SignedDigraph(np.zeros((0, 0)), [])
    with pytest.raises(ScenarioError, match="real"):
        SignedDigraph(np.array([[0, 1j], [0, 0]]), [1, 1])


def test_from_edges_refusals():
    with pytest.raises(ScenarioError, match="more than once"):
        SignedDigraph.from_edges(3, [(0, 1, 1.0), (0, 1, 2.0)], [1, 1, 1])
    with pytest.raises(ScenarioError, match="weight 0"):
        SignedDigraph.from_edges(3, [(0, 1, 0.0)], [1, 1, 1])
    with pytest.raises(ScenarioError, match="0-based follower indices"):
        SignedDigraph.from_edges(3, [(0, 3, 1.0)], [1, 1, 1])
    with pytest.raises(ScenarioError, match="triples"):
        SignedDigraph.from_edges(3, [(0, 1)], [1, 1, 1])


def test_bound_refusals():
    g = SignedDigraph(np.zeros((2, 2)), [1, 0])   # L + B singular
    assert g.hbar == 0.0
    assert g.min_singular_value("sparse") == 0.0
    with pytest.raises(ScenarioError, match="singular"):
        g.bound(0.05)
    A, b = paper_numerical()
    with pytest.raises(ScenarioError, match="sigma_inf"):
        SignedDigraph(A, b).bound(0.0)


# --------------------------------------------------------------------------
# data access, immutability
# --------------------------------------------------------------------------

def test_accessors_and_immutability():
    A, b = paper_numerical()
    A[0, 1] = A[1, 0] = -1.0
    g = SignedDigraph(A, b)
    A[0, 0] = 5.0                       # the graph holds its own copy
    b[0] = 9.0
    assert g.adjacency[0, 0] == 0 and g.leader[0] == 1
    idx, w = g.neighbors(2)
    np.testing.assert_array_equal(idx, [3])
    np.testing.assert_array_equal(w, [1.0])
    idx, w = g.neighbors(1)
    np.testing.assert_array_equal(idx, [0])
    np.testing.assert_array_equal(w, [-1.0])
    with pytest.raises(IndexError):
        g.neighbors(4)
    indptr, indices, weights = g.csr()
    assert (indptr.dtype, indices.dtype, weights.dtype) == (
        np.int64, np.int64, np.float64)
    np.testing.assert_array_equal(indptr, [0, 1, 2, 3, 4])
    dense = np.zeros((4, 4))
    for i in range(4):
        dense[i, indices[indptr[i]:indptr[i + 1]]] = weights[indptr[i]:indptr[i + 1]]
    np.testing.assert_array_equal(dense, g.adjacency)
    for arr in (g.adjacency, g.leader, g.laplacian, g.leader_matrix, g.q,
                g.gauge, indptr, indices, weights):
        assert not arr.flags.writeable
        with pytest.raises(ValueError):
            arr[0] = 1
    with pytest.raises(AttributeError):
        g.n = 3
    with pytest.raises(AttributeError):
        g.leader = np.zeros(4)
    assert repr(g) == "SignedDigraph(n=4, edges=4, leader_links=4)"
    h = pickle.loads(pickle.dumps(g))
    np.testing.assert_array_equal(h.adjacency, g.adjacency)
    np.testing.assert_array_equal(h.leader, g.leader)
    assert not h.leader.flags.writeable


def test_constructors_agree():
    A, b = paper_numerical()
    A[0, 1] = A[1, 0] = -1.0
    A[1, 2] = 0.5
    direct = SignedDigraph(A, b)
    edges = [(i, m, A[i, m]) for i, m in zip(*np.nonzero(A))]
    via_edges = SignedDigraph.from_edges(4, edges, b)
    via_dict = SignedDigraph.from_edges(4, edges, dict(enumerate(b)))
    via_sparse = SignedDigraph(sp.coo_array(A), b)
    G = nx.DiGraph()
    G.add_nodes_from(range(4))
    for i, m, w in edges:
        G.add_edge(m, i, weight=w)          # m -> i means a_im
    G.add_node(LEADER)
    for i, w in enumerate(b):
        G.add_edge(LEADER, i, weight=w)
    via_nx = SignedDigraph.from_networkx(G)
    G2 = G.copy()
    G2.remove_node(LEADER)
    via_nx_arg = SignedDigraph.from_networkx(G2, leader=b)
    for g in (via_edges, via_dict, via_sparse, via_nx, via_nx_arg):
        np.testing.assert_array_equal(g.adjacency, direct.adjacency)
        np.testing.assert_array_equal(g.leader, direct.leader)
        np.testing.assert_array_equal(g.laplacian, direct.laplacian)
        np.testing.assert_array_equal(g.q, direct.q)
    assert direct.adjacency[1, 2] == 0.5 and direct.adjacency[2, 1] == 0


def test_from_networkx_labels_and_refusals():
    G = nx.DiGraph()
    G.add_edge("c", "a", weight=-2.0)       # a receives from c: a_13 = -2
    G.add_edge("a", "b")                    # default weight 1: a_21 = 1
    g = SignedDigraph.from_networkx(G, leader={"a": 1.0})
    expected = np.zeros((3, 3))
    expected[0, 2] = -2.0
    expected[1, 0] = 1.0
    np.testing.assert_array_equal(g.adjacency, expected)
    np.testing.assert_array_equal(g.leader, [1, 0, 0])
    assert g.partition == ([0, 1], [2])
    G.add_edge(LEADER, "a", weight=1.0)
    with pytest.raises(ScenarioError, match="given twice"):
        SignedDigraph.from_networkx(G, leader={"a": 1.0})
    G.add_edge("b", LEADER, weight=1.0)
    with pytest.raises(ScenarioError, match="only transmits"):
        SignedDigraph.from_networkx(G)
    with pytest.raises(ScenarioError, match="DiGraph"):
        SignedDigraph.from_networkx(nx.Graph([(0, 1)]))


def test_ring_with_cuts():
    g = ring_with_cuts(6, cuts=[1, 4]).validate()
    assert g.partition == ([0, 1, 5], [2, 3, 4])
    assert g.num_edges == 6
    assert g.adjacency[2, 1] == -1 and g.adjacency[5, 4] == -1
    assert g.adjacency[1, 0] == 1
    g2 = ring_with_cuts(5, cuts=[0, 4], leaders=(0, 2), leader_weight=2.0,
                        bidirectional=True).validate()
    assert g2.num_edges == 10
    assert g2.partition == ([0], [1, 2, 3, 4])
    np.testing.assert_array_equal(g2.leader, [2, 0, -2, 0, 0])
    with pytest.raises(ScenarioError, match="even number of cuts"):
        ring_with_cuts(6, cuts=[1])


def test_random_balanced_properties():
    g = random_balanced(500, 4.0, seed=3, leader_fraction=0.1)
    h = random_balanced(500, 4.0, seed=3, leader_fraction=0.1)
    np.testing.assert_array_equal(g.adjacency, h.adjacency)
    g.validate()
    assert gauge_ok(g.adjacency, g.leader, g.gauge)
    assert np.count_nonzero(g.leader) == 50
    assert 3.5 < g.num_edges / g.n <= 4.0
    assert np.all(np.diag(g.adjacency) == 0)


def test_sparse_hbar_matches_dense():
    g = random_balanced(300, 3.0, seed=11, leader_fraction=0.05)
    dense = g.min_singular_value("dense")
    assert dense == pytest.approx(min_sv(g), rel=1e-12)
    assert g.min_singular_value("sparse") == pytest.approx(dense, rel=1e-8)
    assert g.hbar == dense


def test_large_sparse_graph_without_dense_matrices():
    g = random_balanced(100_000, 4.0, seed=0, leader_fraction=0.01)
    assert g.has_leader_spanning_tree
    S = g.gauge
    assert gauge_ok(g.adjacency_sparse(), g.leader, S)
    assert "adjacency" not in g.__dict__ and "laplacian" not in g.__dict__
    q = g.q
    assert q.shape == (100_000,) and np.all(q > 0)
    # one antagonistic flip of a random off-tree edge: certificate either way
    A = g.adjacency_sparse().tocoo()
    k = 12345
    data = A.data.copy()
    data[k] = -data[k]
    flipped = SignedDigraph(sp.coo_array((data, (A.row, A.col)), shape=A.shape),
                            g.leader)
    certify(flipped)
    assert "adjacency" not in flipped.__dict__


# --------------------------------------------------------------------------
# property-based: random balanced digraphs built here, independently
# --------------------------------------------------------------------------

@st.composite
def balanced_graphs(draw, max_n=7):
    n = draw(st.integers(1, max_n))
    S = np.array(draw(st.lists(st.sampled_from([-1.0, 1.0]), min_size=n,
                               max_size=n)))
    order = draw(st.permutations(range(n)))
    n_lead = draw(st.integers(1, n))
    weight = st.floats(0.1, 3.0)
    b = np.zeros(n)
    for i in order[:n_lead]:
        b[i] = S[i] * draw(weight)
    A = np.zeros((n, n))
    for p in range(n_lead, n):            # arborescence rooted at the leader
        parent = order[draw(st.integers(0, p - 1))]
        A[order[p], parent] = S[order[p]] * S[parent] * draw(weight)
    if n >= 2:
        pairs = st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)).filter(
            lambda t: t[0] != t[1])
        for i, m in draw(st.lists(pairs, max_size=2 * n)):
            A[i, m] = S[i] * S[m] * draw(weight)
    return A, b, S


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(balanced_graphs())
def test_balanced_random_graphs(data):
    A, b, S = data
    g = SignedDigraph(A, b)
    g.validate()
    assert g.is_structurally_balanced and g.has_leader_spanning_tree
    # connected through the leader, so the gauge is unique and is S
    np.testing.assert_array_equal(g.gauge, S)
    assert np.all(np.diag(S) @ A @ np.diag(S) >= 0)
    assert np.all(S * b >= 0)
    assert g.partition == (np.flatnonzero(S > 0).tolist(),
                           np.flatnonzero(S < 0).tolist())
    ref = min_sv(g)
    assert ref > 1e-12                       # Lemma 1: L + B nonsingular
    assert g.hbar > 0
    assert g.hbar == pytest.approx(ref, rel=1e-10, abs=1e-14)
    assert g.min_singular_value("sparse") == pytest.approx(ref, rel=1e-7)
    np.testing.assert_allclose(g.q, np.abs(A).sum(axis=1) + np.abs(b))
    assert g.bound(0.05) == pytest.approx(0.05 * np.sqrt(len(b)) / ref,
                                          rel=1e-9)


@settings(max_examples=200, deadline=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(balanced_graphs(), st.data())
def test_sign_flips_detected(data, more):
    A, b, S = data
    A, b = A.copy(), b.copy()
    entries = [("a", i, m) for i, m in zip(*np.nonzero(A))] + \
              [("b", i, None) for i in np.flatnonzero(b)]
    n_flips = more.draw(st.integers(1, 3))
    for _ in range(n_flips):
        kind, i, m = more.draw(st.sampled_from(entries))
        if kind == "a":
            A[i, m] = -A[i, m]
        else:
            b[i] = -b[i]
    g = SignedDigraph(A, b)
    assert g.is_structurally_balanced == brute_force_balanced(A, b)
    certify(g)
