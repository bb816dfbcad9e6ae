"""Retargeting a BVH skeleton onto the humanoid, the humanoid's own BVH skeleton, and kinematic checks.

Method (per segment, per frame):
    1. Axes: the source's up axis is the direction from its pelvis to its neck/head in the rest
       pose, its right axis the direction from the left to the right hip; forward = up x right.
       Each is snapped to the nearest file axis when within 20 degrees. C (3x3) maps source world
       vectors to the humanoid's world (forward +X, up +Y, right +Z).
    2. Rest-pose offsets from bone directions: every driven segment gets an anatomical frame A
       (primary axis = the bone direction, e.g. hip->knee; secondary = the character's forward;
       feet: heel->toe flattened, secondary = up; pelvis: up and right) in the source rest pose
       and in the humanoid's rest pose. The target segment's world rotation is
       G_tgt(t) = C · G_src(t) · A_src · A_tgt^T,   (A_src expressed in source world, A_tgt in target)
       so T-pose, A-pose and the humanoid's arms-down rest pose all map correctly.
    3. Local joint rotations G_parent^T G_child; knees and elbows keep the twist about their hinge
       axis (local +Z) and the child below is recomputed from the projected hinge, so feet and
       hands keep their world orientation.
    4. Root translation: the source's hip-joint midpoint, mapped by C and scaled by the ratio of
       leg lengths (thigh + shank, humanoid / source); this also converts the unit.
    5. Feet on the ground: per frame, the lowest sole point of the feet in contact is put at y = 0
       (flight frames interpolate the correction); resampled to the requested rate last.

Quality check (`kinematic_quality`): foot contacts from sole height and speed, foot sliding during
contact (cm/s), ground penetration (cm), feet height during contact (cm).
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from deficit.skeleton.humanoid import FOOT_BODIES, SOLE_HALF_M, SOLE_POINT_M, STANDING_PELVIS_M, humanoid_spec
from .bvh.data import Bvh, BvhJoint
from .bvh.write import write_bvh
from .presets import (
    HUMANOID_JOINTS, PRESETS, ROLES, MappingError, detect_preset, missing_roles,
)
from .trajectory import ReferenceTrajectory, _continuous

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

# humanoid skeleton BVH conventions
ROOT_ROTATION_ORDER = ("Yrotation", "Zrotation", "Xrotation")  # yaw outermost: no gimbal lock when turning
JOINT_ROTATION_ORDER = ("Zrotation", "Yrotation", "Xrotation")  # twist (Y) in the middle
DEFAULT_ROOT_OFFSET_M = np.array([0.0, STANDING_PELVIS_M, 0.0])
HEAD_TOP_M = np.array([0.0, 0.2775, 0.0])  # neck sphere centre 0.175 + radius 0.1025
TOE_M = np.array([0.1335, -0.05, 0.0])  # front of the sole
# sole corners in the ankle (foot) frame
SOLE_POINTS_M = np.array([SOLE_POINT_M + np.array([sx * SOLE_HALF_M[0], 0.0, sz * SOLE_HALF_M[1]])
                          for sx in (-1, 1) for sz in (-1, 1)])
FEET = FOOT_BODIES


# ----------------------------------------------------------------------------------------------
# the humanoid's own skeleton as BVH


def humanoid_skeleton(num_frames: int = 0, frame_time_s: float = 1 / 30) -> Bvh:
    """An empty BVH (zero motion) on the humanoid's skeleton: URDF joint names, offsets in m, Y up.

    Hierarchy: root (6 channels) -> chest -> neck; root -> {side}_hip -> {side}_knee ->
    {side}_ankle; chest -> {side}_shoulder -> {side}_elbow. Spherical joints have 3 rotation
    channels (Z, Y, X), knees and elbows one (Zrotation = the hinge angle in degrees); wrists are
    the elbows' End Sites (fixed joints).
    """
    spec = humanoid_spec()
    joints: list[BvhJoint] = [BvhJoint("root", -1, DEFAULT_ROOT_OFFSET_M.copy(),
                                       ("Xposition", "Yposition", "Zposition") + ROOT_ROTATION_ORDER)]
    index = {"root": 0}

    def add(name: str):
        js = spec.joint(name)
        par = index[js.parent]
        ch = JOINT_ROTATION_ORDER if js.kind == "spherical" else ("Zrotation",)
        end = None
        if name == "neck":
            end = HEAD_TOP_M.copy()
        elif name.endswith("_ankle"):
            end = TOE_M.copy()
        elif name.endswith("_elbow"):
            end = spec.joint(name.replace("elbow", "wrist")).origin_m.copy()
        index[name] = len(joints)
        joints.append(BvhJoint(name, par, js.origin_m.copy(), ch, end))

    # depth-first order, as written to the file
    for n in ("chest", "neck", "right_shoulder", "right_elbow", "left_shoulder", "left_elbow",
              "right_hip", "right_knee", "right_ankle", "left_hip", "left_knee", "left_ankle"):
        add(n)
    nch = sum(len(j.channels) for j in joints)
    return Bvh(joints=joints, frame_time_s=frame_time_s, motion=np.zeros((num_frames, nch)))


def trajectory_to_humanoid_bvh(traj: ReferenceTrajectory) -> Bvh:
    """The trajectory as a Bvh on the humanoid's skeleton (positions m, angles degrees)."""
    b = humanoid_skeleton(traj.num_frames, 1.0 / traj.fps)
    b.set_local_translations(0, traj.root_pos)
    b.set_local_rotations(0, traj.root_quat)
    for i, j in enumerate(b.joints[1:], start=1):
        q = np.asarray(traj.joint_q[j.name], dtype=float)
        if q.ndim == 2:
            b.set_local_rotations(i, q)
        else:
            b.motion[:, b.channel_columns(i).start] = np.degrees(q)
    return b


