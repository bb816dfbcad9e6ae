"""Episodes that simulate the same thing are simulated once (deficit.experiments.sharing).

The claim the sharing rests on is checked on the real simulation: two episodes whose configs differ
only in their labels (target, side, level at 100 %) give the same result bit for bit; then that a
sweep simulates one of them, stores both, and that a second sweep with the same cache simulates
none of the healthy episodes again.
"""
from __future__ import annotations

import dataclasses
import pickle

import numpy as np
import pytest

from deficit.experiments.config import apply_overrides
from deficit.experiments.fileio import read_traces
from deficit.experiments.sharing import EpisodeSharing
from deficit.experiments.sweep import run_sweep
from deficit.sim.records import LABEL_FIELDS, EpisodeConfig, EpisodeResult

IDENTITY = {"episode_id", "target", "muscles", "side", "level", "wall_time_s", "cpu_time_s", "traces"}


def test_physics_id_ignores_labels_and_full_strength_only():
    a = EpisodeConfig(motion="balance", target="gluteus_medius", level=1.0, strength={"gluteus_medius_r": 1.0})
    b = EpisodeConfig(motion="balance", target="hamstrings", side="left", level=1.0, strength={"biceps_femoris_l": 1.0})
    assert a.episode_id() != b.episode_id() and a.physics_id() == b.physics_id()
    assert a.physics_id() == EpisodeConfig(motion="balance").physics_id()
    weak = dataclasses.replace(a, level=0.8, strength={"gluteus_medius_r": 0.8})
    assert weak.physics_id() != a.physics_id()
    # everything the simulation reads still tells episodes apart
    for change in ({"seed": 1}, {"motion": "walk"}, {"duration_s": 2.0}, {"options": {"sim_hz": 480}},
                   {"keep_passive_force": True}, {"ee_tolerance_m": 0.2}):
        assert dataclasses.replace(a, **change).physics_id() != a.physics_id(), change
    assert set(LABEL_FIELDS) == {"target", "side", "level"}


def _same_result(r1: EpisodeResult, r2: EpisodeResult) -> None:
    for f in dataclasses.fields(EpisodeResult):
        if f.name in IDENTITY:
            continue
        v1, v2 = getattr(r1, f.name), getattr(r2, f.name)
        if isinstance(v1, float) and np.isnan(v1):
            assert np.isnan(v2), f.name
        else:
            assert v1 == v2, (f.name, v1, v2)
    assert np.array_equal(r1.traces.activations, r2.traces.activations)


def test_label_only_differences_simulate_identically():
    """The premise, on the real simulation: 100 % of one target is 100 % of another, bit for bit."""
    from deficit.sim.episode import run_episode

    a = EpisodeConfig(motion="balance", target="gluteus_medius", level=1.0, seed=3, duration_s=0.4,
                      strength={"gluteus_medius_anterior_r": 1.0, "gluteus_medius_anterior_l": 1.0})
    b = EpisodeConfig(motion="balance", target="plantar_flexors", side="right", level=1.0, seed=3, duration_s=0.4,
                      strength={"soleus_medial_r": 1.0})
    assert a.physics_id() == b.physics_id()
    ra, rb = run_episode(a), run_episode(b)
    _same_result(ra, rb)
    assert ra.effort > 0 and ra.traces.activations.shape[0] == 12


def test_sweep_simulates_each_physics_once_and_the_cache_serves_later_sweeps(tmp_path):
    exp = apply_overrides(None, motions=["balance"], groups=["gluteus_medius", "hamstrings"], levels=[1.0, 0.6],
                          seeds=1, duration_s=0.3)
    cache = tmp_path / "cache"
    s = run_sweep(exp, tmp_path / "a", workers=1, criterion="survival", episode_cache=cache)
    assert (s.total, s.ran, s.shared, s.failed) == (4, 3, 1, 0), s.errors
    ep = s.episodes.set_index("target")
    full = s.episodes[s.episodes.level == 1.0]
    assert len(full) == 2 and full.episode_id.nunique() == 2
    r1, r2 = full.iloc[0], full.iloc[1]
    for col in ("survived_frames", "effort", "tracking_error_rad", "torque_shortfall", "sim_time_s"):
        assert r1[col] == r2[col], col
    t1 = read_traces(tmp_path / "a" / "traces" / f"{r1.episode_id}.parquet")
    t2 = read_traces(tmp_path / "a" / "traces" / f"{r2.episode_id}.parquet")
    assert np.array_equal(t1.activations, t2.activations)
    # the weakened episodes differ from the healthy one (the sharing did not merge them)
    assert ep.loc[ep.level == 0.6, "effort"].ne(r1.effort).all()
    # a second sweep (another experiment on the same clip) takes the healthy episode from the cache
    exp2 = apply_overrides(None, motions=["balance"], groups=["quadriceps"], levels=[1.0, 0.6], seeds=1,
                           duration_s=0.3)
    s2 = run_sweep(exp2, tmp_path / "b", workers=1, criterion="survival", episode_cache=cache)
    assert (s2.ran, s2.shared) == (1, 1)
    h2 = s2.episodes[s2.episodes.level == 1.0].iloc[0]
    assert h2.effort == r1.effort and h2.target == "quadriceps"
    assert h2.muscles != r1.muscles  # its own identity: the muscles it names are the quadriceps
    # resuming the first sweep runs and shares nothing
    again = run_sweep(exp, tmp_path / "a", workers=1, criterion="survival", episode_cache=cache)
    assert (again.ran, again.shared, again.skipped) == (0, 0, 4)


