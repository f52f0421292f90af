"""Tests of fuzzybct.report and ``fuzzybct reproduce``.

One tiny reproduction (two short runs of the numerical example, two noise
scales) is simulated once per module; the report's numbers are then
recomputed from the saved result files, partly by independent numpy code.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from fuzzybct import analysis as an
from fuzzybct import cli, report
from fuzzybct.errors import ScenarioError
from fuzzybct.io import load_result, save_dataset

Z_975 = 1.959963984540054


def tiny_plan(antagonistic="numerical-antagonistic"):
    # horizon 1 s > T_s = 0.8 s so that the claims after the settling time have values
    runs = (
        report.RunSpec("numerical", "numerical", "numerical", "paper", noise_scale=0.01,
                       dt=1e-5, horizon=1.0, paths=2, note="tiny: {paths} paths, dt {dt}"),
        report.RunSpec("numerical-classic", "numerical", "numerical", "comparison",
                       ftpf="classic", noise_scale=0.01, dt=1e-5, horizon=1.0, paths=2,
                       figures=False),
        # under the r6 reading of the last step (the fixture's file) the loop of this
        # variant stiffens past the solver at about 0.72 s (noise 0.01); under the printed
        # reading, the default, it holds
        report.RunSpec("numerical-antagonistic", antagonistic, "numerical",
                       "variant", noise_scale=0.01, dt=2.0 ** -17, horizon=1.0, paths=1,
                       record_every=2.0 ** -8, method="trapezoidal", rtol=1e-2,
                       check_rtol=1e-3, figures=False, note="rtol {rtol}"),
    )
    # the noise study as the default plan runs it (adaptive trapezoidal), at a looser rtol
    noise = report.NoisePlan(scales=(0.01, 1.0), paths=2, horizon=1.0, rtol=1e-2)
    return report.Plan(runs=runs, noise=noise)


_TOPOLOGY_HEAD = "index,edges,b,q,hbar,status,stop_time,zmax_after_Ts,umax,dt,retry,builtin"


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """A folder of saved topology results, as ``--saved-results`` takes it: a synthetic
    explicit table of `numerical` (one graph holds, two diverged, one too stiff) and an
    implicit rerun of the three undecided graphs that stops each at the step floor."""
    from fuzzybct.studies import topologies as tp

    d = tmp_path_factory.mktemp("saved")
    sgn = "1 -1 1 1"
    rows = [
        f"1,none,{sgn},1 1 1 1,1.0,holds,nan,0.0002,208.4,1e-05,,numerical-leader-only",
        f'2,"a_12 = -1, a_21 = -1",{sgn},2 2 1 1,1.0,diverged,0.65,nan,7.8e12,1e-06,'
        "dt = 1e-05 diverged at t = 0.566 s; dt = 1e-06: diverged at t = 0.65 s,",
        f'3,"a_13 = +1, a_31 = +1",{sgn},2 1 2 1,1.0,diverged,0.874,nan,1.9e20,1e-06,'
        "dt = 1e-05 diverged at t = 0.733 s; dt = 1e-06: diverged at t = 0.874 s,",
        f'4,"a_14 = +1, a_41 = +1",{sgn},2 1 1 2,1.0,too stiff,0.04,nan,6.8e20,1e-06,'
        "dt = 1e-05 diverged at t = 0.03 s; dt = 1e-06: diverged at t = 0.04 s,",
    ]
    (d / "topologies_numerical.csv").write_text(_TOPOLOGY_HEAD + "\n" + "\n".join(rows) + "\n")
    (d / "topologies_numerical.md").write_text("# Topology study: `numerical` (R13)\n\n"
                                               "A synthetic table of four graphs.\n")
    run = tp.implicit_run_text("trapezoidal", 1e-3, 1e-10)
    reruns = [f'{k},"{e}",{sgn},{q},1.0,step underflow,{t},nan,1.7e7,nan,"{run}",,20178,'
              f'"531+0j 1/s on agents 1, 2 at {t} s"'
              for k, e, q, t in ((2, "a_12 = -1, a_21 = -1", "2 2 1 1", 0.7),
                                 (3, "a_13 = +1, a_31 = +1", "2 1 2 1", 0.43),
                                 (4, "a_14 = +1, a_41 = +1", "2 1 1 2", 0.03))]
    (d / "topologies_numerical_trapezoidal.csv").write_text(
        _TOPOLOGY_HEAD + ",accepted_steps,coupling_mode\n" + "\n".join(reruns) + "\n")
    return d


@pytest.fixture(scope="module")
def repro(tmp_path_factory, saved):
    out = tmp_path_factory.mktemp("repro")
    import tomllib

    from fuzzybct.config import load_scenario

    d = tomllib.loads(load_scenario("numerical-antagonistic").to_toml())
    d["controller"]["last_step"] = "r6"
    r6 = tmp_path_factory.mktemp("scenarios") / "numerical-antagonistic-r6.toml"
    import tomli_w

    r6.write_text(tomli_w.dumps(d))
    old = report.default_plan
    report.default_plan = lambda paths=4: tiny_plan(str(r6))
    try:
        rc = cli.main(["reproduce", "--out", str(out), "--paths", "2",
                       "--saved-results", str(saved)])
    finally:
        report.default_plan = old
    assert rc == 0
    return out


def _tables(md: str):
    """Every markdown table: list of (header cells, list of row cells)."""
    lines = md.splitlines()
    out = []
    i = 0
    while i < len(lines) - 1:
        if lines[i].startswith("|") and re.match(r"^\|(---\|)+$", lines[i + 1].strip()):
            head = report.split_row(lines[i])
            rows = []
            i += 2
            while i < len(lines) and lines[i].startswith("|"):
                rows.append(report.split_row(lines[i]))
                i += 1
            out.append((head, rows))
        else:
            i += 1
    return out


def _claims_table(md: str):
    for head, rows in _tables(md):
        if head[:4] == ["claim", "paper's words", "measured", "bound"]:
            return head, rows
    raise AssertionError("no claims table")


def _column(head, run_id):
    hits = [k for k, h in enumerate(head) if h.startswith(f"`{run_id}`")]
    assert len(hits) == 1, (run_id, head)
    return hits[0]


def _row(rows, cid):
    hits = [r for r in rows if r[0].startswith(f"**{cid}**")]
    assert len(hits) == 1, cid
    return hits[0]


def test_reproduce_writes_every_file(repro):
    for name in ("report.md", "report.html", "claims.csv", "results/numerical.nc",
                 "results/numerical-classic.nc", "noise/noise.md", "noise/noise.png"):
        assert (repro / name).is_file(), name
    pngs = sorted(p.name for p in (repro / "figures" / "numerical").glob("*.png"))
    assert pngs == sorted(["outputs.png", "errors.png"] + [f"actuators_agent{i}.png"
                                                          for i in range(1, 5)])
    assert not (repro / "figures" / "numerical-classic").exists()    # figures=False
    assert len(list((repro / "noise").glob("*.nc"))) == 2


def test_html_links_every_figure_and_stays_small(repro):
    page = repro / "report.html"
    text = page.read_text()
    n_png = len(list(repro.glob("figures/*/*.png"))) + 1     # + the noise study's figure
    srcs = re.findall(r'<img src="([^"]+\.png)"', text)
    assert len(srcs) == n_png
    assert all((repro / s).is_file() for s in srcs)          # relative to report.html
    assert "missing figure" not in text and "base64" not in text
    assert page.stat().st_size < 2_000_000
    assert "<table>" in text and "<h1>" in text
    assert "\\|" not in text                                 # escaped pipes were rendered


def test_report_numbers_are_recomputed_from_the_result_files(repro):
    md = (repro / "report.md").read_text()
    head, rows = _claims_table(md)
    for rid in ("numerical", "numerical-classic"):
        ds = load_result(repro / "results" / f"{rid}.nc")
        col = _column(head, rid)
        # every cell, recomputed from the file
        for c in an.claim_cells(ds, rid):
            assert _row(rows, c.claim)[col] == report.cell_markdown(c), (rid, c.claim)
        # independent numpy: C1 per agent = mean over paths of the running max
        zmax = ds.max_abs_z_after_settling.values
        for a in range(4):
            assert _row(rows, f"C1.{a + 1}")[col].startswith(an.fmt(zmax[:, a].mean()) + " [")
        # C7.u: the largest |u| of all paths
        assert f"largest {an.fmt(ds.max_abs_u.values.max())}" in _row(rows, "C7.u")[col]
        # C9: Wilson interval by its formula
        n = ds.sizes["path"]
        k = int((np.isfinite(ds.funnel_exit_time.values)
                 | np.isfinite(ds.diverged_time.values)).sum())
        p = k / n
        den = 1 + Z_975 ** 2 / n
        c0 = (p + Z_975 ** 2 / (2 * n)) / den
        h = Z_975 * math.sqrt(p * (1 - p) / n + Z_975 ** 2 / (4 * n * n)) / den
        assert (f"P = {an.fmt(p)} [{an.fmt(max(0, c0 - h))}, {an.fmt(min(1, c0 + h))}]"
                in _row(rows, "C9")[col])
        # the run's settings stated next to its numbers, from the file's attributes
        assert f"dt = {an.fmt(ds.attrs['dt'])} s" in head[col]
        assert ds.attrs["reconstruction"] in head[col]
        assert f"{n} path(s)" in head[col]


def test_report_follows_its_files(repro, tmp_path):
    """Change a result file: the report's numbers change with it."""
    import shutil

    work = tmp_path / "copy"
    shutil.copytree(repro, work)
    f = work / "results" / "numerical.nc"
    ds = load_result(f)
    ds["max_abs_z_after_settling"] = ds.max_abs_z_after_settling * 100.0
    save_dataset(ds, f, overwrite=True)
    report.build_report(work)
    head, rows = _claims_table((work / "report.md").read_text())
    col = _column(head, "numerical")
    new = ds.max_abs_z_after_settling.values[:, 0].mean()
    assert _row(rows, "C1.1")[col].startswith(an.fmt(new) + " [")
    old_rows = _claims_table((repro / "report.md").read_text())[1]
    assert _row(rows, "C1.1")[col] != _row(old_rows, "C1.1")[col]