def trajectory_to_bvh(traj: ReferenceTrajectory, path: str | os.PathLike, precision: int = 10) -> Bvh:
    """Write a ReferenceTrajectory to `path` as a BVH on the humanoid's own skeleton; returns the Bvh.

    Reading it back with `humanoid_bvh_to_trajectory` (or `clips.load_motion`) gives the same
    rotations within 1e-7 degrees (10 significant digits).
    """
    b = trajectory_to_humanoid_bvh(traj)
    write_bvh(path, b, precision=precision)
    b.path = os.fspath(path)
    return b


def _snap_fps(fps: float) -> float:
    r = round(fps)
    return float(r) if r > 0 and abs(fps - r) < 1e-5 * fps else float(fps)


def humanoid_bvh_to_trajectory(bvh: Bvh, name: str | None = None) -> ReferenceTrajectory:
    """A BVH on the humanoid's own skeleton (URDF joint names) -> ReferenceTrajectory, no retargeting.

    Hinge joints take the twist about their local Z axis (exact for 1-channel Zrotation joints).
    """
    spec = humanoid_spec()
    root = bvh.index("root")
    jq = {}
    for js in spec.actuated_joints:
        i = bvh.index(js.name)
        q = _continuous(bvh.local_quats(i))
        if js.kind == "spherical":
            jq[js.name] = q
        else:
            jq[js.name] = 2.0 * np.arctan2(q[:, 2], q[:, 3])
            jq[js.name] = (jq[js.name] + np.pi) % (2 * np.pi) - np.pi
    return ReferenceTrajectory(
        name=name or os.path.splitext(os.path.basename(bvh.path or "clip"))[0],
        fps=_snap_fps(bvh.fps), root_pos=bvh.local_translations(root),
        root_quat=_continuous(bvh.local_quats(root)), joint_q=jq, source=bvh.path,
    )


# ----------------------------------------------------------------------------------------------
# humanoid forward kinematics (numpy, no PyBullet)


def humanoid_fk(traj: ReferenceTrajectory) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """World link-frame positions {body: (T, 3) m} and rotations {body: (T, 3, 3)} of every body."""
    spec = humanoid_spec()
    R = {"base": Rotation.from_quat(traj.root_quat).as_matrix()}
    P = {"base": np.asarray(traj.root_pos, dtype=float)}
    T = traj.num_frames
    for js in spec.joints:
        Rp, Pp = R[js.parent], P[js.parent]
        P[js.child] = Pp + Rp @ js.origin_m
        if js.kind == "spherical":
            Rl = Rotation.from_quat(traj.joint_q[js.name]).as_matrix()
        elif js.kind == "revolute":
            Rl = Rotation.from_rotvec(np.outer(traj.joint_q[js.name], js.axis)).as_matrix()
        else:
            Rl = np.broadcast_to(np.eye(3), (T, 3, 3))
        R[js.child] = Rp @ Rl
    return P, R


