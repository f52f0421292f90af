"""One right-hand side entry point for the implicit schemes, chosen by the model's type.

``block_rhs(m, i, t, s, fb, gb, out, status)`` is the contract's ``rhs_block`` of the
problem `m` describes: the closed loop (:class:`~fuzzybct._kernel.layout.KernelModel`,
:func:`fuzzybct._kernel.rhs.rhs_block`) or the multi-block linear test SDE
(:class:`~fuzzybct._kernel.testproblem.LinearModel`).  The choice is made at compile
time (``numba.extending.overload`` on the model's type), so the scheme code is one
source, compiled and cached on disk once per problem type.
"""

from __future__ import annotations

import numpy as np
from numba import types
from numba.extending import overload

__all__ = ["block_rhs", "block_scratch", "block_rhs_cached", "block_rhs_reuse", "network_rhs",
           "sign_rows",
           "sweep_order"]


def block_rhs(m, i, t, s, fb, gb, out, status):  # pragma: no cover - replaced by numba
    """Agent `i`'s drift and diffusion (compiled code only)."""
    raise NotImplementedError("block_rhs is only callable from compiled code")


@overload(block_rhs, jit_options={"cache": True, "error_model": "numpy"})
def _block_rhs(m, i, t, s, fb, gb, out, status):
    from ..testproblem import LinearModel

    if isinstance(m, types.NamedTuple) and m.instance_class is LinearModel:
        from ..testproblem import rhs_block as lin_block

        def impl(m, i, t, s, fb, gb, out, status):
            lin_block(m, i, t, s, fb, gb, out, status)
        return impl
    from ..rhs import rhs_block as loop_block

    def impl(m, i, t, s, fb, gb, out, status):
        loop_block(m, i, t, s, fb, gb, out, status)
    return impl


def block_scratch(m, L):  # pragma: no cover - replaced by numba
    """Scratch for :func:`block_rhs_cached` (compiled code only)."""
    raise NotImplementedError("block_scratch is only callable from compiled code")


@overload(block_scratch, jit_options={"cache": True, "error_model": "numpy"})
def _block_scratch(m, L):
    from ..testproblem import LinearModel

    if isinstance(m, types.NamedTuple) and m.instance_class is LinearModel:
        def impl(m, L):
            return np.zeros(1)  # the linear SDE needs none
        return impl
    from ..rhs import block_scratch as loop_scratch

    def impl(m, L):
        return loop_scratch(m, L)
    return impl


def block_rhs_cached(m, i, t, s, fb, gb, out, status, scr):  # pragma: no cover
    """:func:`block_rhs` on the caller's scratch (compiled code only)."""
    raise NotImplementedError("block_rhs_cached is only callable from compiled code")


@overload(block_rhs_cached, jit_options={"cache": True, "error_model": "numpy", "_nrt": False})
def _block_rhs_cached(m, i, t, s, fb, gb, out, status, scr):
    from ..testproblem import LinearModel

    if isinstance(m, types.NamedTuple) and m.instance_class is LinearModel:
        from ..testproblem import rhs_block as lin_block

        def impl(m, i, t, s, fb, gb, out, status, scr):
            lin_block(m, i, t, s, fb, gb, out, status)
        return impl
    from ..rhs import rhs_block_cached as loop_block

    def impl(m, i, t, s, fb, gb, out, status, scr):
        loop_block(m, i, t, s, fb, gb, out, status, scr)
    return impl


def block_rhs_reuse(m, i, t, s, fb, gb, out, status, scr, q):  # pragma: no cover
    """:func:`block_rhs_cached` at a state that differs from the last call's in row `q`
    of block `i` only (compiled code only; the closed loop's
    :func:`fuzzybct._kernel.rhs.rhs_block_reuse`)."""
    raise NotImplementedError("block_rhs_reuse is only callable from compiled code")


