"""Signed communication digraphs: Section II.A of the paper.

A :class:`SignedDigraph` holds the follower-to-follower weights
``A = [a_im]`` and the leader weights ``b = [b_i]`` of the paper's signed
digraph and derives from them everything the controller and the analysis
need: the Laplacian ``L = D - A`` and ``B = diag(|b_i|)``, the coefficients
``q_i`` of the consensus error (Eq. (11)), the gauge ``S`` of Lemma 2 and the
partition ``{V1, V2}`` of Definition 1, the checks of Assumption 1, and the
minimum singular value ``hbar(L + B)`` of Eqs. (40)-(41).

Conventions
-----------
* **Direction.** ``a_im`` (``adjacency[i, m]``) is the weight with which
  follower ``i`` *receives* information from follower ``m``; it is the edge
  ``(v_m, v_i)``, i.e. ``m -> i``.  ``a_im > 0`` is cooperative, ``a_im < 0``
  antagonistic, ``a_im = 0`` means no edge.  ``b_i`` (``leader[i]``) is the
  signed weight of the edge ``leader -> i``.  The paper's digraph has no
  self-loops, so ``a_ii = 0`` is enforced.
* **Indices.** The Python API is 0-based: follower ``i`` is row ``i``.
  Error messages speak the paper's language and use 1-based agent numbers
  ("agent 2" is row 1); they say so where it could be ambiguous.
* **Storage.** The weights are held as a canonical ``scipy.sparse`` CSR
  matrix, so that graphs with 10^5 sparse-linked agents are cheap.  Dense
  matrices (``adjacency``, ``laplacian``) are built lazily, only when asked
  for.  Validation, the gauge, the spanning-tree test and ``q`` never build
  a dense ``N x N`` matrix.
* **Immutability.** A graph is frozen after construction; every array it
  returns is read-only (``writeable=False``).

Every refusal of a bad graph raises :class:`fuzzybct.errors.ScenarioError`.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from functools import cached_property
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph
from scipy.sparse import linalg as spla

from fuzzybct.errors import ScenarioError

__all__ = [
    "LEADER",
    "SignedDigraph",
    "consensus_error",
    "ring_with_cuts",
    "random_balanced",
]

#: Label of the leader in frustrated cycles and in :meth:`from_networkx`.
LEADER = "leader"

#: Above this many followers :attr:`SignedDigraph.hbar` uses the sparse path.
DENSE_SVD_MAX_N = 2000

_LIST_SHOWN = 10  # how many agents an error message lists before "..."


# --------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------

def _readonly(array: np.ndarray) -> np.ndarray:
    array = np.ascontiguousarray(array)
    array.setflags(write=False)
    return array


def _a_name(i: int, m: int) -> str:
    """Paper notation of the weight a_im, with 1-based agent numbers."""
    i1, m1 = i + 1, m + 1
    if i1 < 10 and m1 < 10:
        return f"a_{i1}{m1}"
    return f"a_({i1},{m1})"


def _agent_list(indices: Iterable[int]) -> str:
    """``[2, 4]`` (1-based), cut short for long lists."""
    items = [int(k) + 1 for k in indices]
    if len(items) <= _LIST_SHOWN:
        return "[" + ", ".join(map(str, items)) + "]"
    shown = ", ".join(map(str, items[:_LIST_SHOWN]))
    return f"[{shown}, ... ({len(items)} in all)]"


def _cycle_text(cycle: list) -> str:
    """``1 -> 2 -> 3 -> 1`` (1-based agents, ``leader``), cut short if long."""
    names = [LEADER if c == LEADER else str(int(c) + 1) for c in cycle]
    names.append(names[0])
    if len(names) > 14:
        names = names[:8] + [f"... ({len(cycle)} agents) ..."] + names[-3:]
    return " -> ".join(names)


def _as_float_sparse(adjacency: Any) -> sp.csr_array:
    """Convert an array-like or a scipy.sparse matrix to a float CSR array."""
    if sp.issparse(adjacency):
        if adjacency.ndim != 2:
            raise ScenarioError(
                "adjacency must be a square N x N matrix",
                field="graph.adjacency", value=adjacency.shape)
        dtype = adjacency.dtype
        if np.issubdtype(dtype, np.complexfloating) or not (
                np.issubdtype(dtype, np.number) or dtype == bool):
            raise ScenarioError(
                f"adjacency weights must be real numbers, got dtype "
                f"{adjacency.dtype}", field="graph.adjacency")
        matrix = sp.csr_array(adjacency, dtype=np.float64, copy=True)
    else:
        try:
            dense = np.asarray(adjacency)
            if np.iscomplexobj(dense):
                raise TypeError("complex")
            dense = dense.astype(np.float64, copy=False)
        except (TypeError, ValueError) as exc:
            raise ScenarioError(
                f"adjacency must be a real numeric N x N matrix ({exc})",
                field="graph.adjacency") from None
        if dense.ndim != 2:
            raise ScenarioError(
                f"adjacency must be a square N x N matrix, got a "
                f"{dense.ndim}-D array", field="graph.adjacency",
                value=dense.shape)
        matrix = sp.csr_array(dense)
    return matrix


def _as_leader(leader: Any, n: int, field: str = "graph.leader") -> np.ndarray:
    """Convert b (array-like, or mapping {0-based index: weight}) to (n,)."""
    if isinstance(leader, Mapping):
        b = np.zeros(n)
        for key, weight in leader.items():
            if isinstance(key, bool) or not isinstance(key, (int, np.integer)) \
                    or not 0 <= int(key) < n:
                raise ScenarioError(
                    f"leader keys must be 0-based follower indices 0..{n - 1}",
                    field=field, value=key)
            b[int(key)] = _finite_float(weight, field)
        return b
    try:
        arr = np.asarray(leader)
        if np.iscomplexobj(arr):
            raise TypeError("complex")
        b = arr.astype(np.float64, copy=False)
    except (TypeError, ValueError) as exc:
        raise ScenarioError(
            f"leader weights b must be a real numeric vector ({exc})",
            field=field) from None
    if b.ndim != 1 or b.shape[0] != n:
        raise ScenarioError(
            f"leader weights b must have shape ({n},), one per follower, "
            f"got shape {b.shape}", field=field, value=b.shape)
    bad = np.flatnonzero(~np.isfinite(b))
    if bad.size:
        k = int(bad[0])
        raise ScenarioError(
            f"non-finite leader weight b_{k + 1} = {b[k]} (agent {k + 1}, "
            f"1-based); weights must be finite", field=field,
            value=float(b[k]))
    return b.copy()


def _finite_float(value: Any, field: str) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ScenarioError("weight must be a real number", field=field,
                            value=value) from None
    if not np.isfinite(out):
        raise ScenarioError("weight must be finite", field=field, value=out)
    return out


# --------------------------------------------------------------------------
# the graph
# --------------------------------------------------------------------------

class SignedDigraph:
    """Signed digraph of N followers and one leader (Section II.A).

    Parameters
    ----------
    adjacency : array_like or scipy.sparse matrix, shape (N, N)
        Signed weights ``adjacency[i, m] = a_im``: follower ``i`` receives
        from follower ``m`` (edge ``m -> i``).  Zero means no edge.  The
        diagonal must be zero (no self-loops).  Explicit zeros and, for
        sparse input, duplicate entries (summed) are canonicalised.
    leader : array_like, shape (N,), or mapping
        Signed leader weights ``b_i`` (edge ``leader -> i``; zero means no
        edge).  A mapping ``{i: b_i}`` with 0-based keys is also accepted.

    Raises
    ------
    ScenarioError
        ``field="graph.adjacency"`` if the adjacency is not a real square
        matrix with at least one row, holds NaN/inf, or has a self-loop;
        ``field="graph.leader"`` if ``leader`` does not have one finite
        weight per follower.  Assumption 1 is *not* checked here: call
        :meth:`validate`.

    Notes
    -----
    The object is immutable; all returned arrays are read-only.  The
    assumption checks (:meth:`validate`, :attr:`gauge`,
    :attr:`has_leader_spanning_tree`) work on the sparse structure by graph
    search and scale to N = 10^5 agents.

    Examples
    --------
    The paper's numerical example (reconstruction ``numerical``, DESIGN
    R13): b = [1, -1, 1, 1] and a_34 = a_43 = 1.

    >>> A = np.zeros((4, 4)); A[2, 3] = A[3, 2] = 1.0
    >>> g = SignedDigraph(A, [1, -1, 1, 1])
    >>> g.partition
    ([0, 2, 3], [1])
    >>> round(g.hbar, 12), round(g.bound(0.05), 12)
    (1.0, 0.1)
    """

    def __init__(self, adjacency: Any, leader: Any):
        matrix = _as_float_sparse(adjacency)
        rows, cols = matrix.shape
        if rows != cols:
            raise ScenarioError(
                f"adjacency must be square (N x N), got shape {rows} x {cols}",
                field="graph.adjacency", value=(rows, cols))
        if rows == 0:
            raise ScenarioError("the graph needs at least one follower (N >= 1)",
                                field="graph.adjacency", value=(0, 0))
        n = rows
        matrix.sum_duplicates()
        if not np.isfinite(matrix.data).all():
            coo = matrix.tocoo()
            bad = ~np.isfinite(coo.data)
            rows_bad, cols_bad = coo.row[bad], coo.col[bad]
            first = np.lexsort((cols_bad, rows_bad))[0]
            i, m = int(rows_bad[first]), int(cols_bad[first])
            w = float(coo.data[bad][first])
            raise ScenarioError(
                f"non-finite weight {_a_name(i, m)} = {w} (agent {i + 1} "
                f"receives from agent {m + 1}, 1-based); weights must be "
                f"finite ({int(bad.sum())} non-finite in all)",
                field="graph.adjacency", value=w)
        matrix.eliminate_zeros()
        diag = matrix.diagonal()
        loops = np.flatnonzero(diag != 0)
        if loops.size:
            k = int(loops[0])
            more = f"; {loops.size} self-loops in all" if loops.size > 1 else ""
            raise ScenarioError(
                f"self-loop {_a_name(k, k)} = {float(diag[k])} on agent "
                f"{k + 1} (1-based) (the paper's digraph has no self-loops"
                f"{more})", field="graph.adjacency", value=float(diag[k]))
        matrix.sort_indices()
        matrix.indptr = matrix.indptr.astype(np.int64, copy=False)
        matrix.indices = matrix.indices.astype(np.int64, copy=False)
        b = _as_leader(leader, n)

        d = self.__dict__
        d["_n"] = n
        d["_A"] = matrix
        d["_indptr"] = _readonly(matrix.indptr)
        d["_indices"] = _readonly(matrix.indices)
        d["_weights"] = _readonly(matrix.data)
        d["_b"] = _readonly(b)

    # -- immutability ------------------------------------------------------

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError(f"SignedDigraph is immutable (cannot set {name!r})")

    def __delattr__(self, name: str) -> None:
        raise AttributeError(f"SignedDigraph is immutable (cannot delete {name!r})")

    def __reduce__(self):
        return (SignedDigraph, (self._A, np.array(self._b)))

    def __repr__(self) -> str:
        return (f"SignedDigraph(n={self._n}, edges={self.num_edges}, "
                f"leader_links={int(np.count_nonzero(self._b))})")

    # -- constructors ------------------------------------------------------

    @classmethod
    def from_edges(cls, n: int, edges: Iterable, leader: Any) -> "SignedDigraph":
        """Build a graph from a list of weighted edges.

        Parameters
        ----------
        n : int
            Number of followers N (>= 1).
        edges : iterable of (i, m, weight) or array_like, shape (K, 3)
            0-based triples meaning ``a_im = weight``: follower ``i``
            receives from follower ``m`` (edge ``m -> i``).  Each ordered
            pair at most once; weights nonzero and finite.
        leader : array_like, shape (n,), or mapping
            Leader weights ``b_i`` (or ``{i: b_i}``, 0-based).

        Returns
        -------
        SignedDigraph

        Raises
        ------
        ScenarioError
            ``field="graph.edges"`` for malformed triples, indices out of
            range, duplicate pairs or zero weights; otherwise as the
            constructor.
        """
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ScenarioError("the number of followers must be an integer >= 1",
                                field="graph.n", value=n)
        n = int(n)
        if not isinstance(edges, np.ndarray):
            edges = [tuple(e) for e in edges]
        try:
            arr = np.asarray(edges, dtype=np.float64)
        except (TypeError, ValueError):
            if any(len(e) != 3 for e in edges):
                raise ScenarioError("edges must be (i, m, weight) triples",
                                    field="graph.edges") from None
            arr = np.array([list(e) for e in edges], dtype=object)
            if arr.ndim != 2 or arr.shape[1] != 3:
                raise ScenarioError("edges must be (i, m, weight) triples",
                                    field="graph.edges") from None
            try:
                arr = arr.astype(np.float64)
            except (TypeError, ValueError):
                raise ScenarioError("edges must be numeric (i, m, weight) triples",
                                    field="graph.edges") from None
        if arr.size == 0:
            arr = arr.reshape(0, 3)
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise ScenarioError(
                f"edges must be (i, m, weight) triples, got an array of shape "
                f"{arr.shape}", field="graph.edges", value=arr.shape)
        idx = arr[:, :2]
        bad = ~np.isfinite(idx).all(axis=1) | (idx != np.round(idx)).any(axis=1) \
            | (idx < 0).any(axis=1) | (idx >= n).any(axis=1)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise ScenarioError(
                f"edge {k} has endpoints {tuple(arr[k, :2])}; they must be "
                f"0-based follower indices 0..{n - 1}",
                field="graph.edges", value=tuple(arr[k]))
        i = idx[:, 0].astype(np.int64)
        m = idx[:, 1].astype(np.int64)
        w = arr[:, 2]
        nonfinite = ~np.isfinite(w)
        if nonfinite.any():
            k = int(np.flatnonzero(nonfinite)[0])
            raise ScenarioError(
                f"non-finite weight {_a_name(int(i[k]), int(m[k]))} = {w[k]} "
                f"(agent {i[k] + 1} receives from agent {m[k] + 1}, 1-based); "
                f"weights must be finite", field="graph.edges", value=float(w[k]))
        zero = w == 0
        if zero.any():
            k = int(np.flatnonzero(zero)[0])
            raise ScenarioError(
                f"edge {_a_name(int(i[k]), int(m[k]))} (agent {i[k] + 1} receives "
                f"from agent {m[k] + 1}, 1-based) has weight 0; a_im = 0 means "
                f"no edge, leave it out", field="graph.edges", value=tuple(arr[k]))
        key = i * n + m
        uniq, counts = np.unique(key, return_counts=True)
        if (counts > 1).any():
            dup = int(uniq[np.flatnonzero(counts > 1)[0]])
            di, dm = divmod(dup, n)
            raise ScenarioError(
                f"edge {_a_name(di, dm)} (agent {di + 1} receives from agent "
                f"{dm + 1}, 1-based) is given more than once",
                field="graph.edges", value=(di, dm))
        matrix = sp.csr_array((w, (i, m)), shape=(n, n))
        return cls(matrix, leader)

    @classmethod
    def from_networkx(cls, G: Any, leader: Any = None) -> "SignedDigraph":
        """Build a graph from a :class:`networkx.DiGraph`.

        Information flows along the edge direction: an edge ``(m, i)`` with
        attribute ``weight`` means ``m -> i``, i.e. ``a_im = weight``
        (networkx's default weight 1.0 applies when the attribute is
        missing).  Follower nodes are numbered in sorted order of their
        labels, so nodes ``0..N-1`` keep their numbers.

        The leader weights come either from a node named ``"leader"`` (its
        out-edges ``leader -> i`` give ``b_i = weight``) or from the
        ``leader`` argument, not both.

        Parameters
        ----------
        G : networkx.DiGraph
            Directed, not a multigraph; labels of follower nodes sortable.
            Edges into the ``"leader"`` node are refused (the leader only
            transmits).
        leader : mapping or array_like, optional
            ``{node label: b_i}`` or a vector of length N in sorted label
            order.  Default: taken from the ``"leader"`` node, else zeros
            (which :meth:`validate` will refuse).

        Returns
        -------
        SignedDigraph

        Raises
        ------
        ScenarioError
            ``field="graph"`` for an undirected or multi graph, unsortable
            labels, edges into the leader, zero weights or a leader given
            twice; otherwise as the constructor.
        """
        if not G.is_directed() or G.is_multigraph():
            raise ScenarioError(
                "from_networkx needs a networkx.DiGraph (directed, no parallel "
                "edges); for an undirected graph pass G.to_directed()",
                field="graph", value=type(G).__name__)
        has_leader_node = LEADER in G
        labels = [v for v in G.nodes if not (has_leader_node and v == LEADER)]
        try:
            labels = sorted(labels)
        except TypeError:
            raise ScenarioError(
                "follower node labels must be sortable (all integers or all "
                "strings)", field="graph.nodes") from None
        n = len(labels)
        if n == 0:
            raise ScenarioError("the graph needs at least one follower (N >= 1)",
                                field="graph.nodes", value=0)
        index = {v: k for k, v in enumerate(labels)}
        rows, cols, data = [], [], []
        b = np.zeros(n)
        for u, v, attrs in G.edges(data=True):
            w = _finite_float(attrs.get("weight", 1.0), "graph.edges")
            if has_leader_node and v == LEADER:
                raise ScenarioError(
                    f"edge {u!r} -> leader: the leader only transmits "
                    "information, it receives none", field="graph.edges",
                    value=(u, v))
            if w == 0:
                raise ScenarioError(
                    f"edge {u!r} -> {v!r} has weight 0; a zero weight means no "
                    "edge, leave it out", field="graph.edges", value=(u, v))
            if has_leader_node and u == LEADER:
                b[index[v]] = w
            else:
                rows.append(index[v])
                cols.append(index[u])
                data.append(w)
        if leader is not None:
            if has_leader_node and G.out_degree(LEADER) > 0:
                raise ScenarioError(
                    "leader weights given twice: by the 'leader' node's edges "
                    "and by the leader argument", field="graph.leader")
            if isinstance(leader, Mapping):
                b = np.zeros(n)
                for label, w in leader.items():
                    if label not in index:
                        raise ScenarioError("leader maps a label that is not a "
                                            "follower node", field="graph.leader",
                                            value=label)
                    b[index[label]] = _finite_float(w, "graph.leader")
            else:
                b = _as_leader(leader, n)
        matrix = sp.csr_array(
            (np.asarray(data, dtype=np.float64),
             (np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64))),
            shape=(n, n))
        return cls(matrix, b)

    # -- basic data --------------------------------------------------------

    @property
    def n(self) -> int:
        """int: Number of followers N."""
        return self._n

    @property
    def num_edges(self) -> int:
        """int: Number of follower-to-follower edges (nonzero a_im)."""
        return int(self._A.nnz)

    @cached_property
    def adjacency(self) -> np.ndarray:
        """ndarray, shape (N, N): Dense signed weights A = [a_im] (read-only).

        Built on first access; avoid it for large N (use :meth:`csr` or
        :meth:`adjacency_sparse`).
        """
        return _readonly(self._A.toarray())

    @property
    def leader(self) -> np.ndarray:
        """ndarray, shape (N,): Signed leader weights b_i (read-only)."""
        return self._b

    def adjacency_sparse(self) -> sp.csr_array:
        """Return a fresh CSR copy of A (Section II.A).

        Returns
        -------
        scipy.sparse.csr_array, shape (N, N)
            ``[i, m] = a_im``, canonical (sorted indices, no zeros).
        """
        return self._A.copy()

    def laplacian_sparse(self) -> sp.csr_array:
        """Return the signed Laplacian L = D - A as a fresh CSR matrix.

        Section II.A: ``D = diag(sum_m |a_im|)`` (in-degree matrix).

        Returns
        -------
        scipy.sparse.csr_array, shape (N, N)
        """
        return (sp.diags_array(self._degree) - self._A).tocsr()

    @cached_property
    def _degree(self) -> np.ndarray:
        return _readonly(np.asarray(abs(self._A).sum(axis=1)).ravel())

    @cached_property
    def laplacian(self) -> np.ndarray:
        """ndarray, shape (N, N): Dense signed Laplacian L = D - A (read-only).

        Section II.A, with ``D = diag(sum_m |a_im|)``.
        """
        return _readonly(self.laplacian_sparse().toarray())

    @cached_property
    def leader_matrix(self) -> np.ndarray:
        """ndarray, shape (N, N): Dense B = diag(|b_1|, ..., |b_N|) (Section II.A)."""
        return _readonly(np.diag(np.abs(self._b)))

    @cached_property
    def q(self) -> np.ndarray:
        """ndarray, shape (N,): q_i = sum_m |a_im| + |b_i| (Eq. (11), DESIGN R3).

        With these, Eq. (11) reads ``z_i = q_i y_i - sum_m a_im y_m - b_i y_r``.
        """
        return _readonly(self._degree + np.abs(self._b))

    def neighbors(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Neighbours of follower ``i``: the m with a_im != 0 (Section II.A).

        Parameters
        ----------
        i : int
            0-based follower index.

        Returns
        -------
        indices : ndarray of int64
            0-based ``m`` in increasing order (read-only).
        weights : ndarray of float64
            The matching ``a_im`` (read-only).

        Raises
        ------
        IndexError
            If ``i`` is not in ``0..N-1``.
        """
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)) \
                or not 0 <= int(i) < self._n:
            raise IndexError(f"follower index {i!r} out of range 0..{self._n - 1}")
        lo, hi = self._indptr[int(i)], self._indptr[int(i) + 1]
        return self._indices[lo:hi], self._weights[lo:hi]

    def csr(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rows of A in CSR form, for compiled kernels (Section II.A).

        Returns
        -------
        indptr : ndarray of int64, shape (N + 1,)
        indices : ndarray of int64, shape (nnz,)
            Column ``m`` of each entry, sorted within a row.
        weights : ndarray of float64, shape (nnz,)
            ``a_im``; row ``i`` is ``indices/weights[indptr[i]:indptr[i+1]]``.
            All three are read-only.
        """
        return self._indptr, self._indices, self._weights

    # -- structural balance (Definition 1, Lemma 2) -------------------------

    @cached_property
    def _balance(self) -> tuple[np.ndarray | None, list | None]:
        """(gauge, None) if balanced, else (None, frustrated cycle)."""
        n = self._n
        A = self._A
        coo = A.tocoo()
        ai = coo.row.astype(np.int64)
        am = coo.col.astype(np.int64)
        asg = np.sign(coo.data)

        # 1. a pair with a_im and a_mi of opposite signs is a frustrated 2-cycle
        P = sp.csr_array((asg, (ai, am)), shape=(n, n))
        prod = P.multiply(P.T).tocoo()
        neg = prod.data < 0
        if neg.any():
            pi, pm = prod.row[neg], prod.col[neg]
            order = np.lexsort((pm, pi))
            i, m = int(pi[order[0]]), int(pm[order[0]])
            return None, [min(i, m), max(i, m)]

        # 2. signed graph on N + 2 nodes: 0 = leader, 1..N = followers,
        #    N + 1 = virtual root joined (+) to the lowest node of every
        #    connected component, so that one BFS labels them all.
        lead = np.flatnonzero(self._b)
        ei = np.concatenate([ai + 1, lead + 1])        # receiver
        ej = np.concatenate([am + 1, np.zeros(lead.size, np.int64)])  # sender
        es = np.concatenate([asg, np.sign(self._b[lead])])
        N1 = n + 1
        pattern = sp.csr_array((np.ones(ei.size), (ei, ej)), shape=(N1, N1))
        ncomp, labels = csgraph.connected_components(pattern, directed=False)
        _, roots = np.unique(labels, return_index=True)   # lowest node each
        vroot = N1
        N2 = n + 2
        ti = np.concatenate([ei, np.full(roots.size, vroot)])
        tj = np.concatenate([ej, roots])
        tree_graph = sp.csr_array((np.ones(ti.size), (ti, tj)), shape=(N2, N2))
        order, pred = csgraph.breadth_first_order(
            tree_graph, vroot, directed=False, return_predecessors=True)
        pred = pred.astype(np.int64)
        pred[vroot] = vroot
        # sign of each tree edge (pred[x], x): pair sign from the symmetric
        # sign matrix (pairs are consistent after step 1)
        W = sp.csr_array((es, (ei, ej)), shape=(N2, N2))
        W = (W + W.T).tocsr()
        nodes = np.arange(N2)
        inner = (pred != vroot) & (nodes != vroot)
        tsign = np.ones(N2)
        tsign[inner] = np.sign(np.asarray(W[pred[inner], nodes[inner]]).ravel())
        parity = (tsign < 0).astype(np.int8)
        depth = (nodes != vroot).astype(np.int64)
        p = pred.copy()
        while True:     # pointer jumping: parity/depth of the path to vroot
            done = p == vroot
            if done.all():
                break
            parity = np.where(done, parity, parity ^ parity[p])
            depth = np.where(done, depth, depth + depth[p])
            p = p[p]
        S_full = 1 - 2 * parity.astype(np.int64)
        # S_leader = +1 by construction (node 0 is the root of its component)

        conflict = S_full[ei] * S_full[ej] * es < 0
        if not conflict.any():
            return _readonly(S_full[1:N1].astype(np.float64)), None

        # 3. frustrated cycle: conflict edge + the two tree paths to the LCA
        ci, cj = ei[conflict], ej[conflict]
        k = int(np.argmin(depth[ci] + depth[cj]))
        u, v = int(ci[k]), int(cj[k])
        ancestors = {}
        x, step = u, 0
        path_u = []
        while True:
            path_u.append(x)
            ancestors[x] = step
            if x == vroot:
                break
            x, step = int(pred[x]), step + 1
        path_v = []
        x = v
        while x not in ancestors:
            path_v.append(x)
            x = int(pred[x])
        lca = x
        cycle = path_u[: ancestors[lca] + 1] + path_v[::-1]
        labels_out = [LEADER if c == 0 else c - 1 for c in cycle]
        if LEADER in labels_out:
            start = labels_out.index(LEADER)
        else:
            start = int(np.argmin(labels_out))
        return None, labels_out[start:] + labels_out[:start]

    @property
    def is_structurally_balanced(self) -> bool:
        """bool: Definition 1, with the leader as a node on the V1 side.

        Decided by BFS 2-colouring of the underlying undirected signed graph
        (edge sign = sign(a_im), plus the leader edges with sign(b_i)); the
        graph is balanced iff a gauge exists (Lemma 2).
        """
        return self._balance[0] is not None

    def frustrated_cycle(self) -> list | None:
        """A cycle that violates structural balance (Definition 1), if any.

        Returns
        -------
        list or None
            None if the graph is structurally balanced.  Otherwise node
            labels ``[c_0, ..., c_{k-1}]`` (0-based follower indices and the
            string ``"leader"``) of a cycle of the underlying undirected
            signed graph that closes from ``c_{k-1}`` back to ``c_0`` and has
            an odd number of negative edges.  Consecutive nodes are joined by
            an edge in at least one direction.  For ``k = 2`` the two edges
            are ``a_{c0 c1}`` and ``a_{c1 c0}`` with opposite signs; for
            ``k >= 3`` every joined pair has one sign (no such 2-cycle
            exists).  The cycle starts at the leader if it contains it, else
            at its lowest follower.

        Notes
        -----
        Found by the BFS of :attr:`gauge`: at the first conflicting edge
        (in order of depth) the two BFS-tree paths to their common ancestor
        are joined.
        """
        cycle = self._balance[1]
        return None if cycle is None else list(cycle)

    def _raise_unbalanced(self) -> None:
        raise ScenarioError(self._balance_message(), field="graph")

    def _balance_message(self) -> str:
        cycle = self._balance[1]
        return (f"Assumption 1 (structural balance): frustrated cycle "
                f"{_cycle_text(cycle)} (agents 1-based) has an odd number of "
                f"antagonistic edges")

    @property
    def gauge(self) -> np.ndarray:
        """ndarray, shape (N,): The +-1 gauge S of Lemma 2 (read-only).

        ``S_i S_m a_im >= 0`` for every edge (SAS nonnegative) and
        ``S_i b_i >= 0`` (the leader is on the + side).  Computed by BFS
        over the undirected signed graph with the leader as a node of sign
        +1; a component not connected to the leader gets +1 on its
        lowest-index follower.

        Raises
        ------
        ScenarioError
            If the graph is not structurally balanced; the message names a
            frustrated cycle.
        """
        S = self._balance[0]
        if S is None:
            self._raise_unbalanced()
        return S

    @property
    def partition(self) -> tuple[list[int], list[int]]:
        """tuple of two lists: (V1, V2) of Lemma 2, 0-based and sorted.

        ``V1 = {i : S_i = +1}`` (the leader's side), ``V2 = {i : S_i = -1}``.

        Raises
        ------
        ScenarioError
            If the graph is not structurally balanced.
        """
        S = self.gauge
        return (np.flatnonzero(S > 0).tolist(), np.flatnonzero(S < 0).tolist())

    # -- spanning tree (Assumption 1) ---------------------------------------

    @cached_property
    def _unreachable(self) -> np.ndarray:
        n = self._n
        coo = self._A.tocoo()
        lead = np.flatnonzero(self._b)
        # directed edge sender -> receiver: m -> i, leader (0) -> i
        src = np.concatenate([coo.col.astype(np.int64) + 1,
                              np.zeros(lead.size, np.int64)])
        dst = np.concatenate([coo.row.astype(np.int64) + 1, lead + 1])
        H = sp.csr_array((np.ones(src.size), (src, dst)), shape=(n + 1, n + 1))
        reached = csgraph.breadth_first_order(H, 0, directed=True,
                                              return_predecessors=False)
        seen = np.zeros(n + 1, dtype=bool)
        seen[reached] = True
        return _readonly(np.flatnonzero(~seen[1:]))

    @property
    def has_leader_spanning_tree(self) -> bool:
        """bool: Assumption 1: a spanning tree rooted at the leader exists.

        True iff every follower is reachable from the leader along directed
        edges (``leader -> i`` when b_i != 0, ``m -> i`` when a_im != 0).
        """
        return self._unreachable.size == 0

    def unreachable_followers(self) -> list[int]:
        """Followers not reachable from the leader (Assumption 1).

        Returns
        -------
        list of int
            Sorted 0-based indices; empty iff
            :attr:`has_leader_spanning_tree`.
        """
        return self._unreachable.tolist()

    def validate(self) -> "SignedDigraph":
        """Check Assumption 1: leader-rooted spanning tree and structural balance.

        Returns
        -------
        SignedDigraph
            ``self``, for chaining.

        Raises
        ------
        ScenarioError
            ``field="graph"``, naming the violated part(s) of Assumption 1:
            the unreachable followers and/or a frustrated cycle (1-based
            agent numbers).
        """
        problems = []
        if not self.has_leader_spanning_tree:
            problems.append(
                f"Assumption 1 (spanning tree rooted at the leader): followers "
                f"{_agent_list(self._unreachable)} (1-based) are not reachable "
                f"from the leader")
        if not self.is_structurally_balanced:
            problems.append(self._balance_message())
        if problems:
            raise ScenarioError("; ".join(problems), field="graph")
        return self

    # -- hbar and the precision bound (Lemma 1, Eqs. (40)-(41)) -------------

    def min_singular_value(self, method: str = "auto") -> float:
        """Minimum singular value hbar(L + B) (Eq. (40)).

        Parameters
        ----------
        method : {"auto", "dense", "sparse"}
            ``"dense"``: LAPACK SVD of the dense matrix (accurate to about
            ``N * eps * ||L + B||``).  ``"sparse"``: sparse LU of
            ``M = L + B`` and ARPACK (``eigsh``) for the largest eigenvalue
            of ``(M^T M)^{-1}``, refined by ``||M v||`` with the Ritz vector
            ``v``; both estimates are upper bounds of hbar, and the smaller
            is returned.  Relative accuracy is about 1e-10 or better when
            ``cond(M)`` is moderate and degrades like ``cond(M) * eps``.
            ``"auto"``: dense for N <= 2000, else sparse.

        Returns
        -------
        float
            hbar >= 0; 0.0 if ``L + B`` is (exactly) singular, which
            Lemma 1 rules out under Assumption 1.

        Raises
        ------
        ScenarioError
            For an unknown ``method``.
        """
        if method == "auto":
            method = "dense" if self._n <= DENSE_SVD_MAX_N else "sparse"
        M = (self.laplacian_sparse() + sp.diags_array(np.abs(self._b))).tocsc()
        if method == "dense":
            s = np.linalg.svd(M.toarray(), compute_uv=False)
            return float(s[-1])
        if method != "sparse":
            raise ScenarioError("method must be 'auto', 'dense' or 'sparse'",
                                field="method", value=method)
        if self._n == 1:
            return float(abs(M.toarray()[0, 0]))
        try:
            lu = spla.splu(M)
        except RuntimeError:        # "Factor is exactly singular"
            return 0.0
        op = spla.LinearOperator(
            (self._n, self._n), dtype=np.float64,
            matvec=lambda x: lu.solve(lu.solve(np.asarray(x, float).ravel(),
                                               trans="T")))
        if self._n <= 2:
            dense_inv = np.column_stack([op.matvec(e) for e in np.eye(self._n)])
            lam, vec = np.linalg.eigh(dense_inv)
            lam, v = lam[-1:], vec[:, -1]
        else:
            lam, vec = spla.eigsh(op, k=1, which="LA", v0=np.ones(self._n),
                                  tol=0)
            v = vec[:, 0]
        if not np.isfinite(lam[0]) or lam[0] <= 0:
            return 0.0
        est_value = 1.0 / np.sqrt(lam[0])
        est_vector = float(np.linalg.norm(M @ v) / np.linalg.norm(v))
        return float(min(est_value, est_vector))

    @cached_property
    def hbar(self) -> float:
        """float: hbar(L + B), the minimum singular value of Eq. (40).

        Dense SVD for N <= 2000, sparse LU + ARPACK above (see
        :meth:`min_singular_value` for the accuracy).  Positive under
        Assumption 1 (Lemma 1).
        """
        return self.min_singular_value("auto")

    def bound(self, sigma_inf: float) -> float:
        """Steady tracking-precision bound sigma_inf sqrt(N) / hbar (Eq. (41)).

        Parameters
        ----------
        sigma_inf : float
            Final funnel width sigma_inf > 0 (Lemma 4, DESIGN R1).

        Returns
        -------
        float
            Upper bound on ``E||e||`` of the bipartite tracking errors
            ``e_i = y_i - S_i y_r`` for ``t >= T_s``.

        Raises
        ------
        ScenarioError
            If ``sigma_inf`` is not positive and finite, or if ``L + B`` is
            singular (Lemma 1 fails: Assumption 1 is violated).
        """
        try:
            s = float(sigma_inf)
        except (TypeError, ValueError):
            s = float("nan")
        if not (np.isfinite(s) and s > 0):
            raise ScenarioError("sigma_inf must be a positive finite number",
                                field="sigma_inf", value=sigma_inf)
        h = self.hbar
        if not h > 0:
            raise ScenarioError(
                "L + B is singular (hbar = 0), so Eq. (41) gives no bound; "
                "Lemma 1 needs Assumption 1 (call validate())", field="graph")
        return float(s * np.sqrt(self._n) / h)


# --------------------------------------------------------------------------
# generators for tests and scaling benchmarks
# --------------------------------------------------------------------------

def ring_with_cuts(n: int, cuts: Iterable[int] = (), leader_weight: float = 1.0,
                   leaders: Iterable[int] = (0,), *,
                   bidirectional: bool = False) -> SignedDigraph:
    """Structurally balanced signed ring (Definition 1, Assumption 1).

    Follower ``k`` receives from ``k - 1`` (mod n), weight +-1; with
    ``bidirectional`` also from ``k + 1``.  Each cut ``k`` makes the link
    between agents ``k`` and ``k + 1`` (mod n, 0-based) antagonistic, so the
    gauge flips there: the ring is cut into arcs alternately in V1 and V2
    (Lemma 2).  A closed ring is balanced only with an even number of cuts.

    Parameters
    ----------
    n : int
        Number of followers (>= 1; n = 1 has no ring edge).
    cuts : iterable of int
        Distinct 0-based positions in ``0..n-1``; even in number (for
        n >= 3, or n = 2 with ``bidirectional``).
    leader_weight : float
        ``|b_i| > 0`` for each follower in ``leaders``; ``b_i = S_i *
        leader_weight``, so the leader is on the + side.
    leaders : iterable of int
        0-based followers that receive from the leader (non-empty; with the
        directed ring any one leader gives a spanning tree).
    bidirectional : bool
        Also add the reverse ring edges (same signs).

    Returns
    -------
    SignedDigraph
        Balanced, with a leader-rooted spanning tree.

    Raises
    ------
    ScenarioError
        For bad ``n``, cuts, leaders or weight, or an odd number of cuts.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ScenarioError("n must be an integer >= 1", field="n", value=n)
    n = int(n)
    cut_list = sorted(int(c) for c in cuts)
    if len(set(cut_list)) != len(cut_list) or any(not 0 <= c < n for c in cut_list):
        raise ScenarioError(f"cuts must be distinct positions 0..{n - 1}",
                            field="cuts", value=cut_list)
    w = _finite_float(leader_weight, "leader_weight")
    if w <= 0:
        raise ScenarioError("leader_weight must be > 0", field="leader_weight",
                            value=w)
    lead = sorted({int(k) for k in leaders})
    if not lead or any(not 0 <= k < n for k in lead):
        raise ScenarioError(f"leaders must be a non-empty set of 0..{n - 1}",
                            field="leaders", value=lead)
    if n == 1 and cut_list:
        raise ScenarioError("a single follower has no ring edge to cut",
                            field="cuts", value=cut_list)
    closed = n >= 3 or (n == 2 and bidirectional)
    if n == 2 and not bidirectional and 1 in cut_list:
        raise ScenarioError("with n = 2 and a one-way ring only cut 0 exists",
                            field="cuts", value=cut_list)
    if closed and len(cut_list) % 2:
        raise ScenarioError(
            "a closed ring needs an even number of cuts to be structurally "
            "balanced", field="cuts", value=cut_list)
    flip = np.zeros(n, dtype=np.int64)
    flip[cut_list] = 1
    # S_{k+1} = S_k * (-1)^{flip[k]}, S_0 = +1
    S = np.ones(n)
    if n > 1:
        S[1:] = (-1.0) ** np.cumsum(flip[:-1])
    recv, send = [], []
    if n >= 2:
        k = np.arange(n)
        if n == 2 and not bidirectional:
            recv, send = np.array([1]), np.array([0])
        else:
            recv, send = (k + 1) % n, k
            if bidirectional and n >= 3:
                recv, send = np.concatenate([recv, k]), np.concatenate([send, (k + 1) % n])
    recv = np.asarray(recv, dtype=np.int64)
    send = np.asarray(send, dtype=np.int64)
    weights = S[recv] * S[send]
    A = sp.csr_array((weights, (recv, send)), shape=(n, n))
    b = np.zeros(n)
    b[lead] = w * S[lead]
    return SignedDigraph(A, b)


def random_balanced(n: int, avg_degree: float = 3.0, seed: Any = None,
                    leader_fraction: float = 0.05, *,
                    weight_range: tuple[float, float] = (0.5, 1.5)
                    ) -> SignedDigraph:
    """Random structurally balanced signed digraph with a leader spanning tree.

    Construction (Definition 1, Lemma 2, Assumption 1): a random gauge
    ``S in {+-1}^n``; ``max(1, round(leader_fraction * n))`` random followers
    receive from the leader with ``b_i = S_i w``; every other follower, in a
    random order, receives from a uniformly chosen earlier one (a random
    spanning arborescence rooted at the leader); then extra random edges
    ``m -> i`` (no self-loops, no duplicates) bring the average in-degree to
    about ``avg_degree``.  Every weight is ``a_im = S_i S_m w`` with ``w``
    uniform in ``weight_range``.  Built sparse: fine for 10^5 agents.

    Parameters
    ----------
    n : int
        Number of followers (>= 1).
    avg_degree : float
        Target mean number of follower neighbours per follower (>= 0); the
        tree alone gives about 1.  Duplicates are dropped, so the realised
        degree can be slightly lower.
    seed : int, numpy.random.Generator or None
        Random source.
    leader_fraction : float
        Fraction of followers linked to the leader, in [0, 1] (at least one).
    weight_range : (float, float)
        ``0 < low <= high``; ``(1, 1)`` gives unit weights.

    Returns
    -------
    SignedDigraph
        Balanced with a leader-rooted spanning tree; its gauge is ``S``.

    Raises
    ------
    ScenarioError
        For parameters out of range.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ScenarioError("n must be an integer >= 1", field="n", value=n)
    n = int(n)
    deg = _finite_float(avg_degree, "avg_degree")
    if deg < 0:
        raise ScenarioError("avg_degree must be >= 0", field="avg_degree", value=deg)
    frac = _finite_float(leader_fraction, "leader_fraction")
    if not 0 <= frac <= 1:
        raise ScenarioError("leader_fraction must be in [0, 1]",
                            field="leader_fraction", value=frac)
    lo, hi = (_finite_float(x, "weight_range") for x in weight_range)
    if not 0 < lo <= hi:
        raise ScenarioError("weight_range must satisfy 0 < low <= high",
                            field="weight_range", value=(lo, hi))
    rng = np.random.default_rng(seed)
    S = rng.choice(np.array([-1.0, 1.0]), size=n)
    n_lead = min(n, max(1, int(round(frac * n))))
    perm = rng.permutation(n)
    lead = perm[:n_lead]
    b = np.zeros(n)
    b[lead] = S[lead] * rng.uniform(lo, hi, size=n_lead)
    # arborescence: perm[p] (p >= n_lead) receives from perm[j], j < p
    pos = np.arange(n_lead, n)
    parent_pos = np.floor(rng.random(pos.size) * pos).astype(np.int64)
    recv = perm[pos]
    send = perm[parent_pos]
    n_extra = max(0, int(round(deg * n)) - recv.size)
    if n >= 2 and n_extra:
        ei = rng.integers(0, n, size=n_extra)
        em = (ei + rng.integers(1, n, size=n_extra)) % n   # em != ei
        recv = np.concatenate([recv, ei])
        send = np.concatenate([send, em])
    key = np.unique(recv.astype(np.int64) * n + send)
    recv, send = np.divmod(key, n)
    weights = S[recv] * S[send] * rng.uniform(lo, hi, size=recv.size)
    A = sp.csr_array((weights, (recv, send)), shape=(n, n))
    return SignedDigraph(A, b)


def consensus_error(graph: SignedDigraph, y, y_r) -> np.ndarray:
    """Eq. (11): ``z_i1 = q_i y_i - sum_m a_im y_m - b_i y_r`` (R3) of every follower.

    The compiled kernel evaluates the same expression per agent inside its lane loop
    (:mod:`fuzzybct.controller`); this is the one vectorised form, for whole networks
    and whole trajectories.

    Parameters
    ----------
    graph : SignedDigraph
    y : array_like, shape (..., N)
    y_r : float or array_like, shape (...)

    Returns
    -------
    ndarray, shape (..., N)
    """
    y = np.asarray(y, dtype=float)
    A = graph.adjacency
    return graph.q * y - y @ A.T - np.multiply.outer(np.asarray(y_r, float), graph.leader)
