"""The report's "Healthy walk vs a measured walk (OpenSim)" section (`deficit report RESULTS_DIR --gait`,
issue 14 §2).

    gait_section(results_dir, out_html=None, ref=None, cache=None) -> GaitSection

Where deficit's walk comes from: the results directory's 100 % walk episode of the humanoid (the
lowest seed), re-simulated from its stored config (plan.json, as `deficit export --format mot`
does; episodes are deterministic) with deficit.osim.walk's recorder; without one, the built-in walk
(`deficit validate walk`'s: 10 s, seed 0), and the page says so; also when the results have no
plan.json (synthetic results: their episodes cannot be re-simulated as stored). Everything after the recording is
deficit.osim.walk's (cycles, moments, activations, metrics) and deficit.osim.gait's (the measured
trial), so the numbers are `deficit validate walk --json`'s for the same episode.

The section shows two figures (written as PNG and SVG into <stem>_files/ like the report's others):
  gait_moments   right hip flexion, hip adduction, knee, ankle moment per kg over the gait cycle:
                 deficit's mean over cycles with its range (min-max band), the measured ID moment
  gait_emg       per EMG channel the activation of the corresponding muscles (normalized to the
                 mean cycle's peak; band: each cycle normalized the same way) beside the EMG
                 envelope (normalized to the trial's peak), "on" threshold dashed
and the metrics tables (RMS diff, within ±0.35 N·m/kg, correlation; on/off agreement, overlap,
correlation, peaks). Without OpenSim or the shared reference the section is one line and the
report still builds.
"""
from __future__ import annotations

import html as _html
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

TITLE = "Healthy walk vs a measured walk (OpenSim)"
PLOTTED_JOINTS = ("hip_flexion", "hip_adduction", "knee", "ankle")
JOINT_LABELS = {"hip_flexion": "hip flexion (+) / extension", "hip_adduction": "hip adduction (+) / abduction",
                "hip_rotation": "hip internal (+) / external rotation", "knee": "knee flexion (+) / extension",
                "ankle": "ankle dorsiflexion (+) / plantarflexion"}
SHORT_LABELS = {"hip_flexion": "hip flexion (+)", "hip_adduction": "hip adduction (+)", "knee": "knee flexion (+)",
                "ankle": "ankle dorsiflexion (+)"}
OURS_COLOR = "#1f77b4"
MEASURED_COLOR = "#222222"


@dataclass
class GaitSection:
    """The section for build_report's extra_sections (title, html, figures) and its numbers."""

    title: str
    html: str
    figures: list = field(default_factory=list)  # deficit.report.plots.Plot
    data: dict | None = None  # the comparison (as `deficit validate walk --json`), None when unavailable
    note: str = ""

    def as_extra(self) -> tuple:
        return (self.title, self.html, self.figures)


# ----------------------------------------------------------------------------------------------
# the deficit walk: a stored 100 % episode, else the built-in one


def healthy_walk_episode(results_dir) -> tuple[str | None, list[str]]:
    """The id of the results directory's 100 % walk episode of the humanoid with the lowest seed
    (None if there is none) and any warnings of reading the results."""
    from .load import load_results

    if results_dir is None:
        return None, []
    try:
        results = load_results(results_dir)
    except (FileNotFoundError, OSError, ValueError):
        return None, []
    ep = results.episodes
    if not len(ep) or "episode_id" not in ep.columns:
        return None, []
    sel = ep[(ep["motion"].astype(str) == "walk") & (np.isclose(ep["level"].astype(float), 1.0))]
    if "model" in sel.columns:
        sel = sel[sel["model"].fillna("humanoid").astype(str) == "humanoid"]
    if not len(sel):
        return None, []
    sel = sel.sort_values(["seed", "episode_id"])
    return str(sel.iloc[0]["episode_id"]), []


