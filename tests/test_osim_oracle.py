"""The muscle-model oracle (issue 14 §3): Rajagopal 2016 through OpenSim beside the humanoid.

Needs the `opensim` module (skipped, saying so, when it is missing; `make install` installs it) and
../shared/reference/opensim/Rajagopal2016.osim (or $DEFICIT_OPENSIM_REF; skipped when absent).

OpenSim-side reference values:
  - DESIGN.md "OpenSim on this machine": vastus intermedius 4.2 cm at the knee, gluteus medius 2
    4.9 cm about hip adduction, at the default pose. Measured here with opensim 4.6 at the default
    pose (all coordinates zero): 4.59 cm and 4.36 cm. DESIGN.md's figures are not reproduced to
    better than 9 % / 11 %; the values measured here are pinned (±0.05 cm) and DESIGN.md's checked
    to 12 %.
  - Rajagopal2016.osim (read as XML here): 80 muscles, total mass 75.337 kg.
The comparison's acceptance (moment arms within 30 %, capacity per kg within 35 %, same sign) is
met everywhere but hip external rotation at -20° rotation and dorsiflexion in plantarflexion (measured:
48/48 moment arms, 41/44 capacities, no sign flip; 39/44 before gluteus maximus, piriformis and adductor
longus took Rajagopal's paths, 38/44 before the quadriceps' condyle wrap of issue 15). That test is
xfail(strict): it fails the day the model passes, to be turned into a plain test; the rows that pass are
held by test_humanoid_matches_rajagopal_except_the_known_gaps.

Dorsiflexion at -30 / -15° (+48 / +41 %) is our routing: the toe extensors' single via point 4 cm above
the ankle (deficit/assets/humanoid_muscles.yaml, "Known gap"; tests/test_knee_ankle_routing.py). Routed
under the extensor retinacula at Rajagopal's points it came to +15 / +14 % (branch h15o, commit e8391e0),
but 4 of 10 healthy balance episodes fell; re-measured with the soles' torsional friction (branch h15d) the
default balance holds (9/10, as main) but the muscle-aware controller's drops to 15/20 (main 19/20), so that
routing is not shipped (README, "validate muscles").

Hip external rotation: with the hand-placed paths it was +107 / +68 / +45 % at -20 / 0 / +20° rotation
(+58 / +35 / +22 % like for like, from gluteus maximus middle/superior's 4.7 / 3.3 cm of external rotation
moment arm at neutral against Rajagopal's 2.2 / 2.2 cm and an externally rotating adductor longus).
Gluteus maximus (glmax1-3), piriformis and adductor longus now take Rajagopal's path points and wrap
cylinders (scaled, humanoid_muscles.yaml): like for like -2 / -1 / +2 %, every one of those units within
0.1 cm of Rajagopal's moment arm. What is left, +46 / +31 / +25 %, is the reference gap alone: Rajagopal
has no gemelli/obturator internus or quadratus femoris, which people have (Delp et al. 1990's forces
here, 109 + 381 N) and which give 0.30 / 0.25 / 0.21 N·m/kg of ours (pectineus, also Delp's, 0.03).
At -20° that is more than the 35 % allows, so that row stays in the strict xfail; the check is not
relaxed for the gap.
"""
import os
from pathlib import Path

import numpy as np
import pytest

from deficit.osim import have_opensim

REPO = Path(__file__).resolve().parents[1]
REF = Path(os.environ.get("DEFICIT_OPENSIM_REF", REPO.parent / "shared" / "reference" / "opensim"))
pytestmark = [
    pytest.mark.skipif(not (REF / "Rajagopal2016.osim").is_file(), reason=f"Rajagopal2016.osim not at {REF}"),
    pytest.mark.skipif(not have_opensim(), reason="the opensim module is not installed "
                       "(pip install 'deficit[opensim]'; `make install` installs it)"),
]


@pytest.fixture(scope="module")
def raj():
    from deficit.osim.oracle import Rajagopal

    return Rajagopal(REF)


