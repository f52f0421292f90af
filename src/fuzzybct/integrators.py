"""Time-stepping schemes for the closed loop (Ito sense).

Contract for adding a scheme
----------------------------
A scheme is an njit step function of the lane kernel, registered with a
:class:`fuzzybct._kernel.registry.Scheme` record (name, step, workspace, strong and
weak order, calculus, implicit, embedded error estimate) and dispatched (by the token of
its id, :func:`fuzzybct._kernel.loop.scheme_token`) in
:func:`fuzzybct._kernel.loop.scheme_step`; see the contract in
:mod:`fuzzybct._kernel`.  Every registered scheme runs through the order tests of
``tests/test_schemes.py`` (strong on GBM, strong and weak on OU, stability on a stiff
linear SDE) by the same time loop as the closed loop.  ``"euler-maruyama"`` and
``"sk-rock"`` run on the fixed-step lane loop (:mod:`fuzzybct._kernel.loop`);
``"backward-euler"`` and
``"trapezoidal"`` run on the adaptive/fixed-step lane loop
(:mod:`fuzzybct._kernel.loop_adaptive`) on each path's virtual Brownian tree.

Schemes
-------
``"euler-maruyama"``
    Explicit Euler-Maruyama: ``X_{k+1} = X_k + f(X_k, t_k) dt + g(X_k, t_k) dW_k``.
    Converges to the Ito solution with strong order 0.5 and weak order 1
    (strong order 1 for additive noise).  Explicit: stable only for
    ``dt`` below about ``2 / |lambda_max|`` of the closed loop's Jacobian,
    which here means ``dt`` of 1e-5 .. 3e-5 on the paper's scenarios.

``"sk-rock"``
    The explicit stabilised scheme SK-ROCK (Abdulle, Almuslimani and Vilmart 2018;
    :mod:`fuzzybct._kernel.schemes.sk_rock`): ``s`` Chebyshev stages a step (``[simulation]
    stages``), each one evaluation of the right-hand side, stable (mean square) for
    ``dt |lambda|`` up to about ``1.93 s^2`` along the negative real axis instead of EM's
    2, with the noise entering the first stage so that the stages damp it in the stiff
    directions.  Strong order 0.5 (1 for additive noise), weak order 1, Ito; no
    Jacobian, no Newton iteration, the explicit kernel's speed per evaluation.  Fixed
    steps; it reads the same increments as EM (`noise`).  Validated on ``vehicles`` in
    ``docs/results/stiff_convergence.md`` (section "The explicit stabilised scheme").

``"trapezoidal"``, ``"backward-euler"``
    Drift-implicit theta steps solved to convergence (Newton per follower block, block
    Gauss-Seidel over the network; :mod:`fuzzybct._kernel.schemes.theta`), diffusion
    explicit (Ito): ``X_1 = X_0 + h [(1 - theta) f(X_0) + theta f(X_1)] + g(X_0) dW``
    with ``theta = 1/2`` (trapezoidal) or 1 (backward Euler).  Strong order 0.5, weak
    order 1 for multiplicative noise; without noise order 2 (trapezoidal) and 1.
    Adaptive steps (``rtol``, ``atol``, ``dt_min``, ``dt_max``: a PI controller on the
    embedded error estimate) or fixed steps of ``dt`` (``adaptive = false``); steps end
    exactly on fault onsets, ``T_s`` and the record times.  Validated against fine EM on
    the same Brownian paths in ``docs/results/stiff_convergence.md``.

``"implicit-em"`` (retired)
    The linearly drift-implicit Euler step (one Jacobian, no Newton iteration) was
    52-224 % off fine EM in ``max |z|`` after ``T_s`` at the steps where it was meant
    to help (``docs/results/stiff_convergence.md``): it splits the near-cancelling
    filter/compensator pair.  A scenario or flag that names it is refused with
    ``trapezoidal`` as the replacement.
"""

from __future__ import annotations

from fuzzybct.errors import ScenarioError

__all__ = ["METHODS", "IMPLICIT_METHODS", "method_id"]

METHODS: tuple[str, ...] = ("euler-maruyama", "backward-euler", "trapezoidal", "sk-rock")
"""Names of the available schemes, in kernel order (the ids of
:mod:`fuzzybct._kernel.registry` and :data:`fuzzybct._kernel.loop_adaptive.METHOD_IDS`)."""

IMPLICIT_METHODS: tuple[str, ...] = ("backward-euler", "trapezoidal")
"""The schemes run by the adaptive/fixed-step implicit loop."""

RETIRED: dict[str, str] = {
    "implicit-em": ("was retired: the linearly implicit step was 52-224 % off fine EM in "
                    "max |z| after T_s (docs/results/stiff_convergence.md); use "
                    "'trapezoidal' (solved to convergence, adaptive steps)"),
}
"""Retired scheme names and why (the one-line refusal)."""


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
    if name in RETIRED:
        raise ScenarioError(RETIRED[name], field="method", value=name)
    try:
        return METHODS.index(name)
    except (ValueError, TypeError):
        raise ScenarioError(f"unknown integration method; choose one of {list(METHODS)}",
                            field="method", value=name) from None


# ---------------------------------------------------------------------------
# Building blocks shared by the simulation kernel and the tests
# ---------------------------------------------------------------------------

import numba  # noqa: E402
import fuzzybct._numba_cache  # noqa: F401,E402 - before any cached function (stamps)
import numpy as np  # noqa: E402


