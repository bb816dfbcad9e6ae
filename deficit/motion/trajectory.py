"""Reference trajectory: a clip expressed on the character's own joints.

Everything downstream of retargeting (controllers, recorder, report) reads this one type.
World frame Y up, metres, quaternions (x, y, z, w); joint rotations are local (child frame in
parent frame) exactly as PyBullet's resetJointStateMultiDof expects them.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def quat_slerp(q0: np.ndarray, q1: np.ndarray, u: float) -> np.ndarray:
    q0 = np.asarray(q0, dtype=float)
    q1 = np.asarray(q1, dtype=float)
    d = float(np.dot(q0, q1))
    if d < 0.0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + u * (q1 - q0)
        return q / np.linalg.norm(q)
    th = np.arccos(d)
    return (np.sin((1 - u) * th) * q0 + np.sin(u * th) * q1) / np.sin(th)


@dataclass
class ReferenceTrajectory:
    """A clip on the humanoid's joints.

    fps        frames per second of the stored frames
    root_pos   (T, 3) m, position of the base link (pelvis joint origin), world
    root_quat  (T, 4) orientation of the base link, world
    joint_q    joint name -> (T, 4) quaternion (spherical) or (T,) angle in rad (revolute),
               for every actuated joint of the humanoid
    loop       True when the clip is a cycle that may be repeated (walk); the root then advances
               by `cycle_offset_m` each repetition
    """

    name: str
    fps: float
    root_pos: np.ndarray
    root_quat: np.ndarray
    joint_q: dict[str, np.ndarray]
    loop: bool = False
    source: str = ""
    cycle_offset_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    contacts: np.ndarray | None = None  # (T, 2) bool: right foot, left foot on the ground

    @property
    def num_frames(self) -> int:
        return int(self.root_pos.shape[0])

    @property
    def duration_s(self) -> float:
        return (self.num_frames - 1) / self.fps

    def phase(self, t_s: float) -> float:
        """Phase in [0, 1) of time t within the clip (cyclic for looping clips)."""
        d = self.duration_s
        if self.loop:
            return (t_s / d) % 1.0
        return min(max(t_s / d, 0.0), 1.0)

    def pose_at(self, t_s: float):
        """Interpolated (root_pos, root_quat, {joint: q}) at time t (slerp for rotations).

        Looping clips repeat and the root advances by `cycle_offset_m` per cycle; other clips
        hold their last frame after the end.
        """
        d = self.duration_s
        cycles = 0
        if self.loop:
            cycles = int(np.floor(t_s / d))
            t_s = t_s - cycles * d
        t_s = min(max(t_s, 0.0), d)
        f = t_s * self.fps
        i0 = min(int(np.floor(f)), self.num_frames - 1)
        i1 = min(i0 + 1, self.num_frames - 1)
        u = f - i0
        pos = (1 - u) * self.root_pos[i0] + u * self.root_pos[i1] + cycles * self.cycle_offset_m
        quat = quat_slerp(self.root_quat[i0], self.root_quat[i1], u)
        joints = {}
        for name, q in self.joint_q.items():
            if q.ndim == 2:
                joints[name] = quat_slerp(q[i0], q[i1], u)
            else:
                joints[name] = float((1 - u) * q[i0] + u * q[i1])
        return pos, quat, joints
