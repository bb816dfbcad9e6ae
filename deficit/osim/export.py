"""A stored episode for OpenSim users (`deficit export RESULTS_DIR --episode ID --format sto|mot`).

    sto  the episode's activations from traces/<id>.parquet: an OpenSim storage file (version 1
         header, inDegrees=no), columns `time` and one per muscle (the humanoid's muscle names),
         values in [0, 1]
    mot  the episode's kinematics as OpenSim coordinates of a Rajagopal 2016-style model (degrees,
         translations in m). The stored traces hold no joint angles, so the episode is re-simulated
         from its stored config (plan.json; episodes are deterministic) with a frame callback that
         reads the state at each recorded frame (30 Hz, the traces' times)

Coordinates: the inverse of deficit.osim.import_mot's mapping (same axes, no change of basis):
    pelvis_tilt, pelvis_list, pelvis_rotation   intrinsic Z-X-Y angles of the root quaternion
    pelvis_tx, ty, tz   (root position / scale) - R_pelvis @ hip_mid, scale = humanoid leg length /
                        Rajagopal's (import_mot.STYLES), i.e. the pelvis origin of the model's size
    hip_flexion/adduction/rotation_r            Z-X-Y angles of right_hip; left: (f, -a, -r)
    knee_angle_r/l      -knee (Rajagopal's flexion positive)
    ankle_angle_r/l     the Z angle of the ankle's Z-X-Y decomposition (dorsiflexion positive); the
                        humanoid ankle's other two angles have no Rajagopal coordinate (subtalar is
                        another axis) and are written as ankle_x_r/l, ankle_y_r/l for completeness
    lumbar_extension/bending/rotation           Z-X-Y angles of chest
    arm_flex/add/rot_r  Z-X-Y angles of right_shoulder; left: (f, -a, -r)
    elbow_flex_r/l      the elbow angle
Export then import (import_mot) gives back the same joint rotations (tested); the root's horizontal
start and the ground height are import_mot's choices and are not undone.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .import_mot import HUMANOID_LEG_M, STYLES
from .motfile import write_mot

FORMATS = ("sto", "mot")
COORDINATES = (
    "pelvis_tilt", "pelvis_list", "pelvis_rotation", "pelvis_tx", "pelvis_ty", "pelvis_tz",
    "hip_flexion_r", "hip_adduction_r", "hip_rotation_r", "knee_angle_r", "ankle_angle_r",
    "hip_flexion_l", "hip_adduction_l", "hip_rotation_l", "knee_angle_l", "ankle_angle_l",
    "lumbar_extension", "lumbar_bending", "lumbar_rotation",
    "arm_flex_r", "arm_add_r", "arm_rot_r", "elbow_flex_r", "arm_flex_l", "arm_add_l", "arm_rot_l", "elbow_flex_l",
    "ankle_x_r", "ankle_y_r", "ankle_x_l", "ankle_y_l",
)
TRANSLATIONS = ("pelvis_tx", "pelvis_ty", "pelvis_tz")


class ExportError(ValueError):
    """A user's error for `deficit export` (unknown episode, no traces, ...): one line, exit 2."""


