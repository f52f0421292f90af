"""One execution layer for everything that runs many simulations (private).

Sweeps, the noise and topology studies and ``fuzzybct reproduce`` hand their
work to an :class:`Executor`:

- ``workers == 1`` and no scheduler: the tasks run one after the other in this
  process (no Dask needed);
- ``workers > 1``: an embedded :class:`distributed.LocalCluster` of ``workers``
  processes with one Dask thread each, started and closed by the command; every
  task runs with ``cores // workers`` numba threads, so that numba threads x
  workers = cores;
- ``scheduler="tcp://host:8786"`` (or the environment variable
  ``FUZZYBCT_SCHEDULER``): a :class:`distributed.Client` of an existing
  scheduler; each task uses ``NUMBA_NUM_THREADS // nthreads`` numba threads of
  the worker it lands on.

A Monte Carlo run of many paths is split into *blocks* of consecutive paths
(:func:`blocks`).  Block ``[first, first + n)`` is simulated with
``simulate(..., paths=n, first_path=first)``: path ``p`` of the run uses the
generator of ``SeedSequence(seed, spawn_key=(p,))`` whatever block it lands in,
so :func:`merge_paths` of the blocks is bit-identical to one call with all the
paths (every variable and attribute but the wall time), whatever the block size,
the number of workers, the completion order or the retries.

Each worker process compiles the kernel once, on its first task of a given set
of agent dynamics, and keeps it for every later task; the compile seconds come
back with that task's result (:func:`warm_up`).

A worker process that dies while running a task is replaced by the scheduler,
which runs the task again elsewhere (up to ``distributed.scheduler.allowed-failures``
times, 3 by default); the results come back to this process, which stores them.
"""

from __future__ import annotations

import hashlib
import logging
import os
import threading
import time
import warnings
from contextlib import contextmanager
from typing import Any, Callable, Iterable, Iterator, Sequence

import numpy as np
import xarray as xr

from fuzzybct.errors import ScenarioError

__all__ = ["Executor", "blocks", "merge_paths", "run_block", "warm_up", "checksum",
           "SCHEDULER_ENV", "DEFAULT_PATHS_PER_TASK", "DEFAULT_WORKERS", "resolve_scheduler",
           "parse_scheduler", "default_workers", "has_distributed"]

SCHEDULER_ENV = "FUZZYBCT_SCHEDULER"
"""Environment variable naming the scheduler address (as ``--scheduler``)."""

DEFAULT_PATHS_PER_TASK = 16
"""Paths of one task unless ``--paths-per-task`` says otherwise."""

_TIME_ATTRS = ("wall_time_s", "rhs_evaluations")
"""Attributes that measure cost (not results: the wall time, and the right-hand-side
evaluations of the lane kernel, counted per block of lanes, so they depend on how
the paths were blocked): summed over blocks, ignored when comparing runs."""


# ---------------------------------------------------------------------------
# blocks of paths
# ---------------------------------------------------------------------------


def blocks(paths: int, per_task: int | None) -> list[tuple[int, int]]:
    """Split ``paths`` paths into consecutive blocks of at most ``per_task`` paths.

    Parameters
    ----------
    paths : int
        Paths of the whole run (>= 1).
    per_task : int or None
        Paths per block (>= 1); None: one block of all paths.

    Returns
    -------
    list of (int, int)
        ``(first_path, n_paths)`` of every block, in path order.

    Raises
    ------
    ScenarioError
        ``field="--paths-per-task"`` if `per_task` is not an integer >= 1.
    """
    paths = int(paths)
    if per_task is None:
        per_task = paths
    if isinstance(per_task, bool) or int(per_task) != per_task or per_task < 1:
        raise ScenarioError("must be an integer >= 1", field="--paths-per-task",
                            value=per_task)
    per_task = int(per_task)
    return [(f, min(per_task, paths - f)) for f in range(0, paths, per_task)]


