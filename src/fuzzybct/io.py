"""Writing results: netCDF (and MATLAB .mat) files that are never half-written.

Every file is written to a temporary file ``.<name>.<random>.part`` in the
target folder, flushed to disk and renamed into place (``os.replace``, atomic
on POSIX), so a crash, a kill or a full disk during the write leaves any
previous file intact and never leaves a truncated file under the final name.

Notes
-----
* A netCDF file is first encoded in memory and then copied to the temporary
  file with plain writes: a full disk is then an ordinary ``OSError``
  (reported as a one-line :class:`~fuzzybct.errors.ScenarioError` naming the
  file and "No space left on device"), instead of an HDF5 failure deep in a
  library that leaves HDF5 objects in a broken state (seen to crash the
  interpreter at exit).  The memory cost is the size of the compressed file.
* A first Ctrl-C (SIGINT) that arrives while a file is being written is held
  back until the file is in place, then delivered; a second one interrupts at
  once (the temporary file is removed, the previous file stays).  SIGTERM and
  SIGHUP are held back in the same way where the program has a handler for
  them (``fuzzybct run`` has one); with the default action they end the
  process at once, which leaves the previous file intact (below).
* :func:`check_outputs` refuses, before any work, an output that is one of the
  inputs, ``--out`` equal to ``--mat``, a wrong extension, an existing file
  (without ``--overwrite``) and an unwritable folder.  :func:`output_lock`
  reserves an output name for one process (an exclusive ``flock`` on
  ``<name>.lock``), so that a second writer of the same name is refused at once
  rather than after its run; the lock goes with the process, even when it is
  killed, and the ``.lock`` file is removed when the lock is released.
* A writer killed outright (SIGKILL, power loss) may leave its temporary
  ``.<name>.*.part`` file behind, never a file under the final name.  Such
  debris is not removed automatically, since it may belong to another process
  writing the same name at that moment; delete it when no fuzzybct process is
  writing into the folder.
"""

from __future__ import annotations

import contextlib
import errno as _errno
import io as _io
import os
import re
import signal
import tempfile
import threading
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from fuzzybct.errors import ScenarioError

if TYPE_CHECKING:  # xarray is imported where it is used: the checks before a run stay fast
    import xarray as xr

__all__ = ["check_output_path", "check_outputs", "output_folder", "output_lock", "save_dataset",
           "save_mat", "load_result"]


def check_output_path(path, *, overwrite: bool = False, field: str = "--out") -> Path:
    """Refuse an output path that exists (without `overwrite`) or cannot be written.

    Parameters
    ----------
    path : str or Path
    overwrite : bool
    field : str
        Named in the error message.

    Returns
    -------
    Path

    Raises
    ------
    ScenarioError
    """
    path = Path(path)
    if path.is_dir():
        raise ScenarioError("is a directory, expected a file name", field=field, value=str(path))
    if path.exists() and not overwrite:
        raise ScenarioError("file exists; pass --overwrite to replace it", field=field,
                            value=str(path))
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise ScenarioError("the folder does not exist", field=field, value=str(path))
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ScenarioError("the folder is not writable", field=field, value=str(path))
    return path


def output_folder(out, names=(), *, overwrite: bool = False, field: str = "--out") -> list[Path]:
    """Make the output folder `out` and check each of the files `names` it will hold.

    The one "make the folder, refuse existing files" step of every writer that fills a
    folder (the studies, the sweep summary): everything is checked before anything is
    written.

    Parameters
    ----------
    out : str or Path
        The folder (created with its parents if missing).
    names : sequence of str
        File names inside `out` that the writer will write.
    overwrite : bool
        Allow replacing existing files.
    field : str
        Named in the error message.

    Returns
    -------
    list of Path
        ``out / name`` for each of `names`, in order.

    Raises
    ------
    ScenarioError
        If the folder cannot be created, or a file exists (without `overwrite`) or
        cannot be written (:func:`check_output_path`).
    """
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ScenarioError(f"cannot create the folder ({exc.strerror or exc})", field=field,
                            value=str(out)) from None
    return [check_output_path(out / name, overwrite=overwrite, field=field) for name in names]


