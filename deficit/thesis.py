"""`make reproduce-thesis`: every experiment of Castillo 2023 (chapter IV) as a sweep, our numbers
beside the thesis's, and the literature checks (van der Krogt et al. 2012; Kendall et al. 2013).

    python -m deficit.thesis [--out results/thesis] [--workers 2] [--seeds 3] [--json]

Each experiment of experiments/thesis/*.yaml is swept into OUT/<name>/ (resumable like any sweep);
their episodes are merged into OUT/all/ and one report OUT/report.html is built from them whose
first section is the side-by-side table. Differences are reported, never tuned away.
"""
from __future__ import annotations

import argparse
import html
import json
import math
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

EXPERIMENT_DIR = Path(__file__).resolve().parent.parent / "experiments" / "thesis"
BALANCE_ALIVE_FRAMES = 65  # the thesis's balance criterion: alive for 65 frames (§4.4)


@dataclass(frozen=True)
class ThesisResult:
    experiment: str  # file stem in experiments/thesis
    label: str
    tolerated: float | None  # lowest level the thesis reports as completed (None: not reported)
    first_failing: float | None  # None: no failing level
    frames_alive: str = ""  # as reported
    section: str = ""


# What the thesis reports (chapter IV; DESIGN.md "Reference numbers").
THESIS = [
    ThesisResult("walk_each:gluteus_maximus", "walk, gluteus maximus", 0.2, None, "", "4.3"),
    ThesisResult("walk_each:gluteus_medius", "walk, gluteus medius", 0.6, 0.4, "", "4.3"),
    ThesisResult("walk_each:hamstrings", "walk, hamstrings", 0.2, None, "", "4.3"),
    ThesisResult("walk_each:tibialis_anterior", "walk, tibialis anterior", 0.2, None, "", "4.3"),
    ThesisResult("walk_each:quadriceps", "walk, quadriceps femoris", 0.2, None, "", "4.3"),
    ThesisResult("walk_each:plantar_flexors", "walk, plantar flexors", 0.6, 0.4, "", "4.3"),
    ThesisResult("walk_together", "walk, all six groups together", 0.6, 0.4, "", "4.3"),
    ThesisResult("balance_left_leg", "balance, left (raised) leg: hamstrings, psoas, iliacus, gastrocnemius",
                 0.6, 0.4, "", "4.4"),
    ThesisResult("balance_right_leg", "balance, right (stance) leg: plantar flexors, tib. ant., glut. med./max., "
                 "vastus med.", 1.0, 0.8, "alive 40 of 65 at 80%", "4.4"),
    ThesisResult("jumping_jack_shoulders", "jumping jacks, shoulder abductors", 0.2, None, "", "4.5.1"),
    ThesisResult("jumping_jack_jump", "jumping jacks, plantar flexors + glut. med. + tib. ant.",
                 0.8, 0.6, "", "4.5.2"),
]

# van der Krogt et al. 2012: gait is most sensitive to weakness of the plantar flexors, hip abductors and
# hip flexors, and most robust to hip and knee extensor weakness.
VDK_SENSITIVE = ["plantar_flexors", "gluteus_medius"]
VDK_ROBUST = ["gluteus_maximus", "quadriceps", "hamstrings"]


DISCUSSION = """<h4>Why results differ (discussion, not tuning)</h4><ul>
<li><b>Different controllers.</b> The thesis trained MASS-style muscle policies per motion (24-32 GPU-hours).
deficit drives its muscles with DeepMimic's walk policy (trained on torque motors) through exact static
optimization, and a model-based tracking controller for balance and jumping jacks. A weakened muscle is
compensated by whatever muscles can still produce the desired torque; no policy is retrained.</li>
<li><b>The DeepMimic walk is hip- and knee-driven.</b> Torque-only, its ankles carry little (mean |τ| 6-7 N·m
against hip 36-64 and knee 25-28 N·m), unlike human gait where the plantar flexors do the most work. So
quadriceps and hamstring weakness ends walks earlier than in the thesis and plantar-flexor weakness later; this
is also why the van der Krogt ranking is not reproduced.</li>
<li><b>Non-monotonic outcomes.</b> The stable-PD walk is a chaotic closed loop: with 3 seeds a level can fail
where a lower one succeeds (e.g. quadriceps 80% vs 60%). The tolerance rule requires every higher level to
succeed, so a single early failure sets the tolerated level.</li>
<li><b>Strength calibration.</b> deficit's forces are the literature's scaled by body mass and a factor 2.0
(README): the healthy character has reserve that the thesis model (Lee 2019 forces on 61.4 kg) may not have.
Balance on one leg needs far less than the muscles can give, so no weakness down to 20% ends it: the remaining
synergists (gluteus minimus, TFL, hip rotators, other plantar flexors) take over.</li>
<li><b>Who compensates.</b> Static optimization minimizes the sum of squared activations, so a muscle at 20% of its
force (which yields a fifth of the torque per unit activation) is often activated <i>less</i> and its synergists much
more (balance, right gluteus medius at 20%: gluteus minimus anterior 0.07 -> 0.65, TFL 0.12 -> 0.5); at moderate
weakness (walk, gluteus medius 60%) its own activation rises too (0.159 -> 0.192), as the thesis and van der Krogt
et al. report. A trained policy may distribute the load differently.</li>
</ul>"""