def sole_points(traj: ReferenceTrajectory) -> dict[str, np.ndarray]:
    """{foot: (T, 4, 3)} world positions (m) of the four sole corners of each foot."""
    P, R = humanoid_fk(traj)
    return {f: P[f][:, None, :] + np.einsum("tab,kb->tka", R[f], SOLE_POINTS_M) for f in FEET}


# ----------------------------------------------------------------------------------------------
# contacts and quality


def detect_contacts(points: np.ndarray, fps: float, height_m: float = 0.025, speed_mps: float = 0.4,
                    ground_y: float | None = None) -> np.ndarray:
    """(T,) bool foot contact from (T, K, 3) points of one foot (Y up, m).

    In contact when the foot's lowest point is within `height_m` of the ground and the foot's mean
    point moves horizontally slower than `speed_mps`. Ground = `ground_y` or, if None, the 2nd
    percentile of the lowest point.
    """
    low = points[:, :, 1].min(axis=1)
    g = np.percentile(low, 2) if ground_y is None else ground_y
    c = points.mean(axis=1)
    v = np.zeros(len(c))
    if len(c) > 1:
        v = np.linalg.norm(np.gradient(c[:, [0, 2]], axis=0), axis=1) * fps
    return clean_runs((low - g < height_m) & (v < speed_mps), fps)


def clean_runs(c: np.ndarray, fps: float, max_gap_s: float = 0.06, min_run_s: float = 0.05) -> np.ndarray:
    """Close gaps shorter than max_gap_s between contact runs, then drop runs shorter than min_run_s."""
    c = np.asarray(c, dtype=bool).copy()
    for value, limit in ((False, max_gap_s), (True, min_run_s)):
        d = np.diff(np.concatenate([[0], (c == value).astype(int), [0]]))
        for a, b in zip(np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]):
            inner = 0 < a and b < len(c) if not value else True
            if inner and (b - a) / fps < limit:
                c[a:b] = not value
    return c


def contact_phases(contacts: np.ndarray, fps: float) -> list[tuple[float, float]]:
    """[(start s, end s)] of each run of True in a (T,) bool array."""
    c = np.asarray(contacts, dtype=bool).astype(int)
    d = np.diff(np.concatenate([[0], c, [0]]))
    starts, ends = np.nonzero(d == 1)[0], np.nonzero(d == -1)[0] - 1
    return [(round(s / fps, 4), round(e / fps, 4)) for s, e in zip(starts, ends)]


@dataclass
class Quality:
    """Kinematic quality of a trajectory on the humanoid (all per foot = right, left)."""

    foot_sliding_cmps: float  # mean horizontal speed of the sole centre during contact, cm/s
    foot_sliding_max_cmps: float
    ground_penetration_cm: float  # deepest sole point below y = 0 over the clip, cm
    contact_height_max_cm: float  # highest lowest-sole-point during contact frames, cm
    contact_fraction: tuple[float, float]

    def as_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else round(float(v), 3)) for k, v in self.__dict__.items()}


def kinematic_quality(traj: ReferenceTrajectory, contacts: np.ndarray | None = None) -> Quality:
    """Foot sliding (cm/s) during contact and ground penetration (cm); contacts (T, 2) or detected."""
    pts = sole_points(traj)
    if contacts is None:
        contacts = np.stack([detect_contacts(pts[f], traj.fps, ground_y=0.0) for f in FEET], axis=1)
    slide, heights = [], []
    pen = 0.0
    for k, f in enumerate(FEET):
        c = contacts[:, k]
        centre = pts[f].mean(axis=1)
        v = np.linalg.norm(np.gradient(centre[:, [0, 2]], axis=0), axis=1) * traj.fps if len(centre) > 1 \
            else np.zeros(len(centre))
        low = pts[f][:, :, 1].min(axis=1)
        pen = max(pen, float(-low.min()))
        if c.any():
            slide.append(v[c])
            heights.append(np.abs(low[c]))
    allv = np.concatenate(slide) if slide else np.zeros(1)
    allh = np.concatenate(heights) if heights else np.zeros(1)
    return Quality(
        foot_sliding_cmps=100 * float(allv.mean()), foot_sliding_max_cmps=100 * float(allv.max()),
        ground_penetration_cm=100 * max(pen, 0.0), contact_height_max_cm=100 * float(allh.max()),
        contact_fraction=tuple(round(float(contacts[:, k].mean()), 3) for k in range(2)),
    )


