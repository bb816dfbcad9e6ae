"""The report: tables against a synthetic sweep with known ground truth, figures on disk, the
self-contained page, a sweep in progress, and the CLI."""
from __future__ import annotations

import base64
import json
import math
import shutil
import xml.etree.ElementTree as ET
from html.parser import HTMLParser

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from deficit.report import synthetic as S
from deficit.report import tables as T
from deficit.report.html import build_report, render_report
from deficit.report.load import load_results

EXTRA = [("Thesis comparison", "<table id='thesis-table'><tr><td>walk</td></tr></table>")]


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    root = S.write_synthetic_results(tmp_path_factory.mktemp("sweep") / "results")
    out = render_report(root, root / "report.html", extra_sections=EXTRA)
    return root, out


def _expected_tolerance(fail_at):
    """Ground truth of the synthetic sweep (all seeds must succeed for a level to succeed)."""
    if fail_at is None:
        return 0.2, math.nan
    above = [lv for lv in S.LEVELS if lv > fail_at + 1e-9]
    return min(above), fail_at


# ---------------------------------------------------------------- tolerance

def test_tolerance_recomputed_matches_ground_truth(full):
    root, _ = full
    tol = T.compute_tolerance(load_results(root).episodes)
    assert len(tol) == len(S.EXPERIMENTS)
    for motion, target, side, fail_at, _ in S.EXPERIMENTS:
        row = tol[(tol.motion == motion) & (tol.target == target) & (tol.side == side)].iloc[0]
        tolerated, failing = _expected_tolerance(fail_at)
        assert row.tolerated_level == pytest.approx(tolerated), (motion, target)
        if math.isnan(failing):
            assert math.isnan(row.first_failing_level), (motion, target)
        else:
            assert row.first_failing_level == pytest.approx(failing), (motion, target)
        assert row.seeds == len(S.SEEDS)
        assert row["frames_1.0"] == S.MOTIONS[motion][0]  # full clip at full strength
        assert not row.incomplete


def test_tolerance_rule_changes_the_answer(full):
    # At gluteus medius 40 % one seed of three succeeds: 'any' tolerates it, 'all' does not.
    ep = load_results(full[0]).episodes
    ep = ep[(ep.motion == "walk") & (ep.target == "gluteus_medius")]
    assert T.compute_tolerance(ep).iloc[0].tolerated_level == pytest.approx(0.6)
    anyrule = T.compute_tolerance(ep, rule="any").iloc[0]
    assert anyrule.tolerated_level == pytest.approx(0.4)
    assert anyrule.first_failing_level == pytest.approx(0.2)
    assert anyrule["success_0.4"] == 1 and anyrule["n_0.4"] == 3
    # two seeds of three at 60 %: a majority, not all
    two_of_three = ep.copy()
    two_of_three.loc[(two_of_three.level == 0.6) & (two_of_three.seed == 2), "success"] = False
    assert T.compute_tolerance(two_of_three).iloc[0].first_failing_level == pytest.approx(0.6)
    assert T.compute_tolerance(two_of_three, rule="majority").iloc[0].tolerated_level == pytest.approx(0.6)
    with pytest.raises(ValueError):
        T.compute_tolerance(ep, rule="most")


def test_tolerance_of_unfinished_levels():
    # 3 seeds planned; at 80 % two finished and succeeded, one still running: undecided
    rows = [{"motion": "walk", "target": "g", "side": "both", "level": lv, "seed": sd,
             "survived_frames": 10, "success": ok}
            for lv, sd, ok in [(1.0, 0, True), (1.0, 1, True), (1.0, 2, True),
                               (0.8, 0, True), (0.8, 1, True), (0.6, 0, False)]]
    row = T.compute_tolerance(pd.DataFrame(rows), expected_seeds={"walk": 3}).iloc[0]
    assert row.tolerated_level == pytest.approx(1.0) and math.isnan(row.first_failing_level)
    assert row.incomplete
    # one failure decides the level under 'all' even before the other seeds finish
    rows[4]["success"] = False
    row = T.compute_tolerance(pd.DataFrame(rows), expected_seeds=3).iloc[0]
    assert row.first_failing_level == pytest.approx(0.8)


def test_tolerance_csv_is_used_when_present_else_recomputed(tmp_path):
    root = S.write_synthetic_results(tmp_path / "r", motions=("single_leg_balance",))
    tol_csv = pd.read_csv(root / "tolerance.csv")
    # a sweep that spells levels in percent and disagrees with our rule: its table wins
    tol_csv = tol_csv.rename(columns=lambda c: c.replace("frames_0.8", "frames_80"))
    tol_csv["tolerated_level"] = 80.0
    tol_csv["complete"] = True  # the sweep's spelling of "not incomplete"
    tol_csv.to_csv(root / "tolerance.csv", index=False)
    table, source = T.tolerance_table(load_results(root))
    assert source == "tolerance.csv"
    assert table.iloc[0].tolerated_level == pytest.approx(0.8)
    assert "frames_0.8" in table.columns

    (root / "tolerance.csv").unlink()
    table, source = T.tolerance_table(load_results(root))
    assert source.startswith("recomputed")
    assert table.iloc[0].tolerated_level == pytest.approx(1.0)
    assert table.iloc[0].first_failing_level == pytest.approx(0.8)