@overload(block_rhs_reuse, jit_options={"cache": True, "error_model": "numpy", "_nrt": False})
def _block_rhs_reuse(m, i, t, s, fb, gb, out, status, scr, q):
    from ..testproblem import LinearModel

    if isinstance(m, types.NamedTuple) and m.instance_class is LinearModel:
        from ..testproblem import rhs_block as lin_block

        def impl(m, i, t, s, fb, gb, out, status, scr, q):
            lin_block(m, i, t, s, fb, gb, out, status)
        return impl
    from ..rhs import rhs_block_reuse as loop_block

    def impl(m, i, t, s, fb, gb, out, status, scr, q):
        loop_block(m, i, t, s, fb, gb, out, status, scr, q)
    return impl


def network_rhs(m, t, s, f, g, out, status):  # pragma: no cover - replaced by numba
    """The whole network's drift and diffusion (compiled code only)."""
    raise NotImplementedError("network_rhs is only callable from compiled code")


@overload(network_rhs, jit_options={"cache": True, "error_model": "numpy"})
def _network_rhs(m, t, s, f, g, out, status):
    from ..testproblem import LinearModel

    if isinstance(m, types.NamedTuple) and m.instance_class is LinearModel:
        from ..testproblem import rhs_network as lin_net

        def impl(m, t, s, f, g, out, status):
            lin_net(m, t, s, f, g, out, status)
        return impl
    from ..rhs import rhs_network as loop_net

    def impl(m, t, s, f, g, out, status):
        loop_net(m, t, s, f, g, out, status)
    return impl


def sign_rows(m, i):  # pragma: no cover - replaced by numba
    """``(first, count)``: block `i`'s local rows whose drift has a ``-gamma sgn(row)`` term."""
    raise NotImplementedError("sign_rows is only callable from compiled code")


@overload(sign_rows, jit_options={"cache": True})
def _sign_rows(m, i):
    from ..testproblem import LinearModel

    if isinstance(m, types.NamedTuple) and m.instance_class is LinearModel:
        def impl(m, i):
            return 0, 0
        return impl

    def impl(m, i):
        # closed loop: eta_1 .. eta_n (eqs. 17, 23) follow x_1..x_n, alphastar_1..alphastar_{n-1}
        n = m.order[i]
        return 2 * n - 1, n
    return impl


def sweep_order(m, perm):  # pragma: no cover - replaced by numba
    """Order the blocks for the Gauss-Seidel sweeps; returns whether one sweep is exact.

    In the closed loop block ``i`` reads other blocks only through its in-neighbours
    ``m.indices[m.indptr[i]:m.indptr[i + 1]]`` (eq. (11), the neighbours' outputs).  If
    that digraph is acyclic, `perm` receives a topological order (Kahn's algorithm,
    smallest index first): every block is then solved after the blocks it reads, which
    hold their final values, so a single sweep solves the coupled step.  Otherwise (a
    cycle; the linear test SDE, whose coupling is its dense matrix) `perm` is
    ``0 .. N - 1`` and the sweeps repeat to convergence (one block: one sweep).
    """
    raise NotImplementedError("sweep_order is only callable from compiled code")


@overload(sweep_order, jit_options={"cache": True})
def _sweep_order(m, perm):
    from ..testproblem import LinearModel

    if isinstance(m, types.NamedTuple) and m.instance_class is LinearModel:
        def impl(m, perm):
            for i in range(m.N):
                perm[i] = i
            return m.N == 1
        return impl

    def impl(m, perm):
        N = m.N
        for i in range(N):
            perm[i] = i
        indeg = np.zeros(N, np.int64)
        placed = np.zeros(N, np.uint8)
        for i in range(N):
            for e in range(m.indptr[i], m.indptr[i + 1]):
                indeg[i] += 1 if m.indices[e] != i else 0
        for k in range(N):
            nxt = -1
            for i in range(N):
                if placed[i] == 0 and indeg[i] == 0:
                    nxt = i
                    break
            if nxt < 0:            # a cycle: keep the index order
                for i in range(N):
                    perm[i] = i
                return N == 1
            perm[k] = nxt
            placed[nxt] = 1
            for j in range(N):
                for e in range(m.indptr[j], m.indptr[j + 1]):
                    if m.indices[e] == nxt and j != nxt:
                        indeg[j] -= 1
        return True
    return impl
