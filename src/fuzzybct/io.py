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
  once (the temporary file is removed, the previous file stays).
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

import numpy as np
import xarray as xr

from fuzzybct.errors import ScenarioError

__all__ = ["check_output_path", "save_dataset", "save_mat", "load_result"]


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


@contextlib.contextmanager
def _sigint_deferred():
    """Hold back a first SIGINT until the block is done, then deliver it.

    Only in the main thread (signal handlers cannot be set elsewhere); a second
    SIGINT during the block is delivered at once.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    try:
        previous = signal.getsignal(signal.SIGINT)
    except (ValueError, OSError):  # pragma: no cover - no signals here
        yield
        return
    if previous in (signal.SIG_IGN, None):
        yield
        return
    pending = []

    def hold(signum, frame):
        if pending:
            signal.signal(signal.SIGINT, previous)
            raise KeyboardInterrupt
        pending.append(signum)

    signal.signal(signal.SIGINT, hold)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if pending:
        signal.raise_signal(signal.SIGINT)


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
