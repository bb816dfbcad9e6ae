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


def _dot4(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products of (n, 4) arrays, summed left to right as np.dot of two 4-vectors
    (BLAS ddot; checked equal bit for bit in tests/test_fast_paths.py)."""
    return ((a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]) + a[:, 2] * b[:, 2]) + a[:, 3] * b[:, 3]


def quat_slerp_rows(q0: np.ndarray, q1: np.ndarray, u: np.ndarray) -> np.ndarray:
    """quat_slerp of every row of (n, 4) arrays at fractions u (n,): the same elementwise operations
    per row (numpy's ufuncs on arrays are its ufuncs on scalars), so each row is the bits
    quat_slerp(q0[i], q1[i], u[i]) gives."""
    q0 = np.asarray(q0, dtype=float)
    q1 = np.asarray(q1, dtype=float)
    u = np.asarray(u, dtype=float)
    d = _dot4(q0, q1)
    neg = d < 0.0
    q1 = np.where(neg[:, None], -q1, q1)
    d = np.where(neg, -d, d)
    out = np.empty(q0.shape)
    lin = d > 0.9995
    if lin.any():
        a, b, w = q0[lin], q1[lin], u[lin][:, None]
        q = a + w * (b - a)
        out[lin] = q / np.sqrt(_dot4(q, q))[:, None]
    arc = ~lin
    if arc.any():
        a, b, w = q0[arc], q1[arc], u[arc]
        th = np.arccos(d[arc])
        out[arc] = (np.sin((1 - w) * th)[:, None] * a + np.sin(w * th)[:, None] * b) / np.sin(th)[:, None]
    return out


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
    # the whole clip's duration when only its beginning was loaded (clips.load_motion(max_duration_s=));
    # None: the trajectory is the whole clip
    clip_duration_s: float | None = None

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
        """Interpolated (root_pos, root_quat, {joint: q}) at time t (slerp for rotations): `poses_at`
        for one time, the angles of hinges as floats.

        Looping clips repeat and the root advances by `cycle_offset_m` per cycle; other clips
        hold their last frame after the end.
        """
        pos, quat, joints = self.poses_at(np.array([float(t_s)]))
        return pos[0], quat[0], {name: (q[0] if q.ndim == 2 else float(q[0])) for name, q in joints.items()}

    def poses_at(self, t_s: np.ndarray):
        """`pose_at` at every time of t_s (n,) in one batched pass: (root_pos (n, 3), root_quat (n, 4),
        {joint: (n, 4) quaternions or (n,) angles}), each row the bits pose_at(t_s[i]) gives (the
        same operations per element; issue 18: a MASS walk's 13,000 physics-rate samples)."""
        t = np.asarray(t_s, dtype=float)
        d = self.duration_s
        cycles = np.zeros(t.shape, dtype=np.int64)
        if self.loop:
            cycles = np.floor(t / d).astype(np.int64)
            t = t - cycles * d
        t = np.minimum(np.maximum(t, 0.0), d)  # min(max(t, 0), d) of each time (no NaN times)
        f = t * self.fps
        last = self.num_frames - 1
        i0 = np.minimum(np.floor(f).astype(np.int64), last)
        i1 = np.minimum(i0 + 1, last)
        u = f - i0
        uc = u[:, None]
        pos = (1 - uc) * self.root_pos[i0] + uc * self.root_pos[i1] + cycles[:, None] * self.cycle_offset_m
        # the root's and every ball joint's rotations in one slerp over their stacked rows (row-wise
        # operations: each row the bits of its own slerp; issue 18, the recorder's 0.7 ms per frame)
        quats = [self.root_quat] + [q for q in self.joint_q.values() if q.ndim == 2]
        n = len(u)
        s = quat_slerp_rows(np.concatenate([q[i0] for q in quats]), np.concatenate([q[i1] for q in quats]),
                            np.tile(u, len(quats)))
        quat = s[:n]
        joints = {}
        k = 1
        for name, q in self.joint_q.items():
            if q.ndim == 2:
                joints[name] = s[k * n:(k + 1) * n]
                k += 1
            else:
                joints[name] = np.asarray((1 - u) * q[i0] + u * q[i1], dtype=float)
        return pos, quat, joints

    # ------------------------------------------------------------------------------------------
    # derived quantities (added by the motion engineer; existing fields unchanged)

    def times_s(self) -> np.ndarray:
        """(T,) frame times in s."""
        return np.arange(self.num_frames) / self.fps

    def resample(self, fps: float) -> "ReferenceTrajectory":
        """The clip at a new frame rate (slerp for rotations, linear for positions and angles).

        The new clip covers [0, duration]: round(duration * fps) + 1 frames, the last one at the
        clip's end when duration * fps is an integer. Contacts are taken from the nearest frame.
        """
        fps = float(fps)
        if not fps > 0:
            raise ValueError(f"resample: fps must be positive, got {fps}")
        n = int(round(self.duration_s * fps)) + 1
        t = np.minimum(np.arange(n) / fps, self.duration_s)
        return self.sample(t, fps)

    def sample(self, t_s: np.ndarray, fps: float) -> "ReferenceTrajectory":
        """Frames at times t_s (within [0, duration]) as a new trajectory stored at `fps`."""
        from scipy.spatial.transform import Rotation, Slerp

        t_s = np.clip(np.asarray(t_s, dtype=float), 0.0, self.duration_s)
        src_t = self.times_s()
        if self.num_frames == 1:
            idx = np.zeros(len(t_s), dtype=int)
            root_pos = self.root_pos[idx]
            root_quat = self.root_quat[idx]
            joints = {k: v[idx] for k, v in self.joint_q.items()}
        else:
            root_pos = np.stack([np.interp(t_s, src_t, self.root_pos[:, k]) for k in range(3)], axis=1)
            root_quat = Slerp(src_t, Rotation.from_quat(self.root_quat))(t_s).as_quat()
            joints = {}
            for k, q in self.joint_q.items():
                if q.ndim == 2:
                    joints[k] = Slerp(src_t, Rotation.from_quat(q))(t_s).as_quat()
                else:
                    joints[k] = np.interp(t_s, src_t, q)
        contacts = None
        if self.contacts is not None:
            near = np.clip(np.rint(t_s * self.fps).astype(int), 0, self.num_frames - 1)
            contacts = np.asarray(self.contacts)[near]
        return ReferenceTrajectory(
            name=self.name, fps=fps, root_pos=root_pos, root_quat=_continuous(root_quat),
            joint_q={k: (_continuous(v) if v.ndim == 2 else v) for k, v in joints.items()},
            loop=self.loop, source=self.source, cycle_offset_m=np.array(self.cycle_offset_m, dtype=float),
            contacts=contacts, clip_duration_s=self.clip_duration_s,
        )

    def velocities(self) -> dict:
        """Finite-difference velocities (central inside, one-sided at the ends).

        Returns {"root_lin_vel": (T, 3) m/s world, "root_ang_vel": (T, 3) rad/s world,
        "joint_qd": {joint: (T, 3) rad/s in the child frame (PyBullet's convention) or (T,) rad/s}}.
        Looping clips wrap around at the ends (the root offset per cycle is taken into account).
        """
        from scipy.spatial.transform import Rotation

        T = self.num_frames
        if T < 2:
            z = np.zeros((T, 3))
            return {"root_lin_vel": z, "root_ang_vel": z.copy(),
                    "joint_qd": {k: (np.zeros((T, 3)) if v.ndim == 2 else np.zeros(T)) for k, v in self.joint_q.items()}}
        idx = np.arange(T)
        lo = np.maximum(idx - 1, 0)
        hi = np.minimum(idx + 1, T - 1)
        dt = (hi - lo) / self.fps
        pos = self.root_pos
        lin = (pos[hi] - pos[lo]) / dt[:, None]
        R = Rotation.from_quat(self.root_quat)
        ang = (R[hi] * R[lo].inv()).as_rotvec() / dt[:, None]  # world frame
        jqd = {}
        for k, q in self.joint_q.items():
            if q.ndim == 2:
                Q = Rotation.from_quat(q)
                jqd[k] = (Q[lo].inv() * Q[hi]).as_rotvec() / dt[:, None]  # child frame
            else:
                jqd[k] = (q[hi] - q[lo]) / dt
        return {"root_lin_vel": lin, "root_ang_vel": ang, "joint_qd": jqd}

    def joint_q_list(self, frame: int, joint_names: list[str]) -> list:
        """Joint positions of one frame as the list StateIO.reset takes (spec order)."""
        out = []
        for n in joint_names:
            q = self.joint_q[n]
            out.append(np.asarray(q[frame], dtype=float) if q.ndim == 2 else float(q[frame]))
        return out


def horizontal_speed_m_s(start_pos, end_pos, duration_s: float) -> float | None:
    """deficit's walking speed, the one rule (`deficit motion info` and `deficit run --json` both use
    it, as `speed_m_s`): the horizontal distance (X-Z plane; the world is Y up) between the root's
    (the pelvis') start and end positions divided by the elapsed time, m/s. A straight-line
    displacement, not a path length: bobbing up and down counts nothing, nor does walking on the
    spot or back to the start. None when no time elapsed."""
    if not duration_s > 0:
        return None
    d = np.asarray(end_pos, dtype=float) - np.asarray(start_pos, dtype=float)
    return float(np.hypot(d[0], d[2]) / float(duration_s))


def clip_speed_m_s(traj: "ReferenceTrajectory") -> float | None:
    """A clip's own walking speed (`horizontal_speed_m_s` of its root from the first frame to the last
    over its duration). For a looping clip that is one loop cycle: its last frame repeats the first pose
    advanced by `cycle_offset_m`, so this is |cycle_offset_m| / cycle duration, the speed it keeps when
    repeated. An in-place clip (balance, jumping jack) gives about 0."""
    return horizontal_speed_m_s(traj.root_pos[0], traj.root_pos[-1], traj.duration_s)


def _continuous(q: np.ndarray) -> np.ndarray:
    """Flip quaternion signs so consecutive frames lie in the same hemisphere. (T, 4) -> (T, 4)."""
    q = np.array(q, dtype=float, copy=True)
    if len(q) < 2:
        return q
    # The loop "flip q[i] when q[i] . q[i-1] < 0, q[i-1] already flipped" without a Python loop over
    # frames: negating a quaternion negates its dot products exactly, so frame i is flipped iff an odd
    # number of the input's products d[k] = q[k] . q[k-1] are negative for k since the last frame
    # whose product is 0 (or NaN), where the loop leaves the frame as it is.
    T = len(q)
    d = np.einsum("ij,ij->i", q[1:], q[:-1])
    neg = np.concatenate([[0], np.cumsum(d < 0)])
    reset = np.concatenate([[True], (d == 0) | np.isnan(d)])
    last = np.maximum.accumulate(np.where(reset, np.arange(T), 0))
    flip = (neg - neg[last]) % 2 == 1
    q[flip] = -q[flip]
    return q


def close_loop(traj: ReferenceTrajectory) -> ReferenceTrajectory:
    """Make the last frame repeat the first pose by spreading the mismatch linearly over the clip.

    Each rotation q(t) becomes q(t) · exp(u · log(q(T)^-1 q(0))) with u = t / T (hinge angles and
    root height likewise), so the clip loops without a jump. The horizontal root displacement
    over the clip is kept and becomes `cycle_offset_m`; the root heading mismatch is spread too.
    """
    from scipy.spatial.transform import Rotation

    T = traj.num_frames
    u = (np.arange(T) / (T - 1))[:, None]

    def fix_rot(q):
        R = Rotation.from_quat(q)
        delta = (R[-1].inv() * R[0]).as_rotvec()
        return _continuous((R * Rotation.from_rotvec(u * delta[None, :])).as_quat())

    joints = {k: (fix_rot(v) if v.ndim == 2 else v + u[:, 0] * (v[0] - v[-1])) for k, v in traj.joint_q.items()}
    root_pos = traj.root_pos.copy()
    root_pos[:, 1] += u[:, 0] * (root_pos[0, 1] - root_pos[-1, 1])
    off = root_pos[-1] - root_pos[0]
    off[1] = 0.0
    return ReferenceTrajectory(name=traj.name, fps=traj.fps, root_pos=root_pos, root_quat=fix_rot(traj.root_quat),
                               joint_q=joints, loop=True, source=traj.source, cycle_offset_m=off,
                               contacts=traj.contacts)


def repeat_cycles(traj: ReferenceTrajectory, cycles: int) -> ReferenceTrajectory:
    """`cycles` repetitions of a looping clip in one trajectory (root advancing by cycle_offset_m).

    The seam frames are not duplicated: (T - 1) * cycles + 1 frames.
    """
    if cycles < 1:
        raise ValueError(f"cycles must be >= 1, got {cycles}")
    n = traj.num_frames - 1
    idx = np.concatenate([np.arange(n)] * cycles + [[n]])
    k = np.concatenate([np.full(n, c) for c in range(cycles)] + [[cycles - 1]])
    root_pos = traj.root_pos[idx] + k[:, None] * np.asarray(traj.cycle_offset_m)[None, :]
    return ReferenceTrajectory(
        name=traj.name, fps=traj.fps, root_pos=root_pos, root_quat=_continuous(traj.root_quat[idx]),
        joint_q={j: (_continuous(v[idx]) if v.ndim == 2 else v[idx]) for j, v in traj.joint_q.items()},
        loop=True, source=traj.source, cycle_offset_m=np.asarray(traj.cycle_offset_m) * cycles,
        contacts=None if traj.contacts is None else np.asarray(traj.contacts)[idx],
    )
