"""A synthetic results directory with the sweep's file contract, for tests and report previews.

The numbers are made up but shaped like a real sweep, and the ground truth is known, so tests
can check the report against it:

- walk (periodic, gait cycle `GAIT_CYCLE_S`): gluteus_medius and plantar_flexors tolerate 0.6 and
  fail at 0.4; gluteus_maximus tolerates 0.2; all three together fail at 0.4.
- single_leg_balance (one clip phase): the right-leg group fails at 0.8.
- jumping_jacks (periodic, one phase per rep): shoulder_abductors tolerate 0.2.
- Weakened muscles raise their own activation by 1/sqrt(level); the compensator of each group
  (`COMPENSATORS`) rises by `COMPENSATION_GAIN * (1 - level)` on top of its baseline, exactly,
  in every seed. Each seed has its own baseline offset, so a ranking that does not compare to the
  same seed's level-1.0 episode is off.

Run `python -m deficit.report.synthetic OUT_DIR` to write one and preview `deficit report OUT_DIR`.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

FPS = 30.0  # frames per second of the clips
GAIT_CYCLE_S = 1.2  # s, one walk cycle
LEVELS = (1.0, 0.8, 0.6, 0.4, 0.2)
SEEDS = (0, 1, 2)
COMPENSATION_GAIN = 0.25  # activation rise per unit of strength lost

GROUPS_BASE = {
    "gluteus_medius": ["gluteus_medius_anterior", "gluteus_medius_posterior"],
    "plantar_flexors": ["soleus", "gastrocnemius_medial"],
    "gluteus_maximus": ["gluteus_maximus"],
    "tibialis_anterior": ["tibialis_anterior"],
    "hip_abductors_aux": ["tensor_fasciae_latae"],
    "quadriceps_femoris": ["vastus_lateralis"],
    "shoulder_abductors": ["deltoid_middle", "supraspinatus"],
}
COMPENSATORS = {  # group -> the muscle (without side) that takes over its work
    "gluteus_medius": "tensor_fasciae_latae",
    "plantar_flexors": "vastus_lateralis",
    "gluteus_maximus": "vastus_lateralis",
    "shoulder_abductors": "tibialis_anterior",  # unphysiological, but known
}
MOTIONS = {  # motion -> clip frames, periodic?, phase period in s
    "walk": (240, True, GAIT_CYCLE_S),
    "single_leg_balance": (150, False, 150 / FPS),
    "jumping_jacks": (180, True, 2.0),
}
# (motion, target, side, first failing level or None, fall reason when failing)
EXPERIMENTS = [
    ("walk", "gluteus_medius", "both", 0.4, "pelvis_height"),
    ("walk", "plantar_flexors", "both", 0.4, "body_contact"),
    ("walk", "gluteus_maximus", "both", None, ""),
    ("walk", "gluteus_medius+plantar_flexors+gluteus_maximus", "both", 0.4, "pelvis_height"),
    ("single_leg_balance", "plantar_flexors+gluteus_medius", "right", 0.8, "body_contact"),
    ("jumping_jacks", "shoulder_abductors", "both", None, ""),
]


def all_muscles() -> list[str]:
    return [f"{m}_{s}" for ms in GROUPS_BASE.values() for m in ms for s in ("r", "l")]


def group_muscles(group: str, side: str) -> list[str]:
    sides = {"right": ("r",), "left": ("l",), "both": ("r", "l")}[side]
    return [f"{m}_{s}" for m in GROUPS_BASE[group] for s in sides]


def _baseline(muscle: str, phase: np.ndarray, seed: int) -> np.ndarray:
    """Full-strength activation of one muscle: a phase-locked burst plus a per-seed offset."""
    h = sum(ord(c) for c in muscle)
    offset = (h % 17) / 17.0
    amp = 0.10 + 0.25 * ((h % 7) / 7.0)
    shift = 0.5 if muscle.endswith("_l") else 0.0  # left and right half a cycle apart
    burst = np.exp(3.0 * (np.cos(2 * np.pi * (phase + offset + shift)) - 1.0))
    return 0.04 + 0.015 * seed + amp * burst


def _episode(motion, target, side, level, seed, fail_at, reason):
    clip_frames, periodic, period_s = MOTIONS[motion]
    groups = target.split("+")
    weakened = [m for g in groups for m in group_muscles(g, side)]
    compensators = {
        f"{COMPENSATORS[g]}_{s}"
        for g in groups if g in COMPENSATORS
        for s in ({"right": ("r",), "left": ("l",), "both": ("r", "l")}[side])
    } - set(weakened)

    fails = fail_at is not None and level <= fail_at + 1e-9
    # At the boundary level one seed in three still succeeds (the level fails).
    if fails and abs(level - fail_at) < 1e-9 and seed == 0:
        fails = False
    lost = 1.0 - level
    spread = (sum(map(ord, target)) % 5) * 0.03
    if fails:
        # experiments fall at different times (spread)
        frac = max(0.15, 0.8 - spread - 1.5 * (fail_at - level) - 0.1 * seed)
        survived_frames = int(round(frac * clip_frames))
    else:
        survived_frames = clip_frames
    n = survived_frames
    t = np.arange(n) / FPS
    phase = (t / period_s) % 1.0 if periodic else t / (clip_frames / FPS)
    phase = np.minimum(phase, 0.999999)

    trace = {"time_s": t.astype(np.float64), "phase": phase.astype(np.float64)}
    for m in all_muscles():
        a = _baseline(m, phase, seed)
        if m in weakened:
            a = a / np.sqrt(max(level, 1e-3))
        if m in compensators:
            a = a + COMPENSATION_GAIN * lost
        trace[m] = np.clip(a, 0.0, 1.0).astype(np.float32)
    trace_df = pd.DataFrame(trace)

    acts = trace_df[all_muscles()].to_numpy(dtype=np.float64)
    row = {
        "motion": motion, "target": target, "muscles": ";".join(weakened), "side": side,
        "level": level, "seed": seed, "survived_frames": survived_frames,
        "clip_frames": clip_frames, "survived": not (fails and reason != "tracking"),
        "achieved": not fails, "success": not fails, "fall_reason": reason if fails else "",
        "fall_time_s": survived_frames / FPS if fails else float("nan"),
        "tracking_error_rad": 0.05 + 0.2 * lost ** 2 + 0.01 * seed,
        "ee_deviation_m": 0.02 + 0.1 * lost ** 2,
        "pelvis_deviation_m": 0.01 + 0.05 * lost ** 2,
        "effort": float((acts ** 2).sum() / FPS),
        "torque_shortfall": max(0.0, lost - 0.3) * (30.0 + 10.0 * len(groups) + spread * 100)
        + 0.5 * seed,
        "wall_time_s": 0.1 * n / FPS, "sim_time_s": n / FPS,
    }
    for g, base in GROUPS_BASE.items():
        cols = [f"{m}_{s}" for m in base for s in ("r", "l")]
        row[f"act_mean__{g}"] = float(trace_df[cols].to_numpy().mean()) if n else float("nan")
        row[f"act_peak__{g}"] = float(trace_df[cols].to_numpy().max()) if n else float("nan")
    return row, trace_df


def write_synthetic_results(
    out_dir: str | Path, *, in_progress: bool = False, with_tolerance: bool = True,
    motions: tuple[str, ...] | None = None, model: str = "humanoid",
    first_failing: dict[str, float | None] | None = None, levels: tuple[float, ...] = LEVELS,
) -> Path:
    """Write a results directory following the sweep's contract; returns its path.

    motions: only these motions' experiments (default: all of `EXPERIMENTS`).
    model: the character named in the manifest's config (a cross-model pair differs only there and in
    `first_failing`: target -> its first failing level, None = none, replacing EXPERIMENTS'); levels: the grid.

    in_progress: write only about three quarters of the episodes, as per-episode JSON files in
    parts/, no episodes.parquet, no tolerance.csv, manifest complete=False, and
    leave a few traces missing.
    """
    out = Path(out_dir)
    (out / "traces").mkdir(parents=True, exist_ok=True)
    rows = []
    index = 0
    for motion, target, side, fail_at, reason in EXPERIMENTS:
        if motions is not None and motion not in motions:
            continue
        if first_failing is not None and target in first_failing:
            fail_at = first_failing[target]
            reason = reason or "pelvis_height"
        for level in levels:
            for seed in SEEDS:
                index += 1
                if in_progress and index % 4 == 0:
                    continue
                row, trace = _episode(motion, target, side, level, seed, fail_at, reason)
                row["episode_id"] = f"{motion}-{target.replace('+', '_')}-{side}-{int(round(level * 100)):03d}-s{seed}"
                rows.append(row)
                if not (in_progress and index % 5 == 0):
                    trace.to_parquet(out / "traces" / f"{row['episode_id']}.parquet", index=False)
    episodes = pd.DataFrame(rows)
    first = ["episode_id", "motion", "target", "muscles", "side", "level", "seed"]
    episodes = episodes[first + [c for c in episodes.columns if c not in first]]

    groups = {f"{g}": [f"{m}_{s}" for m in ms for s in ("r", "l")] for g, ms in GROUPS_BASE.items()}
    manifest = {
        "deficit_version": "0.1.0", "git_commit": "0000000synthetic",
        "config": {"model": model, "motions": sorted(MOTIONS), "levels": list(levels), "seeds": len(SEEDS),
                   "experiments": [list(e[:3]) for e in EXPERIMENTS]},
        "hashes": {"model": "sha256:synthetic", "clips": {m: "sha256:synthetic" for m in MOTIONS}},
        "library_versions": {"numpy": np.__version__, "pandas": pd.__version__},
        "seeds": {m: list(SEEDS) for m in MOTIONS}, "groups": groups, "complete": not in_progress,
        "start_time": "2024-01-01T00:00:00Z",
        "synthetic": True,
    }
    if in_progress:
        # as `deficit sweep` leaves them: one flat JSON row per finished episode, plus
        # "_"-prefixed bookkeeping keys, and a temporary file being written
        parts = out / "parts"
        parts.mkdir(exist_ok=True)
        for rec in json.loads(episodes.to_json(orient="records")):
            rec.update({"_schema": 1, "_error": None, "_finished": "2024-01-01T00:05:00Z"})
            (parts / f"{rec['episode_id']}.json").write_text(json.dumps(rec))
        (parts / ".next.json.abc.tmp").write_text('{"episode_id": "half-writ')
    else:
        manifest["end_time"] = "2024-01-01T00:10:00Z"
        episodes.to_parquet(out / "episodes.parquet", index=False)
        episodes.to_csv(out / "episodes.csv", index=False)
        if with_tolerance:
            from .tables import compute_tolerance

            compute_tolerance(episodes).to_csv(out / "tolerance.csv", index=False)
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return out


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python -m deficit.report.synthetic OUT_DIR")
    print(write_synthetic_results(sys.argv[1]))
