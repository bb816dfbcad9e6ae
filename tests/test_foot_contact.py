"""The soles' torsional friction (deficit.skeleton.humanoid.FOOT_SPINNING_FRICTION_M, issue 16).

A PyBullet contact point transmits no moment about its normal unless the bodies have spinning friction,
so a foot standing on one heel or toe point would spin under any yaw moment; a sole's contact patch
resists up to (2/3) mu r N (Coulomb friction over a disc of radius r). These tests check, in PyBullet
itself, the limit the humanoid's constant is derived from: per contact point, (foot spinning friction x
ground mu + ground spinning friction x foot mu) x normal force (Bullet's
btManifoldResult::calculateCombinedSpinningFriction), and that the humanoid's soles, and only they, have it.
"""
from __future__ import annotations

import numpy as np
import pybullet
import pytest
from pybullet_utils.bullet_client import BulletClient

from deficit._quiet import quiet_c_stdout
from deficit.skeleton.humanoid import FOOT_BODIES, FOOT_SPINNING_FRICTION_M, load_humanoid, make_world

G = 9.81


def _spin_rate(spinning: float, ground_mu: float, torque_nm: float, mass: float = 10.0) -> float:
    """Yaw rate (rad/s) after 0.5 s of a sphere (one contact point) resting on the ground under a yaw
    torque; the sphere has lateral friction 1 and the given spinning friction, the ground ground_mu and none."""
    with quiet_c_stdout():
        p = BulletClient(connection_mode=pybullet.DIRECT)
    try:
        p.setGravity(0, 0, -G)
        p.setTimeStep(1.0 / 240.0)
        plane = p.createMultiBody(0, p.createCollisionShape(p.GEOM_PLANE))
        p.changeDynamics(plane, -1, lateralFriction=ground_mu, spinningFriction=0.0)
        ball = p.createMultiBody(mass, p.createCollisionShape(p.GEOM_SPHERE, radius=0.05), basePosition=[0, 0, 0.05])
        p.changeDynamics(ball, -1, lateralFriction=1.0, spinningFriction=spinning, rollingFriction=0.0,
                         linearDamping=0.0, angularDamping=0.0)
        for _ in range(120):
            p.applyExternalTorque(ball, -1, [0, 0, torque_nm], p.WORLD_FRAME)
            p.stepSimulation()
        return abs(p.getBaseVelocity(ball)[1][2])
    finally:
        p.disconnect()


def test_bullet_spinning_friction_limit_per_contact_point():
    """With the humanoid's constant and the world's ground (mu 0.9), a point carrying 10 kg holds a yaw
    moment below FOOT_SPINNING_FRICTION_M * 0.9 * m g (1.77 N·m) and spins above it; without spinning
    friction it spins under a tenth of that."""
    limit = FOOT_SPINNING_FRICTION_M * 0.9 * 10.0 * G
    assert limit == pytest.approx(1.766, abs=0.01)
    assert _spin_rate(FOOT_SPINNING_FRICTION_M, 0.9, 0.8 * limit) < 0.05
    assert _spin_rate(FOOT_SPINNING_FRICTION_M, 0.9, 1.25 * limit) > 1.0
    assert _spin_rate(0.0, 0.9, 0.1 * limit) > 1.0


def test_patch_radius_of_the_constant_is_a_heel_or_forefoot():
    """(2/3) mu r = FOOT_SPINNING_FRICTION_M x mu  ->  r = 1.5 x 0.02 m = 3 cm: a heel pad's or a
    forefoot's contact patch, well inside the sole (half width 4.5 cm, half length 8.85 cm)."""
    r = 1.5 * FOOT_SPINNING_FRICTION_M
    assert 0.02 <= r <= 0.045


def test_only_the_soles_have_spinning_friction():
    with quiet_c_stdout():
        p = BulletClient(connection_mode=pybullet.DIRECT)
    try:
        make_world(p)
        body = load_humanoid(p)
        spins = {p.getJointInfo(body, j)[12].decode(): p.getDynamicsInfo(body, j)[7] for j in range(p.getNumJoints(body))}
        for name, sp in spins.items():
            assert sp == pytest.approx(FOOT_SPINNING_FRICTION_M if name in FOOT_BODIES else 0.0), name
        assert set(FOOT_BODIES) <= set(spins)
        assert np.isclose(p.getDynamicsInfo(body, -1)[7], 0.0)
    finally:
        p.disconnect()
