"""The HTML report: one self-contained page built from a results directory.

    build_report(results_dir, out_html=None, extra_sections=None) -> Path

writes `out_html` (default RESULTS_DIR/report.html) and, beside it, a folder
`<stem>_files/` holding every figure as PNG and SVG and the tables as CSV. The page embeds the
PNGs as base64 data URIs and inlines its CSS: it makes no network request and can be mailed.

`extra_sections` is a list of (title, html) placed first (the thesis comparison uses it); the
html is inserted as is, so the caller escapes what it builds. An entry may be (title, html, figures)
with figures (plots.Plot) the section wrote into <stem>_files/: they are kept there and listed
(deficit.report.gait's section is one).
"""
from __future__ import annotations

import base64
import datetime as _dt
import html as _html
import json
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import jinja2
import pandas as pd
from markupsafe import Markup

from .. import __version__
from . import plots as P
from . import tables as T
from ..experiments.fatigue import FATIGUE_DECIDES_MIN_S, FATIGUE_DECIDES_RATIO, fatigue_table
from ..experiments.tolerance import DEFAULT_TOLERATE_RATE
from ..sim.fatigue import FATIGUE_THRESHOLD
from .load import KEY, load_results

TOP_RANKED = 8  # rows of the compensation ranking shown per experiment (all go to the CSV)
TOP_COMPENSATORS = 4  # compensating muscles drawn in the trace figures


@dataclass
class ReportOutput:
    """What build_report wrote, for the CLI's --json and for tests."""

    html: Path
    files_dir: Path
    figures: list[P.Plot]
    tables: dict[str, Path]
    summary: dict = field(default_factory=dict)


def _fmt(value, digits: int = 3) -> str:
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "yes" if value else ""
    if isinstance(value, float):
        if math.isnan(value):
            return "—"
        return f"{value:.{digits}f}"
    return str(value)


def table_html(df: pd.DataFrame, classes: str = "", digits: int = 3,
               numeric: set[str] | None = None) -> Markup:
    """A plain escaped <table>; numbers right-aligned."""
    numeric = numeric or {c for c in df.columns if pd.api.types.is_numeric_dtype(df[c])
                          and not pd.api.types.is_bool_dtype(df[c])}
    head = "".join(f"<th>{_html.escape(str(c))}</th>" for c in df.columns)
    rows = []
    for rec in df.itertuples(index=False):
        cells = []
        for col, v in zip(df.columns, rec):
            cls = ' class="num"' if col in numeric else ""
            cells.append(f"<td{cls}>{_html.escape(_fmt(v, digits))}</td>")
        rows.append("<tr>" + "".join(cells) + "</tr>")
    return Markup(f'<div class="tablewrap"><table class="{classes}"><thead><tr>{head}</tr></thead>'
                  f'<tbody>{"".join(rows)}</tbody></table></div>')


def _embed(plot: P.Plot, rel_dir: str) -> dict:
    data = base64.b64encode(plot.png.read_bytes()).decode("ascii")
    from PIL import Image

    with Image.open(plot.png) as im:
        width, height = im.size
    return {"title": plot.title, "caption": plot.caption, "src": f"data:image/png;base64,{data}",
            "width": width, "height": height, "id": plot.name,
            "png_href": f"{rel_dir}/{plot.png.name}", "svg_href": f"{rel_dir}/{plot.svg.name}"}


def _manifest_facts(manifest: dict) -> list[tuple[str, str]]:
    keys = [("deficit version", ("deficit_version", "version")),
            ("git commit", ("git_commit", "commit")),
            ("started", ("start_time", "start", "started_at")),
            ("finished", ("end_time", "end", "finished_at")),
            ("seeds", ("seeds",))]
    facts = []
    for label, names in keys:
        for n in names:
            if n in manifest:
                v = manifest[n]
                facts.append((label, v if isinstance(v, str) else json.dumps(v)))
                break
    return facts


def _template() -> jinja2.Template:
    folder = resources.files("deficit.report") / "templates"
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(folder)), autoescape=True,
        undefined=jinja2.StrictUndefined, trim_blocks=True, lstrip_blocks=True,
    )
    return env.get_template("report.html.j2")


