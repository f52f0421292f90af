"""Agent-steps per second of the explicit kernel against the lanes of a block.

Every block-step of the kernel has a cost that does not grow with its lanes (the loops'
run-time alias checks and set-up, the arguments of each call), so the rate grows with the
lanes of a block until the block no longer fits the caches.  This script measures that
curve, which the lane rule of ``fuzzybct.simulation._lanes_for`` is chosen from:
``vehicles``, explicit EM at ``dt = 1e-5``, ``noise="philox"``, one thread, ``BLOCKS``
blocks of ``L`` lanes each (so no lane is padding), the median of ``--repeats`` runs per
lane count, the counts timed in turn in each repeat::

    python benchmarks/lanes.py [--lanes 64,128,256,384,504,512] [--blocks 2] [--steps 2000]

The lane count is forced by replacing ``_lanes_for`` for the run (results do not depend
on it: contract section 1 of ``fuzzybct._kernel``).
"""

from __future__ import annotations

import argparse
import statistics


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--lanes", default="64,128,192,256,320,384,448,504,512")
    ap.add_argument("--blocks", type=int, default=2)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--scenario", default="vehicles")
    a = ap.parse_args(argv)

    import fuzzybct.simulation as sim
    from fuzzybct.config import load_scenario

    sc = load_scenario(a.scenario)
    N = sc.n_agents
    dt = 1e-5
    lanes = [int(x) for x in a.lanes.split(",")]
    kw = dict(seed=0, dt=dt, threads=1, progress=False, noise="philox")
    sim.simulate(sc, paths=8, horizon=10 * dt, record_every=10 * dt, **kw)  # compile
    rates = {L: [] for L in lanes}
    chosen = sim._lanes_for
    try:
        for _ in range(a.repeats):
            for L in lanes:
                sim._lanes_for = lambda paths, cap=None, L=L: L
                P = L * a.blocks
                ds = sim.simulate(sc, paths=P, horizon=a.steps * dt,
                                  record_every=a.steps * dt, **kw)
                rates[L].append(P * N * a.steps / float(ds.attrs["wall_time_s"]))
    finally:
        sim._lanes_for = chosen
    print(f"{a.scenario}, explicit EM, dt = {dt}, philox, 1 thread, {a.blocks} blocks, "
          f"{a.steps} steps, median of {a.repeats}")
    print("| lanes | agent-steps/s | single runs |")
    print("|---|---|---|")
    for L in lanes:
        print(f"| {L} | {statistics.median(rates[L]):.3g} | "
              + ", ".join(f"{r:.3g}" for r in rates[L]) + " |")


if __name__ == "__main__":
    main()