def tolerance(rows, success_key: str = "success") -> tuple[float, float, dict]:
    """(tolerated level, first failing level, {level: (successes, seeds, mean frames)}) of one target.

    The sweep's rule (deficit.sim.records.tolerance_walk): episodes that ended in error:* have no
    outcome, so a level with one is undecided (it stops the walk) unless another seed failed."""
    from deficit.sim.records import is_error_reason, tolerance_walk

    by, planned = {}, {}
    for r in rows:
        L = float(r["level"])
        planned[L] = planned.get(L, 0) + 1
        by.setdefault(L, [])
        if not is_error_reason(r.get("fall_reason")):
            by[L].append(r)
    levels = sorted(by, reverse=True)
    k = {L: sum(bool(r[success_key]) for r in by[L]) for L in levels}
    tol, fail = tolerance_walk([(L, k[L], len(by[L]), planned[L]) for L in levels])
    stats = {L: (k[L], len(by[L]),
                 float(np.mean([r["survived_frames"] for r in by[L]])) if by[L] else math.nan) for L in levels}
    return tol, fail, stats


def _fmt(x) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "none"
    return f"{100 * x:.0f}%"


def _same(a, b) -> bool:
    na = a is None or (isinstance(a, float) and math.isnan(a))
    nb = b is None or (isinstance(b, float) and math.isnan(b))
    return (na and nb) or (not na and not nb and abs(a - b) < 1e-9)


def load_rows(results_dir: Path) -> list[dict]:
    import pandas as pd

    p = results_dir / "episodes.parquet"
    if not p.exists():
        return []
    return pd.read_parquet(p).to_dict("records")


def compare(out: Path) -> list[dict]:
    """One dict per thesis row: the thesis's numbers and ours."""
    table = []
    for t in THESIS:
        exp, _, target = t.experiment.partition(":")
        rows = load_rows(out / exp)
        if target:
            rows = [r for r in rows if r["target"] == target]
        entry = {"experiment": t.experiment, "label": t.label, "section": t.section,
                 "thesis_tolerated": t.tolerated, "thesis_first_failing": t.first_failing,
                 "thesis_frames": t.frames_alive, "episodes": len(rows)}
        if rows:
            tol, fail, stats = tolerance(rows)
            entry.update(ours_tolerated=tol, ours_first_failing=fail,
                         ours_frames={f"{L:g}": s[2] for L, s in stats.items()},
                         ours_successes={f"{L:g}": f"{s[0]}/{s[1]}" for L, s in stats.items()},
                         clip_frames=int(rows[0]["clip_frames"]))
            if exp.startswith("balance"):
                for r in rows:
                    r["alive65"] = r["survived_frames"] >= BALANCE_ALIVE_FRAMES
                tol65, fail65, _ = tolerance(rows, "alive65")
                entry.update(ours_tolerated_65=tol65, ours_first_failing_65=fail65)
            entry["agree"] = _same(tol, t.tolerated) and _same(fail, t.first_failing)
        else:
            entry.update(ours_tolerated=None, ours_first_failing=None, agree=None)
        table.append(entry)
    return table


