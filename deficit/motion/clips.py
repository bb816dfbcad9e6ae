"""Resolving `--motion` values: a built-in clip name or a path to a BVH (or DeepMimic .txt) file.

    load_motion("walk")                       built-in clip (deficit/assets/motions/walk.bvh)
    load_motion("my_clip.bvh", fps=30)        any BVH: the character's own skeleton is read as is,
                                              others are retargeted (preset detected or given)
    load_motion("humanoid3d_walk.txt")        a DeepMimic motion file

The result is a ReferenceTrajectory on the humanoid, resampled to `fps` when given, with foot
contacts filled in and `loop` set when the last frame repeats the first pose (the root then
advances by the horizontal displacement over the clip each cycle; in-place clips never loop).
"""
from __future__ import annotations

import os

import numpy as np

from .builtins import BUILTIN_NAMES, MOTIONS_DIR
from .bvh.data import BVHError
from .bvh.parse import read_bvh
from .presets import is_humanoid_skeleton, load_mapping_yaml
from .trajectory import ReferenceTrajectory


class MotionError(ValueError):
    """A --motion value that names no built-in clip and no readable file."""


def builtin_path(name: str) -> str:
    """Path of a built-in clip file (it may not exist yet)."""
    return os.path.join(MOTIONS_DIR, f"{name}.bvh")


def available_builtins() -> list[str]:
    return [n for n in BUILTIN_NAMES if os.path.exists(builtin_path(n))]


def resolve_motion_path(name_or_path: str | os.PathLike) -> str:
    """A built-in name -> its file; an existing path -> itself; otherwise MotionError listing valid names."""
    s = os.fspath(name_or_path)
    if s in BUILTIN_NAMES:
        p = builtin_path(s)
        if not os.path.exists(p):
            raise MotionError(f"built-in motion {s!r} is not installed ({p} missing); available: "
                              f"{', '.join(available_builtins()) or 'none'}")
        return p
    if os.path.exists(s):
        if os.path.isdir(s):
            raise MotionError(f"{s}: is a folder; expected a .bvh file or one of {', '.join(BUILTIN_NAMES)}")
        return s
    raise MotionError(f"unknown motion {s!r}: not a built-in name ({', '.join(BUILTIN_NAMES)}) and no such file")


def _mark_loop(traj: ReferenceTrajectory, tol_rad: float = 0.02, min_travel_m: float = 0.1) -> ReferenceTrajectory:
    """Set loop / cycle_offset_m for a locomotion cycle: the last frame repeats the first pose
    (joint angles within tol) and the root has travelled at least min_travel_m horizontally.
    In-place clips (balance, jumping jacks) stay non-looping: after the end they hold the last frame.
    """
    if traj.num_frames < 3:
        return traj
    worst = 0.0
    for q in traj.joint_q.values():
        if q.ndim == 2:
            d = abs(float(np.dot(q[0], q[-1])))
            worst = max(worst, 2 * np.arccos(min(1.0, d)))
        else:
            worst = max(worst, abs(float(q[0] - q[-1])))
    d = abs(float(np.dot(traj.root_quat[0], traj.root_quat[-1])))
    worst = max(worst, 2 * np.arccos(min(1.0, d)))
    dy = abs(float(traj.root_pos[-1, 1] - traj.root_pos[0, 1]))
    travel = float(np.linalg.norm((traj.root_pos[-1] - traj.root_pos[0])[[0, 2]]))
    if worst < tol_rad and dy < 0.01 and travel >= min_travel_m:
        traj.loop = True
        off = traj.root_pos[-1] - traj.root_pos[0]
        off[1] = 0.0
        traj.cycle_offset_m = off
    return traj


def require_frames(bvh) -> None:
    """BVHError (file, the Frames: line) for a clip without frames: nothing to retarget or track."""
    if bvh.num_frames == 0:
        raise BVHError(bvh.path, bvh.lines.get("Frames"), "Frames: 0: the clip has no frames; expected 1 or more")


def _first_seconds(traj: ReferenceTrajectory, max_duration_s: float) -> ReferenceTrajectory:
    """The first max_duration_s (+ WINDOW_PAD_S) seconds of a non-looping clip: its frames, unchanged."""
    from .retarget import WINDOW_PAD_S

    keep = int(np.ceil((float(max_duration_s) + WINDOW_PAD_S) * traj.fps)) + 1
    if traj.loop or keep >= traj.num_frames:
        return traj
    keep = max(keep, 2)
    out = ReferenceTrajectory(
        name=traj.name, fps=traj.fps, root_pos=traj.root_pos[:keep].copy(), root_quat=traj.root_quat[:keep].copy(),
        joint_q={k: v[:keep].copy() for k, v in traj.joint_q.items()}, loop=False, source=traj.source,
        cycle_offset_m=traj.cycle_offset_m, contacts=None if traj.contacts is None else traj.contacts[:keep].copy())
    out.clip_duration_s = traj.duration_s
    return out


