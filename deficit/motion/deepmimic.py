"""DeepMimic motion clips (pybullet_data/data/motions/humanoid3d_*.txt) <-> ReferenceTrajectory.

File format (JSON): {"Loop": "wrap" | "none", "Frames": [[...44 numbers...], ...]}; each frame is

    [0]      duration of this frame in s (the last frame's is 0)
    [1:4]    root position (x, y, z), Y up, metres (already at the humanoid's 0.25 scale)
    [4:8]    root rotation, quaternion (w, x, y, z)           <- w first in the file!
    [8:12]   chest (w, x, y, z)        [12:16] neck (w, x, y, z)
    [16:20]  right hip                 [20]    right knee (rad)
    [21:25]  right ankle               [25:29] right shoulder      [29] right elbow (rad)
    [30:34]  left hip                  [34]    left knee (rad)
    [35:39]  left ankle                [39:43] left shoulder       [43] left elbow (rad)

Joint rotations are local (child in parent), exactly what PyBullet's resetJointStateMultiDof takes
for the humanoid (DeepMimic's own pybullet env feeds them straight through). A "wrap" clip is a
cycle: DeepMimic advances the root by (last root position - first root position) per cycle; we
store that as `cycle_offset_m`.
"""
from __future__ import annotations

import json
import os

import numpy as np

from .trajectory import ReferenceTrajectory, quat_slerp

# (joint name, kind, first column) in file order
FRAME_LAYOUT: list[tuple[str, str, int]] = [
    ("chest", "spherical", 8),
    ("neck", "spherical", 12),
    ("right_hip", "spherical", 16),
    ("right_knee", "revolute", 20),
    ("right_ankle", "spherical", 21),
    ("right_shoulder", "spherical", 25),
    ("right_elbow", "revolute", 29),
    ("left_hip", "spherical", 30),
    ("left_knee", "revolute", 34),
    ("left_ankle", "spherical", 35),
    ("left_shoulder", "spherical", 39),
    ("left_elbow", "revolute", 43),
]
FRAME_SIZE = 44


def deepmimic_motion_path(name: str = "walk") -> str:
    """Path of a clip shipped in pybullet_data, e.g. name="walk" -> .../humanoid3d_walk.txt."""
    import pybullet_data

    path = os.path.join(pybullet_data.getDataPath(), "data", "motions", f"humanoid3d_{name}.txt")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: no DeepMimic clip named {name!r}")
    return path


def _wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    out = np.concatenate([q[..., 1:4], q[..., :1]], axis=-1)
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def _xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    return np.concatenate([q[..., 3:4], q[..., :3]], axis=-1)


def _make_continuous(q: np.ndarray) -> np.ndarray:
    """Flip quaternion signs so consecutive frames are in the same hemisphere."""
    q = q.copy()
    for i in range(1, len(q)):
        if np.dot(q[i], q[i - 1]) < 0:
            q[i] = -q[i]
    return q


def _resample(frames: np.ndarray, times: np.ndarray, dt: float) -> np.ndarray:
    """Resample frames (T, 44) given at `times` onto a uniform grid of step dt (slerp/lerp)."""
    n = int(round(times[-1] / dt)) + 1
    grid = np.minimum(np.arange(n) * dt, times[-1])
    out = np.zeros((n, FRAME_SIZE))
    for k, t in enumerate(grid):
        i0 = int(np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2))
        u = float(np.clip((t - times[i0]) / max(times[i0 + 1] - times[i0], 1e-12), 0.0, 1.0))
        a, b = frames[i0], frames[i0 + 1]
        f = (1 - u) * a + u * b  # positions and hinge angles
        for col in [4] + [c for _, kind, c in FRAME_LAYOUT if kind == "spherical"]:
            qa, qb = _wxyz_to_xyzw(a[col : col + 4]), _wxyz_to_xyzw(b[col : col + 4])
            f[col : col + 4] = _xyzw_to_wxyz(quat_slerp(qa, qb, u))
        f[0] = dt
        out[k] = f
    out[-1, 0] = 0.0
    return out


