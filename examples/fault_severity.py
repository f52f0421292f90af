"""A fault-severity study: how much loss of effectiveness does the loop tolerate?

Every follower of the numerical example loses part of actuator 2 (PLOE, eq. (10),
omega = rho u) from t = 1 s on, for rho from 1 (healthy) down to 0.05.  One
Monte Carlo summary per severity (fuzzybct.summarize: means over the paths that
ran to the horizon, with Student-t and Wilson intervals), and the largest input
after the fault, which is where the loss shows.

The noise is 0.01 of the printed one: at the printed scale the funnel of the
numerical example breaks at 0.3-0.5 s on every path, before the fault
(docs/results/verdicts.md), and explicit EM at dt = 1e-5 s diverges already at 0.03.

    python examples/fault_severity.py            # 4 paths, 3 s per severity
    python examples/fault_severity.py --quick    # 2 paths, 1.5 s (past T_s = 0.8 s)
"""

import argparse
import tomllib

import fuzzybct

RHOS = (1.0, 0.5, 0.2, 0.05)
# the printed noise breaks the funnel before the fault on every path: 1 % of it
NOISE = 0.01


def with_fault(rho, start):
    """The numerical example with actuator 2 of every agent in PLOE from `start` on."""
    d = tomllib.loads(fuzzybct.load_scenario("numerical").to_toml())
    d["faults"] = {"windows": [{"agent": i, "actuator": 2, "kind": "PLOE", "start": start,
                                "rho": rho} for i in range(1, 5)]}
    d["name"] = f"numerical-ploe-{rho:g}"
    return fuzzybct.parse_scenario(d)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a tiny run (tests, CI)")
    args = ap.parse_args(argv)
    # the quick run still ends past T_s = 0.8 s, so that max |z| after T_s is defined
    run = (dict(paths=2, horizon=1.5, dt=1e-5, record_every=1e-3, start=1.0)
           if args.quick else dict(paths=4, horizon=3.0, dt=1e-5, record_every=1e-3,
                                   start=1.0))
    start = run.pop("start")
    rows = []
    print(f"noise scale {NOISE} of the printed one (at 1 the funnel breaks before the "
          f"fault), explicit EM, dt = {run['dt']:g} s, {run['paths']} paths, "
          f"{run['horizon']:g} s, fault from {start:g} s")
    print(f"{'rho':>6} {'P(exit)':>8} {'P(div)':>8} {'E max|z| after T_s':>19} "
          f"{'E max|u| after fault':>21}")
    for rho in RHOS:
        ds = fuzzybct.simulate(with_fault(rho, start), seed=1, progress=False,
                               noise_scale=NOISE, **run)
        s = fuzzybct.summarize(ds)
        z = s.max_abs_z_after_settling_mean
        # the largest input of an agent after the fault, averaged over the paths that held
        u = abs(ds.u).sel(time=slice(start, None)).max(("time", "agent", "actuator"))
        u = u.where(ds.status == 0).mean("path")
        rows.append((rho, float(s.funnel_exit_probability), float(s.divergence_probability),
                     float(z.max()), float(u)))
        print(f"{rho:6g} {rows[-1][1]:8.2f} {rows[-1][2]:8.2f} {rows[-1][3]:19.3g} "
              f"{rows[-1][4]:21.3g}")
    if "note" in z.attrs:
        print(z.attrs["note"])
    return rows


if __name__ == "__main__":
    main()
