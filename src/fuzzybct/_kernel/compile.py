"""Which compiled kernel runs a scenario, and on-disk caching of user models.

Every kernel function is a global ``numba.njit(cache=True)`` function: the
compiled code of a process is stored on disk (numba's cache, beside the
sources or in numba's user cache directory) and later processes load it.
Built-in agent models and leaders reach the kernel through a fixed dispatch
(:mod:`fuzzybct._kernel.models`), so one cached kernel serves every built-in
scenario.

A user's dynamics or leader function must be compiled into the kernel (it is
called inside the lane loops).  For numba's cache to work for it as well, the
kernel package is copied into a directory of the user cache
(``$FUZZYBCT_CACHE_DIR`` or ``~/.cache/fuzzybct/kernels``), with a ``models.py``
that imports the user's functions by module and name; the directory is named
by a hash of the kernel sources and of each user function's module, name and
source text.  A changed user function (or a new package version) gets a new
directory and is compiled once; an unchanged one loads from the cache.
"""

from __future__ import annotations

import hashlib
import importlib
import inspect
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numba

from fuzzybct.agents import BUILTIN_MODELS

from .models import BUILTIN_IDS, N_BUILTIN

__all__ = ["builtin_id", "kernel_for", "cache_root", "kernel_cached"]

_KERNEL_DIR = Path(__file__).resolve().parent
_LOADED: dict[str, object] = {}


def builtin_id(fn) -> int | None:
    """Kernel id of a built-in dynamics function, or None for a user function."""
    for name, bi in BUILTIN_MODELS.items():
        if bi.dynamics is fn:
            return BUILTIN_IDS[name]
    return None


def cache_root() -> Path:
    """Directory of generated kernel packages."""
    env = os.environ.get("FUZZYBCT_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "fuzzybct" / "kernels"


def _py_func(fn):
    return getattr(fn, "py_func", fn)


def _describe(fn) -> tuple[str, str, str]:
    """``(module, name, source hash)`` of a user function."""
    py = _py_func(fn)
    mod, name = py.__module__, py.__name__
    try:
        src = inspect.getsource(py)
    except (OSError, TypeError):
        src = repr(py.__code__.co_code) + repr(py.__code__.co_consts)
    return mod, name, hashlib.sha256(src.encode()).hexdigest()


def _kernel_sources_hash() -> str:
    # every package module that uses numba, not only the kernel's: the generated kernel
    # inlines the laws of controller.py, the FTPF, the fuzzy bases, ...
    from fuzzybct._numba_cache import package_sources_hash

    h = hashlib.sha256(package_sources_hash().encode())
    for p in sorted(_KERNEL_DIR.rglob("*.py")):
        h.update(str(p.relative_to(_KERNEL_DIR)).encode())
        h.update(p.read_bytes())
    h.update(numba.__version__.encode())
    return h.hexdigest()


def _models_source(users: list, leader) -> str:
    src = (_KERNEL_DIR / "models.py").read_text()
    lines = ["import numba as _nb", "from numba.core.registry import CPUDispatcher as _CD"]
    for k, fn in enumerate(users):
        mod, name, _ = _describe(fn)
        lines.append(f"from {mod} import {name} as _raw_user{k}")
        lines.append(f"_user{k} = _raw_user{k} if isinstance(_raw_user{k}, _CD) else "
                     f"_nb.njit(cache=True, error_model='numpy')(_raw_user{k})")
    if leader is not None:
        mod, name, _ = _describe(leader)
        lines.append(f"from {mod} import {name} as _raw_leader")
        lines.append("_leader = _raw_leader if isinstance(_raw_leader, _CD) else "
                     "_nb.njit(cache=True, error_model='numpy')(_raw_leader)")
    a, b = src.index("# <user-imports>"), src.index("# </user-imports>")
    src = src[:a] + "# <user-imports>\n" + "\n".join(lines) + "\n" + src[b:]
    body = ["    if k == %d:\n        _user%d(x, p, f, g)" % (k, k) for k in range(len(users))]
    old_dyn = '    """Call user model ``k`` (``k = id - N_BUILTIN``); none in this build."""\n    return None\n'
    new_dyn = '    """Call user model ``k`` (``k = id - N_BUILTIN``)."""\n' + "\n".join(body) + "\n"
    assert old_dyn in src
    src = src.replace(old_dyn, new_dyn if users else old_dyn)
    if leader is not None:
        old_l = '    """The user\'s leader ``(y_r(t), ydot_r(t))``; none in this build."""\n    return 0.0, 0.0\n'
        assert old_l in src
        src = src.replace(old_l, '    """The user\'s leader."""\n    return _leader(t)\n')
    return src


def _generate(key: str, users: list, leader) -> tuple[Path, str]:
    pkg = f"fuzzybct_kernel_{key[:20]}"
    root = cache_root() / pkg
    target = root / pkg
    if not (target / "loop.py").exists():
        root.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=root, prefix=".tmp-"))
        for p in _KERNEL_DIR.rglob("*.py"):
            rel = p.relative_to(_KERNEL_DIR)
            (tmp / rel.parent).mkdir(parents=True, exist_ok=True)
            text = _models_source(users, leader) if rel == Path("models.py") else p.read_text()
            (tmp / rel).write_text(text)
        try:
            os.replace(tmp, target)
        except OSError:  # another process won the race: use its copy
            import shutil
            shutil.rmtree(tmp, ignore_errors=True)
    return root, pkg


