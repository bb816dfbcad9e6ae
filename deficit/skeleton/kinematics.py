"""Forward kinematics of the humanoid in numpy (no PyBullet connection needed).

Body frames are the URDF link frames (origin at the joint that carries the body). All URDF joint
origins of the humanoid have zero rpy, so at the rest pose every frame is aligned with the world.
"""
from __future__ import annotations

import numpy as np

from deficit.skeleton.humanoid import HumanoidSpec


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (x, y, z, w) -> (..., 3, 3) rotation matrices."""
    q = np.asarray(q, dtype=float)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    n = x * x + y * y + z * z + w * w
    s = np.where(n > 0, 2.0 / np.where(n > 0, n, 1.0), 0.0)
    xx, yy, zz = x * x * s, y * y * s, z * z * s
    xy, xz, yz = x * y * s, x * z * s, y * z * s
    wx, wy, wz = w * x * s, w * y * s, w * z * s
    m = np.empty(q.shape[:-1] + (3, 3))
    m[..., 0, 0] = 1 - (yy + zz)
    m[..., 0, 1] = xy - wz
    m[..., 0, 2] = xz + wy
    m[..., 1, 0] = xy + wz
    m[..., 1, 1] = 1 - (xx + zz)
    m[..., 1, 2] = yz - wx
    m[..., 2, 0] = xz - wy
    m[..., 2, 1] = yz + wx
    m[..., 2, 2] = 1 - (xx + yy)
    return m


def axis_angle_to_quat(axis: np.ndarray, angle) -> np.ndarray:
    """axis (..., 3) (normalized here; a zero axis gives the identity), angle (...) rad -> (..., 4)."""
    axis = np.asarray(axis, dtype=float)
    n = np.linalg.norm(axis, axis=-1, keepdims=True)
    u = np.where(n > 1e-9, axis / np.maximum(n, 1e-9), 0.0)
    h = 0.5 * np.asarray(angle, dtype=float)[..., None]
    q = np.concatenate([u * np.sin(h), np.cos(h)], axis=-1)
    return np.where(n > 1e-9, q, np.array([0.0, 0.0, 0.0, 1.0]))


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (..., 4) quaternions (x, y, z, w)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    ax, ay, az, aw = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bx, by, bz, bw = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    return np.concatenate([-q[..., :3], q[..., 3:]], axis=-1)


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle, angle in [0, pi]) of unit quaternions (..., 4) -> (..., 3)."""
    q = np.asarray(q, dtype=float)
    q = np.where(q[..., 3:4] < 0, -q, q)
    v = q[..., :3]
    s = np.linalg.norm(v, axis=-1)
    ang = 2.0 * np.arctan2(s, q[..., 3])
    scale = np.where(s > 1e-9, ang / np.maximum(s, 1e-12), 2.0)
    return v * scale[..., None]


def rotvec_to_quat(r: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) of rotation vectors (..., 3)."""
    r = np.asarray(r, dtype=float)
    ang = np.linalg.norm(r, axis=-1)
    half = 0.5 * ang
    k = np.where(ang > 1e-12, np.sin(half) / np.maximum(ang, 1e-12), 0.5)
    return np.concatenate([r * k[..., None], np.cos(half)[..., None]], axis=-1)


def rest_pose(spec: HumanoidSpec) -> list:
    """Joint positions of the rest pose (identity rotations, zero angles), in actuated-joint order."""
    return [np.array([0.0, 0.0, 0.0, 1.0]) if j.kind == "spherical" else 0.0 for j in spec.actuated_joints]


def forward_kinematics(spec: HumanoidSpec, base_pos, base_quat, joint_q) -> tuple[np.ndarray, np.ndarray]:
    """World frames of the 15 links (PyBullet link index order).

    joint_q: list per *actuated* joint (quaternion or angle), as in CharacterState.joint_q.
    Returns pos (15, 3) m and rot (15, 3, 3).
    """
    n = len(spec.joints)
    pos = np.zeros((n, 3))
    rot = np.zeros((n, 3, 3))
    base_R = quat_to_matrix(np.asarray(base_quat, dtype=float))
    base_p = np.asarray(base_pos, dtype=float)
    qmap = {j.name: q for j, q in zip(spec.actuated_joints, joint_q)}
    index = {j.child: j.index for j in spec.joints}
    for j in spec.joints:  # parents come before children in this URDF
        if j.parent == "base":
            Rp, pp = base_R, base_p
        else:
            k = index[j.parent]
            Rp, pp = rot[k], pos[k]
        if j.kind == "spherical":
            Rl = quat_to_matrix(np.asarray(qmap[j.name], dtype=float))
        elif j.kind == "revolute":
            Rl = quat_to_matrix(axis_angle_to_quat(j.axis, float(qmap[j.name])))
        else:
            Rl = np.eye(3)
        pos[j.index] = pp + Rp @ j.origin_m
        rot[j.index] = Rp @ Rl
    return pos, rot


def link_frames_from_pybullet(p, body: int, link_indices: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """World link frames (URDF frames, not COM frames) read in one getLinkStates call."""
    states = p.getLinkStates(body, link_indices, computeForwardKinematics=1)
    pos = np.array([s[4] for s in states])
    quat = np.array([s[5] for s in states])
    return pos, quat_to_matrix(quat)