def load_motion(name_or_path: str | os.PathLike, fps: float | None = None, preset: str | None = None,
                mapping: str | os.PathLike | None = None, ground: str = "per_frame",
                max_duration_s: float | None = None) -> ReferenceTrajectory:
    """A built-in clip name ('walk' | 'balance' | 'jumping_jack') or a file -> ReferenceTrajectory.

    fps      resample to this rate (frames per second); None keeps the clip's rate
    preset   force a naming preset for retargeting (cmu | motionbuilder | mixamo | daz); None = detect
    mapping  a YAML mapping file (role: source joint) for skeletons no preset covers
    max_duration_s   only the frames an episode of this length needs: a non-looping clip longer than
             max_duration_s + 1 s is cut there *before* retargeting (the whole file is still read
             and checked); `clip_duration_s` then keeps the whole clip's duration. Looping clips
             are always whole (they repeat). None = the whole clip.
    A BVH on the humanoid's own skeleton (as written by `trajectory_to_bvh`) is read without
    retargeting, so it round-trips losslessly. Raises MotionError, BVHError or MappingError.
    """
    from .contacts import FEET, detect_contacts, sole_points
    from .humanoid_bvh import humanoid_bvh_to_trajectory
    from .retarget import retarget

    path = resolve_motion_path(name_or_path)
    base = os.path.splitext(os.path.basename(path))[0]
    if max_duration_s is not None and not float(max_duration_s) > 0:
        raise ValueError(f"max_duration_s must be a positive number of seconds, got {max_duration_s!r}")
    clip_duration_s = None
    if path.lower().endswith(".txt"):
        from .deepmimic import load_deepmimic_motion

        traj = load_deepmimic_motion(path)
    else:
        bvh = read_bvh(path)
        require_frames(bvh)
        if is_humanoid_skeleton(bvh.names) and mapping is None and preset is None:
            traj = humanoid_bvh_to_trajectory(bvh, name=base)
            traj = _mark_loop(traj)  # by content only, whatever the clip is called
            if max_duration_s is not None:
                traj = _first_seconds(traj, max_duration_s)
                clip_duration_s = traj.clip_duration_s
        else:
            m, opts = (None, {})
            lines = None
            if mapping is not None:
                m, opts = load_mapping_yaml(mapping)
                lines = opts.get("lines")
            res = retarget(bvh, preset=preset, mapping=m, ground=ground, up_axis=opts.get("up_axis"),
                           forward_axis=opts.get("forward_axis"), name=base,
                           mapping_file=os.fspath(mapping) if mapping else None, mapping_lines=lines,
                           max_duration_s=max_duration_s)
            traj = res.traj
            if res.source_frames < bvh.num_frames - res.skipped_frames:
                clip_duration_s = (bvh.num_frames - res.skipped_frames - 1) * bvh.frame_time_s
    if fps is not None and abs(float(fps) - traj.fps) > 1e-9:
        traj = traj.resample(float(fps))
    traj.clip_duration_s = clip_duration_s
    if traj.contacts is None:
        pts = sole_points(traj)
        traj.contacts = np.stack([detect_contacts(pts[f], traj.fps, ground_y=0.0) for f in FEET], axis=1)
    return traj


def build_walk_clip(path: str | None = None, cycles: int = 5) -> ReferenceTrajectory:
    """Rebuild the built-in walk.bvh from pybullet_data's humanoid3d_walk.txt (DeepMimic, zlib licence).

    The DeepMimic cycle's last frame does not repeat its first pose (shoulder up to 0.5 rad off);
    `close_loop` spreads that mismatch over the cycle, then `cycles` cycles are written at 30 fps.
    """
    from .deepmimic import deepmimic_motion_path, load_deepmimic_motion
    from .humanoid_bvh import trajectory_to_bvh
    from .trajectory import close_loop, repeat_cycles

    one = load_deepmimic_motion(deepmimic_motion_path("walk"), name="walk")
    one.fps = 30.0  # the file's frame durations are 0.0333329 s: 30 fps within 0.004 %
    one = close_loop(one)
    traj = repeat_cycles(one, cycles)
    traj.source = "pybullet_data/data/motions/humanoid3d_walk.txt"
    trajectory_to_bvh(traj, path or builtin_path("walk"))
    return traj
