"""OpenSim's Static Optimization as an external check of the capacity criterion (issue 14 §4;
`deficit validate capacity`).

On the scaled Rajagopal model and the trial's IK (6 Hz low-pass) with the measured ground forces
as external loads (the pipeline's grf.xml), AnalyzeTool runs StaticOptimization (activation
exponent 2, muscle force-length-velocity physiology, equilibrium of the muscles solved) over the
right gait cycle, once at full strength and with a group's max isometric force (both sides) scaled
to each level. The model gets

    reserves   CoordinateActuators of optimal force 1 N·m on hip flexion, adduction, rotation,
               knee and ankle, right and left (RESERVE_COORDINATES): what the muscles cannot give
    residuals  CoordinateActuators on the six pelvis coordinates (optimal force 100): muscles act
               inside the body and cannot hold the pelvis; they are not part of the criterion

Criterion (THRESHOLD): a level "needs reserves" when, for any reserve coordinate, the reserve
moment's RMS over the cycle exceeds 5 % of that coordinate's healthy peak joint moment (max |ID
moment| over the same cycle). The group's threshold is the first level (100 % then 80, 60, 40, 20)
that needs reserves; lower levels are not run after it (the answer is known).

Time step: SO over the cycle at the IK's 100 Hz takes ~31 s a run on this machine; 25 runs would be
13 minutes, so every STEP_INTERVAL-th frame is solved (4: 25 Hz, ~29 frames). Results are cached
per run under <pipeline cache>/so/<key>/ (key: inputs, settings, group, level).
"""
from __future__ import annotations

import hashlib
import json
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from . import reference_dir, require_opensim

SO_VERSION = "1"
THRESHOLD = 0.05
LEVELS = (0.8, 0.6, 0.4, 0.2)
STEP_INTERVAL = 4
RESERVE_COORDINATES = tuple(f"{c}_{s}" for c in ("hip_flexion", "hip_adduction", "hip_rotation", "knee_angle",
                                                  "ankle_angle") for s in ("r", "l"))
PELVIS = ("pelvis_tilt", "pelvis_list", "pelvis_rotation", "pelvis_tx", "pelvis_ty", "pelvis_tz")
# the thesis's walking groups -> Rajagopal muscles (each on both sides)
GROUPS = {
    "gluteus_medius": ("glmed1", "glmed2", "glmed3"),
    "plantar_flexors": ("soleus", "gasmed", "gaslat"),
    "hip_flexors": ("iliacus", "psoas"),
    "hamstrings": ("bflh", "bfsh", "semimem", "semiten"),
    "quadriceps": ("vasint", "vaslat", "vasmed", "recfem"),
    "gluteus_maximus": ("glmax1", "glmax2", "glmax3"),
}
# the same groups in the humanoid's muscle file (deficit's capacity criterion, issue 17 §1)
DEFICIT_GROUPS = {"gluteus_medius": "gluteus_medius", "plantar_flexors": "plantar_flexors",
                  "hip_flexors": "iliopsoas", "hamstrings": "hamstrings_all", "quadriceps": "quadriceps",
                  "gluteus_maximus": "gluteus_maximus"}
DEFICIT_WALK_S = 6.33  # the thesis reproduction's walk (5 gait cycles of the built-in clip)


def deficit_thresholds(groups, levels=LEVELS, seed: int = 0, duration_s: float = DEFICIT_WALK_S) -> dict:
    """deficit's capacity criterion on its healthy built-in walk, per group (both sides): the first level
    whose worst action's reserve RMS exceeds THRESHOLD of that action's healthy peak moment (the same
    rule as OpenSim's column; `deficit sweep --criterion capacity` reports the last reproducible level)."""
    from deficit.experiments.capacity import level_reserve, record_healthy, scale_vector
    from deficit.model import load_character
    from deficit.sim.records import EpisodeConfig

    character = load_character("humanoid")
    healthy = record_healthy(EpisodeConfig(motion="walk", seed=seed, duration_s=duration_s))
    out = {}
    for g in groups:
        muscles = character.resolve(DEFICIT_GROUPS[g], "both")
        first, tried = None, []
        for lv in levels:
            r = level_reserve(healthy, lv, scale_vector(character.muscle_names, muscles, lv))
            tried.append({"level": lv, "reserve_rms": r.reserve_rms, "worst_action": r.worst_action})
            if r.reserve_rms > THRESHOLD:
                first = lv
                break
        out[g] = {"group": DEFICIT_GROUPS[g], "threshold": first, "levels": tried}
    return {"walk_s": duration_s, "seed": seed, "groups": out}


