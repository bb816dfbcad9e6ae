"""`deficit export` (issue 14 §5): a stored episode as OpenSim files.

Fast: the .sto of a written trace read back by opensim.TimeSeriesTable (skips without OpenSim), the
coordinate mapping as the exact inverse of import-mot, one-line errors. The round trip
mot -> import-mot -> run (re-simulated by export) -> export mot runs a 1 s knee-bend clip (~3 s);
tolerance: per joint RMS <= 3 deg and max <= 10 deg against the input angles, correlation >= 0.8
where the input moves (measured: RMS 0.4-1.8 deg, max 7.3 deg at the left ankle).
"""
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from deficit.cli import app
from deficit.experiments.fileio import write_traces
from deficit.osim import have_opensim
from deficit.osim.export import COORDINATES, coordinates_from_poses
from deficit.osim.import_mot import REQUIRED, mot_to_trajectory
from deficit.osim.motfile import read_mot, write_mot
from deficit.sim.records import EpisodeConfig, EpisodeTraces

from test_osim import _write_walkish_mot

runner = CliRunner()
needs_opensim = pytest.mark.skipif(not have_opensim(), reason="the opensim module is not installed "
                                   "(pip install 'deficit[opensim]'; `make install` installs it)")


def _results_with_trace(d, eid="0123456789abcdef", T=12, names=("soleus_r", "tibialis_anterior_r", "vasti_l")):
    t = (np.arange(T) + 1) / 30.0
    act = np.stack([np.linspace(0, 1, T), 0.5 + 0.4 * np.sin(t * 7), np.full(T, 0.25)], axis=1)[:, :len(names)]
    tr = EpisodeTraces(time_s=t, phase=t / t[-1], activations=act.astype(np.float32), muscle_names=list(names))
    write_traces(d / "traces" / f"{eid}.parquet", tr, eid)
    return eid, tr


@needs_opensim
def test_sto_is_read_by_opensim_time_series_table(tmp_path):
    import opensim

    eid, tr = _results_with_trace(tmp_path)
    out = tmp_path / "a.sto"
    r = runner.invoke(app, ["export", str(tmp_path), "--episode", eid[:6], "--format", "sto", "-o", str(out)])
    assert r.exit_code == 0, r.output
    assert "12 rows x 4 columns" in r.output
    head = out.read_text().splitlines()[:7]
    assert head[1:6] == ["version=1", "nRows=12", "nColumns=4", "inDegrees=no", "endheader"]
    tab = opensim.TimeSeriesTable(str(out))
    assert list(tab.getColumnLabels()) == list(tr.muscle_names)
    assert tab.getNumRows() == 12
    assert np.allclose([tab.getIndependentColumn()[i] for i in range(12)], tr.time_s, atol=1e-7)
    m = tab.getMatrix().to_numpy()
    assert np.allclose(m, tr.activations, atol=1e-6)


@needs_opensim
def test_mot_is_read_by_opensim_time_series_table(tmp_path):
    import opensim

    from deficit.osim.export import write_coordinates

    cols = _write_walkish_mot(tmp_path / "in.mot")
    traj, _ = mot_to_trajectory(tmp_path / "in.mot")
    coords = coordinates_from_poses(traj.root_pos, traj.root_quat, traj.joint_q)
    write_coordinates(tmp_path / "k.mot", np.arange(traj.num_frames) / 30.0, coords)
    tab = opensim.TimeSeriesTable(str(tmp_path / "k.mot"))
    assert list(tab.getColumnLabels()) == list(COORDINATES) and tab.getNumRows() == 31
    assert tab.getTableMetaDataAsString("inDegrees") == "yes"
    k = list(COORDINATES).index("knee_angle_r")
    assert np.allclose(tab.getMatrix().to_numpy()[:, k], cols["knee_angle_r"], atol=1e-6)


def test_coordinates_are_the_exact_inverse_of_import_mot(tmp_path):
    extra = {"arm_flex_r": np.full(31, 20.0), "arm_add_l": np.full(31, 10.0), "arm_rot_r": np.full(31, -12.0),
             "elbow_flex_r": np.full(31, 60.0), "lumbar_extension": np.full(31, -7.0),
             "lumbar_bending": np.full(31, 4.0), "pelvis_list": np.linspace(-3, 3, 31)}
    cols = _write_walkish_mot(tmp_path / "in.mot", extra=extra)
    traj, _ = mot_to_trajectory(tmp_path / "in.mot")
    back = coordinates_from_poses(traj.root_pos, traj.root_quat, traj.joint_q)
    for c, v in cols.items():
        if c in ("pelvis_tx", "pelvis_ty", "pelvis_tz"):
            continue
        assert np.allclose(np.degrees(back[c]), v, atol=1e-6), c
    # translations: the same motion up to import-mot's start/ground shifts
    assert np.allclose(np.diff(back["pelvis_tx"]) * 30, 1.2, atol=1e-6)
    assert np.allclose(np.diff(back["pelvis_ty"]), 0, atol=1e-9)


