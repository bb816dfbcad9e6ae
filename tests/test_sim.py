"""Episodes with muscles in the loop (issue 4 §5; short versions — the full ones are `make bench`)."""
import math

import numpy as np
import pytest

from deficit.results import EpisodeConfig
from deficit.sim import run_episode


def _all(character, level):
    return {m: level for m in character.resolve("all")}


def test_walk_short_episode_at_full_strength():
    r = run_episode(EpisodeConfig(motion="walk", seed=2, duration_s=1.5))
    assert r.survived and r.success, r.fall_reason
    assert r.survived_frames == r.clip_frames == 45
    assert r.traces is not None and r.traces.activations.shape[1] == 172
    assert 0.0 < float(r.traces.activations.mean()) < 0.6
    assert r.torque_shortfall < 0.5
    assert set(r.group_activation["gluteus_medius"]) == {"mean", "peak"}


def test_every_muscle_at_zero_falls_within_1_5_s(character):
    r = run_episode(EpisodeConfig(motion="walk", seed=0, duration_s=3.0, strength=_all(character, 0.0)))
    assert not r.survived and r.fall_time_s <= 1.5, (r.fall_reason, r.fall_time_s)
    assert r.effort >= 0 and r.survived_frames <= 45


def test_same_seed_same_numbers():
    cfg = EpisodeConfig(motion="walk", seed=3, duration_s=0.6, strength={"gluteus_medius_middle_r": 0.6})
    a, b = run_episode(cfg), run_episode(cfg)
    assert a.survived_frames == b.survived_frames and a.effort == b.effort
    assert a.tracking_error_rad == b.tracking_error_rad
    assert np.array_equal(a.traces.activations, b.traces.activations)
    c = run_episode(EpisodeConfig(motion="walk", seed=4, duration_s=0.6, strength={"gluteus_medius_middle_r": 0.6}))
    assert not np.array_equal(a.traces.activations, c.traces.activations)


def test_outcome_fields_are_consistent():
    r = run_episode(EpisodeConfig(motion="walk", seed=1, duration_s=0.5), traces=False)
    assert r.traces is None
    assert r.success == (r.survived and r.achieved)
    assert math.isnan(r.fall_time_s) == (r.fall_reason == "")


@pytest.mark.slow
def test_leg_muscles_at_20_percent_cannot_walk(character):
    leg = {m: 0.2 for m in character.resolve("leg")}
    r = run_episode(EpisodeConfig(motion="walk", seed=0, duration_s=10.0, strength=leg), traces=False)
    assert not r.success


@pytest.mark.slow
def test_gluteus_medius_at_60_percent_compensation(character):
    """Weak gluteus medius: its own activation and at least one other hip abductor's rise."""
    base = run_episode(EpisodeConfig(motion="walk", seed=2, duration_s=6.0))
    weak = run_episode(EpisodeConfig(motion="walk", seed=2, duration_s=6.0,
                                     strength={m: 0.6 for m in character.resolve("gluteus_medius")}))
    n = min(len(base.traces.time_s), len(weak.traces.time_s))
    names = base.traces.muscle_names
    gm = [names.index(m) for m in character.resolve("gluteus_medius")]
    assert weak.traces.activations[:n, gm].mean() > base.traces.activations[:n, gm].mean()
    others = [names.index(m) for m in character.resolve("hip_abductors") if names.index(m) not in gm]
    rise = weak.traces.activations[:n, others].mean(0) - base.traces.activations[:n, others].mean(0)
    assert rise.max() > 0.0


def test_survived_frames_equal_clip_frames_for_any_duration():
    """A duration that is not a whole number of frames (0.53 s = 15.9 frames) still counts as success."""
    r = run_episode(EpisodeConfig(motion="balance", seed=0, duration_s=0.53), traces=False)
    assert r.survived and r.survived_frames == r.clip_frames == 15 and r.success


def test_jumping_jack_without_flight_is_not_success(character, monkeypatch):
    """If the hops stay on the ground the episode is not a success, even if nobody fell."""
    import deficit.sim as S

    r = run_episode(EpisodeConfig(motion="jumping_jack", seed=0, duration_s=2.0), traces=False)
    assert r.success and r.flights >= r.reference_flights > 0  # the first hops leave the ground
    # require 0.2 s flights (the clip's are 0.10-0.16 s): the same hops now do not count
    monkeypatch.setattr(S, "MIN_FLIGHT_S", 0.2)
    monkeypatch.setattr(S, "reference_flights", lambda ref, m=0.05, until_s=None: 2)
    r = run_episode(EpisodeConfig(motion="jumping_jack", seed=0, duration_s=2.0), traces=False)
    assert r.reference_flights > 0
    assert r.fall_reason in ("no_flight", "tracking_lost") or not r.survived
    assert not r.success and not r.achieved
