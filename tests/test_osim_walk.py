"""`deficit validate walk` (issue 14 §2): deficit's healthy walk beside the measured trial.

Fast: the generalized hip/ankle moments are the virtual work of the applied torque, the stance
detection ignores contact chatter and toe taps, the comparison numbers on known curves. One short
run (4.5 s of deficit's walk, ~7 s, plus the OpenSim pipeline shared with test_osim.py through the
session cache) checks the command end to end; it skips without OpenSim or the shared reference.
"""
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from deficit.cli import app
from deficit.osim.walk import (
    COMPARED_JOINTS, EMG_MUSCLES, WITHIN_NM_PER_KG, compare_emg, compare_moments, generalized_moments,
    stance_intervals, walk_cycles,
)

from test_osim import HAVE_REF, REF, needs_opensim, needs_ref, session_osim_cache

runner = CliRunner()


def test_generalized_moments_are_the_virtual_work_of_the_torque():
    rng = np.random.default_rng(3)
    ang = rng.uniform(-0.6, 0.6, (20, 3))
    q = Rotation.from_euler("ZXY", ang).as_quat()
    tau = rng.normal(size=(20, 3))
    m = generalized_moments(q, tau, np.ones(20), q, tau)
    eps = 1e-6
    for k, name in enumerate(("hip_flexion", "hip_adduction", "hip_rotation")):
        d = ang.copy()
        d[:, k] += eps
        R0, R1 = Rotation.from_euler("ZXY", ang), Rotation.from_euler("ZXY", d)
        w_parent = (R1 * R0.inv()).as_rotvec() / eps  # angular velocity per unit coordinate rate
        want = np.einsum("ij,ij->i", R0.apply(tau), w_parent)  # tau (child frame) to parent
        assert np.allclose(m[name], want, atol=1e-5), name
    assert np.allclose(m["knee"], -1.0)  # the humanoid's knee flexion is negative, Rajagopal's positive
    # ankle: the first (Z, dorsiflexion) axis of its Z-X-Y decomposition
    d = ang.copy()
    d[:, 0] += eps
    w = (Rotation.from_euler("ZXY", d) * Rotation.from_euler("ZXY", ang).inv()).as_rotvec() / eps
    assert np.allclose(m["ankle"], np.einsum("ij,ij->i", Rotation.from_quat(q).apply(tau), w), atol=1e-5)


def test_stance_ignores_contact_chatter_and_toe_taps():
    t = np.arange(0, 3.0, 1 / 240)
    f = np.zeros_like(t)
    for hs in (0.1, 1.1, 2.1):  # stance 0.6 s of each 1 s cycle
        f[(t >= hs) & (t < hs + 0.6)] = 300.0
    f[(t > 0.4) & (t < 0.42)] = 0.0  # a chattering contact inside stance
    f[(t > 0.85) & (t < 0.9)] = 100.0  # a toe tap in swing
    st = stance_intervals(t, f)
    assert len(st) == 3 and abs(st[0][0] - 0.1) < 0.01 and abs(st[0][1] - 0.7) < 0.01
    cyc = walk_cycles(t, f, skip_s=0.0)
    assert len(cyc) == 2 and abs(cyc[0].duration_s - 1.0) < 0.01 and abs(cyc[0].as_dict()["stance_pct"] - 60) < 1.5
    assert len(walk_cycles(t, f, skip_s=0.5)) == 1  # the start-up transient is skipped


def test_comparison_numbers_on_known_curves():
    x = np.linspace(0, 2 * np.pi, 101)
    meas = {j: list(np.sin(x)) for j in COMPARED_JOINTS}
    same = compare_moments({j: np.sin(x) for j in COMPARED_JOINTS}, meas)
    assert all(v["rms_diff_nm_per_kg"] < 1e-12 and v["within_pct"] == 100 and v["correlation"] > 0.999
               for v in same.values())
    off = compare_moments({j: np.sin(x) + 2 * WITHIN_NM_PER_KG for j in COMPARED_JOINTS}, meas)
    assert all(v["within_pct"] == 0 and abs(v["rms_diff_nm_per_kg"] - 0.7) < 1e-9 for v in off.values())
    env = np.clip(np.sin(x), 0, None)
    emg = {ch: {"envelope": list(env), "on": list(env >= 0.2), "on_intervals_pct": [], "peak_pct": 25.0}
           for ch in EMG_MUSCLES}
    r = compare_emg({ch: 0.3 * env for ch in EMG_MUSCLES}, emg)  # same shape, a third of the size
    assert all(v["on_off_agreement_pct"] == 100 and v["on_overlap_pct"] == 100 and v["correlation"] > 0.999
               for v in r.values())
    r = compare_emg({ch: 0.3 * env[::-1] for ch in EMG_MUSCLES}, emg)  # the other half of the cycle
    assert all(v["on_overlap_pct"] == 0 and v["correlation"] < 0 for v in r.values())


@pytest.fixture(scope="module")
def walk_json(tmp_path_factory):
    if not HAVE_REF:
        pytest.skip(f"OpenSim reference data not at {REF}")
    cache = session_osim_cache(tmp_path_factory)
    r = runner.invoke(app, ["validate", "walk", "--duration", "4.5", "--json", "--ref", str(REF), "--cache", str(cache)])
    assert r.exit_code == 0, r.output
    return json.loads(r.output)


@needs_ref
@needs_opensim
def test_validate_walk_compares_cycles_moments_and_emg(walk_json):
    j = walk_json
    d = j["deficit"]
    assert d["survived"] and len(d["cycles"]) >= 1
    assert all(0.6 <= c["duration_s"] <= 2.0 for c in d["cycles"]), d["cycles"]  # walking cycles (irregular today)
    assert set(j["joints"]) == set(COMPARED_JOINTS) and set(j["muscles"]) == set(EMG_MUSCLES)
    for v in j["joints"].values():
        assert 0 <= v["within_pct"] <= 100 and v["rms_diff_nm_per_kg"] >= 0
    for v in j["muscles"].values():
        assert 0 <= v["on_off_agreement_pct"] <= 100 and (v["correlation"] is None or -1 <= v["correlation"] <= 1)
    assert all(len(v) == 101 for v in d["moments_nm_per_kg"].values())
    assert all(len(v) == 101 for v in j["measured"]["moments_nm_per_kg"].values())
    # the measured side is `validate gait`'s (numbers of test_osim.py)
    assert min(j["measured"]["moments_nm_per_kg"]["ankle"]) == pytest.approx(-1.84, abs=0.03)
    assert d["mass_kg"] == pytest.approx(45.0, abs=0.01) and j["measured"]["mass_kg"] == pytest.approx(75.337, abs=0.01)


def test_validate_walk_bad_arguments_are_one_line():
    r = runner.invoke(app, ["validate", "walk", "--duration", "1"])
    assert r.exit_code == 2 and "--duration 1" in r.output
    r = runner.invoke(app, ["validate", "walk", "--seed", "-1"])
    assert r.exit_code == 2 and "--seed -1" in r.output