def comparison_html(table: list[dict]) -> str:
    h = ["<p>Each experiment of the thesis (chapter IV) rerun with deficit's muscle-actuated humanoid, "
         "3 seeds per level. <i>Tolerated</i>: lowest level at which every seed succeeded with every higher "
         "level also succeeding; <i>first failing</i>: the first level, going down, at which a seed failed. "
         "Frames are survived frames at 30 Hz (mean over seeds). Balance rows also give the thesis's own "
         f"criterion (alive for {BALANCE_ALIVE_FRAMES} frames). Differences are reported, not tuned away.</p>",
         "<table><tr><th>§</th><th>experiment</th><th>thesis<br>tolerated / fails</th>"
         "<th>deficit<br>tolerated / fails</th><th>deficit frames<br>100·80·60·40·20%</th>"
         "<th>seeds ok<br>100·80·60·40·20%</th><th></th></tr>"]
    for e in table:
        levels = list(e.get("ours_frames", {}))
        frames = "·".join(f"{e['ours_frames'][L]:.0f}" for L in levels)
        oks = "·".join(e["ours_successes"][L].split("/")[0] for L in levels)
        ours = f"{_fmt(e.get('ours_tolerated'))} / {_fmt(e.get('ours_first_failing'))}"
        if "ours_tolerated_65" in e:
            ours += (f"<br><small>alive {BALANCE_ALIVE_FRAMES}: {_fmt(e['ours_tolerated_65'])} / "
                     f"{_fmt(e['ours_first_failing_65'])}</small>")
        thesis = f"{_fmt(e['thesis_tolerated'])} / {_fmt(e['thesis_first_failing'])}"
        if e["thesis_frames"]:
            thesis += f"<br><small>{html.escape(e['thesis_frames'])}</small>"
        agree = {True: "agree", False: "<b>differ</b>", None: "not run"}[e["agree"]]
        h.append(f"<tr><td>{e['section']}</td><td style=\"white-space:normal\">{html.escape(e['label'])}</td>"
                 f"<td>{thesis}</td><td>{ours}</td><td>{frames}</td><td>{oks}</td><td>{agree}</td></tr>")
    h.append("</table>")
    h.append(DISCUSSION)
    n_ag = sum(1 for e in table if e["agree"])
    n_run = sum(1 for e in table if e["agree"] is not None)
    h.append(f"<p>{n_ag} of {n_run} experiments agree with the thesis on both levels.</p>")
    return "\n".join(h)


def literature_html(table: list[dict], out: Path) -> str:
    by = {e["experiment"]: e for e in table}

    def tol(key):
        e = by.get(key, {})
        v = e.get("ours_tolerated")
        return 0.0 if v is None or (isinstance(v, float) and math.isnan(v)) else float(v)

    walk = {g: by.get(f"walk_each:{g}", {}) for g in VDK_SENSITIVE + VDK_ROBUST + ["tibialis_anterior"]}
    ranking = sorted(walk, key=lambda g: -tol(f"walk_each:{g}"))
    rows = "".join(f"<tr><td>{g}</td><td>{_fmt(walk[g].get('ours_tolerated'))}</td>"
                   f"<td>{_fmt(walk[g].get('ours_first_failing'))}</td>"
                   f"<td>{'sensitive' if g in VDK_SENSITIVE else 'robust' if g in VDK_ROBUST else 'not ranked'}</td></tr>"
                   for g in ranking)
    sens = [tol(f"walk_each:{g}") for g in VDK_SENSITIVE]
    rob = [tol(f"walk_each:{g}") for g in VDK_ROBUST]
    consistent = bool(sens and rob and min(sens) >= max(rob))
    kend = by.get("balance_hip_abductors")
    kend_rows = load_rows(out / "balance_hip_abductors")
    k_text = "not run"
    if kend_rows:
        t, f, stats = tolerance(kend_rows)
        near = min(stats, key=lambda L: abs(L - 0.48))
        s = stats[near]
        k_text = (f"stance-side gluteus medius alone: tolerated {_fmt(t)}, first failing {_fmt(f)}; at {100 * near:.0f}% "
                  f"(closest to the 52% nerve-block reduction) {s[0]}/{s[1]} seeds succeeded — "
                  + ("consistent with" if s[0] == s[1] else "<b>unlike</b>")
                  + " Kendall et al. 2013, where single-leg stance was unchanged in 8 of 9 men.")
    return (
        "<h3>Walking against van der Krogt, Delp &amp; Schwartz 2012 (Gait &amp; Posture 36:113)</h3>"
        "<p>They found gait most sensitive to weakness of the plantar flexors, hip abductors and hip flexors, and most "
        "robust to hip and knee extensor weakness. deficit's walking tolerance per group (higher tolerated level = "
        "more sensitive):</p><table><tr><th>group</th><th>tolerated</th><th>first failing</th><th>van der Krogt</th></tr>"
        + rows + "</table>"
        + f"<p>Ranking {'consistent' if consistent else '<b>not consistent</b>'} with van der Krogt et al.: the "
          f"sensitive groups' tolerated levels ({', '.join(_fmt(x) for x in sens)}) "
          f"{'are all ≥' if consistent else 'are not all ≥'} the robust groups' ({', '.join(_fmt(x) for x in rob)}). "
          "Fosang &amp; Baker 2006 report hip and knee extensor strength 2-3x what walking needs and plantar flexors "
          "barely above; our strength calibration (README) gives every group the same factor.</p>"
        + "<h3>Single-leg balance against Kendall et al. 2013 (Clin J Sport Med 23:45)</h3>"
        + f"<p>A nerve block cutting hip-abductor strength by 52% did not change single-leg-stance pelvic drop in 8 of 9 "
          f"men. deficit: {k_text} The thesis's stance-leg group (which includes the plantar flexors) failed already at 80%: "
          + (f"deficit gives {_fmt(by['balance_right_leg'].get('ours_first_failing'))} as its first failing level.</p>"
             if by.get("balance_right_leg", {}).get("episodes") else "deficit: not run.</p>")
    )


