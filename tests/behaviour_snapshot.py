"""Bit-for-bit behaviour snapshot: episode outcomes of the built-in clips and one MASS clip.

    python tests/behaviour_snapshot.py --write   # record tests/snapshots/episodes.json
    python tests/behaviour_snapshot.py           # compare against it (exit 1 on any difference)

A refactoring or a reliability fix must not change what an episode computes. The snapshot holds,
per episode, the outcome fields and the sha256 of the activation traces (float32 bytes), so one
differing bit anywhere in the run shows. tests/test_behaviour_snapshot.py runs the comparison in
the slow tier. Numbers are written with repr(float), which round-trips exactly.
MASS episodes need ../shared/reference/mass (or $DEFICIT_MASS_REF) and are skipped when absent.
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SNAPSHOT = REPO / "tests" / "snapshots" / "episodes.json"
MASS_REF = Path(os.environ.get("DEFICIT_MASS_REF", REPO.parent / "shared" / "reference" / "mass"))

FIELDS = ("survived_frames", "clip_frames", "survived", "achieved", "success", "fall_reason",
          "fall_time_s", "tracking_error_rad", "ee_deviation_m", "pelvis_deviation_m", "effort",
          "torque_shortfall")

# name -> EpisodeConfig fields; short durations keep the comparison a few minutes long
EPISODES = {
    "walk_full_3s": dict(motion="walk", duration_s=3.0, seed=0),
    "walk_gmed60_3s": dict(motion="walk", duration_s=3.0, seed=1, target="gluteus_medius", level=0.6,
                           strength_group=("gluteus_medius", 0.6)),
    "balance_clip": dict(motion="balance", seed=0),
    "balance_rightleg40": dict(motion="balance", seed=2, strength_group=("leg@right", 0.4)),
    "jumping_jack_clip": dict(motion="jumping_jack", seed=0),
    "mass_walk_2s": dict(motion="walk", model="mass", duration_s=2.0, seed=0),
}


def _config(spec: dict):
    from deficit.model import load_character
    from deficit.sim.records import EpisodeConfig

    spec = dict(spec)
    model = spec.pop("model", "humanoid")
    if model == "mass":
        model = f"mass:{MASS_REF}"
    group = spec.pop("strength_group", None)
    strength = {}
    if group is not None:
        name, level = group
        side = "both"
        if "@" in name:
            name, side = name.split("@")
        muscles = list(load_character(model).resolve(name, side))
        strength = {m: level for m in muscles}
        spec.setdefault("target", name)
        spec.setdefault("side", side)
        spec.setdefault("level", level)
    return EpisodeConfig(model=model, strength=strength, **spec)


def measure(names=None) -> dict:
    from deficit.sim.episode import run_episode

    out = {}
    for name, spec in EPISODES.items():
        if names and name not in names:
            continue
        if spec.get("model") == "mass" and not MASS_REF.is_dir():
            continue
        r = run_episode(_config(spec))
        rec = {f: getattr(r, f) for f in FIELDS}
        rec = {k: (repr(v) if isinstance(v, float) else v) for k, v in rec.items()}
        rec["traces_sha256"] = hashlib.sha256(r.traces.activations.astype("float32").tobytes()).hexdigest()
        out[name] = rec
    return out


def compare(names=None) -> list[str]:
    want = json.loads(SNAPSHOT.read_text())
    got = measure(names)
    diffs = []
    for name, rec in got.items():
        ref = want.get(name)
        if ref is None:
            diffs.append(f"{name}: not in the snapshot")
            continue
        for k, v in rec.items():
            if ref.get(k) != v:
                diffs.append(f"{name}.{k}: snapshot {ref.get(k)!r}, now {v!r}")
    return diffs


if __name__ == "__main__":
    if "--write" in sys.argv:
        SNAPSHOT.parent.mkdir(parents=True, exist_ok=True)
        SNAPSHOT.write_text(json.dumps(measure(), indent=1, sort_keys=True) + "\n")
        print(f"wrote {SNAPSHOT}")
    else:
        d = compare()
        print("\n".join(d) if d else "identical")
        sys.exit(1 if d else 0)
