"""One right-hand side entry point for the implicit schemes, chosen by the model's type.

``block_rhs(m, i, t, s, fb, gb, out, status)`` is the contract's ``rhs_block`` of the
problem `m` describes: the closed loop (:class:`~fuzzybct._kernel.layout.KernelModel`,
:func:`fuzzybct._kernel.rhs.rhs_block`) or the multi-block linear test SDE
(:class:`~fuzzybct._kernel.testproblem.LinearModel`).  The choice is made at compile
time (``numba.extending.overload`` on the model's type), so the scheme code is one
source, compiled and cached on disk once per problem type.
"""

from __future__ import annotations

from numba import types
from numba.extending import overload

__all__ = ["block_rhs", "network_rhs", "sign_rows"]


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