MIN_STEP_S = 0.15  # fastest steps counted: 400 steps/min (sprinting is ~200)


def gait_metrics(foot_pos: dict[str, np.ndarray], contacts: np.ndarray, fps: float) -> dict:
    """Stride length (m) and cadence (steps/min) from foot positions {foot: (T, 3)} and (T, 2) contacts.

    Each contact phase (a run of contact frames of one foot) is summarized by the foot's mean
    horizontal position and its middle time. Step = distance between consecutive phases of
    alternating feet; stride = 2 x mean step; cadence = 60 / mean time between them. Robust to
    when exactly touch-down is detected, and works on clips of one gait cycle.
    """
    phases = []  # (mid time s, foot index, (2,) centroid)
    for k in range(2):
        c = np.asarray(contacts[:, k], dtype=int)
        d = np.diff(np.concatenate([[0], c, [0]]))
        for a, b in zip(np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]):
            if b - a < 2:
                continue
            phases.append((0.5 * (a + b - 1) / fps, k, foot_pos[FEET[k]][a:b][:, [0, 2]].mean(axis=0)))
    phases.sort(key=lambda x: x[0])
    steps, gaps = [], []
    for (t0, k0, p0), (t1, k1, p1) in zip(phases, phases[1:]):
        # a step is a contact of the other foot at least MIN_STEP_S later: both feet down together
        # (standing still: two phases with the same middle) is no step and no cadence
        if k0 != k1 and t1 - t0 >= MIN_STEP_S:
            steps.append(float(np.linalg.norm(p1 - p0)))
            gaps.append(t1 - t0)
    return {
        "stride_m": 2.0 * float(np.mean(steps)) if steps else float("nan"),
        "cadence_spm": 60.0 / float(np.mean(gaps)) if gaps else float("nan"),
        "contact_phases": len(phases),
    }


# ----------------------------------------------------------------------------------------------
# retargeting


@dataclass
class RetargetResult:
    traj: ReferenceTrajectory
    preset: str
    mapping: dict[str, str]
    up_axis: str
    forward_axis: str
    scale: float  # target metres per source unit (leg-length ratio)
    unit: str  # detected source unit
    source_leg_length: float  # source units
    quality: Quality | None = None
    contacts: np.ndarray | None = None
    source_gait: dict = field(default_factory=dict)
    target_gait: dict = field(default_factory=dict)
    skipped_frames: int = 0  # leading source frames dropped (a converter's reference T-pose, frame 0)
    source_frames: int = 0  # source frames retargeted (after the skip; fewer than the clip with max_duration_s)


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
WINDOW_PAD_S = 1.0  # max_duration_s: frames retargeted past the requested end (ground, contacts, filters)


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