def _fatigue_section(ep: pd.DataFrame, levels: list[float], files_dir: Path, rel_dir: str, figures: list):
    """The 'Fatigue to failure' section (None without times to failure) and its table: per motion the
    curve of time to failure vs strength (plots.fatigue_curves) and deficit.experiments.fatigue's rows."""
    tab = fatigue_table(ep)
    if not len(tab):
        return None, tab
    shown_cols = {"level": "level", "seeds": "seeds", "ttf_mean_s": "ttf mean s", "ttf_min_s": "min s",
                  "ttf_max_s": "max s", "censored": "censored", "cap_s": "cap s", "first_group": "fatigued first",
                  "first_s_mean": "at s", "most_group": "most fatigued", "most_mf_mean": "its M_F",
                  "fall_reasons": "failure", "monotone": "monotone",
                  "ref_ttf_mean_s": "no fatigue: ttf mean s", "ref_censored": "no fatigue: censored",
                  "ref_fall_reasons": "no fatigue: failure", "decides_seeds": "fatigue decides (seeds)",
                  "fatigue_decides": "fatigue decides"}
    motions = []
    for motion in sorted(tab["motion"].unique()):
        m_tab = tab[tab["motion"] == motion]
        m_levels = sorted(m_tab["level"].unique(), reverse=True)
        plot = P.fatigue_curves(tab, motion, m_levels, files_dir)
        figures.append(plot)
        shown = m_tab.drop(columns=["motion"])
        has_ref = bool((shown["ref_seeds"] > 0).any())
        # the references' seeds, range and monotone flag stay in the CSV; shown: mean, censored, failure, verdict
        shown = shown.drop(columns=["ref_seeds", "ref_ttf_min_s", "ref_ttf_max_s", "paired_seeds", "ref_monotone"]
                           + ([] if has_ref else ["ref_ttf_mean_s", "ref_censored", "ref_fall_reasons",
                                                  "decides_seeds", "fatigue_decides"]))
        if has_ref:
            shown["decides_seeds"] = [f"{int(k)}/{int(n)}" for k, n in zip(m_tab["decides_seeds"], m_tab["paired_seeds"])]
            shown["fatigue_decides"] = shown["fatigue_decides"].map(
                lambda v: "—" if v is None or (isinstance(v, float) and math.isnan(v)) else ("yes" if v else "no"))
        shown = shown.rename(columns=shown_cols)
        shown["level"] = shown["level"].map(T.level_percent)
        motions.append({"name": motion, "figure": _embed(plot, rel_dir), "table": table_html(shown, digits=3)})
    note = (f"Each level ran with 3CC-r fatigue on until its first failure or the cap; times of censored episodes "
            f"(no failure within the cap) count as the cap. 'Fatigued first': the group@side whose force-weighted "
            f"fatigued fraction M_F first reached {FATIGUE_THRESHOLD:.0%}; 'most fatigued': the largest at the "
            "episode's end (most common over the seeds). 'Monotone' False: a weaker level lasted longer than a "
            "stronger one (not true by construction in closed loop). "
            + (f"'No fatigue': the same episode (seed, stop rule, cap) with 3CC-r off, drawn as the dashed curve. "
               f"'Fatigue decides' (deficit.experiments.fatigue.fatigue_decides): the fatigued episode failed and its "
               f"no-fatigue twin reached the cap, or lasted at least {FATIGUE_DECIDES_RATIO:g}x and "
               f"{FATIGUE_DECIDES_MIN_S:g} s longer; a level's verdict is that of more than half its seeds. Otherwise "
               "the controller, not fatigue, ended the episode." if (tab["ref_seeds"] > 0).any() else ""))
    return {"note": note, "motions": motions}, tab


