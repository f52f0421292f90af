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
:func:`fuzzybct.stats.summarize` to Monte Carlo summaries.  The summaries are gathered into
one :class:`xarray.Dataset` with one dimension per grid key (and ``agent``)
and written as netCDF (atomically, :func:`fuzzybct.io.save_dataset`).

Each point's paths run as tasks of ``paths_per_task`` paths (blocks; path
``p`` of a point is seeded with ``SeedSequence(seed, spawn_key=(p,))`` in
whatever block it runs, so the result does not depend on the block size, the
workers or the completion order: bit-identical to one process running all
paths).  Nothing is lost when a run stops early: each finished block is saved
at once (atomically, with a SHA-256 of its data) as
``<out stem>.points/blocks/<hash>/paths<first>-<last>.nc``, and when all blocks
of a point are there its summary ``<out stem>.points/<hash>.nc`` is saved and
the blocks removed; ``<hash>`` is a digest of the point's complete scenario,
the ``[run]`` settings and the package version.  A rerun of the same sweep
skips the points and blocks already there and intact (a truncated or corrupted
file fails its checksum and is recomputed; a changed base scenario or ``[run]``
changes the digests, so stale points are never reused; points added to a grid
reuse the old ones).  A point whose simulation raises is recorded as failed,
with NaN summaries and the error text in the variable ``error``; failed points
are tried again by a rerun.  Paths that leave the funnel or diverge are
results, not failures: they show in ``funnel_exit_probability`` and
``divergence_probability``.

``[run]`` keys: ``paths`` (1), ``seed`` (0; every grid point uses the same
seed, i.e. common random numbers across the grid), ``horizon``, ``dt``,
``record_every`` (0.01 s, or the shortest horizon if shorter: the summaries are
running statistics over every step, so a coarse sampling only saves memory), ``noise_scale``, ``method``
(these five replace the base's ``[simulation]`` values; a key given here may
not also be a grid key), ``on_funnel_exit`` ("stop"), ``ftpf`` ("improved")
and ``brownian_substeps`` (1), as in :func:`fuzzybct.simulation.simulate`.

