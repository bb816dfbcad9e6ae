"""Torque-only validation of a trajectory layer: apply its desired torques directly, nothing else.

No muscles, no motors (they are disabled at load), no root forces: each 240 Hz step reads the state,
asks the layer for desired torques, optionally clips them per DoF, applies them with one
TORQUE_CONTROL call and steps PyBullet.
"""
from __future__ import annotations

import functools
import time

import numpy as np

from deficit.skeleton.humanoid import FOOT_BODIES, humanoid_spec, load_humanoid, make_world
from deficit.skeleton.state import StateIO

# bodies allowed to touch the ground (DeepMimic's walk: fall_contact_bodies = all but the ankles)
FOOT_LINKS = FOOT_BODIES


def torque_limit_vector(torque_limits, spec=None) -> np.ndarray | None:
    """Per-DoF limits (28,) from None, a scalar, an array, or a dict keyed by joint or DoF name."""
    if torque_limits is None:
        return None
    spec = spec or humanoid_spec()
    n = len(spec.dof_names)
    if np.isscalar(torque_limits):
        return np.full(n, float(torque_limits))
    if isinstance(torque_limits, dict):
        out = np.full(n, np.inf)
        for k, name in enumerate(spec.dof_names):
            joint = name.split(".")[0]
            if name in torque_limits:
                out[k] = float(torque_limits[name])
            elif joint in torque_limits:
                out[k] = float(torque_limits[joint])
        unknown = set(torque_limits) - set(spec.dof_names) - {j.name for j in spec.actuated_joints}
        if unknown:
            raise KeyError(f"unknown joints/DoFs in torque limits: {sorted(unknown)}")
        return out
    arr = np.asarray(torque_limits, dtype=float)
    if arr.shape != (n,):
        raise ValueError(f"torque limits: expected ({n},), got {arr.shape}")
    return arr


def per_joint(values: np.ndarray, spec=None) -> dict[str, float]:
    """Max over each joint's DoFs of a (28,) vector."""
    spec = spec or humanoid_spec()
    out: dict[str, float] = {}
    for name, v in zip(spec.dof_names, values):
        j = name.split(".")[0]
        out[j] = max(out.get(j, 0.0), float(v))
    return out


