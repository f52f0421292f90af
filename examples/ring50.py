"""A 50-agent signed ring with antagonistic cuts (Lemma 2: the cuts split it into arcs).

Four cuts make four arcs that track +y_r and -y_r in turn; one follower hears the
leader.  The followers are the paper's numerical agents (eq. (9)); each hears both
neighbours with k = 12, the gain the numerical example gives its agents that hear
other followers (without noise, the one-way ring with k = 4 diverges at 0.32-0.34 s at
dt = 1e-5 and 1e-6 s alike, with k = 12 at 0.32 s; both ways with k = 4 at 1.18 s).
The noise is 0.003 of the printed one: the printed noise breaks the funnel of the
numerical example on every path (docs/results/verdicts.md), and at 0.01 two of four
paths of this ring diverge at 1.08 s.

    python examples/ring50.py             # 4 paths, 2 s
    python examples/ring50.py --quick     # 1 path, 1 s (past T_s = 0.8 s)
"""

import argparse
import tomllib

import numpy as np

import fuzzybct
from fuzzybct.graph import ring_with_cuts

# the printed noise breaks the funnel on every path, and 0.01 of it 2 of 4 paths
NOISE = 0.003


def ring_scenario(n=50, cuts=(9, 19, 29, 39)):
    """The numerical example's settings on a ring of `n` followers."""
    # both neighbours: the one-way ring diverges at ~0.33 s even without noise
    g = ring_with_cuts(n, cuts=cuts, leader_weight=1.0, leaders=(0,), bidirectional=True)
    A = np.asarray(g.adjacency.todense() if hasattr(g.adjacency, "todense")
                   else g.adjacency)
    edges = [[int(i) + 1, int(m) + 1, float(A[i, m])] for i, m in zip(*np.nonzero(A))]
    d = tomllib.loads(fuzzybct.load_scenario("numerical").to_toml())
    d["name"] = f"ring{n}"
    d["description"] = f"{n} numerical agents on a ring with cuts {list(cuts)}"
    d["graph"] = {"leader": [float(b) for b in g.leader], "edges": edges,
                  "label": f"ring of {n}, antagonistic links after agents "
                           f"{[c + 1 for c in cuts]}"}
    # start next to the agent's group's target: y_i(0) = 0.1 S_i
    d["agents"]["x0"] = [[0.1 * float(s), 0.0] for s in g.gauge]
    d["controller"]["k"] = 12        # k = 4 diverges at 1.18 s even without noise
    return fuzzybct.parse_scenario(d)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a tiny run (tests, CI)")
    args = ap.parse_args(argv)
    sc = ring_scenario()
    v1, v2 = sc.graph.partition
    print(f"{sc.name}: |V1| = {len(v1)}, |V2| = {len(v2)}, hbar = {sc.graph.hbar:.3g}")
    # the quick run still ends past T_s = 0.8 s, so that max |z| after T_s is defined
    run = dict(paths=1, horizon=1.0) if args.quick else dict(paths=4, horizon=2.0)
    print(f"noise scale {NOISE} of the printed one (at 0.01 2 of 4 paths diverge), "
          f"explicit EM, dt = 1e-05 s, {run['paths']} paths, {run['horizon']:g} s")
    ds = fuzzybct.simulate(sc, seed=1, dt=1e-5, record_every=1e-3, noise_scale=NOISE,
                           progress=False if args.quick else None, **run)
    s = fuzzybct.summarize(ds)
    print(f"left the funnel: {float(s.funnel_exit_probability):.2f}, diverged: "
          f"{float(s.divergence_probability):.2f}")
    worst = s.max_abs_z_after_settling_mean.max().item()
    print(f"largest mean max_(t >= T_s) |z_i1| over the agents: {worst:.3g} "
          f"(sigma_inf = {sc.performance.sigma_inf})")
    if "note" in s.max_abs_z_after_settling_mean.attrs:
        print(s.max_abs_z_after_settling_mean.attrs["note"])
    return ds


if __name__ == "__main__":
    main()