def kernel_for(sc):
    """The kernel module (with ``run_chunk``, ``init_filters``, ``rhs_once``) for a
    scenario, and each agent's model id.

    Returns
    -------
    module, list of int
    """
    users: list = []
    ids = []
    for a in sc.agents:
        bid = builtin_id(a.dynamics)
        if bid is None:
            keyed = [_describe(u) for u in users]
            d = _describe(a.dynamics)
            if d not in keyed:
                users.append(a.dynamics)
                keyed.append(d)
            bid = N_BUILTIN + keyed.index(d)
        ids.append(bid)
    leader = sc.leader.compiled_function()
    if not users and leader is None:
        from . import loop
        return loop, ids
    h = hashlib.sha256(_kernel_sources_hash().encode())
    for u in users:
        h.update(repr(_describe(u)).encode())
    if leader is not None:
        h.update(b"leader" + repr(_describe(leader)).encode())
    key = h.hexdigest()
    if key in _LOADED:
        return _LOADED[key], ids
    root, pkg = _generate(key, users, leader)
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    mod = importlib.import_module(f"{pkg}.loop")
    _LOADED[key] = mod
    return mod, ids


def kernel_cached(module, token=None) -> bool:
    """Whether numba's on-disk cache holds a compiled ``run_chunk`` of `module`; with a
    scheme `token` (:func:`fuzzybct._kernel.loop.scheme_token`), the kernel of that
    scheme (each explicit scheme compiles one of its own)."""
    try:
        cache = module.run_chunk._cache
        if not os.path.exists(os.path.join(cache._cache_path, cache._cache_file._index_name)):
            return False
        if token is None:
            return True
        import numba

        want = numba.typeof(token)
        return any(len(key[0]) > 1 and key[0][1] == want
                   for key in cache._cache_file._load_index())
    except Exception:  # noqa: BLE001 - used for a message only
        return False


class compile_notice:
    """Context manager: a spinner "compiling the kernel (first run, about N s)" on
    stderr while a kernel that is not in the disk cache compiles (``token``: the
    explicit loop's kernel of that scheme, see :func:`kernel_cached`).

    ``N`` is the duration of the last compile of the same loop measured on this machine
    (kept in ``compile_seconds.json`` of :func:`cache_root`), else :attr:`ESTIMATE_S`.
    """

    ESTIMATE_S = {"run_chunk": 25, "run_blocks": 70, "_init_filters_nb": 15}
    """First-compile seconds when none was measured here yet: the explicit lane loop
    (25 s CPU measured on the 2-core reference machine), the implicit loop and the
    initial filters of the implicit loop."""

    def __init__(self, module, token=None):
        self.module = module
        self.token = token
        self.status = None
        self.t0 = None
        fn = getattr(module, "run_chunk", None)
        self.key = getattr(_py_func(fn), "__name__", "run_chunk")

    @staticmethod
    def _file() -> Path:
        return cache_root() / "compile_seconds.json"

    def estimate(self) -> int:
        """Seconds the spinner announces (rounded up to 5 s)."""
        import json

        try:
            v = float(json.loads(self._file().read_text())[self.key])
        except (OSError, ValueError, KeyError, TypeError):
            v = float(self.ESTIMATE_S.get(self.key, 60))
        return int(5 * math.ceil(max(v, 1.0) / 5))

    def __enter__(self):
        if kernel_cached(self.module, self.token) or os.environ.get("FUZZYBCT_QUIET_COMPILE"):
            return self
        self.t0 = time.perf_counter()
        try:
            from rich.console import Console
            self.status = Console(stderr=True).status(
                f"compiling the kernel (first run, about {self.estimate()} s)")
            self.status.start()
        except Exception:  # noqa: BLE001 - the notice is cosmetic
            self.status = None
        return self

    def __exit__(self, exc_type, *exc):
        if self.status is not None:
            self.status.stop()
        if self.t0 is not None and exc_type is None:
            self._remember(time.perf_counter() - self.t0)
        return False

    def _remember(self, seconds: float) -> None:
        import json

        f = self._file()
        try:
            data = json.loads(f.read_text()) if f.exists() else {}
            if not isinstance(data, dict):
                data = {}
            data[self.key] = round(float(seconds), 1)
            f.parent.mkdir(parents=True, exist_ok=True)
            tmp = f.with_name(f".{f.name}.{os.getpid()}")
            tmp.write_text(json.dumps(data))
            os.replace(tmp, f)
        except (OSError, ValueError):  # the estimate is cosmetic: never fail a run
            pass