def _zxy(quats: np.ndarray) -> np.ndarray:
    """(T, 4) quaternions (x, y, z, w) -> (T, 3) intrinsic Z, X, Y angles (rad)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(np.asarray(quats, float).reshape(-1, 4)).as_euler("ZXY")


def coordinates_from_poses(root_pos: np.ndarray, root_quat: np.ndarray, joint_q: dict[str, np.ndarray],
                           style: str = "rajagopal") -> dict[str, np.ndarray]:
    """Humanoid poses (root (T,3), (T,4); joint name -> (T,4) quaternions or (T,) angles) -> OpenSim
    coordinates, rotations in radians, translations in m (the model's size)."""
    from scipy.spatial.transform import Rotation

    st = STYLES[style]
    s = HUMANOID_LEG_M / st["leg_m"]
    root_pos = np.asarray(root_pos, float).reshape(-1, 3)
    out: dict[str, np.ndarray] = {}
    p = _zxy(root_quat)
    out["pelvis_tilt"], out["pelvis_list"], out["pelvis_rotation"] = p[:, 0], p[:, 1], p[:, 2]
    pel = root_pos / s - Rotation.from_quat(np.asarray(root_quat, float).reshape(-1, 4)).apply(np.asarray(st["hip_mid"]))
    out["pelvis_tx"], out["pelvis_ty"], out["pelvis_tz"] = pel[:, 0], pel[:, 1], pel[:, 2]
    for side, s_ in (("right", "r"), ("left", "l")):
        sg = 1.0 if side == "right" else -1.0
        h = _zxy(joint_q[f"{side}_hip"])
        out[f"hip_flexion_{s_}"], out[f"hip_adduction_{s_}"], out[f"hip_rotation_{s_}"] = h[:, 0], sg * h[:, 1], sg * h[:, 2]
        out[f"knee_angle_{s_}"] = -np.asarray(joint_q[f"{side}_knee"], float)
        a = _zxy(joint_q[f"{side}_ankle"])
        out[f"ankle_angle_{s_}"], out[f"ankle_x_{s_}"], out[f"ankle_y_{s_}"] = a[:, 0], a[:, 1], a[:, 2]
        sh = _zxy(joint_q[f"{side}_shoulder"])
        out[f"arm_flex_{s_}"], out[f"arm_add_{s_}"], out[f"arm_rot_{s_}"] = sh[:, 0], sg * sh[:, 1], sg * sh[:, 2]
        out[f"elbow_flex_{s_}"] = np.asarray(joint_q[f"{side}_elbow"], float)
    c = _zxy(joint_q["chest"])
    out["lumbar_extension"], out["lumbar_bending"], out["lumbar_rotation"] = c[:, 0], c[:, 1], c[:, 2]
    return {k: out[k] for k in COORDINATES}


def write_coordinates(path, time_s: np.ndarray, coords: dict[str, np.ndarray], name: str = "deficit") -> None:
    """Write coordinates (rad, m) as an OpenSim .mot in degrees."""
    labels = ["time"] + list(coords)
    cols = [np.asarray(time_s, float)] + [v if k in TRANSLATIONS else np.degrees(v) for k, v in coords.items()]
    write_mot(path, labels, np.column_stack(cols), in_degrees=True, name=name)


def write_activations(path, time_s: np.ndarray, names: list[str], activations: np.ndarray, name: str) -> None:
    write_mot(path, ["time"] + list(names), np.column_stack([np.asarray(time_s, float), np.asarray(activations, float)]),
              in_degrees=False, name=name)


# ----------------------------------------------------------------------------------------------
# a stored episode


@dataclass
class Exported:
    path: Path
    rows: int
    columns: int
    what: str
    warnings: list[str]


def _trace_path(root: Path, episode_id: str) -> tuple[str, Path]:
    """The episode's id (a unique prefix of >= 4 characters is enough) and its trace file."""
    tdir = root / "traces"
    p = tdir / f"{episode_id}.parquet"
    if p.is_file():
        return episode_id, p
    have = sorted(q.stem for q in tdir.glob("*.parquet") if not q.name.startswith(".")) if tdir.is_dir() else []
    m = [i for i in have if len(episode_id) >= 4 and i.startswith(episode_id)]
    if len(m) == 1:
        return m[0], tdir / f"{m[0]}.parquet"
    listed = ", ".join(have[:12]) + (f" (+{len(have) - 12} more)" if len(have) > 12 else "")
    raise ExportError(f"{root}: no traces for episode {episode_id!r} (traces/{episode_id}.parquet); "
                      + (f"episodes with traces: {listed}" if have else "this results directory has no traces/"))


def export_sto(results_dir, episode_id: str, out=None) -> Exported:
    from deficit.experiments.fileio import read_traces

    root = Path(results_dir)
    if not root.is_dir():
        raise ExportError(f"{root}: no such results directory")
    eid, tp = _trace_path(root, str(episode_id).strip())
    try:
        tr = read_traces(tp)
    except Exception as e:  # noqa: BLE001 (a truncated or foreign file: the user's problem, one line)
        raise ExportError(f"{tp}: unreadable trace ({e})") from None
    if len(tr.time_s) == 0:
        raise ExportError(f"{tp}: the trace has no rows")
    out = Path(out) if out is not None else Path(f"{eid}_activations.sto")
    out.parent.mkdir(parents=True, exist_ok=True)
    write_activations(out, tr.time_s, tr.muscle_names, tr.activations, name=f"deficit activations {eid}")
    return Exported(out, len(tr.time_s), 1 + len(tr.muscle_names), "activations", [])


class PoseRecorder:
    """A run_episode frame callback that keeps the character's pose at every recorded frame."""

    def __init__(self):
        self.t: list[float] = []
        self.root_pos: list[np.ndarray] = []
        self.root_quat: list[np.ndarray] = []
        self.q: dict[str, list] = {}

    def __call__(self, sim, t_s: float, activation) -> None:
        st = sim.io.read()
        self.t.append(float(t_s))
        self.root_pos.append(np.asarray(st.base_pos, float))
        self.root_quat.append(np.asarray(st.base_quat, float))
        for j, q in zip(sim.io.joints, st.joint_q):
            self.q.setdefault(j.name, []).append(q)

    def coordinates(self) -> dict[str, np.ndarray]:
        return coordinates_from_poses(np.array(self.root_pos), np.array(self.root_quat),
                                      {k: np.array(v) for k, v in self.q.items()})


def export_mot(results_dir, episode_id: str, out=None) -> Exported:
    """Re-simulate the stored episode and write its kinematics as OpenSim coordinates."""
    from deficit.report.render.gif import RenderError
    from deficit.report.render.stored import resolve_episode

    root = Path(results_dir)
    if not root.is_dir():
        raise ExportError(f"{root}: no such results directory")
    try:
        stored = resolve_episode(root, episode_id)
    except RenderError as e:
        raise ExportError(str(e).splitlines()[0]) from None
    cfg = stored.config
    if cfg.model != "humanoid":
        raise ExportError(f"episode {cfg.episode_id()}: model {cfg.model!r} has no OpenSim-style coordinates "
                          "(the .mot export maps the humanoid's joints); --format sto writes its activations")
    rec = PoseRecorder()
    res, warnings = stored.resimulate(rec)
    if not rec.t:
        raise ExportError(f"episode {cfg.episode_id()} ended before its first recorded frame: no kinematics")
    eid = cfg.episode_id()
    out = Path(out) if out is not None else Path(f"{eid}_kinematics.mot")
    out.parent.mkdir(parents=True, exist_ok=True)
    coords = rec.coordinates()
    write_coordinates(out, np.array(rec.t), coords, name=f"deficit kinematics {eid}")
    return Exported(out, len(rec.t), 1 + len(coords), "kinematics (re-simulated)", warnings)


def export_episode(results_dir, episode_id: str, fmt: str = "sto", out=None) -> Exported:
    if fmt not in FORMATS:
        raise ExportError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    return export_sto(results_dir, episode_id, out) if fmt == "sto" else export_mot(results_dir, episode_id, out)


__all__ = ["COORDINATES", "ExportError", "Exported", "PoseRecorder", "coordinates_from_poses", "export_episode",
           "export_mot", "export_sto", "write_activations", "write_coordinates"]
