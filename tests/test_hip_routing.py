"""Hip rotation anatomy (issue 15, issue 14 §3): gluteus maximus, piriformis and adductor longus on Rajagopal's paths.

Gluteus maximus (superior / middle / inferior = glmax1-3_r), piriformis (piri_r) and adductor longus (addlong_r)
take the Rajagopal et al. 2016 model's path points and wrap cylinders (Gmax1-3_at_pelvis_r, AL_at_femshaft_r),
relative to its hip centre x 1.034 (deficit/assets/humanoid_muscles.yaml). Reference: Rajagopal2016.osim, OpenSim
4.6 `computeMomentArm` measured on this machine (every other coordinate at zero, x the leg-length ratio 1.034, the
oracle's signs: + = flexion / adduction / internal rotation), pinned here in cm so the test runs without OpenSim;
tests/test_osim_oracle.py recomputes them from OpenSim when it and the model are present.
Before (hand-placed paths): gluteus maximus middle / superior -4.72 / -3.32 cm about rotation at neutral, adductor
longus -0.84 cm (an external rotator), hip external rotation capacity +58 / +35 / +22 % of Rajagopal's like for like.
"""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from deficit.skeleton.kinematics import rest_pose

from _helpers import assert_compiled_step_matches_numpy, assert_wrapped_moment_arms_match_fd, frames, random_pose
from test_muscles import _fd_moment_arms
from test_shoulder_routing import _wrap_engaged

WRAPPED = ("gluteus_maximus_superior", "gluteus_maximus_middle", "gluteus_maximus_inferior", "adductor_longus")
# coordinate -> (humanoid dof, grid in degrees, {unit: Rajagopal's moment arm, cm, scaled})
RAJAGOPAL_HIP_CM = {
    "hip_flexion": ("right_hip.z", (-20, 0, 20, 40, 60), {
        "gluteus_maximus_superior": [-5.26, -5.08, -4.67, -4.51, -4.06],   # glmax1_r
        "gluteus_maximus_middle": [-6.87, -6.47, -5.72, -5.13, -4.33],     # glmax2_r
        "gluteus_maximus_inferior": [-5.92, -7.73, -7.85, -7.21, -6.13],   # glmax3_r
        "adductor_longus": [4.73, 4.92, 4.49, 3.36, 1.60],                 # addlong_r
        "piriformis": [-0.82, -1.06, -1.16, -1.11, -0.94]}),               # piri_r
    "hip_adduction": ("right_hip.x", (-20, -10, 0, 10), {
        "gluteus_maximus_superior": [-2.54, -2.18, -1.80, -1.41],
        "gluteus_maximus_middle": [-1.20, -1.02, -0.82, -0.61],
        "gluteus_maximus_inferior": [5.54, 5.36, 4.94, 4.21],
        "adductor_longus": [5.45, 5.80, 6.00, 6.03],
        "piriformis": [-3.03, -2.77, -2.47, -2.15]}),
    "hip_rotation": ("right_hip.y", (-20, 0, 20), {
        "gluteus_maximus_superior": [-1.02, -2.25, -2.98],
        "gluteus_maximus_middle": [-0.57, -2.16, -3.18],
        "gluteus_maximus_inferior": [-1.17, -1.88, -2.26],
        "adductor_longus": [0.46, 0.48, 0.41],
        "piriformis": [-2.91, -2.73, -2.31]}),
}


@pytest.fixture(scope="module")
def hu():
    from deficit.osim.oracle import Humanoid

    return Humanoid()


def _hip_pose(character, flexion_deg, adduction_deg=0.0, rotation_deg=0.0, q=None):
    """Both hips, intrinsic Z-X-Y (Rajagopal's flexion, adduction, rotation order); the left side mirrored."""
    names = [j.name for j in character.spec.actuated_joints]
    q = rest_pose(character.spec) if q is None else q
    for side, m in (("right", 1.0), ("left", -1.0)):
        q[names.index(f"{side}_hip")] = Rotation.from_euler(
            "ZXY", [flexion_deg, m * adduction_deg, m * rotation_deg], degrees=True).as_quat()
    return q


