"""Each shipped motion succeeds through the muscles at 100% strength with its shipped policy (issue 13).

Default tier: one seed of each, the balance and the jumping jack over their whole clip (+1 s hold, as
`deficit run` does), the walk over 4 s (its default is 20 s); measured ~4 s of wall time each. The
`slow` tier runs three seeds of each at full length (walk 20 s). Every number below was measured
on this machine (seeds 0-2) with the code of this commit; the bounds leave the stated room.
"""
import math
from pathlib import Path

import numpy as np
import pytest

from deficit.control.policy import builtin_policy_path, load_policy
from deficit.motion.clips import load_motion
from deficit.sim.records import EpisodeConfig
from deficit.sim.episode import RECORD_HZ, run_episode

HOLD_S = EpisodeConfig().hold_s  # a non-looping clip is held this long after its end (1 s)


def _episode(character, motion, seed, duration_s=None):
    """Run one default episode of `motion` (its shipped policy) and record, at every 30 Hz frame, the
    pelvis position and which feet touch the ground."""
    feet = {side: character.spec.bodies[f"{side}_ankle"].index for side in ("right", "left")}
    frames = []

    def on_frame(sim, t_s, activation):
        links = {link for link, _ in sim.contacts()}
        frames.append((t_s, np.array(sim.p.getBasePositionAndOrientation(sim.body)[0]),
                       feet["right"] in links, feet["left"] in links))

    r = run_episode(EpisodeConfig(motion=motion, seed=seed, duration_s=duration_s), traces=False,
                    frame_callback=on_frame)
    return r, frames


def _frames_of(duration_s: float) -> int:
    return int(math.floor(duration_s * RECORD_HZ + 1e-6))


@pytest.mark.parametrize("motion", ["walk", "balance", "jumping_jack"])
def test_the_default_policy_is_the_shipped_one(character, motion):
    pol = load_policy(None, motion, character)
    assert Path(pol.meta["checkpoint"]) == Path(builtin_policy_path(motion))


def _check_walk(character, seed, duration_s):
    r, frames = _episode(character, "walk", seed, duration_s)
    assert r.success, (seed, r.fall_reason, r.fall_time_s)
    assert r.survived_frames == r.clip_frames == _frames_of(duration_s)
    # it walks: the DeepMimic policy's own pace is ~0.6 m/s (README); measured 3.65 m in 4 s (seed 0),
    # 10.7-12.9 m in 20 s (seeds 0-2)
    start, end = frames[0][1], frames[-1][1]
    assert np.linalg.norm((end - start)[[0, 2]]) > 0.45 * duration_s
    # through the muscles: torque shortfall measured 0.095 (4 s; rigid-tendon anatomy before issue 15:
    # 0.059), mostly hip flexion, hip and ankle axial rotation (README "Strength calibration")
    assert r.torque_shortfall < 0.12


def _check_balance(character, seed):
    clip = load_motion("balance")
    r, frames = _episode(character, "balance", seed)
    assert r.success, (seed, r.fall_reason, r.fall_time_s)
    assert r.survived_frames == r.clip_frames == _frames_of(clip.duration_s + HOLD_S)  # 327
    # on the right leg as long as the clip is (single support 4.68 s in the clip; measured 4.80 s)
    single_s = (clip.contacts[:, 0] & ~clip.contacts[:, 1]).sum() / clip.fps
    right_only_s = sum(1 for _, _, right, left in frames if right and not left) / RECORD_HZ
    assert single_s > 4.0 and right_only_s > single_s - 0.5, (right_only_s, single_s)
    assert r.torque_shortfall < 0.02  # measured 0.012 (before issue 15: 0.0001-0.001): balance asks little


def _check_jumping_jack(character, seed):
    clip = load_motion("jumping_jack")
    airborne = ~clip.contacts.any(axis=1)
    hops = int(np.sum(airborne[1:] & ~airborne[:-1]))  # take-offs in the clip: 6
    r, _ = _episode(character, "jumping_jack", seed)
    assert r.success, (seed, r.fall_reason, r.fall_time_s)
    assert r.survived_frames == r.clip_frames == _frames_of(clip.duration_s + HOLD_S)  # 262
    assert hops == 6 and r.reference_flights == hops and r.flights == hops  # every hop left the ground
    # measured 0.223 (before issue 15: 0.069-0.070): half of the hip's axial-rotation demand (internal
    # rotation capacity at hip 0° is 25 N·m: Rajagopal's distribution) and of the ankle's is not met
    assert r.torque_shortfall < 0.30


def test_walk_4_s_through_the_muscles(character):
    _check_walk(character, 0, 4.0)


def test_balance_whole_clip_through_the_muscles(character):
    _check_balance(character, 0)


def test_jumping_jack_whole_clip_through_the_muscles(character):
    _check_jumping_jack(character, 0)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_walk_20_s_through_the_muscles(character, seed):
    """Walks, not shuffles: measured 11.35 / 12.91 / 10.69 m in 20 s (seeds 0-2) since the soles have
    torsional friction; 3.45 / 1.93 / 3.07 m without it, the feet spinning on their point contacts
    (README "Strength calibration")."""
    _check_walk(character, seed, 20.0)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2])
def test_balance_and_jumping_jack_more_seeds(character, seed):
    _check_balance(character, seed)
    _check_jumping_jack(character, seed)
