"""The muscle-actuated humanoid in PyBullet: muscles are the only actuators (issue 2 §5, issue 4 §5, issue 13).

Each claim is checked against something the code under test cannot fool: a ragdoll built here with raw
pybullet calls that never applies a torque, a momentum balance in zero gravity, and a record of every
call the simulation makes into PyBullet compared with an independent evaluation of the Hill muscles.
(Reading PyBullet's "applied joint torque" proves nothing: it stays 0 under TORQUE_CONTROL whatever
torque is commanded.)
"""
import numpy as np
import pybullet
import pybullet_data
import pytest
from pybullet_utils.bullet_client import BulletClient

import deficit.engine as engine_module
import deficit.sim.episode as sim_module
from deficit._quiet import quiet_c_stdout
from deficit.engine import MuscleSim
from deficit.skeleton.humanoid import GLOBAL_SCALING, humanoid_urdf_path
from deficit.skeleton.kinematics import quat_to_matrix, rest_pose
from deficit.skeleton.state import StateIO
from deficit.sim.records import EpisodeConfig

from _helpers import random_pose


# ------------------------------------------------------------------------------------- helpers


def _world_params(sim: MuscleSim) -> dict:
    """What the ragdoll copies from the character's world: physics parameters and contact frictions
    (none of them can actuate anything)."""
    return {"engine": sim.p.getPhysicsEngineParameters(), "plane_friction": sim.p.getDynamicsInfo(sim.plane, -1)[1],
            "link_friction": [sim.p.getDynamicsInfo(sim.body, link)[1]
                              for link in range(-1, sim.p.getNumJoints(sim.body))],
            "link_spinning_friction": [sim.p.getDynamicsInfo(sim.body, link)[7]  # the soles' patch
                                       for link in range(-1, sim.p.getNumJoints(sim.body))]}


def _ragdoll(world: dict):
    """The same humanoid in a world of its own that never applies a torque: raw pybullet calls only
    (no deficit loader), every default joint motor set to zero force. The time step, gravity, solver
    iterations and frictions are those of the character's world (`_world_params`); everything that
    could actuate is written here."""
    src = world["engine"]
    p = BulletClient(pybullet.DIRECT)
    p.resetSimulation()
    p.setAdditionalSearchPath(pybullet_data.getDataPath())
    p.setGravity(src["gravityAccelerationX"], src["gravityAccelerationY"], src["gravityAccelerationZ"])
    p.setTimeStep(src["fixedTimeStep"])
    p.setPhysicsEngineParameter(numSolverIterations=src["numSolverIterations"], deterministicOverlappingPairs=1)
    with quiet_c_stdout():
        # DeepMimic's Y-up ground (the Z-up plane turned by -90 degrees about X), as in deficit's world
        plane = p.loadURDF("plane_implicit.urdf", [0, 0, 0], p.getQuaternionFromEuler([-np.pi / 2, 0, 0]),
                           useMaximalCoordinates=True)
        body = p.loadURDF(humanoid_urdf_path(), [0, 1, 0], [0, 0, 0, 1], globalScaling=GLOBAL_SCALING,
                          useFixedBase=False,
                          flags=p.URDF_MAINTAIN_LINK_ORDER | p.URDF_USE_SELF_COLLISION_EXCLUDE_ALL_PARENTS)
    p.changeDynamics(plane, -1, lateralFriction=world["plane_friction"])
    for link in range(-1, p.getNumJoints(body)):
        p.changeDynamics(body, link, linearDamping=0, angularDamping=0, jointDamping=0,
                         lateralFriction=world["link_friction"][link + 1])
    for link in range(-1, p.getNumJoints(body)):
        if world["link_spinning_friction"][link + 1]:
            p.changeDynamics(body, link, spinningFriction=world["link_spinning_friction"][link + 1])
    for j in range(p.getNumJoints(body)):  # PyBullet motorizes every joint by default: zero force
        kind = p.getJointInfo(body, j)[2]
        if kind == p.JOINT_REVOLUTE:
            p.setJointMotorControl2(body, j, p.VELOCITY_CONTROL, force=0)
        elif kind == p.JOINT_SPHERICAL:
            p.setJointMotorControlMultiDof(body, j, p.POSITION_CONTROL, targetPosition=[0, 0, 0, 1],
                                           positionGain=0, velocityGain=0, force=[0, 0, 0])
    return p, body


def _full_state(p, body, joints) -> np.ndarray:
    """Base pose and velocity and every joint's position and velocity, flattened."""
    parts = [*p.getBasePositionAndOrientation(body), *p.getBaseVelocity(body)]
    for s in p.getJointStatesMultiDof(body, joints):
        parts += [s[0], s[1]]
    return np.concatenate([np.ravel(x) for x in parts])


