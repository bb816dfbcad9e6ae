"""The humanoid's own skeleton as BVH: writing a ReferenceTrajectory on it and reading it back
without retargeting (lossless to 1e-7 degrees with 10 significant digits).

Conventions: URDF joint names, offsets in m, Y up; the root rotates yaw outermost
(ROOT_ROTATION_ORDER), spherical joints Z, Y, X (twist in the middle), hinges one Zrotation channel.
"""
from __future__ import annotations

import os

import numpy as np

from deficit.skeleton.humanoid import STANDING_PELVIS_M, humanoid_spec
from .bvh.data import Bvh, BvhJoint
from .bvh.write import write_bvh
from .trajectory import ReferenceTrajectory, _continuous


# humanoid skeleton BVH conventions
ROOT_ROTATION_ORDER = ("Yrotation", "Zrotation", "Xrotation")  # yaw outermost: no gimbal lock when turning
JOINT_ROTATION_ORDER = ("Zrotation", "Yrotation", "Xrotation")  # twist (Y) in the middle
DEFAULT_ROOT_OFFSET_M = np.array([0.0, STANDING_PELVIS_M, 0.0])
HEAD_TOP_M = np.array([0.0, 0.2775, 0.0])  # neck sphere centre 0.175 + radius 0.1025
TOE_M = np.array([0.1335, -0.05, 0.0])  # front of the sole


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
