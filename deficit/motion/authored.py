"""Keyframed clips authored by us: single-leg balance and jumping jacks (issue 3, section 4).

How they are made (also in motions/README.md):
  * A few key poses are written by hand as joint angles of the humanoid (hip flexion about +Z,
    right-hip abduction about -X, left about +X, knee flexion negative about +Z, shoulder
    abduction about -X right / +X left) plus task-space targets: where each supporting foot is
    (flat on the ground), where the centre of mass must be over the ground, and how high the
    pelvis is.
  * Every frame (60 fps) the task targets and the free joints are interpolated with a smooth
    (cosine / minimum-jerk) blend, and a small inverse-kinematics solve (our own forward
    kinematics, scipy least squares) places the root and the supporting legs so that the
    supporting feet stay exactly planted and flat and the centre of mass is where the support
    needs it: over the middle of the right foot during the single-leg stance, between the
    feet otherwise. In the jumping jack's flight phases the centre of mass follows the ballistic
    parabola given by the take-off velocity of a constant-acceleration push.
  * Jumping jack details that a torque-only tracking controller needs (measured, see
    deficit.control.layers.tracking): the push runs from a 0.14 m crouch and ends with the knees still
    bent (pelvis 0.04 m below standing; a push ending on straight legs kicks the feet backward
    and pitches the body forward), the legs tuck a little in flight (knees +0.6 rad at mid-flight,
    hips half of that) so the feet clearly leave the ground, and the arms rise during the
    feet-apart push with a growing speed (to half way at take-off, the rest in flight) so they do
    not decelerate, and unload the legs, before take-off; they are lowered only from take-off.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.optimize import least_squares

from deficit.skeleton.dynamics import GRAVITY, Kinematics
from deficit.skeleton.kinematics import rotvec_to_quat
from deficit.skeleton.humanoid import SOLE_POINT_M as SOLE_POINT  # middle of the sole, foot frame
from deficit.skeleton.humanoid import humanoid_spec
from deficit.motion.trajectory import ReferenceTrajectory

FPS = 60.0
HIP_Z = 0.084887
LEGS = {
    "right": ("right_hip", "right_knee", "right_ankle"),
    "left": ("left_hip", "left_knee", "left_ankle"),
}
SPHERICAL = ["chest", "neck", "right_hip", "right_ankle", "right_shoulder", "left_hip", "left_ankle", "left_shoulder"]
REVOLUTE = ["right_knee", "right_elbow", "left_knee", "left_elbow"]
ALL_JOINTS = SPHERICAL + REVOLUTE


def _rv(x=0.0, y=0.0, z=0.0) -> np.ndarray:
    return np.array([x, y, z], dtype=float)


def neutral_angles() -> dict:
    """Joint 'angles': rotation vectors (child frame in parent) for spherical, floats for hinges."""
    d = {n: _rv() for n in SPHERICAL}
    d.update({n: 0.0 for n in REVOLUTE})
    return d


def _smooth(u: float) -> float:
    """Minimum-jerk blend 0..1."""
    u = min(max(u, 0.0), 1.0)
    return u * u * u * (10 - 15 * u + 6 * u * u)


def _blend_angles(a: dict, b: dict, u: float) -> dict:
    out = {}
    for n in ALL_JOINTS:
        out[n] = (1 - u) * np.asarray(a[n]) + u * np.asarray(b[n]) if n in SPHERICAL else (1 - u) * a[n] + u * b[n]
    return out


@dataclass
class PoseTarget:
    """Task-space targets of one frame."""

    angles: dict  # all joints; supporting legs are only the IK's starting guess
    support: tuple  # subset of ("right", "left") planted feet
    feet: dict  # leg -> (3,) world position of the sole middle point
    com_xz: np.ndarray | None  # target COM (x, z) over the ground
    root_y: float | None
    root_xz_guess: np.ndarray


class _IK:
    """Root position + supporting-leg joints so feet are planted flat and the COM is on target."""

    def __init__(self):
        self.kin = Kinematics(humanoid_spec())

    def q_list(self, angles: dict) -> list:
        out = []
        for n in self.kin.act_names:
            v = angles[n]
            out.append(rotvec_to_quat(np.asarray(v)) if n in SPHERICAL else float(v))
        return out

    def fk(self, root, angles):
        return self.kin.fk(root, np.array([0, 0, 0, 1.0]), self.q_list(angles))

    def solve(self, tgt: PoseTarget, x0: np.ndarray | None = None):
        legs = list(tgt.support)
        base = dict(tgt.angles)
        ref = np.concatenate(
            [np.concatenate([np.asarray(base[h]), [base[k]], np.asarray(base[a])]) for h, k, a in (LEGS[l] for l in legs)]
        ) if legs else np.zeros(0)
        root_y0 = tgt.root_y if tgt.root_y is not None else 0.87
        if x0 is None:
            x0 = np.concatenate([[tgt.root_xz_guess[0], root_y0, tgt.root_xz_guess[1]], ref])
        kb = self.kin.body_index

        def unpack(x):
            ang = dict(base)
            i = 3
            for l in legs:
                h, k, a = LEGS[l]
                ang[h] = x[i:i + 3]
                ang[k] = float(x[i + 3])
                ang[a] = x[i + 4:i + 7]
                i += 7
            return x[:3], ang

        def resid(x):
            root, ang = unpack(x)
            F = self.fk(root, ang)
            r = []
            for l in legs:
                fb = kb[LEGS[l][2]]
                sole = F.pos[fb] + F.R[fb] @ SOLE_POINT
                r.append(10.0 * (sole - tgt.feet[l]))
                # flat and facing +X: foot frame equals the world frame
                Rf = F.R[fb]
                r.append(3.0 * np.array([Rf[1, 0], Rf[1, 2], Rf[0, 2]]))
            if tgt.com_xz is not None:
                c = F.com_total
                r.append(10.0 * (c[[0, 2]] - tgt.com_xz))
            if tgt.root_y is not None:
                r.append([10.0 * (root[1] - tgt.root_y)])
            r.append(0.05 * (x[3:] - ref))
            # keep knees bent (negative) smoothly: penalize hyperextension
            for l in legs:
                k = ang[LEGS[l][1]]
                r.append([5.0 * max(k, 0.0)])
            return np.concatenate([np.atleast_1d(np.asarray(v, float)) for v in r])

        sol = least_squares(resid, x0, method="lm", xtol=1e-10, ftol=1e-10, max_nfev=400)
        root, ang = unpack(sol.x)
        return root, ang, sol.x


def _stand_feet(width: float = HIP_Z, x: float = 0.045) -> dict:
    return {"right": np.array([x, 0.0, width]), "left": np.array([x, 0.0, -width])}


def _build(name: str, times: np.ndarray, targets, ballistic: dict | None = None, source: str = "") -> ReferenceTrajectory:
    """Solve every frame's IK (warm-started) and pack a ReferenceTrajectory."""
    ik = _IK()
    T = len(times)
    root_pos = np.zeros((T, 3))
    joints = {n: np.zeros((T, 4)) if n in SPHERICAL else np.zeros(T) for n in ALL_JOINTS}
    contacts = np.zeros((T, 2), dtype=bool)
    x_prev = {}
    for i, tgt in enumerate(targets):
        key = tgt.support
        if tgt.support:
            x0 = x_prev.get(key)
            root, ang, x = ik.solve(tgt, x0)
            x_prev[key] = x
        else:
            ang = tgt.angles
            root = np.array([tgt.root_xz_guess[0], 0.0, tgt.root_xz_guess[1]])
            F = ik.fk(root, ang)
            c = F.com_total
            com_target = ballistic[i]
            root = root + (com_target - c)
        root_pos[i] = root
        for n in ALL_JOINTS:
            joints[n][i] = rotvec_to_quat(np.asarray(ang[n])) if n in SPHERICAL else ang[n]
        contacts[i] = ["right" in tgt.support, "left" in tgt.support]
    # quaternion sign continuity
    for n in SPHERICAL:
        q = joints[n]
        for i in range(1, T):
            if np.dot(q[i], q[i - 1]) < 0:
                q[i] = -q[i]
    root_quat = np.tile([0.0, 0.0, 0.0, 1.0], (T, 1))
    return ReferenceTrajectory(
        name=name, fps=FPS, root_pos=root_pos, root_quat=root_quat, joint_q=joints, loop=False,
        source=source, contacts=contacts,
    )