def retarget(bvh: Bvh, preset: str | None = None, mapping: dict[str, str] | None = None,
             fps: float | None = None, ground: str = "per_frame", up_axis: str | None = None,
             forward_axis: str | None = None, name: str | None = None, mapping_file: str | None = None,
             mapping_lines: dict | None = None, skip_reference_pose: bool = True,
             max_duration_s: float | None = None) -> RetargetResult:
    """Retarget a BVH clip onto the humanoid (see the module docstring for the method).

    preset   None = detect; or "cmu" | "motionbuilder" | "mixamo" | "daz"
    mapping  role -> source joint name (overrides preset), see presets.ROLES
    fps      resample to this rate (None = keep the clip's rate)
    ground   "per_frame" (feet in contact on y = 0 every frame), "constant" (one height shift) or "none"
    up_axis, forward_axis   e.g. "+Y", "+Z" to override detection
    skip_reference_pose     drop frame 0 when it is a converter's T-pose (`leading_reference_pose`)
    max_duration_s          retarget only the clip's first max_duration_s + WINDOW_PAD_S seconds
                            (after the skip): the frames an episode that long needs. None = all.
    """
    spec = humanoid_spec()
    used, m = resolve_mapping(bvh, preset, mapping, mapping_file, mapping_lines)
    idx = {r: bvh.index(j) for r, j in m.items()}
    where = bvh.path or "clip"
    skipped = 0
    if skip_reference_pose and leading_reference_pose(bvh, sorted(set(idx.values()))):
        bvh, skipped = bvh.frames(1), 1
    if max_duration_s is not None:
        keep = int(np.ceil((float(max_duration_s) + WINDOW_PAD_S) * bvh.fps)) + 1
        if keep < bvh.num_frames:
            bvh = bvh.frames(0, max(keep, 2))
    rest = bvh.rest_positions()
    J = bvh.joints

    def rest_pos(role):
        return rest[idx[role]]

    # zero-length bones (CMU's LHipJoint, LowerBack, Neck, LeftShoulder: OFFSET 0 0 0) end nowhere:
    # a bone's end is the first joint below it that lies a non-zero distance away
    size = float(np.max(np.linalg.norm(rest - rest[0], axis=1))) if len(rest) else 0.0
    eps = 1e-6 * max(size, 1e-9)

    def ends_below(k: int) -> list[np.ndarray]:
        """Rest positions ending joint k's bone: its children (through zero-length ones) and End Sites."""
        out, todo = [], [k]
        while todo:  # no recursion: chains of zero-length bones may be long
            i = todo.pop()
            es = J[i].end_site
            if es is not None and np.linalg.norm(rest[i] + es - rest[k]) > eps:
                out.append(rest[i] + es)
            for c in bvh.children(i):
                if np.linalg.norm(rest[c] - rest[k]) > eps:
                    out.append(rest[c])
                else:
                    todo.append(c)
        return out

    def bone_end(role) -> np.ndarray | None:
        for r in BONE_END.get(role, []):
            if r in idx and np.linalg.norm(rest_pos(r) - rest_pos(role)) > eps:
                return rest_pos(r)
        es = J[idx[role]].end_site
        if es is not None and np.linalg.norm(es) > 1e-9:
            return rest_pos(role) + es
        kids = [k for k in bvh.children(idx[role]) if np.linalg.norm(J[k].offset) > 1e-6]
        if len(kids) == 1:
            return rest[kids[0]]
        below = ends_below(idx[role])
        if len(below) == 1:
            return below[0]
        return None

    # 1. axes
    head_role = "head" if "head" in idx else "neck"
    if up_axis:
        up = np.array(_AXES[up_axis.upper()], dtype=float)
    else:
        v = rest_pos(head_role) - rest_pos("root")
        if not np.linalg.norm(v) > eps:
            raise MappingError(f"{where}: {m[head_role]!r} ({head_role}) and {m['root']!r} (root) are at the same "
                               "place in the rest pose: the up axis cannot be detected; give up_axis (e.g. +Y) "
                               "in a --mapping file")
        up = _snap(v)
    right = rest_pos("right_hip") - rest_pos("left_hip")
    right -= np.dot(right, up) * up
    if np.linalg.norm(right) < 1e-9:
        right = rest_pos("right_shoulder") - rest_pos("left_shoulder")
        right -= np.dot(right, up) * up
    if not np.linalg.norm(right) > eps:
        raise MappingError(f"{where}: the left and right hips (and shoulders) are at the same place in the rest "
                           "pose: the facing cannot be detected; give forward_axis in a --mapping file")
    right = _snap(right)
    if forward_axis:
        fwd = np.array(_AXES[forward_axis.upper()], dtype=float)
        right = np.cross(fwd, up)
    else:
        fwd = np.cross(up, right)
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, up)
    C = np.stack([fwd, up, right])  # source world -> target world

    # leg length and scale
    def seg_len(a, b):
        return float(np.linalg.norm(rest_pos(b) - rest_pos(a)))

    src_leg = 0.5 * (seg_len("right_hip", "right_knee") + seg_len("right_knee", "right_ankle")
                     + seg_len("left_hip", "left_knee") + seg_len("left_knee", "left_ankle"))
    tgt_leg = float(-spec.joint("right_knee").origin_m[1] - spec.joint("right_ankle").origin_m[1])
    if src_leg <= 1e-9:
        raise MappingError(f"{bvh.path or 'clip'}: legs of zero length in the rest pose (OFFSETs of the leg joints)")
    scale = tgt_leg / src_leg

    # 2. anatomical frames (both in target-world axes)
    X, Y, Z = np.eye(3)
    tgt_dir = {
        "chest": spec.joint("neck").origin_m, "neck": HEAD_TOP_M,
        **{f"{s}_hip": spec.joint(f"{s}_knee").origin_m for s in ("right", "left")},
        **{f"{s}_knee": spec.joint(f"{s}_ankle").origin_m for s in ("right", "left")},
        **{f"{s}_shoulder": spec.joint(f"{s}_elbow").origin_m for s in ("right", "left")},
        **{f"{s}_elbow": spec.joint(f"{s}_wrist").origin_m for s in ("right", "left")},
    }
    offsets: dict[str, np.ndarray] = {}  # segment -> A_src A_tgt^T  (target-world axes)
    for seg, role in SEGMENT_ROLE.items():
        if role not in idx:
            role = "neck" if seg == "neck" else role
        if seg == "root":
            A_src = _frame(up, right)
            A_tgt = _frame(Y, Z)
            offsets[seg] = (C @ A_src) @ A_tgt.T
            continue
        if seg.endswith("_ankle"):
            end = bone_end(role)
            d = (end - rest_pos(role)) if end is not None else fwd.copy()
            d = d - np.dot(d, up) * up
            if np.linalg.norm(d) < 1e-6:
                d = fwd.copy()
            A_src, A_tgt = _frame(C @ d, Y), _frame(X, Y)
        else:
            end = bone_end(role)
            if end is None:
                raise MappingError(f"{bvh.path or 'clip'}: cannot tell the direction of bone {m[role]!r} "
                                   f"(role {role}): map the next joint or give it an End Site")
            d = end - rest_pos(role)
            try:
                A_src = _frame(C @ d, X)
            except ValueError:
                raise MappingError(f"{where}: bone {m[role]!r} (role {role}) points straight forward in the rest "
                                   "pose: its twist cannot be told; check the mapping or up_axis/forward_axis") \
                    from None
            A_tgt = _frame(tgt_dir[seg], X)
        offsets[seg] = A_src @ A_tgt.T
    seg_role = {seg: (role if role in idx else "neck") for seg, role in SEGMENT_ROLE.items()}

    # source world rotations
    gpos, grot = bvh.global_transforms()
    Tn = bvh.num_frames
    G = {}
    for seg, role in seg_role.items():
        G[seg] = np.einsum("ab,tbc,cd->tad", C, grot[:, idx[role]], C.T) @ offsets[seg]
    # 3. local rotations, parents first (spec order), hinges projected
    jq: dict[str, np.ndarray] = {}
    G_used = {"root": G["root"]}
    for js in spec.joints:
        if js.kind == "fixed":
            if js.child != "root":
                G_used[js.child] = G_used[js.parent]
            continue
        Rl = np.einsum("tba,tbc->tac", G_used[js.parent], G[js.name])
        q = Rotation.from_matrix(Rl).as_quat()
        if js.kind == "revolute":
            ang = 2.0 * np.arctan2(q[:, 2], q[:, 3])
            ang = (ang + np.pi) % (2 * np.pi) - np.pi
            jq[js.name] = np.unwrap(ang)
            G_used[js.name] = G_used[js.parent] @ Rotation.from_rotvec(np.outer(ang, js.axis)).as_matrix()
        else:
            jq[js.name] = _continuous(q)
            G_used[js.name] = G_used[js.parent] @ Rotation.from_quat(q).as_matrix()
    root_quat = _continuous(Rotation.from_matrix(G["root"]).as_quat())
    # 4. root translation
    mid = 0.5 * (gpos[:, idx["right_hip"]] + gpos[:, idx["left_hip"]])
    root_pos = scale * (mid @ C.T)
    traj = ReferenceTrajectory(
        name=name or os.path.splitext(os.path.basename(bvh.path or "clip"))[0], fps=_snap_fps(bvh.fps),
        root_pos=root_pos, root_quat=root_quat, joint_q=jq, source=bvh.path,
    )
    # source gait, for comparison (foot joints, scaled)
    src_feet = {f: scale * (gpos[:, idx[f]] @ C.T) for f in FEET}
    src_pts = {f: np.stack([src_feet[f]] + ([scale * (gpos[:, idx[f.replace('ankle', 'toe')]] @ C.T)]
                                            if f.replace("ankle", "toe") in idx else []), axis=1) for f in FEET}
    src_contacts = np.stack([detect_contacts(src_pts[f], traj.fps, height_m=0.04) for f in FEET], axis=1)
    # 5. feet on the ground
    traj = put_on_ground(traj, mode=ground)
    if fps is not None and abs(float(fps) - traj.fps) > 1e-9:
        traj = traj.resample(fps)
    pts = sole_points(traj)
    contacts = np.stack([detect_contacts(pts[f], traj.fps, ground_y=0.0) for f in FEET], axis=1)
    traj.contacts = contacts
    q = kinematic_quality(traj, contacts)
    tgt_feet = {f: pts[f].mean(axis=1) for f in FEET}
    arrays = [traj.root_pos, traj.root_quat] + list(traj.joint_q.values())
    if not all(np.isfinite(a).all() for a in arrays):  # cannot happen for files bvh.py accepts: say so if it does
        raise MappingError(f"{where}: retargeting gave non-finite values (degenerate rest pose?); "
                           "check the mapping and the OFFSETs")
    res = RetargetResult(
        traj=traj, preset=used, mapping=m, up_axis=_axis_name(up), forward_axis=_axis_name(fwd), scale=scale,
        unit=guess_unit(src_leg), source_leg_length=src_leg, quality=q, contacts=contacts,
        source_gait=gait_metrics(src_feet, src_contacts, _snap_fps(bvh.fps)),
        target_gait=gait_metrics(tgt_feet, contacts, traj.fps), skipped_frames=skipped,
        source_frames=bvh.num_frames,
    )
    return res