@pytest.fixture(scope="module")
def comparison():
    from deficit.osim.oracle import compare

    return compare(REF)


def test_the_model_as_loaded(raj):
    assert len(raj.names) == 80 and len(raj.right_leg) == 40
    assert raj.mass_kg == pytest.approx(75.337, abs=1e-3)


def test_opensim_moment_arms_known_values(raj):
    knee = raj.moment_arms("knee_angle_r", 0.0, ["vasint_r", "recfem_r", "bflh_r"])
    hip = raj.moment_arms("hip_adduction_r", 0.0, ["glmed2_r"])
    # measured here (opensim 4.6, default pose); negative = extends the knee / abducts the hip
    assert knee["vasint_r"] == pytest.approx(-0.0459, abs=5e-4)
    assert hip["glmed2_r"] == pytest.approx(-0.0436, abs=5e-4)
    # DESIGN.md's 4.2 and 4.9 cm, within 12 % (see the module docstring)
    assert abs(knee["vasint_r"]) == pytest.approx(0.042, rel=0.12)
    assert abs(hip["glmed2_r"]) == pytest.approx(0.049, rel=0.12)
    assert knee["bflh_r"] > 0.02  # the hamstring flexes the knee (flexion positive in Rajagopal)


def test_opensim_moment_arms_follow_known_trends(raj):
    v = [-raj.moment_arms("knee_angle_r", np.radians(d), ["vasint_r"])["vasint_r"] for d in (0, 30, 60, 90)]
    assert v[0] > v[1] > v[2] > v[3] > 0.015  # the quadriceps' moment arm shrinks with flexion
    sol = [-raj.moment_arms("ankle_angle_r", np.radians(d), ["soleus_r"])["soleus_r"] for d in (-30, 0, 15)]
    assert all(0.03 < s < 0.06 for s in sol)  # Achilles moment arm ~4-5 cm


def test_the_comparison_covers_every_action_and_group(comparison):
    acts = {c["action"] for c in comparison["capacity"]}
    assert acts == {"hip_flexion", "hip_adduction", "hip_rotation", "knee", "ankle"}
    groups = {m["group"] for m in comparison["moment_arms"]}
    assert {"iliopsoas", "gluteus_maximus", "gluteus_medius", "hamstrings", "vasti", "gastrocnemius",
            "soleus", "tibialis_anterior"} <= groups
    # the OpenSim side has the expected signs everywhere (extensors negative about hip flexion, ...)
    for m in comparison["moment_arms"]:
        want = {"iliopsoas": 1, "gluteus_maximus": -1, "gluteus_medius": -1, "gluteus_minimus": -1,
                "hamstrings": 1, "vasti": -1, "rectus_femoris": -1, "gastrocnemius": -1, "soleus": -1,
                "tibialis_anterior": 1}[m["group"]]
        assert np.sign(m["rajagopal_m_scaled"]) == want, m
    assert comparison["humanoid_mass_kg"] == pytest.approx(45.0, abs=0.01)


@pytest.mark.xfail(strict=True, reason="issue 15: 48/48 moment arms and 41/44 capacities within the acceptance, no "
                   "sign flip; off: hip external rotation at -20 deg +46 % (-2 % with Rajagopal's muscles only: the "
                   "deep rotators Rajagopal lacks, see the module docstring), dorsiflexion at -30/-15 deg +48/+41 % "
                   "(the toe extensors' via point)")
def test_humanoid_matches_rajagopal_within_the_acceptance(comparison):
    from deficit.osim.oracle import format_table

    print("\n".join(format_table(comparison)))  # the discrepancies, shown with -rxX / on failure
    bad = [m for m in comparison["moment_arms"] + comparison["capacity"] if not m["ok"]]
    assert not bad, "\n".join(
        f"{m.get('group', m.get('direction'))} {m['action']} {m['angle_deg']} deg: {100 * m['rel_diff']:+.0f} %"
        for m in bad)


