"""Your own third-order agent: six followers of examples/my_agents.py:third_order.

The scenario is examples/custom_network.toml (two antagonistic groups, your own
leader signal and fault windows).  Order 3 starts on the virtual-control manifold
(docs/errata.md, item 11) and needs dt = 1e-6 (item 10).

    python examples/own_agent.py            # 2 paths, 2 s (minutes on 2 cores)
    python examples/own_agent.py --quick    # 1 path, 2 ms (the compile dominates)
"""

import argparse
from pathlib import Path

import fuzzybct
from fuzzybct.simulation import on_manifold

HERE = Path(__file__).resolve().parent


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a tiny run (tests, CI)")
    args = ap.parse_args(argv)

    sc = fuzzybct.load_scenario(HERE / "custom_network.toml")
    sc = on_manifold(sc)                 # x_(i,j+1)(0) = alphastar_ij(0)
    print(f"{sc.name}: N = {sc.n_agents}, orders {[a.order for a in sc.agents]}, "
          f"groups S = {[int(s) for s in sc.graph.gauge]}")
    if args.quick:
        ds = fuzzybct.simulate(sc, paths=1, horizon=0.002, dt=1e-6, record_every=1e-4,
                               noise_scale=0.0, progress=False)
    else:
        ds = fuzzybct.simulate(sc, paths=2, seed=1)
    s = fuzzybct.summarize(ds)
    print(f"paths that left the funnel: {float(s.funnel_exit_probability):.2f}, "
          f"diverged: {float(s.divergence_probability):.2f}")
    print("max |z_i1| over the run per agent:",
          ", ".join(f"{abs(v):.3g}" for v in abs(ds.z).max(("path", "time")).values))
    note = s.max_abs_z_after_settling_mean.attrs.get("note")
    if note:
        print(note)
    return ds


if __name__ == "__main__":
    main()