def put_on_ground(traj: ReferenceTrajectory, mode: str = "per_frame") -> ReferenceTrajectory:
    """Shift the root vertically so the feet stand on y = 0.

    "constant": one shift, the 2nd percentile of the lowest sole point goes to 0.
    "per_frame": then, in every frame where a foot is in contact, the lowest sole point of the
    feet in contact goes to exactly 0; flight frames interpolate the correction linearly.
    "none": unchanged.
    """
    if mode == "none":
        return traj
    if mode not in ("per_frame", "constant"):
        raise ValueError(f"ground mode {mode!r}; expected per_frame, constant or none")
    pts = sole_points(traj)
    low = {f: pts[f][:, :, 1].min(axis=1) for f in FEET}
    lowest = np.minimum(low[FEET[0]], low[FEET[1]])
    shift = -np.percentile(lowest, 2) * np.ones(traj.num_frames)
    if mode == "per_frame":
        c = np.stack([detect_contacts(pts[f], traj.fps, height_m=0.04, ground_y=-shift[0]) for f in FEET], axis=1)
        any_c = c.any(axis=1)
        if any_c.any():
            lc = np.where(c, np.stack([low[f] for f in FEET], axis=1), np.inf).min(axis=1)
            t = np.arange(traj.num_frames)
            shift = np.interp(t, t[any_c], -lc[any_c])
        shift = np.maximum(shift, -lowest)  # never below the ground
    root_pos = traj.root_pos.copy()
    root_pos[:, 1] += shift
    out = ReferenceTrajectory(name=traj.name, fps=traj.fps, root_pos=root_pos, root_quat=traj.root_quat,
                              joint_q=traj.joint_q, loop=traj.loop, source=traj.source,
                              cycle_offset_m=traj.cycle_offset_m, contacts=traj.contacts)
    return out
