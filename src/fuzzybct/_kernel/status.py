"""Path status codes of the kernel (see the contract in :mod:`fuzzybct._kernel`)."""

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
