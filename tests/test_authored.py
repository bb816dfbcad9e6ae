"""The authored balance and jumping-jack clips (issue 3, section 4)."""
import numpy as np
import pytest

from deficit.skeleton.dynamics import Kinematics
from deficit.skeleton.kinematics import quat_to_rotvec
from deficit.skeleton.humanoid import humanoid_spec
from deficit.motion.authored import SOLE_POINT, balance_clip, jumping_jack_clip


def _kin_path(traj):
    kin = Kinematics(humanoid_spec())
    com, soles = [], []
    fb = [kin.body_index["right_ankle"], kin.body_index["left_ankle"]]
    for i in range(traj.num_frames):
        F = kin.fk(traj.root_pos[i], traj.root_quat[i], {n: traj.joint_q[n][i] for n in traj.joint_q})
        com.append(F.com_total)
        soles.append([F.pos[b] + F.R[b] @ SOLE_POINT for b in fb])
    return np.array(com), np.array(soles)


def _runs(mask):
    """(start, stop) index pairs of True runs."""
    out, start = [], None
    for i, m in enumerate(list(mask) + [False]):
        if m and start is None:
            start = i
        elif not m and start is not None:
            out.append((start, i))
            start = None
    return out


@pytest.fixture(scope="module")
def balance():
    tr = balance_clip()
    return tr, *_kin_path(tr)


@pytest.fixture(scope="module")
def jack():
    tr = jumping_jack_clip()
    return tr, *_kin_path(tr)


def test_balance_phases_and_hold(balance):
    tr, com, soles = balance
    assert 8.0 <= tr.duration_s <= 15.0
    single = tr.contacts[:, 0] & ~tr.contacts[:, 1]
    runs = _runs(single)
    assert len(runs) == 1
    a, b = runs[0]
    # starts and ends on both feet
    assert tr.contacts[0].all() and tr.contacts[-1].all()
    # left knee flexed about 90 degrees, left foot clearly raised, at least for the clip's hold
    # (balance_clip's hold_s = 3.5 s; measured 4.12 s with the end of the lift and the start of the lowering)
    knee = np.degrees(-tr.joint_q["left_knee"])
    held = (knee > 80) & (knee < 100) & (soles[:, 1, 1] > 0.10)
    assert held.sum() / tr.fps >= 3.5
    # left hip flexed (rotation about +Z) during the hold
    hip = quat_to_rotvec(tr.joint_q["left_hip"][held])
    assert np.all(hip[:, 2] > np.radians(20))


def test_balance_com_over_right_foot(balance):
    tr, com, soles = balance
    single = tr.contacts[:, 0] & ~tr.contacts[:, 1]
    rel = com[single][:, [0, 2]] - soles[single, 0][:, [0, 2]]
    # the clip is made by IK with the COM over the sole's middle: measured 1.2e-5 m (bound 1 mm, the
    # sole is 177 x 90 mm)
    assert np.all(np.abs(rel) < 1e-3), np.abs(rel).max(0)
    # supporting feet stay planted on the ground: measured 0.13 mm high, 0.012 mm of sliding
    for s in range(2):
        c = tr.contacts[:, s]
        assert np.all(np.abs(soles[c, s, 1]) < 5e-4)
        assert np.ptp(soles[c, s, 0]) < 1e-4 and np.ptp(soles[c, s, 2]) < 1e-4
    # and the COM shifts: it is between the feet at the start
    assert abs(com[0, 2]) < 0.01


def test_jumping_jack_reps_shoulders_hips_flight(jack):
    tr, com, soles = jack
    sh = np.degrees(np.abs(quat_to_rotvec(tr.joint_q["right_shoulder"])[:, 0]))
    up_runs = _runs(sh > 150)
    assert len(up_runs) >= 3
    assert sh[0] < 10 and sh[-1] < 10
    flights = _runs(~tr.contacts.any(axis=1))
    assert len(flights) >= 6  # apart and together hops
    for a, b in flights:
        dur = (b - a + 1) / tr.fps  # contact frames bracket the flight: authored flight_s + up to 2 frames
        assert tr.flight_s <= dur <= tr.flight_s + 2 / tr.fps + 1e-9, (dur, tr.flight_s)
        # ballistic: the COM falls at exactly g in flight (authored as a parabola; measured 3e-12)
        if b - a >= 4:
            acc = np.diff(com[a:b, 1], 2) * tr.fps ** 2
            assert np.allclose(acc, -9.81, atol=1e-6)
        # feet clearly leave the ground (legs tuck in flight): measured 0.089-0.095 m at mid-flight
        assert soles[(a + b) // 2, :, 1].min() > 0.06
    # hips abduct 15-20 degrees with the feet apart
    hip = np.degrees(np.abs(quat_to_rotvec(tr.joint_q["right_hip"])[:, 0]))
    width = soles[:, 0, 2] - soles[:, 1, 2]
    apart = tr.contacts.all(axis=1) & (width > 0.5)
    assert apart.any()
    assert 13.0 <= np.median(hip[apart]) <= 21.0
    # knees flex on landing (measured 67-68 degrees within 0.3 s)
    for a, b in flights:
        after = slice(b, min(b + int(0.3 * tr.fps), tr.num_frames))
        assert np.degrees(-tr.joint_q["right_knee"][after]).max() > 60


def test_bvh_round_trip(tmp_path, balance):
    pytest.importorskip("deficit.motion.retarget")
    from deficit.motion.clips import load_motion
    from deficit.motion.humanoid_bvh import trajectory_to_bvh

    tr = balance[0]
    path = tmp_path / "balance.bvh"
    trajectory_to_bvh(tr, path)
    back = load_motion(str(path))
    assert back.num_frames == tr.num_frames
    np.testing.assert_allclose(back.root_pos, tr.root_pos, atol=1e-6)
    d = np.abs(np.asarray(back.joint_q["left_knee"]) - tr.joint_q["left_knee"]).max()
    assert d < 1e-6
