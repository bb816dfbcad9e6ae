"""MASS muscles on deficit's muscle model: names and groups ("L_Gluteus_Medius1" -> gluteus_medius1_l,
family gluteus_medius, FAMILY_GROUPS), MASS's LBS rule for intermediate waypoints, and the muscle set
built from them (`build_muscle_set`).
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from deficit.muscles.muscleset import MuscleDef, MuscleSetFile
from .files import SOURCE_TO_WORLD, MassNode, MassUnit


LBS_RADIUS_M = 0.08  # MASS: intermediate waypoints closer than this to a joint origin are blended

# muscle family (snake case, trailing digits dropped) -> functional groups besides the family itself
FAMILY_GROUPS = {
    "gluteus_maximus": ["hip_extensors"],
    "gluteus_medius": ["hip_abductors"],
    "gluteus_minimus": ["hip_abductors"],
    "tensor_fascia_lata": ["hip_abductors"],
    "psoas_major": ["iliopsoas", "hip_flexors"],
    "iliacus": ["iliopsoas", "hip_flexors"],
    "semimembranosus": ["hamstrings", "hip_extensors", "knee_flexors"],
    "semitendinosus": ["hamstrings", "hip_extensors", "knee_flexors"],
    "bicep_femoris_longus": ["hamstrings", "biceps_femoris", "hip_extensors", "knee_flexors"],
    "bicep_femoris_short": ["biceps_femoris", "knee_flexors"],
    "rectus_femoris": ["quadriceps", "hip_flexors", "knee_extensors"],
    "vastus_medialis": ["quadriceps", "vasti", "knee_extensors"],
    "vastus_lateralis": ["quadriceps", "vasti", "knee_extensors"],
    "vastus_intermedius": ["quadriceps", "vasti", "knee_extensors"],
    "tibialis_anterior": ["dorsiflexors"],
    "gastrocnemius_lateral_head": ["gastrocnemius", "gastrocnemius_lateralis", "plantar_flexors", "triceps_surae"],
    "gastrocnemius_medial_head": ["gastrocnemius", "gastrocnemius_medialis", "plantar_flexors", "triceps_surae"],
    "soleus": ["plantar_flexors", "triceps_surae"],
    "supraspinatus": ["shoulder_abductors", "rotator_cuff"],
    "deltoid": ["shoulder_abductors"],
    "trapezius": ["shoulder_abductors", "scapular"],
    "serratus_anterior": ["shoulder_abductors", "scapular"],
    "infraspinatus": ["rotator_cuff"],
    "subscapularis": ["rotator_cuff"],
    "bicep_brachii_long_head": ["biceps", "elbow_flexors"],
    "bicep_brachii_short_head": ["biceps", "elbow_flexors"],
    "brachialis": ["elbow_flexors"],
    "brachioradialis": ["elbow_flexors"],
    "triceps_long_head": ["triceps", "elbow_extensors"],
    "triceps_lateral_head": ["triceps", "elbow_extensors"],
    "triceps_medial_head": ["triceps", "elbow_extensors"],
    "adductor_brevis": ["hip_adductors"],
    "adductor_longus": ["hip_adductors"],
    "adductor_magnus": ["hip_adductors"],
    "gracilis": ["hip_adductors", "knee_flexors"],
    "pectineus": ["hip_adductors", "hip_flexors"],
    "peroneus_brevis": ["peronei"],
    "peroneus_longus": ["peronei"],
    "peroneus_tertius": ["peronei"],
}
COMPOSITE_GROUPS = {
    "quadriceps_femoris": ["quadriceps"],
    "hamstrings_all": ["hamstrings", "biceps_femoris"],
}


# ------------------------------------------------------------------------------------ the model


def _snake(s: str) -> str:
    return re.sub(r"_+", "_", s.strip().lower())


def muscle_family(base: str) -> str:
    return re.sub(r"\d+$", "", base)


def lbs_blend(nodes: list[MassNode], body: str, p: np.ndarray, intermediate: bool,
              radius: float = LBS_RADIUS_M) -> list[tuple[str, float]]:
    """MASS's anchor rule: [(body, weight)] for a waypoint at world position p (rest pose)."""
    if not intermediate:
        return [(body, 1.0)]
    d = np.array([np.linalg.norm(p - n.joint_p) for n in nodes])
    i = int(np.argmin(d))
    if d[i] >= radius:
        return [(body, 1.0)]
    out = [(nodes[i].name, 1.0 / np.sqrt(max(d[i], 1e-12)))]
    if nodes[i].parent is not None:
        k = [n.name for n in nodes].index(nodes[i].parent)
        out.append((nodes[k].name, 1.0 / np.sqrt(max(d[k], 1e-12))))
    tot = sum(w for _, w in out)
    return [(b, w / tot) for b, w in out]


def build_muscle_set(nodes: list[MassNode], units: list[MassUnit], origin: dict, root: MassNode, skel_path: Path,
                     mus_path: Path, sha: str) -> tuple[MuscleSetFile, list[str]]:
    """The model's MuscleSetFile (waypoints in deficit's world, relative to their link frames `origin`)
    and notes on the intermediate waypoints MASS's LBS rule moves off their file body."""
    W = SOURCE_TO_WORLD
    mfile = MuscleSetFile(path=mus_path, data={"format": "MASS muscle XML", "skeleton": str(skel_path),
                                               "units": len(units)}, sha256=sha)
    for u in units:
        side = "left" if u.name.startswith("L_") else "right"
        base = _snake(u.name[2:])
        fam = muscle_family(base)
        groups = [fam] + [g for g in FAMILY_GROUPS.get(fam, []) if g != fam]
        blend, anchors = [], []
        nw = len(u.waypoints)
        for k, (body, p) in enumerate(u.waypoints):
            entries = lbs_blend(nodes, body, p, 0 < k < nw - 1)
            pw = W @ (p - root.joint_p)
            ent = [(b, pw - origin[b], float(w)) for b, w in entries]
            blend.append(ent)
            anchors.append((ent[0][0], ent[0][1]))  # MASS applies an anchor's force to this body
        mfile.muscles.append(MuscleDef(
            name=f"{base}_{'l' if side == 'left' else 'r'}", base_name=base, side=side, groups=groups,
            f0_n=u.f0, f0_literature_n=u.f0, l_tnorm=u.lt, l_mtnorm=u.lm, anchors=anchors,
            source=f"MASS {u.name} ({mus_path.name})", blend=blend))
        for g in groups:
            members = mfile.group_members.setdefault(g, [])
            if base not in members:
                members.append(base)
    for g, parts in COMPOSITE_GROUPS.items():
        names: list[str] = []
        for part in parts:
            names += [b for b in mfile.group_members.get(part, []) if b not in names]
        if names and g not in mfile.group_members:
            mfile.group_members[g] = names

    notes = []
    for u in units:
        for k, (body, p) in enumerate(u.waypoints[1:-1], start=1):
            ent = lbs_blend(nodes, body, p, True)
            if body not in [b for b, _ in ent]:
                notes.append(f"{u.name} waypoint {k}: file body {body}, blended on {[b for b, _ in ent]} (MASS rule)")
    return mfile, notes
