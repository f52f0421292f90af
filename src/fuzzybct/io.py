"""Writing results: netCDF (and MATLAB .mat) files that are never half-written.

Every file is written to a temporary file in the target folder and renamed
into place (``os.replace``, atomic on POSIX), so a crash, a kill or a full disk
during the write leaves any previous file intact and never leaves a truncated
file under the final name.
"""

from __future__ import annotations

import os
import tempfile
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
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent or ".")
    os.close(fd)
    try:
        writer(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the usual permissions
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        _unlink(tmp)
        raise ScenarioError(f"could not write the file ({exc.strerror or exc}); nothing was "
                            "written under this name", field="output", value=str(path)) from None
    except BaseException:
        _unlink(tmp)
        raise


def _unlink(p):
    try:
        os.unlink(p)
    except OSError:
        pass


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
    _atomic_write(path, lambda tmp: ds.to_netcdf(tmp, engine="h5netcdf", encoding=enc))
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

    path = check_output_path(path, overwrite=overwrite, field="--mat")
    out = {}
    for name, var in {**ds.coords, **ds.data_vars}.items():
        out[name] = np.asarray(var.values)
        out[f"dims_{name}"] = np.array(var.dims, dtype=object)
    out["attrs"] = {k: (v if not isinstance(v, (bool, np.bool_)) else int(v))
                    for k, v in ds.attrs.items()}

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
