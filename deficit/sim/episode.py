"""One episode: a motion clip, a policy (trajectory layer + muscle coordinator), a strength profile.

    run_episode(config) -> EpisodeResult

Per physics step (240 Hz; a MASS model at its metadata.txt's sim_hz, MASS's 600 Hz): the trajectory
layer gives desired joint torques; every `coordinator_every` steps the coordinator turns them into
target activations using the current moment arms and force capacities (which carry the strength scales); activation dynamics and the
Hill-type muscles produce the torques that PyBullet integrates. The recorder judges, at the
recording rate (30 Hz, the clips' frame rate), survival (no body but the feet on the ground,
pelvis above the fall height, finite state) and achievement (end effectors relative to the pelvis
within `ee_tolerance_m` of the reference, pelvis within `pelvis_tolerance_m`) by the rules of
deficit.sim.outcome, which also gives the verdict.

Also measured (issue 16; `deficit run --json`, not table columns): `peak_joint_moment_nm_per_kg`
(action_moment_rows / peak_joint_moments) and `speed_m_s`, the pelvis' horizontal displacement over
the simulated time by the rule of deficit.motion.trajectory.horizontal_speed_m_s (the one `deficit
motion info` applies to the clip). Only when the config's options hold "push" is there an external
force: the test perturbation of deficit.sim.perturb (a lateral push at the pelvis), recorded in
`EpisodeResult.push`; without it nothing but the muscles acts.

With 3CC-r fatigue on, the fatigued fraction of each muscle group is tracked at the recording rate
and the fatigue-to-failure columns are set (deficit.sim.fatigue's rules). The option
`stop_at_failure: true` (set by `deficit sweep --fatigue`) ends the episode at its first failure of
the outcome rule, a lost tracking included, rather than only at a fall: its time to failure is then
where it stopped, and the simulation after it is not run. A fatigue sweep's no-fatigue reference
episode (option `fatigue_reference: true`, 3CC-r off) gets its time to failure by the same rule.
"""
from __future__ import annotations

import math
import time

import numpy as np

from deficit.engine import MuscleSim
from deficit.muscles.activation import episode_activation_kind
from deficit.model import load_character
from deficit.skeleton.humanoid import SIM_HZ_RANGE
from deficit.motion.trajectory import horizontal_speed_m_s
from deficit.sim.fatigue import GroupFatigue, time_to_failure
from deficit.sim.outcome import RECORD_HZ, FlightCounter, Recorder, reference_flights, verdict
from deficit.sim.perturb import make_pusher
from deficit.sim.records import EpisodeConfig, EpisodeResult, EpisodeTraces, group_activation_from_traces

DEFAULT_WALK_DURATION_S = 20.0
# Activation dynamics of episodes: deficit.muscles.activation.episode_activation_kind (default none:
# activation = excitation, as MASS and the thesis; with first-order dynamics, Thelen 2003, 10/40 ms,
# the stiff stable-PD walk layer falls within 0.1 s, measured); options {"activation_dynamics":
# "first_order"} or {"fatigue": True} (with "fatigue_recruitment") select others.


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
    bind = getattr(coordinator, "bind_layer", None)  # a coordinator that solves its layer's task rows
    if bind is not None:
        bind(layer)
    hz = config.options.get("sim_hz")  # physics rate override; default: the character's (Character.sim_hz)
    lo, hi = SIM_HZ_RANGE
    if hz is not None and not (isinstance(hz, (int, float)) and lo <= hz <= hi):
        raise ValueError(f"option sim_hz={hz!r}: expected a physics rate in Hz between {lo:g} and {hi:g}")
    sim = MuscleSim(character, timestep_s=None if hz is None else 1.0 / float(hz),
                    keep_passive=config.keep_passive_force,
                    activation_dynamics=episode_activation_kind(config.options))
    try:
        return _run(config, character, sim, policy, layer, coordinator, traces, wall0, frame_callback)
    finally:
        sim.close()


MIRRORED_SIGN = {"x": -1, "y": -1, "z": +1, "": +1}  # the z -> -z mirror flips x and y rotations


def action_moment_rows(character):
    """(dof indices, signs, names) of the named anatomical actions of `deficit model check` on both sides
    (the left side's dof with the mirrored sign), or None for a character without the humanoid's dofs."""
    from deficit.model.inspect import ACTIONS

    dofs = list(character.spec.dof_names)
    idx, sign, names = [], [], []
    for a in ACTIONS:
        joint, _, axis = a.dof.partition(".")
        left = "left_" + joint[len("right_"):] + (f".{axis}" if axis else "")
        if a.dof not in dofs or left not in dofs:
            return None
        for d, sg in ((a.dof, a.sign), (left, a.sign * MIRRORED_SIGN[axis])):
            idx.append(dofs.index(d))
            sign.append(sg)
            names.append(a.name)
    return np.array(idx), np.array(sign, dtype=float) / character.spec.mass_kg, names