def _momentum(p, body, info):
    """Linear momentum P and angular momentum L about the centre of mass of all bodies, from PyBullet's
    centre-of-mass states; and Σ m|v|, Σ |L_i| (the size of the motion, for relative errors)."""
    pos, orn = p.getBasePositionAndOrientation(body)
    lin, ang = p.getBaseVelocity(body)
    n = len(info) - 1
    frames = [(pos, orn, lin, ang)] + [(s[0], s[1], s[6], s[7]) for s in
                                       p.getLinkStates(body, list(range(n)), computeLinkVelocity=1,
                                                       computeForwardKinematics=1)]
    m = np.array([d[0] for d in info])
    c, v, w = (np.array([f[k] for f in frames], dtype=float) for k in (0, 2, 3))
    R = quat_to_matrix(np.array([f[1] for f in frames]))  # COM frames = principal inertia frames
    spin = np.einsum("bij,bj,bkj,bk->bi", R, np.array([d[2] for d in info]), R, w)  # R diag(I) Rᵀ ω
    orbit = m[:, None] * np.cross(c - m @ c / m.sum(), v)
    P = m @ v
    return P, (orbit + spin).sum(0), float(m @ np.linalg.norm(v, axis=1)), float(np.linalg.norm(orbit + spin, axis=1).sum())


# ------------------------------------------------------------------------------------- engine


def test_zero_activation_collapses(character):
    sim = MuscleSim(character)
    sim.reset([0, 0.89, 0], [0, 0, 0, 1], rest_pose(character.spec))
    h0 = sim.pelvis_height_m()
    u = np.zeros(sim.muscles.M)
    heights = []
    for _ in range(int(1.5 / sim.timestep_s)):
        sim.step(u)
        heights.append(sim.pelvis_height_m())
    sim.close()
    assert h0 > 0.85
    assert min(heights) < 0.7 * h0, f"pelvis only dropped from {h0:.3f} to {min(heights):.3f} m"


def test_zero_strength_character_moves_exactly_like_a_ragdoll(character):
    """Strength 0 (no active and no passive force) under full excitation: the character's whole state
    equals, step by step, that of a ragdoll that never applies a torque, to rounding; and it falls.
    A motor left on, a residual torque or a root force anywhere in the engine breaks the equality."""
    rng = np.random.default_rng(0)
    sim = MuscleSim(character)
    sim.set_strength(np.zeros(sim.muscles.M))
    q0 = rest_pose(character.spec)
    # swinging limbs and a turning pelvis: a ragdoll standing still would compare little
    qd0 = [rng.normal(0, 2, 3) if j.kind == "spherical" else rng.normal(0, 2) for j in character.spec.actuated_joints]
    args = ([0, 0.9, 0], [0, 0, 0, 1], q0, (0.2, 0.0, -0.1), (0.5, 0.0, 0.8), qd0)
    sim.reset(*args)
    rp, rbody = _ragdoll(_world_params(sim))
    StateIO(rp, rbody, character.spec).reset(*args)
    joints = sim.io.indices
    u = np.ones(sim.muscles.M)
    worst = 0.0
    try:
        for _ in range(360):  # 1.5 s
            tau = sim.step(u)
            rp.stepSimulation()
            assert not np.any(tau)
            worst = max(worst, float(np.abs(_full_state(sim.p, sim.body, joints) - _full_state(rp, rbody, joints)).max()))
        h_char, h_rag = sim.pelvis_height_m(), rp.getBasePositionAndOrientation(rbody)[0][1]
    finally:
        sim.close()
        rp.disconnect()
    assert worst <= 1e-12, f"the character differs from the ragdoll by {worst:g}"  # measured: exactly 0
    assert h_char == h_rag and h_char < 0.3, h_char  # collapsed (standing: 0.89 m)


