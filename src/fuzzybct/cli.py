"""The ``fuzzybct`` command line.

Every refusal of bad input prints one line (``error: <file>: <field> = <value>:
<rule>``) on stderr and exits with status 2; ``--debug`` shows the traceback
instead.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from fuzzybct.errors import ScenarioError

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Fuzzy adaptive fault-tolerant bipartite consensus tracking "
                       "(stochastic multi-agent systems, signed digraphs, FTPF).")
study_app = typer.Typer(no_args_is_help=True,
                        help="Studies: convergence of the integrators, noise level, topologies.")
app.add_typer(study_app, name="study")
console = Console()
err_console = Console(stderr=True)
_STATE = {"debug": False}


@app.callback()
def _main(debug: bool = typer.Option(False, "--debug", help="Show tracebacks on errors.")):
    _STATE["debug"] = debug


def _fail(err: Exception) -> None:
    if _STATE["debug"]:
        raise err
    err_console.print(f"error: {err}", markup=False, highlight=False, emoji=False,
                      soft_wrap=True)
    raise typer.Exit(2)


def _fmt_set(idx) -> str:
    return "{" + ", ".join(str(i + 1) for i in idx) + "}"


@app.command()
def check(scenario: str = typer.Argument(..., help="Built-in name or TOML file.")):
    """Load and validate a scenario; print the graph facts and Assumptions 1-3."""
    from fuzzybct.config import initial_consensus_error, load_scenario

    try:
        sc = load_scenario(scenario)
    except ScenarioError as err:
        _fail(err)
    g = sc.graph
    N = sc.n_agents
    console.print(f"[bold]scenario[/bold] {sc.name}  ({sc.source})")
    if sc.description:
        console.print(f"  {sc.description}")
    if sc.reconstruction:
        console.print(f"  topology: {sc.reconstruction}")
    console.print(f"N = {N} followers")
    z0 = initial_consensus_error(sc)
    s0 = float(sc.performance(0.0))
    t = Table(show_header=True, header_style="bold")
    for col in ("agent", "order n_i", "actuators M", "sgn(l_ih)", "S_i", "|z_i1(0)|",
                "sigma(0)", "inside"):
        t.add_column(col, justify="right")
    for i, a in enumerate(sc.agents):
        signs = " ".join("+" if s > 0 else "-" for s in a.input_signs)
        t.add_row(str(i + 1), str(a.order), str(a.n_actuators), signs, f"{int(g.gauge[i]):+d}",
                  f"{abs(z0[i]):.4g}", f"{s0:.4g}", "yes" if abs(z0[i]) < s0 else "NO")
    console.print(t)
    v1, v2 = g.partition
    console.print(f"partition (Lemma 2): V1 = {_fmt_set(v1)}, V2 = {_fmt_set(v2)}")
    console.print(f"hbar(L + B) = {g.hbar:.6g}")
    bound = g.bound(sc.performance.sigma_inf)
    console.print(f"bound sigma_inf * sqrt(N) / hbar (eq. 41) = {bound:.6g}")
    console.print(f"performance: {sc.performance.label}")
    console.print("Assumption 1 (leader-rooted spanning tree, structural balance): holds")
    n_act = [a.n_actuators for a in sc.agents]
    console.print(f"Assumption 2 (at most M - 1 actuators in TLOE at once): holds "
                  f"({len(sc.faults)} fault windows)")
    console.print("Assumption 3 (signs of l_ih known): holds "
                  f"(M = {n_act[0] if len(set(n_act)) == 1 else n_act})")


@app.command()
def run(
    scenario: str = typer.Argument(..., help="Built-in name or TOML file."),
    paths: int = typer.Option(1, help="Number of Monte Carlo paths."),
    seed: int = typer.Option(0, help="Root seed (numpy SeedSequence)."),
    dt: Optional[float] = typer.Option(None, help="Time step [s]."),
    horizon: Optional[float] = typer.Option(None, help="Simulated time [s]."),
    noise_scale: Optional[float] = typer.Option(None, help="Multiplies every diffusion term."),
    ftpf: str = typer.Option("improved", help="improved (the paper's) or classic (R2)."),
    method: Optional[str] = typer.Option(None, help="Integration scheme."),
    record_every: Optional[float] = typer.Option(None, help="Sampling interval [s]."),
    on_funnel_exit: str = typer.Option("stop", help="stop or saturate."),
    threads: Optional[int] = typer.Option(None, help="Number of kernel threads."),
    out: Path = typer.Option(Path("result.nc"), help="netCDF output file."),
    mat: Optional[Path] = typer.Option(None, help="Also write a MATLAB .mat file."),
    overwrite: bool = typer.Option(False, help="Replace existing output files."),
):
    """Simulate a scenario and write the result as netCDF (and optionally .mat)."""
    from fuzzybct.io import check_output_path, save_dataset, save_mat
    from fuzzybct.simulation import simulate

    try:
        if threads is not None:
            import numba

            if not 1 <= threads <= numba.config.NUMBA_NUM_THREADS:
                raise ScenarioError(f"must lie in 1..{numba.config.NUMBA_NUM_THREADS}",
                                    field="--threads", value=threads)
        check_output_path(out, overwrite=overwrite)
        if mat is not None:
            check_output_path(mat, overwrite=overwrite, field="--mat")
        ds = simulate(scenario, paths=paths, seed=seed, dt=dt, horizon=horizon,
                      noise_scale=noise_scale, method=method, record_every=record_every,
                      on_funnel_exit=on_funnel_exit, threads=threads, ftpf=ftpf)
        save_dataset(ds, out, overwrite=overwrite)
        if mat is not None:
            save_mat(ds, mat, overwrite=overwrite)
    except ScenarioError as err:
        _fail(err)
    n_exit = int(np.isfinite(ds.funnel_exit_time.values).sum())
    n_div = int(np.isfinite(ds.diverged_time.values).sum())
    state = "PARTIAL (interrupted)" if ds.attrs["partial"] else "complete"
    console.print(f"{state}: {paths} path(s), dt = {ds.attrs['dt']:g}, "
                  f"method = {ds.attrs['method']}, wall {ds.attrs['wall_time_s']:.1f} s")
    console.print(f"funnel exits: {n_exit}/{paths}, diverged: {n_div}/{paths}")
    zmax = ds.max_abs_z_after_settling.mean("path").values
    console.print("mean over paths of max_{t >= T_s} |z_i1|: "
                  + ", ".join(f"agent {i + 1}: {v:.3g}" for i, v in enumerate(zmax)))
    console.print(f"wrote {out}" + (f" and {mat}" if mat is not None else ""))
    if ds.attrs["partial"]:
        raise typer.Exit(130)


@app.command()
def plot(
    result: Path = typer.Argument(..., help="Result file (.nc) written by `fuzzybct run`."),
    out: Path = typer.Option(Path("figures"), help="Output folder (created if missing)."),
):
    """Draw the paper's figures (cf. Figs. 2-16) of a result as PNG (300 dpi) and PDF."""
    from fuzzybct.io import load_result
    from fuzzybct.plotting import plot_all

    try:
        ds = load_result(result)
        files = plot_all(ds, out)
    except ScenarioError as err:
        _fail(err)
    for f in files:
        console.print(f"wrote {f}", markup=False, highlight=False)


