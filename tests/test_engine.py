"""The muscle-actuated humanoid in PyBullet: muscles are the only actuators (issue 2 §5, issue 4 §5)."""
import numpy as np

from deficit.engine import MuscleSim
from deficit.model.kinematics import rest_pose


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


def test_no_motor_or_external_actuation(character):
    """With strength 0 (no active, no passive muscle force) every joint's applied torque is exactly zero."""
    sim = MuscleSim(character)
    sim.set_strength(np.zeros(sim.muscles.M))
    sim.reset([0, 0.89, 0], [0, 0, 0, 1], rest_pose(character.spec))
    u = np.ones(sim.muscles.M)  # full excitation, but zero strength
    for _ in range(120):
        tau = sim.step(u)
        assert np.all(tau == 0.0)
        states = sim.p.getJointStatesMultiDof(sim.body, sim.io.indices)
        for s in states:
            assert np.allclose(s[3], 0.0), s[3]  # the motor torque PyBullet applied
    # the floating base carries no actuator: a dropped ragdoll only falls under gravity
    lin, _ = sim.p.getBaseVelocity(sim.body)
    sim.close()
    assert lin[1] < -0.1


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
