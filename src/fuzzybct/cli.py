"""The ``fuzzybct`` command line.

Every refusal of bad input prints one line (``error: <file>: <field> = <value>:
<rule>``) on stderr and exits with status 2; ``--debug`` shows the traceback
instead.  Usage errors of the command line itself (``--paths abc``, an unknown
option) are one line too (``error: --paths: 'abc' is not an integer``), status 2.

An unexpected exception (a bug) is one line too, status 1, naming ``--debug``.

Exit status of ``run``: 0 done; 2 refused (bad input, an output that is held by
another process, not enough memory, too many steps); 130 interrupted by SIGINT
(Ctrl-C), 143 by SIGTERM, 129 by SIGHUP (128 + the signal's number): the part
simulated so far is written with ``attrs["partial"] = 1``.
"""

from __future__ import annotations

import signal
import sys
import warnings
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from fuzzybct.errors import ScenarioError

# rich_markup_mode=None: help texts are printed as written ("[s]" is a unit, not markup)
app = typer.Typer(add_completion=False, no_args_is_help=True, rich_markup_mode=None,
                  help="Fuzzy adaptive fault-tolerant bipartite consensus tracking "
                       "(stochastic multi-agent systems, signed digraphs, FTPF).")
study_app = typer.Typer(no_args_is_help=True, rich_markup_mode=None,
                        help="Studies: convergence of the integrators, noise level, topologies.")
app.add_typer(study_app, name="study")
console = Console()
err_console = Console(stderr=True)
_STATE = {"debug": False}
_NOISE_SOURCES = ("pcg64", "philox", "tree")  # fuzzybct.simulation.NOISE_SOURCES (not
# imported here: the simulation module's imports take a second, after the checks)
_NOISE_HELP = ("Brownian increments of the explicit methods: philox (drawn inside the kernel "
               "from counter-based normals: fastest), pcg64 (each path's NumPy generator, "
               "the default of earlier versions: a different path for the same seed) or "
               "tree (each path's virtual Brownian tree, as the implicit methods read).")
_SCHEDULER_HELP = ("Address of a running Dask scheduler (tcp://host:8786) to run on "
                   "instead of a local cluster; default $FUZZYBCT_SCHEDULER.")
_PPT_HELP = "Paths of one task (a block of a point); the results do not depend on it."


@app.callback()
def _main(debug: bool = typer.Option(False, "--debug", help="Show tracebacks on errors.")):
    _STATE["debug"] = debug


def _fail(err: Exception) -> None:
    if _STATE["debug"]:
        raise err
    err_console.print(f"error: {err}", markup=False, highlight=False, emoji=False,
                      soft_wrap=True)
    raise typer.Exit(2)


def _warn(lines) -> None:
    for line in lines:
        err_console.print(f"warning: {line}", markup=False, highlight=False, emoji=False,
                          soft_wrap=True)


def _scheduler(value: Optional[str]) -> Optional[str]:
    """The --scheduler option (or $FUZZYBCT_SCHEDULER) checked before any work starts:
    ``tcp://HOST:PORT`` or None; an error names the variable when the value came from it."""
    from fuzzybct._cluster import SCHEDULER_ENV, resolve_scheduler

    field = "--scheduler"
    from importlib import import_module

    ctx = import_module(_click().__name__ + ".globals").get_current_context(silent=True)
    source = ctx.get_parameter_source("scheduler") if ctx is not None else None
    if source is not None and source.name == "ENVIRONMENT":
        field = f"${SCHEDULER_ENV}"
    return resolve_scheduler(value, field=field)


def _fmt_set(idx) -> str:
    return "{" + ", ".join(str(i + 1) for i in idx) + "}"


@app.command()
def check(scenario: str = typer.Argument(..., help="Built-in name or TOML file."),
          method: Optional[str] = typer.Option(None, help="Integration scheme to check "
                                                          "(as `run --method`)."),
          rtol: Optional[float] = typer.Option(None, help="As `run --rtol`."),
          atol: Optional[float] = typer.Option(None, help="As `run --atol`."),
          dt_min: Optional[float] = typer.Option(None, help="As `run --dt-min` [s]."),
          dt_max: Optional[float] = typer.Option(None, help="As `run --dt-max` [s]."),
          fixed_step: bool = typer.Option(False, "--fixed-step",
                                          help="As `run --fixed-step`."),
          diagnose: bool = typer.Option(True, "--diagnose/--no-diagnose",
                                        help="Stiffness and feasibility diagnosis "
                                             "(compiles the kernel)."),
          after_settling: bool = typer.Option(True, "--after-settling/--at-start-only",
                                              help="Also diagnose after a short noise-free "
                                                   "run past T_s.")):
    """Load and validate a scenario; print the graph facts, Assumptions 1-3 and a
    stiffness diagnosis with recommendations.

    The scenario's checks of `run` are made too (a numerically singular L + B,
    non-finite user functions), so that both accept and refuse the same files.
    """
    from fuzzybct._preflight import check_scenario
    from fuzzybct.config import initial_consensus_error, load_scenario

    try:
        sc = load_scenario(scenario).replace(method=method, rtol=rtol, atol=atol,
                                             dt_min=dt_min, dt_max=dt_max,
                                             adaptive=False if fixed_step else None)
        notes = check_scenario(sc)  # the same checks as `run` (hbar, user functions)
        z0 = initial_consensus_error(sc)
        bound = sc.graph.bound(sc.performance.sigma_inf)
    except ScenarioError as err:
        _fail(err)
    _warn(notes)
    g = sc.graph
    N = sc.n_agents
    console.print(f"[bold]scenario[/bold] {sc.name}  ({sc.source})")
    if sc.description:
        console.print(f"  {sc.description}")
    if sc.reconstruction:
        console.print(f"  topology: {sc.reconstruction}")
    console.print(f"N = {N} followers")
    s0 = float(sc.performance(0.0))
    # short headers that fold rather than being cut, so the table fits 60 columns
    t = Table(show_header=True, header_style="bold", caption="n_i: order, M_i: actuators, "
              "S_i: group (Lemma 2), inside: |z_i1(0)| < sigma(0)", caption_justify="left")
    for col in ("agent", "n_i", "M_i", "sgn l_ih", "S_i", "|z_i1(0)|", "sigma(0)", "inside"):
        t.add_column(col, justify="right", overflow="fold")
    for i, a in enumerate(sc.agents):
        signs = " ".join("+" if s > 0 else "-" for s in a.input_signs)
        t.add_row(str(i + 1), str(a.order), str(a.n_actuators), signs, f"{int(g.gauge[i]):+d}",
                  f"{abs(z0[i]):.4g}", f"{s0:.4g}", "yes" if abs(z0[i]) < s0 else "NO")
    console.print(t)
    v1, v2 = g.partition
    console.print(f"partition (Lemma 2): V1 = {_fmt_set(v1)}, V2 = {_fmt_set(v2)}")
    console.print(f"hbar(L + B) = {g.hbar:.6g}")
    console.print(f"bound sigma_inf * sqrt(N) / hbar (eq. 41) = {bound:.6g}")
    console.print(f"performance: {sc.performance.label}")
    console.print("Assumption 1 (leader-rooted spanning tree, structural balance): holds")
    n_act = [a.n_actuators for a in sc.agents]
    console.print(f"Assumption 2 (at most M - 1 actuators in TLOE at once): holds "
                  f"({len(sc.faults)} fault windows)")
    console.print("Assumption 3 (signs of l_ih known): holds "
                  f"(M = {n_act[0] if len(set(n_act)) == 1 else n_act})")
    if diagnose:
        from fuzzybct.diagnosis import diagnose as _diagnose

        try:
            d = _diagnose(sc, after_settling=after_settling)
        except ScenarioError as err:
            _fail(err)
        _print_diagnosis(d)