def _knee_bend_clip(d, seconds=1.0):
    T = int(round(seconds * 30)) + 31
    t = np.arange(T) / 30.0
    cols = {c: np.zeros(T) for c in REQUIRED}
    k = 20 + 10 * np.sin(2 * np.pi * 0.5 * t)
    for s in "rl":  # thigh, shank and foot keep the trunk upright and the feet flat: h - k + a = 0
        cols[f"knee_angle_{s}"], cols[f"hip_flexion_{s}"], cols[f"ankle_angle_{s}"] = k, k / 2, k / 2
    cols["pelvis_ty"] = np.full(T, 0.9)
    write_mot(d / "in.mot", ["time"] + list(cols), np.column_stack([t] + [cols[c] for c in cols]))


def test_round_trip_mot_import_run_export_keeps_the_angles(tmp_path):
    _knee_bend_clip(tmp_path)
    r = runner.invoke(app, ["motion", "import-mot", str(tmp_path / "in.mot"), "-o", str(tmp_path / "in.bvh")])
    assert r.exit_code == 0, r.output
    c = EpisodeConfig(motion=str(tmp_path / "in.bvh"), duration_s=1.0)
    (tmp_path / "plan.json").write_text(json.dumps({"fingerprint": "x", "groups": [], "configs": [c.to_dict()]}))
    r = runner.invoke(app, ["export", str(tmp_path), "--episode", c.episode_id(), "--format", "mot",
                            "-o", str(tmp_path / "out.mot")])
    assert r.exit_code == 0, r.output
    a, b = read_mot(tmp_path / "in.mot"), read_mot(tmp_path / "out.mot")
    assert len(b.time) == 30 and b.in_degrees is True and b.labels[1:] == list(COORDINATES)
    for col in ("hip_flexion_r", "hip_adduction_r", "hip_rotation_r", "knee_angle_r", "ankle_angle_r",
                "hip_flexion_l", "hip_adduction_l", "hip_rotation_l", "knee_angle_l", "ankle_angle_l", "pelvis_tilt"):
        ref = np.interp(b.time, a.time, a.col(col))
        d = b.col(col) - ref
        assert np.sqrt(np.mean(d ** 2)) <= 3.0 and np.max(np.abs(d)) <= 10.0, (col, d)
        if ref.std() > 1:
            assert np.corrcoef(ref, b.col(col))[0, 1] >= 0.8, col


def test_export_errors_are_one_line(tmp_path):
    eid, _ = _results_with_trace(tmp_path)
    r = runner.invoke(app, ["export", str(tmp_path), "--episode", "ffff0000", "--format", "sto"])
    assert r.exit_code == 2 and "no traces for episode 'ffff0000'" in r.output and eid in r.output
    r = runner.invoke(app, ["export", str(tmp_path / "nope"), "--episode", eid])
    assert r.exit_code == 2 and "no such results directory" in r.output
    r = runner.invoke(app, ["export", str(tmp_path), "--episode", eid, "--format", "csv"])
    assert r.exit_code == 2 and "expected one of sto, mot" in r.output
    empty = tmp_path / "empty"
    empty.mkdir()
    r = runner.invoke(app, ["export", str(empty), "--episode", eid, "--format", "sto"])
    assert r.exit_code == 2 and "has no traces/" in r.output
    r = runner.invoke(app, ["export", str(tmp_path), "--episode", eid, "--format", "mot"])  # no plan, no rows
    assert r.exit_code == 2 and "not a sweep results directory" in r.output
    (tmp_path / "traces" / f"{eid}.parquet").write_bytes(b"truncated")
    r = runner.invoke(app, ["export", str(tmp_path), "--episode", eid, "--format", "sto"])
    assert r.exit_code == 2 and "unreadable trace" in r.output
    assert all(len(ln) > 0 for ln in r.output.strip().splitlines()) and len(r.output.strip().splitlines()) == 1
