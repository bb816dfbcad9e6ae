"""DeepMimic walk: motion loader, 197-d state, stable PD, torque-only walking."""
import json

import numpy as np
import pybullet
import pytest
from pybullet_utils.bullet_client import BulletClient

from deficit.control.layers.deepmimic import (
    ACTION_JOINTS,
    DEEPMIMIC_GAINS,
    DeepMimicActor,
    DeepMimicWalkLayer,
    qmul,
)
from deficit.sim.torque_only import run_torque_only
from deficit.skeleton.humanoid import humanoid_spec, load_humanoid, make_world
from deficit.skeleton.state import StateIO
from deficit.motion.deepmimic import deepmimic_motion_path, load_deepmimic_motion, trajectory_to_deepmimic


@pytest.fixture(scope="module")
def layer():
    return DeepMimicWalkLayer()


@pytest.fixture()
def world():
    p = BulletClient(pybullet.DIRECT)
    make_world(p)
    body = load_humanoid(p)
    io = StateIO(p, body, humanoid_spec())
    yield p, body, io
    p.disconnect()


# -- motion file ---------------------------------------------------------------------------------


def test_walk_clip_loads():
    path = deepmimic_motion_path("walk")
    t = load_deepmimic_motion(path)
    raw = json.load(open(path))["Frames"]
    assert t.num_frames == 39 and t.loop
    assert t.fps == pytest.approx(1 / 0.033332)
    np.testing.assert_allclose(t.cycle_offset_m, np.array(raw[-1][1:4]) - np.array(raw[0][1:4]))
    assert t.cycle_offset_m[0] == pytest.approx(1.23859)  # the file's last minus first root x, m (one cycle)
    # file stores w first: frame 0 root (w, x, y, z) -> our (x, y, z, w)
    w, x, y, z = raw[0][4:8]
    np.testing.assert_allclose(t.root_quat[0], np.array([x, y, z, w]) / np.linalg.norm([x, y, z, w]), atol=1e-9)
    assert set(t.joint_q) == set(ACTION_JOINTS)
    assert t.joint_q["right_knee"].shape == (39,) and t.joint_q["right_hip"].shape == (39, 4)
    assert t.joint_q["right_knee"][0] == pytest.approx(raw[0][20])


def test_clip_roundtrip(tmp_path):
    t = load_deepmimic_motion(deepmimic_motion_path("walk"))
    out = tmp_path / "walk.txt"
    trajectory_to_deepmimic(t, str(out))
    t2 = load_deepmimic_motion(str(out))
    assert t2.loop and t2.num_frames == t.num_frames and t2.fps == pytest.approx(t.fps)
    np.testing.assert_allclose(t2.root_pos, t.root_pos, atol=1e-9)
    for k in t.joint_q:
        np.testing.assert_allclose(t2.joint_q[k], t.joint_q[k], atol=1e-8)


def test_nonuniform_clip_resampled():
    t = load_deepmimic_motion(deepmimic_motion_path("roll"))  # frame durations 1/60 and 1/30
    assert t.fps == pytest.approx(60.0, rel=1e-3)
    assert np.allclose(np.linalg.norm(t.root_quat, axis=1), 1.0)


def test_reference_pose_is_physical(world):
    """Feet on the ground and the pelvis at walking height: catches a w/x quaternion mix-up."""
    p, body, io = world
    t = load_deepmimic_motion(deepmimic_motion_path("walk"))
    spec = humanoid_spec()
    feet = [spec.bodies["right_ankle"].index, spec.bodies["left_ankle"].index]
    for ts in np.linspace(0, t.duration_s, 9):
        pos, quat, jq = t.pose_at(ts)
        io.reset(pos, quat, [jq[j.name] for j in io.joints])
        ys = [p.getLinkState(body, f)[0][1] for f in feet]
        assert min(ys) < 0.08 and max(ys) < 0.3
        head = p.getLinkState(body, spec.bodies["neck"].index)[0][1]
        assert head > 1.3


# -- policy and state ----------------------------------------------------------------------------


def test_actor_shapes_and_output():
    a = DeepMimicActor()
    assert [w.shape for w, _ in a.weights] == [(197, 1024), (1024, 512), (512, 36)]
    assert a.s_mean.shape == (197,) and a.a_std.shape == (36,)
    out = a(a.s_mean)
    assert out.shape == (36,) and np.all(np.isfinite(out))