def _num(x, fmt: str = ".3g") -> str:
    """A number in few characters: ``1.23e3`` for ``1.23e+03``, ``1.7e-5`` for ``1.7e-05``."""
    text = f"{x:{fmt}}"
    if "e" in text:
        mant, exp = text.split("e")
        text = f"{mant}e{int(exp)}"
    return text


def _mode(lam) -> str:
    if lam is None or not np.isfinite(lam.real):
        return "-"
    if not lam.imag:
        return _num(lam.real)
    im = _num(lam.imag, ".2g")
    return f"{_num(lam.real)}{'' if im.startswith('-') else '+'}{im}j"


def _print_diagnosis(d) -> None:
    """The table and the recommendations of :func:`fuzzybct.diagnosis.diagnose`."""
    console.print("stiffness diagnosis (drift Jacobian without the sgn terms; EM limit: the "
                  "largest stable explicit step)", markup=False, highlight=False)
    # two tables of few, unbreakable columns: each fits 60 columns whatever the numbers
    # (a mode is at most 14 characters, -1.23e4+4.5e3j), so that none is split
    from rich import box
    from rich.text import Text

    def table(caption, cols):
        t = Table(show_header=True, header_style="bold", box=box.SIMPLE_HEAD,
                  show_edge=False, padding=(0, 1, 0, 0), caption=Text(caption),
                  caption_justify="left")   # Text: "[s]" is a unit, not markup
        for col in cols:
            t.add_column(col, justify="right", no_wrap=True)
        return t

    t = table("|u(0)|: max_h |u_ih(0)|; z/sigma(0): |z_i1(0)| / sigma(0); xi_inf: xi at "
              "sigma_inf (eq. 15)", ("agent", "q_i", "|u(0)|", "z/sigma(0)", "xi_inf"))
    for a in d.agents:
        t.add_row(str(a.agent), _num(a.q), _num(a.u0), _num(a.z0_ratio), _num(a.xi_inf))
    console.print(t)
    t = table("mode: fastest eigenvalue [1/s] at t = 0 and after T_s (late); limit: the EM "
              "limit [s]", ("agent", "mode 0", "limit 0", "mode late", "limit late"))
    for a in d.agents:
        t.add_row(str(a.agent), _mode(a.fastest0), _num(a.limit0, ".2g"),
                  _mode(a.fastest_late),
                  _num(a.limit_late, ".2g") if a.limit_late is not None else "-")
    console.print(t)
    if d.network_fastest0 is not None:
        console.print(f"network at t = 0: fastest mode {_mode(d.network_fastest0)} 1/s, "
                      f"EM limit {d.network_limit0:.2g} s")
    console.print(f"late Jacobian: {d.late_note}", markup=False, highlight=False)
    for when, modes in (("t = 0", d.coupling0), ("short run", d.coupling_run)):
        for cm in modes[:3]:
            who = ", ".join(str(a) for a in cm.agents)
            console.print(f"coupling mode ({when}, t = {cm.time:.4g} s): "
                          f"{_mode(cm.eigenvalue)} 1/s on agents {who} (their own blocks: "
                          f"at most {cm.own_rate:.3g} 1/s)", markup=False, highlight=False)
        if len(modes) > 3:
            console.print(f"  ... and {len(modes) - 3} slower ones ({when})",
                          markup=False, highlight=False)
    for r in d.recommendations:
        console.print(f"  - {r}", markup=False, highlight=False)


@app.command()
def schema(
    json_out: bool = typer.Option(False, "--json", help="Print the JSON schema (for editors) "
                                                        "instead of the text."),
):
    """Print every field of a scenario file: type, default, unit, range, meaning."""
    import json

    from fuzzybct.config import schema_json, schema_text

    text = json.dumps(schema_json(), indent=2) if json_out else schema_text()
    console.print(text, markup=False, highlight=False, soft_wrap=True, end="")


@app.command()
def run(
    scenario: str = typer.Argument(..., help="Built-in name or TOML file."),
    paths: int = typer.Option(1, help="Number of Monte Carlo paths."),
    seed: int = typer.Option(0, help="Root seed (numpy SeedSequence), 0 .. 2**63 - 1."),
    dt: Optional[float] = typer.Option(None, help="Time step [s] (default: the scenario's); "
                                                  "must divide the horizon."),
    horizon: Optional[float] = typer.Option(None, help="Simulated time [s] (default: the "
                                                       "scenario's)."),
    noise_scale: Optional[float] = typer.Option(None, help="Multiplies every diffusion term "
                                                           "[1]: 1 = the scenario's noise, "
                                                           "0 = none."),
    ftpf: str = typer.Option("improved", help="Funnel: improved (the paper's FTPF, Lemma 4) "
                                              "or classic (the comparison FTPF, "
                                              "docs/errata.md item 2)."),
    method: Optional[str] = typer.Option(None, help="Integration scheme: euler-maruyama "
                                                    "(explicit, fixed dt), sk-rock "
                                                    "(explicit stabilised, fixed dt), "
                                                    "trapezoidal or backward-euler "
                                                    "(implicit, adaptive) (default: the "
                                                    "scenario's)."),
    stages: Optional[int] = typer.Option(None, help="sk-rock: Chebyshev stages a step "
                                                    "(stable for dt |lambda| up to about "
                                                    "1.93 stages^2)."),
    rtol: Optional[float] = typer.Option(None, help="Implicit methods: relative tolerance "
                                                    "of the adaptive steps [1]."),
    atol: Optional[float] = typer.Option(None, help="Implicit methods: absolute tolerance "
                                                    "of the adaptive steps."),
    dt_min: Optional[float] = typer.Option(None, help="Implicit methods: smallest step [s] "
                                                      "(below it a path stops: "
                                                      "step_underflow)."),
    dt_max: Optional[float] = typer.Option(None, help="Implicit methods: largest adaptive "
                                                      "step [s]."),
    fixed_step: bool = typer.Option(False, "--fixed-step",
                                    help="Implicit methods: fixed steps of --dt instead of "
                                         "adaptive ones."),
    record_every: Optional[float] = typer.Option(None, help="Sampling interval [s], a whole "
                                                            "multiple of dt."),
    on_funnel_exit: str = typer.Option("stop", help="stop (a path ends when |z_i1| >= "
                                                    "sigma) or saturate (|z / sigma| is "
                                                    "clipped and the path goes on)."),
    noise: str = typer.Option("philox", help=_NOISE_HELP),
    threads: Optional[int] = typer.Option(None, help="Number of kernel threads."),
    out: Path = typer.Option(Path("result.nc"), help="netCDF output file (.nc)."),
    mat: Optional[Path] = typer.Option(None, help="Also write a MATLAB .mat file."),
    overwrite: bool = typer.Option(False, help="Replace existing output files."),
    strict: bool = typer.Option(False, help="Exit with status 3 when every path left the "
                                            "funnel or diverged."),
    max_steps: Optional[float] = typer.Option(
        None, help="Most agent-steps per path (N x horizon / dt) before the run is refused "
                   "[default: 1e9]."),
):
    """Simulate a scenario and write the result as netCDF (and optionally .mat).

    Everything that can be checked is checked before compiling (outputs, seed,
    step count, memory, graph, user functions); the output name is reserved
    (OUT.lock) for the whole run, so that a second run writing it is refused at
    once.  SIGINT, SIGTERM and SIGHUP end the run early: the part simulated so
    far is written (attrs partial = 1).

    Exit status: 0; 2 for bad input; 3 with --strict when no path ran to the horizon;
    128 + the signal number when interrupted (130 for Ctrl-C; the finished part is
    written).
    """
    from fuzzybct import _preflight
    from fuzzybct.config import load_scenario
    from fuzzybct.io import check_outputs, output_lock, save_dataset, save_mat

    try:
        if threads is not None:
            import numba

            if not 1 <= threads <= numba.config.NUMBA_NUM_THREADS:
                raise ScenarioError(f"must lie in 1..{numba.config.NUMBA_NUM_THREADS}",
                                    field="--threads", value=threads)
        if on_funnel_exit not in ("stop", "saturate"):
            raise ScenarioError("must be 'stop' or 'saturate'", field="on_funnel_exit",
                                value=on_funnel_exit)
        if noise not in _NOISE_SOURCES:
            raise ScenarioError("must be one of " + ", ".join(map(repr, _NOISE_SOURCES)),
                                field="--noise", value=noise)
        inputs = [scenario] if Path(scenario).is_file() else []
        check_outputs(out, mat=mat, inputs=inputs, overwrite=overwrite)
        sc = load_scenario(scenario).replace(dt=dt, horizon=horizon, noise_scale=noise_scale,
                                             method=method, record_every=record_every,
                                             ftpf=ftpf, rtol=rtol, atol=atol, dt_min=dt_min,
                                             dt_max=dt_max,
                                             adaptive=False if fixed_step else None,
                                             stages=stages)
        if max_steps is not None and not max_steps > 0:
            raise ScenarioError("must be > 0 (agent-steps per path)", field="--max-steps",
                                value=max_steps)
        plan = _preflight.preflight(sc, paths=paths, seed=seed, max_steps=max_steps,
                                    writes=True)
    except ScenarioError as err:
        _fail(err)
    _warn(plan.warnings)
    import fuzzybct.simulation as simmod  # after the checks: its imports take a second

    outputs = [out] + ([mat] if mat is not None else [])
    lock = output_lock(*outputs, field=["--out", "--mat"][:len(outputs)])
    try:
        lock.__enter__()
    except ScenarioError as err:
        _fail(err)
    sig = _Signals()
    try:
        with sig:
            try:
                with warnings.catch_warnings():  # printed above already
                    warnings.simplefilter("ignore", _preflight.PreflightWarning)
                    ds = simmod.simulate(sc, paths=paths, seed=seed,
                                         on_funnel_exit=on_funnel_exit, threads=threads,
                                         max_steps=max_steps, noise=noise)
                sig.disarm()  # a signal from now on is held until the files are written
                save_dataset(ds, out, overwrite=overwrite)
                if mat is not None:
                    save_mat(ds, mat, overwrite=overwrite)
            except ScenarioError as err:
                _fail(err)
            except MemoryError:
                _fail(ScenarioError(f"ran out of memory (the estimate was "
                                    f"{_preflight._size(plan.memory_bytes)}); reduce --paths, "
                                    "shorten --horizon or raise --record-every",
                                    field="memory"))
            except KeyboardInterrupt:
                err_console.print(f"error: interrupted by {sig.name} before the result was "
                                  f"written; nothing was written under {out}", markup=False,
                                  highlight=False, emoji=False, soft_wrap=True)
                raise typer.Exit(sig.exit_code) from None
    finally:
        lock.release()
    partial = bool(ds.attrs["partial"])
    from fuzzybct.stats import summarize

    summary = summarize(ds)
    st = _run_summary(ds, summary, paths, sc,
                      interrupted_by=sig.name if partial else None)
    console.print(f"wrote {out}" + (f" and {mat}" if mat is not None else ""), markup=False,
                  highlight=False)
    if partial or sig.signum is not None:
        if not partial:
            err_console.print(f"{sig.name} arrived after the run; the complete result is "
                              "written", markup=False, highlight=False, soft_wrap=True)
        raise typer.Exit(sig.exit_code)
    if st["n_stopped"] == st["n"]:
        err_console.print(_all_stopped_hint(ds, st), markup=False, highlight=False,
                          soft_wrap=True)
        if strict:
            raise typer.Exit(3)

