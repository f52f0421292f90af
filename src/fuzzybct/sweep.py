"""Parameter sweeps: one scenario, a grid of values, one Dataset of Monte Carlo summaries.

A sweep file (TOML) names a base scenario and a grid of dotted scenario keys::

    scenario = "vehicles"            # a built-in name, or a file next to this one
    description = "gain k against noise level"

    [grid]                           # one dimension per key, all combinations
    "controller.k" = [3, 5, 8]
    "simulation.noise_scale" = [0.0, 0.1]

    [run]                            # the same for every grid point
    paths = 4
    horizon = 2.0
    dt = 1e-5
    seed = 0
    record_every = 0.01

Every grid point is the base scenario's TOML with the dotted keys replaced,
validated by :func:`fuzzybct.config.parse_scenario` before anything runs (a
refused value is reported with the sweep file, the grid key and the value),
simulated with :func:`fuzzybct.simulation.simulate` and reduced by
:func:`summarize` to Monte Carlo summaries.  The summaries are gathered into
one :class:`xarray.Dataset` with one dimension per grid key (and ``agent``)
and written as netCDF (atomically, :func:`fuzzybct.io.save_dataset`).

Nothing is lost when a run stops early: each finished point is saved at once
as ``<out stem>.points/<hash>.nc`` next to the output, where ``<hash>`` is a
digest of the point's complete scenario, the ``[run]`` settings and the
package version.  A rerun of the same sweep skips the points already there
(a changed base scenario or ``[run]`` changes the digests, so stale points are
never reused; points added to a grid reuse the old ones).  A point whose
simulation raises is recorded as failed, with NaN summaries and the error text
in the variable ``error``; failed points are tried again by a rerun.  Paths
that leave the funnel or diverge are results, not failures: they show in
``funnel_exit_probability`` and ``divergence_probability``.

``[run]`` keys: ``paths`` (1), ``seed`` (0; every grid point uses the same
seed, i.e. common random numbers across the grid), ``horizon``, ``dt``,
``record_every`` (0.01 s: the summaries are running statistics over every
step, so a coarse sampling only saves memory), ``noise_scale``, ``method``
(these five replace the base's ``[simulation]`` values; a key given here may
not also be a grid key), ``on_funnel_exit`` ("stop"), ``ftpf`` ("improved")
and ``brownian_substeps`` (1), as in :func:`fuzzybct.simulation.simulate`.

The points run in parallel with Dask's local process scheduler (``workers``
processes, started with "spawn"; each compiles the kernel once, about 20 s,
and uses ``cpus // workers`` numba threads; without the optional ``dask``
extra the standard library's process pool does the same); ``workers=1`` runs
them one after the other in this process.
"""

from __future__ import annotations

import copy
import difflib
import hashlib
import json
import math
import os
import time as _time
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin

import numpy as np
import xarray as xr
from pydantic import BaseModel, ConfigDict, ValidationError

from fuzzybct import __version__
from fuzzybct import stats as _stats
from fuzzybct.config import ScenarioCfg, builtin_scenarios, parse_scenario
from fuzzybct.errors import ScenarioError

__all__ = ["Sweep", "SweepPoint", "load_sweep", "parse_sweep", "run_sweep", "summarize",
           "points_folder", "builtin_sweeps"]

Num = Union[int, float]

Z95 = 1.959963984540054
"""The 0.975 quantile of the standard normal distribution (Wilson intervals)."""

_RUN_TO_SIMULATION = ("horizon", "dt", "record_every", "noise_scale", "method")
MAX_POINTS = 10_000
"""Most grid points one sweep may have (each is validated before anything runs)."""
DEFAULT_RECORD_EVERY = 0.01
"""Sampling interval [s] of a sweep's simulations unless ``[run]`` or the grid sets one."""


# ---------------------------------------------------------------------------
# Schema of a sweep file
# ---------------------------------------------------------------------------