def test_floating_body_conserves_momentum_under_muscle_forces(character):
    """In zero gravity, far from the ground, muscle forces cannot change the body's linear momentum or
    its angular momentum about the centre of mass. PyBullet's first-order integrator (reduced
    coordinates) does, so the drift must shrink with the time step as 1/rate: 240 -> 960 Hz, measured
    x0.24 (P) and x0.20 (L), bound x0.35; and at 960 Hz stay below 1% of the motion's size (Σ m|v|,
    Σ|L_i|; measured 0.46% and 0.66%). An external push does not shrink with the step: on the pelvis,
    0.25 N (0.06% of body weight) gives x0.54 / x0.85, a 0.1 N·m torque 1.1% of Σ|L_i| (measured)."""
    rng = np.random.default_rng(1)
    pose = random_pose(character.spec, rng, 0.4)
    peak = rng.uniform(0, 0.3, character.muscle_layer().M)
    drift = {}
    for hz in (240, 960):
        sim = MuscleSim(character, timestep_s=1.0 / hz)
        sim.p.setGravity(0, 0, 0)
        sim.reset([0, 3.0, 0], [0, 0, 0, 1], pose)
        info = [sim.p.getDynamicsInfo(sim.body, link) for link in range(-1, sim.p.getNumJoints(sim.body))]
        n = int(1.0 * hz)
        dP = dL = size_p = size_l = torque = 0.0
        for k in range(n):  # activations rise smoothly from 0 and fall back: no step change at t = 0
            tau = sim.step(peak * np.sin(np.pi * k / n) ** 2)
            torque = max(torque, float(np.abs(tau).max()))
            P, L, sp, sl = _momentum(sim.p, sim.body, info)
            dP, dL = max(dP, float(np.linalg.norm(P))), max(dL, float(np.linalg.norm(L)))
            size_p, size_l = max(size_p, sp), max(size_l, sl)
        assert not sim.p.getContactPoints(sim.body, sim.plane)
        sim.close()
        drift[hz] = (dP, dL, size_p, size_l)
        assert torque > 20.0 and size_p > 10.0  # the muscles really move the limbs (measured 40-90 N·m, 24 kg m/s)
    (p1, l1, _, _), (p4, l4, sp4, sl4) = drift[240], drift[960]
    assert p4 < 0.35 * p1 and l4 < 0.35 * l1, drift
    assert p4 < 0.01 * sp4 and l4 < 0.01 * sl4, drift


def test_muscle_torques_reach_the_joints(character):
    """Full excitation of the right vasti in the air extends a flexed right knee."""
    sim = MuscleSim(character)
    q = rest_pose(character.spec)
    knee = [j.name for j in character.spec.actuated_joints].index("right_knee")
    q[knee] = -1.0
    sim.reset([0, 2.0, 0], [0, 0, 0, 1], q)
    u = np.zeros(sim.muscles.M)
    for m in character.resolve("vasti", "right"):
        u[character.muscle_names.index(m)] = 1.0
    for _ in range(24):
        sim.step(u)
    angle = sim.p.getJointState(sim.body, character.spec.joint("right_knee").index)[0]
    sim.close()
    assert angle > -0.7, angle


# ------------------------------------------------------------------------------------- episodes

# PyBullet calls that push the character (or hold it) other than through its joints
EXTERNAL = ("applyExternalForce", "applyExternalTorque", "createConstraint", "changeConstraint")
# calls that, after the first physics step, would change the character's state or dynamics
STATE_CHANGES = ("resetBasePositionAndOrientation", "resetBaseVelocity", "resetJointState", "resetJointStates",
                 "resetJointStateMultiDof", "resetJointStatesMultiDof", "changeDynamics", "setGravity",
                 "setTimeStep", "setPhysicsEngineParameter", "resetSimulation", "loadURDF")
MOTOR = ("setJointMotorControl2", "setJointMotorControlArray", "setJointMotorControlMultiDof",
         "setJointMotorControlMultiDofArray")


class _Recorder:
    """Wraps an episode: every PyBullet call of its world, with the number of physics steps before it."""

    def __init__(self, monkeypatch, character):
        self.calls, self.sims, self.ref_tau, self.bad = [], [], [], []
        rec = self

        class SpyClient(BulletClient):
            def __getattr__(self, name):
                attr = super().__getattr__(name)
                if not callable(attr) or name.startswith("get") or name.startswith("calculate"):
                    return attr
                client = self._client

                def spy(*args, **kwargs):
                    rec.on_call(client, name, args, kwargs)
                    return attr(*args, **kwargs)
                return spy

        class RecordedSim(MuscleSim):
            def __init__(self, *args, **kwargs):
                super().__init__(*args, **kwargs)
                self.client_id = self.p._client
                self.steps = 0
                # the independent evaluation: deficit's numpy reference of the muscle model (not the
                # compiled kernel the episode uses), fed the activations and PyBullet's link frames
                self.reference = character.muscle_layer(keep_passive=self.muscles.keep_passive)
                rec.sims.append(self)

        for name in EXTERNAL:  # on any client, through BulletClient or the module
            monkeypatch.setattr(pybullet, name, lambda *a, _n=name, **k: self.bad.append((_n, a, k)))
        monkeypatch.setattr(engine_module, "BulletClient", SpyClient)
        monkeypatch.setattr(sim_module, "MuscleSim", RecordedSim)

    def on_call(self, client, name, args, kwargs):
        sim = next((s for s in self.sims if s.client_id == client), None)
        steps = sim.steps if sim is not None else 0
        self.calls.append((name, steps, args, kwargs))
        if sim is None:
            return
        if name == "stepSimulation":
            sim.steps += 1
        elif name == "setJointMotorControlMultiDofArray" and kwargs.get("controlMode", args[2] if len(args) > 2 else None) \
                == pybullet.TORQUE_CONTROL:
            if sim.steps == 0 and not self.ref_tau:
                sim.reference.set_strength(sim.muscles.strength)
                sim.reference.reset()
                sim.initial_state = sim.io.read()
                sim.world = _world_params(sim)
            frames = sim.link_frames()  # the state the torques act on
            tau, _ = sim.reference.step(*frames, sim.activation.a.copy(), sim.timestep_s)
            self.ref_tau.append((tau, np.concatenate([np.ravel(f) for f in kwargs["forces"]])))