def test_state_vector(world, layer):
    p, body, io = world
    assert not layer.random_phase
    layer.reset(p, body, io, np.random.default_rng(0))
    s = layer.state_vector(p, body, 0.0)
    assert s.shape == (197,) and np.all(np.isfinite(s))
    assert s[0] == pytest.approx(0.0)
    assert s[1] == pytest.approx(p.getBasePositionAndOrientation(body)[0][1])
    assert layer.state_vector(p, body, layer.reference.duration_s * 0.25)[0] == pytest.approx(0.25)
    # link quaternions (w first) are unit with w >= 0
    q = s[2:107].reshape(15, 7)[:, 3:7]
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0) and np.all(q[:, 0] >= 0)
    # heading invariance: yawing and moving the whole character leaves the state unchanged
    st = io.read()
    yaw = np.array([0.0, np.sin(0.6), 0.0, np.cos(0.6)])  # 1.2 rad about +Y
    io.reset(st.base_pos + np.array([3.0, 0.0, -2.0]), qmul(yaw, st.base_quat), st.joint_q)
    s2 = layer.state_vector(p, body, 0.0)
    assert np.abs(s2[:107] - s[:107]).max() < 1e-6
    # and a pitch changes it (the test can fail)
    pitch = np.array([0.0, 0.0, np.sin(0.1), np.cos(0.1)])
    io.reset(st.base_pos, qmul(pitch, st.base_quat), st.joint_q)
    assert np.abs(layer.state_vector(p, body, 0.0)[:107] - s[:107]).max() > 1e-2


def test_stable_pd_matches_pybullet_utils(world, layer):
    """Our vectorized stable PD equals pybullet_utils.pd_controller_stable (DeepMimic's Python SPD)."""
    from pybullet_utils import pd_controller_stable

    p, body, io = world
    lay = DeepMimicWalkLayer(mass_matrix_every=1, bias_every=1)
    lay.reset(p, body, io, np.random.default_rng(3))
    for k in range(20):
        st = io.read()
        tau = lay.desired_torques(p, body, io, st, k / 240)
        io.apply_torques(tau)
        p.stepSimulation()
    st = io.read()
    tau = lay.desired_torques(p, body, io, st, 20 / 240)
    targets = lay.action_targets()
    des, kp, kd, mf = [0.0] * 7, [0.0] * 7, [0.0] * 7, [0.0] * 7
    for n in ACTION_JOINTS:
        t = targets[n]
        m = 4 if np.ndim(t) else 1
        des += list(t) if m == 4 else [t]
        g = DEEPMIMIC_GAINS[n]
        kp += [g[0]] * m
        kd += [g[1]] * m
        mf += [g[2]] * m
    ref = pd_controller_stable.PDControllerStableMultiDof(p).computePD(
        body, [j.index for j in io.joints], des, [0.0] * 43, kp, kd, mf, 1 / 240
    )
    ref28 = np.asarray(ref)[lay._dof_in_43]
    assert np.abs(ref28).max() > 1.0
    np.testing.assert_allclose(tau, ref28, atol=1e-3)


def test_layer_returns_torques_only(world, layer):
    """desired_torques must not apply anything: stepping after it with zero torques = free fall."""
    p, body, io = world
    layer.reset(p, body, io, np.random.default_rng(1))
    st = io.read()
    tau = layer.desired_torques(p, body, io, st, 0.0)
    assert tau.shape == (28,) and np.all(np.isfinite(tau)) and np.abs(tau).max() > 1.0
    st2 = io.read()
    np.testing.assert_allclose(st2.base_pos, st.base_pos)


# -- torque-only walking -------------------------------------------------------------------------


class _Zero(DeepMimicWalkLayer):
    """DeepMimic's start, no torques."""

    def desired_torques(self, p, body, io, state, t_s):
        return np.zeros(28)


def test_zero_torque_falls():
    r = run_torque_only(_Zero(), 3.0, seed=0)
    # a dropped body: a knee is on the ground after 0.29 s (measured)
    assert not r["survived"] and r["t_end_s"] < 0.5, (r["t_end_s"], r["fall_reason"])


