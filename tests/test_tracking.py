"""Tracking layer: our kinematics against PyBullet, and torque-only episodes (issue 4, section 5)."""
import math

import numpy as np
import pybullet
import pytest
from pybullet_utils.bullet_client import BulletClient

from deficit.skeleton.dynamics import Kinematics, inertia_from_pybullet, quat_to_mat, state_velocity
from deficit.control.layers.tracking import SOLE_POINT, TrackingLayer
from deficit.model.rig import REALISTIC_LIMITS
from deficit.sim.torque_only import run_torque_only, torque_limit_vector
from deficit.skeleton.humanoid import humanoid_spec, load_humanoid, make_world
from deficit.skeleton.state import StateIO
from deficit.motion.authored import balance_clip, jumping_jack_clip


@pytest.fixture(scope="module")
def balance():
    return balance_clip()


@pytest.fixture(scope="module")
def jack():
    return jumping_jack_clip()


@pytest.fixture(scope="module")
def world():
    p = BulletClient(pybullet.DIRECT)
    make_world(p)
    body = load_humanoid(p)
    spec = humanoid_spec()
    yield p, body, spec, StateIO(p, body, spec)
    p.disconnect()


def _random_state(io, rng):
    qs, qd = [], []
    for j in io.joints:
        if j.kind == "spherical":
            q = rng.normal(size=4)
            qs.append(q / np.linalg.norm(q))
            qd.append(rng.normal(size=3))
        else:
            qs.append(rng.uniform(-1.5, 0.0))
            qd.append(rng.normal())
    bq = rng.normal(size=4)
    io.reset([0.3, 1.2, -0.2], bq / np.linalg.norm(bq), qs, base_lin_vel=rng.normal(size=3),
             base_ang_vel=rng.normal(size=3), joint_qd=qd)
    return io.read()


def test_kinematics_match_pybullet(world):
    p, body, spec, io = world
    kin = Kinematics(spec, inertia_from_pybullet(p, body, spec))
    rng = np.random.default_rng(3)
    for _ in range(3):
        s = _random_state(io, rng)
        F = kin.fk_state(s)
        v = state_velocity(s)
        Jv, Jw = F.body_jacobians()
        ls = p.getLinkStates(body, list(range(15)), computeLinkVelocity=1, computeForwardKinematics=1)
        ke = 0.0
        for i in range(15):
            np.testing.assert_allclose(F.com[i + 1], ls[i][0], atol=1e-6)
            np.testing.assert_allclose(F.pos[i + 1], ls[i][4], atol=1e-6)
            np.testing.assert_allclose(Jv[i + 1] @ v, ls[i][6], atol=1e-6)
            np.testing.assert_allclose(Jw[i + 1] @ v, ls[i][7], atol=1e-6)
            R = quat_to_mat(np.array(ls[i][5]))
            I = R @ kin.inertia_local[i + 1] @ R.T
            w, lv = np.array(ls[i][7]), np.array(ls[i][6])
            ke += 0.5 * kin.mass[i + 1] * lv @ lv + 0.5 * w @ I @ w
        assert abs(0.5 * v @ F.mass_matrix() @ v - ke) < 1e-4 * ke
        np.testing.assert_allclose(F.mass_matrix(), F.mass_matrix_numpy(), atol=1e-10)
        Jv, _ = F.body_jacobians()
        np.testing.assert_allclose(F.com_jacobian(), np.einsum("b,bij->ij", kin.mass, Jv) / kin.total_mass, atol=1e-12)


def test_torque_limits_vector():
    lim = torque_limit_vector(REALISTIC_LIMITS)
    names = humanoid_spec().dof_names
    assert lim[names.index("right_knee")] == 80 and lim[names.index("left_hip.z")] == 90
    assert lim[names.index("neck.x")] == 20 and lim[names.index("right_elbow")] == 20


def test_balance_single_leg_torque_only(balance):
    """Into single-leg stance and ~1.5 s on the right leg, from a perturbed start, torques only."""
    r = run_torque_only(TrackingLayer(balance), 4.6, seed=1)
    assert r["survived"] and r["achieved"], r["fall_reason"]
    assert r["t_end_s"] >= 4.59
    assert r["mean_ee_dev_m"] < 0.02  # measured 0.0030 m
    assert r["flights"] == []


def test_zero_torque_collapses(balance):
    """The same runner reports a fall when the layer's torques are not applied (tests can fail)."""
    from deficit.model.rig import rig_for
    from deficit.model.rig import fall_height_m
    from deficit.sim.outcome import RECORD_HZ

    r = run_torque_only(TrackingLayer(balance), 2.0, seed=1, torque_scale=0.0, frames_at=(0.0,))
    assert not r["survived"] and r["fall_reason"] == "pelvis_low", r["fall_reason"]
    # as fast as a dropped body: free fall from the start's pelvis height to the fall height (the
    # episode's rule), seen at the next 30 Hz check (0.875 -> 0.55 m: 0.258 s; measured 0.30 s)
    h0 = r["frames"][0.0].base_pos[1]
    t_free = math.sqrt(2.0 * (h0 - fall_height_m(rig_for(None))) / 9.81)
    assert t_free <= r["t_end_s"] <= t_free + 2.0 / RECORD_HZ, (r["t_end_s"], t_free)