@pytest.mark.parametrize("motion", ["walk", "balance", "jumping_jack"])
def test_episode_actuates_only_through_muscle_torques(character, monkeypatch, motion):
    """During an episode (each shipped motion, its shipped policy), after set-up: no external force,
    torque or constraint on anything, no state reset, no dynamics change, no motor call but one
    TORQUE_CONTROL call per physics step on every actuated joint whose torques are the Hill muscles'
    of the current activations (evaluated independently). At set-up, every joint motor is set to
    zero force and zero gains."""
    rec = _Recorder(monkeypatch, character)
    r = sim_module.run_episode(EpisodeConfig(motion=motion, seed=0, duration_s=0.5), traces=False)
    assert r.success, r.fall_reason
    assert not rec.bad, rec.bad[:3]
    (sim,) = rec.sims
    n_steps = int(round(0.5 / sim.timestep_s))
    assert sim.steps == n_steps
    setup = [c for c in rec.calls if c[1] == 0]
    after = [c for c in rec.calls if c[1] > 0 or c[0] == "setJointMotorControlMultiDofArray"]
    for name, _, args, kwargs in setup:  # default motors switched off: zero force, zero gains
        if name in ("setJointMotorControl2", "setJointMotorControlMultiDof"):
            force = kwargs.get("force", 0.0)
            assert not np.any(force) and not kwargs.get("positionGain", 0) and not kwargs.get("velocityGain", 0), \
                (name, args, kwargs)
    assert not [c for c in after if c[0] in STATE_CHANGES], [c[:2] for c in after if c[0] in STATE_CHANGES][:5]
    motor = [c for c in after if c[0] in MOTOR]
    assert {c[0] for c in motor} == {"setJointMotorControlMultiDofArray"}
    assert len(motor) == n_steps  # one call per physics step
    for name, _, args, kwargs in motor:
        assert args[0] == sim.body and list(args[1]) == sim.io.indices and args[2] == pybullet.TORQUE_CONTROL
    assert len(rec.ref_tau) == n_steps
    worst = max(float(np.abs(ref - applied).max()) for ref, applied in rec.ref_tau)
    size = max(float(np.abs(ref).max()) for ref, _ in rec.ref_tau)
    assert size > 20.0  # the muscles really work (N·m)
    assert worst <= 1e-7 * size, f"applied torques differ from the muscles' by {worst:g} N·m"


def test_zero_strength_episode_moves_exactly_like_a_ragdoll(character, monkeypatch):
    """A balance episode with every muscle at strength 0 (the policy, the coordinator and the recorder
    all running): from the state it starts in, the character follows the ragdoll's trajectory exactly
    at every recorded frame, and falls."""
    rec = _Recorder(monkeypatch, character)
    frames = []
    cfg = EpisodeConfig(motion="balance", seed=0, duration_s=3.0, strength={m: 0.0 for m in character.muscle_names})
    r = sim_module.run_episode(cfg, traces=False, frame_callback=lambda sim, t, a: frames.append(
        (sim.steps, _full_state(sim.p, sim.body, sim.io.indices))))
    # falls like a dropped body: pelvis below 0.55 m at 0.30 s (free fall from 0.87 m: 0.255 s)
    assert not r.survived and r.fall_reason == "pelvis_low" and r.fall_time_s < 0.4, (r.fall_reason, r.fall_time_s)
    assert not rec.bad
    (sim,) = rec.sims
    assert len(frames) >= 5
    rp, rbody = _ragdoll(sim.world)  # the world as it was when the first torques were applied
    try:
        s0 = sim.initial_state
        StateIO(rp, rbody, character.spec).reset(s0.base_pos, s0.base_quat, s0.joint_q, s0.base_lin_vel,
                                                 s0.base_ang_vel, s0.joint_qd)
        done = 0
        for steps, state in frames:
            while done < steps:
                rp.stepSimulation()
                done += 1
            # to rounding: exactly 0 before the soles had spinning friction, 2.0e-12 since (measured over the
            # 3 s; a torque of 1e-3 N·m left on a limb of 0.01 kg·m² changes its velocity by 1e-2 rad/s in 0.1 s)
            assert np.abs(_full_state(rp, rbody, sim.io.indices) - state).max() <= 1e-10, steps
    finally:
        rp.disconnect()