_SUFFIXES = {"--out": (".nc", ".nc4"), "--mat": (".mat",)}


def check_outputs(out, *, mat=None, inputs=(), overwrite: bool = False) -> list[Path]:
    """Every check of the output files of ``fuzzybct run`` that can be made before any work.

    Parameters
    ----------
    out : str or Path
        The netCDF file (``--out``): must end in ``.nc`` (or ``.nc4``).
    mat : str or Path, optional
        The MATLAB file (``--mat``): must end in ``.mat`` and differ from `out`.
    inputs : iterable of str or Path
        Files the command reads (the scenario): no output may be one of them,
        whatever the overwrite flag (a hard link or a symbolic link counts).
    overwrite : bool

    Returns
    -------
    list of Path
        The outputs.

    Raises
    ------
    ScenarioError
    """
    outs = [("--out", Path(out))] + ([("--mat", Path(mat))] if mat is not None else [])
    for name, path in outs:  # the worst first: an output that would destroy an input
        for src in inputs:
            if _same_file(path, Path(src)):
                raise ScenarioError(f"is the input file {str(src)!r}: writing it would "
                                    "destroy the input", field=name, value=str(path))
    if mat is not None and _same_file(Path(out), Path(mat)):
        raise ScenarioError("is the same file as --out", field="--mat", value=str(mat))
    for name, path in outs:
        if path.suffix.lower() not in _SUFFIXES[name] and not path.is_dir():
            raise ScenarioError(f"the file name must end in {' or '.join(_SUFFIXES[name])}",
                                field=name, value=str(path))
    return [check_output_path(path, overwrite=overwrite, field=name) for name, path in outs]


def _same_file(a: Path, b: Path) -> bool:
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
        return a.resolve() == b.resolve()
    except OSError:
        return False


class output_lock:
    """Reserve output names for this process: an exclusive lock on ``<name>.lock``.

    A second process asking for a name that is held is refused at once
    (:class:`~fuzzybct.errors.ScenarioError` naming the holder's process id).
    The lock is a ``flock`` on the ``.lock`` file, so that it is released by
    the system when its holder dies (even by SIGKILL); a ``.lock`` file left
    behind by a killed holder is taken over.  The file is removed on release.

    Parameters
    ----------
    *paths : str or Path
        Output files.
    field : str or sequence of str
        Named in the error message (one per path).

    Examples
    --------
    >>> with output_lock("result.nc"):  # doctest: +SKIP
    ...     save_dataset(ds, "result.nc")
    """

    def __init__(self, *paths, field="--out"):
        self.paths = [Path(p) for p in paths]
        self.fields = [field] * len(paths) if isinstance(field, str) else list(field)
        self._held = []

    def __enter__(self):
        try:
            for path, name in zip(self.paths, self.fields):
                self._held.append(_acquire(path, name))
        except BaseException:
            self.release()
            raise
        return self

    def __exit__(self, *exc):
        self.release()
        return False

    def release(self) -> None:
        """Remove the ``.lock`` files and release the locks (idempotent)."""
        while self._held:
            lockpath, fd = self._held.pop()
            _unlink(lockpath)  # while still held: no one can have locked this file
            os.close(fd)
            if os.name == "nt":  # pragma: no cover - an open file cannot be removed there
                _unlink(lockpath)


def lock_path(path) -> Path:
    """The lock file of an output: ``<name>.lock`` beside it."""
    path = Path(path)
    return path.with_name(path.name + ".lock")