def render_report(results_dir: str | Path, out_html: str | Path | None = None,
                  extra_sections: list[tuple[str, str]] | None = None,
                  rule: str | float | None = None, compare: str | Path | None = None,
                  ratio_fn=None) -> ReportOutput:
    """Build the report; see the module docstring. Never simulates. `rule`: the tolerance rule when
    the table must be recomputed from the episodes; None = the sweep's own (its manifest's
    tolerate_rate, else the default rate), so a recomputed table agrees with tolerance.csv.
    `compare`: the results directory of the same experiment on another model: adds the section "Across
    models" (deficit.report.across; SameExperimentError when it is not the same experiment), its table
    across_models.csv and the summary's "across_models"; `ratio_fn` replaces its capacity ratios
    (deficit.experiments.across_models.capacity_ratio; tests)."""
    results = load_results(results_dir)
    across = None
    if compare is not None:
        from .across import across_models_section
        from ..experiments.across_models import capacity_ratio

        across = across_models_section(results, load_results(compare), ratio_fn or capacity_ratio)
        extra_sections = [across[0]] + list(extra_sections or [])
    if rule is None:
        rule = float((results.manifest.get("config") or {}).get("tolerate_rate", DEFAULT_TOLERATE_RATE))
    out = Path(out_html) if out_html is not None else results.root / "report.html"
    out.parent.mkdir(parents=True, exist_ok=True)
    files_dir = out.parent / f"{out.stem}_files"
    files_dir.mkdir(exist_ok=True)
    rel_dir = files_dir.name

    ep = results.episodes
    levels = results.levels
    tol, tol_source = T.tolerance_table(results, rule=rule)
    if len(ep):
        summary = T.level_summary(ep)
        deltas, comp_unit = T.compensation_deltas(results)
        ranking = T.compensation_ranking(deltas)
        failures = T.failure_table(ep)
    else:  # a --criterion capacity sweep: no episode, only the capacity table
        summary, comp_unit = pd.DataFrame(), "muscle"
        ranking = pd.DataFrame(columns=KEY + ["seeds", "rise", "weakened"])
        failures = pd.DataFrame(columns=["motion"])

    tables_written = {
        "tolerance": files_dir / "tolerance_table.csv",
        "compensation_ranking": files_dir / "compensation_ranking.csv",
        "level_summary": files_dir / "level_summary.csv",
    }
    tol.to_csv(tables_written["tolerance"], index=False)
    ranking.to_csv(tables_written["compensation_ranking"], index=False)
    summary.to_csv(tables_written["level_summary"], index=False)

    figures: list[P.Plot] = []
    motions = []
    cap = results.capacity
    cap_motions = set(cap["motion"].astype(str)) if cap is not None and len(cap) else set()
    for motion in sorted(set(results.motions) | cap_motions):
        m_levels = sorted(ep[ep["motion"] == motion]["level"].unique(), reverse=True)
        if motion in cap_motions:
            m_levels = sorted(set(m_levels) | set(cap[cap["motion"] == motion]["level"].astype(float)), reverse=True)
        m_tol = tol[tol["motion"] == motion]
        if not (ep["motion"] == motion).any():  # capacity only (--criterion capacity): no episode to plot
            motions.append({"name": motion, "id": P.slug(motion), "n_episodes": 0,
                            "tolerance": table_html(T.tolerance_display(m_tol, m_levels, survival=False)),
                            "overview": [],
                            "cost": None, "experiments": [], "failures": None})
            continue
        overview = [P.success_heatmap(summary, motion, m_levels, files_dir),
                    P.survival_curves(summary, motion, m_levels, files_dir)]
        cost = P.cost_curves(summary, motion, m_levels, files_dir)
        experiments = []
        for _, row in m_tol.iterrows():
            target, side = row["target"], row["side"]
            comp = T.top_compensators(ranking, motion, target, side, TOP_COMPENSATORS) \
                if comp_unit == "muscle" else []
            trace_plots = P.activation_traces(results, motion, target, side, row, comp, files_dir)
            figures.extend(trace_plots)
            r = ranking[(ranking["motion"] == motion) & (ranking["target"] == target)
                        & (ranking["side"] == side)]
            r = r[(r["rise"] > 1e-6) | r["weakened"].astype(bool)].head(TOP_RANKED)
            shown = r.drop(columns=KEY + ["seeds"]).rename(columns={
                "baseline_mean": "mean at 100%", "rise": "rise", "rise_pct": "rise %",
                "at_level": "at level", "weakened": "weakened"})
            shown = shown.rename(columns={c: f"Δ {T.level_percent(float(c[6:]))}"
                                          for c in shown.columns if c.startswith("delta_")})
            if "at level" in shown.columns:
                shown["at level"] = shown["at level"].map(T.level_percent)
            experiments.append({
                "id": P.slug(f"{motion}__{target}__{side}"),
                "label": P.experiment_label(target, side, 200),
                "ranking": table_html(shown) if len(shown) else None,
                "figures": [_embed(p, rel_dir) for p in trace_plots],
            })
        figures.extend(overview)
        if cost is not None:
            figures.append(cost)
        m_fail = failures[failures["motion"] == motion].drop(columns=["motion"])
        if len(m_fail):
            m_fail = m_fail.assign(level=m_fail["level"].map(T.level_percent))
        motions.append({
            "name": motion, "id": P.slug(motion),
            "n_episodes": int((ep["motion"] == motion).sum()),
            "tolerance": table_html(T.tolerance_display(m_tol, m_levels)),
            "overview": [_embed(p, rel_dir) for p in overview],
            "cost": _embed(cost, rel_dir) if cost is not None else None,
            "experiments": experiments,
            "failures": table_html(m_fail, digits=2) if len(m_fail) else None,
        })

    refs = results.fatigue_reference
    fatigue, fatigue_tab = _fatigue_section(pd.concat([ep, refs], ignore_index=True) if refs is not None and len(refs)
                                            else ep, levels, files_dir, rel_dir, figures)
    if fatigue is not None:
        tables_written["fatigue"] = files_dir / "fatigue_table.csv"
        fatigue_tab.to_csv(tables_written["fatigue"], index=False)

    if across is not None:
        tables_written["across_models"] = files_dir / "across_models.csv"
        across[1].to_csv(tables_written["across_models"], index=False)
    extra = [tuple(s) for s in (extra_sections or [])]
    for s in extra:
        figures.extend(s[2] if len(s) > 2 else [])
    # figures of an earlier report into the same folder that this one did not redraw
    current = {p.png.name for p in figures} | {p.svg.name for p in figures}
    for stale in list(files_dir.glob("*.png")) + list(files_dir.glob("*.svg")):
        if stale.name not in current:
            stale.unlink()

    groups = results.groups()
    groups_df = pd.DataFrame({"group": list(groups), "muscles": [", ".join(m) for m in groups.values()]})
    warnings = list(dict.fromkeys(results.warnings))
    # a fatigue sweep's 100 % episodes are meant to fail (in time): no "fails without any deficit" warning
    baseline_failures = [] if (results.manifest.get("config") or {}).get("fatigue") else T.baseline_failures(ep)
    manifest_json = json.dumps(results.manifest, indent=2, sort_keys=True, default=str)
    status = "in progress" if results.in_progress else "complete"
    context = {
        "title": f"deficit report — {results.root.resolve().name}",
        "results_dir": str(results.root.resolve()),
        "generated": _dt.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z"),
        "report_version": __version__,
        "status": status,
        # every stored episode, a fatigue sweep's no-fatigue references too (the manifest plans them)
        "n_episodes": len(ep) + (len(refs) if refs is not None else 0),
        "n_planned": results.manifest.get("episodes") if isinstance(results.manifest.get("episodes"), int) else None,
        "n_experiments": len(tol),
        "seeds": sorted(int(s) for s in ep["seed"].unique()),
        "levels": [T.level_percent(lv) for lv in levels],
        "tol_source": tol_source,
        "capacity_note": ((T.CAPACITY_NOTE.format(tol=f"{float(tol['reserve_tolerance'].dropna().iloc[0]):.0%}")
                           + (T.CLIP_CAPACITY_NOTE if results.capacity is not None and "source" in results.capacity.columns
                              and (results.capacity["source"] == "clip").any() else ""))
                          if "reserve_tolerance" in tol.columns and tol["reserve_tolerance"].notna().any() else None),
        "comp_unit": comp_unit,
        "extra_sections": [{"title": s[0], "id": f"extra-{i}", "html": Markup(s[1])}
                           for i, s in enumerate(extra)],
        "motions": motions,
        "fatigue": fatigue,
        "groups": table_html(groups_df) if len(groups_df) else None,
        "warnings": warnings,
        "baseline_failures": baseline_failures,
        "manifest_facts": _manifest_facts(results.manifest),
        "manifest_json": manifest_json,
        "files_dir": rel_dir,
    }
    out.write_text(_template().render(**context), encoding="utf-8")

    report_summary = {
        "report": str(out), "files_dir": str(files_dir), "status": status,
        "episodes": len(ep), "experiments": len(tol), "tolerance_source": tol_source,
        "fatigue_reference_episodes": len(refs) if refs is not None else 0,
        "figures": [{"name": p.name, "png": str(p.png), "svg": str(p.svg)} for p in figures],
        "tables": {k: str(v) for k, v in tables_written.items()},
        "tolerance": json.loads(tol[KEY + ["seeds", "tolerated_level", "first_failing_level", "incomplete"]
                                    + [c for c in ("reserve_tolerance", "tolerated_level_capacity",
                                                   "first_failing_level_capacity", "worst_action_capacity")
                                       if c in tol.columns]].to_json(orient="records")),
        "warnings": baseline_failures + warnings,
        "fatigue": json.loads(fatigue_tab.to_json(orient="records")) if fatigue is not None else None,
        "across_models": across[2] if across is not None else None,
    }
    return ReportOutput(out, files_dir, figures, tables_written, report_summary)


def build_report(results_dir: str | Path, out_html: str | Path | None = None,
                 extra_sections: list[tuple] | None = None) -> Path:
    """Write the HTML report of a results directory; returns the page's path.

    results_dir: a sweep's output (complete or in progress). out_html: default
    RESULTS_DIR/report.html; figures and CSV tables go to <stem>_files/ beside it.
    extra_sections: (title, html) pairs shown first, html inserted unescaped; or (title, html,
    figures), e.g. deficit.osim.walk_section.gait_section(results_dir, out_html).as_extra().
    """
    return render_report(results_dir, out_html, extra_sections).html
