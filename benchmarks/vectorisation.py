"""Evidence that the lane loops vectorise: loop-vectoriser output in the optimised IR and
packed double operations in the assembly of the kernel's functions.

Run from a checkout with an empty numba cache, so that the functions are compiled in this
process (numba keeps IR and assembly only for what it compiles)::

    NUMBA_CACHE_DIR=$(mktemp -d) python benchmarks/vectorisation.py
"""

from __future__ import annotations

import collections
import re

from fuzzybct.config import load_scenario
from fuzzybct.simulation import closed_loop_rhs, initial_state, simulate


def main():
    sc = load_scenario("vehicles")
    closed_loop_rhs(sc, initial_state(sc), 0.1)
    simulate(sc, paths=1, horizon=1e-4, progress=False)
    from fuzzybct._kernel import loop, rhs, rng
    from fuzzybct._kernel.schemes import euler_maruyama

    simulate(sc, paths=1, horizon=1e-4, progress=False, noise="philox")

    print("| function | vector.body loops (IR) | NRT incref/decref calls (IR) | packed ymm/zmm "
          "ops (asm) | most frequent packed ops |")
    print("|---|---|---|---|---|")
    for name, disp in [("rhs_block_eval", rhs.rhs_block_eval), ("_norms", rhs._norms),
                       ("time_functions", rhs.time_functions),
                       ("em_step", euler_maruyama.em_step),
                       ("grid_normals", rng.grid_normals), ("_advance", loop._advance)]:
        irs = disp.inspect_llvm()
        asms = disp.inspect_asm()
        if not irs:
            print(f"| {name} | (loaded from the cache: run with an empty NUMBA_CACHE_DIR) |||")
            continue
        ir = next(iter(irs.values()))
        asm = next(iter(asms.values()))
        vb = len(re.findall(r"^vector\.body[\d.]*:", ir, re.M))
        nrt = ir.count("@NRT_incref(") + ir.count("@NRT_decref(")
        ops = collections.Counter(m.group(1) for m in re.finditer(
            r"^\s+(v\w+pd)\s[^\n]*%(?:ymm|zmm)", asm, re.M)
            if not m.group(1).startswith("vmov"))
        top = ", ".join(f"{k} {v}" for k, v in ops.most_common(6))
        print(f"| {name} | {vb} | {nrt} | {sum(ops.values())} | {top} |")


if __name__ == "__main__":
    main()
