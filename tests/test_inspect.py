"""`deficit model check` capacities: issue 15's acceptance as tests.

Checks the current model is known to fail are strict xfails whose reason carries the value measured
when they were written: the day the anatomy fix makes one pass, it turns red (XPASS) and its mark goes.
Every number is computed from the model here (deficit.model.inspect, MuscleLayer.moment_arms /
muscle_state); the published values and their sources are in deficit.model.inspect.ACTIONS.
"""
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from deficit.model.inspect import (ACTION_BY_NAME, ACTIONS, CAPACITY_TOLERANCE, joint_capacity_n_m, model_check,
                                   pose_from_angles)
from deficit.skeleton.kinematics import forward_kinematics

ISSUE = "issue 15: "
NAMES = ["hip_flexion", "hip_extension", "hip_abduction", "hip_adduction", "hip_internal_rotation",
         "hip_external_rotation", "knee_extension", "knee_flexion", "ankle_plantarflexion", "ankle_dorsiflexion",
         "shoulder_abduction", "shoulder_flexion", "elbow_flexion", "elbow_extension"]


def xfail(measured: str):
    return pytest.mark.xfail(strict=True, reason=ISSUE + measured)


@pytest.fixture(scope="module")
def check(character):
    return model_check(character)


def _curve(check, name):
    c = check["curves"][name]
    return np.array(c["angles_deg"]), np.array(c["capacity_nm_per_kg"])


def _at(check, name, angle_deg):
    a, v = _curve(check, name)
    i = int(np.flatnonzero(np.isclose(a, angle_deg))[0])
    return float(v[i])


# ------------------------------------------------------------------ capacity per kg vs published MVC
# measured ours / published (calibration 1) with the literature architecture (Rajagopal et al. 2016 legs at
# 25 N/cm², Holzbaur et al. 2005 arm; README "Capacity per kg against human MVC"). Published values: ACTIONS
# (Anderson et al. 2007 J Biomech 40:3105 Table 3 for hip flexion/extension, knee and ankle; Šarabon, Kozinc &
# Perman 2021 Front Physiol 12:767941 for the knee; hip abduction/adduction/rotation, shoulder and elbow are
# UNVERIFIED estimates). Rajagopal's own model in OpenSim shows the same pattern (hip extension and
# plantarflexion strong relative to the rest: README), so these are the literature's distribution of force.
CAPACITY_XFAIL = {
    "hip_extension": "2.57 N·m/kg at hip 0°, 1.43 x published 1.8",
    "hip_internal_rotation": "1.21 N·m/kg seated, 1.61 x published 0.75 (1.04 before gluteus maximus took Rajagopal's paths)",
    "hip_external_rotation": "0.27 N·m/kg seated, 0.38 x published 0.70 (Rajagopal 2016 has no deep external rotators; "
                             "its gluteus maximus, whose paths ours take, rotates internally at 90° flexion; 0.43 before)",
    "ankle_plantarflexion": "2.93 N·m/kg at neutral, 2.09 x published 1.4",
    "shoulder_abduction": "1.94 N·m/kg at 45°, 2.42 x published 0.8 (scapular proxies on the humerus count)",
    "shoulder_flexion": "1.91 N·m/kg at 45°, 2.12 x published 0.9 (the wrapped deltoid middle flexes there)",
    "elbow_flexion": "1.12 N·m/kg at 90°, 1.40 x published 0.8",
}


def test_action_table_is_complete_and_sourced():
    assert [a.name for a in ACTIONS] == NAMES
    for a in ACTIONS:
        lo, hi = a.published_range
        assert 0 < lo <= a.published_nm_per_kg <= hi, a.name
        assert a.source and a.posture_text, a.name
        first, last, step = a.curve_deg
        assert first <= a.test_angle_deg <= last and (a.test_angle_deg - first) % step == 0, a.name


@pytest.mark.parametrize("name", [pytest.param(n, marks=xfail(CAPACITY_XFAIL[n])) if n in CAPACITY_XFAIL else n
                                  for n in NAMES])
def test_capacity_per_kg_within_35_percent_of_published(check, name):
    ours = check["capacity_nm_per_kg"][name]
    pub = ACTION_BY_NAME[name].published_nm_per_kg
    # the test-angle value is the curve's value at that angle (one computation)
    assert ours == pytest.approx(_at(check, name, ACTION_BY_NAME[name].test_angle_deg), abs=1e-12)
    assert abs(ours / pub - 1) <= CAPACITY_TOLERANCE, f"{name}: {ours:.2f} N·m/kg vs published {pub} ({ours / pub:.2f}x)"


