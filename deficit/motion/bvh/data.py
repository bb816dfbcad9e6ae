"""A BVH (Biovision Hierarchy) clip in memory: the joint hierarchy, channel values per frame, transforms.

Conventions (the de-facto BVH standard, as MotionBuilder, Blender and CMU files use it):
    * A joint's rotation channels are applied in the order they are listed, as intrinsic
      rotations: CHANNELS 3 Zrotation Xrotation Yrotation means R = Rz(z) · Rx(x) · Ry(y).
      Angles are degrees.
    * A joint's local transform is T(translation) · R, where translation is its OFFSET, except
      that the axes that have a position channel take the channel value instead of the offset
      (MotionBuilder and CMU roots carry absolute positions in their position channels).
    * Lengths are in the file's own unit (cm, inches, m, ...); this package never rescales.
    * Any subset of the six channels, in any order, is allowed per joint (0 to 6 channels).

Quaternions are (x, y, z, w), as PyBullet and scipy use them. Reading: `bvh.parse`; writing: `bvh.write`.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation


CHANNEL_NAMES = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")


class BVHError(ValueError):
    """A malformed BVH file. `file` and `line` (1-based, or None) locate the problem."""

    def __init__(self, file: str | os.PathLike | None, line: int | None, message: str):
        self.file = str(file) if file is not None else "<bvh>"
        self.line = line
        self.detail = message
        where = f"{self.file}:{line}" if line is not None else self.file
        super().__init__(f"{where}: {message}")


@dataclass
class BvhJoint:
    """One joint of a BVH hierarchy.

    name      joint name as written in the file
    parent    index of the parent joint in `Bvh.joints`, -1 for the root
    offset    (3,) offset from the parent joint, file units
    channels  channel names in file order, e.g. ("Zrotation", "Xrotation", "Yrotation")
    end_site  (3,) End Site offset, file units, or None when the joint has no End Site
    """

    name: str
    parent: int
    offset: np.ndarray
    channels: tuple[str, ...] = ()
    end_site: np.ndarray | None = None

    @property
    def rotation_axes(self) -> str:
        """Rotation channel axes in order, e.g. 'ZXY' ('' when the joint has none)."""
        return "".join(c[0] for c in self.channels if c.endswith("rotation"))

    @property
    def position_axes(self) -> str:
        return "".join(c[0] for c in self.channels if c.endswith("position"))


@dataclass
class Bvh:
    """A parsed BVH file.

    joints        joints in file (depth-first) order; joints[0] is the root
    frame_time_s  seconds per frame
    motion        (T, C) float64, channel values per frame in file order (degrees, file units)
    path          file it was read from ("" when built in memory)
    """

    joints: list[BvhJoint]
    frame_time_s: float
    motion: np.ndarray
    path: str = ""
    _col: list[int] = field(default_factory=list, repr=False)
    # 1-based line numbers of the MOTION header ("Frames", "Frame Time", "MOTION") when parsed from text
    lines: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self):
        self.motion = np.asarray(self.motion, dtype=float).reshape(-1, self.num_channels)
        self._col = []
        k = 0
        for j in self.joints:
            self._col.append(k)
            k += len(j.channels)

    # -- basic facts ---------------------------------------------------------------------------
    @property
    def num_channels(self) -> int:
        return int(sum(len(j.channels) for j in self.joints))

    @property
    def num_frames(self) -> int:
        return int(self.motion.shape[0])

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time_s

    @property
    def duration_s(self) -> float:
        return max(self.num_frames - 1, 0) * self.frame_time_s

    @property
    def names(self) -> list[str]:
        return [j.name for j in self.joints]

    def index(self, name: str) -> int:
        for i, j in enumerate(self.joints):
            if j.name == name:
                return i
        raise KeyError(f"{self.path or '<bvh>'}: no joint named {name!r}; joints: {self.names}")

    def frames(self, start: int, stop: int | None = None) -> "Bvh":
        """The same hierarchy with frames [start, stop) only (a copy of those rows of `motion`)."""
        b = Bvh(joints=self.joints, frame_time_s=self.frame_time_s, motion=self.motion[start:stop].copy(),
                path=self.path)
        b.lines = dict(self.lines)
        return b

    def joint(self, name: str) -> BvhJoint:
        return self.joints[self.index(name)]

    def children(self, i: int) -> list[int]:
        return [k for k, j in enumerate(self.joints) if j.parent == i]

    def channel_columns(self, i: int) -> slice:
        """Columns of `motion` holding joint i's channels."""
        return slice(self._col[i], self._col[i] + len(self.joints[i].channels))

    def channel(self, joint: str, channel: str) -> np.ndarray:
        """(T,) values of one channel, e.g. channel('Hips', 'Xposition')."""
        i = self.index(joint)
        chans = self.joints[i].channels
        if channel not in chans:
            raise KeyError(f"joint {joint!r} has no channel {channel!r}; it has {list(chans)}")
        return self.motion[:, self._col[i] + chans.index(channel)]

    # -- transforms ----------------------------------------------------------------------------
    def local_rotations(self, i: int) -> Rotation:
        """Joint i's local rotations over all frames (a scipy Rotation of length T)."""
        j = self.joints[i]
        cols = self.channel_columns(i)
        vals = self.motion[:, cols]
        rot_idx = [k for k, c in enumerate(j.channels) if c.endswith("rotation")]
        T = self.num_frames
        if not rot_idx:
            return Rotation.identity(T)
        axes = "".join(j.channels[k][0] for k in rot_idx)
        ang = vals[:, rot_idx]
        if len(axes) <= 3 and all(axes[k] != axes[k + 1] for k in range(len(axes) - 1)):
            return Rotation.from_euler(axes.upper(), ang, degrees=True)
        r = Rotation.identity(T)
        for k, a in enumerate(axes):
            r = r * Rotation.from_euler(a.upper(), ang[:, k], degrees=True)
        return r

    def local_quats(self, i: int) -> np.ndarray:
        """(T, 4) joint i's local rotation quaternions (x, y, z, w)."""
        return self.local_rotations(i).as_quat()

    def local_translations(self, i: int) -> np.ndarray:
        """(T, 3) joint i's translation in its parent frame (offset, replaced by position channels)."""
        j = self.joints[i]
        out = np.repeat(j.offset[None, :].astype(float), self.num_frames, axis=0)
        c0 = self._col[i]
        for k, c in enumerate(j.channels):
            if c.endswith("position"):
                out[:, "XYZ".index(c[0])] = self.motion[:, c0 + k]
        return out

    def global_transforms(self) -> tuple[np.ndarray, np.ndarray]:
        """World positions (T, J, 3) and rotation matrices (T, J, 3, 3) of every joint frame."""
        T, J = self.num_frames, len(self.joints)
        pos = np.zeros((T, J, 3))
        rot = np.zeros((T, J, 3, 3))
        for i, j in enumerate(self.joints):
            R = self.local_rotations(i).as_matrix()
            t = self.local_translations(i)
            if j.parent < 0:
                pos[:, i] = t
                rot[:, i] = R
            else:
                Rp = rot[:, j.parent]
                pos[:, i] = pos[:, j.parent] + np.einsum("tab,tb->ta", Rp, t)
                rot[:, i] = Rp @ R
        return pos, rot

    def rest_positions(self) -> np.ndarray:
        """(J, 3) joint positions in the rest pose (all rotations zero, root at its OFFSET)."""
        J = len(self.joints)
        pos = np.zeros((J, 3))
        for i, j in enumerate(self.joints):
            pos[i] = j.offset if j.parent < 0 else pos[j.parent] + j.offset
        return pos

    # -- editing -------------------------------------------------------------------------------
    def set_local_rotations(self, i: int, quats: np.ndarray) -> None:
        """Write joint i's rotation channels from (T, 4) quaternions (x, y, z, w).

        Joints with 3 distinct rotation axes take the exact Euler decomposition in their channel
        order; joints with one rotation channel take the twist angle about that axis (the
        swing part is dropped: use it for hinge joints).
        """
        j = self.joints[i]
        quats = np.asarray(quats, dtype=float).reshape(-1, 4)
        if quats.shape[0] != self.num_frames:
            raise ValueError(f"joint {j.name!r}: got {quats.shape[0]} rotations for {self.num_frames} frames")
        axes = j.rotation_axes
        rot_idx = [k for k, c in enumerate(j.channels) if c.endswith("rotation")]
        c0 = self._col[i]
        if len(axes) == 3 and len(set(axes)) == 3:
            import warnings

            with warnings.catch_warnings():  # gimbal lock warning: the decomposition stays exact
                warnings.simplefilter("ignore", UserWarning)
                ang = Rotation.from_quat(quats).as_euler(axes.upper(), degrees=True)
            for k, col in enumerate(rot_idx):
                self.motion[:, c0 + col] = ang[:, k]
        elif len(axes) == 1:
            a = "XYZ".index(axes)
            ang = np.degrees(2.0 * np.arctan2(quats[:, a], quats[:, 3]))
            self.motion[:, c0 + rot_idx[0]] = (ang + 180.0) % 360.0 - 180.0
        elif not axes:
            raise ValueError(f"joint {j.name!r} has no rotation channels")
        else:
            raise ValueError(f"joint {j.name!r}: cannot write rotations into channels {list(j.channels)}; "
                             "use 1 or 3 distinct rotation channels")

    def set_local_translations(self, i: int, xyz: np.ndarray) -> None:
        """Write joint i's position channels from (T, 3) translations (file units)."""
        j = self.joints[i]
        xyz = np.asarray(xyz, dtype=float).reshape(-1, 3)
        c0 = self._col[i]
        for k, c in enumerate(j.channels):
            if c.endswith("position"):
                self.motion[:, c0 + k] = xyz[:, "XYZ".index(c[0])]