def outcome_lines(ds, sc=None) -> list[str]:
    """How the paths of a result ended, one line each (for ``run``'s summary).

    With a per-path ``status`` variable (codes of :mod:`fuzzybct._kernel.status`,
    with ``stop_time`` and, where there is one, ``stop_agent``, 1-based, 0 for
    none) every code that occurs is counted; a non-finite leader signal or
    dynamics is named with the first time and the function (from `sc`, the
    scenario, or the result's ``scenario_toml``).  Without it, the funnel exits
    and divergences are counted from ``funnel_exit_time`` and ``diverged_time``.

    Parameters
    ----------
    ds : xarray.Dataset
        A result of :func:`fuzzybct.simulation.simulate`.
    sc : Scenario, optional

    Returns
    -------
    list of str
    """
    P = int(ds.sizes["path"])
    if "status" not in ds:
        n_exit = int(np.isfinite(ds.funnel_exit_time.values).sum())
        n_div = int(np.isfinite(ds.diverged_time.values).sum())
        return [f"funnel exits: {n_exit}/{P}, diverged: {n_div}/{P}"]
    from fuzzybct._kernel import status as st

    codes = np.asarray(ds["status"].values).astype(np.int64).ravel()
    stop = (np.asarray(ds["stop_time"].values, dtype=float).ravel() if "stop_time" in ds
            else np.full(P, np.nan))
    agent = (np.asarray(ds["stop_agent"].values).astype(np.int64).ravel() - 1
             if "stop_agent" in ds else np.full(P, -1))  # the file's agents count from 1
    counts = ", ".join(f"{_status_name(c)}: {int((codes == c).sum())}/{P}"
                       for c in sorted(set(codes.tolist())))
    lines = [f"paths by status: {counts}"]
    for code in (st.NONFINITE_LEADER, st.NONFINITE_DYNAMICS):
        hit = np.nonzero(codes == code)[0]
        if not hit.size:
            continue
        times = stop[hit]
        k = int(hit[np.nanargmin(times)]) if np.isfinite(times).any() else int(hit[0])
        when = f"t = {stop[k]:g} s" if np.isfinite(stop[k]) else "an unknown time"
        who = _function_name(ds, sc, code, int(agent[k]))
        lines.append(f"{_status_name(code)}: {hit.size}/{P} path(s), first at {when} "
                     f"(path {k}): {who} returned a non-finite value")
    return lines


def _status_name(code: int) -> str:
    from fuzzybct._kernel.status import NAMES

    return NAMES[code] if 0 <= code < len(NAMES) else f"status {code}"


def _function_name(ds, sc, code: int, agent: int) -> str:
    """The user-visible name of the function behind a non-finite status."""
    from fuzzybct._kernel import status as st

    if sc is None and "scenario_toml" in ds.attrs:
        import tomllib

        from fuzzybct.config import parse_scenario

        try:
            sc = parse_scenario(tomllib.loads(ds.attrs["scenario_toml"]), source="result")
        except (ScenarioError, tomllib.TOMLDecodeError):
            sc = None
    if code == st.NONFINITE_LEADER:
        if sc is None:
            return "the leader signal"
        ls = sc.leader
        return (f"the leader function {ls.function!r}" if ls.kind == "function"
                else f"the {ls.kind} leader signal")
    if sc is None or not 0 <= agent < sc.n_agents:
        return "the dynamics" + (f" of agent {agent + 1}" if agent >= 0 else "")
    return f"the dynamics {sc.agents[agent].name!r} of agent {agent + 1}"


class _Signals:
    """SIGTERM and SIGHUP handled like SIGINT while a run is under way.

    While armed, the first of them raises ``KeyboardInterrupt`` (which the
    simulation driver turns into a partial result); once disarmed (the run is
    over, the files are being written) a signal is only recorded, the write is
    held until complete (:mod:`fuzzybct.io`), and the exit status still says
    which signal came.  A signal that is ignored (``nohup``) stays ignored.
    """

    _NAMES = {"SIGINT": "SIGINT (Ctrl-C)", "SIGTERM": "SIGTERM", "SIGHUP": "SIGHUP"}

    def __init__(self):
        self.signum = None
        self.armed = True
        self._previous = {}

    def __enter__(self):
        import threading

        if threading.current_thread() is threading.main_thread():
            for name in ("SIGTERM", "SIGHUP"):
                sig = getattr(signal, name, None)
                if sig is None or signal.getsignal(sig) is signal.SIG_IGN:
                    continue
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler if handler is not None else signal.SIG_DFL)
        self._previous.clear()
        return False

    def _handle(self, signum, frame):
        if self.signum is None:
            self.signum = signum
        if self.armed:
            raise KeyboardInterrupt

    def disarm(self) -> None:
        """From now on a signal is recorded, not raised."""
        self.armed = False

    @property
    def name(self) -> str:
        if self.signum is None:
            return self._NAMES["SIGINT"]
        name = signal.Signals(self.signum).name
        return self._NAMES.get(name, name)

    @property
    def exit_code(self) -> int:
        return 128 + (self.signum if self.signum is not None else signal.SIGINT)


