"""What retargeting reads from a source BVH skeleton before converting frames: which joint plays
which role (presets or a mapping), the bones' ends in the rest pose, file axes and units, and
whether frame 0 is a converter's reference pose.
"""
from __future__ import annotations

import numpy as np

from .bvh.data import Bvh
from .presets import PRESETS, MappingError, detect_preset, missing_roles


# humanoid segment -> role of the source joint that drives it
SEGMENT_ROLE = {
    "root": "root", "chest": "chest", "neck": "head",
    "right_hip": "right_hip", "right_knee": "right_knee", "right_ankle": "right_ankle",
    "right_shoulder": "right_shoulder", "right_elbow": "right_elbow",
    "left_hip": "left_hip", "left_knee": "left_knee", "left_ankle": "left_ankle",
    "left_shoulder": "left_shoulder", "left_elbow": "left_elbow",
}
# role -> roles whose rest position ends the bone (first found), None = End Site
BONE_END = {
    "chest": ["neck", "head"], "neck": ["head"], "head": [],
    **{f"{s}_hip": [f"{s}_knee"] for s in ("right", "left")},
    **{f"{s}_knee": [f"{s}_ankle"] for s in ("right", "left")},
    **{f"{s}_ankle": [f"{s}_toe"] for s in ("right", "left")},
    **{f"{s}_shoulder": [f"{s}_elbow"] for s in ("right", "left")},
    **{f"{s}_elbow": [f"{s}_wrist"] for s in ("right", "left")},
}
HINGES = ("right_knee", "left_knee", "right_elbow", "left_elbow")


_AXES = {"+X": (1, 0, 0), "-X": (-1, 0, 0), "+Y": (0, 1, 0), "-Y": (0, -1, 0), "+Z": (0, 0, 1), "-Z": (0, 0, -1)}


def _axis_name(v: np.ndarray) -> str:
    k = int(np.argmax(np.abs(v)))
    return ("+" if v[k] > 0 else "-") + "XYZ"[k]


def _snap(v: np.ndarray, deg: float = 20.0) -> np.ndarray:
    v = v / np.linalg.norm(v)
    k = int(np.argmax(np.abs(v)))
    if abs(v[k]) >= np.cos(np.radians(deg)):
        out = np.zeros(3)
        out[k] = np.sign(v[k])
        return out
    return v


def _frame(primary: np.ndarray, secondary: np.ndarray) -> np.ndarray:
    """Orthonormal 3x3 frame, columns (primary, secondary orthogonalized, primary x secondary)."""
    a = primary / np.linalg.norm(primary)
    b = secondary - np.dot(secondary, a) * a
    nb = np.linalg.norm(b)
    if nb < 1e-6:
        raise ValueError("degenerate bone frame: secondary axis parallel to bone")
    b = b / nb
    return np.stack([a, b, np.cross(a, b)], axis=1)


# metres per file unit of the units BVH files come in; "asf" is the CMU database's ASF unit
# (0.0254 / 0.45 m: cgspeed's BVH conversions keep it, so their lengths are neither cm nor inches)
UNITS_M = {"m": 1.0, "asf": 0.0254 / 0.45, "inch": 0.0254, "cm": 0.01, "mm": 0.001}
HUMAN_LEG_M = 0.8  # hip joint to ankle of an adult, thigh + shank (the humanoid: 0.831 m)
UNIT_TOLERANCE = 2.5  # leg lengths within this factor of HUMAN_LEG_M in some unit are labelled with it


def guess_unit(leg_length: float) -> str:
    """Unit of a skeleton from its leg length (hip to ankle, file units): the unit in which the leg is
    closest to an adult's 0.8 m (nearest on a log scale, so cm / inch / ASF, a factor 2.54 and 2.2
    apart, are told apart: 84 -> cm, 33 -> inch, 15 -> asf), "unknown" when no unit gives a leg
    within a factor 2.5 of it. Informative only: the scale comes from the leg ratio anyway."""
    if not (leg_length > 0 and np.isfinite(leg_length)):
        return "unknown"
    dist = {u: abs(np.log(leg_length * m / HUMAN_LEG_M)) for u, m in UNITS_M.items()}
    best = min(dist, key=dist.get)
    return best if dist[best] <= np.log(UNIT_TOLERANCE) else "unknown"


def resolve_mapping(bvh: Bvh, preset: str | None = None, mapping: dict[str, str] | None = None,
                    mapping_file: str | None = None, lines: dict | None = None) -> tuple[str, dict[str, str]]:
    """(preset name, role -> joint name) for a BVH; raises MappingError listing unmapped required roles."""
    names = bvh.names
    if mapping is not None:
        used = "user"
        bad = [(r, j) for r, j in mapping.items() if j not in names]
        if bad:
            r, j = bad[0]
            raise MappingError(f"role {r!r} -> {j!r} is not a joint of {bvh.path or 'the clip'}; its joints: "
                               f"{', '.join(names)}", file=mapping_file, line=(lines or {}).get(r))
        m = dict(mapping)
    elif preset is not None:
        from .presets import _match_preset

        if preset not in PRESETS:
            raise MappingError(f"unknown preset {preset!r}; valid: {', '.join(PRESETS)} (or a YAML mapping file)")
        used, m = preset, _match_preset(PRESETS[preset], names)
    else:
        used, m = detect_preset(names)
    miss = missing_roles(m)
    if miss:
        req = [f"{r} ({'/'.join(PRESETS['cmu'].candidates[r][:2])})" if r in PRESETS["cmu"].candidates else r
               for r in miss]
        raise MappingError(
            f"{bvh.path or 'clip'}: preset {used!r} leaves required joints unmapped: {', '.join(req)}. "
            f"Joints in the file: {', '.join(names)}. Write a YAML mapping (role: joint name) and pass it "
            f"with --mapping.", file=mapping_file, unmapped=miss)
    return used, m


REFERENCE_POSE_JUMP_DEG = 30.0  # a leading frame this far (and REFERENCE_POSE_RATIO x) from the next is a T-pose
REFERENCE_POSE_RATIO = 2.5
REFERENCE_POSE_WINDOW_S = 4.0  # the jump is compared with the clip's first seconds only


def leading_reference_pose(bvh: Bvh, joints: list[int]) -> bool:
    """True when frame 0 is a reference pose prepended to the capture, not part of it.

    The CMU database in cgspeed's conversions starts every clip with a T-pose added by the
    converter, then jumps to the first captured frame (80 degrees in one 1/120 s frame). Frame 0
    counts as such when the largest rotation change of the given joints from frame 0 to frame 1
    exceeds REFERENCE_POSE_JUMP_DEG and REFERENCE_POSE_RATIO times the largest change between any
    two later consecutive frames (within the first REFERENCE_POSE_WINDOW_S seconds, so the answer
    does not depend on how much of the clip is retargeted). Measured: CMU 35_02 83 deg vs 21 deg
    later, 13_40 79 vs 16; the 7 MASS clips 1.6-4.4 vs 5-80 (never).
    """
    n = min(bvh.num_frames, 1 + int(np.ceil(REFERENCE_POSE_WINDOW_S * bvh.fps)))
    if n < 4:
        return False
    head = bvh.frames(0, n)
    jump = np.zeros(n - 1)
    for i in joints:
        R = head.local_rotations(i)
        jump = np.maximum(jump, np.degrees((R[1:] * R[:-1].inv()).magnitude()))
    return bool(jump[0] > max(REFERENCE_POSE_JUMP_DEG, REFERENCE_POSE_RATIO * float(jump[1:].max())))
