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
from fuzzybct.io import load_result, save_dataset

Z_975 = 1.959963984540054


def tiny_plan():
    # horizon 1 s > T_s = 0.8 s so that the claims after the settling time have values
    runs = (
        report.RunSpec("numerical", "numerical", "numerical", "paper", noise_scale=0.01,
                       dt=1e-5, horizon=1.0, paths=2, note="tiny: {paths} paths, dt {dt}"),
        report.RunSpec("numerical-classic", "numerical", "numerical", "comparison",
                       ftpf="classic", noise_scale=0.01, dt=1e-5, horizon=1.0, paths=2,
                       figures=False),
    )
    noise = report.NoisePlan(scales=(0.01, 1.0), paths=2, dt=1e-5, horizon=0.9)
    return report.Plan(runs=runs, noise=noise)


@pytest.fixture(scope="module")
def repro(tmp_path_factory):
    out = tmp_path_factory.mktemp("repro")
    old = report.default_plan
    report.default_plan = lambda paths=4: tiny_plan()
    try:
        rc = cli.main(["reproduce", "--out", str(out), "--paths", "2"])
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
    assert row[runs_head.index("dt [s]")] == an.fmt(ds.attrs["dt"])
    assert row[runs_head.index("paths")] == str(ds.sizes["path"])
    # the seed alone does not fix the paths: the source of the increments is said
    assert row[runs_head.index("increments")] == ds.attrs["noise"] == "philox"
    assert row[runs_head.index("note")] == f"tiny: {ds.sizes['path']} paths, dt {an.fmt(1e-5)}"
    noise_head, noise_rows = next(t for t in _tables(md) if t[0][0] == "noise scale")
    assert [r[0] for r in noise_rows] == ["0.01", "1"]
    for r in noise_rows:
        nds = load_result(repro / "noise" / f"noise_scale{r[0]}.nc")
        n = nds.sizes["path"]
        assert r[noise_head.index("dt [s]")] == an.fmt(nds.attrs["dt"])
        assert r[noise_head.index("left the funnel")] == \
            f"{int(np.isfinite(nds.funnel_exit_time.values).sum())}/{n}"
        assert r[noise_head.index("diverged")] == \
            f"{int(np.isfinite(nds.diverged_time.values).sum())}/{n}"
    # the comparison FTPF is labelled as the inference it is (R2)
    assert "R2" in md and "inferred" in md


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
    assert sum(est.values()) < 15 * 60
    assert report.default_plan(12).runs[0].paths == 12
    lines = report.plan_lines(plan)
    assert any("dt 1e-07" in line for line in lines)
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
