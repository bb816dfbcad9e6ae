"""The report's "Across models" section: the same experiment on two characters, side by side
(`deficit report RESULTS --compare OTHER_RESULTS`; rules and ratios: deficit.experiments.across_models).

    section = across_models_section(results, other, ratio_fn)   # (title, html), the table, the JSON rows

Both result sets are read as the report reads one (deficit.report.load, the tolerance table of
deficit.report.tables with the one rule); nothing is simulated. The capacity ratios are static: each
model's isometric capacity and its clip's inverse dynamics (a few seconds per model).
"""
from __future__ import annotations

import html as _html
import json
import math

from ..experiments.across_models import across_models_table, capacity_ratio
from ..experiments.tolerance import DEFAULT_TOLERATE_RATE, level_percent
from . import tables as T
from .load import Results

TITLE = "Across models"


def _model(results: Results) -> str:
    return str((results.manifest.get("config") or {}).get("model") or results.manifest.get("model") or "unknown")


def _model_label(model: str) -> str:
    """'humanoid', or 'mass:…/mass' shortened to its folder name (the page names it fully below)."""
    if ":" in model:
        kind, _, path = model.partition(":")
        return f"{kind}:{path.rstrip('/').split('/')[-1]}"
    return model


def result_set(results: Results, rule: float | str | None = None) -> dict:
    """What across_models_table reads from one result set."""
    if rule is None:
        rule = float((results.manifest.get("config") or {}).get("tolerate_rate", DEFAULT_TOLERATE_RATE))
    tol, _source = T.tolerance_table(results, rule=rule)
    levels = list(results.levels)
    if results.capacity is not None and len(results.capacity):
        grid = results.capacity
        if "refined" in grid.columns:
            grid = grid[~grid["refined"].astype(str).str.lower().isin(["true", "1"])]
        levels = sorted(set(levels) | set(grid["level"].astype(float)), reverse=True)
    cfg_levels = (results.manifest.get("config") or {}).get("levels")
    if isinstance(cfg_levels, list) and cfg_levels:  # the grid as planned (refined levels are not the grid)
        levels = [float(x) for x in cfg_levels]
    cfg = results.manifest.get("config") or {}
    return {"model": _model(results), "name": results.root.name, "tolerance": tol, "levels": levels,
            "survival": bool(len(results.episodes)), "duration_s": cfg.get("duration_s"),
            "capacity_source": cfg.get("capacity_source") if results.capacity is not None else None}


def _settings(r: dict) -> str:
    """How one side was run, as far as it matters for reading the thresholds."""
    bits = []
    if r["survival"]:
        d = r.get("duration_s")
        bits.append(f"episodes of {float(d):g} s" if isinstance(d, (int, float)) else "episodes of the motion's own length")
    if r.get("capacity_source"):
        bits.append(f"capacity criterion on the {r['capacity_source']}")
    return ", ".join(bits) or "—"


def _lv(x, none: str = "—") -> str:
    return none if x is None or (isinstance(x, float) and math.isnan(x)) else level_percent(float(x))


def _num(x, d=2) -> str:
    return "—" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{float(x):.{d}f}"


def _agree(v) -> str:
    return "—" if v is None else ("agree" if v else "<b>differ</b>")