def peak_joint_moments(rows, moments: list) -> dict[str, float]:
    """Action -> 99th percentile over the episode's steps of the applied muscle joint moment in the action's
    direction, per kg (the larger of the two sides; 0 when the action was never asked)."""
    if not rows or not moments:
        return {}
    _, sign, names = rows
    per = np.percentile(np.asarray(moments) * sign[None, :], 99, axis=0)
    out: dict[str, float] = {}
    for n, v in zip(names, per):
        out[n] = max(out.get(n, 0.0), float(max(v, 0.0)))
    return out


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
    recorder = Recorder(sim, layer, policy.loop, policy.cycle_s, character, fall_height=config.fall_height_m,
                        ee_tolerance_m=config.ee_tolerance_m, pelvis_tolerance_m=config.pelvis_tolerance_m)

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
    flights = FlightCounter(dt)
    state = sim.io.read()
    start_pos = np.asarray(state.base_pos, dtype=float)
    # a test perturbation only when the episode's options ask for one (option "push"; never by default)
    pusher = make_pusher(config.options, layer.reference, dt, character)
    moment_rows = action_moment_rows(character)  # (dof index, sign, per-kg divisor) per named action
    moments: list[np.ndarray] = []
    # fatigue to failure: the groups' fatigued fractions (3CC-r's M_F) at the recording rate
    fatigue = (GroupFatigue(character, sim.muscles.f0 * sim.muscles.strength)
               if hasattr(sim.activation, "MF") else None)
    stop_at_failure = bool(config.options.get("stop_at_failure", False))
    first = True
    step = 0
    # wall s from the call to the first physics step: character, muscles, policy, reference, world
    # (`deficit bench speed` reports it; not a table column)
    setup_s = time.perf_counter() - wall0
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
        if pusher is not None:
            pusher.before_step(sim, step)
        if step % coord_every == 0:  # muscles already evaluated at this state for the coordinator
            tau = sim.step_with_moment_arms(u, G, ms)
        else:
            tau = sim.step(u, frames)
        a = sim.activation.a
        effort += float(a @ a) * dt
        if moment_rows:
            moments.append(np.asarray(tau, dtype=float)[moment_rows[0]])
        # |x| as np.linalg.norm computes it for a vector (sqrt of x.x), without its overhead
        nd = math.sqrt(float(tau_des.dot(tau_des)))
        if nd > 1e-6:
            dtau = tau_des - tau
            short_num += (math.sqrt(float(dtau.dot(dtau))) / nd) ** 2
            short_cnt += 1
        state = sim.io.read()
        if count_flights:
            flights.step(any(link in foot_links for link, _ in sim.contacts()), t)
        if (step + 1) % rec_every == 0:
            t1 = (step + 1) * dt
            if fatigue is not None:
                fatigue.update(sim.activation.MF, t1)
            reason, lost = recorder.judge(state, t1)
            if reason:
                fall_reason, fall_time = reason, t1
                break
            if achieved_until is None and lost:
                achieved_until = t1
                if stop_at_failure:
                    break
            if frame_callback is not None:
                frame_callback(sim, t1, a)
            if want_traces:
                times.append(t1)
                phases.append(policy.phase(t1))
                acts.append(a.astype(np.float32))
    t_end = fall_time if fall_reason else (achieved_until if stop_at_failure and achieved_until is not None
                                           else n_steps * dt)
    v = verdict(t_end, fall_reason, fall_time, achieved_until, success_frames,
                layer.reference if count_flights else None, flights.count)
    tr = None
    if want_traces:
        tr = EpisodeTraces(time_s=np.asarray(times, dtype=float), phase=np.asarray(phases, dtype=float),
                           activations=np.asarray(acts, dtype=np.float32).reshape(len(acts), M),
                           muscle_names=list(sim.muscles.names))
    groups_full = {g: character.resolve(g, "both") for g in character.groups}
    res = EpisodeResult.for_config(
        config,
        survived_frames=v.survived_frames, clip_frames=clip_frames, survived=v.survived,
        achieved=v.achieved, success=v.success, fall_reason=v.fall_reason, fall_time_s=v.fall_time_s,
        tracking_error_rad=float(np.mean(recorder.track_err)) if recorder.track_err else math.nan,
        ee_deviation_m=float(np.mean(recorder.ee_dev)) if recorder.ee_dev else math.nan,
        pelvis_deviation_m=float(np.mean(recorder.pelvis_dev)) if recorder.pelvis_dev else math.nan,
        effort=effort, torque_shortfall=math.sqrt(short_num / short_cnt) if short_cnt else math.nan,
        wall_time_s=time.perf_counter() - wall0, sim_time_s=(step + 1) * dt,
    )
    if fatigue is not None or res.fatigue_reference:  # a fatigue sweep's no-fatigue reference has a time too
        res.time_to_failure_s, res.ttf_censored = time_to_failure(res.fall_reason, res.fall_time_s, res.sim_time_s)
    if fatigue is not None:
        for column, value in fatigue.summary().items():
            setattr(res, column, value)
    res.setup_s = setup_s  # wall s before the first physics step (not a table column)
    res.flights = flights.count  # hops that left the ground (clips with flight phases); not a table column
    # issue 16's measures (`deficit run --json`; not table columns)
    res.peak_joint_moment_nm_per_kg = peak_joint_moments(moment_rows, moments)
    # the pelvis' horizontal displacement over the simulated time: the rule of `deficit motion info`'s speed_m_s
    res.speed_m_s = horizontal_speed_m_s(start_pos, state.base_pos, res.sim_time_s)
    res.push = pusher.record() if pusher is not None else None  # the test perturbation, as delivered
    res.reference_flights = v.reference_flights
    if tr is not None:
        res.traces = tr
        res.group_activation = group_activation_from_traces(tr, groups_full)
    return res