def _write_loads(src: Path, dst: Path, grf_mot: Path, ik_mot: Path) -> Path:
    from .pipeline import _rel

    root = ET.parse(src).getroot()
    el = root.find("ExternalLoads")
    el.find("datafile").text = _rel(grf_mot, dst.parent)
    el.find("external_loads_model_kinematics_file").text = _rel(ik_mot, dst.parent)
    ET.ElementTree(root).write(dst, encoding="UTF-8", xml_declaration=True)
    return dst


def so_model(osim, scaled: Path, group: str | None, level: float, out: Path) -> Path:
    """The scaled model with reserves and pelvis residuals, `group`'s f0 times `level`."""
    m = osim.Model(str(scaled))
    for c in RESERVE_COORDINATES:
        a = osim.CoordinateActuator(c)
        a.setName(f"reserve_{c}")
        a.setOptimalForce(1.0)
        a.setMinControl(-1e4)
        a.setMaxControl(1e4)
        m.addForce(a)
    for c in PELVIS:
        a = osim.CoordinateActuator(c)
        a.setName(f"residual_{c}")
        a.setOptimalForce(100.0)
        a.setMinControl(-1e4)
        a.setMaxControl(1e4)
        m.addForce(a)
    if group is not None:
        ms = m.getMuscles()
        for base in GROUPS[group]:
            for s in ("r", "l"):
                mu = ms.get(f"{base}_{s}")
                mu.setMaxIsometricForce(mu.getMaxIsometricForce() * float(level))
    m.finalizeConnections()
    m.printToXML(str(out))
    return out


def run_so(res, ref: Path, cycle: tuple[float, float], group: str | None, level: float,
           step: int = STEP_INTERVAL) -> tuple[Path, dict]:
    """One StaticOptimization run (cached); returns (force .sto, info)."""
    from .pipeline import _rel, staged_dir

    tag = "healthy" if group is None else f"{group}_{round(100 * level)}"
    h = hashlib.sha256(json.dumps([SO_VERSION, res.info.get("hash"), [round(c, 4) for c in cycle], group,
                                   round(level, 6), step, THRESHOLD]).encode()).hexdigest()[:12]
    out = res.dir / "so" / f"{tag}_{h}"
    force = out / "so_StaticOptimization_force.sto"
    if (out / "done.json").is_file() and force.is_file():
        return force, json.loads((out / "done.json").read_text()) | {"cached": True}
    osim = require_opensim()
    t = time.perf_counter()
    with staged_dir(out, tag) as work:
        so_model(osim, res.scaled_model, group, level, work / "model.osim")
        _write_loads(res.dir / "grf.xml", work / "grf.xml", ref / "walk" / "grf_walk.mot", res.ik_mot)
        tool = osim.AnalyzeTool()
        tool.setName("so")
        tool.setModelFilename("model.osim")
        tool.setCoordinatesFileName(_rel(res.ik_mot, work))
        tool.setLowpassCutoffFrequency(6.0)
        tool.setExternalLoadsFileName("grf.xml")
        tool.setInitialTime(cycle[0])
        tool.setFinalTime(cycle[1])
        tool.setResultsDir(".")
        tool.setSolveForEquilibrium(True)
        so = osim.StaticOptimization()
        so.setStartTime(cycle[0])
        so.setEndTime(cycle[1])
        so.setStepInterval(int(step))
        so.setUseMusclePhysiology(True)
        so.setActivationExponent(2.0)
        so.setConvergenceCriterion(1e-4)
        so.setMaxIterations(200)
        tool.getAnalysisSet().cloneAndAppend(so)
        tool.printToXML("so_setup.xml")
        osim.AnalyzeTool("so_setup.xml").run()
        if not (work / force.name).is_file():
            raise RuntimeError(f"OpenSim's StaticOptimization wrote no {force.name} (log: {work / 'opensim.log'})")
        info = {"group": group, "level": level, "step_interval": step, "seconds": round(time.perf_counter() - t, 2)}
        (work / "done.json").write_text(json.dumps(info))
        (work / "model.osim").unlink(missing_ok=True)  # 1 MB each; rebuilt from the scaled model on demand
    return force, info | {"cached": False}