@xfail("seated internal / external rotation 1.21 / 0.27 N·m/kg = 4.53 (2.45 before gluteus maximus took Rajagopal's "
       "paths; Rajagopal 2016 itself: 2.49 / 0.12)")
def test_hip_rotation_ratio_at_the_published_posture(check):
    """Seated, hip 90° flexed (the test posture of ACTIONS)."""
    r = check["capacity_nm_per_kg"]["hip_internal_rotation"] / check["capacity_nm_per_kg"]["hip_external_rotation"]
    assert 0.6 <= r <= 1.6, r


@xfail("hip internal / external rotation at hip 0° (rest) 28.7 / 146.0 N·m at calibration 3 = 0.20 (0.13 before gluteus "
       "maximus and adductor longus took Rajagopal's paths; Rajagopal 2016 itself: 0.26)")
def test_hip_rotation_ratio_at_hip_neutral(character, layer):
    ir = joint_capacity_n_m(character, layer, "right_hip.y", +1, {})
    er = joint_capacity_n_m(character, layer, "right_hip.y", -1, {})
    assert ir > 0 and er > 0
    assert 0.6 <= ir / er <= 1.6, ir / er


# ------------------------------------------------------------------ angle-torque shapes
def test_knee_extension_peaks_between_45_and_75_deg(check):
    a, v = _curve(check, "knee_extension")
    assert 45 <= a[np.argmax(v)] <= 75, a[np.argmax(v)]


def test_knee_extension_at_full_extension_at_most_70_percent_of_peak(check):
    """Measured 0.61 = 32% of the peak 1.88 N·m/kg (at 55°); it must still extend there (> 0)."""
    a, v = _curve(check, "knee_extension")
    assert 0.0 < _at(check, "knee_extension", 0.0) <= 0.70 * v.max()


def test_plantarflexion_at_20_deg_pf_at_most_80_percent_of_neutral(check):
    # the ankle curve's angle is dorsiflexion: 20° plantarflexion is -20
    assert _at(check, "ankle_plantarflexion", -20.0) <= 0.80 * _at(check, "ankle_plantarflexion", 0.0)


@xfail("hip abduction at 30° 1.29 = 85% of 0° 1.52 N·m/kg (Rajagopal 2016 geometry, rigid tendon: 3.56 / 3.64 = 98%)")
def test_hip_abduction_at_30_deg_at_most_80_percent_of_0_deg(check):
    assert _at(check, "hip_abduction", 30.0) <= 0.80 * _at(check, "hip_abduction", 0.0)


def test_shoulder_abductors_alone_abduct_from_0_to_160_deg(check):
    """Deltoid and supraspinatus (the glenohumeral abductors; wrapped over the humeral head) abduct over the
    whole range. Measured when written: 0.98 N·m/kg at 0°, 0.33 at 160° (was -3.00 at 160° with trapezius
    and serratus in the group and straight paths)."""
    g = check["shoulder_abductors_alone"]
    assert g["angles_deg"][0] == 0 and g["angles_deg"][-1] == 160 and len(g["members"]) > 0
    v = np.array(g["net_nm_per_kg"])
    assert np.all(v > 0), dict(zip(g["angles_deg"], np.round(v, 2)))


# ------------------------------------------------------------------ the measure itself
def test_rest_pose_capacity_equals_model_check_max_torque(character, layer, check):
    """Same computation: at the rest pose the active part of the capacity at the file's calibration
    equals `model check`'s max torque per DoF and direction (every muscle at full activation, its
    tendon stretched by its own force), to 1e-9; the passive part is small there (standing)."""
    for dof, v in check["full_strength"].items():
        for sign, key in ((+1, "positive"), (-1, "negative")):
            cap = joint_capacity_n_m(character, layer, dof, sign, {}, passive=False)
            assert cap == pytest.approx(sign * v[key], abs=1e-9), (dof, key)
            with_passive = joint_capacity_n_m(character, layer, dof, sign, {})
            assert abs(with_passive - cap) < 0.1 * abs(cap) + 2.0, (dof, key, with_passive, cap)