def merge_paths(parts: Sequence[xr.Dataset]) -> xr.Dataset:
    """Concatenate results of consecutive blocks of paths into the result of all paths.

    Parameters
    ----------
    parts : sequence of xarray.Dataset
        Results of :func:`fuzzybct.simulation.simulate` (or the per-path part of
        one, see :func:`run_block`) for consecutive blocks of the same run, each
        with the attribute ``first_path`` or a ``path`` coordinate giving the global
        path indices; in any order.

    Returns
    -------
    xarray.Dataset
        Variables with a ``path`` dimension concatenated in path order (coordinate
        ``0 .. P-1``), the others taken from the first block (they are the same in
        every block).  Attributes: the first block's, with ``paths = P``,
        ``wall_time_s`` summed over the blocks and ``partial`` the largest of the
        blocks'; ``first_path`` that of the first block.

    Raises
    ------
    ValueError
        If the blocks do not tile ``0 .. P-1`` without gaps or overlaps.
    """
    parts = sorted(parts, key=_first)
    expect = 0
    for p in parts:
        if _first(p) != expect:
            raise ValueError(f"blocks of paths do not tile 0..P-1: a block starts at "
                             f"{_first(p)}, expected {expect}")
        expect += p.sizes["path"]
    if len(parts) == 1:
        out = parts[0].copy()
    else:
        out = xr.concat(parts, dim="path", data_vars="minimal", coords="minimal",
                        compat="equals", join="exact", combine_attrs="override")
    out = out.assign_coords(path=("path", np.arange(expect), dict(parts[0]["path"].attrs)))
    attrs = dict(parts[0].attrs)
    if "first_path" in attrs:   # the merged run starts where its first block does
        attrs["first_path"] = int(_first(parts[0]))
    if "paths" in attrs:
        attrs["paths"] = int(expect)
    for name in _TIME_ATTRS:
        if name in attrs:
            total = sum(p.attrs.get(name, 0) for p in parts)
            attrs[name] = float(total) if name == "wall_time_s" else int(total)
    if "partial" in attrs:
        attrs["partial"] = int(max(int(p.attrs.get("partial", 0)) for p in parts))
    out.attrs = attrs
    return out


def _first(ds: xr.Dataset) -> int:
    if "first_path" in ds.attrs:
        return int(ds.attrs["first_path"])
    return int(ds["path"].values[0]) if ds.sizes.get("path") else 0


