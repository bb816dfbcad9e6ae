"""Torque-only runs of a trajectory layer: its desired torques applied directly, nothing else.

A validation tool for trajectory layers (can the layer perform the clip at all, with what
torques?): no muscles, no motors (disabled at load), no root forces. Each physics step reads the
state, asks the layer for desired torques, optionally scales and clips them per DoF, applies them
with one TORQUE_CONTROL call and steps PyBullet. The outcome is judged as in an episode, by
deficit.sim.outcome (fall, tracking lost, flights, verdict) at its 30 Hz.

    run_torque_only(layer, duration_s, seed, ...) -> dict
    torque_limit_vector(limits, rig) -> per-DoF caps
"""
from __future__ import annotations

import math
import time

import numpy as np

from deficit.control.policy import clip_timing
from deficit.model.rig import KP, EXTRA_KP, REALISTIC_LIMITS, rig_for
from deficit.sim.outcome import RECORD_HZ, FlightCounter, Recorder, verdict
from deficit.sim.records import EpisodeConfig
from deficit.skeleton.kinematics import link_frames_from_pybullet

SIM_HZ = 240.0  # the built-in humanoid's physics rate (a MASS model runs at its own)


def torque_limit_vector(limits, rig=None) -> np.ndarray | None:
    """Per-DoF caps (spec.dof_names order) from None (no caps), a scalar, an array, or a dict
    keyed by DoF ('right_hip.z'), joint ('right_hip') or joint class ('hip'), the most specific
    name winning; DoFs not named are not capped. REALISTIC_LIMITS (realistic caps of the 45 kg
    humanoid, by class) are scaled by the character's mass (rig.gain_scale). `rig`: the
    character's (default: the built-in humanoid's). Unknown names raise KeyError."""
    if limits is None:
        return None
    rig = rig or rig_for(None)
    spec = rig.spec
    n = len(spec.dof_names)
    if np.isscalar(limits):
        return np.full(n, float(limits))
    if isinstance(limits, dict):
        classes = set(rig.gain_class.values()) | set(KP) | set(EXTRA_KP)
        unknown = set(limits) - set(spec.dof_names) - {j.name for j in spec.actuated_joints} - classes
        if unknown:
            raise KeyError(f"unknown joints/DoFs in torque limits: {sorted(unknown)}")
        scale = rig.gain_scale if limits is REALISTIC_LIMITS else 1.0
        out = np.full(n, np.inf)
        for k, (name, joint) in enumerate(zip(spec.dof_names, rig.dof_joint)):
            for key in (name, joint, rig.gain_class[joint]):
                if key in limits:
                    out[k] = float(limits[key]) * scale
                    break
        return out
    arr = np.asarray(limits, dtype=float)
    if arr.shape != (n,):
        raise ValueError(f"torque limits: expected ({n},), got {arr.shape}")
    return arr


def per_joint(values: np.ndarray, spec) -> dict[str, float]:
    """Max over each joint's DoFs of a per-DoF vector."""
    out: dict[str, float] = {}
    for name, v in zip(spec.dof_names, values):
        j = name.split(".")[0]
        out[j] = max(out.get(j, 0.0), float(v))
    return out


class _World:
    """A PyBullet world with the character and nothing else, as the outcome's Recorder reads it."""

    def __init__(self, character, timestep_s: float):
        import pybullet
        from pybullet_utils.bullet_client import BulletClient

        from deficit.skeleton.humanoid import humanoid_spec, load_humanoid, make_world
        from deficit.skeleton.state import StateIO

        self.p = BulletClient(pybullet.DIRECT)
        self.plane = make_world(self.p, timestep_s=timestep_s)
        self.body = load_humanoid(self.p) if character is None else character.load(self.p)
        self.spec = humanoid_spec() if character is None else character.spec
        self.io = StateIO(self.p, self.body, self.spec)
        self.links = list(range(len(self.spec.joints)))

    def contacts(self) -> list[tuple[int, float]]:
        return [(c[3], c[9]) for c in self.p.getContactPoints(self.body, self.plane)]

    def link_frames(self):
        return link_frames_from_pybullet(self.p, self.body, self.links)