def record_episode(results_dir, episode_id: str):
    """Re-simulate a stored episode with deficit.osim.walk's recorder: (recorder, result, dofs, mass,
    config, warnings). The config comes from plan.json (deficit.report.render.stored.resolve_episode)."""
    from deficit.model import load_character
    from deficit.osim.walk import WalkRecorder
    from deficit.sim.episode import run_episode

    from .render.stored import resolve_episode

    stored = resolve_episode(results_dir, episode_id)
    cfg = stored.config
    ch = load_character(cfg.model)
    rec = WalkRecorder([m.name for m in ch.muscles.muscles])
    res = run_episode(cfg, traces=False, frame_callback=rec)
    warnings = list(stored.warnings)
    if stored.row is not None:
        try:
            want = int(stored.row["survived_frames"])
            if want != res.survived_frames:
                warnings.append(f"episode {cfg.episode_id()}: the re-simulation survived {res.survived_frames} frames, "
                                f"the stored row says {want}; the code or model changed since the sweep")
        except (KeyError, TypeError, ValueError):
            pass
    return rec, res, list(ch.spec.dof_names), float(ch.spec.mass_kg), cfg, warnings


def compare_recorded(rec, res, dofs: list[str], mass: float, measured: dict, seed: int, duration_s: float) -> dict:
    """deficit.osim.walk.walk_report's comparison of a recorded walk (its functions, its layout),
    plus per-cycle curves for the figures' bands."""
    from deficit.osim.gait import CYCLE_POINTS, _r
    from deficit.osim.walk import COMPARED_JOINTS, compare_emg, compare_moments, deficit_walk_cycle, walk_cycles

    cycles = walk_cycles(np.array(rec.step_t), np.array(rec.fr))
    out = {
        "deficit": {"motion": "walk", "level": 1.0, "seed": int(seed), "duration_s": float(duration_s),
                    "simulated_s": float(res.sim_time_s), "survived": bool(res.survived),
                    "fall_reason": res.fall_reason, "mass_kg": mass, "cycles": [c.as_dict() for c in cycles]},
        "measured": {"mass_kg": measured["mass_kg"], "cycles": measured["cycles"]},
        "cycle_pct": list(range(CYCLE_POINTS)),
    }
    if not cycles:
        out["error"] = (f"no complete right gait cycle in {res.sim_time_s:.2f} s simulated"
                        + (f" (fell: {res.fall_reason})" if res.fall_reason else ""))
        return out
    ours = deficit_walk_cycle(rec, dofs, mass, cycles)
    per_cycle = [deficit_walk_cycle(rec, dofs, mass, [c]) for c in cycles]
    out["joints"] = _r(compare_moments(ours["moments_nm_per_kg"], measured["moments_nm_per_kg"]), 4)
    out["muscles"] = _r(compare_emg(ours["activation"], measured["emg"]), 4)
    out["deficit"]["moments_nm_per_kg"] = _r(ours["moments_nm_per_kg"], 4)
    out["deficit"]["activation"] = _r(ours["activation"], 4)
    out["deficit"]["per_cycle"] = {
        "moments_nm_per_kg": {j: [_r(p["moments_nm_per_kg"][j], 4) for p in per_cycle] for j in COMPARED_JOINTS},
        "activation": {ch: [_r(p["activation"][ch], 4) for p in per_cycle] for ch in ours["activation"]},
    }
    out["measured"]["moments_nm_per_kg"] = {j: measured["moments_nm_per_kg"][j] for j in COMPARED_JOINTS}
    out["measured"]["emg_envelope"] = {ch: measured["emg"][ch]["envelope"] for ch in out["muscles"]}
    return out