def load_deepmimic_motion(path: str, name: str | None = None) -> ReferenceTrajectory:
    """Read a DeepMimic clip into a ReferenceTrajectory (quaternions converted to x, y, z, w).

    Frames with unequal durations are resampled onto a uniform grid (step = median duration).
    """
    with open(path) as fh:
        data = json.load(fh)
    frames = np.asarray(data["Frames"], dtype=float)
    if frames.ndim != 2 or frames.shape[1] != FRAME_SIZE or len(frames) < 2:
        raise ValueError(f"{path}: expected a list of >=2 frames of {FRAME_SIZE} numbers, got {frames.shape}")
    durations = frames[:-1, 0]
    if np.any(durations <= 0):
        raise ValueError(f"{path}: non-positive frame duration")
    dt = float(np.median(durations))
    if np.max(np.abs(durations - dt)) > 1e-6:
        times = np.concatenate([[0.0], np.cumsum(durations)])
        frames = _resample(frames, times, dt)
    loop = str(data.get("Loop", "none")).lower() == "wrap"
    root_pos = frames[:, 1:4].copy()
    root_quat = _make_continuous(_wxyz_to_xyzw(frames[:, 4:8]))
    joint_q: dict[str, np.ndarray] = {}
    for jname, kind, col in FRAME_LAYOUT:
        if kind == "spherical":
            joint_q[jname] = _make_continuous(_wxyz_to_xyzw(frames[:, col : col + 4]))
        else:
            joint_q[jname] = frames[:, col].copy()
    offset = (root_pos[-1] - root_pos[0]) if loop else np.zeros(3)
    if name is None:
        base = os.path.splitext(os.path.basename(path))[0]
        name = base[len("humanoid3d_") :] if base.startswith("humanoid3d_") else base
    return ReferenceTrajectory(
        name=name,
        fps=1.0 / dt,
        root_pos=root_pos,
        root_quat=root_quat,
        joint_q=joint_q,
        loop=loop,
        source=f"DeepMimic motion {os.path.basename(path)} (pybullet_data, zlib licence)",
        cycle_offset_m=np.asarray(offset, dtype=float),
    )


def trajectory_to_frames(traj: ReferenceTrajectory) -> np.ndarray:
    """(T, 44) DeepMimic frame array of a trajectory (inverse of the loader's conversion)."""
    T = traj.num_frames
    frames = np.zeros((T, FRAME_SIZE))
    frames[:, 0] = 1.0 / traj.fps
    frames[-1, 0] = 0.0
    frames[:, 1:4] = traj.root_pos
    frames[:, 4:8] = _xyzw_to_wxyz(traj.root_quat)
    for jname, kind, col in FRAME_LAYOUT:
        if jname not in traj.joint_q:
            raise KeyError(f"trajectory {traj.name!r} has no joint {jname!r}")
        q = np.asarray(traj.joint_q[jname], dtype=float)
        if kind == "spherical":
            if q.shape != (T, 4):
                raise ValueError(f"joint {jname}: expected ({T}, 4) quaternions, got {q.shape}")
            frames[:, col : col + 4] = _xyzw_to_wxyz(q)
        else:
            if q.shape != (T,):
                raise ValueError(f"joint {jname}: expected ({T},) angles, got {q.shape}")
            frames[:, col] = q
    return frames


def trajectory_to_deepmimic(traj: ReferenceTrajectory, path: str) -> None:
    """Write a trajectory as a DeepMimic motion file (Loop "wrap" for looping clips)."""
    frames = trajectory_to_frames(traj)
    data = {"Loop": "wrap" if traj.loop else "none", "Frames": [[float(f"{v:.10f}") for v in fr] for fr in frames]}
    with open(path, "w") as fh:
        json.dump(data, fh, indent=0)