def test_capacity_is_at_calibration_1_and_per_kg(character, layer, check):
    cal = character.muscles.calibration
    assert cal == 3.0  # the muscle file's (README "Strength calibration"); capacities divide it out
    a = ACTION_BY_NAME["knee_extension"]
    raw = joint_capacity_n_m(character, layer, a.dof, a.sign, {"right_hip": {"flexion": 90.0},
                                                                "right_knee": {"flexion": 60.0}})
    assert check["capacity_nm_per_kg"]["knee_extension"] == pytest.approx(raw / cal / character.spec.mass_kg)


def test_capacity_follows_the_muscles(character):
    """Weakening the knee extensors lowers knee-extension capacity by their share; passive force counts."""
    a = ACTION_BY_NAME["knee_extension"]
    angles = {"right_hip": {"flexion": 90.0}, "right_knee": {"flexion": 60.0}}
    full = character.muscle_layer()
    weak = character.muscle_layer()
    s = np.ones(weak.M)
    s[[character.muscle_names.index(m) for m in character.resolve("vasti", "right")]] = 0.5
    weak.set_strength(s)
    c_full = joint_capacity_n_m(character, full, a.dof, a.sign, angles, passive=False)
    c_weak = joint_capacity_n_m(character, weak, a.dof, a.sign, angles, passive=False)
    # the vasti are most of it (rectus femoris is short at hip 90°); halving them halves their part, a
    # little more on the descending limb (a weaker muscle stretches its elastic tendon less)
    assert 0.45 * c_full < c_weak < 0.9 * c_full
    # at hip 90° flexion the hip extensors are stretched past l̄ = 1: passive force enters the hip flexion number
    hf = {"right_hip": {"flexion": 90.0}}
    with_p = joint_capacity_n_m(character, full, "right_hip.z", +1, hf)
    without = joint_capacity_n_m(character, full, "right_hip.z", +1, hf, passive=False)
    assert with_p < without - 10


def test_anatomical_angles_move_the_limbs_as_named(character):
    """The angle conventions of the capacity postures: each anatomical angle moves the distal body the way
    its name says (x forward, y up, z right)."""
    spec = character.spec
    link = {b.name: b.index for b in spec.bodies.values()}

    def at(angles, body):
        pos, rot = forward_kinematics(spec, np.zeros(3), np.array([0, 0, 0, 1.0]), pose_from_angles(character, angles))
        return pos[link[body]], rot[link[body]]

    knee0, _ = at({}, "right_knee")
    assert at({"right_hip": {"flexion": 60}}, "right_knee")[0][0] > knee0[0] + 0.1  # knee forward
    assert at({"right_hip": {"abduction": 30}}, "right_knee")[0][2] > knee0[2] + 0.1  # knee lateral (+z)
    ank0, _ = at({}, "right_ankle")
    assert at({"right_knee": {"flexion": 60}}, "right_ankle")[0][0] < ank0[0] - 0.1  # shank backward
    # seated internal rotation swings the foot laterally
    seated = {"right_hip": {"flexion": 90}, "right_knee": {"flexion": 90}}
    a_s, _ = at(seated, "right_ankle")
    a_ir, _ = at({"right_hip": {"flexion": 90, "internal_rotation": 20}, "right_knee": {"flexion": 90}}, "right_ankle")
    assert a_ir[2] > a_s[2] + 0.05
    # dorsiflexion raises the toes: the foot's forward axis tilts up
    assert at({"right_ankle": {"dorsiflexion": 20}}, "right_ankle")[1][:, 0][1] > 0.3
    el0, _ = at({}, "right_elbow")
    assert at({"right_shoulder": {"abduction": 90}}, "right_elbow")[0][2] > el0[2] + 0.15  # arm lateral
    assert at({"right_shoulder": {"flexion": 90}}, "right_elbow")[0][0] > el0[0] + 0.15  # arm forward
    wr0, _ = at({}, "right_wrist")
    assert at({"right_elbow": {"flexion": 90}}, "right_wrist")[0][0] > wr0[0] + 0.1  # forearm forward


# ------------------------------------------------------------------ the command
def test_model_check_plot_writes_curves(tmp_path):
    from deficit.cli import app

    r = CliRunner().invoke(app, ["model", "check", "--json", "--plot", str(tmp_path / "cap")])
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    assert list(d["capacity_nm_per_kg"]) == NAMES
    pngs = sorted(p.name for p in (tmp_path / "cap").glob("*.png"))
    assert pngs == sorted([f"capacity_{n}.png" for n in NAMES] + ["capacity_all.png"])
    assert all((tmp_path / "cap" / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)