def checksum(ds: xr.Dataset) -> str:
    """SHA-256 of every variable's name, dtype, shape and bytes (and of the coordinates).

    Parameters
    ----------
    ds : xarray.Dataset

    Returns
    -------
    str
        Hex digest; a stored file whose data no longer match it is corrupted.
    """
    h = hashlib.sha256()
    for name in sorted(map(str, ds.variables)):
        v = ds.variables[name]
        arr = np.asarray(v.values)
        h.update(f"{name}|{v.dims}|{arr.dtype.str}|{arr.shape}|".encode())
        if arr.dtype.kind == "O":
            h.update("\x1f".join(map(str, arr.ravel().tolist())).encode())
        else:
            h.update(np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()


# ---------------------------------------------------------------------------
# work done in a worker
# ---------------------------------------------------------------------------

_COMPILED: dict = {}
_COMPILE_LOCK = threading.Lock()


def _signature(sc) -> tuple:
    """What the compiled kernel depends on: the agents' dynamics and the leader signal."""
    dyn = tuple(id(getattr(a, "dynamics", None)) for a in getattr(sc, "agents", ()))
    leader = getattr(sc, "leader", None)
    return dyn, id(getattr(leader, "fn", None)), type(leader).__name__


def warm_up(sc) -> float:
    """Compile the kernel for scenario `sc` in this process if not done yet.

    Parameters
    ----------
    sc : fuzzybct.config.Scenario, str or dict
        A scenario, a built-in name / TOML file, or a parsed TOML dict.

    Returns
    -------
    float
        Seconds spent compiling now (0 when this process had compiled it before).
    """
    import copy

    from fuzzybct import simulation as simmod
    from fuzzybct.config import Scenario, load_scenario, parse_scenario

    if isinstance(sc, dict):
        sc = parse_scenario(copy.deepcopy(sc))
    elif not isinstance(sc, Scenario):
        sc = load_scenario(sc)

    key = _signature(sc)
    with _COMPILE_LOCK:
        if key in _COMPILED:
            return 0.0
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings():   # a two-step run: its warnings (fault
                warnings.simplefilter("ignore")  # windows after it) are not the task's
                simmod.simulate(sc, paths=1, seed=0, horizon=2 * float(sc.dt),
                                record_every=float(sc.dt), noise_scale=0.0, threads=1,
                                progress=False)
        except Exception:  # noqa: BLE001 - the task's own simulate reports the problem
            pass
        _COMPILED[key] = time.perf_counter() - t0
        return _COMPILED[key]


def compile_report() -> list[float]:
    """Seconds this process spent compiling, one entry per kernel it compiled."""
    with _COMPILE_LOCK:
        return sorted(_COMPILED.values())


def _task_threads(threads):
    """Numba threads of a task: given, or this worker's share of the cores."""
    if threads is not None:
        return int(threads)
    try:
        from distributed import get_worker

        w = get_worker()
    except (ImportError, ValueError):
        return None  # not in a Dask worker: numba's default
    import numba

    return max(1, int(numba.config.NUMBA_NUM_THREADS) // max(1, int(w.state.nthreads)))


def _in_worker() -> bool:
    try:
        from distributed import get_worker

        get_worker()
    except (ImportError, ValueError):
        return False
    return True


def _where() -> str:
    try:
        from distributed import get_worker

        return str(get_worker().address)
    except (ImportError, ValueError):
        return f"pid {os.getpid()}"


def run_block(task: dict) -> dict:
    """Simulate one block of paths of one run (in a worker, or in this process).

    Parameters
    ----------
    task : dict
        ``scenario`` (dict, TOML-ready) and ``source``, ``first_path``,
        ``paths`` (of the block), ``simulate`` (keyword arguments of
        :func:`fuzzybct.simulation.simulate`: ``seed``, ``on_funnel_exit`` ...),
        ``threads`` (None: this worker's share), ``keep`` ("per-path": only the
        variables with dimensions ``path`` [and ``agent``], i.e. the running
        statistics and stop times; "all": the whole result), ``raise`` (re-raise
        an exception of the simulation when running in this process).

    Returns
    -------
    dict
        ``dataset`` (the block's result, ``path`` coordinate = global path index,
        attribute ``first_path``) or None and ``error`` (the exception's text) when
        the simulation raised; ``compile_s`` (seconds this process spent compiling
        for it), ``elapsed_s`` and ``worker``.

    Raises
    ------
    KeyboardInterrupt
        If the simulation was interrupted (a partial block is not a result).
    """
    import copy

    from fuzzybct import simulation as simmod
    from fuzzybct.config import parse_scenario

    t0 = time.perf_counter()
    compile_s = 0.0
    try:
        sc = parse_scenario(copy.deepcopy(task["scenario"]), source=task.get("source",
                                                                              "<task>"))
        if _in_worker():  # in this process the first simulate compiles (and says so)
            compile_s = warm_up(sc)
        kw = dict(task.get("simulate", {}))
        kw.pop("progress", None)
        kw.pop("threads", None)
        ds = simmod.simulate(sc, paths=int(task["paths"]), first_path=int(task["first_path"]),
                             threads=_task_threads(task.get("threads")), progress=False, **kw)
    except Exception as exc:  # noqa: BLE001 - a failing block is a result (an error)
        if task.get("raise") and not _in_worker():
            raise
        error = " ".join(f"{type(exc).__name__}: {exc}".split())[:1000]
        return {"dataset": None, "error": error, "compile_s": compile_s,
                "elapsed_s": time.perf_counter() - t0, "worker": _where()}
    if ds.attrs.get("partial"):
        raise KeyboardInterrupt
    if task.get("keep", "all") == "per-path":
        names = [n for n, v in ds.data_vars.items()
                 if "path" in v.dims and set(v.dims) <= {"path", "agent"}]
        ds = ds[names]
    ds = ds.assign_coords(path=("path", int(task["first_path"]) + np.arange(ds.sizes["path"]),
                                dict(ds["path"].attrs)))
    ds.attrs["first_path"] = int(task["first_path"])
    return {"dataset": ds, "error": "", "compile_s": compile_s,
            "elapsed_s": time.perf_counter() - t0, "worker": _where()}


# ---------------------------------------------------------------------------
# the executor
# ---------------------------------------------------------------------------


_SCHEDULER_FORM = "tcp://HOST:PORT (or tls://HOST:PORT), e.g. tcp://127.0.0.1:8786"


def parse_scheduler(address: str, *, field: str = "--scheduler") -> str:
    """Check a Dask scheduler address and return it in the form ``tcp://HOST:PORT``.

    Parameters
    ----------
    address : str
        ``tcp://HOST:PORT``, ``tls://HOST:PORT`` or ``HOST:PORT`` (tcp); an IPv6
        host in brackets (``tcp://[::1]:8786``).
    field : str
        The option or variable the address came from (named in the error).

    Returns
    -------
    str
        The address with its scheme.

    Raises
    ------
    ScenarioError
        Naming `field`, the address and the expected form, for anything else (a
        missing or non-numeric port, another scheme such as the dashboard's
        ``http://``).
    """
    text = str(address).strip()
    scheme, sep, rest = text.partition("://")
    if not sep:
        scheme, rest = "tcp", text
    scheme = scheme.lower()
    if scheme in ("http", "https"):
        raise ScenarioError(f"is a web address (the dashboard's?); the scheduler's is "
                            f"{_SCHEDULER_FORM}", field=field, value=address)
    if scheme not in ("tcp", "tls"):
        raise ScenarioError(f"has the scheme {scheme!r}; expected {_SCHEDULER_FORM}",
                            field=field, value=address)
    if rest.startswith("["):
        host, close, port = rest[1:].partition("]")
        ok = bool(close) and port.startswith(":")
        port = port[1:]
    else:
        host, ok, port = rest.rpartition(":")
        ok = bool(ok) and ":" not in host
    if not ok or not host or "/" in host or "/" in port:
        raise ScenarioError(f"is not a scheduler address; expected {_SCHEDULER_FORM}",
                            field=field, value=address)
    if not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ScenarioError(f"has no valid port (an integer in 1..65535); expected "
                            f"{_SCHEDULER_FORM}", field=field, value=address)
    host = f"[{host}]" if ":" in host else host
    return f"{scheme}://{host}:{int(port)}"


def resolve_scheduler(scheduler: str | None, *, field: str | None = None) -> str | None:
    """The scheduler address to use: `scheduler`, else ``$FUZZYBCT_SCHEDULER``, else None.

    Parameters
    ----------
    scheduler : str or None
    field : str, optional
        Where `scheduler` came from, for the error (default ``--scheduler``, or
        ``$FUZZYBCT_SCHEDULER`` when it is read from the environment).

    Returns
    -------
    str or None
        The address checked by :func:`parse_scheduler`, or None (no scheduler).

    Raises
    ------
    ScenarioError
        For an address that is not of the form ``tcp://HOST:PORT``.
    """
    if scheduler is None:
        scheduler = os.environ.get(SCHEDULER_ENV) or None
        field = field or f"${SCHEDULER_ENV}"
    if scheduler is not None:
        scheduler = str(scheduler).strip()
        if not scheduler:
            return None
        scheduler = parse_scheduler(scheduler, field=field or "--scheduler")
    return scheduler


DEFAULT_WORKERS = 2
"""Worker processes of a sweep's local cluster when none is given (and ``distributed``
is installed)."""


def has_distributed() -> bool:
    """Whether the optional package ``distributed`` can be imported."""
    try:
        import distributed  # noqa: F401
    except ImportError:
        return False
    return True


def default_workers(log: Callable[[str], None] | None = None) -> int:
    """The worker count when none is given: :data:`DEFAULT_WORKERS` (at most the CPUs)
    with ``distributed``, else 1 (this process), said in one line to `log`.

    Parameters
    ----------
    log : callable, optional
        Called with the line saying that the work runs in this process.

    Returns
    -------
    int
    """
    n = max(1, min(DEFAULT_WORKERS, os.cpu_count() or 1))
    if n > 1 and not has_distributed():
        if log is not None:
            log("running in this process: the package 'distributed' is not installed "
                "(pip install 'fuzzybct[dask]' for a local cluster of "
                f"{DEFAULT_WORKERS} workers)")
        return 1
    return n


def _probe(address: str, timeout: float) -> None:
    """Open (and close) a TCP connection to `address`: a refused port or an unknown host
    fails here at once, not after the client's whole connect timeout."""
    import socket

    rest = address.split("://", 1)[1]
    host, _, port = rest.rpartition(":")
    host = host.strip("[]")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout):
            pass
    except socket.gaierror as exc:
        raise ScenarioError(f"cannot connect to the Dask scheduler: unknown host {host!r} "
                            f"({exc.strerror or exc})", field="--scheduler",
                            value=address) from None
    except ConnectionRefusedError:
        raise ScenarioError("cannot connect to the Dask scheduler: connection refused "
                            "(nothing listens on that port; start one with `python -m dask "
                            "scheduler`)", field="--scheduler", value=address) from None
    except (TimeoutError, socket.timeout):
        raise ScenarioError(f"cannot connect to the Dask scheduler: no answer within "
                            f"{timeout:g} s", field="--scheduler", value=address) from None
    except OSError as exc:
        raise ScenarioError(f"cannot connect to the Dask scheduler ({exc.strerror or exc})",
                            field="--scheduler", value=address) from None


class Executor:
    """Runs tasks in this process, on an embedded LocalCluster or on a scheduler.

    Use as a context manager; :meth:`map` yields results as they complete.

    Parameters
    ----------
    workers : int or None
        Worker processes of the embedded LocalCluster (1: run in this process;
        None: :func:`default_workers`, which runs in this process when
        ``distributed`` is not installed).  Ignored when a scheduler is given.
    scheduler : str, optional
        Address of an existing Dask scheduler, ``tcp://HOST:PORT`` (default
        ``$FUZZYBCT_SCHEDULER``); checked here, before anything starts.
    log : callable, optional
        Called with lines about the cluster (dashboard address, workers).
    retries : int
        Times a task that raised is tried again (worker deaths are retried by the
        scheduler on its own).
    connect_timeout : float
        Seconds to wait for the scheduler's answer [s]; a refused port or an
        unknown host fails at once.

    Raises
    ------
    ScenarioError
        ``field="--workers"`` for a bad worker count, ``field="--scheduler"`` for a
        malformed address, when the scheduler cannot be reached or when
        ``distributed`` is not installed.
    """

    def __init__(self, workers: int | None = 1, scheduler: str | None = None, *,
                 log: Callable[[str], None] | None = None, retries: int = 1,
                 connect_timeout: float = 10.0):
        ncpu = os.cpu_count() or 1
        self.scheduler = resolve_scheduler(scheduler)
        if workers is None:
            workers = 1 if self.scheduler is not None else default_workers(log)
        if isinstance(workers, bool) or int(workers) != workers or not 1 <= workers <= ncpu:
            raise ScenarioError(f"must be an integer in 1..{ncpu} (the number of CPUs)",
                                field="--workers", value=workers)
        self.workers = int(workers)
        self.log = log or (lambda line: None)
        self.retries = int(retries)
        self.connect_timeout = float(connect_timeout)
        self.client = None
        self.cluster = None
        self.threads = None   # numba threads per task (None: the worker decides)
        self.compile_s: dict[str, float] = {}

    # -- lifecycle -----------------------------------------------------------
    @property
    def distributed(self) -> bool:
        """Whether tasks run in Dask workers (not in this process)."""
        return self.client is not None

    def __enter__(self) -> "Executor":
        if self.scheduler is None and self.workers == 1:
            return self
        try:
            from distributed import Client, LocalCluster
        except ImportError:
            raise ScenarioError("needs the package 'distributed' (pip install "
                                "'fuzzybct[dask]')", field="--scheduler" if self.scheduler
                                else "--workers", value=self.scheduler or self.workers
                                ) from None
        dash = _dashboard_available()
        try:
            if self.scheduler is not None:
                _probe(self.scheduler, min(self.connect_timeout, 5.0))
                self.client = _connect(Client, self.scheduler, self.connect_timeout)
                n = len(self.client.scheduler_info(n_workers=-1).get("workers", {}))
                self.log(f"dask: scheduler {self.scheduler}, {n} worker(s) now")
            else:
                import numba

                self.threads = max(1, int(numba.config.NUMBA_NUM_THREADS) // self.workers)
                self.cluster = LocalCluster(
                    n_workers=self.workers, threads_per_worker=1, processes=True,
                    dashboard_address=":0" if dash else None, silence_logs=logging.ERROR,
                    host="127.0.0.1")
                self.client = Client(self.cluster, set_as_default=False)
                self.log(f"dask: local cluster of {self.workers} worker process(es), "
                         f"{self.threads} numba thread(s) each")
            if dash:
                self.log(f"dask dashboard: {self.client.dashboard_link}")
            else:
                self.log("dask dashboard: off (install bokeh to get it)")
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Close the client and the embedded cluster (if any)."""
        client, cluster = self.client, self.cluster
        self.client = self.cluster = None
        if client is not None:
            try:
                client.close(timeout=10)
            except Exception:  # noqa: BLE001 - closing must not hide the real error
                pass
        if cluster is not None:
            try:
                cluster.close(timeout=20)
            except Exception:  # noqa: BLE001
                pass

    # -- running ---------------------------------------------------------------
    def map(self, fn: Callable[[dict], Any], tasks: Sequence[dict],
            keys: Sequence[str] | None = None) -> Iterator[tuple[int, Any]]:
        """Run ``fn(task)`` for every task; yield ``(index, result)`` as they complete.

        A task whose function raised (after the retries), or whose worker died too
        often, yields ``(index, exc)`` with the exception as the result.

        Parameters
        ----------
        fn : callable
            A module-level function (it is pickled to the workers).
        tasks : sequence of dict
            Each task gets ``threads`` set to this executor's numba threads unless
            it sets it itself.
        keys : sequence of str, optional
            Dask keys of the tasks (default: generated).

        Yields
        ------
        (int, object)
        """
        tasks = [dict(t) for t in tasks]
        for t in tasks:
            t.setdefault("threads", self.threads)
        if not self.distributed:
            for i, t in enumerate(tasks):
                yield i, fn(t)
            return
        from distributed import as_completed

        futs = {}
        for i, t in enumerate(tasks):
            key = keys[i] if keys is not None else None
            kw = {"key": key} if key is not None else {}
            f = self.client.submit(fn, t, pure=False, retries=self.retries, **kw)
            futs[f] = i
        try:
            for fut in as_completed(list(futs), loop=self.client.loop):
                i = futs[fut]
                try:
                    res = fut.result()
                except KeyboardInterrupt:
                    raise
                except Exception as exc:  # noqa: BLE001 - reported to the caller
                    res = exc
                if isinstance(res, dict) and res.get("compile_s"):
                    w = str(res.get("worker", "?"))
                    self.compile_s[w] = self.compile_s.get(w, 0.0) + float(res["compile_s"])
                fut.release()
                yield i, res
        finally:
            for f in futs:
                if not f.done():
                    f.cancel()

    def note(self, res) -> None:
        """Record the compile seconds of a result computed in this process."""
        if not self.distributed and isinstance(res, dict) and res.get("compile_s"):
            w = str(res.get("worker", "?"))
            self.compile_s[w] = self.compile_s.get(w, 0.0) + float(res["compile_s"])

    def compile_summary(self) -> str:
        """``"compile per worker: 37.2 s (tcp://...), 36.8 s (...)"`` or ``""``."""
        if not self.compile_s:
            return ""
        return "kernel compilation per worker: " + ", ".join(
            f"{s:.1f} s ({w})" for w, s in sorted(self.compile_s.items()))


def _connect(Client, address: str, timeout: float):
    """``Client(address)``; a failure is one ScenarioError, and the half-made client's
    ``__del__`` (which times out closing a connection it never had) prints nothing."""
    import gc
    import sys

    box: dict = {}

    def make():   # in a thread: a server that takes the connection and never answers
        try:      # keeps Client() waiting past its own timeout
            box["client"] = Client(address, timeout=timeout, set_as_default=False)
        except (OSError, TimeoutError, ValueError) as exc:
            box["error"] = " ".join(str(exc).split()) or type(exc).__name__
        except BaseException as exc:  # noqa: BLE001 - handed to the caller's thread
            box["raise"] = exc

    hook = sys.unraisablehook
    sys.unraisablehook = lambda info: None
    try:
        th = threading.Thread(target=make, name="fuzzybct-connect", daemon=True)
        th.start()
        th.join(timeout + 1.0)
        if th.is_alive():
            box["error"] = (f"no answer within {timeout:g} s: is it the address of a Dask "
                            "scheduler?")
        gc.collect()  # a failed client goes now (its traceback with it), silenced
    finally:
        sys.unraisablehook = hook
    if "raise" in box:
        raise box["raise"]
    if "client" in box and "error" not in box:
        return box["client"]
    text = box.get("error", "no client")
    raise ScenarioError(f"cannot connect to the Dask scheduler ({text})",
                        field="--scheduler", value=address)


def _dashboard_available() -> bool:
    try:
        import bokeh  # noqa: F401
    except ImportError:
        return False
    return True


@contextmanager
def executor(workers: int = 1, scheduler: str | None = None, *,
             log: Callable[[str], None] | None = None) -> Iterator[Executor]:
    """``with executor(...) as ex:`` -- an :class:`Executor`, closed on exit."""
    ex = Executor(workers, scheduler, log=log)
    with ex:
        yield ex


def simulate_paths(ex: Executor, runs: Iterable[dict], *, per_task: int | None,
                   on_done: Callable[[int, xr.Dataset], None] | None = None,
                   threads: int | None = None) -> list[xr.Dataset]:
    """Simulate several Monte Carlo runs, each split into blocks of paths, on `ex`.

    Parameters
    ----------
    ex : Executor
    runs : iterable of dict
        ``scenario`` (a :class:`fuzzybct.config.Scenario`), ``paths`` and
        ``simulate`` (the other keyword arguments of
        :func:`fuzzybct.simulation.simulate`: seed, dt, horizon, noise_scale ...).
    per_task : int or None
        Paths per task (None: one task per run).
    on_done : callable, optional
        Called with ``(run index, result)`` as each run completes.
    threads : int, optional
        Numba threads of every task (default: the executor's choice).

    Returns
    -------
    list of xarray.Dataset
        One merged result per run, in the order of `runs`, bit-identical to
        ``simulate(scenario, paths=paths, **simulate)`` but for ``wall_time_s``.

    Raises
    ------
    ScenarioError
        Re-raised from the first block that raised one (bad options).
    RuntimeError
        For any other failure of a block.
    """
    import tomllib

    runs = list(runs)
    tasks, owner = [], []
    for r, run in enumerate(runs):
        sc = run["scenario"]
        scen = tomllib.loads(sc.to_toml())
        kw = dict(run.get("simulate", {}))
        for first, n in blocks(run["paths"], per_task):
            task = {"scenario": scen, "source": sc.source, "first_path": first,
                    "paths": n, "simulate": kw, "keep": "all", "raise": True}
            if threads is not None:
                task["threads"] = int(threads)
            tasks.append(task)
            owner.append(r)
    parts: dict[int, list] = {r: [] for r in range(len(runs))}
    left = {r: sum(1 for o in owner if o == r) for r in range(len(runs))}
    out: dict[int, xr.Dataset] = {}
    for i, res in ex.map(run_block, tasks):
        ex.note(res)
        r = owner[i]
        if isinstance(res, BaseException):
            raise RuntimeError(f"a block of run {r + 1} failed: {res!r}") from res
        if res["error"]:
            if res["error"].startswith("ScenarioError: "):
                raise ScenarioError(res["error"].removeprefix("ScenarioError: "))
            raise RuntimeError(f"a block of run {r + 1} failed: {res['error']}")
        parts[r].append(res["dataset"])
        left[r] -= 1
        if left[r] == 0:
            out[r] = merge_paths(parts.pop(r))
            if on_done is not None:
                on_done(r, out[r])
    return [out[r] for r in range(len(runs))]
