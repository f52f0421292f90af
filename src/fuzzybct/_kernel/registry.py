"""Registry of time-stepping schemes (see the contract in :mod:`fuzzybct._kernel`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

__all__ = ["Scheme", "register", "SCHEMES", "get_scheme"]


@dataclass(frozen=True)
class Scheme:
    """A registered scheme.

    Attributes
    ----------
    name : str
        The name users pass as ``method``.
    step : numba dispatcher
        ``step(m, t, h, s, dW, active, ws, s_new, err, info, count)``.
    workspace : callable
        ``workspace(ns, rmax, R, L, lmax) -> tuple`` shape of the float64 workspace.
    strong_order, weak_order : float
        Orders of convergence for general multiplicative noise (Ito).
    calculus : str
        ``"ito"``.
    implicit : bool
        Whether the drift is treated implicitly (solved to convergence).
    embedded : bool
        Whether ``err`` is a real local error estimate (usable for adaptive steps).
    id : int
        Position in :data:`SCHEMES` (assigned on registration; the kernel's
        fixed dispatch switches on it).
    """

    name: str
    step: Callable
    workspace: Callable
    strong_order: float
    weak_order: float
    calculus: str = "ito"
    implicit: bool = False
    embedded: bool = False
    id: int = -1


SCHEMES: dict[str, Scheme] = {}
"""Registered schemes by name, in registration order."""


def register(scheme: Scheme) -> Scheme:
    """Add `scheme` to :data:`SCHEMES` and return it with its id set."""
    if scheme.name in SCHEMES:
        raise ValueError(f"scheme {scheme.name!r} is already registered")
    from dataclasses import replace
    rec = replace(scheme, id=len(SCHEMES))
    SCHEMES[scheme.name] = rec
    return rec


def get_scheme(name: str) -> Scheme:
    """Return the registered scheme called `name` (ValueError naming the choices)."""
    try:
        return SCHEMES[name]
    except KeyError:
        raise ValueError(f"unknown method {name!r}; choose one of {list(SCHEMES)}") from None
