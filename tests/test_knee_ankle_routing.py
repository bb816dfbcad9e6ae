"""Knee and ankle routing over the joint range (issue 15 item 2, issue 14 §3): the quadriceps wrap over the
femoral condyles in deep knee flexion (deficit/assets/humanoid_muscles.yaml; the wrap is routing.wrap_cylinder,
tested in test_shoulder_routing.py); the toe extensors' dorsiflexion moment arm in plantarflexion is a known,
documented gap (strict xfail below).

Reference: Rajagopal et al. 2016 (Rajagopal2016.osim, IEEE TBME 63:2068), OpenSim 4.6 `computeMomentArm`
measured on this machine through `deficit validate muscles` (deficit/osim/oracle.py: f0-weighted group mean,
every other coordinate at zero, x the leg-length ratio 1.034), pinned here in cm so the test runs without
OpenSim; tests/test_osim_oracle.py recomputes them when OpenSim and the model are present.
"""
import numpy as np
import pytest

from deficit.skeleton.kinematics import rest_pose

from _helpers import assert_compiled_step_matches_numpy, assert_wrapped_moment_arms_match_fd, frames, random_pose
from test_muscles import _fd_moment_arms
from test_hip_routing import WRAPPED as HIP_WRAPPED
from test_shoulder_routing import WRAPPED as SHOULDER_WRAPPED, _wrap_engaged

QUADRICEPS = ("rectus_femoris", "vastus_medialis_proximal", "vastus_medialis_distal", "vastus_lateralis_proximal",
              "vastus_lateralis_distal", "vastus_intermedius_proximal", "vastus_intermedius_distal")
# Rajagopal 2016, knee-extension moment arm magnitude (cm, scaled) at knee flexion 0, 10, ..., 120°
KNEE_DEG = np.arange(0, 121, 10)
RAJAGOPAL_KNEE_CM = {
    "vasti": [4.38, 4.61, 4.53, 4.32, 4.00, 3.72, 3.46, 2.95, 2.46, 2.06, 1.94, 2.26, 2.90],
    "rectus_femoris": [4.89, 4.93, 4.85, 4.75, 4.51, 4.29, 4.05, 3.55, 3.02, 2.42, 1.99, 2.34, 3.07],
}
# Rajagopal 2016, dorsiflexion moment arm (cm, scaled) at ankle -30, -15, 0, 15, 20° (dorsiflexion positive)
ANKLE_DEG = (-30, -15, 0, 15, 20)
RAJAGOPAL_ANKLE_CM = {
    "extensor_digitorum_longus": [3.20, 3.50, 3.73, 3.84, 3.83],   # edl_r
    "extensor_hallucis_longus": [3.40, 3.75, 4.01, 4.15, 4.16],    # ehl_r
    "tibialis_anterior": [3.62, 4.07, 4.40, 4.55, 4.54],           # tibant_r
}


@pytest.fixture(scope="module")
def hu():
    from deficit.osim.oracle import Humanoid

    return Humanoid()


def _group_arm_cm(hu, group, dof, sign, deg):
    r = hu.moment_arms(dof, sign, np.radians(deg))
    idx = hu.group(group)
    return 100 * float(np.dot(hu.f0[idx], r[idx]) / hu.f0[idx].sum())


def _knee_pose(character, deg, q=None):
    names = [j.name for j in character.spec.actuated_joints]
    q = rest_pose(character.spec) if q is None else q
    for side in ("right", "left"):
        q[names.index(f"{side}_knee")] = -np.radians(deg)  # humanoid knee flexion is negative
    return q


def _quad_wraps(character, layer):
    return [w for w in range(layer.W) if character.muscle_names[layer.wrap_muscle[w]].rsplit("_", 1)[0] in QUADRICEPS]


def _engaged(layer, pos, rot, wraps):
    """Per wrap in `wraps`: does the path touch its cylinder at this pose?"""
    every = _wrap_engaged(layer, pos, rot)
    return [every[w] for w in wraps]


# ------------------------------------------------------------------ the quadriceps over deep knee flexion
def test_the_wrapped_muscles(character, layer):
    names = {character.muscle_names[m] for m in layer.wrap_muscle}
    assert names == {f"{m}_{s}" for m in SHOULDER_WRAPPED + QUADRICEPS + HIP_WRAPPED for s in "rl"}


@pytest.mark.parametrize("group", sorted(RAJAGOPAL_KNEE_CM))
def test_quadriceps_moment_arm_follows_rajagopal_from_0_to_120_deg(hu, group):
    """Within 30 % of Rajagopal every 10° from 0 to 120° (the oracle's grid is 0/30/60/90/120), except rectus
    femoris at 100°: Rajagopal's moment arm dips to 1.99 cm there before its own condyle cylinder takes the
    tendon (3.07 cm at 120°); ours is 2.60 cm (+31 %), straight until ~95°. Before the wrap: vasti 1.21 and
    rectus femoris 1.56 cm at 120° (-58 % / -49 %)."""
    ours = np.array([-_group_arm_cm(hu, group, "right_knee", -1, d) for d in KNEE_DEG])  # extension positive
    ref = np.array(RAJAGOPAL_KNEE_CM[group])
    assert np.all(ours > 0), ours  # extends the knee over the whole range
    rel = ours / ref - 1
    exempt = (KNEE_DEG == 100) & (group == "rectus_femoris")
    assert np.all(np.abs(rel[~exempt]) <= 0.30), dict(zip(KNEE_DEG, np.round(100 * rel)))
    assert np.all(np.abs(rel[exempt]) <= 0.35), rel[exempt]
    assert ours[-1] >= 2.0  # measured 2.38 (vasti), 2.60 (rectus femoris) at 120°