def run_torque_only(
    layer,
    duration_s: float,
    seed: int,
    torque_limits=None,
    min_root_height_m: float = 0.45,
    timestep_s: float = 1.0 / 240.0,
    link_friction: float | None = None,
    return_torques: bool = False,
) -> dict:
    """One torque-only episode. Returns a dict:

    survived_s, fell, fall_reason, distance_m (root travel along +x), displacement_m (horizontal
    distance from the start), peak_torque_per_dof /
    mean_abs_torque_per_dof, p99_torque_per_dof (applied, dof name -> N·m; 99th percentile of |tau|),
    peak_desired_per_dof (before clipping),
    peak_torque_per_joint, mean_abs_torque_per_joint, clip_fraction (share of DoF-steps clipped),
    steps, wall_s, realtime_factor (simulated s per wall s, whole episode incl. set-up), cpu_s,
    realtime_factor_cpu (per process CPU s: less sensitive to other load), controller_s_per_step,
    us_per_step (wall µs per step: read, controller, bookkeeping, step = apply + stepSimulation, fall_check).

    `link_friction`, if given, is set on every humanoid link before the layer's reset (the DeepMimic
    layer itself sets DeepMimic's 0.9 at reset).
    """
    import pybullet
    from pybullet_utils.bullet_client import BulletClient

    spec = humanoid_spec()
    lim = torque_limit_vector(torque_limits, spec)
    p = BulletClient(pybullet.DIRECT)
    try:
        t_wall0 = time.perf_counter()
        t_cpu0 = time.process_time()
        plane = make_world(p, timestep_s=timestep_s)
        body = load_humanoid(p)
        if link_friction is not None:  # DeepMimic sets 0.9 on every humanoid link (URDF default 0.5)
            for j in range(-1, p.getNumJoints(body)):
                p.changeDynamics(body, j, lateralFriction=link_friction)
        io = StateIO(p, body, spec)
        rng = np.random.default_rng(seed)
        layer.reset(p, body, io, rng)
        allowed = {spec.bodies[n].index for n in FOOT_LINKS}
        n_steps = int(round(duration_s / timestep_s))
        ndof = len(spec.dof_names)
        peak = np.zeros(ndof)
        peak_des = np.zeros(ndof)
        sum_abs = np.zeros(ndof)
        clipped = 0
        hist = np.zeros((int(round(duration_s / timestep_s)), ndof))
        r0 = np.asarray(p.getBasePositionAndOrientation(body)[0])
        fell, reason, steps = False, "", 0
        # bind the per-step calls once (BulletClient builds a partial on every attribute access)
        cid = p._client
        step = functools.partial(pybullet.stepSimulation, physicsClientId=cid)
        contacts = functools.partial(pybullet.getContactPoints, physicsClientId=cid)
        base_pose = functools.partial(pybullet.getBasePositionAndOrientation, physicsClientId=cid)
        ctrl_s = 0.0
        tm = {"read": 0.0, "controller": 0.0, "bookkeeping": 0.0, "step": 0.0, "fall_check": 0.0}
        clock = time.perf_counter
        for k in range(n_steps):
            t = k * timestep_s
            c0 = clock()
            state = io.read()
            c1 = clock()
            tau = np.asarray(layer.desired_torques(p, body, io, state, t), dtype=float)
            c2 = clock()
            ctrl_s += c2 - c1
            tm["read"] += c1 - c0
            if not np.all(np.isfinite(tau)):
                fell, reason = True, "non-finite torque"
                break
            np.maximum(peak_des, np.abs(tau), out=peak_des)
            if lim is not None:
                clipped += int(np.count_nonzero(np.abs(tau) > lim))
                tau = np.clip(tau, -lim, lim)
            np.maximum(peak, np.abs(tau), out=peak)
            hist[k] = tau
            sum_abs += np.abs(tau)
            c3 = clock()
            io.apply_torques(tau)
            step()
            c4 = clock()
            steps = k + 1
            for c in contacts(bodyA=body, bodyB=plane):
                if c[3] not in allowed:
                    fell, reason = True, f"{_link_name(spec, c[3])} touched the ground"
                    break
            if not fell and base_pose(body)[0][1] < min_root_height_m:
                fell, reason = True, f"root below {min_root_height_m} m"
            tm["bookkeeping"] += c3 - c2
            tm["step"] += c4 - c3
            tm["fall_check"] += clock() - c4
            if fell:
                break
        tm["controller"] = ctrl_s
        wall = time.perf_counter() - t_wall0
        cpu = time.process_time() - t_cpu0
        r1 = np.asarray(p.getBasePositionAndOrientation(body)[0])
        survived = steps * timestep_s
        mean_abs = sum_abs / max(steps, 1)
        names = spec.dof_names
        p99 = np.percentile(np.abs(hist[:steps]), 99, axis=0) if steps else np.zeros(ndof)
        return {
            "seed": seed,
            "survived_s": survived,
            "fell": fell,
            "fall_reason": reason,
            "distance_m": float(r1[0] - r0[0]),
            "displacement_m": float(np.hypot(r1[0] - r0[0], r1[2] - r0[2])),
            "peak_torque_per_dof": dict(zip(names, peak.tolist())),
            "peak_desired_per_dof": dict(zip(names, peak_des.tolist())),
            "mean_abs_torque_per_dof": dict(zip(names, mean_abs.tolist())),
            "p99_torque_per_dof": dict(zip(names, p99.tolist())),
            "peak_torque_per_joint": per_joint(peak, spec),
            "p99_torque_per_joint": per_joint(p99, spec),
            "peak_desired_per_joint": per_joint(peak_des, spec),
            "mean_abs_torque_per_joint": per_joint(mean_abs, spec),
            "clip_fraction": clipped / max(steps * ndof, 1),
            "torques": hist[:steps] if return_torques else None,
            "steps": steps,
            "wall_s": wall,
            "realtime_factor": survived / wall if wall > 0 else float("inf"),
            "cpu_s": cpu,
            "realtime_factor_cpu": survived / cpu if cpu > 0 else float("inf"),
            "controller_s_per_step": ctrl_s / max(steps, 1),
            "us_per_step": {k: 1e6 * v / max(steps, 1) for k, v in tm.items()},
        }
    finally:
        p.disconnect()


def _link_name(spec, index: int) -> str:
    for b in spec.bodies.values():
        if b.index == index:
            return b.name
    return f"link {index}"