def across_models_section(results: Results, other: Results, ratio_fn=capacity_ratio):
    """((title, html), table, JSON rows) of the section; SameExperimentError when the two result sets are
    not the same experiment."""
    a, b = result_set(results), result_set(other)
    tab = across_models_table(a, b, ratio_fn)
    la, lb = _model_label(a["model"]), _model_label(b["model"])
    has_cap = tab["capacity_agree"].map(lambda v: v is not None).any()
    head = ["motion", "weakened", "side", f"{la}: survival tolerated / fails", f"{lb}: survival tolerated / fails",
            "survival"]
    if has_cap:
        head += [f"{la}: capacity tolerated / fails", f"{lb}: capacity tolerated / fails", "capacity"]
    head += ["main action", f"{la}: capacity / demand, N·m/kg → ratio", f"{lb}: capacity / demand, N·m/kg → ratio",
             f"ratio {la} / {lb}"]
    rows = []
    for _, r in tab.iterrows():
        cells = [_html.escape(str(r["motion"])), _html.escape(str(r["target"])), _html.escape(str(r["side"])),
                 f"{_lv(r['tolerated_a'])} / {_lv(r['first_failing_a'], 'none')}",
                 f"{_lv(r['tolerated_b'])} / {_lv(r['first_failing_b'], 'none')}", _agree(r["survival_agree"])]
        if has_cap:
            cells += [f"{_lv(r['tolerated_capacity_a'])} / {_lv(r['first_failing_capacity_a'], 'none')}",
                      f"{_lv(r['tolerated_capacity_b'])} / {_lv(r['first_failing_capacity_b'], 'none')}",
                      _agree(r["capacity_agree"])]
        action = str(r["action_a"] or r["action_b"]).replace("_", " ")
        if r["action_a"] and r["action_b"] and r["action_a"] != r["action_b"]:
            action = f"{r['action_a']} / {r['action_b']}".replace("_", " ")
        ratio_cells = []
        for s in ("_a", "_b"):
            text = (f"{_num(r['capacity_nm_per_kg' + s])} / {_num(r['demand_nm_per_kg' + s])} → "
                    f"<b>{_num(r['ratio' + s])}</b>")
            if r["note" + s]:
                text += f" <small>({_html.escape(str(r['note' + s]))})</small>"
            ratio_cells.append(text)
        cells += [_html.escape(action)] + ratio_cells + [_num(r["ratio_of_ratios"])]
        rows.append("<tr>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    n = len(tab)
    agree_s = sum(1 for v in tab["survival_agree"] if v)
    n_s = sum(1 for v in tab["survival_agree"] if v is not None)
    summary = (f"<p>Survival: {agree_s} of {n_s} experiments agree within one step.</p>" if n_s else "")
    if has_cap:
        summary += (f"<p>Capacity criterion: {sum(1 for v in tab['capacity_agree'] if v)} of "
                    f"{sum(1 for v in tab['capacity_agree'] if v is not None)} agree within one step.</p>")
    cal = {s: f"{float(tab['calibration' + s].dropna().iloc[0]):g}" if tab["calibration" + s].notna().any() else "—"
           for s in ("_a", "_b")}
    note = (
        f"<p>The same experiment ({n} weakened set(s), levels "
        f"{', '.join(level_percent(x) for x in sorted(set(a['levels']), reverse=True))}) on two characters: "
        f"<b>{_html.escape(a['model'])}</b> (this report, {_html.escape(a['name'])}) and "
        f"<b>{_html.escape(b['model'])}</b> ({_html.escape(b['name'])}); run with {_html.escape(_settings(a))} and "
        f"{_html.escape(_settings(b))}. Tolerated / first failing level (“none”: no level fails) by the one tolerance rule on "
        "each side; <i>agree</i>: the first failing levels are at most one grid step apart "
        "(deficit.experiments.tolerance.within_one_step; “none” counts as one step below the lowest level).</p>"
        "<p><i>Capacity ratio</i> of a group (deficit.experiments.across_models.capacity_ratio): its own maximum "
        "isometric moment of its main action (its right-side muscles acting in that direction fully activated at "
        "the action's test posture of <code>deficit model check</code>, no passive moment), at calibration 1 "
        "(human strength), per kg, divided by the motion's demand of that action: the clip's own inverse dynamics "
        "(<code>deficit motion demand</code>, 99th percentile per kg, the larger side), so no controller enters it. "
        f"The episodes simulate the muscles at the file's calibration (×{cal['_a']} on {_html.escape(la)}, "
        f"×{cal['_b']} on {_html.escape(lb)}: column ratio_sim in the CSV and --json). A group whose ratio is "
        "smaller on one model is relatively weaker there and should tolerate no more weakness.</p>")
    table = (f'<div class="tablewrap"><table><thead><tr>{"".join(f"<th>{_html.escape(h)}</th>" for h in head)}'
             f'</tr></thead><tbody>{"".join(rows)}</tbody></table></div>')
    data = json.loads(tab.to_json(orient="records"))
    return (TITLE, note + summary + table), tab, data

