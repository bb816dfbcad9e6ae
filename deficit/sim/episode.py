"""One episode: a motion clip, a policy (trajectory layer + muscle coordinator), a strength profile.

    run_episode(config) -> EpisodeResult

Per physics step (240 Hz; a MASS model at its metadata.txt's sim_hz, MASS's 600 Hz): the trajectory
layer gives desired joint torques; every `coordinator_every` steps the coordinator turns them into
target activations using the current moment arms and force capacities (which carry the strength scales); activation dynamics and the
Hill-type muscles produce the torques that PyBullet integrates. The recorder checks, at the
recording rate (30 Hz, the clips' frame rate), survival (no body but the feet on the ground,
pelvis above `fall_height_m`, finite state) and achievement (end effectors relative to the pelvis
within `ee_tolerance_m` of the reference, pelvis within `pelvis_tolerance_m`).
"""
from __future__ import annotations

import math
import time

import numpy as np

from deficit.engine import MuscleSim
from deficit.model import load_character
from deficit.skeleton.humanoid import SIM_HZ_RANGE, STANDING_PELVIS_M
from deficit.skeleton.kinematics import forward_kinematics, quat_to_matrix
from deficit.sim.records import EpisodeConfig, EpisodeResult, EpisodeTraces, group_activation_from_traces

RECORD_HZ = 30.0  # traces and survival frames at the clips' frame rate
DEFAULT_FALL_HEIGHT_M = 0.55  # pelvis height below which the character has fallen (standing: 0.88 m)
DEFAULT_WALK_DURATION_S = 20.0
MAX_SPEED_MPS = 50.0
MIN_FLIGHT_S = 0.05  # a hop counts when both feet are off the ground at least this long
# Activation dynamics of episodes: "none" (activation = excitation, as MASS and the thesis). With
# first-order dynamics (Thelen 2003, 10/40 ms) the stiff stable-PD walk layer falls within 0.1 s
# (measured); options={"activation_dynamics": "first_order"} or {"fatigue": True} select them.
DEFAULT_ACTIVATION_DYNAMICS = "none"  # faster than this = the simulation diverged


def _yaw(quat) -> float:
    """Heading about +Y of a (x, y, z, w) orientation: angle of its +X axis in the ground plane."""
    R = quat_to_matrix(np.asarray(quat, dtype=float))
    fwd = R[:, 0]
    return math.atan2(-fwd[2], fwd[0])


def _rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _quat_angle(q1, q2) -> float:
    d = abs(float(np.dot(q1, q2)))
    return 2.0 * math.acos(min(1.0, d))