def test_errors_are_not_cached_and_other_functions_are_not_shared(tmp_path):
    cfg = EpisodeConfig(motion="balance", target="a", level=1.0)
    twin = dataclasses.replace(cfg, target="b")
    sh = EpisodeSharing(cache_dir=tmp_path)
    run, ready = sh.split([cfg, twin])
    assert run == [cfg] and ready == []
    failed = EpisodeResult.for_config(cfg, fall_reason="error:RuntimeError")
    twins = sh.finished(cfg, failed, "Traceback ...")
    assert [t[1].fall_reason for t in twins] == ["error:RuntimeError"] and twins[0][1].target == "b"
    assert not list(tmp_path.glob("*.pkl"))  # an error has no outcome: simulated again next time
    ok = EpisodeResult.for_config(cfg, survived_frames=5, effort=1.5)
    sh.split([cfg])
    assert sh.finished(cfg, ok, "") == []
    (entry,) = tmp_path.glob("*.pkl")
    assert pickle.loads(entry.read_bytes())[0].effort == 1.5
    run, ready = EpisodeSharing(cache_dir=tmp_path).split([twin])
    assert run == [] and ready[0][1].effort == 1.5 and ready[0][1].target == "b"
    # another files digest (an edited muscle file) is a miss
    assert EpisodeSharing(cache_dir=tmp_path, files={"model": {"m.yaml": "x"}}).split([twin])[0] == [twin]
    # disabled (a test's fake episode function may read the labels): every episode runs
    assert EpisodeSharing(enabled=False, cache_dir=tmp_path).split([cfg, twin]) == ([cfg, twin], [])


@pytest.mark.parametrize("field", LABEL_FIELDS)
def test_the_label_fields_are_not_read_by_the_simulation(field):
    """The episode reads labels nowhere but EpisodeResult.set_identity (sharing's premise, by source)."""
    import inspect

    from deficit.sim import episode

    src = inspect.getsource(episode)
    assert f"config.{field}" not in src and f"cfg.{field}" not in src


def test_memo_keeps_a_recording_per_physics_in_the_cache(tmp_path):
    """The capacity criterion's healthy motion: recorded once for every experiment of a clip."""
    calls = []

    def record(config):
        calls.append(config.target)
        return {"frames": [1.0, 2.0], "target_seen": config.target}

    a = EpisodeConfig(motion="balance", target="a", level=1.0)
    b = dataclasses.replace(a, target="b")
    first = EpisodeSharing(cache_dir=tmp_path).memo("healthy-episode", record)
    assert first(a)["target_seen"] == "a" and calls == ["a"]
    later = EpisodeSharing(cache_dir=tmp_path).memo("healthy-episode", record)
    assert later(b)["frames"] == [1.0, 2.0] and calls == ["a"]  # served, not recorded again
    assert later(dataclasses.replace(a, seed=1)) and calls == ["a", "a"]  # another seed is another physics
    assert EpisodeSharing().memo("healthy-episode", record) is record  # no cache directory: the function itself
    # only healthy episodes are kept for other sweeps
    sh = EpisodeSharing(cache_dir=tmp_path / "c")
    weak = EpisodeConfig(motion="balance", target="a", level=0.4, strength={"soleus_medial_r": 0.4})
    sh.split([weak])
    sh.finished(weak, EpisodeResult.for_config(weak, effort=1.0), "")
    assert not list((tmp_path / "c").glob("*.pkl"))