def walk_comparison(results_dir=None, ref=None, cache=None, seed: int = 0, duration_s: float | None = None,
                    measured: dict | None = None) -> dict:
    """The comparison dict (as `deficit validate walk --json`, plus "source" and per-cycle curves).
    Raises OpenSimMissing / ReferenceMissing (deficit.osim) when the measured side is unavailable."""
    from deficit.osim import reference_dir, require_opensim
    from deficit.osim.gait import EMG_ON_FRACTION, gait_report
    from deficit.osim.walk import DEFAULT_DURATION_S, run_walk

    if measured is None:
        require_opensim()
        reference_dir(ref)
        measured = gait_report(ref, cache, reproduce=False)
    eid, warnings = healthy_walk_episode(results_dir)
    why = "these results hold no 100 % walk episode of the humanoid"
    if eid is not None:
        from .render.stored import resolve_episode

        if resolve_episode(results_dir, eid).source != "plan.json":
            why = f"these results have no plan.json holding episode {eid}'s config (not re-simulated)"
            eid = None
    if eid is not None:
        rec, res, dofs, mass, cfg, w = record_episode(results_dir, eid)
        warnings += w
        out = compare_recorded(rec, res, dofs, mass, measured, cfg.seed, cfg.duration_s or res.sim_time_s)
        out["source"] = {"kind": "episode", "episode_id": eid,
                         "what": f"the results' 100 % walk episode {eid} (seed {cfg.seed}), re-simulated from plan.json"}
    else:
        d = float(duration_s if duration_s is not None else DEFAULT_DURATION_S)
        rec, res, dofs, mass = run_walk(seed, d)
        out = compare_recorded(rec, res, dofs, mass, measured, seed, d)
        out["source"] = {"kind": "built-in", "episode_id": None,
                         "what": f"the built-in walk at 100 % ({d:g} s, seed {seed}): {why}"}
    out["measured"]["emg_on_fraction"] = EMG_ON_FRACTION
    out["warnings"] = warnings
    return out


# ----------------------------------------------------------------------------------------------
# figures


def _band(ax, x, curves, color, label):
    c = np.asarray(curves, float)
    ax.fill_between(x, c.min(0), c.max(0), color=color, alpha=0.2, lw=0)
    ax.plot(x, c.mean(0), color=color, lw=1.6, label=label)


def moment_figure(data: dict, out_dir: Path):
    from . import plots as P

    x = np.asarray(data["cycle_pct"], float)
    fig, axes, _ = P._grid(len(PLOTTED_JOINTS), ncols=2, width_in=10.0, row_in=2.1)
    fig.subplots_adjust(left=0.075, wspace=0.22)
    n = len(data["deficit"]["cycles"])
    for ax, j in zip(axes, PLOTTED_JOINTS):
        _band(ax, x, data["deficit"]["per_cycle"]["moments_nm_per_kg"][j], OURS_COLOR,
              f"deficit (mean, range over {n} cycle{'s' if n != 1 else ''})")
        ax.plot(x, data["measured"]["moments_nm_per_kg"][j], color=MEASURED_COLOR, lw=1.4, ls="--",
                label="measured (OpenSim ID)")
        ax.axhline(0, color="#999999", lw=0.6)
        m = data["joints"][j]
        ax.set_title(f"{SHORT_LABELS[j]}: RMS diff {m['rms_diff_nm_per_kg']:.2f}, r {m['correlation']:+.2f}", loc="left")
        ax.set_ylabel("N·m/kg")
    for ax in axes[len(PLOTTED_JOINTS):]:
        ax.set_visible(False)
    for ax in axes[-2:]:
        ax.set_xlabel("right gait cycle (%)")
    h, lab = axes[0].get_legend_handles_labels()
    fig.legend(h, lab, loc="upper center", ncol=2, frameon=False)
    return P.save(fig, out_dir, "gait_moments", "Joint moments over the gait cycle",
                  "Right-leg moments per kg in Rajagopal's coordinates (flexion, adduction, knee flexion, "
                  "dorsiflexion positive): deficit's muscles' applied torques / body mass, mean over its "
                  "cycles with the range as a band, beside the measured trial's inverse dynamics.",
                  "gait", "walk")