def test_runs_table_and_noise_table_come_from_the_files(repro):
    md = (repro / "report.md").read_text()
    runs_head, runs_rows = next(t for t in _tables(md) if t[0][0] == "run")
    ds = load_result(repro / "results" / "numerical.nc")
    row = next(r for r in runs_rows if r[0] == "`numerical`")
    assert row[runs_head.index("step")] == f"dt = {an.fmt(ds.attrs['dt'])} s"
    assert row[runs_head.index("paths")] == str(ds.sizes["path"])
    # the seed alone does not fix the paths: the source of the increments is said
    assert row[runs_head.index("increments")] == ds.attrs["noise"] == "philox"
    assert row[runs_head.index("note")] == f"tiny: {ds.sizes['path']} paths, dt {an.fmt(1e-5)}"
    noise_head, noise_rows = next(t for t in _tables(md) if t[0][0] == "noise scale")
    assert [r[0] for r in noise_rows] == ["0.01", "1"]
    for r in noise_rows:
        nds = load_result(repro / "noise" / f"noise_scale{r[0]}.nc")
        n = nds.sizes["path"]
        assert nds.attrs["method"] == "trapezoidal"
        assert r[noise_head.index("method")] == "trapezoidal"
        assert r[noise_head.index("dt [s]")] == "adaptive"
        assert r[noise_head.index("rtol")] == an.fmt(nds.attrs["rtol"]) == "0.01"
        assert r[noise_head.index("left the funnel")] == \
            f"{int(np.isfinite(nds.funnel_exit_time.values).sum())}/{n}"
        assert r[noise_head.index("diverged")] == \
            f"{int(np.isfinite(nds.diverged_time.values).sum())}/{n}"
        assert r[noise_head.index("step underflow")] == \
            f"{int((nds.status.values == 3).sum())}/{n}"
    ads = load_result(repro / "results" / "numerical-antagonistic.nc")
    row = next(r for r in runs_rows if r[0] == "`numerical-antagonistic`")
    assert row[runs_head.index("step")] == f"adaptive, rtol = {an.fmt(ads.attrs['rtol'])}"
    assert row[runs_head.index("note")] == "rtol 0.01"
    # the comparison FTPF is labelled as the inference it is (R2)
    assert "R2" in md and "inferred" in md