def test_failing_baseline_is_flagged(tmp_path):
    """An experiment that fails at 100 % strength gets a warning (page and JSON): its tolerated level
    would otherwise read as a deficit's effect."""
    root = S.write_synthetic_results(tmp_path / "r", motions=("jumping_jacks",))
    out = render_report(root, root / "report.html")
    assert not T.baseline_failures(load_results(root).episodes) and out.summary["warnings"] == []
    ep = pd.read_parquet(root / "episodes.parquet")
    full = np.isclose(ep["level"], 1.0)
    first = full & (ep["seed"] == ep.loc[full, "seed"].min())
    ep.loc[first, ["success", "survived", "fall_reason", "survived_frames"]] = [False, False, "pelvis_low", 7]
    ep.to_parquet(root / "episodes.parquet", index=False)
    (root / "tolerance.csv").unlink()
    out = render_report(root, root / "report.html")
    msgs = out.summary["warnings"]
    assert len(msgs) == 1 and msgs[0].startswith("jumping_jacks / shoulder_abductors / both: fails at 100 % strength in 1 of ")
    assert "pelvis_low" in msgs[0] and "survived 7-" in msgs[0]
    html = (root / "report.html").read_text()
    assert "Fails at full strength" in html and "fails at 100 % strength in 1 of" in html


# ---------------------------------------------------------------- compensation

def test_compensation_ranking_against_same_seed_baseline(full):
    results = load_results(full[0])
    deltas, unit = T.compensation_deltas(results)
    assert unit == "muscle"
    ranking = T.compensation_ranking(deltas)
    r = ranking[(ranking.motion == "walk") & (ranking.target == "gluteus_medius")]
    # the known compensator rises by exactly GAIN * (1 - level) in every seed
    for side in ("r", "l"):
        tfl = r[r.muscle == f"tensor_fasciae_latae_{side}"].iloc[0]
        assert tfl.rise == pytest.approx(S.COMPENSATION_GAIN * 0.8, abs=1e-5)
        assert tfl["delta_0.6"] == pytest.approx(S.COMPENSATION_GAIN * 0.4, abs=1e-5)
        assert not tfl.weakened
    assert set(r[r["rank"] <= 2].muscle) == {"tensor_fasciae_latae_r", "tensor_fasciae_latae_l"}
    weakened = set(r[r.weakened].muscle)
    assert weakened == set(S.group_muscles("gluteus_medius", "both"))
    # weakened muscles raise their own activation; untouched ones stay put
    assert (r[r.weakened].rise > 0).all()
    assert r[r.muscle == "deltoid_middle_r"].rise.abs().max() < 1e-5
    top = T.top_compensators(ranking, "walk", "gluteus_medius", "both", k=4)
    assert set(top) == {"tensor_fasciae_latae_r", "tensor_fasciae_latae_l"}


def test_compensation_falls_back_on_groups_without_traces(tmp_path):
    root = S.write_synthetic_results(tmp_path / "r", motions=("walk",))
    shutil.rmtree(root / "traces")
    deltas, unit = T.compensation_deltas(load_results(root))
    assert unit == "group"
    ranking = T.compensation_ranking(deltas)
    r = ranking[ranking.target == "gluteus_medius"]
    aux = r[r.muscle == "hip_abductors_aux"].iloc[0]
    assert not aux.weakened and r[r.muscle == "gluteus_medius"].iloc[0].weakened
    assert aux.rise > 0.1  # episode means are over the whole (possibly shortened) episode


# ---------------------------------------------------------------- gait cycles

@pytest.mark.parametrize("rate_hz,bins", [(30.0, 36), (240.0, 50)])
def test_cycle_average_recovers_the_cycle(rate_hz, bins):
    cycle_s = 1.2
    t = np.arange(int(10 * cycle_s * rate_hz)) / rate_hz
    phase = (t / cycle_s) % 1.0
    trace = pd.DataFrame({"time_s": t, "phase": phase, "m": 1.0 + np.sin(2 * np.pi * phase)})
    cyc = T.cycle_average(trace, ["m"])
    assert len(cyc) == bins
    assert cyc["m"].notna().all()
    expected = 1.0 + np.sin(2 * np.pi * cyc["cycle_pct"] / 100.0)
    assert np.max(np.abs(cyc["m"] - expected)) < 2 * np.pi / bins  # within one bin's slope
    assert T.phase_wraps(phase) == 9


# ---------------------------------------------------------------- files and page

def _not_blank(png_path):
    with Image.open(png_path) as im:
        gray = np.asarray(im.convert("L"), dtype=float)
    return gray.std() > 5 and (gray < 200).mean() > 0.01


