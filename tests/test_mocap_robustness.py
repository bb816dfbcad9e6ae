"""Real-world and hostile mocap files (issue 13): real CMU clips, Daz/Poser naming, absurd values,
deep or duplicate hierarchies, empty clips, standing still, units, mapping coverage, long clips.

Every malformed file is written here by the test. The real CMU clips are read from
../shared/reference/cmu (or $DEFICIT_CMU_REF) and the tests that need them skip when absent;
nothing of them is in the repository (the CMU-like fixture below imitates their layout).
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from _mocap import ASF_UNIT_M, SMALL, chain_text, cmu_like_text, daz_like_text
from deficit.cli.motion import app as motion_app
from deficit.motion.bvh.data import BVHError
from deficit.motion.bvh.parse import parse_bvh, read_bvh
from deficit.motion.bvh.write import write_bvh
from deficit.motion.presets import detect_preset
from deficit.motion.contacts import gait_metrics
from deficit.motion.source_skeleton import guess_unit
from deficit.motion.retarget import retarget

REPO = Path(__file__).resolve().parents[1]
CMU_REF = Path(os.environ.get("DEFICIT_CMU_REF", REPO.parent / "shared" / "reference" / "cmu"))
CMU_CLIPS = sorted(CMU_REF.glob("*.bvh")) if CMU_REF.is_dir() else []
needs_cmu = pytest.mark.skipif(not CMU_CLIPS, reason=f"CMU reference clips not at {CMU_REF}")

runner = CliRunner()


def _info(path, *args, code=0):
    r = runner.invoke(motion_app, ["info", str(path), "--json", *args])
    assert r.exit_code == code, r.output
    return json.loads(r.output)


def _one_line_error(r, *needles, code=2):
    """The command failed with `code`, printed one `error:` line naming every needle, no traceback."""
    assert r.exit_code == code, r.output
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    assert "Traceback" not in r.output, r.output
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), r.output
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


# ----------------------------------------------------------------------------------------------
# real CMU clips (cgspeed's conversion, as distributed)

@needs_cmu
@pytest.mark.parametrize("clip", [p.name for p in CMU_CLIPS] or ["none"])
def test_real_cmu_clip_loads_and_retargets(clip):
    info = _info(CMU_REF / clip)
    assert info["preset"] == "cmu" and info["num_joints"] == 31 and info["num_channels"] == 96
    assert info["mapping_coverage"] == {**info["mapping_coverage"], "required": 13, "mapped": 13, "unmapped": []}
    assert info["up_axis"] == "+Y" and info["forward_axis"] == "+Z"
    assert info["unit"] == "asf"  # CMU ASF units (0.0564 m), not cm or dm
    assert info["skipped_frames"] == 1  # the converter's T-pose
    assert info["quality"]["ground_penetration_cm"] < 0.01
    res = retarget(read_bvh(CMU_REF / clip))
    tr = res.traj
    assert tr.num_frames == read_bvh(CMU_REF / clip).num_frames - 1
    assert all(np.isfinite(a).all() for a in [tr.root_pos, tr.root_quat, *tr.joint_q.values()])
    # ~0.0564 m per unit for the subject; the humanoid's legs are a bit shorter
    assert 0.85 * ASF_UNIT_M < res.scale < 1.05 * ASF_UNIT_M
    travel = tr.root_pos[-1] - tr.root_pos[0]
    air = ~tr.contacts.any(axis=1)
    if clip == "35_02.bvh":  # a straight walk, ~4.2 m in 3.4 s for the subject
        assert 3.5 < travel[0] < 4.5 and abs(travel[2]) < 0.3
        assert not air.any()
        g = res.source_gait
        assert 100 < g["cadence_spm"] < 135 and 1.0 < g["stride_m"] < 1.6, g
    if clip == "13_40.bvh":  # a countermovement jump in place: one flight of ~0.48 s from ~1.28 s
        assert np.linalg.norm(travel[[0, 2]]) < 0.3
        d = np.diff(np.concatenate([[0], air.astype(int), [0]]))
        starts, ends = np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]
        assert len(starts) == 1, (starts, ends)
        assert 1.15 < starts[0] / tr.fps < 1.35 and 0.4 < (ends[0] - starts[0]) / tr.fps < 0.6


@needs_cmu
@pytest.mark.parametrize("clip", [p.name for p in CMU_CLIPS] or ["none"])
def test_real_cmu_clip_runs(clip):
    from deficit.cli import app

    r = runner.invoke(app, ["run", "--motion", str(CMU_REF / clip), "--duration", "2", "--json"])
    assert r.exit_code == 0 and r.exception is None, r.output
    out = json.loads(r.output)
    assert out["clip_frames"] == 60 and out["survived_frames"] >= 1  # falling is allowed, crashing is not


# ----------------------------------------------------------------------------------------------
# the CMU layout without the shared data: zero-length bones, CRLF + bare LF, T-pose frame 0, ASF units

def test_cmu_like_file_loads_retargets_and_skips_tpose(tmp_path):
    p = tmp_path / "cmu_like.bvh"
    p.write_bytes(cmu_like_text(frames=121).encode())
    raw = p.read_bytes()
    assert b"\r\n" in raw and b"ROOT Hips\n" in raw and b"OFFSET 0 0 0\r\n" in raw
    info = _info(p)
    assert info["preset"] == "cmu" and info["mapping_coverage"]["mapped"] == 13
    assert info["unit"] == "asf" and info["skipped_frames"] == 1
    b = read_bvh(p)
    res = retarget(b)
    assert res.skipped_frames == 1 and res.traj.num_frames == 120
    assert all(np.isfinite(a).all() for a in [res.traj.root_pos, *res.traj.joint_q.values()])
    # the root walks forward (+X) at 1.2 m/s of the subject, scaled to the humanoid
    travel = res.traj.root_pos[-1] - res.traj.root_pos[0]
    assert travel[0] == pytest.approx(1.2 * (119 / 120) * res.scale / ASF_UNIT_M, rel=1e-3) and abs(travel[2]) < 1e-6
    # the chest bone (Spine1 -> Neck, zero length) took its direction from the head: upright at rest
    assert np.degrees(Rotation.from_quat(res.traj.joint_q["chest"]).magnitude()).max() < 5.0
    # without the T-pose nothing is skipped, and the frames are the same
    p2 = tmp_path / "no_tpose.bvh"
    p2.write_bytes(cmu_like_text(frames=121, tpose=False).encode())
    res2 = retarget(read_bvh(p2))
    assert res2.skipped_frames == 0 and res2.traj.num_frames == 121
    for k in res.traj.joint_q:
        np.testing.assert_allclose(res.traj.joint_q[k], res2.traj.joint_q[k][1:], atol=1e-12)
    # and the T-pose can be kept
    assert retarget(b, skip_reference_pose=False).traj.num_frames == 121


def test_cmu_like_file_runs(tmp_path):
    from deficit.cli import app

    p = tmp_path / "cmu_like.bvh"
    p.write_bytes(cmu_like_text(frames=121).encode())
    r = runner.invoke(app, ["run", "--motion", str(p), "--duration", "0.5", "--json"])
    assert r.exit_code == 0 and r.exception is None, r.output
    assert json.loads(r.output)["clip_frames"] == 15


# ----------------------------------------------------------------------------------------------
# Daz / Poser naming

def test_daz_preset_detected_and_retargeted(tmp_path):
    p = tmp_path / "daz.bvh"
    p.write_text(daz_like_text())
    b = read_bvh(p)
    name, m = detect_preset(b.names)
    assert name == "daz"
    assert m["root"] == "hip" and m["chest"] == "chest" and m["right_hip"] == "rThigh" and m["left_knee"] == "lShin"
    assert m["right_ankle"] == "rFoot" and m["left_shoulder"] == "lShldr" and m["right_elbow"] == "rForeArm"
    assert m["left_wrist"] == "lHand" and m["neck"] == "neck" and m["head"] == "head"
    info = _info(p)
    assert info["preset"] == "daz" and info["mapping_coverage"]["mapped"] == 13 and info["unit"] == "cm"
    res = retarget(b, ground="none")
    tr = res.traj
    # the thighs swing about the hip's flexion axis (+Z): lThigh Xrotation -25 sin(wt) = flexion 25 sin(wt)
    flex = -b.channel("lThigh", "Xrotation")
    rv = Rotation.from_quat(tr.joint_q["left_hip"]).as_rotvec()
    np.testing.assert_allclose(np.degrees(rv[:, 2]), flex, atol=1e-6)
    assert np.abs(rv[:, :2]).max() < 1e-9
    knee = b.channel("rShin", "Xrotation")
    np.testing.assert_allclose(np.degrees(tr.joint_q["right_knee"]), -knee, atol=1e-6)  # flexion negative
    assert tr.root_pos[-1, 0] - tr.root_pos[0, 0] == pytest.approx(4.0 * 100 * res.scale, rel=1e-6)


# ----------------------------------------------------------------------------------------------
# finite but absurd values: one BVHError naming file, line, value and the accepted range


ABSURD = [  # (name, replace this, by this, line, words the message must contain)
    ("rotation_1e300", "1 90 2 90 0 0 30 0 0", "1 90 2 90 0 0 1e300 0 0", 20, ["'1e300'", "column 7", "Knee Zrotation",
                                                                               "100000 degrees"]),
    ("rotation_-2e5", "1 90 2 0 0 0 0 0 0", "1 90 2 -2e5 0 0 0 0 0", 19, ["'-2e5'", "Hips Zrotation", "out of range"]),
    ("position_1e300", "1 90 2 90 0 0 30 0 0", "1 1e300 2 90 0 0 30 0 0", 20, ["'1e300'", "Hips Yposition",
                                                                              "1e+06 (file units)"]),
    ("frame_time_1e300", "Frame Time: 0.0333333", "Frame Time: 1e300", 18, ["'1e300'", "0.0001 to 10 seconds"]),
    ("frame_time_1e-300", "Frame Time: 0.0333333", "Frame Time: 1e-300", 18, ["'1e-300'", "out of range"]),
    ("frame_time_1000", "Frame Time: 0.0333333", "Frame Time: 1000", 18, ["'1000'", "0.0001 to 10 seconds"]),
    ("offset_1e300", "OFFSET 0 -40 0\n    CHANNELS", "OFFSET 0 -1e300 0\n    CHANNELS", 8,
     ["OFFSET of joint 'Knee'", "-1e+300", "out of range"]),
    ("offset_nan", "OFFSET 0 100 0", "OFFSET 0 nan 0", 4, ["OFFSET of joint 'Hips'", "nan", "finite"]),
    ("end_site_1e300", "      OFFSET 0 -40 0\n    }", "      OFFSET 0 -40 1e300\n    }", 12,
     ["End Site OFFSET of joint 'Knee'", "out of range"]),
]


@pytest.mark.parametrize("case", ABSURD, ids=[c[0] for c in ABSURD])
def test_absurd_values_refused_with_file_line_and_range(case, tmp_path):
    name, old, new, line, words = case
    assert SMALL.count(old) == 1
    text = SMALL.replace(old, new)
    with pytest.raises(BVHError) as ei:
        parse_bvh(text, "absurd.bvh")
    e = ei.value
    assert e.file == "absurd.bvh" and e.line == line, str(e)
    for w in words:
        assert w in str(e), (w, str(e))
    p = tmp_path / f"{name}.bvh"
    p.write_text(text)
    _one_line_error(runner.invoke(motion_app, ["info", str(p)]), f"{p}:{line}:", *words)


def test_valid_extremes_still_accepted():
    text = SMALL.replace("Frame Time: 0.0333333", "Frame Time: 10").replace("1 90 2 90 0 0 30 0 0",
                                                                           "1 90 2 99999 0 0 -720 0 0")
    b = parse_bvh(text, "ok.bvh")
    assert b.frame_time_s == 10 and b.motion[1, 3] == 99999
    assert parse_bvh(SMALL.replace("Frame Time: 0.0333333", "Frame Time: 0.0001"), "ok.bvh").fps == 10000


def test_frame_time_1000_does_not_hang_run(tmp_path):
    from deficit.cli import app

    p = tmp_path / "slow.bvh"
    p.write_text(cmu_like_text(frames=3, tpose=False, frame_time_value="1000"))
    t = time.perf_counter()
    r = runner.invoke(app, ["run", "--motion", str(p), "--duration", "1", "--json"])
    assert time.perf_counter() - t < 30
    assert r.exit_code == 2 and "Frame Time: '1000' is out of range" in r.output and f"{p}:" in r.output, r.output


# ----------------------------------------------------------------------------------------------
# tracebacks that were: empty clip, deep hierarchy, duplicate names, standing still

def test_frames_zero_is_a_clean_error(tmp_path):
    p = tmp_path / "empty.bvh"
    p.write_bytes(cmu_like_text(frames=0, tpose=False).encode())
    b = read_bvh(p)  # a valid file, parsed as before
    line = next(i for i, ln in enumerate(p.read_bytes().decode().splitlines(), 1) if ln.startswith("Frames:"))
    assert b.num_frames == 0 and b.lines["Frames"] == line
    _one_line_error(runner.invoke(motion_app, ["info", str(p)]), f"{p}:{line}:", "Frames: 0", "no frames")
    _one_line_error(runner.invoke(motion_app, ["retarget", str(p), "-o", str(tmp_path / "o.bvh")]), "Frames: 0")


def test_single_frame_clip(tmp_path):
    p = tmp_path / "one.bvh"
    p.write_bytes(cmu_like_text(frames=1, tpose=False).encode())
    info = _info(p)
    assert info["frames"] == 1 and info["preset"] == "cmu"


@pytest.mark.parametrize("depth", [3000, 20000])
def test_deep_hierarchy(depth, tmp_path):
    text = chain_text(depth)
    b = parse_bvh(text, "deep.bvh")  # iterative: no RecursionError at any depth
    assert len(b.joints) == depth and b.joints[-1].parent == depth - 2
    if depth == 3000:
        p = tmp_path / "deep.bvh"
        write_bvh(p, b)
        b2 = read_bvh(p)
        assert b2.names == b.names and np.array_equal(b2.motion, b.motion)
        assert np.allclose(b2.rest_positions()[-1], [0, depth - 1, 0])
        r = runner.invoke(motion_app, ["info", str(p)])
        assert r.exit_code == 1 and r.exception is None or isinstance(r.exception, SystemExit), r.output
        assert "Traceback" not in r.output and "unmapped" in r.output and "mapping: 0/13 required joints" in r.output


def test_duplicate_joint_names_refused(tmp_path):
    text = SMALL.replace("JOINT Knee", "JOINT Hips")
    with pytest.raises(BVHError) as ei:
        parse_bvh(text, "dup.bvh")
    assert ei.value.line == 6 and "duplicate joint name 'Hips'" in str(ei.value) and "line 2" in str(ei.value)
    p = tmp_path / "dup.bvh"
    p.write_bytes(cmu_like_text(frames=3).replace("JOINT RightLeg", "JOINT LeftLeg").encode())
    line = next(i for i, ln in enumerate(p.read_bytes().decode().splitlines(), 1) if ln.strip() == "JOINT LeftLeg"
                and i > 20)
    _one_line_error(runner.invoke(motion_app, ["info", str(p)]), f"{p}:{line}:", "duplicate joint name 'LeftLeg'")


def test_standing_still_clip(tmp_path):
    # the gait summary of both feet down all the time: no steps (was ZeroDivisionError)
    feet = {"right_ankle": np.zeros((60, 3)), "left_ankle": np.tile([0.0, 0.0, 0.2], (60, 1))}
    g = gait_metrics(feet, np.ones((60, 2), bool), 30.0)
    assert g["contact_phases"] == 2 and np.isnan(g["stride_m"]) and np.isnan(g["cadence_spm"])
    for name, text in (("cmu_stand", cmu_like_text(frames=240, stand=True)), ("mb_stand", None)):
        p = tmp_path / f"{name}.bvh"
        if text is None:  # MotionBuilder naming (as the MASS clips), standing in the rest pose
            from test_retarget import cmu_fixture

            b = cmu_fixture("Character1_")
            b.motion = np.repeat(b.motion[:1], 240, axis=0)
            write_bvh(p, b)
        else:
            p.write_bytes(text.encode())
        info = _info(p)
        assert info["source_gait"]["stride_m"] is None and info["source_gait"]["cadence_spm"] is None
        assert info["retargeted_gait"]["contact_phases"] == 2
        assert info["contacts"]["right_foot"] and info["contacts"]["left_foot"]


# ----------------------------------------------------------------------------------------------
# units and mapping coverage

def test_unit_guess():
    assert [guess_unit(x) for x in (0.84, 15.0, 33.0, 84.0, 840.0)] == ["m", "asf", "inch", "cm", "mm"]
    assert guess_unit(0.0) == "unknown" and guess_unit(float("nan")) == "unknown" and guess_unit(1e5) == "unknown"


@pytest.mark.parametrize("unit,scale", [("cm", 1.0), ("inch", 1 / 2.54), ("m", 0.01), ("mm", 10.0)])
def test_unit_reported_for_files_in_that_unit(unit, scale, tmp_path):
    from test_retarget import cmu_fixture

    b = cmu_fixture()
    for j in b.joints:
        j.offset = j.offset * scale
        if j.end_site is not None:
            j.end_site = j.end_site * scale
    pos = [k for j in b.joints for k, c in enumerate(j.channels, b.channel_columns(b.index(j.name)).start)
           if c.endswith("position")]
    b.motion[:, pos] *= scale
    p = tmp_path / f"{unit}.bvh"
    write_bvh(p, b)
    res = retarget(read_bvh(p), ground="none")
    assert res.unit == unit
    assert res.scale == pytest.approx(0.831416 / (84 * scale), rel=1e-5)
    tr = res.traj  # the same motion in metres whatever the unit: 50 cm forward, knee flexed 40
    assert tr.root_pos[1, 0] - tr.root_pos[0, 0] == pytest.approx(50 * 0.831416 / 84, rel=1e-5)
    assert np.degrees(tr.joint_q["right_knee"][1]) == pytest.approx(-40, abs=1e-6)
    assert _info(p)["unit"] == unit


def test_mapping_coverage_never_negative(tmp_path):
    # nothing matches any preset: 0/13, every group unmapped (was -1/12)
    p = tmp_path / "chain.bvh"
    p.write_text(chain_text(5))
    cov = _info(p, code=1)["mapping_coverage"]
    assert cov["required"] == 13 and cov["mapped"] == 0 and len(cov["unmapped"]) == 13
    r = runner.invoke(motion_app, ["info", str(p)])
    assert r.exit_code == 1 and "mapping: 0/13 required joints" in r.output
    # a user mapping naming joints the file lacks: those roles are unmapped (was 12/12 with an error)
    from test_retarget import cmu_fixture

    src = tmp_path / "cmu.bvh"
    write_bvh(src, cmu_fixture())
    mp = tmp_path / "map.yaml"
    mp.write_text("root: Hips\nchest: Spine1\nhead: Head\nleft_hip: NoSuchThigh\n")
    info = _info(src, "--mapping", str(mp), code=1)
    cov = info["mapping_coverage"]
    assert info["preset"] == "user" and cov["mapped"] == 3 and "left_hip" in cov["unmapped"]
    assert "NoSuchThigh" in info["error"]
    # a preset that matches nothing in this file
    info = _info(src, "--preset", "mixamo", code=1)
    assert info["mapping_coverage"]["mapped"] == 0 and info["preset"] == "mixamo"


# ----------------------------------------------------------------------------------------------
# long clips: only the frames an episode needs are retargeted

def test_max_duration_retargets_only_the_needed_frames(tmp_path):
    from deficit.motion.clips import load_motion
    from deficit.motion.retarget import WINDOW_PAD_S

    p = tmp_path / "long.bvh"
    p.write_bytes(cmu_like_text(frames=2401).encode())  # 20 s at 120 fps
    b = read_bvh(p)
    full = retarget(b)
    part = retarget(b, max_duration_s=1.0)
    need = int(np.ceil((1.0 + WINDOW_PAD_S) * b.fps)) + 1
    assert full.source_frames == 2400 and part.source_frames == need and part.traj.num_frames == need
    # joint rotations are per frame: those of the whole clip, bit for bit
    for k, v in part.traj.joint_q.items():
        assert np.array_equal(v, full.traj.joint_q[k][:need]), k
    assert np.array_equal(part.traj.root_quat, full.traj.root_quat[:need])
    np.testing.assert_allclose(part.traj.root_pos[:, [0, 2]], full.traj.root_pos[:need][:, [0, 2]], atol=1e-12)
    # the ground and the contacts are found within the window: the same over the episode's second
    sec = 121
    np.testing.assert_allclose(part.traj.root_pos[:sec, 1], full.traj.root_pos[:sec, 1], atol=1e-9)
    assert np.array_equal(part.traj.contacts[:sec], full.traj.contacts[:sec])
    tr = load_motion(str(p), max_duration_s=1.0)
    assert tr.duration_s == pytest.approx((need - 1) / 120)
    assert tr.clip_duration_s == pytest.approx(2399 * b.frame_time_s, rel=1e-9)
    assert load_motion(str(p)).clip_duration_s is None
    assert load_motion(str(p), max_duration_s=60).clip_duration_s is None  # shorter than asked: whole
    with pytest.raises(ValueError, match="max_duration_s"):
        load_motion(str(p), max_duration_s=0)


def test_max_duration_on_builtin_clips():
    from deficit.motion.clips import load_motion

    walk = load_motion("walk")
    w1 = load_motion("walk", max_duration_s=1.0)  # a loop: always whole
    assert w1.loop and w1.num_frames == walk.num_frames and w1.clip_duration_s is None
    bal = load_motion("balance")
    b1 = load_motion("balance", max_duration_s=1.0)
    n = int(2 * bal.fps) + 1  # 1 s + the 1 s pad
    assert not bal.loop and b1.num_frames == n and b1.clip_duration_s == pytest.approx(bal.duration_s)
    for k, v in b1.joint_q.items():
        assert np.array_equal(v, bal.joint_q[k][:n])
    sec = int(bal.fps) + 1
    assert np.array_equal(b1.root_pos, bal.root_pos[:n]) and np.array_equal(b1.contacts[:sec], bal.contacts[:sec])


# ----------------------------------------------------------------------------------------------
# MASS clips (the Lee 2019 model's own skeleton): windows and standing still

MASS_REF = Path(os.environ.get("DEFICIT_MASS_REF", REPO.parent / "shared" / "reference" / "mass"))
needs_mass = pytest.mark.skipif(not (MASS_REF / "human.xml").is_file(), reason=f"MASS reference not at {MASS_REF}")


@needs_mass
def test_mass_clip_windows_and_standing_still(tmp_path):
    from deficit.model import load_character
    from deficit.motion.mass_clips import load_mass_motion
    from deficit.motion.retarget import WINDOW_PAD_S

    model = load_character(f"mass:{MASS_REF}").source
    full = load_mass_motion(model, "kick")
    part = load_mass_motion(model, "kick", max_duration_s=0.5)
    fps = 1.0 / read_bvh(MASS_REF / "motion" / "kick.bvh").frame_time_s
    n = int(np.ceil((0.5 + WINDOW_PAD_S) * fps)) + 1
    assert part.num_frames == n < full.num_frames and part.clip_duration_s == pytest.approx(full.duration_s)
    assert full.clip_duration_s is None
    for k in ("right_hip", "left_knee", "spine", "neck"):  # not the ankles: stance feet are flattened per window
        if k in full.joint_q:
            assert np.array_equal(part.joint_q[k], full.joint_q[k][:n]), k
    walk = load_mass_motion(model, "walk", max_duration_s=0.5)  # a cycle: always whole
    assert walk.clip_duration_s is None and walk.num_frames == load_mass_motion(model, "walk").num_frames
    # a MASS clip standing still (the walk's first pose held 2 s): loads as a clip and retargets
    b = read_bvh(MASS_REF / "motion" / "walk.bvh")
    b.motion = np.repeat(b.motion[:1], 240, axis=0)
    p = tmp_path / "stand.bvh"
    write_bvh(p, b)
    st = load_mass_motion(model, str(p))
    assert not st.loop and st.num_frames == 240 and st.contacts[0].any() and (st.contacts == st.contacts[0]).all()
    info = _info(p)
    assert info["preset"] == "motionbuilder" and info["source_gait"]["cadence_spm"] is None