def emg_figure(data: dict, out_dir: Path):
    from . import plots as P

    x = np.asarray(data["cycle_pct"], float)
    chans = list(data["muscles"])
    thr = data["measured"]["emg_on_fraction"] or 0.2
    fig, axes, _ = P._grid(len(chans), ncols=2, width_in=10.0, row_in=1.45)
    fig.subplots_adjust(wspace=0.18)
    for ax, ch in zip(axes, chans):
        mean = np.asarray(data["deficit"]["activation"][ch], float)
        peak = float(mean.max()) or 1.0
        _band(ax, x, np.asarray(data["deficit"]["per_cycle"]["activation"][ch], float) / peak, OURS_COLOR,
              "deficit activation (/ its mean cycle's peak; band: cycles)")
        ax.plot(x, data["measured"]["emg_envelope"][ch], color=MEASURED_COLOR, lw=1.3, ls="--",
                label="EMG envelope (/ trial peak)")
        ax.axhline(thr, color="#999999", lw=0.6, ls=":")
        m = data["muscles"][ch]
        ax.set_title(f"{ch} (peak activation {m['peak_activation']:.2f}): on/off {m['on_off_agreement_pct']:.0f} %, "
                     f"r {m['correlation']:+.2f}", loc="left")
        ax.set_ylim(0, 1.6)
    for ax in axes[len(chans):]:
        ax.set_visible(False)
    for ax in axes[-2:]:
        ax.set_xlabel("right gait cycle (%)")
    h, lab = axes[0].get_legend_handles_labels()
    fig.legend(h, lab, loc="upper center", ncol=2, frameon=False)
    return P.save(fig, out_dir, "gait_emg", "Activations vs EMG over the gait cycle",
                  "Per EMG channel, the mean activation of the corresponding right-side muscles of deficit, "
                  "normalized to its peak over the mean cycle, beside the trial's EMG envelope (band-pass, "
                  f"rectified, 6 Hz low-pass, normalized to its peak); dotted: the 'on' threshold {thr:g}.",
                  "gait", "walk")


# ----------------------------------------------------------------------------------------------
# the section


def _table(head: list[str], rows: list[list[str]]) -> str:
    th = "".join(f"<th>{_html.escape(h)}</th>" for h in head)
    num = ' class="num"'
    body = "".join("<tr>" + "".join(f'<td{num if i else ""}>{_html.escape(c)}</td>'
                                    for i, c in enumerate(r)) + "</tr>" for r in rows)
    return f'<div class="tablewrap"><table><thead><tr>{th}</tr></thead><tbody>{body}</tbody></table></div>'


def _f(v, fmt):
    return "—" if v is None or (isinstance(v, float) and v != v) else format(v, fmt)


def _figure_html(plot, rel_dir: str) -> str:
    from .html import _embed

    e = _embed(plot, rel_dir)
    return (f'<figure id="{_html.escape(e["id"])}"><img src="{e["src"]}" width="{e["width"]}" height="{e["height"]}" '
            f'alt="{_html.escape(e["title"])}" style="max-width:100%;height:auto">'
            f'<figcaption><b>{_html.escape(e["title"])}.</b> {_html.escape(e["caption"])} '
            f'<a href="{_html.escape(e["png_href"])}">PNG</a> · <a href="{_html.escape(e["svg_href"])}">SVG</a>'
            f'</figcaption></figure>')


