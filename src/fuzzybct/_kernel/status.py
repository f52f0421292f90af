"""Path status codes of the kernel (see the contract in :mod:`fuzzybct._kernel`)."""

import numba as nb

OK = 0
FUNNEL_EXIT = 1
DIVERGED = 2
STEP_UNDERFLOW = 3
NONFINITE_LEADER = 4
NONFINITE_DYNAMICS = 5

NAMES = ("ok", "funnel_exit", "diverged", "step_underflow", "nonfinite_leader",
         "nonfinite_dynamics")
"""Name of each code, in code order (the CF ``flag_meanings`` of ``status``)."""

INFO_OK = 0
INFO_FUNNEL = 1
INFO_NO_CONVERGENCE = 2
INFO_STATUS_OFFSET = 10
INFO_AGENT_STRIDE = 16
"""A scheme that meets a path status ``c`` (4, 5) in agent ``i``'s block (0-based; -1:
none, the leader) reports ``info = INFO_STATUS_OFFSET + c + INFO_AGENT_STRIDE (i + 1)``;
:func:`info_status` and :func:`info_agent` decode it."""


@nb.njit(cache=True)
def info_status(inf):
    """The path status of a scheme's ``info >= INFO_STATUS_OFFSET``."""
    return (inf - INFO_STATUS_OFFSET) % INFO_AGENT_STRIDE


@nb.njit(cache=True)
def info_agent(inf):
    """The 0-based agent of a scheme's ``info >= INFO_STATUS_OFFSET`` (-1: none)."""
    return (inf - INFO_STATUS_OFFSET) // INFO_AGENT_STRIDE - 1