@study_app.command("convergence")
def study_convergence(
    scenario: str = typer.Argument(..., help="Built-in name or TOML file."),
    methods: str = typer.Option("euler-maruyama,implicit-em", help="Comma-separated schemes."),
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
    out: Path = typer.Option(Path("convergence"), help="Output folder."),
    overwrite: bool = typer.Option(False, help="Replace existing output files."),
):
    """Time-step convergence of the schemes against a fine explicit EM reference."""
    from rich.text import Text

    from fuzzybct.io import check_output_path
    from fuzzybct.studies.convergence import (convergence_rows, convergence_study,
                                              parse_float_list, write_convergence)

    try:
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
                                   threads=threads, on_run=on_run)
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
    paths: int = typer.Option(4, help="Paths per run (the stiff vehicle variants get "
                                      "paths // 4; the noise study paths per scale)."),
    topologies: bool = typer.Option(False, help="Also run the topology studies (slow); "
                                                "otherwise include the saved tables."),
    overwrite: bool = typer.Option(False, help="Replace an earlier reproduction in OUT."),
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
        _reproduce(out, paths=paths, topologies=topologies, overwrite=overwrite, log=log,
                   progress=None)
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
    seed: int = typer.Option(0, help="Root seed (the same Brownian paths at every scale)."),
    threads: Optional[int] = typer.Option(None, help="Number of kernel threads."),
    out: Path = typer.Option(Path("noise"), help="Output folder."),
    overwrite: bool = typer.Option(False, help="Replace existing output files."),
):
    """Funnel-exit and divergence probability and E max|z| against the noise scale."""
    from fuzzybct.studies.noise import (noise_markdown, noise_rows, noise_study, parse_scales,
                                        write_noise)

    try:
        grid = parse_scales(scales)
        if out.exists() and not out.is_dir():
            raise ScenarioError("is a file, expected a folder", field="--out", value=str(out))
        if out.is_dir() and not overwrite and (out / "noise.md").exists():
            raise ScenarioError("already holds a noise study (use --overwrite)", field="--out",
                                value=str(out))

        def log(line):
            console.print(line, markup=False, highlight=False)

        results = noise_study(scenario, grid, paths=paths, dt=dt, horizon=horizon, seed=seed,
                              method=method, threads=threads, log=log)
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
    workers: int = typer.Option(2, help="Worker processes (one kernel thread each)."),
    limit: Optional[int] = typer.Option(None, help="Simulate only the first N graphs."),
    out: Path = typer.Option(Path("."), help="Output folder (topologies_<example>.md, .csv)."),
    overwrite: bool = typer.Option(False, help="Replace existing output files."),
):
    """Enumerate the topologies consistent with the paper's text (R13) and simulate each."""
    from fuzzybct.io import check_output_path
    from fuzzybct.studies.topologies import topology_study, write_topologies

    try:
        if out.exists() and not out.is_dir():
            raise ScenarioError("is a file, expected a folder", field="--out", value=str(out))
        for suffix in (".md", ".csv"):
            if out.is_dir():
                check_output_path(out / f"topologies_{example}{suffix}", overwrite=overwrite)

        def log(line):
            console.print(line, markup=False, highlight=False)

        results, meta = topology_study(example, dt=dt, horizon=horizon,
                                       retry_horizon=retry_horizon, workers=workers,
                                       limit=limit, log=log)
        files = write_topologies(results, meta, out, overwrite=overwrite)
    except ScenarioError as err:
        _fail(err)
    console.print(f"{meta['count']} text-consistent graphs; " + ", ".join(
        f"{k}: {v}" for k, v in meta["counts"].items()) + f" (wall {meta['wall']:.0f} s)",
        markup=False, highlight=False)
    for key in ("markdown", "csv"):
        console.print(f"wrote {files[key]}", markup=False, highlight=False)