def merge(out: Path, names: list[str]) -> Path:
    """OUT/all: the episodes of every experiment in one results directory for the report."""
    import pandas as pd

    dest = out / "all"
    if dest.exists():
        shutil.rmtree(dest)
    (dest / "traces").mkdir(parents=True)
    frames, manifests = [], {}
    for n in names:
        d = out / n
        p = d / "episodes.parquet"
        if p.exists():
            frames.append(pd.read_parquet(p))
        for tr in (d / "traces").glob("*.parquet") if (d / "traces").exists() else []:
            target = dest / "traces" / tr.name
            if not target.exists():
                try:
                    os.link(tr, target)
                except OSError:
                    shutil.copy2(tr, target)
        mf = d / "manifest.json"
        if mf.exists():
            manifests[n] = json.loads(mf.read_text())
    df = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()
    df.to_parquet(dest / "episodes.parquet")
    df.to_csv(dest / "episodes.csv", index=False)
    first = next(iter(manifests.values()), {})
    merged = {k: first.get(k) for k in ("deficit_version", "git", "library_versions", "groups", "muscle_names")
              if k in first}
    merged.update({"complete": all(m.get("complete") for m in manifests.values()), "experiments": manifests})
    (dest / "manifest.json").write_text(json.dumps(merged, indent=1, default=str))
    return dest


def reproduce(out: str | os.PathLike = "results/thesis", workers: int = 2, seeds: int | None = None,
              only: list[str] | None = None, progress: bool = True) -> dict:
    from .experiment import apply_overrides, load_experiment
    from .sweep import run_sweep

    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = sorted(p.stem for p in EXPERIMENT_DIR.glob("*.yaml"))
    if only:
        names = [n for n in names if n in only]
    for n in names:
        exp = load_experiment(EXPERIMENT_DIR / f"{n}.yaml")
        if seeds is not None:
            exp = apply_overrides(exp, seeds=seeds)
        t1 = time.perf_counter()
        cb = (lambda done, total, row, n=n: print(f"\r{n}: {done}/{total} episodes", end="", flush=True)) if progress else None
        run_sweep(exp, out / n, workers=workers, progress=cb)
        if progress:
            print(f"  ({time.perf_counter() - t1:.0f} s)")
    all_dir = merge(out, names)
    table = compare(out)
    (out / "comparison.json").write_text(json.dumps(table, indent=1, default=float))
    from .report.html import build_report

    report = build_report(all_dir, out / "report.html", extra_sections=[
        ("Castillo 2023 side by side", comparison_html(table)),
        ("Literature", literature_html(table, out)),
    ])
    wall = time.perf_counter() - t0
    return {"report": str(report), "comparison": table, "wall_time_s": wall}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m deficit.thesis", description=__doc__)
    ap.add_argument("--out", default="results/thesis")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seeds", type=int, default=None, help="override the experiments' 3 seeds")
    ap.add_argument("--only", nargs="*", help="experiment names (file stems) to run")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    res = reproduce(a.out, a.workers, a.seeds, a.only, progress=not a.json)
    if a.json:
        print(json.dumps(res, indent=1, default=float))
        return
    for e in res["comparison"]:
        print(f"{e['label'][:60]:60s} thesis {_fmt(e['thesis_tolerated']):>5s}/{_fmt(e['thesis_first_failing']):>5s}"
              f"  deficit {_fmt(e.get('ours_tolerated')):>5s}/{_fmt(e.get('ours_first_failing')):>5s}  "
              f"{ {True: 'agree', False: 'DIFFER', None: 'not run'}[e['agree']]}")
    print(f"report: {res['report']}")
    print(f"wall time: {res['wall_time_s'] / 60:.1f} min")


if __name__ == "__main__":
    main()