def _acquire(path: Path, field: str):
    lockpath = lock_path(path)
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX: an exclusively created file
        return _acquire_excl(lockpath, path, field)
    for _ in range(100):
        try:
            fd = os.open(lockpath, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as exc:
            raise ScenarioError(f"cannot create the lock file {str(lockpath)!r} "
                                f"({_reason(exc)})", field=field, value=str(path)) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            holder = _read_pid(fd)
            os.close(fd)
            if exc.errno not in (_errno.EWOULDBLOCK, _errno.EAGAIN, _errno.EACCES):
                raise ScenarioError(f"cannot lock {str(lockpath)!r} ({_reason(exc)})",
                                    field=field, value=str(path)) from None
            who = f"process {holder}" if holder else "another process"
            raise ScenarioError(f"is being written by {who} (it holds {lockpath.name}); "
                                "wait for it to finish or choose another name", field=field,
                                value=str(path)) from None
        # the holder before us may have removed the file between our open and our
        # lock: then we hold a lock on a file no one else will see; start again
        try:
            same = os.path.samestat(os.fstat(fd), os.stat(lockpath))
        except OSError:
            same = False
        if same:
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
            return lockpath, fd
        os.close(fd)
    raise ScenarioError(f"cannot lock {str(lockpath)!r} (it keeps being replaced)",
                        field=field, value=str(path))  # pragma: no cover


def _acquire_excl(lockpath: Path, path: Path, field: str):  # pragma: no cover - not POSIX
    """Without ``flock``: the lock is the existence of the file (a killed holder's stays)."""
    try:
        fd = os.open(lockpath, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o666)
    except FileExistsError:
        raise ScenarioError(f"is being written by another process (it holds {lockpath.name}; "
                            "remove that file if no fuzzybct process is running)",
                            field=field, value=str(path)) from None
    except OSError as exc:
        raise ScenarioError(f"cannot create the lock file {str(lockpath)!r} "
                            f"({_reason(exc)})", field=field, value=str(path)) from None
    os.write(fd, f"{os.getpid()}\n".encode())
    return lockpath, fd


def _read_pid(fd) -> int | None:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        return int(os.read(fd, 32).decode().strip() or 0) or None
    except (OSError, ValueError):
        return None


def _atomic_write(path: Path, writer) -> None:
    """Call ``writer(tmp)`` on a temporary file next to `path`, then rename it to `path`.

    Raises
    ------
    ScenarioError
        For any ``OSError`` (no permission, full disk, read-only file system):
        one line naming `path` and the system's reason; nothing is left under
        the final name and the temporary file is removed.
    """
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    tmp = None
    try:
        with _sigint_deferred():
            fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=folder)
            os.close(fd)
            writer(tmp)
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the usual permissions
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
            os.replace(tmp, path)
            tmp = None
            _fsync_folder(folder)
    except OSError as exc:
        if tmp is not None:
            _unlink(tmp)
        raise ScenarioError(f"could not write the file ({_reason(exc)}); nothing was "
                            "written under this name", field="output", value=str(path)) from None
    except BaseException:
        if tmp is not None:
            _unlink(tmp)
        raise


def _reason(exc: OSError) -> str:
    """The system's one-line reason for `exc` ("No space left on device").

    HDF5 errors arrive as ``OSError`` with a long text that embeds ``errno = 28``;
    the errno is preferred over that text.
    """
    code = exc.errno
    if code is None:
        m = re.search(r"errno = (\d+)", str(exc))
        code = int(m.group(1)) if m else None
    if code:
        try:
            return os.strerror(code)
        except ValueError:  # pragma: no cover - unknown errno
            pass
    return exc.strerror or str(exc) or type(exc).__name__


def _fsync_folder(folder: Path) -> None:
    """Make the rename durable (best effort: not every file system allows it)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


_DEFERRED = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP")
                  if hasattr(signal, n))


@contextlib.contextmanager
def _sigint_deferred():
    """Hold back a first SIGINT (or SIGTERM, SIGHUP) until the block is done, then deliver it.

    Only signals with a Python handler are held (SIGINT's is Python's own,
    which raises ``KeyboardInterrupt``); with the default action a signal ends
    the process at once.  Only in the main thread (signal handlers cannot be
    set elsewhere); a second signal during the block is delivered at once.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {}
    for sig in _DEFERRED:
        try:
            handler = signal.getsignal(sig)
        except (ValueError, OSError):  # pragma: no cover - no signals here
            continue
        if callable(handler):
            previous[sig] = handler
    if not previous:
        yield
        return
    pending = []

    def restore():
        for sig, handler in previous.items():
            signal.signal(sig, handler)

    def hold(signum, frame):
        if pending:
            restore()
            previous[signum](signum, frame)
            raise KeyboardInterrupt  # a handler that returns: interrupt the block anyway
        pending.append(signum)

    for sig in previous:
        signal.signal(sig, hold)
    try:
        yield
    finally:
        restore()
    if pending:
        signal.raise_signal(pending[0])