def run_torque_only(
    layer,
    duration_s: float | None = None,
    seed: int = 0,
    *,
    hold_s: float = EpisodeConfig.hold_s,
    torque_limits=None,
    torque_scale: float = 1.0,
    fall_height_m: float | None = None,
    ee_tolerance_m: float = EpisodeConfig.ee_tolerance_m,
    pelvis_tolerance_m: float = EpisodeConfig.pelvis_tolerance_m,
    timestep_s: float | None = None,
    link_friction: float | None = None,
    stop_on_fail: bool = False,
    frames_at: tuple = (),
    trace_every: int = 0,
    return_torques: bool = False,
) -> dict:
    """One torque-only run of `layer` (a deficit.control.registry.Layer) on its character.

    duration_s     simulated s (default: the clip + `hold_s`); a fall ends the run
    torque_limits  per-DoF caps (torque_limit_vector); `torque_scale` multiplies the torques first
    fall_height_m, ee_tolerance_m, pelvis_tolerance_m   as in an episode (EpisodeConfig): None =
                   the character's fall height (deficit.sim.outcome.fall_height_m)
    timestep_s     physics step (default: the character's rate, 240 Hz for the humanoid)
    link_friction  if given, set on every link before the layer's reset (DeepMimic's layer sets 0.9)
    stop_on_fail   also end the run when tracking is lost
    frames_at      times (s) whose state (after that step) is returned in `frames`
    trace_every    every N steps, a record of base, reference, contacts, torques, the layer's `last`

    Returns a dict: seed, duration_s, steps, t_end_s (the fall or the end), survived, achieved,
    success, fall_reason ('' or the episode's: diverged, body_contact:BODY, pelvis_low,
    tracking_lost, no_flight), fall_time_s; distance_m (root travel along +x), displacement_m
    (horizontal distance from the start); flights [(start, end, duration)] of every airborne
    period; mean_ee_dev_m, max_ee_dev_m, max_pelvis_dev_m (the episode's measures);
    peak_torque_per_dof / _per_joint (applied), peak_desired_per_dof / _per_joint (before scaling
    and caps), mean_abs_torque_per_dof / _per_joint, p99_torque_per_dof / _per_joint (99th
    percentile of |tau| applied), clip_fraction (share of DoF-steps capped), torques (steps, ndof)
    if `return_torques`; wall_s, cpu_s, realtime_factor (simulated s per wall s, set-up included),
    realtime_factor_cpu, step_us, control_us (wall µs per step: all, the layer's); frames, trace.
    """
    character = layer.character
    rig = rig_for(character)
    if timestep_s is None:
        timestep_s = 1.0 / (SIM_HZ if character is None else character.sim_hz)
    dt = float(timestep_s)
    t_wall0, t_cpu0 = time.perf_counter(), time.process_time()
    world = _World(character, dt)
    p, body, io, spec = world.p, world.body, world.io, world.spec
    try:
        if link_friction is not None:
            for j in range(-1, p.getNumJoints(body)):
                p.changeDynamics(body, j, lateralFriction=link_friction)
        layer.reset(p, body, io, np.random.default_rng(seed))
        loop, cycle_s, clip_s = clip_timing(layer.reference)
        T = clip_s + hold_s if duration_s is None else float(duration_s)
        n = int(round(T / dt))
        lim = torque_limit_vector(torque_limits, rig)
        recorder = Recorder(world, layer, loop, cycle_s, character, fall_height=fall_height_m,
                            ee_tolerance_m=ee_tolerance_m, pelvis_tolerance_m=pelvis_tolerance_m)
        rec_every = max(1, int(round(1.0 / (RECORD_HZ * dt))))
        flights = FlightCounter(dt)
        foot_links = recorder.foot_links
        ndof = len(spec.dof_names)
        peak, peak_des, sum_abs = np.zeros(ndof), np.zeros(ndof), np.zeros(ndof)
        hist = np.zeros((n, ndof))
        clipped = 0
        frame_steps = {int(round(t / dt)): t for t in frames_at}
        frames, trace = {}, []
        r0 = np.asarray(p.getBasePositionAndOrientation(body)[0])
        fall_reason, fall_time, achieved_until = "", math.nan, None
        t_ctrl = 0.0
        steps = 0
        state = io.read()
        for k in range(n):
            t = k * dt
            c0 = time.perf_counter()
            tau_des = np.asarray(layer.desired_torques(p, body, io, state, t), dtype=float)
            t_ctrl += time.perf_counter() - c0
            if not np.all(np.isfinite(tau_des)):
                fall_reason, fall_time = "diverged", t
                break
            np.maximum(peak_des, np.abs(tau_des), out=peak_des)
            tau = tau_des * torque_scale
            if lim is not None:
                clipped += int(np.count_nonzero(np.abs(tau) > lim))
                tau = np.clip(tau, -lim, lim)
            np.maximum(peak, np.abs(tau), out=peak)
            sum_abs += np.abs(tau)
            hist[k] = tau
            io.apply_torques(tau)
            p.stepSimulation()
            steps = k + 1
            state = io.read()
            if k in frame_steps:
                frames[frame_steps[k]] = state
            links = [link for link, _ in world.contacts()]
            flights.step(any(link in foot_links for link in links), t)
            if trace_every and k % trace_every == 0:
                trace.append(dict(t=t, base=np.asarray(state.base_pos), ref=np.asarray(layer.reference_pose(t)[0]),
                                  links=sorted(set(links)), tau=tau.copy(), last=dict(getattr(layer, "last", {}))))
            if steps % rec_every == 0:
                t1 = steps * dt
                reason, lost = recorder.judge(state, t1)
                if reason:
                    fall_reason, fall_time = reason, t1
                    break
                if achieved_until is None and lost:
                    achieved_until = t1
                    if stop_on_fail:
                        break
        t_end = fall_time if fall_reason else steps * dt
        clip_frames = int(math.floor(n * dt * RECORD_HZ + 1e-6))
        v = verdict(t_end, fall_reason, fall_time, achieved_until, clip_frames,
                    None if loop else layer.reference, flights.count)
        wall, cpu = time.perf_counter() - t_wall0, time.process_time() - t_cpu0
        r1 = np.asarray(p.getBasePositionAndOrientation(body)[0])
        mean_abs = sum_abs / max(steps, 1)
        p99 = np.percentile(np.abs(hist[:steps]), 99, axis=0) if steps else np.zeros(ndof)
        names = spec.dof_names
        return dict(
            seed=seed, duration_s=T, steps=steps, t_end_s=t_end,
            survived=v.survived, achieved=v.achieved, success=v.success, fall_reason=v.fall_reason,
            fall_time_s=v.fall_time_s,
            distance_m=float(r1[0] - r0[0]), displacement_m=float(np.hypot(r1[0] - r0[0], r1[2] - r0[2])),
            flights=flights.intervals,
            mean_ee_dev_m=float(np.mean(recorder.ee_dev)) if recorder.ee_dev else 0.0,
            max_ee_dev_m=float(np.max(recorder.ee_dev)) if recorder.ee_dev else 0.0,
            max_pelvis_dev_m=float(np.max(recorder.pelvis_dev)) if recorder.pelvis_dev else 0.0,
            peak_torque_per_dof=dict(zip(names, peak.tolist())),
            peak_desired_per_dof=dict(zip(names, peak_des.tolist())),
            mean_abs_torque_per_dof=dict(zip(names, mean_abs.tolist())),
            p99_torque_per_dof=dict(zip(names, p99.tolist())),
            peak_torque_per_joint=per_joint(peak, spec), peak_desired_per_joint=per_joint(peak_des, spec),
            mean_abs_torque_per_joint=per_joint(mean_abs, spec), p99_torque_per_joint=per_joint(p99, spec),
            clip_fraction=clipped / max(steps * ndof, 1),
            torques=hist[:steps] if return_torques else None,
            wall_s=wall, cpu_s=cpu,
            realtime_factor=steps * dt / wall if wall > 0 else math.inf,
            realtime_factor_cpu=steps * dt / cpu if cpu > 0 else math.inf,
            step_us=wall / max(steps, 1) * 1e6, control_us=t_ctrl / max(steps, 1) * 1e6,
            frames=frames, trace=trace,
        )
    finally:
        p.disconnect()