def test_topology_section_decides_the_graphs_explicit_em_left_open(repro, saved, tmp_path):
    """A saved explicit table leaves graphs "diverged" / "too stiff"; the report adds what
    the saved implicit reruns decided, recomputed from their CSVs, and a rerun table in
    the reproduction's folder counts too."""
    import shutil

    from fuzzybct.studies import topologies as tp

    md = (repro / "report.md").read_text()
    assert "#### `numerical`: the undecided graphs rerun by an implicit rule" in md
    head, rows = next(t for t in _tables(md) if t[0][0] == "explicit EM")
    explicit = tp.read_topology_csv(saved / "topologies_numerical.csv")
    n = {s: sum(r["status"] == s for r in explicit) for s in ("diverged", "too stiff")}
    by = {r[0]: r for r in rows}
    assert by["diverged"][:3] == ["diverged", str(n["diverged"]), str(n["diverged"])]
    assert by["too stiff"][:3] == ["too stiff", str(n["too stiff"]), str(n["too stiff"])]
    assert by["too stiff"][3] == f"step underflow {n['too stiff']}"
    # a rerun in the reproduction's folder at a tighter tolerance decides its graph
    work = tmp_path / "copy"
    shutil.copytree(repro, work)
    lines = (saved / "topologies_numerical_trapezoidal.csv").read_text().splitlines()
    first = tp.read_topology_csv(saved / "topologies_numerical_trapezoidal.csv")[0]
    tighter = lines[1].replace(",step underflow,", ",holds,").replace(
        first["retry"], tp.implicit_run_text("trapezoidal", 1e-9, first["dt_min"]))
    (work / "topologies_numerical_trapezoidal_tight.csv").write_text(
        lines[0] + "\n" + tighter + "\n")
    report.build_report(work, saved_results=saved)
    md = (work / "report.md").read_text()
    held = md.split("Graphs that hold: ")[1].split("\n")[0]
    assert f"#{first['index']} of the rerun graphs (over the horizons" in held
    assert "`topologies_numerical_trapezoidal_tight.csv`" in md


