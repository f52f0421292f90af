"""Registered time-stepping schemes (contract section 4 of :mod:`fuzzybct._kernel`).

Importing this package registers the implicit schemes ("backward-euler",
"trapezoidal"); both are built on :mod:`fuzzybct._kernel.schemes.theta`.
"""

from . import backward_euler  # noqa: F401  (registers "backward-euler")
from . import trapezoidal  # noqa: F401  (registers "trapezoidal")