def test_reference_pose_and_reset(world, balance):
    p, body, spec, io = world
    layer = TrackingLayer(balance)
    layer.reset(p, body, io, np.random.default_rng(0))
    s = io.read()
    pos, quat, joints = layer.reference_pose(0.0)
    assert np.linalg.norm(np.asarray(s.base_pos) - pos) < 0.02
    tau = layer.desired_torques(p, body, io, s, 0.0)
    assert tau.shape == (28,) and np.all(np.isfinite(tau))


def test_tilted_supporting_foot_still_counts_as_stance(world, balance):
    """A supporting foot rocked onto its heel (sole centre > contact height, heel corner on the
    ground) stays in stance: treating it as airborne switched the balance off on the ground
    (through the muscles this made jumping-jack seeds 3 and 7 fall late in the clip)."""
    from deficit.skeleton.kinematics import quat_mul, rotvec_to_quat

    p, body, spec, io = world
    names = [j.name for j in spec.actuated_joints]
    shares = {}
    for corner in (True, False):
        layer = TrackingLayer(balance, corner_contact=corner)
        layer.reset(p, body, io, np.random.default_rng(0))
        ref = layer._ensure_ref()
        q = ref.joint_list(0)
        k = names.index("right_ankle")
        q[k] = quat_mul(q[k], rotvec_to_quat(np.array([0.0, 0.0, 0.45])))  # toe up, on the heel
        root = ref.root_pos[0].copy()
        F = layer.kin.fk(root, ref.root_quat[0], q)
        root[1] -= min(layer._sole_low(F).values()) - 0.003
        io.reset(root, ref.root_quat[0], q)
        s = io.read()
        F = layer.kin.fk_state(s)
        b = layer.foot_body["right"]
        assert (F.pos[b] + F.R[b] @ SOLE_POINT)[1] > 0.02  # the sole centre is off the ground
        assert layer._sole_low(F)["right"] < 0.01
        layer.desired_torques(p, body, io, s, 0.0)
        shares[corner] = set(layer.last.get("shares", {}))
    assert shares[True] == {"right", "left"}
    assert shares[False] == {"left"}


def _tilt_deg(quat) -> float:
    """Angle between the pelvis's up axis and the world's up (Y)."""
    return float(np.degrees(np.arccos(np.clip(quat_to_mat(np.asarray(quat))[1, 1], -1.0, 1.0))))


def test_jumping_jack_rep_hops_leave_ground_and_land_upright(jack):
    """One repetition (feet together -> apart -> together): both hops leave the ground (both feet
    off >= 0.05 s), the body lands upright with its COM over the feet and keeps tracking.
    (The earlier clip, a push ending on straight legs and no tuck, fails this at t ~ 2-2.6 s.)"""
    t_land = [s[0] for s in jack.segments if s[2] == "absorb"][1]  # second touch-down (feet together)
    t_chk = t_land + 0.4
    layer = TrackingLayer(jack)
    r = run_torque_only(layer, t_chk + 0.05, seed=0, frames_at=(t_chk,))
    assert r["survived"] and r["achieved"], r["fall_reason"]
    hops = [f for f in r["flights"] if f[2] >= 0.05]
    assert len(hops) == 2, r["flights"]
    state = r["frames"][t_chk]
    assert _tilt_deg(state.base_quat) < 3.0  # measured 0.5 degrees
    # against the clip's own pose at that time: feet together 0.170 m apart, COM over the soles' middle
    # (SOLE_POINT: 0.045 m ahead of the ankles); measured 0.154 m and 0.069 m
    i = int(round(t_chk * jack.fps))
    R = layer.kin.fk(jack.root_pos[i], jack.root_quat[i], {n: jack.joint_q[n][i] for n in jack.joint_q})
    F = layer.kin.fk_state(state)
    ankles = [layer.kin.body_index[f"{s}_ankle"] for s in ("right", "left")]
    width, width_clip = (X.pos[ankles[0], 2] - X.pos[ankles[1], 2] for X in (F, R))
    com, com_clip = (X.com_total[0] - 0.5 * (X.pos[ankles[0], 0] + X.pos[ankles[1], 0]) for X in (F, R))
    assert abs(com_clip - SOLE_POINT[0]) < 1e-3 and abs(width_clip - 0.17) < 0.01
    assert abs(width - width_clip) < 0.03, (width, width_clip)  # feet back together
    assert abs(com - com_clip) < 0.04, (com, com_clip)  # COM over the middle of the feet


@pytest.mark.slow
@pytest.mark.parametrize("clip_fn", [balance_clip, jumping_jack_clip])
def test_full_clip_ten_seeds(clip_fn):
    clip = clip_fn()
    ok = 0
    for seed in range(10):
        r = run_torque_only(TrackingLayer(clip), seed=seed, hold_s=1.0, stop_on_fail=True)
        hops_ok = True
        if clip.name == "jumping_jack":
            hops_ok = sum(1 for _, _, d in r["flights"] if d >= 0.05) >= 6
        ok += bool(r["success"] and hops_ok)
    assert ok >= 9


@pytest.mark.slow
def test_jumping_jack_ten_seeds_torques_085():
    """Muscles realize the torques with ~5-15% error: the jumping jack survives 15% less torque."""
    clip = jumping_jack_clip()
    ok = 0
    for seed in range(10):
        r = run_torque_only(TrackingLayer(clip), seed=seed, hold_s=1.0, torque_scale=0.85, stop_on_fail=True)
        ok += bool(r["success"] and sum(1 for _, _, d in r["flights"] if d >= 0.05) >= 6)
    assert ok >= 9