@app.command()
def sweep(
    sweep_file: str = typer.Argument(..., help="Sweep file (TOML) or built-in sweep name."),
    out: Path = typer.Option(Path("sweep.nc"), help="netCDF output file."),
    workers: int = typer.Option(2, help="Worker processes (1: run in this process)."),
    overwrite: bool = typer.Option(False, help="Replace an existing output file."),
):
    """Run a parameter sweep; write one netCDF file of Monte Carlo summaries.

    Finished points are kept in OUT-stem.points/ as they finish, so that a rerun
    after a crash or Ctrl-C resumes. Exit status 1 if some point failed (the file
    is written, with the errors), 130 when interrupted.
    """
    from fuzzybct.sweep import points_folder, run_sweep

    try:
        ds = run_sweep(sweep_file, out, workers=workers, overwrite=overwrite)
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
    if failed:
        for idx in zip(*np.nonzero(ds["status"].values == "failed")):
            where = ", ".join(f"{k} = {ds[k].values[i]}" for k, i in zip(ds["status"].dims, idx))
            console.print(f"failed: {where}: {ds['error'].values[idx]}", markup=False,
                          highlight=False, soft_wrap=True)
        raise typer.Exit(1)


def _load_bench():
    """The benchmark lives in the repository (``benchmarks/bench.py``), not in the
    installed package: load it from the checkout this package runs from."""
    import importlib.util

    path = Path(__file__).resolve().parents[2] / "benchmarks" / "bench.py"
    if not path.is_file():
        raise ScenarioError("the benchmark is part of the repository, not of the installed "
                            "package: run it from a checkout (python benchmarks/bench.py)",
                            field="benchmarks/bench.py")
    if "fuzzybct_benchmarks_bench" in sys.modules:
        return sys.modules["fuzzybct_benchmarks_bench"]
    spec = importlib.util.spec_from_file_location("fuzzybct_benchmarks_bench", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["fuzzybct_benchmarks_bench"] = mod
    spec.loader.exec_module(mod)
    return mod


@app.command()
def bench(
    quick: bool = typer.Option(False, "--quick",
                               help="Reduced sizes for CI (under 2 minutes, compilation included)."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Also write the result as JSON."),
    max_agent_steps: Optional[float] = typer.Option(
        None, help="Largest paths x agents x steps of one timed run; longer workloads run a "
                   "shorter horizon and are extrapolated (default: quick 1e6, full unlimited)."),
    repeats: Optional[int] = typer.Option(None, help="Repetitions of every timing (>= 3)."),
):
    """Benchmark the kernel: NumPy peer, workloads W1-W4, scaling in N, roofline.

    Without --quick the workloads run as defined (hours on two cores); see
    benchmarks/README.md.
    """
    from dataclasses import replace

    from fuzzybct.io import check_output_path

    try:
        bm = _load_bench()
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
        if json_out is not None:
            check_output_path(json_out, overwrite=True, field="--json")
        res = run_bench(prof, log=lambda line: console.print(line, markup=False,
                                                             highlight=False))
        console.print(bench_table(res))
        if json_out is not None:
            write_bench_json(res, json_out)
            console.print(f"wrote {json_out}", markup=False, highlight=False)
    except ScenarioError as err:
        _fail(err)


@app.command()
def warmup():
    """Compile the kernel for the built-in models ahead (cached on disk for later runs)."""
    import time

    from fuzzybct._kernel.compile import warmup as _warmup

    t0 = time.perf_counter()
    _warmup()
    console.print(f"kernel ready ({time.perf_counter() - t0:.1f} s)", markup=False,
                  highlight=False)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``fuzzybct`` console script."""
    try:
        app(args=argv, standalone_mode=True)
    except SystemExit as exc:
        return int(exc.code or 0)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
