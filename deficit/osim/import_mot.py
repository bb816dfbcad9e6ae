"""An OpenSim coordinate file (.mot/.sto of a Rajagopal 2016 or gait2392-style model) -> a clip on
the humanoid (`deficit motion import-mot FILE.mot -o OUT.bvh`). No OpenSim needed.

Axes. OpenSim's ground: X forward (walking direction), Y up, Z to the subject's right. The
humanoid (deficit.skeleton.humanoid): Y up, faces +X at zero root rotation, right side +Z -- the
same axes, so no change of basis: at all coordinates zero both stand upright, legs straight down,
arms hanging, feet flat, facing +X, and every rotation below is used as is.

Joints (rotations intrinsic, in the order of the model's CustomJoint TransformAxes, Rz then Rx then
Ry, angles a1, a2, a3 = the coordinates):
    root (pelvis)     Rz(pelvis_tilt) Rx(pelvis_list) Ry(pelvis_rotation)
    chest             Rz(lumbar_extension) Rx(lumbar_bending) Ry(lumbar_rotation)   (identity if absent)
    right_hip         Rz(hip_flexion_r) Rx(hip_adduction_r) Ry(hip_rotation_r)
    left_hip          Rz(hip_flexion_l) Rx(-hip_adduction_l) Ry(-hip_rotation_l)    (the model's
                      left axes are -X and -Y: adduction and internal rotation positive on both sides)
    right/left_knee   hinge about +Z, flexion negative: -knee_angle (Rajagopal, flexion positive)
                      or +knee_angle (gait2392, flexion negative); `knee_flexion="auto"` decides from
                      the sign of the file's median knee angle (a walk is mostly flexed)
    right/left_ankle  Rz(ankle_angle) (dorsiflexion positive; the models' slightly oblique ankle axis
                      is taken as Z; subtalar and mtp angles are not represented)
    right_shoulder    Rz(arm_flex_r) Rx(arm_add_r) Ry(arm_rot_r); left with -arm_add_l, -arm_rot_l
    right/left_elbow  +elbow_flex (hinge about +Z, flexion positive); pro_sup and wrist angles dropped
    neck              identity (no such coordinate)
Arms and lumbar coordinates are optional (gait2392 has no arms); missing ones stay at zero.

Root position. The humanoid's base sits at the hip centres' midpoint (its hips are at the root
origin, 0.0849 m to each side). It is taken from the pelvis pose: p = (pelvis_tx, ty, tz) +
R_pelvis @ c, c = the hip-centre midpoint in the pelvis frame (Rajagopal (-0.0563, -0.0785, 0),
gait2392 (-0.0707, -0.0661, 0) m), times `scale` = the humanoid's leg length (hip to ankle,
0.831 m) over the model's (Rajagopal 0.804, gait2392 0.826 m) unless given. The first frame's
horizontal position goes to x = z = 0, and the clip is then put on the ground with one constant
vertical shift (the 2nd percentile of the lowest sole point to y = 0).

Time. The file's `time` column must increase; the clip's rate is 1 / (median step); a file with
uneven steps is resampled onto that rate; `fps` resamples to a given rate.
"""
from __future__ import annotations

import os

import numpy as np

from .motfile import MotFormatError, MotTable, read_mot

REQUIRED = ("pelvis_tilt", "pelvis_list", "pelvis_rotation", "pelvis_tx", "pelvis_ty", "pelvis_tz",
            "hip_flexion_r", "hip_adduction_r", "hip_rotation_r", "knee_angle_r", "ankle_angle_r",
            "hip_flexion_l", "hip_adduction_l", "hip_rotation_l", "knee_angle_l", "ankle_angle_l")
TRANSLATIONS = ("pelvis_tx", "pelvis_ty", "pelvis_tz")
HUMANOID_LEG_M = 0.421546 + 0.40987  # thigh + shank of the humanoid (deficit.skeleton.humanoid spec)
STYLES = {  # hip-centre midpoint in the pelvis frame (m), leg length hip->ankle (m)
    "rajagopal": {"hip_mid": (-0.056276, -0.07849, 0.0), "leg_m": 0.40796 - 0.0035348 + 0.40},
    "gait2392": {"hip_mid": (-0.0707, -0.0661, 0.0), "leg_m": 0.396 + 0.43},
}


def _rot(seq_angles) -> "np.ndarray":
    """Intrinsic Z, X, Y rotations (T,) each -> (T, 4) quaternions (x, y, z, w)."""
    from scipy.spatial.transform import Rotation

    a = np.stack(seq_angles, axis=1)
    return Rotation.from_euler("ZXY", a).as_quat()


def coordinates_rad(tab: MotTable) -> dict[str, np.ndarray]:
    """Every column but time, rotations in radians (per the header's inDegrees; assumed degrees when
    the header does not say, as OpenSim writes IK results)."""
    deg = tab.in_degrees
    if deg is None:
        deg = True
    out = {}
    for k, lab in enumerate(tab.labels[1:], start=1):
        v = tab.data[:, k]
        out[lab] = v if (lab in TRANSLATIONS or not deg or lab.endswith(("_tx", "_ty", "_tz"))) else np.radians(v)
    return out


def detect_style(q: dict[str, np.ndarray], knee_flexion: str = "auto") -> str:
    if knee_flexion == "positive":
        return "rajagopal"
    if knee_flexion == "negative":
        return "gait2392"
    if knee_flexion != "auto":
        raise ValueError(f"knee_flexion {knee_flexion!r}; expected auto, positive or negative")
    med = float(np.median(np.concatenate([q["knee_angle_r"], q["knee_angle_l"]])))
    return "rajagopal" if med >= 0 else "gait2392"


