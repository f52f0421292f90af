"""Registered time-stepping schemes (contract section 4 of :mod:`fuzzybct._kernel`).

Importing this package registers every scheme: explicit Euler-Maruyama (id 0) and the
explicit stabilised "sk-rock" (id 3), both run by the fixed-step lane loop's dispatch
(:func:`fuzzybct._kernel.loop.scheme_step`), and the implicit schemes "backward-euler"
and "trapezoidal", both built on :mod:`fuzzybct._kernel.schemes.theta` and run by the
adaptive/fixed-step loop of :mod:`fuzzybct._kernel.loop_adaptive`.
"""

from . import euler_maruyama  # noqa: F401  (registers "euler-maruyama", id 0)
from . import backward_euler  # noqa: F401  (registers "backward-euler")
from . import trapezoidal  # noqa: F401  (registers "trapezoidal")
from . import sk_rock  # noqa: F401  (registers "sk-rock", explicit, the lane loop's dispatch)