def _run_summary(ds, summary, paths, sc=None, interrupted_by=None) -> dict:
    """Print what a run gave, in words and units; return the path status."""
    from fuzzybct.stats import RULE, path_status

    st = path_status(ds)
    say = lambda text: console.print(text, markup=False, highlight=False,  # noqa: E731
                                     soft_wrap=True)
    if ds.attrs["partial"]:
        state = f"PARTIAL (interrupted) by {interrupted_by}" if interrupted_by else \
            "PARTIAL (interrupted)"
    else:
        state = "complete"
    noise = ds.attrs.get("noise")
    say(f"{state}: {paths} path(s), dt = {ds.attrs['dt']:g} s, method = "
        f"{ds.attrs['method']}"
        + (f" ({ds.attrs['stages']} stages)" if "stages" in ds.attrs else "")
        + (f", noise = {noise}" if noise else "")  # the default changed (philox): always said
        + f", horizon {ds.attrs['horizon']:g} s, wall {ds.attrs['wall_time_s']:.1f} s")
    if "accepted_steps" in ds.attrs:
        mode = (f"adaptive (rtol {ds.attrs['rtol']:g}, atol {ds.attrs['atol']:g})"
                if ds.attrs.get("adaptive") else f"fixed dt {ds.attrs['dt']:g} s")
        say(f"implicit steps, {mode}: {ds.attrs['accepted_steps']} accepted, "
            f"{ds.attrs['rejected_steps']} rejected, {ds.attrs['rhs_evaluations']} rhs "
            f"and {ds.attrs['jacobian_evaluations']} Jacobian evaluations")
    say(f"left the funnel: {st['n_exited']}/{st['n']}, diverged: {st['n_diverged']}/{st['n']}, "
        f"step underflow: {st['n_underflow']}/{st['n']}")
    for line in outcome_lines(ds, sc)[1:] if "status" in ds else []:
        say(line)  # the status counts and the non-finite user functions, named
    var = summary.max_abs_z_after_settling_mean
    n = summary.paths_past_settling.values
    say(f"mean of max_(t >= T_s) |z_i1| over the {int(n.max()) if n.size else 0} path(s) "
        f"that ran past T_s to the horizon (sigma_inf = {ds.attrs['sigma_inf']:g}): "
        + _per_agent(var.values))
    if "note" in var.attrs:
        say(f"  {var.attrs['note']}")
    elif st["n_stopped"]:
        say(f"  ({RULE})")
    return st


AGENTS_LISTED = 20
"""Most agents a summary line lists one by one; beyond, it gives the range."""


def _per_agent(values, fmt: str = ".3g") -> str:
    """``agent 1: 0.12, agent 2: 0.3`` for up to :data:`AGENTS_LISTED` agents; for more,
    the largest, the median and the smallest (with their agents) and the NaN count."""
    v = np.asarray(values, dtype=float).ravel()
    if v.size <= AGENTS_LISTED:
        return ", ".join(f"agent {i + 1}: {x:{fmt}}" for i, x in enumerate(v))
    ok = np.isfinite(v)
    nan = f"; NaN for {int((~ok).sum())} of them" if (~ok).any() else ""
    if not ok.any():
        return f"NaN for all {v.size} agents"
    hi, lo = int(np.nanargmax(v)), int(np.nanargmin(v))
    return (f"over {v.size} agents: largest {v[hi]:{fmt}} (agent {hi + 1}), median "
            f"{np.nanmedian(v):{fmt}}, smallest {v[lo]:{fmt}} (agent {lo + 1}){nan}")


def _all_stopped_hint(ds, st) -> str:
    """The warning printed when no path ran to the horizon: likely causes and what to try,
    for the method that was used (an adaptive implicit run is not told to lower --dt)."""
    from fuzzybct.analysis import stopped_text
    from fuzzybct.integrators import IMPLICIT_METHODS

    dt, method = float(ds.attrs["dt"]), str(ds.attrs["method"])
    what = stopped_text(st)
    noise = float(ds.attrs.get("noise_scale", 1.0))
    tail = ("" if noise == 0 else " or --noise-scale 0 to see the deterministic loop") + \
        " (docs/errata.md, items 10-12)."
    if method in IMPLICIT_METHODS and ds.attrs.get("adaptive"):
        rtol, dt_min = float(ds.attrs["rtol"]), float(ds.attrs["dt_min"])
        used = f"method = {method}, adaptive, rtol = {rtol:g}, dt_min = {dt_min:g} s"
        if st.get("n_underflow"):
            cause = (f"the adaptive step had to fall below dt_min = {dt_min:g} s: a loop "
                     "faster or stiffer than the step control follows, or a state that "
                     "runs away (a divergence the error control slows down)")
            fix = (f"rerun at a tighter --rtol (e.g. {rtol / 10:g}): a stop at the same "
                   "time is the loop's, one that moves is the solver's; a lower --dt-min "
                   f"(e.g. {dt_min / 100:g}) lets the step go on")
        else:
            cause = ("gains or filter constants that make the loop unstable, or noise that "
                     "pushes z out of the funnel (the error control resolved the steps)")
            fix = (f"rerun at a tighter --rtol (e.g. {rtol / 10:g}) to tell the solver's "
                   "stop from the loop's")
    elif method in IMPLICIT_METHODS:
        used = f"method = {method}, fixed steps of dt = {dt:g} s"
        cause = ("a fixed step too coarse for this loop, gains or filter constants that make "
                 "the loop unstable, or noise that pushes z out of the funnel")
        fix = (f"a smaller --dt (e.g. {dt / 10:g}), or adaptive steps (leave out "
               "--fixed-step)")
    else:
        used = f"method = {method}, dt = {dt:g} s" + (
            f", {ds.attrs['stages']} stages" if "stages" in ds.attrs else "")
        cause = ("a time step too large for this stiff loop, gains or filter constants "
                 "that make the loop unstable, or noise that pushes z out of the funnel")
        fix = f"a smaller --dt (e.g. {dt / 10:g})"
        if "stages" in ds.attrs:
            fix += f", more --stages (now {ds.attrs['stages']})"
        fix += (", --method trapezoidal (implicit, adaptive steps), `fuzzybct study "
                "convergence` to tell a numerical divergence from a real one")
    return (f"warning: no path ran to the horizon ({what}; {used}). Likely causes: {cause}. "
            f"Try: {fix}, `fuzzybct check` on the scenario with the same --method for its "
            f"stiffness diagnosis{tail}")


@app.command()
def plot(
    result: Path = typer.Argument(..., help="Result file (.nc) written by `fuzzybct run`."),
    out: Path = typer.Option(Path("figures"), help="Output folder (created if missing)."),
    overwrite: bool = typer.Option(False, help="Replace existing figure files."),
):
    """Draw the paper's figures (as its Figs. 2-16) of a result as PNG (300 dpi) and PDF."""
    from fuzzybct.io import load_result
    from fuzzybct.plotting import plot_all

    try:
        ds = load_result(result)
        files = plot_all(ds, out, overwrite=overwrite)
    except ScenarioError as err:
        _fail(err)
    for f in files:
        console.print(f"wrote {f}", markup=False, highlight=False)