def test_without_saved_results_the_report_reads_its_folder_alone(repro, tmp_path):
    """No --saved-results: no table from outside the reproduction's folder; a folder
    that is not there is refused."""
    import shutil

    work = tmp_path / "copy"
    shutil.copytree(repro, work)
    assert "rerun by an implicit rule" in (work / "report.md").read_text()
    report.build_report(work)
    md = (work / "report.md").read_text()
    assert "`numerical`: not available" in md
    assert "rerun by an implicit rule" not in md
    with pytest.raises(ScenarioError, match="--saved-results"):
        report.build_report(work, saved_results=tmp_path / "missing")


def test_a_check_run_compares_the_stops_and_stays_out_of_the_claims(repro):
    md = (repro / "report.md").read_text()
    a = load_result(repro / "results" / "numerical-antagonistic.nc")
    b = load_result(repro / "results" / "numerical-antagonistic-check.nc")
    assert (a.attrs["rtol"], b.attrs["rtol"]) == (1e-2, 1e-3)
    assert b.attrs["reproduce_check_of"] == "numerical-antagonistic"
    assert not (repro / "figures" / "numerical-antagonistic-check").exists()
    head, _ = _claims_table(md)
    assert any(h.startswith("`numerical-antagonistic`") for h in head)
    assert not any(h.startswith("`numerical-antagonistic-check`") for h in head)
    runs_head, runs_rows = next(t for t in _tables(md) if t[0][0] == "run")
    assert any(r[0] == "`numerical-antagonistic-check`" for r in runs_rows)
    # the stops table, recomputed from the two files by their own fields
    shead, srows = next(t for t in _tables(md) if t[0][:2] == ["run", "path"])
    assert len(srows) == a.sizes["path"]
    for r in srows:
        p = int(r[1])
        ta, tb = float(a.stop_time.values[p]), float(b.stop_time.values[p])
        assert r[shead.index("stop")] == ("step underflow" if a.status.values[p] == 3
                                          else r[shead.index("stop")])
        if np.isfinite(ta) and np.isfinite(tb):
            assert r[shead.index("difference [ms]")] == an.fmt(abs(ta - tb) * 1e3)
            assert r[shead.index("time [s]")] == f"{ta:.5g}"
            ok = (a.status.values[p] == b.status.values[p]
                  and abs(ta - tb) <= 5e-3 + 0.03 * max(ta, tb))
            assert r[-1] == ("yes" if ok else "**no**")
    # under the r6 reading this variant's loop stops the path at both tolerances
    # (docs/results/numerical_antagonistic.md)
    assert a.attrs["last_step"] == "r6"
    assert int(a.status.values[0]) == int(b.status.values[0]) == 3