def mot_to_trajectory(path: str | os.PathLike, fps: float | None = None, knee_flexion: str = "auto",
                      scale: float | None = None, ground: str = "constant", name: str | None = None):
    """Read an OpenSim coordinate file and return (ReferenceTrajectory on the humanoid, info dict)."""
    from scipy.spatial.transform import Rotation

    from deficit.motion.contacts import put_on_ground
    from deficit.motion.trajectory import ReferenceTrajectory

    tab = read_mot(path)
    missing = [c for c in REQUIRED if not tab.has(c)]
    if missing:
        raise MotFormatError(f"{tab.path}: not a Rajagopal/gait2392-style coordinate file: no column(s) "
                             f"{', '.join(missing)}")
    t = tab.time
    if len(t) < 2 or np.any(np.diff(t) <= 0):
        raise MotFormatError(f"{tab.path}: the time column must increase with 2 or more rows")
    q = coordinates_rad(tab)
    dt = float(np.median(np.diff(t)))
    rate = 1.0 / dt
    if abs(round(rate) - rate) < 1e-6 * rate:
        rate = float(round(rate))
    even = np.allclose(np.diff(t), dt, rtol=1e-4, atol=1e-9)
    if fps is not None or not even:
        rate = float(fps) if fps is not None else rate
        n = int(np.floor((t[-1] - t[0]) * rate + 1e-9)) + 1
        tt = t[0] + np.arange(n) / rate
        q = {k: np.interp(tt, t, v) for k, v in q.items()}
        t = tt
    T = len(t)
    z = np.zeros(T)
    g = lambda k: q.get(k, z)  # noqa: E731 (optional coordinates)
    style = detect_style(q, knee_flexion)
    st = STYLES[style]
    s = float(scale) if scale is not None else HUMANOID_LEG_M / st["leg_m"]
    knee_sign = -1.0 if style == "rajagopal" else 1.0

    root_quat = _rot([q["pelvis_tilt"], q["pelvis_list"], q["pelvis_rotation"]])
    Rp = Rotation.from_quat(root_quat)
    pel = np.stack([q["pelvis_tx"], q["pelvis_ty"], q["pelvis_tz"]], axis=1)
    root_pos = s * (pel + Rp.apply(np.asarray(st["hip_mid"])))
    root_pos[:, [0, 2]] -= root_pos[0, [0, 2]]
    jq = {
        "chest": _rot([g("lumbar_extension"), g("lumbar_bending"), g("lumbar_rotation")]),
        "neck": np.tile([0.0, 0.0, 0.0, 1.0], (T, 1)),
        "right_hip": _rot([q["hip_flexion_r"], q["hip_adduction_r"], q["hip_rotation_r"]]),
        "left_hip": _rot([q["hip_flexion_l"], -q["hip_adduction_l"], -q["hip_rotation_l"]]),
        "right_knee": knee_sign * q["knee_angle_r"],
        "left_knee": knee_sign * q["knee_angle_l"],
        "right_ankle": _rot([q["ankle_angle_r"], z, z]),
        "left_ankle": _rot([q["ankle_angle_l"], z, z]),
        "right_shoulder": _rot([g("arm_flex_r"), g("arm_add_r"), g("arm_rot_r")]),
        "left_shoulder": _rot([g("arm_flex_l"), -g("arm_add_l"), -g("arm_rot_l")]),
        "right_elbow": g("elbow_flex_r").copy(),
        "left_elbow": g("elbow_flex_l").copy(),
    }
    from deficit.skeleton.humanoid import humanoid_spec

    names = {j.name for j in humanoid_spec().actuated_joints}
    if set(jq) != names:  # the humanoid's joints changed: this mapping must be revisited
        raise RuntimeError(f"import-mot maps {sorted(jq)}, the humanoid has {sorted(names)}")
    base = name or os.path.splitext(os.path.basename(tab.path))[0]
    traj = ReferenceTrajectory(name=base, fps=rate, root_pos=root_pos, root_quat=root_quat, joint_q=jq,
                               source=os.fspath(path))
    traj = put_on_ground(traj, ground)
    used = [c for c in tab.labels[1:] if c in REQUIRED or c in (
        "lumbar_extension", "lumbar_bending", "lumbar_rotation", "arm_flex_r", "arm_add_r", "arm_rot_r",
        "elbow_flex_r", "arm_flex_l", "arm_add_l", "arm_rot_l", "elbow_flex_l")]
    info = {"file": os.fspath(path), "frames": T, "fps": rate, "duration_s": round((T - 1) / rate, 4),
            "style": style, "knee_flexion": "positive" if style == "rajagopal" else "negative",
            "in_degrees": tab.in_degrees, "scale": round(s, 5), "used": used,
            "ignored": [c for c in tab.labels[1:] if c not in used]}
    return traj, info


def import_mot(path: str | os.PathLike, out: str | os.PathLike, **kw) -> dict:
    """Write the clip of an OpenSim coordinate file as a BVH on the humanoid's skeleton; returns info."""
    from deficit.motion.humanoid_bvh import trajectory_to_bvh

    traj, info = mot_to_trajectory(path, **kw)
    trajectory_to_bvh(traj, out)
    info["out"] = os.fspath(out)
    return info
