"""Your own third-order agent: six followers of examples/my_agents.py:third_order.

The scenario is examples/custom_network.toml (two antagonistic groups, your own
leader signal and fault windows).  Order 3 starts on the virtual-control manifold
(docs/errata.md, item 11) and needs dt = 1e-6 (item 10).  The noise is 0.01 of the
file's noise_scale = 1, at which every path diverges by ~0.4 s.

    python examples/own_agent.py            # 2 paths, 2 s (minutes on 2 cores)
    python examples/own_agent.py --quick    # 1 path, 1 s (past T_s = 0.8 s)
"""

import argparse
from pathlib import Path

import fuzzybct
from fuzzybct.simulation import on_manifold

HERE = Path(__file__).resolve().parent
# at the file's noise_scale = 1 every path diverges by ~0.4 s: 1 % of it
NOISE = 0.01


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a tiny run (tests, CI)")
    args = ap.parse_args(argv)

    sc = fuzzybct.load_scenario(HERE / "custom_network.toml")
    sc = on_manifold(sc)                 # x_(i,j+1)(0) = alphastar_ij(0)
    print(f"{sc.name}: N = {sc.n_agents}, orders {[a.order for a in sc.agents]}, "
          f"groups S = {[int(s) for s in sc.graph.gauge]}")
    # the quick run still ends past T_s = 0.8 s, so that max |z| after T_s is defined
    run = dict(paths=1, horizon=1.0) if args.quick else dict(paths=2, horizon=2.0)
    print(f"noise scale {NOISE} of the file's (at 1 every path diverges by ~0.4 s), "
          f"explicit EM, dt = 1e-06 s, {run['paths']} paths, {run['horizon']:g} s")
    ds = fuzzybct.simulate(sc, seed=1, dt=1e-6, record_every=1e-3, noise_scale=NOISE,
                           progress=False if args.quick else None, **run)
    s = fuzzybct.summarize(ds)
    print(f"paths that left the funnel: {float(s.funnel_exit_probability):.2f}, "
          f"diverged: {float(s.divergence_probability):.2f}")
    print("max |z_i1| over the run per agent:",
          ", ".join(f"{abs(v):.3g}" for v in abs(ds.z).max(("path", "time")).values))
    print("mean max_(t >= T_s) |z_i1| per agent:",
          ", ".join(f"{v:.3g}" for v in s.max_abs_z_after_settling_mean.values),
          f"(sigma_inf = {sc.performance.sigma_inf})")
    note = s.max_abs_z_after_settling_mean.attrs.get("note")
    if note:
        print(note)
    return ds


if __name__ == "__main__":
    main()