def _stop_ds(status, stop_time, **attrs):
    import xarray as xr

    st = np.asarray(status)
    t = np.asarray(stop_time, float)
    ds = xr.Dataset({"status": ("path", st), "stop_time": ("path", t)},
                    coords={"path": np.arange(st.size)})
    ds.attrs.update({"scenario": "x", "seed": 0, "first_path": 0, **attrs})
    return ds


def test_stop_agreement_by_kind_and_time():
    nan = float("nan")
    # ran / ran; underflow 0.700 / 0.720 (within 5 ms + 3 % = 26.6 ms); underflow
    # 0.5 / 0.6 (moved); exit / underflow at the same time; ran / underflow
    a = _stop_ds([0, 3, 3, 1, 0], [nan, 0.700, 0.5, 0.3, nan])
    b = _stop_ds([0, 3, 3, 3, 3], [nan, 0.720, 0.6, 0.3, 0.9])
    rows = an.stop_agreement(a, b)
    assert [r["agree"] for r in rows] == [True, True, False, False, False]
    assert rows[1]["difference"] == pytest.approx(0.02)
    assert rows[3]["kind_a"] == "left the funnel" and rows[3]["kind_b"] == "step underflow"
    assert rows[0]["kind_a"] == "ran to the horizon" and math.isnan(rows[0]["time_a"])
    # the threshold is the stated one
    assert an.stop_agreement(a, b, atol=0.0, rtol=0.02)[1]["agree"] is False
    # the scalar rule behind it: 5 ms + 3 % of the later stop, kinds equal
    assert an.stops_agree("step underflow", 0.700, "step underflow", 0.7266)
    assert not an.stops_agree("step underflow", 0.700, "step underflow", 0.7275)
    assert not an.stops_agree("left the funnel", 0.3, "step underflow", 0.3)
    assert an.stops_agree("ran to the horizon", nan, "ran to the horizon", nan)
    with pytest.raises(ValueError, match="seed"):
        an.stop_agreement(a, _stop_ds([0] * 5, [nan] * 5, seed=1))
    with pytest.raises(ValueError, match="paths"):
        an.stop_agreement(a, _stop_ds([0], [nan]))


def test_a_check_run_needs_an_adaptive_run():
    with pytest.raises(ScenarioError, match="check_rtol"):
        report.RunSpec("x", "numerical", "numerical", "variant", check_rtol=1e-4)
    with pytest.raises(ScenarioError, match="rtol"):
        report.RunSpec("x", "numerical", "numerical", "variant", method="trapezoidal",
                       rtol=0.0)
    r = report.RunSpec("x", "numerical", "numerical", "variant", method="trapezoidal",
                       rtol=1e-3, check_rtol=1e-4)
    assert [x.id for x in r.expanded()] == ["x", "x-check"]
    assert r.check().rtol == 1e-4 and r.check().role == "check" and not r.check().figures


def test_reproduce_refuses_to_overwrite(repro, capsys):
    rc = cli.main(["reproduce", "--out", str(repro)])
    assert rc == 2
    assert "already holds a reproduction" in capsys.readouterr().err