@study_app.command("convergence")
def study_convergence(
    scenario: str = typer.Argument(..., help="Built-in name or TOML file."),
    methods: str = typer.Option("euler-maruyama,trapezoidal", help="Comma-separated schemes "
                                "(implicit ones run with fixed steps on each path's "
                                "Brownian tree)."),
    dts: str = typer.Option("1e-4,3e-5,1e-5", help="Comma-separated step sizes [s]."),
    ref_dt: Optional[float] = typer.Option(None, help="Step of the explicit EM reference "
                                                      "[s] (default: smallest dt / 10)."),
    paths: int = typer.Option(8, help="Monte Carlo paths (>= 2)."),
    horizon: Optional[float] = typer.Option(None, help="Simulated time [s]."),
    noise_scale: Optional[float] = typer.Option(None, help="Multiplies every diffusion term."),
    seed: int = typer.Option(0, help="Root seed (the same Brownian paths in every run)."),
    record_every: float = typer.Option(0.01, help="Sampling of y for the strong error [s]."),
    rtol: float = typer.Option(0.05, help="Relative floor of the reference band."),
    threads: Optional[int] = typer.Option(None, help="Number of kernel threads."),
    workers: int = typer.Option(1, help="Worker processes of a local Dask cluster "
                                        "(1: run in this process)."),
    scheduler: Optional[str] = typer.Option(None, envvar="FUZZYBCT_SCHEDULER",
                                            help=_SCHEDULER_HELP),
    paths_per_task: Optional[int] = typer.Option(None, help=_PPT_HELP),
    out: Path = typer.Option(Path("convergence"), help="Output folder."),
    overwrite: bool = typer.Option(False, help="Replace existing output files."),
):
    """Time-step convergence of the schemes against a fine explicit EM reference."""
    from rich.text import Text

    from fuzzybct.io import check_output_path
    from fuzzybct.studies.convergence import (convergence_rows, convergence_study,
                                              parse_float_list, write_convergence)

    try:
        scheduler = _scheduler(scheduler)
        grid = parse_float_list(dts, "--dts")
        names = [m.strip() for m in methods.split(",") if m.strip()]
        if out.exists() and not out.is_dir():
            raise ScenarioError("is a file, expected a folder", field="--out", value=str(out))
        if out.is_dir():
            for suffix in (".nc", ".md", ".png", ".pdf"):
                check_output_path(out / f"convergence{suffix}", overwrite=overwrite)

        def on_run(k, n, label):
            console.print(f"[{k}/{n}] {label}", markup=False, highlight=False)

        result = convergence_study(scenario, methods=names, dts=grid, ref_dt=ref_dt,
                                   paths=paths, horizon=horizon, noise_scale=noise_scale,
                                   seed=seed, record_every=record_every, rtol=rtol,
                                   threads=threads, on_run=on_run, workers=workers,
                                   scheduler=scheduler, paths_per_task=paths_per_task)
        files = write_convergence(result, out, overwrite=overwrite)
    except ScenarioError as err:
        _fail(err)
    header, rows = convergence_rows(result.table, compact=True)
    t = Table(show_header=True, header_style="bold")
    for col in header:
        t.add_column(col, justify="right")
    for r in rows:
        t.add_row(*(Text(c) for c in r))  # Text: "[lo, hi]" is not markup
    Console(width=max(console.width, 150)).print(t)   # wide enough for the columns
    console.print(f"(means over paths; intervals in {out / 'convergence.md'})",
                  markup=False, highlight=False)
    s = result.summary
    console.print(f"reference converged: {'yes' if s['reference_converged'] else 'NO'}")
    for meth, v in s["largest_acceptable_dt"].items():
        console.print(f"largest acceptable dt for {meth}: "
                      f"{'none of the grid' if v is None else f'{v:g} s'}", highlight=False)
    for f in files:
        console.print(f"wrote {f}", markup=False, highlight=False)


@app.command()
def reproduce(
    out: Path = typer.Option(Path("reproduction"), help="Output folder."),
    paths: int = typer.Option(4, help="Paths per run (the noise study: paths per "
                                      "scale)."),
    topologies: bool = typer.Option(False, help="Also run the topology studies (slow); "
                                                "otherwise include the saved tables of "
                                                "--saved-results, if given."),
    saved_results: Optional[Path] = typer.Option(
        None, help="Folder of saved topology tables and implicit reruns to include where "
                   "OUT has none (a checkout's docs/results); default: none, OUT alone."),
    overwrite: bool = typer.Option(False, help="Replace an earlier reproduction in OUT."),
    workers: int = typer.Option(1, help="Worker processes of a local Dask cluster "
                                        "(1: run in this process)."),
    scheduler: Optional[str] = typer.Option(None, envvar="FUZZYBCT_SCHEDULER",
                                            help=_SCHEDULER_HELP),
    paths_per_task: Optional[int] = typer.Option(None, help=_PPT_HELP + " Default: all the "
                                                 "paths of a run."),
):
    """Reproduce Section VI: runs, figures, netCDF results, report.md and report.html.

    Both examples under the paper's and the comparison FTPF (R2), the printed noise, the
    R13 topology variants and a noise study; the plan (runs, paths, dt, estimated time)
    is printed first.
    """
    from fuzzybct.report import reproduce as _reproduce

    def log(line):
        console.print(line, markup=False, highlight=False, soft_wrap=True)

    try:
        scheduler = _scheduler(scheduler)
        _reproduce(out, paths=paths, topologies=topologies, overwrite=overwrite, log=log,
                   progress=None, workers=workers, scheduler=scheduler,
                   paths_per_task=paths_per_task, saved_results=saved_results)
    except ScenarioError as err:
        _fail(err)


@study_app.command("noise")
def study_noise(
    scenario: str = typer.Argument(..., help="Built-in name or TOML file."),
    scales: str = typer.Option("0.01,0.03,0.1,0.3,1", help="Comma-separated noise scales "
                                                           "(1 = the printed noise)."),
    paths: int = typer.Option(4, help="Monte Carlo paths per scale."),
    dt: Optional[float] = typer.Option(None, help="Time step [s] (default: the scenario's)."),
    horizon: Optional[float] = typer.Option(None, help="Simulated time [s] "
                                                       "(default: T_s + 2 s)."),
    method: Optional[str] = typer.Option(None, help="Integration scheme."),
    rtol: Optional[float] = typer.Option(None, help="Relative tolerance of the adaptive "
                                                    "implicit methods."),
    atol: Optional[float] = typer.Option(None, help="Absolute tolerance of the adaptive "
                                                    "implicit methods."),
    seed: int = typer.Option(0, help="Root seed (the same Brownian paths at every scale)."),
    noise: str = typer.Option("philox", help=_NOISE_HELP),
    record_every: Optional[float] = typer.Option(None, help="Sampling interval [s] (default: "
                                                            "0.01 s in whole steps)."),
    threads: Optional[int] = typer.Option(None, help="Number of kernel threads."),
    out: Path = typer.Option(Path("noise"), help="Output folder."),
    overwrite: bool = typer.Option(False, help="Replace existing output files."),
    workers: int = typer.Option(1, help="Worker processes of a local Dask cluster "
                                        "(1: run in this process)."),
    scheduler: Optional[str] = typer.Option(None, envvar="FUZZYBCT_SCHEDULER",
                                            help=_SCHEDULER_HELP),
    paths_per_task: Optional[int] = typer.Option(None, help=_PPT_HELP + " Default: all the "
                                                 "paths of a scale."),
):
    """Funnel-exit, divergence and step-underflow probability and E max|z| against the noise
    scale."""
    from fuzzybct.studies.noise import (noise_markdown, noise_rows, noise_study, parse_scales,
                                        write_noise)

    try:
        scheduler = _scheduler(scheduler)
        grid = parse_scales(scales)
        if out.exists() and not out.is_dir():
            raise ScenarioError("is a file, expected a folder", field="--out", value=str(out))
        if out.is_dir() and not overwrite and (out / "noise.md").exists():
            raise ScenarioError("already holds a noise study (use --overwrite)", field="--out",
                                value=str(out))

        def log(line):
            console.print(line, markup=False, highlight=False)

        results = noise_study(scenario, grid, paths=paths, dt=dt, horizon=horizon, seed=seed,
                              method=method, rtol=rtol, atol=atol, record_every=record_every,
                              noise=noise, threads=threads, log=log, workers=workers,
                              scheduler=scheduler, paths_per_task=paths_per_task)
        files = write_noise(results, out, overwrite=overwrite)
    except ScenarioError as err:
        _fail(err)
    console.print(noise_markdown(noise_rows(results)), markup=False, highlight=False,
                  soft_wrap=True)
    for key in ("markdown", "csv", "png", "pdf"):
        console.print(f"wrote {files[key]}", markup=False, highlight=False)
    console.print(f"wrote {len(files['results'])} result file(s) in {out}", markup=False,
                  highlight=False)


