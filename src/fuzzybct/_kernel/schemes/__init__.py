"""Registered time-stepping schemes (contract section 4 of :mod:`fuzzybct._kernel`).

Importing this package registers every scheme; the time loop's fixed dispatch
(:func:`fuzzybct._kernel.loop.scheme_step`) switches on the record's ``id``.
"""

from . import euler_maruyama  # noqa: F401  (registers "euler-maruyama", id 0)