The tasks run on :mod:`fuzzybct._cluster`'s execution layer: a Dask
``LocalCluster`` of ``workers`` processes (numba threads = cores // workers
each; every worker compiles the kernel once, on its first task), an existing
Dask scheduler (``scheduler``, or ``$FUZZYBCT_SCHEDULER``), or, for
``workers=1``, this process.  See docs/cluster.md.
"""

from __future__ import annotations

import copy
import difflib
import hashlib
import json
import math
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

__all__ = ["Sweep", "SweepPoint", "load_sweep", "parse_sweep", "run_sweep",
           "points_folder", "builtin_sweeps", "summary_rows", "summary_table", "summary_figure",
           "write_summary"]

Num = Union[int, float]

Z95 = 1.959963984540054
"""The 0.975 quantile of the standard normal distribution (Wilson intervals)."""

_RUN_TO_SIMULATION = ("horizon", "dt", "record_every", "noise_scale", "method")
MAX_POINTS = 10_000
"""Most grid points one sweep may have (each is validated before anything runs)."""
DEFAULT_RECORD_EVERY = 0.01
"""Sampling interval [s] of a sweep's simulations unless ``[run]`` or the grid sets one
(at most the shortest horizon of the sweep: a longer one is refused)."""


def _default_record_every(run, sim: dict, keys, values) -> float:
    """:data:`DEFAULT_RECORD_EVERY`, or the sweep's shortest horizon when that is shorter
    (``[run]``'s horizon, else the grid's values of ``simulation.horizon``, else the
    base scenario's)."""
    if run.horizon is not None:
        horizons = [run.horizon]
    elif "simulation.horizon" in keys:
        horizons = list(values[list(keys).index("simulation.horizon")])
    else:
        horizons = [sim.get("horizon", DEFAULT_RECORD_EVERY)]
    try:
        shortest = min(float(h) for h in horizons)
    except (TypeError, ValueError):
        return DEFAULT_RECORD_EVERY    # a bad horizon is refused by its own check
    return shortest if 0 < shortest < DEFAULT_RECORD_EVERY else DEFAULT_RECORD_EVERY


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
        sim["record_every"] = _default_record_every(run, sim, keys, values)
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


def _failed_summary(n_agents: int) -> xr.Dataset:
    """The summary of a point whose simulation raised: every value NaN, no paths."""
    nan = np.full((1, n_agents), np.nan)
    proto = xr.Dataset({"max_abs_z_after_settling": (("path", "agent"), nan),
                        "max_abs_u": (("path", "agent"), nan),
                        "funnel_exit_time": (("path",), [np.nan]),
                        "diverged_time": (("path",), [np.nan])})
    out = _stats.summarize(proto)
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


def _block_file(folder: Path, digest: str, first: int, n: int) -> Path:
    """Where block ``[first, first + n)`` of the paths of point `digest` is stored."""
    return folder / "blocks" / digest / f"paths{first}-{first + n - 1}.nc"


def _load_verified(file: Path, expect: dict) -> xr.Dataset | None:
    """The dataset in `file` if it is complete and intact, else None.

    Complete: readable, and every attribute of `expect` has its value.  Intact:
    the data match the SHA-256 recorded when the file was written (so a
    truncated, overwritten or bit-flipped file is recomputed, never used).
    """
    from fuzzybct._cluster import checksum

    if not file.is_file():
        return None
    try:
        with xr.open_dataset(file, engine="h5netcdf") as f:
            ds = f.load()
    except Exception:  # noqa: BLE001 - an unreadable file is simply redone
        return None
    for key, value in expect.items():
        if ds.attrs.get(key) != value:
            return None
    if ds.attrs.get("checksum") != checksum(ds):
        return None
    return ds


def _finished(file: Path, digest: str) -> bool:
    """Whether `file` holds the finished, successful and intact result of point `digest`."""
    return _load_verified(file, {"point_digest": digest, "status": "ok"}) is not None


def _save_checked(ds: xr.Dataset, file: Path) -> None:
    """Record the data's checksum in `ds` and write it atomically to `file`."""
    from fuzzybct._cluster import checksum
    from fuzzybct.io import save_dataset

    ds.attrs["checksum"] = checksum(ds)
    file.parent.mkdir(parents=True, exist_ok=True)
    save_dataset(ds, file, overwrite=True)


def _drop_blocks(folder: Path, digest: str) -> None:
    """Remove the block files of a point once its point file is written."""
    d = folder / "blocks" / digest
    if d.is_dir():
        for f in d.iterdir():
            if f.suffix == ".nc":
                f.unlink(missing_ok=True)
        try:
            d.rmdir()
        except OSError:  # a temporary file of a writer still running: left as it is
            pass


def _run_block(task: dict) -> dict:
    """Simulate one block of one grid point (in a worker or in this process)."""
    from fuzzybct._cluster import run_block

    return run_block(task)


def run_sweep(sweep, out, *, workers: int | None = None, overwrite: bool = False,
              progress: bool | None = None, scheduler: str | None = None,
              paths_per_task: int | None = None, log=None,
              stats: dict | None = None) -> xr.Dataset:
    """Run every point of a sweep and write the gathered summaries as netCDF.

    Parameters
    ----------
    sweep : str, Path, dict or Sweep
        A sweep file, a built-in sweep name, a dict (parsed TOML) or a loaded sweep.
    out : str or Path
        The netCDF file to write.  Per-point files go to
        :func:`points_folder` ``(out)``, created if missing; the blocks of a point
        still running to its ``blocks/<digest>/`` sub-folder.
    workers : int, optional
        Worker processes of an embedded Dask ``LocalCluster`` (numba threads =
        cores // workers each); 1 runs the blocks one after the other in this
        process; default 2, or 1 (said in one line to `log`) when the package
        ``distributed`` is not installed.  Ignored when a scheduler is given.
    overwrite : bool
        Replace an existing `out` (finished points and blocks are reused either way).
    progress : bool, optional
        Report points as they finish on stderr (a rich progress bar on a
        terminal, one line per point otherwise); default: yes.
    scheduler : str, optional
        Address of an existing Dask scheduler (``tcp://HOST:PORT``, checked before
        anything runs); default
        ``$FUZZYBCT_SCHEDULER``, else the embedded cluster.
    paths_per_task : int, optional
        Paths of one task (a block of a point); default
        :data:`fuzzybct._cluster.DEFAULT_PATHS_PER_TASK`.  The results do not
        depend on it: path ``p`` of a point is seeded with
        ``SeedSequence(seed, spawn_key=(p,))`` in whatever block it runs.
    log : callable, optional
        Called with lines about the cluster and the work (dashboard address,
        blocks reused and computed, compile time per worker).
    stats : dict, optional
        Filled with ``blocks`` (of the points not finished before), ``reused``
        (intact block files found), ``computed`` (blocks run now),
        ``compile_s`` (worker -> seconds) and ``wall_s``.

    Returns
    -------
    xarray.Dataset
        Dimensions: one per grid key (named by :func:`dim_name` of the key,
        ``controller_k`` for ``controller.k``, with the key in the coordinate's
        ``key`` attribute; coordinates the grid values) and ``agent``; the
        variables of :func:`fuzzybct.stats.summarize`, plus
        ``status`` ("ok" or "failed"), ``error`` (the exception's text for a
        failed point, "" otherwise) and ``point_digest`` (the per-point file's
        name).  Attributes record the sweep file, the base scenario and the
        ``[run]`` settings.

    Raises
    ------
    ScenarioError
        For an invalid sweep (before anything runs), an unusable `out`, bad
        `workers` or `paths_per_task`, an unreachable scheduler, or a file that
        cannot be written.
    KeyboardInterrupt
        On Ctrl-C; the finished points and blocks stay in the points folder and a
        rerun resumes.
    """
    from fuzzybct._cluster import DEFAULT_PATHS_PER_TASK, Executor, blocks, merge_paths
    from fuzzybct.io import check_output_path, save_dataset

    t_start = _time.perf_counter()
    say = log or (lambda line: None)
    if isinstance(sweep, Sweep):
        sw = sweep
    elif isinstance(sweep, dict):
        sw = parse_sweep(sweep)
    else:
        sw = load_sweep(sweep)
    per_task = DEFAULT_PATHS_PER_TASK if paths_per_task is None else paths_per_task
    layout = blocks(sw.run["paths"], per_task)   # validates --paths-per-task
    ex = Executor(workers, scheduler, log=say)    # validates --workers (starts nothing yet)
    out = check_output_path(out, overwrite=overwrite)
    folder = points_folder(out)
    if folder.exists() and not folder.is_dir():
        raise ScenarioError("the per-point folder's name is taken by a file",
                            field="--out", value=str(folder))
    folder.mkdir(exist_ok=True)

    todo = [p for p in sw.points if not _finished(_point_file(folder, p), p.digest)]
    run = {k: sw.run[k] for k in ("seed", "on_funnel_exit", "ftpf", "brownian_substeps")}
    parts: dict[str, list] = {p.digest: [] for p in todo}
    errors: dict[str, str] = {p.digest: "" for p in todo}
    left: dict[str, int] = {}
    elapsed: dict[str, float] = {p.digest: 0.0 for p in todo}
    tasks, owner = [], []
    by_digest = {p.digest: p for p in todo}
    for p in todo:
        left[p.digest] = 0
        for first, n in layout:
            file = _block_file(folder, p.digest, first, n)
            ds = _load_verified(file, {"point_digest": p.digest, "first_path": first,
                                       "paths": n, "status": "ok"})
            if ds is not None:
                parts[p.digest].append(ds)
                continue
            left[p.digest] += 1
            tasks.append({"scenario": p.scenario, "source": f"{sw.base_source} ({p.label()})",
                          "first_path": first, "paths": n, "simulate": run,
                          "keep": "per-path"})
            owner.append((p.digest, first, n))
    n_blocks = len(todo) * len(layout)
    reused = n_blocks - len(tasks)
    info = {"blocks": n_blocks, "reused": reused, "computed": 0, "compile_s": {},
            "wall_s": 0.0}
    if todo:
        say(f"sweep: {len(todo)} point(s) to run in blocks of {min(per_task, sw.run['paths'])}"
            f" path(s): {n_blocks} block(s), {reused} already stored, {len(tasks)} to compute")
    reporter = _Reporter(len(sw.points), len(sw.points) - len(todo), progress)

    def finish(digest: str) -> None:
        p = by_digest[digest]
        error = errors[digest]
        if error:
            summary = _failed_summary(p.n_agents)
        else:
            summary = _stats.summarize(merge_paths(parts[digest]))
        summary.attrs.update({
            "title": "fuzzybct sweep point", "status": "failed" if error else "ok",
            "error": error, "point": json.dumps(p.assignment, default=str),
            "point_digest": digest, "scenario_toml": _toml(p.scenario),
            "fuzzybct_version": __version__, "elapsed_s": elapsed[digest],
            "paths_per_task": int(min(per_task, sw.run["paths"])),
        })
        _save_checked(summary, _point_file(folder, p))
        if not error:
            _drop_blocks(folder, digest)
        parts.pop(digest, None)
        reporter.done(p.label(), {"status": summary.attrs["status"], "error": error,
                                  "elapsed_s": elapsed[digest]})

    try:
        for p in todo:     # every block stored already: nothing to compute
            if left[p.digest] == 0:
                finish(p.digest)
        if tasks:
            with ex:
                keys = [f"sweep-block-{d}-{f}-{n}" for d, f, n in owner]
                for i, res in ex.map(_run_block, tasks, keys):
                    ex.note(res)
                    digest, first, n = owner[i]
                    if isinstance(res, BaseException):  # the worker died too often
                        res = {"dataset": None, "elapsed_s": 0.0, "error": " ".join(
                            f"{type(res).__name__}: {res}".split())[:1000]}
                    info["computed"] += 1
                    elapsed[digest] += float(res.get("elapsed_s", 0.0))
                    if res["error"]:
                        errors[digest] = errors[digest] or res["error"]
                    else:
                        ds = res["dataset"]
                        ds.attrs.update({"point_digest": digest, "paths": n, "status": "ok",
                                         "fuzzybct_version": __version__})
                        _save_checked(ds, _block_file(folder, digest, first, n))
                        parts[digest].append(ds)
                    left[digest] -= 1
                    if left[digest] == 0:
                        finish(digest)
                info["compile_s"] = dict(ex.compile_s)
                if ex.compile_summary():
                    say(ex.compile_summary())
    finally:
        reporter.close()
        info["wall_s"] = _time.perf_counter() - t_start
        if stats is not None:
            stats.update(info)
    try:
        (folder / "blocks").rmdir()   # only if empty: every point finished
    except OSError:
        pass
    ds = _gather(sw, folder)
    save_dataset(ds, out, overwrite=overwrite)
    info["wall_s"] = _time.perf_counter() - t_start
    if stats is not None:
        stats.update(info)
    return ds


def _toml(d: dict) -> str:
    import tomli_w

    return tomli_w.dumps(d)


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



# ---------------------------------------------------------------------------
# Summary of a sweep result: table and figures
# ---------------------------------------------------------------------------

_STATS = (
    ("zmax", "E max_{t>=T_s} abs(z_i1) (worst agent)", "max_abs_z_after_settling"),
    ("p_exit", "P(left the funnel)", "funnel_exit_probability"),
    ("p_div", "P(diverged)", "divergence_probability"),
)


def _grid_keys(ds: xr.Dataset) -> list[str]:
    if "grid_keys" not in ds.attrs or "status" not in ds:
        raise ScenarioError("not a sweep result (no grid_keys attribute or status variable)",
                            field="RESULT", value=str(ds.attrs.get("title", "")))
    return list(json.loads(ds.attrs["grid_keys"]))


def summary_rows(ds: xr.Dataset) -> tuple[list[str], list[list[str]]]:
    """One row per grid point: its values, then each statistic with its 95 % interval.

    Parameters
    ----------
    ds : xarray.Dataset
        A result of :func:`run_sweep`.

    Returns
    -------
    header : list of str
    rows : list of list of str
        ``E max |z|`` is the largest over agents of the per-agent mean (with that
        agent's Student-t interval) over the paths that ran to the horizon; the
        probabilities (left the funnel, diverged, and step underflow where the
        result has it) carry Wilson intervals.  ``status`` says how the paths of a
        computed point ended (``ok``, or e.g. ``ok 2/4, diverged 2/4``, ``diverged
        4/4``) and ``max abs(u)``, which counts a stopped path's inputs up to its
        stop, says how many stopped paths it includes.

    Raises
    ------
    ScenarioError
        If `ds` is not a sweep result.
    """
    keys = _grid_keys(ds)
    probs = ["funnel_exit_probability", "divergence_probability"]
    names = ["P(left the funnel) [95 % CI]", "P(diverged) [95 % CI]"]
    if "step_underflow_probability" in ds:       # files of earlier versions lack it
        probs.append("step_underflow_probability")
        names.append("P(step underflow) [95 % CI]")
    header = keys + ["status", "paths", _STATS[0][1] + " [95 % CI]", *names, "max abs(u)"]
    dims = [dim_name(k) for k in keys]  # the dataset's dimensions (identifiers)
    rows = []
    for index in np.ndindex(*(ds.sizes[d] for d in dims)):
        sel = {d: i for d, i in zip(dims, index)}
        pt = ds.isel(sel)
        row = [_cell(pt[d].values) for d in dims]
        n_stopped = _stopped_count(pt, ds.attrs.get("paths"))
        row += [_status_cell(pt, ds.attrs.get("paths")), str(ds.attrs.get("paths", ""))]
        z = pt.max_abs_z_after_settling_mean.values
        if np.isfinite(z).any():
            a = int(np.nanargmax(z))
            lo = pt.max_abs_z_after_settling_ci95_low.values[a]
            hi = pt.max_abs_z_after_settling_ci95_high.values[a]
            row.append(f"{z[a]:.4g} [{lo:.4g}, {hi:.4g}] (agent {a + 1})")
        else:
            row.append("n/a")
        for name in probs:
            v = float(pt[name].values)
            row.append("n/a" if not math.isfinite(v) else
                       f"{v:.3g} [{float(pt[name + '_ci95_low']):.3g}, "
                       f"{float(pt[name + '_ci95_high']):.3g}]")
        u = pt.max_abs_u.values
        cell = f"{np.nanmax(u):.4g}" if np.isfinite(u).any() else "n/a"
        if n_stopped and cell != "n/a":   # what a diverged path's actuators saw, flagged
            cell += f" (incl. {n_stopped} stopped)"
        row.append(cell)
        rows.append(row)
    return header, rows


_STOP_KINDS = (("funnel_exit_probability", "left the funnel"),
               ("divergence_probability", "diverged"),
               ("step_underflow_probability", "step underflow"))


def _stop_counts(pt: xr.Dataset, paths) -> list[tuple[str, int]]:
    """``(kind, paths)`` of each way the paths of a point stopped (from its probabilities)."""
    try:
        n = int(paths)
    except (TypeError, ValueError):
        return []
    out = []
    for name, word in _STOP_KINDS:
        if name in pt:
            v = float(pt[name].values)
            k = int(round(v * n)) if math.isfinite(v) else 0
            if k:
                out.append((word, k))
    return out


def _stopped_count(pt: xr.Dataset, paths) -> int:
    return sum(k for _, k in _stop_counts(pt, paths))


def _status_cell(pt: xr.Dataset, paths) -> str:
    """``failed`` (with the error elsewhere), ``ok``, or how the paths ended:
    ``diverged 4/4``, ``ok 2/4, left the funnel 2/4``."""
    status = str(pt.status.values)
    if status != "ok":
        return status
    counts = _stop_counts(pt, paths)
    if not counts:
        return "ok"
    n = int(paths)
    ok = n - sum(k for _, k in counts)
    return ", ".join(([f"ok {ok}/{n}"] if ok > 0 else [])
                     + [f"{word} {k}/{n}" for word, k in counts])


def _cell(v) -> str:
    v = v.item() if hasattr(v, "item") else v
    return f"{v:g}" if isinstance(v, float) else str(v)


def summary_table(ds: xr.Dataset) -> str:
    """:func:`summary_rows` as a markdown table with a caption.

    Parameters
    ----------
    ds : xarray.Dataset
        A result of :func:`run_sweep`.

    Returns
    -------
    str
    """
    header, rows = summary_rows(ds)
    cap = (f"Sweep of `{ds.attrs.get('scenario', '')}`"
           + (f" ({ds.attrs['description']})" if ds.attrs.get("description") else "")
           + f": {ds.attrs.get('points', len(rows))} point(s), {ds.attrs.get('paths', '?')} "
           f"path(s) each, seed {ds.attrs.get('seed', '?')}; intervals 95 % (Student t for "
           "the mean, Wilson for the probabilities).")
    lines = [cap, "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def summary_figure(ds: xr.Dataset, key: str):
    """Each statistic against the grid key `key`, one line per value of the other keys.

    Parameters
    ----------
    ds : xarray.Dataset
        A result of :func:`run_sweep`.
    key : str
        One of its grid keys.

    Returns
    -------
    matplotlib.figure.Figure
        Three panels: E max |z_i1| after T_s (worst agent, Student-t 95 %),
        P(left the funnel) and P(diverged) (Wilson 95 %).
    """
    from matplotlib.figure import Figure

    keys = _grid_keys(ds)
    others = [dim_name(k) for k in keys if k != key]   # dataset dimensions
    x = ds[dim_name(key)].values
    numeric = x.dtype.kind in "if"
    xs = x.astype(float) if numeric else np.arange(len(x), dtype=float)
    fig = Figure(figsize=(7.16, 2.6), layout="constrained")
    axes = fig.subplots(1, 3)
    combos = list(np.ndindex(*(ds.sizes[k] for k in others))) or [()]
    for combo in combos:
        sub = ds.isel({k: i for k, i in zip(others, combo)})
        label = ", ".join(f"{sub[k].attrs.get('key', k)} = {_cell(sub[k].values)}"
                          for k in others) or None
        zm = sub.max_abs_z_after_settling_mean.values      # (key, agent)
        with np.errstate(invalid="ignore"):
            a = np.array([int(np.nanargmax(r)) if np.isfinite(r).any() else 0 for r in zm])
        rows = np.arange(len(a))
        z = zm[rows, a]
        lo = sub.max_abs_z_after_settling_ci95_low.values[rows, a]
        hi = sub.max_abs_z_after_settling_ci95_high.values[rows, a]
        panels = [(z, lo, hi)]
        for name in ("funnel_exit_probability", "divergence_probability"):
            panels.append((sub[name].values, sub[name + "_ci95_low"].values,
                           sub[name + "_ci95_high"].values))
        for ax, (m, l, h) in zip(axes, panels):
            with np.errstate(invalid="ignore"):   # rounding can make m - l = -1e-19
                err = np.vstack([np.where(np.isfinite(l) & np.isfinite(m), m - l, 0.0),
                                 np.where(np.isfinite(h) & np.isfinite(m), h - m, 0.0)])
            err = np.maximum(err, 0.0)
            ax.errorbar(xs, m, yerr=err, marker="o", capsize=3, label=label)
    for ax, (_, title, _) in zip(axes, _STATS):
        ax.set_title(title, fontsize=8)
        ax.set_xlabel(key, fontsize=8)
        if not numeric:
            ax.set_xticks(xs, [str(v) for v in x], fontsize=6)
    axes[1].set_ylim(-0.05, 1.05)
    axes[2].set_ylim(-0.05, 1.05)
    if len(combos) > 1:
        axes[0].legend(fontsize=6)
    fig.suptitle(f"sweep of {ds.attrs.get('scenario', '')}: {ds.attrs.get('paths', '?')} "
                 "path(s) per point, 95 % intervals", fontsize=8)
    return fig


def write_summary(ds: xr.Dataset, out, *, overwrite: bool = False) -> list[Path]:
    """Write ``sweep_summary.md``, ``.csv`` and one figure per grid key into `out`.

    Parameters
    ----------
    ds : xarray.Dataset
        A result of :func:`run_sweep`.
    out : path
        Folder (created if missing).
    overwrite : bool
        Replace existing files.

    Returns
    -------
    list of Path

    Raises
    ------
    ScenarioError
        If a file exists (and not `overwrite`) or cannot be written.
    """
    import csv

    from fuzzybct.io import output_folder
    from fuzzybct.plotting import save_figure

    out = Path(out)
    stems = ["sweep_" + "".join(c if c.isalnum() else "_" for c in key) for key in _grid_keys(ds)]
    md, cp = output_folder(out, ["sweep_summary.md", "sweep_summary.csv"]
                           + [f"{stem}{suffix}" for stem in stems for suffix in (".png", ".pdf")],
                           overwrite=overwrite)[:2]
    md.write_text(summary_table(ds), encoding="utf-8")
    header, rows = summary_rows(ds)
    with open(cp, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)
    files = [md, cp]
    for key, stem in zip(_grid_keys(ds), stems):
        files += list(save_figure(summary_figure(ds, key), out, stem))
    return files
