"""BVH reading/writing: conventions, round trip, malformed input."""
from __future__ import annotations

import glob
import os
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from deficit.motion.bvh.data import BVHError, Bvh, BvhJoint
from deficit.motion.bvh.parse import parse_bvh, read_bvh
from deficit.motion.bvh.write import write_bvh

from _mocap import SMALL

MASS_MOTION = next((str(p) for p in (
    __import__("pathlib").Path(__file__).resolve().parents[2] / "shared" / "reference" / "mass" / "motion",
    __import__("pathlib").Path("/work/shared/reference/mass/motion")) if p.is_dir()), "/nonexistent")  # skip if absent


def _angle_deg(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    return np.degrees((Rotation.from_quat(qa).inv() * Rotation.from_quat(qb)).magnitude())


def test_parse_small_and_conventions():
    b = parse_bvh(SMALL, "small.bvh")
    assert b.names == ["Hips", "Knee"]
    assert b.num_frames == 2 and b.num_channels == 9
    assert b.fps == pytest.approx(30.0, rel=1e-5)
    assert b.joints[1].end_site.tolist() == [0, -40, 0]
    pos, rot = b.global_transforms()
    # position channels replace the root OFFSET
    np.testing.assert_allclose(pos[0, 0], [1, 90, 2])
    np.testing.assert_allclose(pos[0, 1], [1, 50, 2])
    # frame 1: hips yawed... Zrotation 90 turns the -Y leg to +X
    np.testing.assert_allclose(pos[1, 1], [1 + 40, 90, 2], atol=1e-9)
    # Knee: Zrotation 30 under the hips' 90 -> end site direction rotated by 120 deg about Z
    end = pos[1, 1] + rot[1, 1] @ b.joints[1].end_site
    np.testing.assert_allclose(end, pos[1, 1] + 40 * np.array([np.sin(np.radians(120)), -np.cos(np.radians(120)), 0]),
                               atol=1e-9)


def test_intrinsic_channel_order():
    """CHANNELS Zrotation Xrotation Yrotation means R = Rz Rx Ry."""
    text = SMALL.replace("1 90 2 90 0 0 30 0 0", "0 0 0 20 30 40 0 0 0")
    b = parse_bvh(text)
    R = b.local_rotations(0).as_matrix()[1]
    Rz = Rotation.from_euler("z", 20, degrees=True).as_matrix()
    Rx = Rotation.from_euler("x", 30, degrees=True).as_matrix()
    Ry = Rotation.from_euler("y", 40, degrees=True).as_matrix()
    np.testing.assert_allclose(R, Rz @ Rx @ Ry, atol=1e-12)


def _random_bvh(rng: np.random.Generator, T: int = 50) -> Bvh:
    orders = ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"]
    joints = [BvhJoint("root", -1, np.array([0, 90.0, 0]),
                       ("Xposition", "Yposition", "Zposition") + tuple(a + "rotation" for a in orders[4]))]
    for k in range(1, 8):
        order = orders[k % 6]
        chans = tuple(a + "rotation" for a in order)
        if k == 3:
            chans = ("Zrotation",)  # a hinge with one channel
        if k == 5:
            chans = ("Xposition",) + chans[:1] + ("Yposition", "Zposition") + chans[1:]  # mixed, 6 channels
        joints.append(BvhJoint(f"j{k}", rng.integers(0, k), rng.normal(size=3) * 10, chans,
                               rng.normal(size=3) if k % 2 else None))
    nch = sum(len(j.channels) for j in joints)
    motion = rng.uniform(-179, 179, size=(T, nch))
    b = Bvh(joints=joints, frame_time_s=1 / 120, motion=motion)
    for i, j in enumerate(joints):  # keep the middle Euler angle within (-90, 90) so angles are canonical
        if len(j.rotation_axes) == 3:
            b.set_local_rotations(i, b.local_quats(i))
    return b


def test_round_trip_any_order_and_subset(tmp_path):
    rng = np.random.default_rng(3)
    b = _random_bvh(rng)
    p = tmp_path / "r.bvh"
    write_bvh(p, b)
    c = read_bvh(p)
    by_name = {j.name: k for k, j in enumerate(c.joints)}
    assert set(by_name) == set(b.names)
    worst = 0.0
    for i, j in enumerate(b.joints):
        k = by_name[j.name]
        assert c.joints[k].channels == j.channels
        np.testing.assert_allclose(c.joints[k].offset, j.offset, rtol=1e-9, atol=1e-9)
        worst = max(worst, _angle_deg(b.local_quats(i), c.local_quats(k)).max())
        np.testing.assert_allclose(c.local_translations(k), b.local_translations(i), rtol=1e-9, atol=1e-8)
    assert worst < 1e-6, worst
    # the channel values themselves survive too
    pb, _ = b.global_transforms()
    pc, _ = c.global_transforms()
    np.testing.assert_allclose(pc[:, [by_name[n] for n in b.names]], pb, atol=1e-6)


def test_humanoid_trajectory_round_trip(tmp_path):
    from deficit.motion.clips import load_motion
    from deficit.motion.deepmimic import deepmimic_motion_path, load_deepmimic_motion
    from deficit.motion.humanoid_bvh import trajectory_to_bvh

    tr = load_deepmimic_motion(deepmimic_motion_path("walk"))
    tr.fps = 30.0
    p = tmp_path / "walk_h.bvh"
    trajectory_to_bvh(tr, p)
    back = load_motion(str(p))
    assert back.num_frames == tr.num_frames and back.fps == 30.0
    np.testing.assert_allclose(back.root_pos, tr.root_pos, atol=1e-9)
    worst = _angle_deg(back.root_quat, tr.root_quat).max()
    for k, q in tr.joint_q.items():
        if q.ndim == 2:
            worst = max(worst, _angle_deg(back.joint_q[k], q).max())
        else:
            worst = max(worst, np.degrees(np.abs(back.joint_q[k] - q)).max())
    assert worst < 1e-6, worst


# --- malformed input: each case names the file, the line and what was expected -------------

def _err(text: str) -> BVHError:
    with pytest.raises(BVHError) as ei:
        parse_bvh(text, "bad.bvh")
    assert ei.value.file == "bad.bvh"
    assert str(ei.value).startswith("bad.bvh")
    return ei.value


def test_truncated_motion():
    e = _err(SMALL.replace("1 90 2 90 0 0 30 0 0\n", ""))
    assert "truncated MOTION" in str(e) and "Frames: 2" in str(e) and "only 1" in str(e)
    e = _err(SMALL.split("MOTION")[0] + "MOTION\n")
    assert "truncated MOTION" in str(e) and "Frames:" in str(e)


def test_wrong_value_count():
    e = _err(SMALL.replace("1 90 2 90 0 0 30 0 0", "1 90 2 90 0 0 30 0"))
    assert e.line == 20 and "has 8 values; expected 9" in str(e)


def test_non_numeric():
    e = _err(SMALL.replace("1 90 2 90 0 0 30 0 0", "1 90 2 90 abc 0 30 0 0"))
    assert e.line == 20 and "non-numeric value 'abc'" in str(e) and "column 5" in str(e)
    e = _err(SMALL.replace("OFFSET 0 -40 0\n    CHANNELS", "OFFSET 0 -4x0 0\n    CHANNELS"))
    assert e.line == 8 and "non-numeric value '-4x0'" in str(e) and "OFFSET of joint 'Knee'" in str(e)


def test_missing_frames_and_frame_time():
    e = _err(SMALL.replace("Frames: 2\n", ""))
    assert e.line == 17 and "missing 'Frames:'" in str(e)
    e = _err(SMALL.replace("Frame Time: 0.0333333\n", ""))
    assert e.line == 18 and "missing 'Frame Time:'" in str(e)
    e = _err(SMALL.replace("Frame Time: 0.0333333", "Frame Time: fast"))
    assert e.line == 18 and "not a number" in str(e)
    e = _err(SMALL.replace("Frames: 2", "Frames: two"))
    assert e.line == 17 and "not a non-negative integer" in str(e)


def test_unknown_channel():
    e = _err(SMALL.replace("CHANNELS 3 Zrotation Xrotation Yrotation", "CHANNELS 3 Zrotation Xrot Yrotation"))
    assert e.line == 9 and "unknown channel name 'Xrot'" in str(e) and "Xposition" in str(e)


def test_unbalanced_braces():
    missing = SMALL.replace("    }\n  }\n}\nMOTION", "    }\n  }\nMOTION")
    e = _err(missing)
    assert "unbalanced braces" in str(e) and "'Hips'" in str(e) and e.line == 15
    extra = SMALL.replace("}\nMOTION", "}\n}\nMOTION")
    e = _err(extra)
    assert "unbalanced braces" in str(e) and e.line == 16


def test_other_errors_are_clear(tmp_path):
    e = _err("HIERARCHY\n")
    assert "expected ROOT" in str(e)
    e = _err("hello\n")
    assert e.line == 1 and "expected 'HIERARCHY'" in str(e)
    e = _err(SMALL.split("MOTION")[0])
    assert "no MOTION section" in str(e)
    e = _err(SMALL + "1 2 3 4 5 6 7 8 9\n")
    assert e.line == 21 and "more frame lines" in str(e)
    p = tmp_path / "bin.bvh"
    p.write_bytes(b"\xff\xfe\x00\x81HIER")
    with pytest.raises(BVHError, match="not a text file"):
        read_bvh(p)


@pytest.mark.skipif(not os.path.isdir(MASS_MOTION), reason="shared/reference/mass not present")
def test_mass_clips_parse_fast():
    for f in sorted(glob.glob(os.path.join(MASS_MOTION, "*.bvh"))):
        t = time.perf_counter()
        b = read_bvh(f)
        dt = time.perf_counter() - t
        assert b.num_frames > 50 and b.fps == pytest.approx(120, rel=1e-4)
        assert b.names[0] == "Character1_Hips" and len(b.joints) == 37
        assert dt < 0.5