@study_app.command("topologies")
def study_topologies(
    example: str = typer.Argument(..., help="numerical or vehicles."),
    dt: float = typer.Option(1e-5, help="Step of explicit EM [s]; diverged runs are retried "
                                        "at dt / 10."),
    horizon: Optional[float] = typer.Option(None, help="Simulated time [s] (default 1.5 "
                                                       "numerical, 2 vehicles)."),
    retry_horizon: Optional[float] = typer.Option(None, help="Horizon of the retries [s] "
                                                             "(default: the horizon)."),
    workers: Optional[int] = typer.Option(
        None, help="Worker processes of a local Dask cluster (one kernel thread each; 1: "
                   "run in this process) [default: 2, or 1 without the package "
                   "'distributed']."),
    scheduler: Optional[str] = typer.Option(None, envvar="FUZZYBCT_SCHEDULER",
                                            help=_SCHEDULER_HELP),
    limit: Optional[int] = typer.Option(None, help="Simulate only the first N graphs."),
    method: str = typer.Option("euler-maruyama", help="euler-maruyama (with retries at "
                               "dt / 10) or an implicit method (one adaptive run per graph, "
                               "with its coupling mode)."),
    rtol: float = typer.Option(1e-3, help="Tolerance of the implicit method."),
    dt_min: float = typer.Option(1e-10, help="Smallest step of the implicit method [s] "
                                 "(coupled vehicle graphs need 1e-14 to start)."),
    only: Optional[str] = typer.Option(None, help="Simulate only these graph numbers, e.g. "
                                       "'3,5,9-12' (or the numbers a study's CSV gives a "
                                       "status: 'too stiff@topologies_numerical.csv')."),
    out: Path = typer.Option(Path("."), help="Output folder (topologies_<example>.md, .csv; "
                                             "_<method> added for an implicit method)."),
    overwrite: bool = typer.Option(False, help="Replace existing output files."),
):
    """Enumerate the topologies consistent with the paper's text (R13) and simulate each."""
    from fuzzybct.io import check_output_path
    from fuzzybct.studies.topologies import topology_stem, topology_study, write_topologies

    try:
        scheduler = _scheduler(scheduler)
        if workers is None:
            from fuzzybct._cluster import default_workers

            workers = 1 if scheduler is not None else default_workers(
                lambda line: console.print(line, markup=False, highlight=False))
        if out.exists() and not out.is_dir():
            raise ScenarioError("is a file, expected a folder", field="--out", value=str(out))
        for suffix in (".md", ".csv"):
            if out.is_dir():
                check_output_path(out / f"{topology_stem(example, method)}{suffix}",
                                  overwrite=overwrite)

        def log(line):
            console.print(line, markup=False, highlight=False)

        results, meta = topology_study(example, dt=dt, horizon=horizon,
                                       retry_horizon=retry_horizon, workers=workers,
                                       limit=limit, log=log, scheduler=scheduler,
                                       method=method, rtol=rtol, dt_min=dt_min,
                                       indices=None if only is None else _graph_numbers(only))
        files = write_topologies(results, meta, out, overwrite=overwrite)
    except ScenarioError as err:
        _fail(err)
    console.print(f"{meta['count']} text-consistent graphs; " + ", ".join(
        f"{k}: {v}" for k, v in meta["counts"].items()) + f" (wall {meta['wall']:.0f} s)",
        markup=False, highlight=False)
    for key in ("markdown", "csv"):
        console.print(f"wrote {files[key]}", markup=False, highlight=False)


