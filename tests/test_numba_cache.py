"""Numba's on-disk cache of the package is invalidated by a change of any compiled source,
not only of the file that defines a cached function (``fuzzybct._numba_cache``)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import fuzzybct
from fuzzybct._numba_cache import LOCATORS, package_sources_hash

PKG = Path(fuzzybct.__file__).resolve().parent

_PROBE = """
import numpy as np
from fuzzybct.config import load_scenario
from fuzzybct.simulation import _kernel_model
from fuzzybct._kernel.rhs import norms_of, scratch
_, m = _kernel_model(load_scenario("numerical"), noise_scale=1.0, mu_clip=1.0)
x = np.linspace(-1.0, 1.0, 4)
o1, o2 = np.zeros(4), np.zeros(4)
norms_of(m, x, 1, True, True, o1, o2, scratch(m, 4)[0])
print(repr(float(o1[1])))
"""


def _probe(root: Path) -> float:
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["PYTHONPATH"] = str(root)
    r = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    return float(r.stdout.strip().splitlines()[-1])


def test_an_edit_of_an_inlined_file_recompiles_its_cached_callers(tmp_path):
    # _norms (rhs.py, cached) inlines horner9 (controller.py).  With numba's own stamps
    # (the defining file's mtime and size) the second run loaded the cached _norms with
    # the old horner9 and printed the old value.
    root = tmp_path / "src"
    shutil.copytree(PKG, root / "fuzzybct", ignore=shutil.ignore_patterns("__pycache__"))
    before = _probe(root)
    assert before == _probe(root)                      # loaded from the cache: the same
    ctl = root / "fuzzybct" / "controller.py"
    text = ctl.read_text()
    old = "    return _fma(p, x, c[0])\n"
    assert text.count(old) == 1
    ctl.write_text(text.replace(old, "    return 2.0 * _fma(p, x, c[0])\n"))
    # Q(G^2) / P(G)^2 with both polynomials doubled: half the value
    assert _probe(root) == before / 2.0


def test_every_cached_kernel_function_is_stamped_by_the_package_sources(tmp_path):
    import fuzzybct.simulation  # noqa: F401 - imports the kernel modules
    from fuzzybct import controller
    from fuzzybct._kernel import loop, loop_adaptive, rhs, rng

    for disp in (loop.run_chunk, loop_adaptive.run_blocks, rhs.rhs_block_cached,
                 rng.grid_normals, controller.horner9):
        loc = disp._cache._impl._locator
        assert isinstance(loc, LOCATORS), (disp, type(loc))
        assert loc.get_source_stamp() == ("fuzzybct-sources", package_sources_hash())
    # the hash follows the text of the files that use numba, and only theirs
    (tmp_path / "a.py").write_text("import numba\nx = 1\n")
    (tmp_path / "b.py").write_text("y = 2\n")
    h0 = package_sources_hash(tmp_path)
    (tmp_path / "b.py").write_text("y = 3\n")
    assert package_sources_hash(tmp_path) == h0
    (tmp_path / "a.py").write_text("import numba\nx = 2\n")
    assert package_sources_hash(tmp_path) != h0


_SPECIALISATIONS = """
from fuzzybct.config import load_scenario
from fuzzybct.simulation import simulate
from fuzzybct._kernel import loop
for noise in ("pcg64", "philox"):
    simulate(load_scenario("vehicles"), paths=2, horizon=0.001, dt=1e-4, noise=noise,
             progress=False)
print(len(loop.run_chunk.signatures))
"""


def test_one_simulate_call_compiles_the_explicit_kernel_once():
    # The zero-step compile call and the real run used to pass `substeps` differently
    # (omitted / an int), two specialisations of the whole kernel: about 10 s more of
    # every first compile.  A fresh process, so that no other test's calls count.
    r = subprocess.run([sys.executable, "-c", _SPECIALISATIONS], capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split()[-1] == "1"
