"""The compiled simulation kernel (private): data layout, right-hand side, schemes, time loop.

This docstring is the contract that every piece of the kernel is written against.
Change it only together with every piece that relies on it.

1. Lanes (paths innermost)
--------------------------
A *lane* is one Monte Carlo path.  The kernel advances a *block* of ``L`` lanes
(``L`` a runtime size: up to 512 for the explicit loop and 64 for the implicit steps,
chosen by ``fuzzybct.simulation._lanes_for``) with every per-path quantity
stored lanes-last, C-contiguous, so that the innermost loop of every computation
is ``for l in range(L)`` over contiguous memory and vectorises (AVX-512: 8
doubles a register).  Agents, equations and state components are outer loops.

=====================  =====================  =========================================
array                  shape                  meaning
=====================  =====================  =========================================
``s``                  ``(ns, L)``            state of the network (all agents' blocks)
``f``                  ``(ns, L)``            drift at ``(t, s)``
``g``                  ``(ns, rmax, L)``      diffusion: row = state component, column =
                                              the agent's own noise column (plant rows
                                              only are nonzero), not yet scaled by the
                                              noise scale
``dW``                 ``(R, L)``             Brownian increments of the step, all agents'
                                              noise columns (agent ``i``: columns
                                              ``noff[i]:noff[i+1]``)
``t``, ``h``           ``(L,)``               each lane's own time and step size
``active``             ``(L,)`` uint8         1: the lane advances; 0: masked (stopped or
                                              padding); never branched on per lane inside
                                              the vectorised loops (computed, then
                                              discarded with a select)
``status``             ``(L,)`` int64         see section 2
=====================  =====================  =========================================

Agent ``i`` owns rows ``boff[i]:boff[i+1]`` of ``s`` (``3 n_i + 2`` rows) in the
order of :func:`fuzzybct.controller.block_layout`: ``x_1..x_n``,
``alphastar_1..alphastar_{n-1}``, ``eta_1..eta_n``, ``theta_hat``,
``vartheta_hat``, ``phi_hat``.

Constants travel as one typed namedtuple ``KernelModel`` (named fields, never a
positional tuple), built in Python by ``_kernel.layout.pack(scenario)``.  Its field
``problem`` selects the right-hand side: 0 = the closed loop of eqs. (9)-(34),
1 = a linear test SDE ``dX = (A X + a) dt + (B X + b) dW`` (one block, used by
the order tests of every scheme, so that the same step code that runs the
closed loop is order-tested).

2. Path status (``_kernel.status``)
-----------------------------------
===  ======================  ==============================================================
0    ``OK``                  running / reached the horizon inside the funnel
1    ``FUNNEL_EXIT``         ``|z_i1| >= sigma`` at an accepted, located crossing
2    ``DIVERGED``            non-finite state, or ``|x| > DIVERGENCE_LIMIT``, in a step
                             that the scheme (and step controller) accepted
3    ``STEP_UNDERFLOW``      the adaptive step fell below ``dt_min``
4    ``NONFINITE_LEADER``    the leader signal returned a non-finite value
5    ``NONFINITE_DYNAMICS``  the agent dynamics (built-in or user) returned a non-finite f/g
===  ======================  ==============================================================

The time of the event is kept per path (``stop_time``); the agent concerned is kept
where there is one (``stop_agent``: 0-based and -1 otherwise inside the kernel;
1-based and 0 otherwise in the result, like the ``agent`` coordinate).

3. Right-hand side
------------------
``rhs_network(m, t, s, f, g, out, status)`` and, for block solvers,
``rhs_block(m, i, t, s, fb, gb, out, status)`` (agent ``i``'s block only, the
neighbours' rows of ``s`` read as they are).  ``out`` carries the by-products that
are recorded: one ``(2 N + 2 M + 2, L)`` array with rows ``z`` (N), ``e_star`` (N),
``u`` (M), ``omega`` (M), a saturation flag and the agent of a status event.  Both
allocate their scratch per call; the time loop calls ``rhs.rhs_eval`` with its own.
A lane whose evaluation fails sets its ``status`` (section 2) and keeps finite
garbage in ``f`` / ``g`` (so that masked lanes never poison the vector loop).

4. Schemes (``_kernel.registry``)
---------------------------------
A scheme is a global ``numba.njit(cache=True)`` function with the fixed signature::

    step(m, t, h, s, f, g, dW, active, ws, s_new, err, info, count) -> None

reading the state ``s`` at ``t`` (per lane), its drift ``f`` and diffusion ``g``
there (evaluated once per step by the time loop, which needs them for recording,
statistics and status; an explicit scheme uses them as its first stage) and the
increments ``dW`` over ``[t, t + h]``, writing the proposed state ``s_new``, a local error estimate per
lane in ``err`` (scaled so that ``err <= 1`` means accept under the
tolerances stored in ``m``; 0 for schemes without an estimate), and per lane
``info``: 0 = step computed, 1 = a stage left the funnel (reject and refine),
2 = the nonlinear solve did not converge (reject, never ignored), or a status code
of section 2 plus 10 (4 -> 14 ...) for a non-finite user function.  ``count``
(int64 array) accumulates ``[rhs evaluations, jacobian evaluations, newton
iterations, linear solves]``.  ``ws`` is the scheme's workspace, a float64 array of
the shape its record's ``workspace(ns, rmax, R, L, lmax)`` returns, allocated once
per block.  The scheme is registered with a :class:`~fuzzybct._kernel.registry.Scheme`
record (name, step, workspace, strong and weak order, calculus, implicit,
embedded error estimate).  The time loop calls ``step`` once per attempted step
and knows nothing else of the scheme; it owns acceptance, the step controller,
recording, running statistics and the status.

A multi-stage explicit scheme (``"sk-rock"``) evaluates the right-hand side in its
stages; the fixed-step loop's dispatch passes it, after the contract's arguments, the
loop's evaluation scratch ``out, st, tmp, xb, fb, gb`` (free once the evaluation at
``(t, s)`` has been recorded), and the scheme may overwrite ``f`` and ``g`` after it
has read them (the loop evaluates both afresh at the next step).  Its stage count is
the model's ``stages`` field.

5. Random numbers and Brownian paths (``_kernel.brownian``)
-----------------------------------------------------------
Every path ``p`` gets a 64-bit key pair from ``SeedSequence(seed).spawn(paths)[p]``
(``generate_state(2, np.uint64)``).  Normals are a pure function of (key, counter)
(counter-based), so results are bit-identical for any thread count, block size and
chunking.  Fixed-step runs and adaptive runs read the same Brownian path: a
virtual Brownian tree over ``[0, horizon]`` per path, queried as
``W(t_b) - W(t_a)`` per lane; the fixed-step increments of a run at ``dt`` are
that tree's increments on the grid ``k dt``.  External increments (convergence
study, peer agreement) can still be fed in.
"""

import fuzzybct._numba_cache  # noqa: F401,E402 - before any cached kernel function (stamps)