class _Base(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class RunCfg(_Base):
    """``[run]``: settings shared by every grid point."""

    paths: int = 1
    seed: int = 0
    horizon: Num | None = None
    dt: Num | None = None
    record_every: Num | None = None
    noise_scale: Num | None = None
    method: str | None = None
    on_funnel_exit: Literal["stop", "saturate"] = "stop"
    ftpf: Literal["improved", "classic"] = "improved"
    brownian_substeps: int = 1


class SweepCfg(_Base):
    """The whole sweep file."""

    scenario: str
    description: str = ""
    grid: dict[str, Any]
    run: RunCfg = RunCfg()


# ---------------------------------------------------------------------------
# A validated sweep
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class SweepPoint:
    """One grid point.

    Attributes
    ----------
    index : tuple of int
        Position along each grid dimension.
    assignment : dict
        Grid key -> value at this point.
    scenario : dict
        The point's complete scenario (TOML-ready, ``[run]`` applied).
    digest : str
        Identifies the point's result (scenario, ``[run]``, package version).
    n_agents : int
    """

    index: tuple
    assignment: dict
    scenario: dict
    digest: str
    n_agents: int

    def label(self) -> str:
        """``"controller.k = 3, simulation.noise_scale = 0.1"``."""
        return ", ".join(f"{k} = {_text(v)}" for k, v in self.assignment.items())


@dataclass(frozen=True)
class Sweep:
    """A sweep file, validated: every grid point parses as a scenario.

    Attributes
    ----------
    source : str
        The sweep file (named in messages).
    text : str
        Its TOML text.
    scenario : str
        The base scenario as written in the file.
    base_source : str
        Where the base scenario was read from.
    description : str
    keys : tuple of str
        Grid keys, in file order (the dataset's dimensions).
    values : tuple of tuple
        The values of each key, in file order.
    coords : tuple of ndarray
        The coordinate of each dimension (numbers or strings; values that are
        lists or tables appear as their JSON text).
    run : dict
        ``paths``, ``seed``, ``on_funnel_exit``, ``ftpf``, ``brownian_substeps``.
    simulation : dict
        The ``[simulation]`` values shared by every point (base and ``[run]``;
        grid keys left out).
    points : tuple of SweepPoint
        Every combination, the last key varying fastest.
    """

    source: str
    text: str
    scenario: str
    base_source: str
    description: str
    keys: tuple
    values: tuple
    coords: tuple
    run: dict
    simulation: dict
    points: tuple

    @property
    def shape(self) -> tuple:
        """Number of values of each grid key."""
        return tuple(len(v) for v in self.values)


# ---------------------------------------------------------------------------
# Loading and validation
# ---------------------------------------------------------------------------


def builtin_sweeps() -> list[str]:
    """Names of the example sweeps shipped in ``fuzzybct/scenarios/sweeps/``."""
    folder = resources.files("fuzzybct.scenarios") / "sweeps"
    if not folder.is_dir():  # pragma: no cover - an installation without them
        return []
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def load_sweep(path) -> Sweep:
    """Read and validate a sweep file (or a built-in sweep by name).

    Parameters
    ----------
    path : str or Path
        A TOML file, or the name of a built-in sweep (:func:`builtin_sweeps`).

    Returns
    -------
    Sweep

    Raises
    ------
    ScenarioError
        For a missing or unreadable file, a TOML syntax error, an unknown key
        (with the closest valid one), a grid key that is not a scenario field,
        an empty or repeated grid value, or any grid point that the scenario
        schema refuses (naming the sweep file, the grid key and the value).
    """
    p = Path(path)
    if p.suffix != ".toml" and not p.exists():
        res = resources.files("fuzzybct.scenarios") / "sweeps" / f"{path}.toml"
        if res.is_file():
            text, source, base_dir = res.read_text(encoding="utf-8"), str(path), None
        else:
            close = difflib.get_close_matches(str(path), builtin_sweeps(), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ScenarioError(f"no such file or built-in sweep{hint}; built-in: "
                                f"{', '.join(builtin_sweeps()) or 'none'}", source=str(path))
    else:
        try:
            text = p.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise ScenarioError("file not found", source=str(p)) from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ScenarioError(f"cannot read file ({exc})", source=str(p)) from None
        source, base_dir = str(p), p.parent
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"TOML syntax error: {exc}", source=source) from None
    return parse_sweep(data, source=source, base_dir=base_dir, text=text)


def parse_sweep(data: dict, source: str = "<dict>", base_dir=None, text: str | None = None
                ) -> Sweep:
    """Validate a sweep given as a dict (the parsed TOML).

    Parameters
    ----------
    data : dict
    source : str
        Named in error messages.
    base_dir : Path, optional
        Folder against which a relative base-scenario file is resolved
        (default: the working directory).
    text : str, optional
        The TOML text (recorded in the result); default: `data` written as TOML.

    Returns
    -------
    Sweep

    Raises
    ------
    ScenarioError
        See :func:`load_sweep`.
    """
    try:
        return _parse(data, source, base_dir, text)
    except ScenarioError as err:
        if err.source is None:
            raise err.with_source(source) from None
        raise


def _parse(data, source, base_dir, text) -> Sweep:
    if not isinstance(data, dict):
        raise ScenarioError("a sweep must be a TOML table")
    try:
        cfg = SweepCfg.model_validate(data)
    except ValidationError as exc:
        raise _pydantic_to_error(exc, data) from None
    run = cfg.run
    for name, value, low in (("paths", run.paths, 1), ("seed", run.seed, 0),
                             ("brownian_substeps", run.brownian_substeps, 1)):
        if value < low:
            raise ScenarioError(f"must be >= {low}", field=f"run.{name}", value=value)
    # the grid ---------------------------------------------------------------
    if not cfg.grid:
        raise ScenarioError("needs at least one key (a dotted scenario field such as "
                            "\"controller.k\") with a list of values", field="grid")
    fields = _scenario_fields()
    keys, values, coords = [], [], []
    for key, vals in cfg.grid.items():
        if key not in fields:
            close = difflib.get_close_matches(key, sorted(fields), n=1, cutoff=0.6)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ScenarioError(f"not a scenario field{hint} (a grid key is a dotted path "
                                "such as \"controller.k\" or \"simulation.noise_scale\")",
                                field="grid", value=key)
        if isinstance(vals, dict):
            raise ScenarioError("a grid key needs a list of values, not a table (quote "
                                "the dotted key: \"controller.k\" = [...])",
                                field=f"grid.{key}")
        if not isinstance(vals, list):
            raise ScenarioError("must be a list of values", field=f"grid.{key}", value=vals)
        if not vals:
            raise ScenarioError("must not be empty (give at least one value)",
                                field=f"grid.{key}", value=vals)
        sim_key = key.removeprefix("simulation.")
        if key.startswith("simulation.") and getattr(run, sim_key, None) is not None:
            raise ScenarioError(f"is also set in [run] ({sim_key} = "
                                f"{_text(getattr(run, sim_key))}): give it in one place",
                                field=f"grid.{key}")
        coord = _coordinate(vals)
        seen = {}
        for v, c in zip(vals, coord.tolist()):
            if c in seen:
                raise ScenarioError(f"the value {_text(v)} appears twice",
                                    field=f"grid.{key}", value=vals)
            seen[c] = v
        keys.append(key)
        values.append(tuple(vals))
        coords.append(coord)
    n_points = math.prod(len(v) for v in values)
    if n_points > MAX_POINTS:
        raise ScenarioError(f"has {n_points} points ("
                            + " x ".join(str(len(v)) for v in values)
                            + f"), more than {MAX_POINTS}: split the sweep", field="grid")
    # the base scenario ----------------------------------------------------------
    base, base_source = _base_scenario(cfg.scenario, base_dir)
    try:
        parse_scenario(copy.deepcopy(base), source=base_source)
    except ScenarioError as err:
        raise ScenarioError(f"the base scenario is refused: {err}", field="scenario",
                            value=cfg.scenario) from None
    sim = base.setdefault("simulation", {})
    if run.record_every is None and "simulation.record_every" not in keys:
        sim["record_every"] = DEFAULT_RECORD_EVERY
    for name in _RUN_TO_SIMULATION:
        if getattr(run, name) is not None:
            sim[name] = getattr(run, name)
    try:
        parse_scenario(copy.deepcopy(base), source=base_source)
    except ScenarioError as err:
        name = (err.field or "").removeprefix("simulation.")
        if name in _RUN_TO_SIMULATION and getattr(run, name) is not None:
            raise ScenarioError(f"refused by the scenario {cfg.scenario!r}: {err.rule}",
                                field=f"run.{name}", value=getattr(run, name)) from None
        raise ScenarioError(f"with [run] applied, the scenario {cfg.scenario!r} is refused: "
                            f"{_inner(err)}", field="run") from None
    simulation = {k: v for k, v in sim.items() if f"simulation.{k}" not in keys}
    run_settings = {"paths": run.paths, "seed": run.seed, "on_funnel_exit": run.on_funnel_exit,
                    "ftpf": run.ftpf, "brownian_substeps": run.brownian_substeps}
    # every grid point, before anything runs --------------------------------------
    points = []
    for index in np.ndindex(*(len(v) for v in values)):
        assignment = {k: values[d][index[d]] for d, k in enumerate(keys)}
        point = copy.deepcopy(base)
        for k, v in assignment.items():
            _assign(point, k, copy.deepcopy(v))
        try:
            sc = parse_scenario(copy.deepcopy(point), source=base_source)
            if run.ftpf == "classic":
                sc.replace(ftpf="classic")
        except ScenarioError as err:
            raise _point_error(err, assignment, cfg.scenario) from None
        digest = _digest(point, run_settings)
        points.append(SweepPoint(index=tuple(int(i) for i in index), assignment=assignment,
                                 scenario=point, digest=digest, n_agents=sc.n_agents))
    if text is None:
        import tomli_w

        text = tomli_w.dumps(data)
    return Sweep(source=source, text=text, scenario=cfg.scenario, base_source=base_source,
                 description=cfg.description, keys=tuple(keys), values=tuple(values),
                 coords=tuple(coords), run=run_settings, simulation=simulation,
                 points=tuple(points))


def _point_error(err: ScenarioError, assignment: dict, base: str) -> ScenarioError:
    """Attribute a scenario's refusal to the grid key it concerns (or to the whole point)."""
    field = err.field or ""
    for key, value in assignment.items():
        if field == key or field.startswith(key + ".") or field.startswith(key + "["):
            where = "" if field == key else f" at {field}"
            others = {k: v for k, v in assignment.items() if k != key}
            at = (" (grid point " + ", ".join(f"{k} = {_text(v)}" for k, v in others.items())
                  + ")") if others else ""
            return ScenarioError(f"refused by the scenario {base!r}{where}: {err.rule}{at}",
                                 field=f"grid.{key}", value=value)
    label = ", ".join(f"{k} = {_text(v)}" for k, v in assignment.items())
    return ScenarioError(f"the scenario {base!r} is refused at the grid point {label}: "
                         f"{_inner(err)}", field="grid")


def _inner(err: ScenarioError) -> str:
    """An error's text without its source (the base scenario's name)."""
    kw = {"value": err.value} if err.has_value else {}
    return str(ScenarioError(err.rule, field=err.field, **kw))


def _base_scenario(name: str, base_dir) -> tuple[dict, str]:
    """The base scenario's raw dict and the name of where it came from."""
    p = Path(name)
    if p.suffix == ".toml" or len(p.parts) > 1:
        if not p.is_absolute() and base_dir is not None:
            p = Path(base_dir) / p
        try:
            text = p.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise ScenarioError("the base scenario file is not found", field="scenario",
                                value=name) from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ScenarioError(f"cannot read the base scenario ({exc})", field="scenario",
                                value=name) from None
        source = str(p)
    else:
        res = resources.files("fuzzybct.scenarios") / f"{name}.toml"
        if not res.is_file():
            close = difflib.get_close_matches(name, builtin_scenarios(), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ScenarioError(f"no such built-in scenario{hint}; built-in: "
                                f"{', '.join(builtin_scenarios())} (or give a .toml file)",
                                field="scenario", value=name)
        text, source = res.read_text(encoding="utf-8"), name
    try:
        return tomllib.loads(text), source
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"TOML syntax error in the base scenario: {exc}",
                            field="scenario", value=name) from None


def _scenario_fields() -> set[str]:
    """Every dotted key a grid may set: the tables and fields of the scenario schema."""
    out: set[str] = set()

    def walk(model, prefix):
        for name, f in model.model_fields.items():
            key = prefix + (f.alias or name)
            out.add(key)
            sub = _table_model(f.annotation)
            if sub is not None:
                walk(sub, key + ".")

    walk(ScenarioCfg, "")
    return out


def _table_model(annotation):
    """The model of a table field (``X`` or ``X | None``); None for lists and values."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    if get_origin(annotation) is Union or type(annotation).__name__ == "UnionType":
        for arg in get_args(annotation):
            if isinstance(arg, type) and issubclass(arg, BaseModel):
                return arg
    return None


def _assign(d: dict, key: str, value) -> None:
    parts = key.split(".")
    for part in parts[:-1]:
        sub = d.get(part)
        if not isinstance(sub, dict):
            sub = d[part] = {}
        d = sub
    d[parts[-1]] = value


def _coordinate(vals: list) -> np.ndarray:
    """Coordinate values of a grid dimension: numbers, strings or JSON text."""
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
        if all(isinstance(v, int) for v in vals):
            return np.asarray(vals, dtype=np.int64)
        return np.asarray(vals, dtype=np.float64)
    if all(isinstance(v, str) for v in vals):
        return np.asarray(vals, dtype=object)
    return np.asarray([json.dumps(v, sort_keys=True, default=str) for v in vals], dtype=object)


def _digest(point: dict, run: dict) -> str:
    blob = json.dumps({"scenario": point, "run": run, "fuzzybct": __version__},
                      sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def _text(v) -> str:
    return json.dumps(v, default=str) if not isinstance(v, str) else repr(v)


def _pydantic_to_error(exc: ValidationError, data) -> ScenarioError:
    errors = exc.errors()
    unknown = [e for e in errors if e["type"] == "extra_forbidden"]
    first = unknown[0] if unknown else errors[0]
    loc = [p for p in first["loc"] if not isinstance(p, int)]
    if first["type"] == "extra_forbidden":
        parent = RunCfg if loc[:1] == ["run"] else SweepCfg
        valid = sorted(parent.model_fields)
        key = str(loc[-1])
        close = difflib.get_close_matches(key, valid, n=1, cutoff=0.5)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        where = ".".join(map(str, loc[:-1])) or "top level"
        return ScenarioError(f"unknown key {key!r} in [{where}]{hint} (valid keys: "
                             f"{', '.join(valid)})", field=".".join(map(str, loc)))
    field = ".".join(map(str, loc[:2]))
    if first["type"] == "missing":
        return ScenarioError("required key is missing", field=field)
    same = [e for e in errors if ".".join(map(str, e["loc"][:2])) == field]
    expected = sorted({_expected(e) for e in same})
    kw = {"value": first["input"]} if "input" in first else {}
    return ScenarioError(f"wrong type or value: expected {' or '.join(expected)}",
                         field=field, **kw)


def _expected(err) -> str:
    t = err["type"]
    if t == "literal_error":
        return "one of " + str((err.get("ctx") or {}).get("expected", "the allowed values"))
    return {"float_type": "a number", "int_type": "an integer", "int_from_float": "an integer",
            "string_type": "a string", "dict_type": "a table", "model_type": "a table",
            "model_attributes_type": "a table", "list_type": "a list"}.get(t, err.get("msg", t))


# ---------------------------------------------------------------------------
# Reducing one simulation to summaries
# ---------------------------------------------------------------------------


def summarize(ds: xr.Dataset) -> xr.Dataset:
    """Monte Carlo summaries of one point: :func:`fuzzybct.stats.summarize`.

    Parameters
    ----------
    ds : xarray.Dataset
        A result of :func:`fuzzybct.simulation.simulate`.

    Returns
    -------
    xarray.Dataset
        See :func:`fuzzybct.stats.summarize` (the same rule for stopped paths
        as the report's claims table).
    """
    return _stats.summarize(ds)


def _failed_summary(n_agents: int) -> xr.Dataset:
    """The summary of a point whose simulation raised: every value NaN, no paths."""
    nan = np.full((1, n_agents), np.nan)
    proto = xr.Dataset({"max_abs_z_after_settling": (("path", "agent"), nan),
                        "max_abs_u": (("path", "agent"), nan),
                        "funnel_exit_time": (("path",), [np.nan]),
                        "diverged_time": (("path",), [np.nan])})
    out = summarize(proto)
    for name, var in out.data_vars.items():
        if var.dtype.kind == "f":
            out[name] = var.copy(data=np.full(var.shape, np.nan))
    return out


# ---------------------------------------------------------------------------
# Running
# ---------------------------------------------------------------------------


def points_folder(out) -> Path:
    """Where the per-point files of a sweep written to `out` live.

    Parameters
    ----------
    out : str or Path
        The sweep's output file (``results.nc``).

    Returns
    -------
    Path
        ``results.points`` in the folder of `out`.
    """
    out = Path(out)
    return out.with_name(out.stem + ".points") if out.suffix else out.with_name(
        out.name + ".points")


def _point_file(folder: Path, point: SweepPoint) -> Path:
    return folder / f"{point.digest}.nc"


def _run_point(task: dict) -> dict:
    """Simulate one grid point, save its summary, return its status (runs in a worker)."""
    from fuzzybct import simulation as simmod
    from fuzzybct.io import save_dataset

    t0 = _time.perf_counter()
    error = ""
    try:
        sc = parse_scenario(copy.deepcopy(task["scenario"]), source=task["source"])
        run = task["run"]
        ds = simmod.simulate(sc, paths=run["paths"], seed=run["seed"],
                             on_funnel_exit=run["on_funnel_exit"], ftpf=run["ftpf"],
                             brownian_substeps=run["brownian_substeps"],
                             threads=task["threads"], progress=False)
    except Exception as exc:  # noqa: BLE001 - a failing point must not end the sweep
        error = " ".join(f"{type(exc).__name__}: {exc}".split())[:1000]
        summary = _failed_summary(task["n_agents"])
    else:
        if ds.attrs.get("partial"):
            raise KeyboardInterrupt  # an interrupted point is not a result: a rerun redoes it
        summary = summarize(ds)
        del ds
    summary.attrs.update({
        "title": "fuzzybct sweep point", "status": "failed" if error else "ok",
        "error": error, "point": json.dumps(task["assignment"], default=str),
        "point_digest": task["digest"], "scenario_toml": _toml(task["scenario"]),
        "fuzzybct_version": __version__, "elapsed_s": _time.perf_counter() - t0,
    })
    save_dataset(summary, task["file"], overwrite=True)
    return {"digest": task["digest"], "status": summary.attrs["status"], "error": error,
            "elapsed_s": summary.attrs["elapsed_s"]}


def _toml(d: dict) -> str:
    import tomli_w

    return tomli_w.dumps(d)


def _finished(file: Path, digest: str) -> bool:
    """Whether `file` holds the finished, successful result of the point `digest`."""
    if not file.is_file():
        return False
    try:
        with xr.open_dataset(file, engine="h5netcdf") as ds:
            return ds.attrs.get("point_digest") == digest and ds.attrs.get("status") == "ok"
    except Exception:  # noqa: BLE001 - an unreadable file is simply redone
        return False


def run_sweep(sweep, out, *, workers: int = 2, overwrite: bool = False,
              progress: bool | None = None) -> xr.Dataset:
    """Run every point of a sweep and write the gathered summaries as netCDF.

    Parameters
    ----------
    sweep : str, Path, dict or Sweep
        A sweep file, a built-in sweep name, a dict (parsed TOML) or a loaded sweep.
    out : str or Path
        The netCDF file to write.  Per-point files go to
        :func:`points_folder` ``(out)``, created if missing.
    workers : int
        Worker processes (Dask's local process scheduler, or the standard
        library's process pool without the ``dask`` extra); 1 runs the points
        one after the other in this process.
    overwrite : bool
        Replace an existing `out` (finished points are reused either way).
    progress : bool, optional
        Report points as they finish on stderr (a rich progress bar on a
        terminal, one line per point otherwise); default: yes.

    Returns
    -------
    xarray.Dataset
        Dimensions: one per grid key (named by :func:`dim_name` of the key,
        ``controller_k`` for ``controller.k``, with the key in the coordinate's
        ``key`` attribute; coordinates the grid values) and ``agent``; the
        variables of :func:`summarize`, plus
        ``status`` ("ok" or "failed"), ``error`` (the exception's text for a
        failed point, "" otherwise) and ``point_digest`` (the per-point file's
        name).  Attributes record the sweep file, the base scenario and the
        ``[run]`` settings.

    Raises
    ------
    ScenarioError
        For an invalid sweep (before anything runs), an unusable `out`, bad
        `workers`, or a file that cannot be written.
    KeyboardInterrupt
        On Ctrl-C; the finished points stay in the points folder and a rerun
        resumes.
    """
    from fuzzybct.io import check_output_path, save_dataset

    if isinstance(sweep, Sweep):
        sw = sweep
    elif isinstance(sweep, dict):
        sw = parse_sweep(sweep)
    else:
        sw = load_sweep(sweep)
    ncpu = os.cpu_count() or 1
    if isinstance(workers, bool) or int(workers) != workers or not 1 <= workers <= ncpu:
        raise ScenarioError(f"must be an integer in 1..{ncpu} (the number of CPUs)",
                            field="--workers", value=workers)
    workers = int(workers)
    out = check_output_path(out, overwrite=overwrite)
    folder = points_folder(out)
    if folder.exists() and not folder.is_dir():
        raise ScenarioError("the per-point folder's name is taken by a file",
                            field="--out", value=str(folder))
    folder.mkdir(exist_ok=True)

    todo = [p for p in sw.points if not _finished(_point_file(folder, p), p.digest)]
    threads = None
    if workers > 1:
        import numba

        threads = max(1, int(numba.config.NUMBA_NUM_THREADS) // workers)
    tasks = [{"scenario": p.scenario, "source": f"{sw.base_source} ({p.label()})",
              "run": sw.run, "threads": threads, "n_agents": p.n_agents,
              "assignment": p.assignment, "digest": p.digest,
              "file": str(_point_file(folder, p))} for p in todo]
    labels = {p.digest: p.label() for p in todo}
    reporter = _Reporter(len(sw.points), len(sw.points) - len(todo), progress)
    try:
        if tasks:
            _compute(tasks, workers, reporter, labels)
    finally:
        reporter.close()
    ds = _gather(sw, folder)
    save_dataset(ds, out, overwrite=overwrite)
    return ds


def _compute(tasks, workers, reporter, labels) -> None:
    """Run the tasks: in this process (``workers == 1``) or in worker processes."""
    def report(result):
        reporter.done(labels.get(result["digest"], ""), result)

    if workers == 1:
        for t in tasks:
            report(_run_point(t))
        return
    try:
        import dask
        from dask.callbacks import Callback
    except ImportError:  # the optional extra is not installed: the standard library
        _compute_futures(tasks, workers, report)
        return

    def posttask(key, result, dsk, state, worker_id):
        if isinstance(result, dict) and "digest" in result:
            report(result)

    run = dask.delayed(_run_point, pure=False)
    delayed = [run(t, dask_key_name=f"point-{t['digest']}") for t in tasks]
    with Callback(posttask=posttask):
        # chunksize=1: hand out one point at a time, so that points finish (and are
        # saved and reported) one by one and the workers stay balanced
        dask.compute(*delayed, scheduler="processes", num_workers=workers, chunksize=1)


def _compute_futures(tasks, workers, report) -> None:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    ex = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))
    try:
        for fut in as_completed([ex.submit(_run_point, t) for t in tasks]):
            report(fut.result())
    finally:
        ex.shutdown(wait=True, cancel_futures=True)


class _Reporter:
    """Progress of a sweep on stderr: a rich bar on a terminal, else one line per point."""

    def __init__(self, total: int, already: int, enabled: bool | None):
        from rich.console import Console

        self.total, self.count = total, already
        self.enabled = enabled is not False
        self.console = Console(stderr=True, highlight=False)
        self.bar = None
        if not self.enabled:
            return
        if already:
            self.console.print(f"sweep: {already} of {total} points already done, "
                               "skipped", markup=False)
        if self.console.is_terminal and already < total:
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                                       TimeElapsedColumn, TimeRemainingColumn)

            self.bar = Progress(TextColumn("sweep"), BarColumn(), MofNCompleteColumn(),
                                TimeElapsedColumn(), TimeRemainingColumn(),
                                TextColumn("{task.description}"), console=self.console)
            self.bar.start()
            self.task = self.bar.add_task("", total=total, completed=already)

    def done(self, label: str, result: dict) -> None:
        self.count += 1
        if not self.enabled:
            return
        state = "ok" if result["status"] == "ok" else f"FAILED ({result['error']})"
        line = f"point {self.count}/{self.total} {label}: {state} ({result['elapsed_s']:.1f} s)"
        if self.bar is not None:
            self.bar.update(self.task, completed=self.count, description=label)
            if result["status"] != "ok":
                self.bar.console.print(line, markup=False)
        else:
            self.console.print(line, markup=False, soft_wrap=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()
            self.bar = None


def dim_name(key: str) -> str:
    """The dataset dimension of a dotted grid key: ``"controller.k"`` -> ``"controller_k"``.

    Parameters
    ----------
    key : str
        A dotted scenario key of the grid.

    Returns
    -------
    str
        A Python identifier (the key is kept in the coordinate's ``key`` attribute).
    """
    return "".join(c if c.isalnum() or c == "_" else "_" for c in key).strip("_")


def _gather(sw: Sweep, folder: Path) -> xr.Dataset:
    """One Dataset from the per-point files of every point of `sw`."""
    from fuzzybct.io import load_result

    shape = sw.shape
    n_agents = max(p.n_agents for p in sw.points)
    data: dict[str, np.ndarray] = {}
    attrs: dict[str, dict] = {}
    status = np.full(shape, "missing", dtype=object)
    error = np.full(shape, "", dtype=object)
    digest = np.full(shape, "", dtype=object)
    for p in sw.points:
        file = _point_file(folder, p)
        try:
            s = load_result(file)
        except ScenarioError:
            continue  # not finished (only after an interruption): stays NaN, "missing"
        if s.attrs.get("point_digest") != p.digest:
            continue
        status[p.index] = s.attrs.get("status", "missing")
        error[p.index] = s.attrs.get("error", "")
        digest[p.index] = p.digest
        for name, var in s.data_vars.items():
            if name not in data:
                extra = (n_agents,) if "agent" in var.dims else ()
                fill = 0 if var.dtype.kind in "iu" else np.nan
                data[name] = np.full(shape + extra, fill, dtype=var.dtype)
                attrs[name] = dict(var.attrs)
            if "agent" in var.dims:
                data[name][p.index + (slice(0, var.sizes["agent"]),)] = var.values
            else:
                data[name][p.index] = var.values
    dims = tuple(dim_name(k) for k in sw.keys)  # identifiers: ds.controller_k works
    variables = {name: (dims + (("agent",) if arr.ndim > len(dims) else ()), arr, attrs[name])
                 for name, arr in data.items()}
    variables["status"] = (dims, status, {"long_name": "ok, failed (see error) or missing"})
    variables["error"] = (dims, error, {"long_name": "the exception of a failed point"})
    variables["point_digest"] = (dims, digest, {
        "long_name": "name of the per-point file in the points folder"})
    coords = {dim_name(k): (dim_name(k), c, {"long_name": f"grid values of {k}", "key": k})
              for k, c in zip(sw.keys, sw.coords)}
    coords["agent"] = np.arange(1, n_agents + 1)
    n_failed = int((status == "failed").sum())
    ds = xr.Dataset(variables, coords=coords, attrs={
        "title": f"fuzzybct sweep of scenario {sw.scenario!r}",
        "sweep_source": sw.source, "sweep_toml": sw.text, "scenario": sw.scenario,
        "base_source": sw.base_source, "description": sw.description,
        "grid_keys": json.dumps(list(sw.keys)), "points": len(sw.points),
        "failed_points": n_failed, "missing_points": int((status == "missing").sum()),
        **{k: (int(v) if isinstance(v, bool) else v) for k, v in sw.run.items()},
        **{k: v for k, v in sw.simulation.items() if isinstance(v, (int, float, str))},
        "fuzzybct_version": __version__, "partial": int((status == "missing").any()),
        "Conventions": "CF-1.10",
    })
    return ds