def section_html(data: dict, figures: list, rel_dir: str) -> str:
    from deficit.osim.walk import WITHIN_NM_PER_KG

    d = data["deficit"]
    parts = [f'<p class="note">deficit\'s walk: {_html.escape(data["source"]["what"])}; '
             f'{d["simulated_s"]:.2f} s simulated' + (f', fell ({_html.escape(str(d["fall_reason"]))})' if d["fall_reason"] else "")
             + f', {len(d["cycles"])} right gait cycle(s)']
    if d["cycles"]:
        dur = [c["duration_s"] for c in d["cycles"]]
        parts[-1] += f' of {min(dur):.2f}-{max(dur):.2f} s'
    m = data["measured"]["cycles"][0]
    parts[-1] += (f'. Measured: one right cycle of the shared trial (Rajagopal 2016 subject, {m["duration_s"]:.3f} s, '
                  f'stance {m["stance_pct"]:.0f} %), OpenSim inverse dynamics per kg of {data["measured"]["mass_kg"]:.1f} kg; '
                  f'deficit per kg of {d["mass_kg"]:.0f} kg. Same numbers as <code>deficit validate walk --json</code>.</p>')
    for w in data.get("warnings", []):
        parts.append(f'<p class="note">warning: {_html.escape(w)}</p>')
    if "error" in data:
        parts.append(f'<p class="note">{_html.escape(data["error"])}: no comparison.</p>')
        return "\n".join(parts)
    for p in figures:
        if p.name == "gait_moments":
            parts.append(_figure_html(p, rel_dir))
    parts.append(_table(
        ["joint (right), N·m/kg", "RMS diff", f"within ±{WITHIN_NM_PER_KG:g}", "corr", "deficit min / max",
         "measured min / max"],
        [[JOINT_LABELS[j], _f(v["rms_diff_nm_per_kg"], ".2f"), _f(v["within_pct"], ".0f") + " %",
          _f(v["correlation"], "+.2f"), f'{v["ours_min"]:+.2f} / {v["ours_max"]:+.2f}',
          f'{v["measured_min"]:+.2f} / {v["measured_max"]:+.2f}'] for j, v in data["joints"].items()]))
    for p in figures:
        if p.name == "gait_emg":
            parts.append(_figure_html(p, rel_dir))
    parts.append(_table(
        ["EMG channel", "deficit muscles", "on/off agreement", "on overlap", "corr", "peak % (deficit / EMG)",
         "mean activation"],
        [[ch, ", ".join(v["muscles"]), _f(v["on_off_agreement_pct"], ".0f") + " %",
          _f(v["on_overlap_pct"], ".0f") + " %", _f(v["correlation"], "+.2f"),
          f'{v["peak_pct"]:.0f} / {v["emg_peak_pct"]:.0f}', _f(v["mean_activation"], ".3f")]
         for ch, v in data["muscles"].items()]))
    return "\n".join(parts)


def files_dir_for(results_dir, out_html=None) -> Path:
    """The report's figure folder (as deficit.report.html.render_report names it)."""
    out = Path(out_html) if out_html is not None else Path(results_dir) / "report.html"
    return out.parent / f"{out.stem}_files"


def gait_section(results_dir=None, out_html=None, ref=None, cache=None, seed: int = 0,
                 duration_s: float | None = None, measured: dict | None = None) -> GaitSection:
    """The section for build_report(..., extra_sections=[gait_section(...).as_extra()]). Without
    OpenSim or the shared reference: one line saying so (no figures)."""
    from deficit.osim import OpenSimMissing, ReferenceMissing

    try:
        data = walk_comparison(results_dir, ref, cache, seed=seed, duration_s=duration_s, measured=measured)
    except (OpenSimMissing, ReferenceMissing) as e:
        note = f"Not shown: {e}"
        return GaitSection(TITLE, f'<p class="note">{_html.escape(note)}</p>', [], None, note)
    files_dir = files_dir_for(results_dir if results_dir is not None else ".", out_html)
    figures = [] if "error" in data else [moment_figure(data, files_dir), emg_figure(data, files_dir)]
    return GaitSection(TITLE, section_html(data, figures, files_dir.name), figures, data, data["source"]["what"])


__all__ = ["GaitSection", "TITLE", "compare_recorded", "gait_section", "healthy_walk_episode", "record_episode",
           "walk_comparison"]