def brownian_increments(generators, nsteps: int, dim: int, dt: float, substeps: int = 1,
                        out=None):
    """Draw the Brownian increments of the next `nsteps` steps for every path.

    Path ``p`` draws ``nsteps * substeps * dim`` standard normals from
    ``generators[p]`` in one call, in step-major order, and sums each group of
    `substeps` consecutive fine increments.  Hence (i) the draws are the same
    however the steps are split into chunks, and (ii) a run at step ``dt`` with
    ``substeps = m`` sees exactly the Brownian path of a run at ``dt / m`` with
    ``substeps = 1`` (summed increments), which is what a strong-error
    comparison against a fine reference needs.

    Parameters
    ----------
    generators : sequence of numpy.random.Generator
        One per path.
    nsteps, dim : int
        Steps in this chunk and noise dimension.
    dt : float
        Coarse step.
    substeps : int
        Fine increments per coarse step.
    out : ndarray of float64, shape (paths, nsteps, dim), optional
        Filled in place and returned (the same values as without it); each ``out[p]``
        must be C-contiguous.  The kernel's loop passes one buffer for every chunk of a
        run, so that no chunk allocates (and the system zeroes) a fresh array.

    Returns
    -------
    ndarray, shape (paths, nsteps, dim)
        Increments ``W(t_{k+1}) - W(t_k)``.
    """
    if out is None:
        out = np.empty((len(generators), nsteps, dim))
    elif out.shape != (len(generators), nsteps, dim) or out.dtype != np.float64:
        raise ValueError(f"out: shape {out.shape} and dtype {out.dtype}; expected "
                         f"{(len(generators), nsteps, dim)} and float64")
    scale = np.sqrt(dt / substeps)
    for p, gen in enumerate(generators):
        if substeps == 1:
            gen.standard_normal(out=out[p])  # the draws of standard_normal((nsteps, dim))
        else:
            out[p] = gen.standard_normal((nsteps, substeps, dim)).sum(axis=1)
        out[p] *= scale
    return out


@numba.njit(cache=True)
def em_update(s, incr, diff, dW, noise_scale, rows, noff):
    """Update ``s += incr + noise_scale * g dW`` in place.

    With ``incr = f dt`` this is the Euler-Maruyama step; the drift-implicit
    scheme passes its solved increment instead.

    Parameters
    ----------
    s, incr : ndarray, shape (n_state,)
        State and drift increment of the step.
    diff : ndarray, shape (n_state, r_max)
        Diffusion rows; only rows listed in `rows` carry noise.  Column ``rr``
        of agent ``i``'s rows multiplies its own increment ``dW[noff[i] + rr]``
        (so memory is linear in the number of agents).
    dW : ndarray, shape (n_noise,)
        This step's increments.
    noise_scale : float
    rows : ndarray of int, shape (n_agents, 2)
        ``[first row, number of noisy rows]`` per agent.
    noff : ndarray of int, shape (n_agents + 1,)
        Offsets of each agent's Brownian motion in `dW`.
    """
    for a in range(s.shape[0]):
        s[a] += incr[a]
    for i in range(rows.shape[0]):
        r0 = noff[i]
        r = noff[i + 1] - r0
        for j in range(rows[i, 1]):
            a = rows[i, 0] + j
            acc = 0.0
            for rr in range(r):
                acc += diff[a, rr] * dW[r0 + rr]
            s[a] += noise_scale * acc


@numba.njit(cache=True)
def solve_in_place(A, b):
    """Solve the small dense system ``A x = b`` (LU with partial pivoting).

    `A` is overwritten by its factors and `b` by the solution.  Returns False
    when `A` is numerically singular (then `b` is unchanged).
    """
    piv = np.empty(b.shape[0], dtype=np.int64)
    ok = lu_factor_in_place(A, piv)
    if ok:
        lu_solve_in_place(A, piv, b)
    return ok


@numba.njit(cache=True)
def lu_factor_in_place(A, piv):
    """LU factorisation with partial pivoting of a small dense matrix, in place.

    Parameters
    ----------
    A : ndarray, shape (n, n)
        Overwritten by ``L`` (unit lower, below the diagonal) and ``U``.
    piv : ndarray of int64, shape (n,)
        Receives the row swapped with row ``c`` at elimination step ``c``.

    Returns
    -------
    bool
        False when `A` is numerically singular.
    """
    n = A.shape[0]
    for c in range(n):
        p = c
        big = abs(A[c, c])
        for r in range(c + 1, n):
            if abs(A[r, c]) > big:
                big = abs(A[r, c])
                p = r
        piv[c] = p
        if big == 0.0 or not np.isfinite(big):
            return False
        if p != c:
            for k in range(n):
                tmp = A[c, k]
                A[c, k] = A[p, k]
                A[p, k] = tmp
        inv = 1.0 / A[c, c]
        for r in range(c + 1, n):
            A[r, c] *= inv
            f = A[r, c]
            if f != 0.0:
                for k in range(c + 1, n):
                    A[r, k] -= f * A[c, k]
    return True


@numba.njit(cache=True)
def lu_solve_in_place(LU, piv, b):
    """Solve ``A x = b`` with the factors of :func:`lu_factor_in_place`; `b` becomes `x`.

    Parameters
    ----------
    LU : ndarray, shape (n, n)
    piv : ndarray of int64, shape (n,)
    b : ndarray, shape (n,)
    """
    n = b.shape[0]
    for c in range(n):
        p = piv[c]
        if p != c:
            tmp = b[c]
            b[c] = b[p]
            b[p] = tmp
    for r in range(n):
        acc = b[r]
        for k in range(r):
            acc -= LU[r, k] * b[k]
        b[r] = acc
    for r in range(n - 1, -1, -1):
        acc = b[r]
        for k in range(r + 1, n):
            acc -= LU[r, k] * b[k]
        b[r] = acc / LU[r, r]
