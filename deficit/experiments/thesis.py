"""`make reproduce-thesis`, the experiments: every experiment of Castillo 2023 (chapter IV) as a
sweep, and our numbers beside the thesis's.

    python -m deficit.experiments.thesis [--out results/thesis] [--workers 2] [--seeds 3] [--refine 0.05] [--json]

Each experiment of experiments/thesis/*.yaml is swept into OUT/<name>/ (resumable like any sweep;
`--refine STEP` bisects both criteria's thresholds to STEP); their episodes are merged into OUT/all/
and compared with the thesis into OUT/comparison.json: {"experiments": one row per thesis result,
"literature": van der Krogt et al. 2012's sensitivity order, Kendall et al. 2013, Fosang & Baker
2006's strength-to-demand ratios}. The ratios need one healthy episode per motion
(deficit.experiments.demand), stored in OUT/demand.json and reused while the episodes and model files are
the same. Agreement with the thesis is judged on the thesis's 20 % grid; refined thresholds are shown
beside it. The page (OUT/report.html: the side-by-side table, the literature checks, then the report
of OUT/all) is the report's: `python -m deficit.report.thesis --out OUT` (make reproduce-thesis runs
both). Differences are reported, never tuned away.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

EXPERIMENT_DIR = Path(__file__).resolve().parents[2] / "experiments" / "thesis"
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


def tolerance(rows, success_key: str = "success") -> tuple[float, float, dict]:
    """(tolerated level, first failing level, {level: (successes, seeds, mean frames)}) of one target.

    The sweep's rule (deficit.experiments.tolerance.tolerance_walk): episodes that ended in error:* have no
    outcome, so a level with one is undecided (it stops the walk) unless another seed failed."""
    from deficit.experiments.tolerance import is_error_reason, tolerance_walk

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


def fmt_level(x) -> str:
    from deficit.experiments.tolerance import level_percent

    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "none"
    return level_percent(x)


def _nan_none(v):
    return None if v is None or (isinstance(v, float) and math.isnan(v)) else float(v)


def grid_levels(experiment: str) -> set[float]:
    """The levels experiments/thesis/<experiment>.yaml plans (the thesis's 20 % steps): the grid on which
    agreement with the thesis is judged (levels --refine added lie between them)."""
    from deficit.experiments.config import load_experiment

    exp = load_experiment(EXPERIMENT_DIR / f"{experiment}.yaml")
    levels = set(exp.levels)
    for m in exp.motions:
        levels |= set(m.levels or [])
    return {round(float(L), 6) for L in levels}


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


def capacity_row(results_dir: Path, target: str | None, grid: set[float] | None = None) -> dict | None:
    """The capacity criterion's thresholds of one experiment from its capacity.csv, at the reserve
    tolerance of its tolerance.csv (None when the sweep measured no capacity: older results, or
    --criterion survival): on the `grid` levels (default every planned level: the thesis comparison),
    and, when the sweep's --refine bisected it (rows at other levels), refined over every level."""
    import pandas as pd

    from deficit.experiments.capacity import DEFAULT_RESERVE_TOLERANCE
    from deficit.experiments.tolerance import capacity_tolerance_table

    p, tp = results_dir / "capacity.csv", results_dir / "tolerance.csv"
    if not p.exists():
        return None
    cap = pd.read_csv(p, keep_default_na=False, na_values=["", "NaN", "nan"])
    for col in ("error", "worst_action", "worst_dof"):
        if col in cap.columns:
            cap[col] = cap[col].astype(object).fillna("").astype(str)
    if target:
        cap = cap[cap["target"] == target]
    if not len(cap):
        return None
    rt = DEFAULT_RESERVE_TOLERANCE
    if tp.exists():
        tol_csv = pd.read_csv(tp)
        if "reserve_tolerance" in tol_csv.columns and tol_csv["reserve_tolerance"].notna().any():
            rt = float(tol_csv["reserve_tolerance"].dropna().iloc[0])
    on_grid = cap if grid is None else cap[cap["level"].round(6).isin(grid)]
    if not len(on_grid):
        return None
    refined = "refined" in cap.columns and cap["refined"].astype(str).str.lower().eq("true").any()
    g = capacity_tolerance_table(on_grid, rt).iloc[0]
    worst = g.get("worst_action_capacity")
    out = {"ours_capacity_tolerated": _nan_none(g["tolerated_level_capacity"]),
           "ours_capacity_first_failing": _nan_none(g["first_failing_level_capacity"]),
           "capacity_worst_action": worst if isinstance(worst, str) else "",
           "reserve_tolerance": rt,
           "capacity_reserve_rms": {f"{float(L):g}": _nan_none(v) for L, v in
                                    on_grid.sort_values("level", ascending=False)[["level", "reserve_rms"]].values}}
    if refined or (grid is not None and len(on_grid) < len(cap)):
        r = capacity_tolerance_table(cap, rt).iloc[0]
        w = r.get("worst_action_capacity")
        out.update(ours_capacity_refined_tolerated=_nan_none(r["tolerated_level_capacity"]),
                   ours_capacity_refined_first_failing=_nan_none(r["first_failing_level_capacity"]),
                   capacity_refined_worst_action=w if isinstance(w, str) else "")
    return out


def compare(out: Path, clip: dict | None = None) -> list[dict]:
    """One dict per thesis row: the thesis's numbers and ours (survival, and the capacity criterion
    when the sweep measured it: ours_capacity_tolerated / ours_capacity_first_failing; on the clip
    itself at calibration 1 from `clip` (thesis_clip_capacity's result; default: OUT/clip_capacity.json
    when present, never recomputed here): ours_clip_tolerated / ours_clip_first_failing)."""
    from deficit.experiments.capacity import action_label

    if clip is None:
        clip = load_clip_capacity(out)
    table = []
    for t in THESIS:
        exp, _, target = t.experiment.partition(":")
        all_rows = load_rows(out / exp)
        if target:
            all_rows = [r for r in all_rows if r["target"] == target]
        grid = grid_levels(exp)
        rows = [r for r in all_rows if round(float(r["level"]), 6) in grid]  # the thesis's 20 % steps
        entry = {"experiment": t.experiment, "label": t.label, "section": t.section,
                 "thesis_tolerated": t.tolerated, "thesis_first_failing": t.first_failing,
                 "thesis_frames": t.frames_alive, "episodes": len(all_rows)}
        if rows:
            tol, fail, stats = tolerance(rows)
            entry.update(ours_tolerated=tol, ours_first_failing=fail,
                         ours_frames={f"{L:g}": s[2] for L, s in stats.items()},
                         ours_successes={f"{L:g}": f"{s[0]}/{s[1]}" for L, s in stats.items()},
                         clip_frames=int(rows[0]["clip_frames"]))
            if len(all_rows) > len(rows):  # --refine bisected survival: the thresholds over every level
                rtol, rfail, rstats = tolerance(all_rows)
                entry.update(ours_refined_tolerated=rtol, ours_refined_first_failing=rfail,
                             ours_refined_successes={f"{L:g}": f"{s[0]}/{s[1]}" for L, s in rstats.items()
                                                     if round(L, 6) not in grid})
            if exp.startswith("balance"):
                for r in rows:
                    r["alive65"] = r["survived_frames"] >= BALANCE_ALIVE_FRAMES
                tol65, fail65, _ = tolerance(rows, "alive65")
                entry.update(ours_tolerated_65=tol65, ours_first_failing_65=fail65)
            entry["agree"] = _same(tol, t.tolerated) and _same(fail, t.first_failing)
        else:
            entry.update(ours_tolerated=None, ours_first_failing=None, agree=None)
        cap = capacity_row(out / exp, target or None, grid)
        if cap is not None:
            entry.update(cap)
            entry["capacity_agree"] = (_same(cap["ours_capacity_tolerated"], t.tolerated)
                                       and _same(cap["ours_capacity_first_failing"], t.first_failing))
        c = (clip or {}).get(t.experiment)
        if c is not None:
            entry.update(ours_clip_tolerated=_nan_none(c["capacity_threshold"]),
                         ours_clip_first_failing=_nan_none(c["first_failing_level"]),
                         clip_worst_action=action_label(next((x["worst_excess_action"] for x in c["levels"]
                                                              if not x["reproducible"]), "")),
                         clip_excess_rms={f"{x['level']:g}": x["excess_rms"] for x in c["levels"]})
            entry["clip_agree"] = (_same(entry["ours_clip_tolerated"], t.tolerated)
                                   and _same(entry["ours_clip_first_failing"], t.first_failing))
        table.append(entry)
    return table


# --------------------------------------------------------------------------------------------
# The literature checks (comparison.json "literature"; the page renders them, deficit.report.thesis)

DEMAND_FILE = "demand.json"  # OUT/demand.json: the strength-to-demand table (healthy episodes, reused)
DEMAND_VERSION = 2
DEMAND_MOTIONS = ("walk", "balance", "jumping_jack")


def _sensitivity(e: dict, criterion: str) -> tuple[float | None, str]:
    """(the level a van der Krogt ranking uses, why) for one walk row: the refined tolerated level when
    --refine bisected it, else the grid's; None (not ranked) when not run, or when the motion already
    fails at 100 % (a NaN tolerated level: "fails at full strength", never ranked as most robust)."""
    pre = "ours_" if criterion == "survival" else "ours_capacity_"
    if criterion == "survival" and e.get("agree") is None:
        return None, "not run"
    if criterion == "capacity" and f"{pre}tolerated" not in e:
        return None, "not measured"
    v = e.get(f"{pre}refined_tolerated", e.get(f"{pre}tolerated"))
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return None, "fails at full strength"
    return float(v), ""


def van_der_krogt(table: list[dict]) -> dict:
    """Walking against van der Krogt, Delp & Schwartz 2012 (Gait & Posture 36:113): gait most sensitive
    to weakness of the plantar flexors and hip abductors (and hip flexors, not a thesis group), most
    robust to hip and knee extensor weakness. Per criterion: each group's tolerated level (higher = more
    sensitive; refined when available), and whether every sensitive group's is >= every robust group's
    (`consistent`, over the groups ranked; None when no group of one side is)."""
    by = {e["experiment"]: e for e in table}
    groups = VDK_SENSITIVE + VDK_ROBUST + ["tibialis_anterior"]
    out = {"citation": "van der Krogt MM, Delp SL, Schwartz MH (2012). How robust is human gait to muscle "
                       "weakness? Gait & Posture 36(1):113-119",
           "sensitive": list(VDK_SENSITIVE), "robust": list(VDK_ROBUST)}
    for crit in ("survival", "capacity"):
        levels, why = {}, {}
        for g in groups:
            v, reason = _sensitivity(by.get(f"walk_each:{g}", {}), crit)
            levels[g] = v
            if reason:
                why[g] = reason
        if crit == "capacity" and all(w == "not measured" for w in why.values()) and len(why) == len(groups):
            continue
        sens = [levels[g] for g in VDK_SENSITIVE if levels[g] is not None]
        rob = [levels[g] for g in VDK_ROBUST if levels[g] is not None]
        consistent = bool(min(sens) >= max(rob)) if sens and rob else None  # over the groups ranked
        out[crit] = {"tolerated": levels, "not_ranked": why, "consistent": consistent,
                     "order": sorted((g for g in groups if levels[g] is not None), key=lambda g: -levels[g])}
    return out


def kendall(out: Path) -> dict | None:
    """Single-leg balance against Kendall et al. 2013 (Clin J Sport Med 23:45): a nerve block cutting hip
    abductor strength by 52 % did not change single-leg-stance pelvic drop in 8 of 9 men. Ours: the
    stance-side gluteus medius alone (balance_hip_abductors), at the level closest to 48 %."""
    rows = load_rows(out / "balance_hip_abductors")
    if not rows:
        return None
    t, f, stats = tolerance(rows)
    near = min(stats, key=lambda L: abs(L - 0.48))
    k, n, _ = stats[near]
    return {"tolerated": _nan_none(t), "first_failing": _nan_none(f), "level": near, "successes": k, "seeds": n,
            "consistent": bool(n and k == n)}


def demand_configs(names: list[str], seeds: int | None = None, character=None) -> tuple[list, dict]:
    """(the healthy episode of each motion the experiments `names` sweep: the first experiment of that
    motion, its lowest seed, exactly the capacity criterion's healthy episode; the files they read
    (provenance.files_hashes), for the cache key)."""
    from deficit.experiments.capacity import healthy_config
    from deficit.experiments.config import apply_overrides, load_experiment
    from deficit.experiments.plan import expand, load_character
    from deficit.experiments.provenance import files_hashes

    configs, files = {}, {}
    for n in names:
        exp = load_experiment(EXPERIMENT_DIR / f"{n}.yaml")
        if seeds is not None:
            exp = apply_overrides(exp, seeds=seeds)
        motions = [m.motion for m in exp.motions]
        if all(m in configs or m not in DEMAND_MOTIONS for m in motions):
            continue
        character = character or load_character(exp.model)
        plan = expand(exp, character)
        for c in plan.configs:
            if c.motion in DEMAND_MOTIONS and c.motion not in configs:
                first = min((x for x in plan.configs if x.motion == c.motion), key=lambda x: int(x.seed))
                configs[c.motion] = healthy_config(first)
        for k, v in files_hashes(plan, character).items():
            files.setdefault(k, {}).update(v)
    ordered = [configs[m] for m in DEMAND_MOTIONS if m in configs]
    return ordered, files


def thesis_demand(out: Path, names: list[str], seeds: int | None = None, demand_fn=None, character=None) -> dict | None:
    """Fosang & Baker 2006's strength-to-demand ratios for the motions swept (deficit.experiments.demand): one
    healthy episode per motion, stored in OUT/demand.json and reused while the episodes (ids) and the
    files they read are unchanged. None when no experiment sweeps walk, balance or jumping jacks."""
    from deficit.experiments.fileio import atomic_write_json, read_json
    from deficit.experiments.demand import CLIP_SUFFIX, clip_demand_entry, healthy_demand, strength_to_demand, walk_agreement

    configs, files = demand_configs(names, seeds, character)
    if not configs:
        return None
    key = {"version": DEMAND_VERSION, "episode_ids": [c.episode_id() for c in configs], "files": files}
    path = Path(out) / DEMAND_FILE
    cached = read_json(path) if path.is_file() else None
    if isinstance(cached, dict) and cached.get("key") == key:
        return cached
    if character is None:
        from deficit.experiments.plan import load_character

        character = load_character(configs[0].model)
    demands = [(demand_fn or healthy_demand)(c) for c in configs]
    if demand_fn is None:  # the clips' own demand beside each episode's (deficit motion demand)
        demands += [clip_demand_entry(c.motion, character) for c in configs]
    table = strength_to_demand(character, demands)
    if any(c.motion == "walk" for c in configs) and table["actions"]:
        table["fosang_baker_agreement"] = walk_agreement(table)
        if "walk" + CLIP_SUFFIX in table["motions"]:
            table["fosang_baker_agreement_clip"] = walk_agreement(table, motion="walk" + CLIP_SUFFIX)
    table["key"] = key
    atomic_write_json(path, table)
    return table


SHARED_EPISODES_DIR = "shared_episodes"  # OUT/shared_episodes/: results by what they simulate (sharing)
CLIP_CAPACITY_FILE = "clip_capacity.json"  # OUT/clip_capacity.json: the capacity criterion on the clips
CLIP_CAPACITY_VERSION = 1


_CLIP_HEALTHY: dict = {}  # (model, motion) -> the clip's healthy motion at calibration 1, in a clip-job worker


def _clip_job(model: str, motion: str, target: str, side: str, levels: list, muscles: list, character=None,
              cache: dict | None = None) -> dict:
    """One (motion, target, side) of `thesis_clip_capacity`, in this process or a worker. `cache`: the
    clip's healthy motion by (model, motion); default the worker process's own (_CLIP_HEALTHY)."""
    from deficit.experiments.clip_capacity import clip_capacity, clip_motion
    from deficit.experiments.plan import load_character

    cache = _CLIP_HEALTHY if cache is None else cache
    character = character or load_character(model)
    if (model, motion) not in cache:
        cache.clear()  # one clip's inverse dynamics in memory at a time (jobs come by clip)
        cache[model, motion] = clip_motion(motion, character, calibration=1.0)
    healthy = cache[model, motion]
    return clip_capacity(motion, character, target, side, levels, 1.0, healthy=healthy, muscles=muscles)


def thesis_clip_capacity(out: Path, names: list[str], character=None, workers: int = 1) -> dict:
    """The capacity criterion on each experiment's clip itself at human strength (calibration 1;
    deficit.experiments.clip_capacity, `deficit motion capacity`): {"exp" or "exp:target": clip_capacity's
    result} for every (motion, target, side) the experiments sweep, on their planned levels. No controller
    and no episode: the yardstick the survival and episode-capacity columns are read against. Stored in
    OUT/clip_capacity.json and reused while the plans and the files they read are unchanged. With
    `workers` > 1 the jobs run in that many processes (each job is deterministic: the same numbers)."""
    from deficit.experiments.capacity import capacity_jobs
    from deficit.experiments.config import load_experiment
    from deficit.experiments.fileio import atomic_write_json, read_json
    from deficit.experiments.plan import expand, load_character
    from deficit.experiments.provenance import files_hashes

    jobs, files = [], {}
    for n in names:
        exp = load_experiment(EXPERIMENT_DIR / f"{n}.yaml")
        character = character or load_character(exp.model)
        plan = expand(exp, character)
        for k, v in files_hashes(plan, character).items():
            files.setdefault(k, {}).update(v)
        js = capacity_jobs(plan.configs)
        jobs += [(n if len(js) == 1 else f"{n}:{j.target}", j, exp.model) for j in js]
    key = {"version": CLIP_CAPACITY_VERSION, "files": files,
           "jobs": [[k, j.motion, j.target, j.side, list(j.muscles), list(j.levels)] for k, j, _m in jobs]}
    path = Path(out) / CLIP_CAPACITY_FILE
    cached = read_json(path) if path.is_file() else None
    if isinstance(cached, dict) and cached.get("key") == key:
        return cached["results"]
    args = [(m, j.motion, j.target, j.side, list(j.levels), list(j.muscles)) for _k, j, m in jobs]
    if workers > 1 and len(jobs) > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        from deficit.experiments.executors import single_thread_env

        with single_thread_env(), ProcessPoolExecutor(max_workers=min(workers, len(jobs)),
                                                      mp_context=mp.get_context("spawn")) as pool:
            outs = list(pool.map(_clip_job, *zip(*args)))
    else:
        local: dict = {}
        outs = [_clip_job(*a, character=character, cache=local) for a in args]
    results = {k: r for (k, _j, _m), r in zip(jobs, outs)}
    atomic_write_json(path, {"key": key, "results": results})
    return results


def load_clip_capacity(out: Path) -> dict | None:
    """The stored capacity criterion on the clips (OUT/clip_capacity.json), or None."""
    from deficit.experiments.fileio import read_json

    path = Path(out) / CLIP_CAPACITY_FILE
    data = read_json(path) if path.is_file() else None
    return data.get("results") if isinstance(data, dict) else None


def load_demand(out: Path) -> dict | None:
    from deficit.experiments.fileio import read_json

    path = Path(out) / DEMAND_FILE
    d = read_json(path) if path.is_file() else None
    return d if isinstance(d, dict) else None


def literature(out: Path, table: list[dict], demand: dict | None = None) -> dict:
    """comparison.json's "literature": van der Krogt 2012 (both criteria), Kendall 2013, Fosang & Baker
    2006 (the strength-to-demand table of OUT/demand.json; None when not computed)."""
    return {"van_der_krogt_2012": van_der_krogt(table), "kendall_2013": kendall(Path(out)),
            "fosang_baker_2006": demand if demand is not None else load_demand(Path(out))}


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
    caps = [pd.read_csv(out / n / "capacity.csv") for n in names if (out / n / "capacity.csv").is_file()]
    if caps:  # the capacity criterion's rows, for the report's capacity columns
        pd.concat(caps, ignore_index=True).to_csv(dest / "capacity.csv", index=False)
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
              only: list[str] | None = None, progress: bool = True, refine: float | None = None,
              demand_fn=None, clip_fn=None) -> dict:
    """Sweep every thesis experiment (both criteria; `refine`: bisect both to that level step), merge,
    compare; `demand_fn` (an EpisodeConfig -> deficit.experiments.demand.healthy_demand-like dict) replaces
    the healthy episodes of the strength-to-demand table, `clip_fn` (out, names -> thesis_clip_capacity-like
    dict) the capacity criterion on the clips (tests)."""
    from deficit.experiments.config import apply_overrides, load_experiment
    from deficit.experiments.executors import DEFAULT_EPISODE_FN, LocalWorkers
    from deficit.experiments.sweep import run_sweep

    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = sorted(p.stem for p in EXPERIMENT_DIR.glob("*.yaml"))
    if only:
        names = [n for n in names if n in only]
    with LocalWorkers(DEFAULT_EPISODE_FN) as pool:  # one set of worker processes for every sweep
        for n in names:
            exp = load_experiment(EXPERIMENT_DIR / f"{n}.yaml")
            if seeds is not None:
                exp = apply_overrides(exp, seeds=seeds)
            if refine is not None:
                exp = apply_overrides(exp, refine=refine)
            t1 = time.perf_counter()
            cb = (lambda done, total, row, n=n: print(f"\r{n}: {done}/{total} episodes", end="", flush=True)) if progress else None
            # the experiments of a clip share its healthy episodes: simulated once per seed (sharing)
            run_sweep(exp, out / n, workers=workers, progress=cb, episode_cache=out / SHARED_EPISODES_DIR,
                      pool=pool)
            if progress:
                print(f"  ({time.perf_counter() - t1:.0f} s)")
    t1 = time.perf_counter()
    demand = thesis_demand(out, names, seeds, demand_fn)
    t_demand = time.perf_counter() - t1
    if progress:
        print(f"strength-to-demand (healthy episodes): {t_demand:.0f} s")
    t1 = time.perf_counter()
    clip = clip_fn(out, names) if clip_fn else thesis_clip_capacity(out, names, workers=workers)
    if progress:
        print(f"capacity criterion on the clips (calibration 1): {time.perf_counter() - t1:.0f} s")
    all_dir = merge(out, names)
    table = compare(out, clip)
    lit = literature(out, table, demand)
    (out / "comparison.json").write_text(json.dumps({"experiments": table, "literature": lit}, indent=1,
                                                    default=float))
    wall = time.perf_counter() - t0
    return {"results": str(all_dir), "comparison": table, "literature": lit, "wall_time_s": wall,
            "demand_wall_s": t_demand}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m deficit.experiments.thesis", description=__doc__)
    ap.add_argument("--out", default="results/thesis")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seeds", type=int, default=None, help="override the experiments' 3 seeds")
    ap.add_argument("--only", nargs="*", help="experiment names (file stems) to run")
    ap.add_argument("--refine", type=float, default=None,
                    help="bisect both criteria's thresholds to this level step (e.g. 0.05)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    res = reproduce(a.out, a.workers, a.seeds, a.only, progress=not a.json, refine=a.refine)
    if a.json:
        print(json.dumps(res, indent=1, default=float))
        return
    for e in res["comparison"]:
        print(f"{e['label'][:60]:60s} thesis {fmt_level(e['thesis_tolerated']):>5s}/{fmt_level(e['thesis_first_failing']):>5s}"
              f"  deficit {fmt_level(e.get('ours_tolerated')):>5s}/{fmt_level(e.get('ours_first_failing')):>5s}  "
              f"{ {True: 'agree', False: 'DIFFER', None: 'not run'}[e['agree']]}"
              + (f"  capacity {fmt_level(e['ours_capacity_tolerated']):>5s}/"
                 f"{fmt_level(e['ours_capacity_first_failing']):>5s}" if "ours_capacity_tolerated" in e else "")
              + (f"  refined {fmt_level(e['ours_refined_tolerated'])}/{fmt_level(e['ours_refined_first_failing'])}"
                 if "ours_refined_tolerated" in e else "")
              + (f"  capacity refined {fmt_level(e['ours_capacity_refined_tolerated'])}/"
                 f"{fmt_level(e['ours_capacity_refined_first_failing'])}" if "ours_capacity_refined_tolerated" in e
                 else "")
              + (f"  clip (cal. 1) {fmt_level(e['ours_clip_tolerated']):>5s}/{fmt_level(e['ours_clip_first_failing']):>5s}"
                 if "ours_clip_tolerated" in e else ""))
    fb = (res.get("literature") or {}).get("fosang_baker_2006")
    if fb and fb.get("actions"):
        m = "walk" if "walk" in fb["motions"] else fb["motions"][0]
        print(f"strength-to-demand (Fosang & Baker 2006): {Path(a.out) / DEMAND_FILE}; {m} ratio at calibration "
              f"{fb['calibration']:g} per action: " + ", ".join(f"{r['action']} {r['ratio'][m]:.1f}"
                                                          for r in fb["actions"] if (r["ratio"].get(m) or 0) > 0))
    print(f"merged results: {res['results']}; the page: python -m deficit.report.thesis --out {a.out}")
    print(f"wall time: {res['wall_time_s'] / 60:.1f} min")


if __name__ == "__main__":
    main()
