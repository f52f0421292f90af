"""Cross-check a stop of the package's integrators with Radau IIA (scipy), noise off.

Radau IIA (order 5, L-stable, stiffly accurate) does not share the trapezoidal rule's
weakness (an amplification that tends to -1 for large modes, growing ones included) nor
explicit EM's stability limit, so where it and the package's rules follow the same
trajectory up to a stop, and it passes that stop at several tolerances, the stop is the
integrator's, not the loop's.  The right-hand side is the kernel's own (``rhs_once``),
so the comparison is of integrators on one vector field.

The set-valued ``-lambda sgn(eta)`` terms make the field discontinuous, which a Radau
step with difference Jacobians does not handle: ``--lam 1e-300`` removes them (their
effect on the loop is small, ``docs/errata.md``); with them the script still runs, but its
result is not a cross-check.

Usage (the runs of ``docs/results/numerical_antagonistic.md``, section "Which integrator
is right")::

    python benchmarks/stop_crosscheck.py numerical-antagonistic --last-step r6 \
        --lam 1e-300 --rtol 1e-6 --horizon 0.7154
    python benchmarks/stop_crosscheck.py numerical-antagonistic --last-step r6 \
        --lam 1e-300 --rtol 1e-6 --horizon 0.7154 --compare

It prints, every ``--every`` right-hand-side calls, the time, max |u| and max |z|/sigma,
then (``--compare``) max z_i1/sigma of Radau beside the package's trapezoidal rule (rtol
1e-5) and explicit EM (dt 1e-7) on the same loop at a few times, and the fastest and the
most growing mode of the frozen-time Jacobian near the end.
"""

from __future__ import annotations

import argparse
import time
import tomllib

import numpy as np
from scipy.integrate import solve_ivp

import fuzzybct
from fuzzybct.config import load_scenario, parse_scenario
from fuzzybct.diagnosis import drift_jacobian, explicit_stability_limit
from fuzzybct.simulation import _kernel_model, initial_state


def scenario(name: str, last_step: str, lam: float):
    d = tomllib.loads(load_scenario(name).to_toml())
    d["controller"]["last_step"] = last_step
    d["controller"]["lambda"] = lam
    return parse_scenario(d)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scenario")
    p.add_argument("--last-step", default="r6", choices=["printed", "r6"])
    p.add_argument("--lam", type=float, default=1e-300)
    p.add_argument("--rtol", type=float, default=1e-6)
    p.add_argument("--horizon", type=float, default=0.7154)
    p.add_argument("--every", type=int, default=5000)
    p.add_argument("--compare", action="store_true")
    a = p.parse_args(argv)
    sc = scenario(a.scenario, a.last_step, a.lam)
    mod, m = _kernel_model(sc, noise_scale=0.0, mu_clip=1.0)
    f = np.zeros((m.ns, 1))
    g = np.zeros((m.ns, m.rmax, 1))
    out = np.zeros((m.n_out, 1))
    st = np.zeros(1, np.int64)
    tt = np.zeros(1)
    N, M = m.N, m.M
    calls = [0]

    def eval_at(t, y):
        tt[0] = t
        s = np.ascontiguousarray(y, dtype=float).reshape(-1, 1).copy()
        mod.rhs_once(m, tt, s, f, g, out, st)
        return s

    def zratio(t, y):
        eval_at(t, y)
        return out[:N, 0] / float(sc.performance(t))

    def rhs(t, y):
        calls[0] += 1
        eval_at(t, y)
        if st[0] == 1:
            raise RuntimeError(f"left the funnel at t = {t}")
        if calls[0] % a.every == 0:
            print(f"t {t:.7f} calls {calls[0]} max|u| "
                  f"{np.abs(out[2 * N:2 * N + M, 0]).max():.3e} max|z|/sigma "
                  f"{np.abs(out[:N, 0]).max() / float(sc.performance(t)):.4f}", flush=True)
        return f[:, 0].copy()

    t0 = time.perf_counter()
    res = solve_ivp(rhs, (0.0, a.horizon), initial_state(sc), method="Radau", rtol=a.rtol,
                    atol=a.rtol * 1e-2, first_step=1e-9, max_step=1e-3)
    print(f"Radau IIA rtol {a.rtol:g}: {res.message} t_end {res.t[-1]:.7f}, {res.t.size} "
          f"steps, {calls[0]} evaluations, {time.perf_counter() - t0:.0f} s", flush=True)
    T, Y = res.t, res.y
    for tq in (0.9 * T[-1], 0.99 * T[-1], T[-1]):
        k = min(int(np.searchsorted(T, tq)), T.size - 1)
        ev = np.linalg.eigvals(drift_jacobian(sc, Y[:, k], T[k]))
        i, j = np.argmax(np.abs(ev)), np.argmax(ev.real)
        print(f"t {T[k]:.6f}: fastest mode {ev[i]:.3g} 1/s, most growing {ev[j]:.3g} 1/s, "
              f"EM limit {explicit_stability_limit(ev):.3g} s")
    if not a.compare:
        return
    runs = {"trapezoidal rtol 1e-5": dict(method="trapezoidal", rtol=1e-5, dt=1e-4),
            "EM dt 1e-7": dict(dt=1e-7)}
    data = {}
    for name, kw in runs.items():
        ds = fuzzybct.simulate(sc, paths=1, horizon=round(a.horizon, 4), record_every=1e-4,
                               noise_scale=0.0, progress=False, **kw)
        stops = {v: float(ds[v].values[0]) for v in ("funnel_exit_time", "diverged_time",
                                                      "step_underflow_time") if v in ds}
        print(name, "stops:", stops)
        data[name] = ds
    for tq in np.linspace(0.1, 0.98 * T[-1], 12):
        k = int(np.argmin(np.abs(T - tq)))
        row = [f"t {T[k]:.5f} Radau {np.round(zratio(T[k], Y[:, k]), 4)}"]
        for name, ds in data.items():
            jj = int(np.argmin(np.abs(ds.time.values - T[k])))
            row.append(f"{name} {np.round(ds.z.values[0, jj] / ds.sigma.values[jj], 4)}")
        print(" | ".join(row))


if __name__ == "__main__":
    main()
