"""Sampling profile of the compiled kernel: where the time goes, loop by loop, and
whether each hot loop runs on packed (vector) or scalar instructions.

Run from a checkout on Linux with ``perf`` and ``objdump`` (binutils) and an empty numba
cache, so that numba compiles in this process and keeps the code objects whose addresses
the samples are matched to::

    NUMBA_CACHE_DIR=$(mktemp -d) python benchmarks/profile_kernel.py
    NUMBA_CACHE_DIR=$(mktemp -d) python benchmarks/profile_kernel.py --scenario numerical \
        --method trapezoidal --paths 16 --horizon 0.5 --noise-scale 0.01

What it prints: the share of the samples in each compiled function of the package (and in
the libraries it calls), then, for the hottest functions, their innermost loops (found from
the backward jumps of the disassembly) with their share and their count of packed
(``ymm``/``zmm``) and scalar (``...sd``) arithmetic instructions.  A hot loop with scalar
instructions and no packed ones did not vectorise: the evidence of
``benchmarks/vectorisation.py`` (vector loops counted per function) cannot show that, since
one function holds vectorised and scalar loops side by side.  This is how the eq. (11)-(15)
loop of ``rhs_block_eval`` was found to run scalar (a fifth of an explicit step, see
docs/kernel.md).
"""

from __future__ import annotations

import argparse
import bisect
import collections
import ctypes
import gc
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

_ARITH = re.compile(r"^v(?!mov|broadcast|pbroadcast|extract|insert|perm|shuf|unpck|blend)\w+")


def _functions() -> dict:
    """Address of every function numba compiled in this process, by symbol name."""
    from numba.core.registry import CPUDispatcher

    out = {}
    for obj in gc.get_objects():
        if not isinstance(obj, CPUDispatcher):
            continue
        for cres in obj.overloads.values():
            lib = cres.library
            for fn in lib._final_module.functions:
                if fn.is_declaration:
                    continue
                try:
                    addr = lib.get_pointer_to_function(fn.name)
                except Exception:  # noqa: BLE001 - a symbol that was not emitted
                    continue
                if addr:
                    out[fn.name] = addr
    return out


def _short(name: str) -> str:
    """``rhs.rhs_block_eval`` from a mangled numba symbol (its length-prefixed parts)."""
    pos, pieces = 3, []
    while pos < len(name):
        m = re.match(r"(\d+)", name[pos:])
        if not m:
            break
        k = int(m.group(1))
        pos += len(m.group(1))
        pieces.append(name[pos:pos + k])
        pos += k
    return ".".join(pieces[-2:]) if pieces else name[:60]


