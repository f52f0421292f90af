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
    from fuzzybct.simulate import simulate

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


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``fuzzybct`` console script."""
    try:
        app(args=argv, standalone_mode=True)
    except SystemExit as exc:
        return int(exc.code or 0)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