def test_every_figure_as_png_and_svg(full):
    _, out = full
    names = {p.name for p in out.figures}
    for motion in S.MOTIONS:
        for kind in ("success_heatmap", "survival", "effort_shortfall"):
            assert f"{motion}__{kind}" in names
    traces = [n for n in names if n.endswith("__traces")]
    cycles = [n for n in names if n.endswith("__cycles")]
    assert len(traces) == len(S.EXPERIMENTS)
    # periodic clips get cycle averages, the one-phase balance clip does not
    assert len(cycles) == sum(1 for e in S.EXPERIMENTS if S.MOTIONS[e[0]][1])
    assert not any(n.startswith("single_leg_balance") for n in cycles)
    for plot in out.figures:
        assert plot.png.parent == out.files_dir and plot.png.is_file() and plot.svg.is_file()
        assert _not_blank(plot.png), plot.name
        assert ET.parse(plot.svg).getroot().tag.endswith("svg")
    for path in out.tables.values():
        assert len(pd.read_csv(path)) > 0


class _Collect(HTMLParser):
    def __init__(self):
        super().__init__()
        self.tags: list[tuple[str, dict]] = []

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))


def test_page_is_self_contained(full):
    _, out = full
    page = out.html.read_text()
    parser = _Collect()
    parser.feed(page)
    imgs = [a for t, a in parser.tags if t == "img"]
    assert len(imgs) == len(out.figures)
    for a in imgs:
        assert a["src"].startswith("data:image/png;base64,")
        assert base64.b64decode(a["src"].split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
        assert int(a["width"]) > 100 and int(a["height"]) > 100
    for tag, a in parser.tags:
        for attr in ("src", "href"):
            value = a.get(attr) or ""
            assert not value.startswith(("http:", "https:", "//")), (tag, value)
        assert tag not in ("script", "iframe")
        if tag == "link":
            assert a.get("rel") == "icon" and a.get("href", "").startswith("data:")


def test_extra_sections_first_tables_and_manifest_last(full):
    root, out = full
    page = out.html.read_text()
    assert page.index("id='thesis-table'") < page.index('id="tolerance"')
    sections = [a.get("id") for t, a in _parsed(page) if t == "section"]
    assert sections[0] == "extra-0" and sections[-1] == "manifest"
    manifest = json.loads((root / "manifest.json").read_text())
    assert manifest["git_commit"] in page
    tol = page[page.index('id="tolerance"'):page.index('id="motion-')]
    # walk, gluteus medius: tolerated 60 %, fails at 40 %, 1 of 3 seeds succeeded at 40 %
    row = tol[tol.index("<td>gluteus_medius</td>"):]
    row = row[:row.index("</tr>")]
    assert "<td>60%</td><td>40%</td>" in row and "(1/3)" in row


def _parsed(page):
    p = _Collect()
    p.feed(page)
    return p.tags


def test_report_of_a_sweep_in_progress(tmp_path):
    root = S.write_synthetic_results(tmp_path / "r", in_progress=True,
                                     motions=("single_leg_balance", "jumping_jacks"))
    (root / "parts" / "broken.json").write_text('{"episode_id": ')
    assert not (root / "episodes.parquet").exists()
    results = load_results(root)
    assert results.in_progress
    n_parts = len(list((root / "parts").glob("*.json"))) - 1  # the broken one
    assert len(results.episodes) == n_parts
    assert results.warnings == [w for w in results.warnings if "broken.json" in w] != []
    assert results.expected_seeds() == {m: len(S.SEEDS) for m in S.MOTIONS}
    out = render_report(root)
    assert out.html == root / "report.html" and out.summary["status"] == "in progress"
    page = out.html.read_text()
    assert "sweep in progress" in page and "broken.json" in page
    tol = pd.read_csv(out.tables["tolerance"])
    assert tol["incomplete"].any()  # some levels have no episode yet


def test_no_results_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no episodes"):
        build_report(tmp_path)


def test_cli_report_json_and_help(tmp_path):
    import typer
    from typer.testing import CliRunner

    from deficit.cli.report import report

    app = typer.Typer()
    app.command("report")(report)
    app.command("noop")(lambda: None)  # keep 'report' a subcommand, as when mounted
    root = S.write_synthetic_results(tmp_path / "r", motions=("single_leg_balance",))
    runner = CliRunner()
    res = runner.invoke(app, ["report", str(root), "-o", str(tmp_path / "x.html"), "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["report"] == str(tmp_path / "x.html") and (tmp_path / "x.html").is_file()
    assert (tmp_path / "x_files").is_dir() and summary["status"] == "complete"
    assert summary["tolerance"][0]["first_failing_level"] == pytest.approx(0.8)
    help_text = runner.invoke(app, ["report", "--help"]).output
    assert "Example" in help_text and "deficit report" in help_text
    missing = runner.invoke(app, ["report", str(tmp_path / "nope")])
    assert missing.exit_code == 2