# ------------------------------------------------------------------------------------------------
# balance


BALANCE_TIMES = {  # phase boundaries, seconds
    "stand": 0.0, "shift": 0.6, "lift": 2.0, "hold": 3.2, "lower": 6.7, "unshift": 7.9, "end": 9.3, "final": 9.9,
}


@lru_cache(maxsize=4)
def balance_clip(hip_flex_deg: float = 35.0, knee_flex_deg: float = 90.0, hold_s: float = 3.5) -> ReferenceTrajectory:
    """Stand, shift the COM over the right foot, raise the left foot (hip and knee flexed), hold,
    lower, shift back, stand."""
    tb = dict(BALANCE_TIMES)
    shift = tb["hold"] - tb["lift"]
    tb["lower"] = tb["hold"] + hold_s
    tb["unshift"] = tb["lower"] + shift
    tb["end"] = tb["unshift"] + 1.4
    tb["final"] = tb["end"] + 0.6
    feet = _stand_feet()
    mid = 0.5 * (feet["right"] + feet["left"])
    com_center = np.array([mid[0], 0.0])
    com_right = np.array([feet["right"][0], feet["right"][2]])
    stand = neutral_angles()
    stand["right_knee"] = stand["left_knee"] = -0.12  # soft knees
    raised = dict(stand)
    raised["left_hip"] = _rv(z=np.radians(hip_flex_deg))
    raised["left_knee"] = -np.radians(knee_flex_deg)
    raised["left_ankle"] = _rv(z=np.radians(10.0))
    root_y = 0.872
    ik = _IK()
    # left-leg angles when planted with the COM over the right foot (start of lift / end of lower)
    planted = PoseTarget(stand, ("right", "left"), feet, com_right, root_y, np.array([mid[0] - 0.045, 0.0]))
    _, planted_ang, _ = ik.solve(planted)

    times = np.arange(0.0, tb["final"] + 1e-9, 1.0 / FPS)
    targets = []
    for t in times:
        if t < tb["shift"] or t >= tb["end"]:
            tg = PoseTarget(stand, ("right", "left"), feet, com_center, root_y, np.zeros(2))
        elif t < tb["lift"]:
            u = _smooth((t - tb["shift"]) / (tb["lift"] - tb["shift"]))
            tg = PoseTarget(stand, ("right", "left"), feet, (1 - u) * com_center + u * com_right, root_y, np.zeros(2))
        elif t < tb["lower"]:
            u = _smooth((t - tb["lift"]) / (tb["hold"] - tb["lift"]))
            ang = _blend_angles(planted_ang, raised, u)
            tg = PoseTarget(ang, ("right",), feet, com_right, root_y, np.zeros(2))
        elif t < tb["unshift"]:
            u = _smooth((t - tb["lower"]) / (tb["unshift"] - tb["lower"]))
            ang = _blend_angles(raised, planted_ang, u)
            tg = PoseTarget(ang, ("right",), feet, com_right, root_y, np.zeros(2))
        else:
            u = _smooth((t - tb["unshift"]) / (tb["end"] - tb["unshift"]))
            tg = PoseTarget(stand, ("right", "left"), feet, (1 - u) * com_right + u * com_center, root_y, np.zeros(2))
        targets.append(tg)
    traj = _build("balance", times, targets, source="authored: deficit.motion.authored.balance_clip (keyframes + IK)")
    traj.phases = tb  # type: ignore[attr-defined]
    return traj


