"""Numba's on-disk cache for this package, invalidated by any change of its compiled sources.

Numba stamps a cached function with its own source file's modification time and size
only.  The kernel inlines code from other files (``fuzzybct._kernel.loop.run_chunk``
holds the right-hand side of ``rhs.py``, the fast functions of ``fastmath.py``, the laws
of ``controller.py``, ...), so an edit of one of those left the cached caller running the
old code: silently, until its own file changed (measured: an implicit step kept the
previous ``theta.py`` inside the cached ``loop_adaptive.run_blocks``).  Here every cached
function defined in the package is stamped instead with a hash of the text of every
package module that uses numba, so any change there recompiles all of them, and nothing
else does.  The cache stays where numba puts it (``NUMBA_CACHE_DIR``, beside the sources,
or numba's user-wide directory).

Importing this module registers the locators; every package module that defines cached
functions imports it before it does (``fuzzybct._kernel`` for the kernel package).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from numba.core import caching

__all__ = ["package_sources_hash", "LOCATORS"]

_PKG = Path(__file__).resolve().parent
_STAMP: str | None = None


def package_sources_hash(root: Path = _PKG) -> str:
    """SHA-256 of the path and text of every ``.py`` file under `root` that uses numba.

    Parameters
    ----------
    root : Path
        The package directory (default: this package's).

    Returns
    -------
    str
        Hex digest.
    """
    h = hashlib.sha256()
    for p in sorted(Path(root).rglob("*.py")):
        if "__pycache__" in p.parts:
            continue
        text = p.read_bytes()
        if b"numba" not in text:
            continue
        h.update(p.relative_to(root).as_posix().encode())
        h.update(b"\0")
        h.update(text)
        h.update(b"\0")
    return h.hexdigest()


def _stamp() -> str:
    global _STAMP
    if _STAMP is None:
        _STAMP = package_sources_hash()
    return _STAMP


def _inside(py_file) -> bool:
    try:
        Path(py_file).resolve().relative_to(_PKG)
    except (ValueError, OSError):
        return False
    return True


class _PackageStamp:
    """Mixin: applies to the package's files only; the stamp is the sources' hash."""

    def get_source_stamp(self):
        return ("fuzzybct-sources", _stamp())

    @classmethod
    def from_function(cls, py_func, py_file):
        if not _inside(py_file):
            return None
        return super().from_function(py_func, py_file)


class PackageUserProvidedLocator(_PackageStamp, caching.UserProvidedCacheLocator):
    """``NUMBA_CACHE_DIR``, stamped by the package sources."""


class PackageInTreeLocator(_PackageStamp, caching.InTreeCacheLocator):
    """Beside the sources (``__pycache__``), stamped by the package sources."""


class PackageUserWideLocator(_PackageStamp, caching.UserWideCacheLocator):
    """Numba's user-wide cache directory, stamped by the package sources."""


LOCATORS = (PackageUserProvidedLocator, PackageInTreeLocator, PackageUserWideLocator)
"""Tried before numba's own locators, in numba's order."""


def _install() -> None:
    classes = caching.CacheImpl._locator_classes
    if list(classes[:len(LOCATORS)]) != list(LOCATORS):
        classes[0:0] = list(LOCATORS)


_install()