def test_quadriceps_wraps_leave_the_walk_range_unchanged(character, layer):
    """No quadriceps wrap engages below 85° of knee flexion (so over the walk's range the paths, lengths and
    moment arms are the straight ones bit for bit); every one is engaged at 120°."""
    wraps = _quad_wraps(character, layer)
    assert len(wraps) == 2 * len(QUADRICEPS)
    for deg in np.arange(0.0, 85.0 + 1e-9, 1.0):
        assert not any(_engaged(layer, *frames(character.spec, _knee_pose(character, deg)), wraps)), deg
    assert all(_engaged(layer, *frames(character.spec, _knee_pose(character, 120.0)), wraps))


def test_the_walk_clip_stays_below_the_wraps(character):
    from deficit.motion.clips import load_motion

    names = [j.name for j in character.spec.actuated_joints]
    tr = load_motion("walk", fps=240)
    knees = np.array([[tr.joint_q_list(k, names)[names.index(f"{s}_knee")] for s in ("right", "left")]
                      for k in range(tr.num_frames)])
    assert np.degrees(-knees.min()) < 85.0  # measured 78.3°


def test_quadriceps_lengths_continuous_over_the_knee_range(character, layer):
    """0-140° in 0.25° steps: no jump where the wraps engage (Lipschitz with the largest moment arm, 6 cm)."""
    idx = [character.muscle_names.index(f"{m}_{s}") for m in QUADRICEPS for s in "rl"]
    step = np.radians(0.25)
    ls = np.array([layer.lengths(*frames(character.spec, _knee_pose(character, d)))[idx]
                   for d in np.arange(0.0, 140.0 + 1e-9, 0.25)])
    assert np.abs(np.diff(ls, axis=0)).max() <= 0.06 * step


def _deep_poses(character, rng, n=3):
    names = [j.name for j in character.spec.actuated_joints]
    out = []
    for _ in range(n):
        q = random_pose(character.spec, rng, 0.3)
        for side in ("right", "left"):
            q[names.index(f"{side}_knee")] = -np.radians(rng.uniform(95.0, 130.0))
        out.append(q)
    return out


def test_wrapped_quadriceps_moment_arms_match_finite_differences(character, layer):
    rng = np.random.default_rng(31)
    wraps = _quad_wraps(character, layer)
    assert_wrapped_moment_arms_match_fd(layer, character.spec, _deep_poses(character, rng),
                                        lambda pos, rot: sum(_engaged(layer, pos, rot, wraps)), _fd_moment_arms,
                                        min_engaged=4)


def test_wrapped_quadriceps_compiled_kernel_matches_numpy(character):
    ref, fast = character.muscle_layer(), character.muscle_layer()
    rng = np.random.default_rng(32)
    a = rng.uniform(0, 1, ref.M)
    wraps = _quad_wraps(character, ref)
    assert_compiled_step_matches_numpy(ref, fast, character.spec, _deep_poses(character, rng, 2),
                                       lambda pos, rot: sum(_engaged(ref, pos, rot, wraps)), a)


# ------------------------------------------------------------------ the ankle's dorsiflexors
_TOE_EXTENSORS = pytest.mark.xfail(strict=True, reason=(
    "issue 15: through one via point 4 cm above and in front of the ankle the toe extensors' dorsiflexion moment "
    "arm grows toward plantarflexion (EDL 5.38 / 4.89 / 3.71 cm at -30 / 0 / +20 deg, Rajagopal 3.20 / 3.73 / 3.83; "
    "EHL 5.34 / 4.82 / 3.60 against 3.40 / 4.01 / 4.16). Under the extensor retinacula at Rajagopal's edl_r/ehl_r "
    "points (branch h15o, commit e8391e0) they were within 6 %, but 4 of 10 healthy balance episodes fell (seeds 4, "
    "7, 8, 9); with the soles' torsional friction (branch h15d) the default balance is 9/10 as main, but the "
    "muscle-aware controller's balance 15/20 against main's 19/20 (seeds 0-19; a sole-corner contact event main absorbs, README): "
    "not adopted"))


@pytest.mark.parametrize("muscle", [pytest.param(m, marks=_TOE_EXTENSORS) if m.startswith("extensor") else m
                                    for m in sorted(RAJAGOPAL_ANKLE_CM)])
def test_dorsiflexor_moment_arms_follow_rajagopal(hu, muscle):
    """Within 10 % of Rajagopal over -30..+20° and, like it, less moment arm in plantarflexion than at neutral
    (tibialis anterior: measured within 6 %)."""
    i = hu.names.index(f"{muscle}_r")
    ours = np.array([100 * hu.moment_arms("right_ankle.z", 1, np.radians(d))[i] for d in ANKLE_DEG])
    ref = np.array(RAJAGOPAL_ANKLE_CM[muscle])
    assert np.all(np.abs(ours / ref - 1) <= 0.10), dict(zip(ANKLE_DEG, np.round(ours, 2)))
    assert ours[0] < ours[2]  # -30° below neutral, as in Rajagopal