class Recorder:
    """Outcome measures against the reference, evaluated at RECORD_HZ."""

    def __init__(self, sim: MuscleSim, layer, config: EpisodeConfig, loop: bool, cycle_s: float, character=None):
        from deficit.model.rig import rig_for

        self.sim, self.layer, self.cfg = sim, layer, config
        spec = sim.spec
        rig = rig_for(character)
        self.ee_links = [spec.bodies[n].index for n in rig.end_effectors]
        self.foot_links = {spec.bodies[n].index for n in rig.foot_bodies}
        self.fall_links = [(spec.bodies[n].index, n) for n in rig.fall_bodies]
        self.link_names = {b.index: b.name for b in spec.bodies.values()}
        self.loop, self.cycle_s = loop, cycle_s
        self.anchor_cycle = -1
        self.anchor = None
        self.track_err: list[float] = []
        self.ee_dev: list[float] = []
        self.pelvis_dev: list[float] = []
        # scaled by the character's standing pelvis height (the humanoid's ratio is exactly 1)
        default = DEFAULT_FALL_HEIGHT_M * (rig.pelvis_height_m / STANDING_PELVIS_M)
        self.fall_height_m = config.fall_height_m if config.fall_height_m is not None else default

    def check_survival(self, state) -> str:
        if not (np.all(np.isfinite(state.base_pos)) and np.all(np.isfinite(state.base_lin_vel))):
            return "diverged"
        if np.linalg.norm(state.base_lin_vel) > MAX_SPEED_MPS or np.linalg.norm(state.base_ang_vel) > 200.0:
            return "diverged"
        for link, _force in self.sim.contacts():
            if link not in self.foot_links:
                return f"body_contact:{self.link_names.get(link, 'base' if link == -1 else str(link))}"
        p, body = self.sim.p, self.sim.body
        for link, name in self.fall_links:  # bodies that do not collide (MASS's contact="Off")
            if p.getAABB(body, link)[0][1] < 0.0:
                return f"body_contact:{name}"
        if state.base_pos[1] < self.fall_height_m:
            return "pelvis_low"
        return ""

    def measure(self, state, t_s: float) -> tuple[float, float]:
        """Append tracking error, end-effector and pelvis deviation; return (ee_dev, pelvis_dev)."""
        spec = self.sim.spec
        ref_pos, ref_quat, ref_joints = self.layer.reference_pose(t_s)
        ref_pos = np.asarray(ref_pos, dtype=float)
        # joint tracking error
        errs = []
        for j, q in zip(spec.actuated_joints, state.joint_q):
            r = ref_joints[j.name]
            errs.append(_quat_angle(q, r) if j.kind == "spherical" else abs(float(q) - float(r)))
        self.track_err.append(float(np.mean(errs)))
        # end effectors relative to the pelvis, each in its own heading frame
        link_pos, _ = self.sim.link_frames()
        rq = [ref_joints[j.name] for j in spec.actuated_joints]
        ref_links, _ = forward_kinematics(spec, ref_pos, np.asarray(ref_quat), rq)
        Hc = _rot_y(-_yaw(state.base_quat))
        Hr = _rot_y(-_yaw(ref_quat))
        rel_c = (link_pos[self.ee_links] - state.base_pos) @ Hc.T
        rel_r = (ref_links[self.ee_links] - ref_pos) @ Hr.T
        ee = float(np.linalg.norm(rel_c - rel_r, axis=1).mean())
        # pelvis: for looping clips the reference is re-anchored on the character every half cycle
        # (a policy may walk at its own speed and heading; standing still still fails by ~0.6 m)
        cycle = int(t_s // (0.5 * self.cycle_s)) if self.loop else 0
        if cycle != self.anchor_cycle:
            self.anchor_cycle = cycle
            self.anchor = (state.base_pos.copy(), _yaw(state.base_quat), ref_pos.copy(), _yaw(ref_quat))
        c_pos, c_yaw, r_pos, r_yaw = self.anchor
        aligned = c_pos + _rot_y(c_yaw - r_yaw) @ (ref_pos - r_pos)
        if not self.loop:
            aligned = ref_pos
        pelvis = float(np.linalg.norm(state.base_pos - aligned))
        self.ee_dev.append(ee)
        self.pelvis_dev.append(pelvis)
        return ee, pelvis


def reference_flights(reference, min_flight_s: float = 0.05, until_s: float | None = None) -> int:
    """Number of flight phases (both feet off the ground for >= min_flight_s) in a clip's contacts
    that end by `until_s` (the whole clip if None)."""
    c = getattr(reference, "contacts", None)
    if c is None or len(c) == 0:
        return 0
    air = ~np.asarray(c, dtype=bool).any(axis=1)
    n, run = 0, 0
    for i, a in enumerate(air):
        if a:
            run += 1
            continue
        if run / reference.fps >= min_flight_s and (until_s is None or i / reference.fps <= until_s):
            n += 1
        run = 0
    return n


def build_policy(config: EpisodeConfig, character):
    """(trajectory layer, coordinator, clip fps, loop, cycle_s, default duration) for the episode."""
    from deficit.control.policy import load_policy

    return load_policy(config.policy, config.motion, character, config.options, duration_s=config.duration_s)


def run_episode(config: EpisodeConfig, *, traces: bool = True, frame_callback=None) -> EpisodeResult:
    """Simulate one episode and measure its outcome. Deterministic for a given config.

    frame_callback(sim, t_s, activation) is called at every recorded frame (30 Hz), e.g. to render.
    """
    wall0 = time.perf_counter()
    character = load_character(config.model)
    policy = build_policy(config, character)
    layer, coordinator = policy.layer, policy.coordinator
    hz = config.options.get("sim_hz")  # physics rate override; default: the character's (Character.sim_hz)
    lo, hi = SIM_HZ_RANGE
    if hz is not None and not (isinstance(hz, (int, float)) and lo <= hz <= hi):
        raise ValueError(f"option sim_hz={hz!r}: expected a physics rate in Hz between {lo:g} and {hi:g}")
    sim = MuscleSim(character, timestep_s=None if hz is None else 1.0 / float(hz),
                    fatigue=bool(config.options.get("fatigue", False)),
                    keep_passive=config.keep_passive_force,
                    activation_dynamics=str(config.options.get("activation_dynamics", DEFAULT_ACTIVATION_DYNAMICS)))
    try:
        return _run(config, character, sim, policy, layer, coordinator, traces, wall0, frame_callback)
    finally:
        sim.close()


def _run(config, character, sim, policy, layer, coordinator, want_traces, wall0, frame_callback=None) -> EpisodeResult:
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence(int(config.seed))))
    f0_scale = float(config.options.get("f0_scale", 1.0))  # calibration experiments only
    if f0_scale != 1.0:
        sim.muscles.f0 = sim.muscles.f0 * f0_scale
    sim.set_strength(character.strength_vector(config.strength))
    layer.reset(sim.p, sim.body, sim.io, rng)
    coordinator.reset()
    sim.muscles.reset()
    dt = sim.timestep_s
    duration = config.duration_s
    if duration is None:
        duration = DEFAULT_WALK_DURATION_S if policy.loop else policy.clip_duration_s + config.hold_s
    n_steps = int(round(duration / dt))
    rec_every = max(1, int(round(1.0 / (RECORD_HZ * dt))))
    coord_every = int(config.options.get("coordinator_every", policy.coordinator_every))
    clip_frames = int(math.floor(n_steps * dt * RECORD_HZ + 1e-6))  # frames of the simulated duration
    success_frames = config.success_frames if config.success_frames is not None else clip_frames
    recorder = Recorder(sim, layer, config, policy.loop, policy.cycle_s, character)

    M = sim.muscles.M
    a_target = np.zeros(M)
    times, phases, acts = [], [], []
    effort = 0.0
    short_num, short_cnt = 0.0, 0
    fall_reason, fall_time = "", math.nan
    achieved_until = None
    # hops must really leave the ground: count flights (no foot contact for >= MIN_FLIGHT_S)
    count_flights = not policy.loop and reference_flights(layer.reference) > 0
    foot_links = recorder.foot_links
    flights, air_steps = 0, 0
    state = sim.io.read()
    first = True
    step = 0
    for step in range(n_steps):
        t = step * dt
        tau_des = layer.desired_torques(sim.p, sim.body, sim.io, state, t)
        frames = sim.link_pos_quat()
        if step % coord_every == 0:
            G, length = sim.muscles.moment_arms_fast(*frames)
            ms = sim.muscles.muscle_state(length, dt)
            if first:  # start from the activations of an unconstrained solution: no start-up transient
                out = coordinator.solve(tau_des, G, ms.active_capacity_n, ms.passive_n)
                sim.activation.reset(out.activation)
                first = False
            lo, hi = sim.activation.bounds(dt)
            out = coordinator.solve(tau_des, G, ms.active_capacity_n, ms.passive_n, lo, hi)
            a_target = out.activation
        u = sim.activation.excitation_for(a_target, dt)
        if step % coord_every == 0:  # muscles already evaluated at this state for the coordinator
            tau = sim.step_with_moment_arms(u, G, ms)
        else:
            tau = sim.step(u, frames)
        a = sim.activation.a
        effort += float(a @ a) * dt
        nd = float(np.linalg.norm(tau_des))
        if nd > 1e-6:
            short_num += (float(np.linalg.norm(tau_des - tau)) / nd) ** 2
            short_cnt += 1
        state = sim.io.read()
        if count_flights:
            on_ground = any(link in foot_links for link, _ in sim.contacts())
            if on_ground:
                if air_steps * dt >= MIN_FLIGHT_S:
                    flights += 1
                air_steps = 0
            else:
                air_steps += 1
        if (step + 1) % rec_every == 0:
            t1 = (step + 1) * dt
            reason = recorder.check_survival(state)
            if reason:
                fall_reason, fall_time = reason, t1
                break
            ee, pel = recorder.measure(state, t1)
            if achieved_until is None and (ee > config.ee_tolerance_m or pel > config.pelvis_tolerance_m):
                achieved_until = t1
            if frame_callback is not None:
                frame_callback(sim, t1, a)
            if want_traces:
                times.append(t1)
                phases.append(layer.phase(t1) if hasattr(layer, "phase") else policy.phase(t1))
                acts.append(a.astype(np.float32))
    t_end = fall_time if fall_reason else n_steps * dt
    # only the hops the clip makes within the simulated time
    ref_flights = reference_flights(layer.reference, MIN_FLIGHT_S, t_end) if count_flights else 0
    if ref_flights and not fall_reason and achieved_until is None and flights < ref_flights:
        achieved_until = t_end  # the motion was not performed: the hops never left the ground
        no_flight = True
    else:
        no_flight = False
    survived_frames = int(math.floor(t_end * RECORD_HZ + 1e-6))
    survived = not fall_reason
    achieved = achieved_until is None and survived
    if achieved_until is not None and not fall_reason:
        fall_reason = "no_flight" if no_flight else "tracking_lost"
        fall_time = achieved_until
    ok_frames = survived_frames if achieved_until is None else int(math.floor(achieved_until * RECORD_HZ + 1e-6))
    if no_flight:
        ok_frames = 0  # the hops never left the ground: the motion was not performed at any frame count
    success = bool(min(survived_frames, ok_frames) >= success_frames)
    tr = None
    if want_traces:
        tr = EpisodeTraces(time_s=np.asarray(times, dtype=float), phase=np.asarray(phases, dtype=float),
                           activations=np.asarray(acts, dtype=np.float32).reshape(len(acts), M),
                           muscle_names=list(sim.muscles.names))
    groups_full = {g: character.resolve(g, "both") for g in character.groups}
    res = EpisodeResult.for_config(
        config,
        survived_frames=survived_frames, clip_frames=clip_frames, survived=survived,
        achieved=bool(achieved), success=success, fall_reason=fall_reason, fall_time_s=fall_time,
        tracking_error_rad=float(np.mean(recorder.track_err)) if recorder.track_err else math.nan,
        ee_deviation_m=float(np.mean(recorder.ee_dev)) if recorder.ee_dev else math.nan,
        pelvis_deviation_m=float(np.mean(recorder.pelvis_dev)) if recorder.pelvis_dev else math.nan,
        effort=effort, torque_shortfall=math.sqrt(short_num / short_cnt) if short_cnt else math.nan,
        wall_time_s=time.perf_counter() - wall0, sim_time_s=(step + 1) * dt,
    )
    res.flights = flights  # hops that left the ground (clips with flight phases); not a table column
    res.reference_flights = ref_flights
    if tr is not None:
        res.traces = tr
        res.group_activation = group_activation_from_traces(tr, groups_full)
    return res