@pytest.mark.parametrize("coordinate", sorted(RAJAGOPAL_HIP_CM))
def test_hip_units_follow_rajagopal(hu, coordinate):
    """Within 0.15 cm of Rajagopal at every grid angle (measured: at most 0.08 cm, adductor longus in rotation)."""
    dof, grid, ref = RAJAGOPAL_HIP_CM[coordinate]
    for k, deg in enumerate(grid):
        r = hu.moment_arms(dof, +1, np.radians(deg))
        for unit, cm in ref.items():
            ours = 100 * r[hu.names.index(f"{unit}_r")]
            assert ours == pytest.approx(cm[k], abs=0.15), (unit, coordinate, deg, ours, cm[k])


def test_adductor_longus_rotates_internally_and_gluteus_maximus_externally(hu):
    for deg in (-20, 0, 20):
        r = hu.moment_arms("right_hip.y", +1, np.radians(deg))
        assert r[hu.names.index("adductor_longus_r")] > 0.003
        for u in ("superior", "middle", "inferior"):
            assert r[hu.names.index(f"gluteus_maximus_{u}_r")] < -0.004


def test_the_hip_wraps_engage_in_flexion_only(character, layer):
    """The gluteus maximus cylinders take the path from ~20° (superior), ~30° (middle), ~90° (inferior) hip
    flexion: standing (the walk's stance) is straight; adductor longus lies on the femoral shaft from extension
    to ~40° flexion."""
    wraps = {character.muscle_names[layer.wrap_muscle[w]]: w for w in range(layer.W)}
    rest = _wrap_engaged(layer, *frames(character.spec, _hip_pose(character, 0.0)))
    deep = _wrap_engaged(layer, *frames(character.spec, _hip_pose(character, 100.0)))
    for s in "rl":
        assert not any(rest[wraps[f"gluteus_maximus_{u}_{s}"]] for u in ("superior", "middle", "inferior"))
        assert all(deep[wraps[f"gluteus_maximus_{u}_{s}"]] for u in ("superior", "middle", "inferior"))
        assert rest[wraps[f"adductor_longus_{s}"]] and not deep[wraps[f"adductor_longus_{s}"]]


def test_hip_lengths_continuous_over_the_hip_range(character, layer):
    """Flexion -30..120° in 0.5° steps at adduction and rotation -30 / 0 / +30°: no jump where a wrap engages
    or where its side turns (Lipschitz with 10 cm, above the largest moment arm: gluteus maximus 7.9 cm)."""
    idx = [character.muscle_names.index(f"{m}_{s}") for m in WRAPPED + ("piriformis",) for s in "rl"]
    step = np.radians(0.5)
    worst = 0.0
    for add in (-30.0, 0.0, 30.0):
        for rot in (-30.0, 0.0, 30.0):
            ls = np.array([layer.lengths(*frames(character.spec, _hip_pose(character, d, add, rot)))[idx]
                           for d in np.arange(-30.0, 120.0 + 1e-9, 0.5)])
            worst = max(worst, np.abs(np.diff(ls, axis=0)).max())
    assert 0.0 < worst <= 0.10 * step, worst / step


def _flexed_poses(character, rng, n=3):
    out = []
    for _ in range(n):
        q = random_pose(character.spec, rng, 0.3)
        out.append(_hip_pose(character, rng.uniform(60.0, 110.0), rng.uniform(-15, 15), rng.uniform(-20, 20), q))
    return out


def _hip_wraps(character, layer):
    return [w for w in range(layer.W) if character.muscle_names[layer.wrap_muscle[w]].rsplit("_", 1)[0] in WRAPPED]


def test_wrapped_hip_moment_arms_match_finite_differences(character, layer):
    rng = np.random.default_rng(41)
    wraps = _hip_wraps(character, layer)
    assert_wrapped_moment_arms_match_fd(layer, character.spec, _flexed_poses(character, rng),
                                        lambda pos, rot: sum(_wrap_engaged(layer, pos, rot)[w] for w in wraps),
                                        _fd_moment_arms, min_engaged=3)


def test_wrapped_hip_compiled_kernel_matches_numpy(character):
    ref, fast = character.muscle_layer(), character.muscle_layer()
    rng = np.random.default_rng(42)
    a = rng.uniform(0, 1, ref.M)
    wraps = _hip_wraps(character, ref)
    assert_compiled_step_matches_numpy(ref, fast, character.spec, _flexed_poses(character, rng, 2),
                                       lambda pos, rot: sum(_wrap_engaged(ref, pos, rot)[w] for w in wraps), a)
