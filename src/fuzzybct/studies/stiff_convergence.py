"""Convergence of the implicit and adaptive schemes against fine explicit EM on the same Brownian paths.

Every run of one study reads the same virtual Brownian tree per path
(:mod:`fuzzybct._kernel.brownian`): explicit Euler-Maruyama at ``ref_dt`` (the reference)
and at ``2 ref_dt`` (the reference's own check), backward Euler and trapezoidal at fixed
steps, and both with adaptive steps at several tolerances.  Steps are dyadic
(``2**-k`` s), so the fixed-step increments are the tree's nodes.

Statistics per run (over the paths)
-----------------------------------
``zmax``      ``E max_{t >= T_s} |z_i1|`` per agent (eq. 11), over the accepted step points.
``err_zmax``  ``max_i |zmax_i - zmax_i^ref| / zmax_i^ref``: relative error of the mean.
``err_path``  ``E max_i |max|z|_{p,i} - max|z|^ref_{p,i}| / zmax_i^ref``: pathwise (strong)
              relative error of the same quantity on the same path.
``err_x``     ``E max_i |x_i1(T) - x_i1^ref(T)|``: strong error of the outputs at the horizon.
``steps``     accepted + rejected steps per path; ``evals``: block right-hand-side
              evaluations per path (a network evaluation counts ``N``; every lane of a
              block is evaluated, stopped ones too); ``jac``: block Jacobians per path; ``wall``: seconds for all paths (this machine, one core).
``status``    paths per status code (0 ok, 1 funnel exit, 2 diverged, 3 step underflow).

Acceptance (as in :mod:`fuzzybct.studies.convergence`): every agent's ``zmax`` within
``max(MC half-width of the reference, accept_rtol |zmax^ref|)`` of the reference, and no
path stopping where no reference path stops.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

__all__ = ["stiff_convergence", "to_markdown"]


def _model(scenario, noise_scale):
    from fuzzybct._kernel.layout import pack
    from fuzzybct.simulation import initial_state

    m = pack(scenario, noise_scale=noise_scale, mu_clip=1.0)
    return m, initial_state(scenario)


def _explicit_run(sc, *, method, dt, stages, paths, seed, horizon, noise_scale, lanes, boff):
    """An explicit scheme of the lane kernel (:func:`fuzzybct.simulate`, ``noise="tree"``:
    the same virtual Brownian tree per path as the reference), as the result dict of
    :func:`fuzzybct._kernel.loop_adaptive.simulate_lanes` (``boff``: the model's block
    offsets)."""
    from fuzzybct.simulation import simulate

    ds = simulate(sc, paths=paths, seed=seed, horizon=horizon, dt=dt, record_every=horizon,
                  noise_scale=noise_scale, method=method, noise="tree", threads=1,
                  progress=False, **({"stages": stages} if stages else {}))
    N = sc.n_agents
    z = ds.max_abs_z_after_settling.values.T  # (N, P); NaN: none (the lane loop's -1)
    zmax = np.where(np.isfinite(z), z, -1.0)
    st = ds.status.values
    n_steps = round(horizon / dt)
    stop = ds.stop_time.values
    steps = np.where(st == 0, n_steps, np.ceil(np.nan_to_num(stop / dt, nan=n_steps)))
    x = np.full((int(boff[-1]), paths), np.nan)
    for i in range(N):
        x[boff[i]] = ds.x.isel(time=-1, agent=i, state=0).values
    per_step = (stages + 1 if method == "sk-rock" else 1) * N  # the loop's + the stages'
    evals = float(np.mean(steps)) * per_step
    return {"zmax": zmax, "accepted": steps, "rejected": np.zeros(paths),
            "count": np.array([evals * paths / lanes, 0.0, 0.0, 0.0]), "x": x,
            "wall": float(ds.attrs["wall_time_s"]), "status": st}


def _stats(r, ref, n_agents, paths, lanes):
    z = r["zmax"]
    zr = ref["zmax"]
    ok = (z >= 0).all(axis=0) & (zr >= 0).all(axis=0)
    zm = np.array([z[i, ok].mean() if ok.any() else np.nan for i in range(n_agents)])
    zrm = np.array([zr[i, ok].mean() if ok.any() else np.nan for i in range(n_agents)])
    out = {
        "zmax": zm.tolist(),
        "err_zmax": float(np.max(np.abs(zm - zrm) / zrm)) if ok.any() else math.nan,
        "err_path": float(np.mean(np.max(np.abs(z[:, ok] - zr[:, ok]) / zrm[:, None], axis=0)))
        if ok.any() else math.nan,
        "steps": float(np.mean(r["accepted"] + r["rejected"])),
        "rejected": float(np.mean(r["rejected"])),
        # counts are per call over a block of `lanes` lanes: per path = count * lanes / paths
        "evals": float(r["count"][0]) * lanes / paths,
        "jac": float(r["count"][1]) * lanes / paths,
        "newton": float(r["count"][2]) * lanes / paths,
        "wall": float(r["wall"]),
        "status": {int(k): int(v) for k, v in zip(*np.unique(r["status"], return_counts=True))},
    }
    return out


def stiff_convergence(scenario_name: str, *, horizon: float, paths: int, seed: int = 0,
                      noise_scale: float = 1.0, ref_k: int = 20, fixed_k=(12, 13, 14, 15, 16),
                      rtols=(1e-2, 1e-3, 1e-4), methods=("trapezoidal", "backward-euler"),
                      accept_rtol: float = 0.05, lanes: int = 16, em_k=(16, 17, 18),
                      check_ref: bool = True, ref_cache=None, em_dt=(), sk_rock=(),
                      log=print) -> dict:
    """Run the study (see the module docstring).

    Parameters
    ----------
    scenario_name : str
        A built-in scenario or a file.
    horizon : float
        Seconds (past ``T_s`` for ``zmax`` to exist).
    paths, seed : int
    noise_scale : float
    ref_k : int
        Reference step ``2**-ref_k``.
    fixed_k : sequence of int
        Fixed steps ``2**-k`` of the implicit schemes.
    rtols : sequence of float
        Adaptive tolerances (``atol = 1e-3 rtol``).
    methods : sequence of str
    accept_rtol : float
        Relative floor of the acceptance band.
    lanes : int
    em_k : sequence of int
        Extra explicit EM steps ``2**-k`` (for the cost comparison).
    em_dt : sequence of float
        Extra explicit EM steps in seconds, not dyadic (e.g. the ``1e-5`` of the cost goal).
    sk_rock : sequence of (int, int)
        Rows of the explicit stabilised scheme ``"sk-rock"``: ``(k, stages)`` for fixed
        steps ``2**-k`` with that many stages, run by the explicit lane kernel on the same
        trees (:func:`fuzzybct.simulate` with ``noise="tree"``; one thread).
    check_ref : bool
        Also run EM at ``2 ref_dt`` (the reference's own convergence check).
    ref_cache : path, optional
        An ``.npz`` file holding the reference run (read if it exists, else written):
        runs are deterministic, so a study can be resumed without recomputing it.
    log : callable

    Returns
    -------
    dict
    """
    from fuzzybct._kernel.loop_adaptive import simulate_lanes
    from fuzzybct._kernel.rng import path_keys
    from fuzzybct.config import load_scenario
    from fuzzybct.simulation import rejects_on_error

    sc = load_scenario(scenario_name)
    m, x0 = _model(sc, noise_scale)
    keys = path_keys(seed, paths)
    N = int(m.N)
    if ref_cache is not None and Path(ref_cache).exists():
        z = np.load(ref_cache)
        ref = {k: z[k] for k in z.files}
        ref["wall"] = float(ref["wall"])
    else:
        ref = simulate_lanes(m, keys, x0, horizon, "euler-maruyama", adaptive=False,
                             dt=2.0 ** -ref_k, lanes=lanes)
        if ref_cache is not None:
            np.savez(ref_cache, **ref)
    log(f"reference EM 2^-{ref_k}: wall {ref['wall']:.1f} s, status {np.unique(ref['status'])}")
    zr = ref["zmax"]
    okr = (zr >= 0).all(axis=0)
    n = int(okr.sum())
    from fuzzybct.stats import mean_ci  # the one statistics layer

    est = [mean_ci(zr[i, okr]) for i in range(N)]
    half = np.array([e.hi - e.value if n > 1 else 0.0 for e in est])
    zref = np.array([e.value for e in est]) if n else np.full(N, np.nan)
    band = np.fmax(half, accept_rtol * np.abs(zref))
    rows = []

    def add(label, method, r, setting):
        st = _stats(r, ref, N, paths, lanes)
        xs = r["x"][m.boff[:-1]]
        xr = ref["x"][m.boff[:-1]]
        st["err_x"] = float(np.mean(np.max(np.abs(xs - xr), axis=0)))
        zm = np.array(st["zmax"])
        stops_ok = (r["status"] != 0).sum() <= (ref["status"] != 0).sum() or \
            np.array_equal(r["status"] != 0, ref["status"] != 0)
        st["accepted"] = bool(np.all(np.abs(zm - zref) <= band) and stops_ok)
        st.update(method=method, kind=label, setting=setting)
        rows.append(st)
        log(f"{method:15s} {label:8s} {setting:>10s}: err_zmax {st['err_zmax']:.3g} "
            f"err_path {st['err_path']:.3g} err_x {st['err_x']:.3g} steps {st['steps']:.0f} "
            f"evals {st['evals']:.0f} wall {st['wall']:.2f} s status {st['status']} "
            f"{'ACCEPT' if st['accepted'] else 'reject'}")

    add("fixed", "euler-maruyama", ref, f"2^-{ref_k}")
    for k in sorted(set(list(em_k) + ([ref_k - 1] if check_ref else [])), reverse=True):
        r = simulate_lanes(m, keys, x0, horizon, "euler-maruyama", adaptive=False, dt=2.0 ** -k,
                           lanes=lanes)
        add("fixed", "euler-maruyama", r, f"2^-{k}")
    for dt in em_dt:
        r = simulate_lanes(m, keys, x0, horizon, "euler-maruyama", adaptive=False, dt=float(dt),
                           lanes=lanes)
        add("fixed", "euler-maruyama", r, f"{dt:g}")
    for k, stages in sk_rock:
        r = _explicit_run(sc, method="sk-rock", dt=2.0 ** -int(k), stages=int(stages),
                          paths=paths, seed=seed, horizon=horizon, noise_scale=noise_scale,
                          lanes=lanes, boff=m.boff)
        add("fixed", "sk-rock", r, f"2^-{int(k)}, s={int(stages)}")
    for meth in methods:
        for k in fixed_k:
            r = simulate_lanes(m, keys, x0, horizon, meth, adaptive=False, dt=2.0 ** -k,
                               lanes=lanes)
            add("fixed", meth, r, f"2^-{k}")
        for rt in rtols:
            mm = m._replace(rtol=float(rt), atol=float(rt) * 1e-3)
            r = simulate_lanes(mm, keys, x0, horizon, meth, adaptive=True, lanes=lanes,
                               reject_on_err=rejects_on_error(sc, noise_scale))
            add("adaptive", meth, r, f"rtol {rt:g}")
    return {"scenario": scenario_name, "horizon": horizon, "paths": paths, "seed": seed,
            "noise_scale": noise_scale, "ref_dt": 2.0 ** -ref_k, "zmax_ref": zref.tolist(),
            "band": band.tolist(), "accept_rtol": accept_rtol, "rows": rows}


def to_markdown(res: dict) -> str:
    """A markdown table of :func:`stiff_convergence`'s result.

    Parameters
    ----------
    res : dict
        The result of :func:`stiff_convergence`.

    Returns
    -------
    str
    """
    lines = [f"### {res['scenario']}, noise scale {res['noise_scale']:g}, "
             f"{res['paths']} path(s), horizon {res['horizon']:g} s, seed {res['seed']}",
             "",
             f"Reference: explicit EM at dt = {res['ref_dt']:.3g} s; E max_(t>=T_s)|z_i1| = "
             + ", ".join(f"{v:.4g}" for v in res["zmax_ref"])
             + f"; acceptance band per agent = max(MC 95 % half-width, {res['accept_rtol']:g} x ref).",
             "",
             "| method | kind | setting | err E max|z| | pathwise err | err x(T) | steps/path "
             "| rejected | block evals/path | Jacobians/path | wall (s) | status | accepted |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        lines.append(
            f"| {r['method']} | {r['kind']} | {r['setting']} | {r['err_zmax']:.3g} | "
            f"{r['err_path']:.3g} | {r['err_x']:.3g} | {r['steps']:.0f} | {r['rejected']:.0f} | "
            f"{r['evals']:.0f} | {r['jac']:.0f} | {r['wall']:.2f} | {r['status']} | "
            f"{'yes' if r['accepted'] else 'no'} |")
    return "\n".join(lines) + "\n"


def save(res: dict, path: Path) -> None:
    """Write `res` as JSON next to its markdown table."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.with_suffix(".json").write_text(json.dumps(res, indent=1))
    path.with_suffix(".md").write_text(to_markdown(res))