def reserve_ratios(force_sto: Path, peaks_nm: dict[str, float]) -> dict[str, dict]:
    from .motfile import read_mot

    f = read_mot(force_sto)
    out = {}
    for c in RESERVE_COORDINATES:
        r = f.col(f"reserve_{c}")
        rms = float(np.sqrt(np.mean(r ** 2)))
        out[c] = {"rms_nm": rms, "max_abs_nm": float(np.abs(r).max()), "peak_moment_nm": peaks_nm[c],
                  "ratio": rms / peaks_nm[c]}
    return out


def clip_thresholds(groups, levels=LEVELS) -> dict:
    """deficit's capacity criterion on its built-in walk *clip* at human strength (calibration 1;
    deficit.experiments.clip_capacity, `deficit motion capacity`): the first level whose reserve grows
    past THRESHOLD of a DoF's peak demand, per group (both sides). Kinematics-based like OpenSim's
    column, so no controller enters either."""
    from deficit.experiments.clip_capacity import clip_capacity, clip_motion
    from deficit.model import load_character

    character = load_character("humanoid")
    healthy = clip_motion("walk", character, calibration=1.0)
    out = {}
    for g in groups:
        r = clip_capacity("walk", character, DEFICIT_GROUPS[g], "both", [1.0, *levels], 1.0, THRESHOLD, healthy)
        first = r["first_failing_level"]
        out[g] = {"group": DEFICIT_GROUPS[g], "threshold": None if first != first else first,
                  "levels": [{"level": x["level"], "excess_rms": x["excess_rms"], "worst_action": x["worst_excess_action"]}
                             for x in r["levels"]]}
    return {"calibration": 1.0, "healthy_reserve_rms": r["healthy_reserve_rms"] if groups else 0.0, "groups": out}


def _within_one_step(a, b, levels) -> bool:
    """Thresholds (first failing level, None = none down to the lowest) at most one step apart (the one
    rule: deficit.experiments.tolerance.within_one_step, on the grid 1.0, *levels)."""
    from deficit.experiments.tolerance import within_one_step

    nan = float("nan")
    return within_one_step(nan if a is None else a, nan if b is None else b, [1.0, *levels])


