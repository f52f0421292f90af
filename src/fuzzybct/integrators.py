"""Time-stepping schemes for the closed loop (Ito sense).

Contract for adding a scheme
----------------------------
1. Give it a name in :data:`METHODS`; :func:`method_id` maps the name to the
   integer the compiled kernel switches on.
2. Implement its step inside the kernel of :mod:`fuzzybct.simulate`: it reads
   the network's drift and diffusion from ``network_rhs`` and the Brownian
   increments ``dW`` of the step, and writes the new state in place.
3. State its strong and weak order and which calculus it converges to in the
   docstring below, and add an empirical-order test (``tests/test_integrators.py``)
   that asserts the measured order lies in a band around the stated one.

Schemes
-------
``"euler-maruyama"``
    Explicit Euler-Maruyama: ``X_{k+1} = X_k + f(X_k, t_k) dt + g(X_k, t_k) dW_k``.
    Converges to the Ito solution with strong order 0.5 and weak order 1
    (strong order 1 for additive noise).  Explicit: stable only for
    ``dt`` below about ``2 / |lambda_max|`` of the closed loop's Jacobian,
    which here means ``dt`` of 1e-5 .. 3e-5 on the paper's scenarios.
"""

from __future__ import annotations

from fuzzybct.errors import ScenarioError

__all__ = ["METHODS", "method_id"]

METHODS: tuple[str, ...] = ("euler-maruyama",)
"""Names of the available schemes, in kernel order."""


def method_id(name: str) -> int:
    """Return the kernel's integer code for a scheme name.

    Parameters
    ----------
    name : str
        One of :data:`METHODS`.

    Returns
    -------
    int

    Raises
    ------
    ScenarioError
        For an unknown name.
    """
    try:
        return METHODS.index(name)
    except ValueError:
        raise ScenarioError(f"unknown integration method; choose one of {list(METHODS)}",
                            field="method", value=name) from None