def _loops(code: bytes, counts: dict, total: int, top: int):
    """Innermost loops of one function: (share, start, end, packed, scalar, instructions)."""
    with tempfile.NamedTemporaryFile(suffix=".bin") as fh:
        fh.write(code)
        fh.flush()
        dis = subprocess.run(["objdump", "-D", "-b", "binary", "-m", "i386:x86-64",
                              "--no-show-raw-insn", fh.name], capture_output=True,
                             text=True, check=True).stdout
    ins = []
    for line in dis.splitlines():
        m = re.match(r"\s*([0-9a-f]+):\s*(.*)", line)
        if m:
            ins.append((int(m.group(1), 16), m.group(2).strip()))
    last = max(counts) + 64 if counts else 0
    ins = [x for x in ins if x[0] <= last]
    loops = []
    for off, text in ins:
        m = re.match(r"j\w+\s+0x([0-9a-f]+)", text)
        if m and int(m.group(1), 16) < off:
            loops.append((int(m.group(1), 16), off))
    inner = [a for a in loops if not any(b != a and a[0] <= b[0] and b[1] <= a[1] for b in loops)]
    rows = []
    for lo, hi in sorted(set(inner)):
        seg = [(o, t) for o, t in ins if lo <= o <= hi]
        n = sum(counts.get(o, 0) for o, _ in seg)
        if n == 0:
            continue
        packed = sum(bool(_ARITH.match(t)) and bool(re.search(r"%[yz]mm", t)) for _, t in seg)
        scalar = sum(bool(_ARITH.match(t)) and bool(re.match(r"v\w+sd\s", t)) for _, t in seg)
        rows.append((n / total, lo, hi, packed, scalar, len(seg)))
    kept = []  # two back edges into one loop body (a rotated loop) overlap: keep the hotter
    for row in sorted(rows, reverse=True):
        if not any(row[1] <= k[2] and k[1] <= row[2] for k in kept):
            kept.append(row)
    return kept[:top]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="vehicles")
    ap.add_argument("--method", default="euler-maruyama")
    ap.add_argument("--paths", type=int, default=1000)
    ap.add_argument("--horizon", type=float, default=0.1, help="simulated seconds (default 0.1)")
    ap.add_argument("--dt", type=float, default=1e-5)
    ap.add_argument("--noise-scale", type=float, default=None)
    ap.add_argument("--noise", default="philox", help="increments of the explicit methods")
    ap.add_argument("--functions", type=int, default=5, help="functions whose loops are listed")
    ap.add_argument("--loops", type=int, default=8, help="loops listed per function")
    a = ap.parse_args(argv)

    from fuzzybct.config import load_scenario
    from fuzzybct.simulation import simulate

    sc = load_scenario(a.scenario)
    explicit = a.method in ("euler-maruyama", "sk-rock")
    kw = dict(method=a.method, threads=1, progress=False, noise_scale=a.noise_scale)
    if explicit:
        kw.update(dt=a.dt, noise=a.noise)
    else:
        kw.update(adaptive=True, rtol=1e-2)
    simulate(sc, paths=2, seed=0, horizon=a.horizon / 8, record_every=a.horizon / 8, **kw)
    funcs = _functions()
    if not funcs:
        sys.exit("no compiled code objects in this process: run with an empty NUMBA_CACHE_DIR")
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "perf.data"
        perf = subprocess.Popen(["perf", "record", "-F", "1999", "-p", str(os.getpid()), "-o",
                                 str(data)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(1.0)
        t0 = time.perf_counter()
        simulate(sc, paths=a.paths, seed=0, horizon=a.horizon, record_every=a.horizon, **kw)
        wall = time.perf_counter() - t0
        perf.send_signal(signal.SIGINT)
        perf.wait()
        funcs = _functions()  # the timed run may have compiled more
        script = subprocess.run(["perf", "script", "-i", str(data), "-F", "ip,sym,dso"],
                                capture_output=True, text=True, check=True).stdout
    items = sorted((addr, name) for name, addr in funcs.items())
    starts = [x for x, _ in items]
    per_fn, per_ip, total = collections.Counter(), collections.defaultdict(collections.Counter), 0
    for line in script.splitlines():
        parts = line.split()
        try:
            ip = int(parts[0], 16)
        except (IndexError, ValueError):
            continue
        total += 1
        k = bisect.bisect_right(starts, ip) - 1
        jit = "perf-" in line or "unknown" in line
        if k >= 0 and jit and ip - starts[k] < 400_000:
            per_fn[items[k][1]] += 1
            per_ip[items[k][1]][ip - starts[k]] += 1
        else:
            per_fn["(library) " + " ".join(parts[1:])[:70]] += 1
    print(f"{a.scenario}, {a.method}, {a.paths} paths, {a.horizon} s: {wall:.2f} s wall, "
          f"{total} samples")
    print("\n| share | function |\n|---|---|")
    for name, n in per_fn.most_common(15):
        print(f"| {100 * n / total:.1f} % | {name if name.startswith('(') else _short(name)} |")
    for name, _ in [x for x in per_fn.most_common() if not x[0].startswith("(")][:a.functions]:
        addr = funcs[name]
        k = starts.index(addr)
        end = starts[k + 1] if k + 1 < len(starts) else addr + 65536
        code = ctypes.string_at(addr, min(end - addr, 400_000))
        print(f"\n{_short(name)}: innermost loops\n\n| share | offsets | packed ops | scalar ops "
              "| instructions |\n|---|---|---|---|---|")
        for share, lo, hi, packed, scalar, n in _loops(code, per_ip[name], total, a.loops):
            print(f"| {100 * share:.1f} % | {lo:#x}-{hi:#x} | {packed} | {scalar} | {n} |")


if __name__ == "__main__":
    main()
