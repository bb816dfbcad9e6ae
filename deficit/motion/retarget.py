"""Retargeting a BVH skeleton onto the humanoid.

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

Roles, bone ends, axes and units of the source: `source_skeleton`; contacts, ground and the
quality check: `contacts`; the humanoid's own skeleton as BVH: `humanoid_bvh`.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from deficit.skeleton.humanoid import humanoid_spec
from .bvh.data import Bvh
from .presets import MappingError
from .trajectory import ReferenceTrajectory, _continuous
from .humanoid_bvh import HEAD_TOP_M, _snap_fps
from .contacts import FEET, Quality, detect_contacts, gait_metrics, kinematic_quality, put_on_ground, sole_points
from .source_skeleton import (
    _AXES, BONE_END, SEGMENT_ROLE, _axis_name, _frame, _snap, guess_unit, leading_reference_pose, resolve_mapping,
)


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
WINDOW_PAD_S = 1.0  # max_duration_s: frames retargeted past the requested end (ground, contacts, filters)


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
    if not all(np.isfinite(a).all() for a in arrays):  # cannot happen for files bvh/parse.py accepts: say so if it does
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