def test_humanoid_matches_rajagopal_except_the_known_gaps(comparison):
    """Every group moment arm (hip, knee 0-120°, ankle -30..+20°) and every capacity but hip external rotation
    at -20° and dorsiflexion at -30 / -15° within the acceptance: the knee extensors at 120° included (-18 %
    moment arm and capacity with the condyle wrap; -58 / -57 % before), hip external rotation at 0 / +20°
    (+31 / +25 %; +68 / +45 % before gluteus maximus, piriformis and adductor longus took Rajagopal's paths)."""
    gap = {("external rotation", -20), ("dorsiflexion", -30), ("dorsiflexion", -15)}
    rows = comparison["moment_arms"] + [c for c in comparison["capacity"] if (c["direction"], c["angle_deg"]) not in gap]
    assert len(rows) == 48 + 41
    bad = [m for m in rows if not m["ok"]]
    assert not bad, bad
    er = [c for c in comparison["capacity"] if c["direction"] == "external rotation"]
    # the part of the gap that is Rajagopal's (the deep rotators it lacks) is what the two columns differ by
    assert all(abs(c["humanoid_rajagopal_units_nm_per_kg"]) < abs(c["humanoid_nm_per_kg"]) for c in er)
    # like for like, hip external rotation is Rajagopal's (measured -2 / -1 / +2 %; +58 / +35 / +22 % before)
    assert all(abs(c["rel_diff_rajagopal_units"]) <= 0.10 for c in er), [c["rel_diff_rajagopal_units"] for c in er]


# humanoid unit -> the Rajagopal muscle whose path points and wraps it takes (humanoid_muscles.yaml)
RAJAGOPAL_PATHS = {"gluteus_maximus_superior_r": "glmax1_r", "gluteus_maximus_middle_r": "glmax2_r",
                   "gluteus_maximus_inferior_r": "glmax3_r", "piriformis_r": "piri_r", "adductor_longus_r": "addlong_r"}


def test_hip_units_on_rajagopal_paths_have_its_moment_arms(raj):
    """Those units' moment arms about hip flexion, adduction and rotation over the oracle's grids equal
    Rajagopal's (x LENGTH_RATIO) to 0.15 cm (measured: at most 0.08 cm, adductor longus in rotation, where its
    femoral-shaft cylinder is approximated). Before: gluteus maximus middle 4.72 cm of external rotation at
    neutral against 2.16, adductor longus an external rotator (-0.84 cm against +0.48)."""
    from deficit.osim.oracle import ACTIONS, DEG, LENGTH_RATIO, Humanoid

    hu = Humanoid()
    idx = [hu.names.index(n) for n in RAJAGOPAL_PATHS]
    worst = 0.0
    for action in ("hip_flexion", "hip_adduction", "hip_rotation"):
        coord, dof, sign, grid, _ = ACTIONS[action]
        for deg in grid:
            r_os = raj.moment_arms(coord, deg * DEG, list(RAJAGOPAL_PATHS.values()))
            r_hu = hu.moment_arms(dof, sign, deg * DEG)[idx]
            for (unit, os_name), r in zip(RAJAGOPAL_PATHS.items(), r_hu):
                d = abs(r - LENGTH_RATIO * r_os[os_name])
                worst = max(worst, d)
                assert d <= 0.0015, (unit, action, deg, r, LENGTH_RATIO * r_os[os_name])
    assert worst > 0.0  # a real comparison, not two copies of one number
    # adductor longus rotates the hip internally, as Rajagopal's does (the femoral shaft bows forward)
    assert hu.moment_arms("right_hip.y", +1, 0.0)[hu.names.index("adductor_longus_r")] > 0.003


def test_validate_muscles_cli_json():
    import json

    from typer.testing import CliRunner

    from deficit.cli import app

    r = CliRunner().invoke(app, ["validate", "muscles", "--json", "--ref", str(REF)])
    assert r.exit_code == 0, r.output
    j = json.loads(r.output)
    assert j["summary"]["moment_arms_total"] == len(j["moment_arms"]) > 30
    assert j["length_ratio"] == pytest.approx(0.831416 / 0.804425, rel=1e-4)