def test_short_walk(layer):
    r = run_torque_only(layer, 3.0, seed=0)
    assert r["survived"], r["fall_reason"]
    assert r["t_end_s"] == pytest.approx(3.0)
    # measured 2.38 m in 3 s (0.79 m/s)
    assert r["displacement_m"] > 1.8 and r["distance_m"] > 1.8
    # DESIGN: its stable-PD torques peak at hip ~200 N·m (measured 155 right, 200 = its force limit, left)
    assert min(r["peak_torque_per_joint"]["right_hip"], r["peak_torque_per_joint"]["left_hip"]) > 100


def test_random_phase_reset(world):
    p, body, io = world
    lay = DeepMimicWalkLayer(random_phase=True)
    lay.reset(p, body, io, np.random.default_rng(5))
    t1 = lay.t_start_s
    lay.reset(p, body, io, np.random.default_rng(5))
    assert lay.t_start_s == t1 and 0.0 < t1 < lay.reference.duration_s
    assert lay.phase(0.0) == pytest.approx(t1 / lay.reference.duration_s)
    assert p.getDynamicsInfo(body, 5)[1] == pytest.approx(0.9)  # DeepMimic's friction, set at reset
    pos, _, _ = lay.reference_pose(0.0)
    np.testing.assert_allclose(p.getBasePositionAndOrientation(body)[0], pos, atol=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(5))
def test_walk_20s(layer, seed):
    r = run_torque_only(layer, 20.0, seed=seed)
    assert r["survived"], (seed, r["t_end_s"], r["fall_reason"])
    assert r["displacement_m"] > 5.0


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(5))
def test_walk_20s_random_phase(seed):
    r = run_torque_only(DeepMimicWalkLayer(random_phase=True), 20.0, seed=seed)
    assert r["survived"], (seed, r["t_end_s"], r["fall_reason"])


# measured (10/10 seeds x 20 s): hip flexion/extension 150, hip abduction/rotation 90, knee 80, ankle 60
# (35 also walks), chest 80, shoulder 40, elbow 30, neck 20 N·m. Hip 90 on all axes falls within ~1 s.
WALKING_LIMITS = {"right_hip.z": 150, "left_hip.z": 150, "right_hip.x": 90, "left_hip.x": 90, "right_hip.y": 90,
                  "left_hip.y": 90, "right_knee": 80, "left_knee": 80, "right_ankle": 60, "left_ankle": 60,
                  "chest": 80, "right_shoulder": 40, "left_shoulder": 40, "right_elbow": 30, "left_elbow": 30,
                  "neck": 20}


@pytest.mark.slow
def test_walk_clipped_to_limits(layer):
    for seed in range(3):
        r = run_torque_only(layer, 20.0, seed=seed, torque_limits=WALKING_LIMITS)
        assert r["survived"], (seed, r["t_end_s"], r["fall_reason"])
        assert max(r["peak_torque_per_joint"].values()) <= 150 + 1e-9


@pytest.mark.slow
def test_walk_fails_with_weak_hips(layer):
    lim = dict(WALKING_LIMITS, **{"right_hip.z": 90, "left_hip.z": 90})
    r = run_torque_only(layer, 20.0, seed=0, torque_limits=lim)
    assert not r["survived"]


def test_torque_limit_vector():
    from deficit.sim.torque_only import torque_limit_vector

    names = humanoid_spec().dof_names
    v = torque_limit_vector({"right_hip": 100, "right_hip.z": 150, "neck": 5})
    assert v[names.index("right_hip.x")] == 100 and v[names.index("right_hip.z")] == 150
    assert v[names.index("neck.y")] == 5 and np.isinf(v[names.index("left_hip.x")])
    assert np.all(torque_limit_vector(7.0) == 7.0)
    with pytest.raises(KeyError):
        torque_limit_vector({"rihgt_hip": 1})


def test_clipping_is_applied(layer):
    r = run_torque_only(layer, 0.5, seed=0, torque_limits=10.0)
    assert max(r["peak_torque_per_dof"].values()) <= 10.0 + 1e-12
    assert max(r["peak_desired_per_dof"].values()) > 10.0 and r["clip_fraction"] > 0