def _graph_numbers(spec: str) -> list[int]:
    """``--only`` of `study topologies`: ``3,5,9-12`` or ``STATUS@CSV``."""
    from fuzzybct.studies.topologies import read_topology_csv

    if "@" in spec:
        status, path = spec.split("@", 1)
        try:
            rows = read_topology_csv(path)
        except ScenarioError as exc:
            raise ScenarioError(exc.rule, field="--only", value=path) from None
        nums = [r["index"] for r in rows if r["status"] == status]
        if not nums:
            raise ScenarioError(f"no graph has the status {status!r} there", field="--only",
                                value=spec)
        return nums
    out = []
    for part in spec.split(","):
        part = part.strip()
        try:
            if "-" in part:
                a, b = (int(v) for v in part.split("-", 1))
                out += list(range(a, b + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise ScenarioError("must be numbers and ranges like 3,5,9-12, or STATUS@CSV",
                                field="--only", value=spec) from None
    return out


@app.command()
def tune(
    scenario: str = typer.Argument(..., help="Built-in name or TOML file."),
    params: str = typer.Option("controller.k", help="Comma-separated parameters, e.g. "
                               "controller.k,controller.tau or controller.k[3] (agent 3)."),
    bounds: Optional[str] = typer.Option(None, help="Comma-separated low:high per parameter "
                                         "(default: a range per known parameter)."),
    objective: str = typer.Option("iae", help="iae, max_u or max_z (minimised among settings "
                                  "that keep the funnel, see --keep)."),
    paths: int = typer.Option(64, help="Monte Carlo paths per trial."),
    keep: float = typer.Option(0.95, help="Required P(keep the funnel over the horizon)."),
    confidence: float = typer.Option(0.95, help="Confidence of the one-sided Wilson lower "
                                     "bound of P(keep) that must reach --keep (0: the "
                                     "fraction of paths itself)."),
    check_paths: Optional[int] = typer.Option(None, help="Fresh paths of the held-out check "
                                              "of the file as written (default: --paths)."),
    noise_scale: Optional[float] = typer.Option(None, help="Multiplies every diffusion term "
                                                "(default: the scenario's)."),
    horizon: Optional[float] = typer.Option(None, help="Simulated time per trial and check "
                                            "(s; default: the scenario's, at most T_s + 2 s)."),
    dt: Optional[float] = typer.Option(None, help="Time step (s)."),
    method: Optional[str] = typer.Option(None, help="Integration scheme of the trials."),
    rtol: Optional[float] = typer.Option(None, help="Tolerance of the adaptive implicit "
                                         "methods."),
    budget: int = typer.Option(12, help="Largest number of trials."),
    seed: int = typer.Option(0, help="Seed of the search and of the trials' paths."),
    workers: int = typer.Option(1, help="Dask worker processes running a generation's "
                                "trials (1: in this process)."),
    scheduler: Optional[str] = typer.Option(None, help="Address of an existing Dask "
                                            "scheduler (or $FUZZYBCT_SCHEDULER)."),
    out: Path = typer.Option(Path("tuned.toml"), help="Tuned scenario file (TOML)."),
    store: Optional[Path] = typer.Option(None, help="Folder of trial files (resumable; "
                                         "default: OUT with suffix .trials)."),
    write_failed: bool = typer.Option(False, help="When the held-out check fails, still "
                                      "write the file, as OUT with .failed before .toml."),
    overwrite: bool = typer.Option(False, help="Replace existing output files."),
):
    """Search for settings that keep the funnel (P >= --keep at --confidence); write the
    tuned scenario only when the file, run as written on fresh paths, passes the same
    rule; also a CSV table and a figure of the trials."""
    import shlex

    from fuzzybct._cluster import Executor
    from fuzzybct.io import check_output_path
    from fuzzybct.tuning import plot_trials, tune as _tune, write_tuned

    table = out.with_suffix(".csv")
    figure = out.with_suffix(".png")
    failed_out = out.with_name(out.stem + ".failed" + (out.suffix or ".toml"))
    written: list[Path] = []
    try:
        for p_, f_ in ((out, "--out"), (table, "table"), (figure, "figure")):
            check_output_path(p_, overwrite=overwrite, field=f_)
        if write_failed:
            check_output_path(failed_out, overwrite=overwrite, field="--out")
        ex = Executor(workers, scheduler,
                      log=lambda line: console.print(line, markup=False, highlight=False))

        def _progress(done, total, best):
            console.print(f"  trials {done}/{total}, best objective "
                          + (f"{best:.5g}" if best is not None else "(none feasible yet)"),
                          highlight=False)

        from fuzzybct.io import output_lock

        with output_lock(out, field="--out"), ex:
            res = _tune(scenario, params, bounds, objective=objective, paths=paths,
                        noise_scale=noise_scale, horizon=horizon, dt=dt, method=method,
                        rtol=rtol, keep=keep, confidence=confidence, budget=budget,
                        seed=seed, store=store or out.with_suffix(".trials"), executor=ex,
                        check_paths=check_paths, progress=_progress)
            if ex.compile_summary():
                console.print(ex.compile_summary(), markup=False, highlight=False)
        s = res.settings
        n_ok = sum(t["feasible"] for t in res.trials)
        console.print(f"{len(res.trials)} trials in {res.wall:.1f} s over {s['horizon']:g} s "
                      f"at noise scale {s['noise_scale']:g}, {n_ok} kept the funnel with "
                      f"P >= {s['keep']:g} at confidence {s['confidence']:g}",
                      highlight=False)
        errors = res.errors()
        if errors:
            n_err = sum(bool(t.get("error")) for t in res.trials)
            _warn([f"{n_err} of {len(res.trials)} trials were refused by the scenario: "
                   + "; ".join(errors[:3])])
        if res.best is None:
            if errors and all(t.get("error") for t in res.trials):
                raise ScenarioError(f"every trial was refused by the scenario: {errors[0]}",
                                    field="--bounds", value=bounds)
            fails = [t for t in res.trials if t.get("first_failure") == t.get("first_failure")]
            latest = max((t["first_failure"] for t in fails), default=float("nan"))
            raise ScenarioError(f"no setting kept the funnel (latest failure at {latest:.3g} s "
                                "among the trials); widen --bounds, add --params, raise "
                                "--budget, or lower --noise-scale", field="--params",
                                value=params)
        console.print("best: " + ", ".join(f"{p.name} = {res.best[p.name]:.6g}"
                                           for p in res.params)
                      + f", {objective} = {res.best['objective']:.5g}", highlight=False)
        if res.note:
            console.print(f"note: {res.note}", markup=False, highlight=False)
        from fuzzybct.tuning import _check_line

        if res.check is not None:
            console.print(_check_line(res), markup=False, highlight=False)
        table.write_text(res.table())
        written.append(table)
        plot_trials(res, figure, overwrite=True)
        written.append(figure)
        command = "fuzzybct " + " ".join(shlex.quote(a) for a in sys.argv[1:])
        if not res.passed:
            if write_failed and res.check is not None:
                kept = write_tuned(res, failed_out, overwrite=overwrite, command=command,
                                   failed=True)
                console.print(f"wrote {kept} (its check failed; for inspection only)",
                              highlight=False)
            for f_ in written:
                f_.unlink(missing_ok=True)
            written.clear()
            err_console.print("error: " + (_check_line(res) if res.check is not None else
                                           "the held-out check was skipped (--check-paths 0)")
                              + f": {out} not written; the trials stay in "
                              f"{store or out.with_suffix('.trials')} for a rerun with more "
                              "--paths, other --bounds or a lower --noise-scale",
                              markup=False, highlight=False, emoji=False, soft_wrap=True)
            raise typer.Exit(1)
        path = write_tuned(res, out, overwrite=overwrite, command=command)
        console.print(f"wrote {path}, table {table}, figure {figure}", highlight=False)
    except ScenarioError as err:
        for f_ in written:
            f_.unlink(missing_ok=True)
        _fail(err)
    except BaseException:
        for f_ in written:  # interrupted or failed: leave nothing that blocks a rerun
            f_.unlink(missing_ok=True)
        raise


@app.command()
def sweep(
    sweep_file: str = typer.Argument(..., help="Sweep file (TOML) or built-in sweep name."),
    out: Path = typer.Option(Path("sweep.nc"), help="netCDF output file."),
    workers: Optional[int] = typer.Option(
        None, help="Worker processes of the local Dask cluster (1: run in this process) "
                   "[default: 2, or 1 without the package 'distributed', said in one "
                   "line]."),
    scheduler: Optional[str] = typer.Option(None, envvar="FUZZYBCT_SCHEDULER",
                                            help=_SCHEDULER_HELP),
    paths_per_task: int = typer.Option(16, help=_PPT_HELP),
    overwrite: bool = typer.Option(False, help="Replace an existing output file."),
):
    """Run a parameter sweep; write one netCDF file of Monte Carlo summaries.

    Each point's paths run as tasks of --paths-per-task paths (on a local Dask
    cluster of --workers processes, or on --scheduler); every finished block and
    point is kept in OUT-stem.points/ as it finishes, so that a rerun after a crash
    or Ctrl-C computes only what is missing. Exit status 1 if some point failed (the
    file is written, with the errors), 130 when interrupted.
    """
    from fuzzybct.io import output_lock
    from fuzzybct.sweep import points_folder, run_sweep

    def log(line):
        err_console.print(line, markup=False, highlight=False, soft_wrap=True)

    stats: dict = {}
    try:
        scheduler = _scheduler(scheduler)
        # a second sweep writing the same result (and points folder) is refused at once
        with output_lock(out, field="--out"):
            ds = run_sweep(sweep_file, out, workers=workers, overwrite=overwrite,
                           scheduler=scheduler, paths_per_task=paths_per_task, log=log,
                           stats=stats)
    except ScenarioError as err:
        _fail(err)
    except KeyboardInterrupt:
        err_console.print(f"interrupted: finished points are kept in {points_folder(out)}; "
                          "run the same command again to resume", markup=False,
                          highlight=False, soft_wrap=True)
        raise typer.Exit(130)
    n, failed = int(ds.attrs["points"]), int(ds.attrs["failed_points"])
    console.print(f"wrote {out}: {n} point(s), {failed} failed "
                  f"(per-point files in {points_folder(out)})", markup=False, highlight=False,
                  soft_wrap=True)
    if stats.get("blocks"):
        console.print(f"blocks: {stats['computed']} computed, {stats['reused']} reused "
                      f"of {stats['blocks']}; wall {stats['wall_s']:.1f} s", markup=False,
                      highlight=False)
    if failed:
        for idx in zip(*np.nonzero(ds["status"].values == "failed")):
            where = ", ".join(f"{ds[k].attrs.get('key', k)} = {ds[k].values[i]}"
                              for k, i in zip(ds["status"].dims, idx))
            console.print(f"failed: {where}: {ds['error'].values[idx]}", markup=False,
                          highlight=False, soft_wrap=True)
        raise typer.Exit(1)


@app.command("sweep-summary")
def sweep_summary(
    result: Path = typer.Argument(..., help="Sweep result (.nc) written by `fuzzybct sweep`."),
    out: Optional[Path] = typer.Option(None, help="Also write the table (sweep_summary.md, "
                                                  ".csv) and figures (PNG, PDF) here."),
    overwrite: bool = typer.Option(False, help="Replace existing output files."),
):
    """Table (and figures) of each statistic of a sweep against each swept parameter."""
    from fuzzybct.io import load_result
    from fuzzybct.sweep import summary_table, write_summary

    try:
        ds = load_result(result)
        text = summary_table(ds)
        files = write_summary(ds, out, overwrite=overwrite) if out is not None else []
    except ScenarioError as err:
        _fail(err)
    console.print(text, markup=False, highlight=False, soft_wrap=True)
    for f in files:
        console.print(f"wrote {f}", markup=False, highlight=False)


@app.command()
def bench(
    quick: bool = typer.Option(False, "--quick",
                               help="Reduced sizes for CI (under 2 minutes, compilation included)."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Also write the result as JSON."),
    max_agent_steps: Optional[float] = typer.Option(
        None, help="Largest paths x agents x steps of one timed run; longer workloads run a "
                   "shorter horizon and are extrapolated (default: quick 1e6, full unlimited)."),
    repeats: Optional[int] = typer.Option(None, help="Repetitions of every timing (>= 3)."),
    only: Optional[str] = typer.Option(
        None, "--only", help="Comma-separated parts to run (agreement, throughput, W1, W2, "
                             "W2_peer, W2_validated, W3, W4, scaling, work); default all."),
    paths: Optional[str] = typer.Option(
        None, "--paths", help="Comma-separated path counts of the throughput rows "
                              "(default: full 256,1000; quick 256)."),
):
    """Benchmark the kernel: NumPy and JAX peers, workloads W1-W4, scaling in N, work.

    Without --quick the workloads run as defined (hours on two cores); see
    benchmarks/README.md.  The JAX peer needs the optional extra ``bench``.
    """
    from dataclasses import replace

    from fuzzybct.io import check_output_path

    try:
        from fuzzybct._bench import bench as bm

        FULL, QUICK, bench_table, run_bench, write_bench_json = (
            bm.FULL, bm.QUICK, bm.bench_table, bm.run_bench, bm.write_bench_json)
        prof = QUICK if quick else FULL
        if max_agent_steps is not None:
            if not max_agent_steps > 0:
                raise ScenarioError("must be > 0", field="--max-agent-steps",
                                    value=max_agent_steps)
            prof = replace(prof, name=f"{prof.name}, max_agent_steps={max_agent_steps:g}",
                           max_agent_steps=float(max_agent_steps))
        if repeats is not None:
            if repeats < 3:
                raise ScenarioError("must be >= 3 (every timing is a median of repeats)",
                                    field="--repeats", value=repeats)
            prof = replace(prof, repeats=int(repeats))
        parts = bm.PARTS
        if only is not None:
            parts = tuple(p.strip() for p in only.split(",") if p.strip())
            for p in parts:
                if p not in bm.PARTS:
                    raise ScenarioError(f"must be one of {', '.join(bm.PARTS)}",
                                        field="--only", value=p)
        if paths is not None:
            try:
                counts = tuple(int(v) for v in paths.split(","))
            except ValueError:
                counts = ()
            if not counts or min(counts) < 1:
                raise ScenarioError("must be comma-separated positive integers",
                                    field="--paths", value=paths)
            prof = replace(prof, throughput_paths=counts)
        if json_out is not None:
            check_output_path(json_out, overwrite=True, field="--json")
        res = run_bench(prof, log=lambda line: console.print(line, markup=False,
                                                             highlight=False), parts=parts)
        console.print(bench_table(res))
        if json_out is not None:
            write_bench_json(res, json_out)
            console.print(f"wrote {json_out}", markup=False, highlight=False)
    except ScenarioError as err:
        _fail(err)


@app.command()
def warmup():
    """Compile the kernel for the built-in models ahead (cached on disk for later runs),
    naming each kernel as it starts and its seconds when it is ready."""
    from fuzzybct import _warmup

    total = _warmup.warm(lambda line: console.print(line, markup=False, highlight=False))
    console.print(f"kernel ready ({total:.1f} s)", markup=False, highlight=False)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``fuzzybct`` console script.

    Usage errors of the command line (a value of the wrong type, an unknown
    option, a missing argument) are one line on stderr, ``error: --paths: 'abc'
    is not an integer``, and exit status 2, like every other refusal.
    """
    click = _click()
    args = list(sys.argv[1:] if argv is None else argv)
    _STATE["debug"] = False  # set by the callback of this invocation
    try:
        rv = app(args=args, standalone_mode=False, prog_name="fuzzybct")
    except getattr(click.exceptions, "NoArgsIsHelpError", ()) as exc:  # click >= 8.2
        text = exc.ctx.get_help()  # a bare command: its help, as before (typer's rich
        if text:                   # help prints itself and returns "")
            click.echo(text)
        return exc.exit_code
    except click.exceptions.UsageError as exc:
        if _STATE["debug"] or "--debug" in args:
            raise
        err_console.print(f"error: {_usage_message(exc, args)}", markup=False,
                          highlight=False, emoji=False, soft_wrap=True)
        return exc.exit_code
    except click.exceptions.ClickException as exc:
        err_console.print(f"error: {' '.join(exc.format_message().split())}", markup=False,
                          highlight=False, emoji=False, soft_wrap=True)
        return exc.exit_code
    except typer.Abort:
        err_console.print("error: aborted", markup=False, highlight=False)
        return 130
    except SystemExit as exc:
        return int(exc.code or 0)
    except MemoryError:
        if _STATE["debug"]:
            raise
        err_console.print("error: out of memory (MemoryError); reduce the problem size",
                          markup=False, highlight=False)
        return 2
    except Exception as exc:  # noqa: BLE001 - a bug: one line, the traceback with --debug
        if _STATE["debug"] or "--debug" in args:
            raise
        err_console.print(f"error: unexpected {type(exc).__name__}: "
                          f"{' '.join(str(exc).split())[:300]} (a bug in fuzzybct; run with "
                          "--debug for the traceback)", markup=False, highlight=False,
                          emoji=False, soft_wrap=True)
        return 1
    return int(rv) if isinstance(rv, int) else 0


def _click():
    """The click that typer runs on (typer >= 0.24 carries its own copy as ``typer._click``)."""
    try:
        import typer._click as vendored

        return vendored
    except ImportError:  # pragma: no cover - typer on the click package
        import click

        return click


def _usage_message(exc, args) -> str:
    """One line for a click usage error, naming the option and the offending value."""
    click = _click()

    param = getattr(exc, "param", None)
    if param is not None:
        opts = list(getattr(param, "opts", None) or [])
        is_arg = getattr(param, "param_type_name", "") == "argument"
        name = str(getattr(param, "name", "") or "value").upper() if is_arg or not opts \
            else max(opts, key=len)
        if isinstance(exc, click.exceptions.MissingParameter):
            return f"missing {'argument' if is_arg else 'option'} {name} (see --help)"
        if isinstance(exc, click.exceptions.BadParameter):
            msg = " ".join(str(exc.message).split()).rstrip(".")
            low = msg.lower()
            rule = ("is not an integer" if "integer" in low else
                    "is not a number" if ("float" in low or "number" in low) else
                    "is not a boolean" if "bool" in low else None)
            value = _given_value(opts, args)
            if value is not None and rule:
                return f"{name}: {value!r} {rule}"
            return f"{name}: {msg}"
    text = " ".join(exc.format_message().split()).rstrip(".")
    return text[0].lower() + text[1:] if text[:1].isupper() and text[1:2].islower() else text


def _given_value(opts, args):
    """The value given on the command line for an option (``--paths abc``, ``--paths=abc``)."""
    for k, a in enumerate(args):
        for o in opts:
            if a == o and k + 1 < len(args):
                return args[k + 1]
            if a.startswith(o + "="):
                return a[len(o) + 1:]
    return None


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