# ------------------------------------------------------------------------------------------------
# jumping jack


@lru_cache(maxsize=4)
def jumping_jack_clip(reps: int = 3, crouch_m: float = 0.14, push_s: float = 0.28, feet_apart_z: float = 0.30,
                      shoulder_deg: float = 160.0, takeoff_drop_m: float = 0.04,
                      tuck_rad: float = 0.6) -> ReferenceTrajectory:
    """Jumping jacks: crouch, constant-acceleration push, flight (feet apart, arms up), land with
    knees flexed; then the same back to feet together, arms down. `reps` repetitions."""
    together = _stand_feet()
    apart = _stand_feet(feet_apart_z)
    # take-off and touch-down with the knees still bent (pelvis `takeoff_drop_m` below standing):
    # a push that ends on straight legs has huge joint speeds near the singular knee and kicks
    # the feet back as it leaves the ground
    stroke = crouch_m - takeoff_drop_m
    v_to = 2.0 * stroke / push_s  # take-off speed of a push from rest at constant acceleration
    t_flight = 2.0 * v_to / GRAVITY
    absorb_s = 2.0 * stroke / v_to  # decelerate to rest over the same stroke
    settle_s = 0.25
    ik = _IK()
    root_stand = 0.878
    # straight-ish standing heights with feet together and apart (soft knees)
    arms_down = neutral_angles()
    base = dict(arms_down)
    base["right_knee"] = base["left_knee"] = -0.15
    base["right_elbow"] = base["left_elbow"] = 0.15
    up = dict(base)
    a = np.radians(shoulder_deg)
    up["right_shoulder"] = _rv(x=-a)
    up["left_shoulder"] = _rv(x=a)
    # estimate pelvis height at take-off / touch-down for each foot placement
    def solve_h(feet, y, arms):
        tg = PoseTarget(arms, ("right", "left"), feet, np.array([0.045, 0.0]), y, np.zeros(2))
        return ik.solve(tg)
    y_top = {"together": root_stand, "apart": 0.848}
    arm_push, arm_land = 0.5, 0.85  # arm level (0 down, 1 up) at take-off and touch-down of the apart hop
    feet_of = {"together": together, "apart": apart}

    # event list: (t_start, duration, kind, info)
    segs = []
    t = 0.0
    segs.append((t, 0.6, "stand", "together"))
    t += 0.6
    segs.append((t, 0.45, "crouch", "together"))
    t += 0.45
    state = "together"
    arms_up = False
    for r in range(2 * reps):
        nxt = "apart" if state == "together" else "together"
        segs.append((t, push_s, "push", (state, nxt)))
        t += push_s
        segs.append((t, t_flight, "flight", (state, nxt)))
        t += t_flight
        segs.append((t, absorb_s, "absorb", (state, nxt)))
        t += absorb_s
        if r < 2 * reps - 1:
            segs.append((t, settle_s, "settle", nxt))
            t += settle_s
        state = nxt
    segs.append((t, 0.6, "rise", "together"))
    t += 0.6
    segs.append((t, 0.6, "stand", "together"))
    t += 0.6
    total = t

    times = np.arange(0.0, total + 1e-9, 1.0 / FPS)
    targets, ballistic = [], {}
    arms_level = 0.0  # 0 down, 1 up
    # we need the pose (joint angles) at take-off and touch-down to interpolate the flight
    takeoff_cache = {}

    def stance_target(feet_key, y, arm_u, com=np.array([0.045, 0.0])):
        ang = _blend_angles(base, up, arm_u)
        return PoseTarget(ang, ("right", "left"), feet_of[feet_key], com, y, np.zeros(2))

    for i, tt in enumerate(times):
        seg = next(s for s in reversed(segs) if s[0] <= tt + 1e-9)
        t0, dur, kind, info = seg
        u = min(max((tt - t0) / dur, 0.0), 1.0)
        if kind == "stand":
            tg = stance_target(info, y_top[info], 0.0)
        elif kind == "crouch":
            tg = stance_target(info, y_top[info] - crouch_m * _smooth(u), 0.0)
        elif kind == "settle":
            arm = 1.0 if info == "apart" else 0.0
            tg = stance_target(info, y_top[info] - crouch_m, arm)
        elif kind == "push":
            frm, to = info
            s = u * u  # constant acceleration from rest
            # arms rise during the push with a growing speed (constant angular acceleration), so they
            # never decelerate (and unload the legs) before take-off; they finish rising in flight
            arm = 1.0 if frm == "apart" else arm_push * u * u
            tg = stance_target(frm, y_top[frm] - crouch_m + stroke * s, arm)
        elif kind == "flight":
            frm, to = info
            arm0 = arm_push if to == "apart" else 1.0
            arm1 = arm_land if to == "apart" else 0.5  # lower the arms only from take-off
            # (feet-together hop: half way down in flight, starting and ending at rest)
            arm = arm0 + (arm1 - arm0) * ((1 - (1 - u) ** 2) if to == "apart" else u * u * (3 - 2 * u))
            # joints blend from the take-off pose to the touch-down pose
            key0 = ("to", frm, to)
            if key0 not in takeoff_cache:
                r0, a0, _ = ik.solve(stance_target(frm, y_top[frm] - takeoff_drop_m, arm0))
                r1, a1, _ = ik.solve(stance_target(to, y_top[to] - takeoff_drop_m, arm1))
                c0 = ik.fk(r0, a0).com_total
                c1 = ik.fk(r1, a1).com_total
                takeoff_cache[key0] = (r0, a0, r1, a1, c0, c1)
            r0, a0, r1, a1, c0, c1 = takeoff_cache[key0]
            ang = _blend_angles(a0, a1, _smooth(u))
            # tuck the legs a little in flight (knees flex, hips flex half as much so the feet stay
            # under the body): the feet clearly leave the ground even if the push falls short
            tk = tuck_rad * np.sin(np.pi * u)
            for side in ("right", "left"):
                ang[f"{side}_knee"] = ang[f"{side}_knee"] - tk
                ang[f"{side}_hip"] = np.asarray(ang[f"{side}_hip"]) + _rv(z=0.5 * tk)
            # arms follow their own schedule
            arm_ang = _blend_angles(base, up, arm)
            for n in ("right_shoulder", "left_shoulder", "right_elbow", "left_elbow"):
                ang[n] = arm_ang[n]
            tau = tt - t0
            vy = (c1[1] - c0[1] + 0.5 * GRAVITY * t_flight ** 2) / t_flight
            com = c0 + np.array([0.0, vy * tau - 0.5 * GRAVITY * tau ** 2, 0.0]) + (c1 - c0) * np.array([1, 0, 1]) * u
            ballistic[i] = com
            tg = PoseTarget(ang, (), {}, None, None, np.array([0.0, 0.0]))
        elif kind == "absorb":
            frm, to = info
            s = 1 - (1 - u) ** 2  # constant deceleration to rest
            arm = arm_land + (1 - arm_land) * _smooth(u) if to == "apart" else 0.5 * (1 - _smooth(u))
            tg = stance_target(to, y_top[to] - takeoff_drop_m - stroke * s, arm)
        elif kind == "rise":
            tg = stance_target(info, y_top[info] - crouch_m * (1 - _smooth(u)), 0.0)
        targets.append(tg)
    traj = _build("jumping_jack", times, targets, ballistic,
                  source="authored: deficit.motion.authored.jumping_jack_clip (keyframes + IK, ballistic flight)")
    traj.segments = segs  # type: ignore[attr-defined]
    traj.flight_s = t_flight  # type: ignore[attr-defined]
    return traj


# ------------------------------------------------------------------------------------------------


def write_builtin_bvh(out_dir=None) -> list:
    """Write balance.bvh and jumping_jack.bvh into deficit/assets/motions (or out_dir)."""
    import os

    from deficit.motion.humanoid_bvh import trajectory_to_bvh

    if out_dir is None:
        out_dir = os.path.join(os.path.dirname(os.path.dirname(__file__)), "assets", "motions")
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    for traj in (balance_clip(), jumping_jack_clip()):
        path = os.path.join(out_dir, f"{traj.name}.bvh")
        trajectory_to_bvh(traj, path)
        paths.append(path)
    return paths


def clip_com_path(traj: ReferenceTrajectory) -> np.ndarray:
    """(T, 3) whole-body COM of every frame of a clip (our FK)."""
    kin = Kinematics(humanoid_spec())
    out = np.zeros((traj.num_frames, 3))
    for i in range(traj.num_frames):
        q = {n: traj.joint_q[n][i] for n in traj.joint_q}
        out[i] = kin.fk(traj.root_pos[i], traj.root_quat[i], q).com_total
    return out
