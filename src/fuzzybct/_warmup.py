"""``fuzzybct warmup`` one kernel at a time: each is named when it starts and timed.

The kernels are those of :func:`fuzzybct.simulation.warmup` (the explicit EM loop, the
explicit ``"sk-rock"`` loop, the implicit loop with its initial filters, the one-point
evaluation), each compiled or loaded from the disk cache by a tiny run of the built-in
``vehicles`` scenario.  This module holds no compiled code, so changing what it prints
leaves the kernel's disk cache valid.
"""

from __future__ import annotations

import time
from typing import Callable

__all__ = ["STEPS", "warm"]


def _em():
    from fuzzybct.config import load_scenario
    from fuzzybct.simulation import simulate

    sc = load_scenario("vehicles")
    simulate(sc, paths=1, horizon=sc.dt, progress=False)


def _sk_rock():
    from fuzzybct.config import load_scenario
    from fuzzybct.simulation import simulate

    sc = load_scenario("vehicles")
    simulate(sc, paths=1, horizon=sc.dt, method="sk-rock", progress=False)


def _implicit():
    from fuzzybct.config import load_scenario
    from fuzzybct.simulation import simulate

    sc = load_scenario("vehicles")
    simulate(sc, paths=1, horizon=sc.dt, record_every=sc.dt, method="trapezoidal",
             progress=False)


def _one_point():
    from fuzzybct.config import load_scenario
    from fuzzybct.simulation import closed_loop_rhs, initial_state

    sc = load_scenario("vehicles")
    closed_loop_rhs(sc, initial_state(sc), 0.0)


STEPS: list[tuple[str, Callable[[], None]]] = [
    ("explicit Euler-Maruyama loop", _em),
    ("explicit SK-ROCK loop (method sk-rock)", _sk_rock),
    ("implicit loop and its initial filters (trapezoidal, backward-euler)", _implicit),
    ("one-point evaluation (closed_loop_rhs, check)", _one_point),
]
"""``(name, step)`` of each kernel, in the order :func:`warm` compiles them."""


def warm(echo: Callable[[str], None] = print, steps=None) -> float:
    """Compile (or load from the disk cache) each kernel, saying which and how long.

    Parameters
    ----------
    echo : callable, optional
        Called with each line: ``"[k/n] <name> ..."`` before a kernel starts and
        ``"[k/n] <name>: 12.3 s"`` when it is ready.
    steps : list of (str, callable), optional
        The kernels (default :data:`STEPS`).

    Returns
    -------
    float
        Seconds in all.
    """
    steps = STEPS if steps is None else steps
    n = len(steps)
    t_all = time.perf_counter()
    for k, (name, step) in enumerate(steps, start=1):
        echo(f"[{k}/{n}] {name} ...")
        t0 = time.perf_counter()
        step()
        echo(f"[{k}/{n}] {name}: {time.perf_counter() - t0:.1f} s")
    return time.perf_counter() - t_all