def test_default_plan_and_estimate():
    plan = report.default_plan(4)
    ids = [r.id for r in plan.runs]
    for rid in ("numerical", "numerical-classic", "vehicles", "vehicles-classic",
                "numerical-leader-only", "numerical-antagonistic", "vehicles-cooperative",
                "vehicles-antagonistic", "numerical-printed-noise"):
        assert rid in ids
    assert {r.ftpf for r in plan.runs if r.role == "comparison"} == {"classic"}
    est = report.estimate_seconds(plan, cores=2)
    # 4 paths of 20 s at dt = 1e-5 and 4 agents, two at a time, at 1e6 agent-steps/s
    assert est["vehicles"] == pytest.approx(4 * 20 / 1e-5 * 4 / 2e6 + report.FIGURE_SECONDS)
    # the stiff variants: adaptive trapezoidal, each with a check run at a tighter rtol
    for rid in ("numerical-printed-noise", "numerical-antagonistic", "vehicles-cooperative",
                "vehicles-antagonistic"):
        r = next(r for r in plan.runs if r.id == rid)
        assert r.method == "trapezoidal" and r.adaptive and r.check_rtol < r.rtol
        assert f"{rid}-check" in est
        assert est[f"{rid}-check"] == pytest.approx(
            r.paths * r.horizon * report.ADAPTIVE_STEPS_PER_SECOND
            / (report.IMPLICIT_THROUGHPUT * 2))
    # the noise study: adaptive trapezoidal too, 5 scales x 4 paths x 2 s
    n = plan.noise
    assert n.method == "trapezoidal" and n.adaptive and n.rtol == 1e-3
    assert est["noise study"] == pytest.approx(
        5 * 4 * 2.0 * report.ADAPTIVE_STEPS_PER_SECOND / (report.IMPLICIT_THROUGHPUT * 2) + 5.0)
    # an upper bound (the implicit noise study adds 320 s to it): the plan took 675 s
    assert sum(est.values()) < 20 * 60
    assert report.default_plan(12).runs[0].paths == 12
    lines = report.plan_lines(plan)
    assert any("trapezoidal rtol 0.001" in line for line in lines)
    assert any(line.strip().startswith("noise study: numerical") and "trapezoidal rtol 0.001"
               in line for line in lines)
    em = report.NoisePlan(method="euler-maruyama", rtol=None, dt=1e-6)
    assert not em.adaptive
    assert report.estimate_seconds(report.Plan(runs=(), noise=em), cores=2)["noise study"] \
        == pytest.approx(5 * 4 * 2.0 / 1e-6 * 4 / (report.THROUGHPUT * 2) + 5.0)
    with pytest.raises(ScenarioError, match="NoisePlan.rtol"):
        report.NoisePlan(rtol=2.0)
    assert lines[-1].startswith("estimated total")


def test_render_html_with_markdown_it(tmp_path):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(1, 1))
    fig.add_subplot().plot([0, 1])
    fig.savefig(tmp_path / "f.png")
    md = ("# Title\n\nSome **bold** and `code` <b>.\n\n| a | b |\n|---|---|\n"
          "| x \\| y | 2 |\n\n- item\n\n![cap](f.png)\n\n![gone](nope.png)\n")
    out = report.render_html(md, tmp_path)
    assert "<h1>Title</h1>" in out
    assert "<strong>bold</strong>" in out and "<code>code</code>" in out
    assert "&lt;b&gt;" in out                                  # raw HTML is escaped
    assert "<td>x | y</td>" in out
    assert "<li>item</li>" in out
    assert '<img src="f.png" alt="cap"' in out                 # linked, not embedded
    assert "base64" not in out
    assert "missing figure: nope.png" in out


def test_report_html_stays_small_with_many_large_figures(tmp_path):
    """report.html was 16 MB with its 300-dpi PNGs embedded; linked it stays small."""
    rng = np.random.default_rng(0)
    (tmp_path / "figures").mkdir()
    lines = ["# Figures", ""]
    for k in range(20):   # 20 incompressible 1 MB "figures"
        (tmp_path / "figures" / f"f{k}.png").write_bytes(rng.bytes(1_000_000))
        lines += [f"![figure {k}](figures/f{k}.png)", ""]
    out = report.render_html("\n".join(lines), tmp_path)
    assert len(out.encode()) < 2_000_000
    assert out.count("<img ") == 20


def test_split_row_keeps_escaped_pipes():
    assert report.split_row("| a \\| b | c |") == ["a \\| b", "c"]