def _unlink(p):
    try:
        os.unlink(p)
    except OSError:
        pass


def _netcdf_bytes(ds: xr.Dataset, encoding: dict) -> bytes | None:
    """The netCDF-4 file of `ds` as bytes (None where this xarray cannot write to memory)."""
    buf = _io.BytesIO()
    try:
        ds.to_netcdf(buf, engine="h5netcdf", encoding=encoding)
    except (TypeError, NotImplementedError):  # pragma: no cover - older xarray
        return None
    return buf.getvalue()


def _write_bytes(tmp, data: bytes) -> None:
    with open(tmp, "wb") as fh:
        view = memoryview(data)
        while view:
            n = fh.write(view)
            if not n:  # pragma: no cover - a write that makes no progress
                raise OSError(_errno.EIO, os.strerror(_errno.EIO))
            view = view[n:]
        fh.flush()


def save_dataset(ds: xr.Dataset, path, *, overwrite: bool = False) -> Path:
    """Write a result as netCDF-4 (h5netcdf engine), atomically.

    Parameters
    ----------
    ds : xarray.Dataset
    path : str or Path
    overwrite : bool

    Returns
    -------
    Path

    Raises
    ------
    ScenarioError
        If the path exists (and not `overwrite`), is not writable, or the disk is full.
    """
    path = check_output_path(path, overwrite=overwrite)
    enc = {v: {"zlib": True, "complevel": 4} for v in ds.data_vars
           if ds[v].dtype.kind == "f" and ds[v].size > 1000}

    def writer(tmp):
        data = _netcdf_bytes(ds, enc)
        if data is None:  # pragma: no cover - older xarray: let h5netcdf write the file
            ds.to_netcdf(tmp, engine="h5netcdf", encoding=enc)
        else:
            _write_bytes(tmp, data)

    _atomic_write(path, writer)
    return path


def save_mat(ds: xr.Dataset, path, *, overwrite: bool = False) -> Path:
    """Write a result as a MATLAB ``.mat`` file (v5), atomically.

    Variables keep their names; their dimension order is recorded in a cell
    ``dims_<name>``; coordinates become vectors; attributes a struct ``attrs``.

    Parameters
    ----------
    ds : xarray.Dataset
    path : str or Path
    overwrite : bool

    Returns
    -------
    Path
    """
    from scipy.io import savemat

    from fuzzybct._metadata import mat_metadata

    path = check_output_path(path, overwrite=overwrite, field="--mat")
    out = {}
    for name, var in {**ds.coords, **ds.data_vars}.items():
        out[name] = np.asarray(var.values)
        out[f"dims_{name}"] = np.array(var.dims, dtype=object)
    out["attrs"] = {k: (v if not isinstance(v, (bool, np.bool_)) else int(v))
                    for k, v in ds.attrs.items()}
    out.update(mat_metadata(ds))  # structs units, long_names, descriptions

    def writer(tmp):
        with open(tmp, "wb") as fh:
            savemat(fh, out, do_compression=True, long_field_names=True)

    _atomic_write(path, writer)
    return path


def load_result(path) -> xr.Dataset:
    """Open a result file written by :func:`save_dataset` (fully loaded in memory).

    Parameters
    ----------
    path : str or Path
        A netCDF file written by fuzzybct.

    Returns
    -------
    xarray.Dataset

    Raises
    ------
    ScenarioError
        If the file does not exist or is not a fuzzybct result.
    """
    path = Path(path)
    if not path.is_file():
        raise ScenarioError("file not found", field="RESULT", value=str(path))
    import xarray as xr

    try:
        with xr.open_dataset(path, engine="h5netcdf") as ds:
            ds = ds.load()
    except Exception as exc:  # noqa: BLE001
        raise ScenarioError(f"not a readable netCDF file ({type(exc).__name__})",
                            field="RESULT", value=str(path)) from None
    if "fuzzybct_version" not in ds.attrs:
        raise ScenarioError("not a fuzzybct result (no fuzzybct_version attribute)",
                            field="RESULT", value=str(path))
    return ds