def capacity_report(ref=None, cache=None, levels=LEVELS, groups=None, step: int = STEP_INTERVAL,
                    progress=None, with_deficit: bool = True) -> dict:
    from .gait import detect_cycles
    from .motfile import read_mot
    from .pipeline import run_pipeline

    t_start = time.perf_counter()
    ref = reference_dir(ref)
    res = run_pipeline(ref, cache)
    idt = read_mot(res.id_sto)
    grf = read_mot(ref / "walk" / "grf_walk.mot")
    cyc = detect_cycles(grf, "r", within_s=(float(idt.time[0]), float(idt.time[-1])))[0]
    cycle = (cyc.heel_strike_s, cyc.next_heel_strike_s)
    k = (idt.time >= cycle[0] - 1e-9) & (idt.time <= cycle[1] + 1e-9)
    peaks = {c: float(np.abs(idt.col(f"{c}_moment")[k]).max()) for c in RESERVE_COORDINATES}
    runs = []

    def one(group, level):
        force, info = run_so(res, ref, cycle, group, level, step)
        rr = reserve_ratios(force, peaks)
        worst = max(rr, key=lambda c: rr[c]["ratio"])
        row = {"group": group, "level": level, "seconds": info["seconds"], "cached": info["cached"],
               "max_ratio": rr[worst]["ratio"], "worst_coordinate": worst,
               "needs_reserves": rr[worst]["ratio"] > THRESHOLD, "reserves": rr}
        runs.append(row)
        if progress:
            progress(row)
        return row

    healthy = one(None, 1.0)
    table = {}
    for g in (groups or list(GROUPS)):
        first = 1.0 if healthy["needs_reserves"] else None
        tried = []
        if first is None:
            for lv in levels:
                row = one(g, lv)
                tried.append({"level": lv, "max_ratio": row["max_ratio"], "worst_coordinate": row["worst_coordinate"]})
                if row["needs_reserves"]:
                    first = lv
                    break
        table[g] = {"muscles": [f"{b}_{s}" for b in GROUPS[g] for s in ("r", "l")],
                    "opensim_so_threshold": first, "levels": tried}
    deficit = deficit_thresholds(list(table), levels) if with_deficit else None
    clip = clip_thresholds(list(table), levels) if with_deficit else None
    for g, v in table.items():
        v["clip_threshold"] = clip["groups"][g]["threshold"] if clip else None
        v["clip_levels"] = clip["groups"][g]["levels"] if clip else []
        v["clip_agrees_within_one_step"] = (None if not clip else
                                            _within_one_step(v["opensim_so_threshold"], v["clip_threshold"], levels))
        v["deficit_threshold"] = deficit["groups"][g]["threshold"] if deficit else None
        v["deficit_levels"] = deficit["groups"][g]["levels"] if deficit else []
        v["agree_within_one_step"] = (None if not deficit else
                                      _within_one_step(v["opensim_so_threshold"], v["deficit_threshold"], levels))
    return {
        "criterion": f"reserve moment RMS over the right gait cycle > {100 * THRESHOLD:g} % of the coordinate's "
                     "healthy peak |ID moment| (any of hip flexion/adduction/rotation, knee, ankle, right or left)",
        "cycle_s": list(cycle), "step_interval": step,
        "time_step_s": round(step * float(np.median(np.diff(read_mot(res.ik_mot).time))), 4),
        "peak_moments_nm": peaks, "healthy": healthy, "groups": table, "runs": runs,
        "deficit_criterion": None if not deficit else
        f"deficit's capacity criterion (issue 17) on its healthy {deficit['walk_s']:g} s built-in walk (seed "
        f"{deficit['seed']}): first level whose worst action's reserve RMS > {100 * THRESHOLD:g} % of its healthy peak",
        "clip_criterion": None if not clip else
        f"deficit's capacity criterion on the built-in walk clip's own inverse dynamics at calibration 1 "
        f"(deficit motion capacity): first level whose reserve grows by > {100 * THRESHOLD:g} % of a DoF's peak demand "
        f"(at full strength {100 * clip['healthy_reserve_rms']:.0f} % of the ankle's is unmet: the ball-joint ankle)",
        "pipeline_cache": str(res.dir), "seconds": round(time.perf_counter() - t_start, 2),
    }


def format_capacity(r: dict) -> list[str]:
    h = r["healthy"]
    lines = [f"OpenSim Static Optimization over the right cycle {r['cycle_s'][0]:.3f}-{r['cycle_s'][1]:.3f} s, every "
             f"{r['step_interval']}th frame ({r['time_step_s']:g} s); criterion: {r['criterion']}",
             f"healthy: largest reserve RMS {100 * h['max_ratio']:.2f} % of peak ({h['worst_coordinate']})",
             "group              OpenSim SO threshold   reserve RMS / peak per level (worst coordinate)   deficit threshold "
             "(episode)   deficit threshold (clip, calibration 1)"]
    for g, v in r["groups"].items():
        th = v["opensim_so_threshold"]
        th = "none down to 20 %" if th is None else f"{100 * th:.0f} %"
        lv = ", ".join(f"{100 * x['level']:.0f}%: {100 * x['max_ratio']:.1f}% ({x['worst_coordinate']})" for x in v["levels"])
        dt = v["deficit_threshold"]
        dt = "—" if "agree_within_one_step" not in v or v["agree_within_one_step"] is None else \
            ("none down to 20 %" if dt is None else f"{100 * dt:.0f} %") + \
            (" (within one step)" if v["agree_within_one_step"] else " (differs)")
        ct = v.get("clip_threshold")
        ct = "—" if v.get("clip_agrees_within_one_step") is None else \
            ("none down to 20 %" if ct is None else f"{100 * ct:.0f} %") + \
            (" (within one step)" if v["clip_agrees_within_one_step"] else " (differs)")
        lines.append(f"  {g:<17} {th:<20}   {lv}   {dt}   {ct}")
    lines.append(f"({len(r['runs'])} SO runs, {sum(x['seconds'] for x in r['runs'] if not x['cached']):.0f} s computed; "
                 f"{r['seconds']:.0f} s in all)")
    return lines
