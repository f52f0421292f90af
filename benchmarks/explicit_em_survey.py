"""Survey: the largest step at which explicit Euler-Maruyama stays stable, per scenario.

For every built-in scenario and noise scale (default 0, 0.1 and 1) the script
walks down the grid ``1e-4, 3e-5, 1e-5, 3e-6, 1e-6, 3e-7, 1e-7`` and stops at
the first ``dt`` at which no path diverges over the horizon ("stable"; a
divergence is a state that is not finite or exceeds
:data:`fuzzybct.simulation.DIVERGENCE_LIMIT`).  A path that leaves the funnel
stops there (policy ``"stop"``) and counts as a funnel exit, not as a
divergence.  At the stable ``dt`` it reports, per agent, the mean over paths of
``max_{t >= T_s} |z_i1|`` (eq. 11), the funnel-exit and divergence rates and
the wall time per path.

Cost control
------------
Each (scenario, noise) cell has a wall-time budget: an equal share of what is
left of the total (``--budget``) when the cell starts, so that cheap cells
leave more to the later ones.  Before a run the script predicts its cost from
the throughput measured so far (agent-steps per second).  If the full horizon
does not fit in what is left of the cell's budget, the horizon is shortened to
what fits; a horizon shorter than ``T_s + --min-past-settling`` cannot show
stability past ``T_s``, so such a run is only a *probe* (at least 0.01 s): a
loop that diverges in its first instants is cheap to show and the descent goes
on, while a probe without divergence ends the cell as "not found down to <last
dt tried> (budget)".  Every shortened horizon is reported.  Without noise all
paths are the same, so the noise-free cells run one path
(``--paths-noise-free``).  When paths left the funnel at the stable ``dt``, one
more run at the next finer ``dt`` (same paths) tells whether the exits belong
to the loop or to the integrator.

Usage::

    nice -n 10 python benchmarks/explicit_em_survey.py --json survey.json --markdown survey.md

The markdown holds one table per noise level and the descent of every cell.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np

from fuzzybct.config import builtin_scenarios, load_scenario
from fuzzybct.simulation import simulate

GRID = (1e-4, 3e-5, 1e-5, 3e-6, 1e-6, 3e-7, 1e-7)


def _executed_agent_steps(ds) -> float:
    """Agent-steps actually simulated (stopped paths count up to their stop)."""
    h = ds.attrs["horizon"]
    stop = np.fmin(ds.funnel_exit_time.values, ds.diverged_time.values)
    t_run = np.where(np.isfinite(stop), stop, h)
    return float(t_run.sum() / ds.attrs["dt"] * ds.sizes["agent"])


def survey_cell(name: str, noise: float, *, horizon: float, paths: int, budget: float,
                min_past: float, rate: list, seed: int, record_every: float,
                log=print) -> dict:
    """Walk down the grid for one (scenario, noise); return the descent and the verdict."""
    sc = load_scenario(name)
    ts = float(sc.performance.settling_time or 0.0)
    n_agents = sc.n_agents
    spent = 0.0
    tries = []
    verdict = None
    for dt in GRID:
        left = budget - spent
        per_second = rate[0] / rate[1] if rate[1] > 0 else 1e6
        cost_full = horizon / dt * n_agents * paths / per_second
        h = horizon
        probe = False
        if cost_full > left:
            h = math.floor(left * per_second * dt / (n_agents * paths) * 100) / 100
            if h < ts + min_past:
                # too short to judge stability past T_s; still worth a probe: a loop that
                # dies in its first instants at this dt is cheap to show
                probe = True
                if h < 0.01:
                    verdict = {"stable_dt": None, "reason": "budget",
                               "not_found_down_to": tries[-1]["dt"] if tries else None}
                    log(f"  {name} noise {noise:g}: budget left {left:.0f} s does not cover "
                        f"dt = {dt:g} (needs about {cost_full:.0f} s for {horizon:g} s)")
                    break
        rec = _one_run(sc, dt, h, paths, noise, seed, record_every, rate)
        rec["probe"] = probe
        spent += rec["wall_s"]
        tries.append(rec)
        _log_run(log, name, noise, rec, what="short probe" if probe else "")
        if rec["n_div"] == 0:
            if probe:
                verdict = {"stable_dt": None, "reason": "budget",
                           "not_found_down_to": tries[-2]["dt"] if len(tries) > 1 else None,
                           "survived_probe": {"dt": dt, "horizon": h}}
            else:
                verdict = {"stable_dt": dt, "reason": "stable"}
            break
    if verdict is None:
        verdict = {"stable_dt": None, "reason": "grid", "not_found_down_to": GRID[-1]}
    # funnel exits at the stable dt: the loop's or the integrator's?  One run at the next
    # finer dt, over the same paths and horizon, if the budget allows.
    confirm = None
    if verdict["stable_dt"] is not None and tries[-1]["n_exit"] > 0:
        k = GRID.index(verdict["stable_dt"])
        last = tries[-1]
        if k + 1 < len(GRID):
            dt = GRID[k + 1]
            stop = [v for v in last["exit_times"]] + [last["horizon"]] * (
                last["paths"] - last["n_exit"])
            per_second = rate[0] / rate[1] if rate[1] > 0 else 1e6
            cost = sum(stop) / dt * n_agents / per_second
            if cost <= budget - spent:
                confirm = _one_run(sc, dt, last["horizon"], paths, noise, seed,
                                   record_every, rate)
                spent += confirm["wall_s"]
                _log_run(log, name, noise, confirm, what="exit check")
            else:
                log(f"  {name} noise {noise:g}: no budget to check the exits at dt {dt:g}")
    return {"scenario": name, "noise_scale": noise, "settling_time": ts,
            "n_agents": n_agents, "tries": tries, "exit_check": confirm, "budget_s": budget,
            "spent_s": spent, **verdict}


def _one_run(sc, dt, h, paths, noise, seed, record_every, rate) -> dict:
    """One explicit EM run; its divergences, exits and statistics."""
    n_agents = sc.n_agents
    t0 = time.perf_counter()
    ds = simulate(sc, paths=paths, seed=seed, dt=dt, horizon=h, noise_scale=noise,
                  method="euler-maruyama", record_every=max(record_every, dt),
                  progress=False)
    wall = time.perf_counter() - t0
    rate[0] += _executed_agent_steps(ds)
    rate[1] += ds.attrs["wall_time_s"]
    ex = ds.funnel_exit_time.values
    dv = ds.diverged_time.values
    zmax = ds.max_abs_z_after_settling.values
    with np.errstate(all="ignore"):
        zmean = [None if np.all(np.isnan(zmax[:, i])) else float(np.nanmean(zmax[:, i]))
                 for i in range(n_agents)]
    umax = float(np.nanmax(ds.max_abs_u.values)) if np.any(
        np.isfinite(ds.max_abs_u.values)) else None
    return {"dt": dt, "horizon": h, "paths": paths, "n_div": int(np.isfinite(dv).sum()),
            "n_exit": int(np.isfinite(ex).sum()),
            "div_times": [float(v) for v in dv[np.isfinite(dv)]],
            "exit_times": [float(v) for v in ex[np.isfinite(ex)]],
            "zmax_mean": zmean,
            "zmax_n": [int(np.isfinite(zmax[:, i]).sum()) for i in range(n_agents)],
            "umax": umax, "wall_s": wall, "wall_per_path_s": wall / paths,
            "kernel_wall_s": float(ds.attrs["wall_time_s"])}


def _log_run(log, name, noise, rec, what="") -> None:
    log(f"  {name} noise {noise:g} dt {rec['dt']:g} horizon {rec['horizon']:g}"
        f"{' (' + what + ')' if what else ''}: diverged {rec['n_div']}/{rec['paths']} "
        f"{['%.3g' % v for v in rec['div_times']]}, exits {rec['n_exit']}/{rec['paths']} "
        f"{['%.3g' % v for v in rec['exit_times']]}, wall {rec['wall_s']:.1f} s")


def _fmt(v, d=3):
    if v is None:
        return "n/a"
    return f"{v:.{d}g}"


def to_markdown(cells: list, noises) -> str:
    """Tables of the survey (one per noise level) and the descent of every cell."""
    out = []
    for noise in noises:
        rows = [c for c in cells if c["noise_scale"] == noise]
        if not rows:
            continue
        out += [f"#### noise_scale = {noise:g}", "",
                "| scenario | largest stable dt | horizon [s] | paths | E max\\|z_i1\\| "
                "(t>=T_s), agents 1..N | funnel exits | diverged | max\\|u\\| | wall per "
                "path [s] | exits at the next finer dt |",
                "|---|---|---|---|---|---|---|---|---|---|"]
        for c in rows:
            if c["stable_dt"] is None:
                last = c.get("not_found_down_to")
                why = "budget" if c["reason"] == "budget" else "end of the grid"
                pr = c.get("survived_probe")
                if pr:
                    why += f"; no divergence in a {pr['horizon']:g} s probe at {pr['dt']:g}"
                out.append(f"| {c['scenario']} | not found down to {_fmt(last)} ({why}) "
                           "| | | | | | | | |")
                continue
            r = c["tries"][-1]
            z = ", ".join(_fmt(v) for v in r["zmax_mean"])
            ex = f"{r['n_exit']}/{r['paths']}"
            if r["exit_times"]:
                ex += " (t = " + ", ".join(f"{v:.2f}" for v in sorted(r["exit_times"])) + ")"
            chk = c.get("exit_check")
            if chk is None:
                chk_s = "-" if r["n_exit"] == 0 else "not run"
            else:
                chk_s = (f"dt {chk['dt']:g}: {chk['n_exit']}/{chk['paths']}"
                         + (" (t = " + ", ".join(f"{v:.2f}" for v in sorted(chk["exit_times"]))
                            + ")" if chk["exit_times"] else "")
                         + (f", diverged {chk['n_div']}" if chk["n_div"] else ""))
            out.append(f"| {c['scenario']} | {_fmt(r['dt'])} | {r['horizon']:g} | "
                       f"{r['paths']} | {z} | {ex} | {r['n_div']}/{r['paths']} | "
                       f"{_fmt(r['umax'])} | {r['wall_per_path_s']:.2f} | {chk_s} |")
        out.append("")
    out += ["#### Descent (every run)", "",
            "| scenario | noise | dt | horizon | diverged (times) | exits (times) | "
            "E max\\|z\\| after T_s (max agent) | wall [s] |", "|---|---|---|---|---|---|---|---|"]
    for c in cells:
        for r in c["tries"] + ([c["exit_check"]] if c.get("exit_check") else []):
            dv = ", ".join(f"{v:.3g}" for v in sorted(r["div_times"]))
            ex = ", ".join(f"{v:.3g}" for v in sorted(r["exit_times"]))
            zs = [v for v in r["zmax_mean"] if v is not None]
            out.append(f"| {c['scenario']} | {c['noise_scale']:g} | {r['dt']:g} | "
                       f"{r['horizon']:g} | {r['n_div']}/{r['paths']}"
                       f"{' (' + dv + ')' if dv else ''} | {r['n_exit']}/{r['paths']}"
                       f"{' (' + ex + ')' if ex else ''} | {_fmt(max(zs)) if zs else 'n/a'} | "
                       f"{r['wall_s']:.1f} |")
    out.append("")
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenarios", default=",".join(builtin_scenarios()))
    p.add_argument("--noise", default="0,0.1,1")
    p.add_argument("--horizon", type=float, default=2.0)
    p.add_argument("--paths", type=int, default=4)
    p.add_argument("--paths-noise-free", type=int, default=1)
    p.add_argument("--budget", type=float, default=1800.0,
                   help="total wall seconds; each (scenario, noise) cell gets an equal "
                        "share of what is left when it starts")
    p.add_argument("--min-past-settling", type=float, default=0.2,
                   help="a shortened horizon still reaches T_s + this [s]")
    p.add_argument("--record-every", type=float, default=0.01)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None)
    p.add_argument("--markdown", default=None)
    p.add_argument("--from-json", default=None,
                   help="only rewrite the markdown from a JSON file of an earlier run")
    a = p.parse_args(argv)
    if a.from_json:
        with open(a.from_json) as fh:
            saved = json.load(fh)
        noises = [float(v) for v in saved["args"]["noise"].split(",")]
        md = to_markdown(saved["cells"], noises)
        if a.markdown:
            with open(a.markdown, "w") as fh:
                fh.write(md)
        print(md)
        return 0
    names = [s.strip() for s in a.scenarios.split(",") if s.strip()]
    noises = [float(v) for v in a.noise.split(",")]
    rate = [0.0, 0.0]
    simulate(names[0], paths=1, horizon=1e-3, dt=1e-5, progress=False)   # compile
    cells = []
    t0 = time.perf_counter()
    n_cells = len(names) * len(noises)
    for name in names:
        for noise in noises:
            paths = a.paths_noise_free if noise == 0 else a.paths
            share = (a.budget - (time.perf_counter() - t0)) / (n_cells - len(cells))
            cells.append(survey_cell(name, noise, horizon=a.horizon, paths=paths,
                                     budget=share, min_past=a.min_past_settling,
                                     rate=rate, seed=a.seed, record_every=a.record_every,
                                     log=lambda s: print(s, flush=True)))
            if a.json:
                with open(a.json, "w") as fh:
                    json.dump({"cells": cells, "args": vars(a)}, fh, indent=1)
    total = time.perf_counter() - t0
    md = to_markdown(cells, noises)
    md += (f"\nTotal wall time {total:.0f} s; measured throughput "
           f"{rate[0] / max(rate[1], 1e-9):.3g} agent-steps/s.\n")
    if a.markdown:
        with open(a.markdown, "w") as fh:
            fh.write(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
