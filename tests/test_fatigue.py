"""Fatigue to failure (issue 17 §3): 3CC-r against its closed form, the group rule, the sweep.

The closed form, derived here from MuscleVAE eq. 26-28 (not from the code): a muscle asked for a
constant demand u it can meet holds M_A = u, so C(u) = F u and, since M_A >= u, R_r = r R:

    dM_F/dt = F u - r R M_F   =>   M_F(t) = (F u / (r R)) (1 - exp(-r R t))
    M_R(t) = 1 - u - M_F(t)

It holds u until the resting pool is empty, M_F = 1 - u: T(u) = -ln(1 - (1 - u) r R / (F u)) / (r R),
never when F u / (r R) <= 1 - u, i.e. u <= u* = r R / (F + r R). After that, asked for more than it
can give (M_A < u: R_r = R) with M_R ~ 0, M_A + M_F = 1 and dM_F/dt = F - (F + R) M_F: M_A tends to
R / (F + R). Unloaded (u = 0, M_A >= u: R_r = r R), M_F decays as exp(-r R t).
"""
from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest

from deficit.experiments.config import ExperimentError, apply_overrides
from deficit.experiments.fatigue import (
    FATIGUE_DECIDES_MIN_S, FATIGUE_DECIDES_RATIO, fatigue_decides, fatigue_table, is_reference, level_decides,
)
from deficit.experiments.plan import expand
from deficit.experiments.sweep import run_sweep
from deficit.muscles.activation import (
    ThreeCCrActivation,
    ThreeCCrInstantActivation,
    episode_activation_kind,
    make_activation,
)
from deficit.sim.fatigue import FATIGUE_THRESHOLD, GroupFatigue, time_to_failure

F, R, r = 0.01, 0.002, 2.0  # MuscleVAE appendix C.1
DT = 1.0 / 240.0


def endurance_s(u: float) -> float:
    x = 1.0 - (1.0 - u) * r * R / (F * u)
    return -math.log(x) / (r * R) if x > 0 else math.inf


def mf_hold(u: float, t: float) -> float:
    return F * u / (r * R) * (1.0 - math.exp(-r * R * t))


def _hold(cls, demands, t_end: float, dt: float = DT, probe_s: float = 20.0):
    """Hold constant demands from rest-with-activation u; (first time M_A < u per muscle, M_F at probe_s)."""
    u = np.asarray(demands, dtype=float)
    act = cls(len(u))
    act.reset(u)
    fail = np.full(len(u), np.nan)
    mf_probe = None
    for k in range(int(round(t_end / dt))):
        a = act.step(u, dt)
        newly = np.isnan(fail) & (a < u - 1e-9)
        fail[newly] = (k + 1) * dt
        if k + 1 == int(round(probe_s / dt)):
            mf_probe = act.MF.copy()
    return fail, mf_probe, act


def test_the_default_rates_give_these_endurance_times():
    # the numbers the README quotes: never below u* = 0.286; 229 s at 0.4, 128 s at 0.5, 26 s at 0.8
    assert r * R / (F + r * R) == pytest.approx(0.2857, abs=1e-4)
    assert [round(endurance_s(u), 1) for u in (0.4, 0.5, 0.8)] == [229.1, 127.7, 26.3]
    assert endurance_s(0.28) == math.inf


@pytest.mark.parametrize("cls", [ThreeCCrInstantActivation, ThreeCCrActivation])
def test_3ccr_at_constant_demand_follows_the_closed_form(cls):
    demands = [0.25, 0.4, 0.5, 0.8]
    fail, mf20, act = _hold(cls, demands, 232.0)
    for u, m in zip(demands, mf20):  # the fatigued pool while the demand is held (forward Euler vs exact)
        assert m == pytest.approx(mf_hold(u, 20.0), rel=1e-4)
    assert np.isnan(fail[0])  # below u*: held for good
    for u, t in zip(demands[1:], fail[1:]):
        # instant recruitment holds until M_R is empty; MuscleVAE's rate limit needs M_R >= F u / L_D,
        # a little earlier (2e-4 u of the pool: < 0.1 s here)
        assert t == pytest.approx(endurance_s(u), abs=0.1 if cls is ThreeCCrInstantActivation else 0.2)
        assert t <= endurance_s(u) + 0.05
    assert np.allclose(act.MA + act.MR + act.MF, 1.0, atol=1e-9)


def test_3ccr_after_failure_and_at_rest():
    # asked for all (u = 1) for a long time: M_A -> R / (F + R) = 1/6 (the fatigued steady state)
    _fail, _mf, act = _hold(ThreeCCrInstantActivation, [1.0], 1500.0, dt=0.05, probe_s=1.0)
    assert act.MA[0] == pytest.approx(R / (F + R), abs=1e-3)
    # then unloaded: M_F decays as exp(-r R t) (rest recovery multiplier r)
    mf0 = float(act.MF[0])
    for _ in range(int(100 / 0.05)):
        act.step(np.zeros(1), 0.05)
    assert act.MF[0] == pytest.approx(mf0 * math.exp(-r * R * 100.0), rel=2e-3)


def test_weaker_fails_no_later_by_construction_for_one_muscle():
    # one muscle producing a fixed force at strength s needs demand u0 / s: T(u) decreases with u, so
    # a weaker muscle fails no later (true by construction here; the whole-body sweep only reports it)
    levels = [1.0, 0.8, 0.6]
    fail, _mf, _act = _hold(ThreeCCrInstantActivation, [0.4 / s for s in levels], 240.0)
    assert fail[0] >= fail[1] >= fail[2]
    assert fail == pytest.approx([endurance_s(0.4 / s) for s in levels], abs=0.1)


def test_the_rate_limit_cap_keeps_musclevae_and_instant_recruits_the_pool():
    a = ThreeCCrActivation(1)
    a.reset(0.2)
    lo, hi = a.bounds(DT)  # eq. 34-35 with dt L = 50/240
    K = 1 - DT * F
    assert (lo[0], hi[0]) == pytest.approx((K * 0.2 - DT * 50 * 0.2, K * 0.2 + DT * 50 * 0.8))
    b = ThreeCCrInstantActivation(1)
    b.reset(0.2)
    lo, hi = b.bounds(DT)  # L -> infinity: from 0 to everything not fatigued, at once
    assert (lo[0], hi[0]) == pytest.approx((0.0, K * 0.2 + 0.8))


def test_episode_activation_kinds():
    assert episode_activation_kind({}) == "none"
    assert episode_activation_kind({"fatigue": True}) == "3ccr"
    assert episode_activation_kind({"fatigue": True, "fatigue_recruitment": "instant"}) == "3ccr_instant"
    assert isinstance(make_activation("3ccr_instant", 3), ThreeCCrInstantActivation)
    with pytest.raises(ValueError, match="fatigue_recruitment='fast': expected rate_limited or instant"):
        episode_activation_kind({"fatigue": True, "fatigue_recruitment": "fast"})


class _TwoGroups:
    """Groups a (m1, m2) and b (m3), left and right."""

    groups = {"a": ["m1", "m2"], "b": ["m3"]}
    muscle_names = ["m1_r", "m2_r", "m3_r", "m1_l", "m2_l", "m3_l"]

    def resolve(self, name, side):
        sides = ("_r", "_l") if side == "both" else ({"right": "_r", "left": "_l"}[side],)
        return [b + s for s in sides for b in self.groups[name]]


def test_group_fatigue_is_force_weighted_first_and_most():
    f = np.array([100.0, 300.0, 50.0, 100.0, 300.0, 50.0])
    g = GroupFatigue(_TwoGroups(), f)
    assert g.labels == ["a@left", "a@right", "b@left", "b@right"]
    # a@left: (100 * 0.3 + 300 * 0) / 400 = 0.075 < 0.10 although m1_l is the most fatigued muscle;
    # b@left: 0.12 >= 0.10: b@left fatigued first
    g.update(np.array([0, 0, 0, 0.3, 0.0, 0.05]), 1.0)
    assert g.first_group == ""
    g.update(np.array([0, 0, 0, 0.3, 0.0, 0.12]), 2.0)
    assert (g.first_group, g.first_s) == ("b@left", 2.0)
    g.update(np.array([0, 0, 0, 0.8, 0.0, 0.12]), 3.0)  # a@left: 0.2 now the largest
    assert g.summary() == {"fatigue_first_group": "b@left", "fatigue_first_s": 2.0,
                           "fatigue_most_group": "a@left", "fatigue_most_mf": pytest.approx(0.2)}
    assert FATIGUE_THRESHOLD == 0.10


def test_time_to_failure_rule():
    assert time_to_failure("", math.nan, 120.0) == (120.0, True)  # censored at the cap
    assert time_to_failure("pelvis_low", 33.4, 33.4) == (33.4, False)
    assert time_to_failure("tracking_lost", 12.0, 12.0) == (12.0, False)
    ttf, cens = time_to_failure("error:Timeout", math.nan, 0.0)
    assert math.isnan(ttf) and not cens


def test_fatigue_table_counts_censoring_and_flags_non_monotone():
    rows = []
    for level, seed, ttf, reason in [(1.0, 0, 60.0, ""), (1.0, 1, 60.0, ""), (0.6, 0, 20.0, "pelvis_low"),
                                     (0.6, 1, 60.0, ""), (0.2, 0, 30.0, "tracking_lost"), (0.2, 1, 40.0, "pelvis_low")]:
        rows.append({"motion": "m", "target": "g", "side": "left", "level": level, "seed": seed,
                     "fall_reason": reason, "sim_time_s": ttf, "time_to_failure_s": ttf, "clip_frames": 1800,
                     "ttf_censored": reason == "", "fatigue_first_group": "g@left" if reason else "",
                     "fatigue_first_s": 10.0 if reason else math.nan, "fatigue_most_group": "g@left",
                     "fatigue_most_mf": 0.3})
    rows.append(dict(rows[0], seed=2, fall_reason="error:WorkerDied", time_to_failure_s=math.nan))
    tab = fatigue_table(pd.DataFrame(rows))
    assert list(tab["level"]) == [1.0, 0.6, 0.2]
    assert list(tab["seeds"]) == [2, 2, 2]  # the error has no outcome
    assert list(tab["censored"]) == [2, 1, 0]
    assert list(tab["ttf_mean_s"]) == [60.0, 40.0, 35.0]
    assert list(tab["fall_reasons"]) == ["", "pelvis_low", "pelvis_low;tracking_lost"]
    assert list(tab["cap_s"]) == [60.0] * 3  # the planned duration, not the longest failure
    assert tab["monotone"].all()
    rows[4]["time_to_failure_s"] = rows[5]["time_to_failure_s"] = 50.0  # 20 % lasts longer than 60 %
    assert not fatigue_table(pd.DataFrame(rows))["monotone"].any()


def test_fatigue_decides_rule_closed_form():
    assert (FATIGUE_DECIDES_RATIO, FATIGUE_DECIDES_MIN_S) == (1.5, 2.0)
    # the fatigued episode reached the cap: fatigue ended nothing, whatever the twin did
    assert fatigue_decides(120.0, True, 120.0, True) is False
    assert fatigue_decides(120.0, True, 30.0, False) is False
    # it failed, the twin survived to the cap: fatigue decided (the measured 100 % walk: 89.1 s vs > 120 s)
    assert fatigue_decides(89.1, False, 120.0, True) is True
    # both failed: the twin must last >= 1.5x and >= 2 s longer
    assert fatigue_decides(16.6, False, 18.3, False) is False  # the measured 60 % walk: the controller's
    assert fatigue_decides(1.2, False, 2.4, False) is False    # 20 %: 2x longer but only 1.2 s
    assert fatigue_decides(10.0, False, 15.0, False) is True   # exactly 1.5x and 5 s
    assert fatigue_decides(10.0, False, 14.9, False) is False
    assert fatigue_decides(3.0, False, 5.0, False) is True     # 1.67x and exactly 2 s
    assert fatigue_decides(3.0, False, 4.9, False) is False
    assert fatigue_decides(math.nan, False, 5.0, True) is None  # an error: no outcome
    assert level_decides([True, True, False]) is True and level_decides([True, False]) is False
    assert level_decides([None]) is None and level_decides([True, None, None]) is True


def _fat_row(level, seed, ttf, reason, cap_frames=1800, ref=False):
    return {"motion": "m", "target": "g", "side": "left", "level": level, "seed": seed, "fall_reason": reason,
            "sim_time_s": ttf, "time_to_failure_s": ttf, "clip_frames": cap_frames, "ttf_censored": reason == "",
            "fatigue_first_group": "" if ref else "g@left", "fatigue_first_s": math.nan if ref else 5.0,
            "fatigue_most_group": "" if ref else "g@left", "fatigue_most_mf": math.nan if ref else 0.2,
            "fatigue_reference": ref}


def test_fatigue_table_sets_the_reference_beside_and_says_whether_fatigue_decides():
    cap = 60.0  # 1800 frames at 30 Hz
    rows = [
        # 100 %: both seeds fail with fatigue (40, 50 s), their twins reach the cap: fatigue decides 2/2
        _fat_row(1.0, 0, 40.0, "pelvis_low"), _fat_row(1.0, 1, 50.0, "tracking_lost"),
        _fat_row(1.0, 0, cap, "", ref=True), _fat_row(1.0, 1, cap, "", ref=True),
        # 60 %: seed 0's twin fails about as soon (21 vs 20 s: not decided), seed 1's much later (45 vs 20 s)
        _fat_row(0.6, 0, 20.0, "pelvis_low"), _fat_row(0.6, 1, 20.0, "pelvis_low"),
        _fat_row(0.6, 0, 21.0, "pelvis_low", ref=True), _fat_row(0.6, 1, 45.0, "tracking_lost", ref=True),
        # 20 %: the twin of seed 1 errored (no outcome): one pair, the controller's failure (3 vs 2 s)
        _fat_row(0.2, 0, 2.0, "tracking_lost"), _fat_row(0.2, 1, 2.0, "tracking_lost"),
        _fat_row(0.2, 0, 3.0, "tracking_lost", ref=True),
        dict(_fat_row(0.2, 1, math.nan, "error:Timeout", ref=True), ttf_censored=False),
    ]
    tab = fatigue_table(pd.DataFrame(rows))
    assert list(tab["level"]) == [1.0, 0.6, 0.2]
    assert list(tab["seeds"]) == [2, 2, 2] and list(tab["ref_seeds"]) == [2, 2, 1]
    assert list(tab["ttf_mean_s"]) == [45.0, 20.0, 2.0]
    assert list(tab["ref_ttf_mean_s"]) == [60.0, 33.0, 3.0]
    assert list(tab["ref_censored"]) == [2, 0, 0]
    assert list(tab["paired_seeds"]) == [2, 2, 1] and list(tab["decides_seeds"]) == [2, 1, 0]
    assert list(tab["fatigue_decides"]) == [True, False, False]  # 1 of 2 is not more than half
    assert list(tab["ref_fall_reasons"]) == ["", "pelvis_low;tracking_lost", "tracking_lost"]
    assert tab["ref_monotone"].all() and tab["monotone"].all()
    # without references (--no-fatigue-reference, older files): the columns are there, empty
    plain = fatigue_table(pd.DataFrame([r for r in rows if not r["fatigue_reference"]]))
    assert list(plain["ref_seeds"]) == [0, 0, 0] and plain["ref_ttf_mean_s"].isna().all()
    assert list(plain["fatigue_decides"]) == [None, None, None]
    old = pd.DataFrame([{k: v for k, v in r.items() if k != "fatigue_reference"} for r in rows[:2]])
    assert list(fatigue_table(old)["seeds"]) == [2]  # files written before the column: all fatigued


def test_fatigue_sweep_plans_a_no_fatigue_twin_per_episode():
    kw = dict(motions=["balance"], groups=["hip_abductors"], levels=[1.0, 0.4], seeds=2, fatigue=True,
              fatigue_cap_s=30)
    plan = expand(apply_overrides(None, **kw))
    assert len(plan.configs) == 8
    fat, ref = plan.configs[0::2], plan.configs[1::2]
    assert not any(is_reference(c) for c in fat) and all(is_reference(c) for c in ref)
    for f, r in zip(fat, ref):  # the same episode but 3CC-r off
        assert (r.level, r.seed, r.duration_s, r.strength) == (f.level, f.seed, f.duration_s, f.strength)
        assert r.options == {"stop_at_failure": True, "fatigue_reference": True}
    assert len({c.episode_id() for c in plan.configs}) == 8
    without = expand(apply_overrides(None, **kw, fatigue_reference=False))
    assert [c.episode_id() for c in without.configs] == [c.episode_id() for c in fat]
    assert without.fingerprint != plan.fingerprint
    with pytest.raises(ExperimentError, match="cannot be set in a fatigue sweep"):
        experiment_with_options({"fatigue_reference": True})  # the sweep sets it itself


def experiment_with_options(options):
    from deficit.experiments.config import experiment_from_dict

    return experiment_from_dict({"motions": ["balance"], "groups": ["hip_abductors"], "fatigue": True,
                                 "options": options})


def test_fatigue_experiment_settings_and_errors():
    exp = apply_overrides(None, motions=["balance"], groups=["hip_abductors"], levels=[1.0, 0.4], fatigue=True,
                          fatigue_cap_s=30)
    assert (exp.criterion, exp.fatigue_cap_s, exp.fatigue_recruitment, exp.fatigue_reference) == (
        "survival", 30.0, "instant", True)
    plan = expand(exp)
    assert {c.duration_s for c in plan.configs} == {30.0}
    assert plan.configs[0].options == {"fatigue": True, "fatigue_recruitment": "instant", "stop_at_failure": True}
    plain = expand(apply_overrides(None, motions=["balance"], groups=["hip_abductors"], levels=[1.0, 0.4]))
    assert plain.fingerprint != plan.fingerprint and plain.configs[0].options == {}
    with pytest.raises(ExperimentError, match=r"duration_s \(--duration\) cannot be given with fatigue"):
        apply_overrides(None, motions=["balance"], groups=["hip_abductors"], fatigue=True, duration_s=5)
    with pytest.raises(ExperimentError, match="capacity cannot be given with fatigue"):
        apply_overrides(None, motions=["balance"], groups=["hip_abductors"], fatigue=True, criterion="capacity")
    with pytest.raises(ExperimentError, match="--fatigue-cap-s: Input should be greater than 0"):
        apply_overrides(None, motions=["balance"], groups=["hip_abductors"], fatigue=True, fatigue_cap_s=0)
    with pytest.raises(ExperimentError, match="--fatigue-recruitment: Input should be 'instant' or 'rate_limited'"):
        apply_overrides(None, motions=["balance"], groups=["hip_abductors"], fatigue=True, fatigue_recruitment="x")


def test_cli_fatigue_flags_are_checked_before_anything_runs(tmp_path):
    from typer.testing import CliRunner

    from deficit.cli import app

    for extra, message in [(["--duration", "5"], "--duration) cannot be given with fatigue (--fatigue)"),
                           (["--fatigue-cap-s", "-1"], "--fatigue-cap-s: Input should be greater than 0"),
                           (["--fatigue-recruitment", "slow"], "--fatigue-recruitment: Input should be 'instant'"),
                           (["--no-fatigue-reference", "--fatigue-cap-s", "0"], "--fatigue-cap-s: Input should be")]:
        res = CliRunner().invoke(app, ["sweep", "--motion", "balance", "--group", "hip_abductors", "--fatigue",
                                       "--out", str(tmp_path / "r"), *extra])
        assert res.exit_code == 2 and message in res.output, (extra, res.output)
        assert not (tmp_path / "r").exists()


# --- real episodes: the humanoid's balance -------------------------------------------------------------------


def _stop_after_first(done, total, row):
    if row is not None:
        raise KeyboardInterrupt


def test_fatigue_sweep_end_to_end_interrupted_and_resumed(tmp_path):
    exp = apply_overrides(None, motions=["balance"], groups=["hip_abductors"], levels=[1.0, 0.2], fatigue=True,
                          fatigue_cap_s=1.5)
    out = tmp_path / "r"
    with pytest.raises(KeyboardInterrupt):
        run_sweep(exp, out, progress=_stop_after_first)
    assert len(list((out / "parts").glob("*.json"))) == 1
    s = run_sweep(exp, out)
    # 2 levels x (the fatigued episode + its no-fatigue twin): 1 stored before the interruption, 3 now
    assert (s.total, s.skipped, s.ran, s.complete) == (4, 1, 3, True)
    ep = s.episodes
    assert list(ep["fatigue_reference"]) == [False, True, False, True]
    assert ep["ttf_censored"].all() and (ep["time_to_failure_s"] == 1.5).all()  # nothing fails within 1.5 s
    fatigued, refs = ep[~ep["fatigue_reference"]], ep[ep["fatigue_reference"]]
    assert (fatigued["fatigue_most_group"].str.contains("@")).all() and (fatigued["fatigue_most_mf"] > 0).all()
    assert (fatigued["fatigue_most_mf"] < F * 1.5 + 1e-9).all()  # M_F grows at most F per s (at M_A = 1)
    assert (refs["fatigue_most_group"] == "").all() and refs["fatigue_most_mf"].isna().all()  # 3CC-r off
    # fatigue changes the episode: the twins' activations differ (same seed, same cap)
    assert not np.allclose(fatigued["effort"].to_numpy(), refs["effort"].to_numpy(), rtol=0, atol=0)
    fat = pd.read_csv(out / "fatigue.csv")
    assert list(fat["level"]) == [1.0, 0.2] and list(fat["censored"]) == [1, 1] and list(fat["cap_s"]) == [1.5, 1.5]
    assert list(fat["ref_ttf_mean_s"]) == [1.5, 1.5] and list(fat["ref_censored"]) == [1, 1]
    assert list(fat["fatigue_decides"]) == [False, False]  # neither failed: fatigue decided nothing
    assert s.to_json()["fatigue"][0]["ttf_mean_s"] == 1.5 and s.to_json()["fatigue"][0]["paired_seeds"] == 1
    tol = pd.read_csv(out / "tolerance.csv")  # the references are not tolerance outcomes
    assert list(tol["seeds"]) == [1] and tol["complete"].all()
    plan = json.loads((out / "plan.json").read_text())
    assert all(c["options"]["stop_at_failure"] and c["duration_s"] == 1.5 for c in plan["configs"])
    assert [bool(c["options"].get("fatigue")) for c in plan["configs"]] == [True, False, True, False]
    assert (run_sweep(exp, out).ran, len(list((out / "parts").glob("*.json")))) == (0, 0)  # finished: nothing to run

    from deficit.report.html import render_report

    rep = render_report(out)
    page = rep.html.read_text()
    assert [f["level"] for f in rep.summary["fatigue"]] == [1.0, 0.2]
    assert [f["ref_ttf_mean_s"] for f in rep.summary["fatigue"]] == [1.5, 1.5]
    # the fatigued ones; the references only in the fatigue section
    assert (rep.summary["episodes"], rep.summary["fatigue_reference_episodes"]) == (2, 2)
    assert "4 of 4 planned episodes" in page
    assert any(f["name"] == "balance__fatigue" for f in rep.summary["figures"])
    assert "Fatigue to failure" in page and "no fatigue: ttf mean s" in page and "fatigue decides" in page


def test_stop_at_failure_ends_the_episode_at_the_lost_tracking():
    from deficit.sim.episode import run_episode
    from deficit.sim.records import EpisodeConfig

    # an impossible tracking tolerance: lost at the first recorded frame (1/30 s), where the episode stops
    cfg = EpisodeConfig(motion="balance", duration_s=5.0, ee_tolerance_m=1e-6,
                        options={"fatigue": True, "fatigue_recruitment": "instant", "stop_at_failure": True})
    res = run_episode(cfg, traces=False)
    assert res.fall_reason == "tracking_lost" and res.fall_time_s == pytest.approx(1 / 30)
    assert res.sim_time_s == pytest.approx(1 / 30) and res.survived_frames == 1
    assert (res.time_to_failure_s, res.ttf_censored) == (pytest.approx(1 / 30), False)


@pytest.mark.slow
def test_fatigue_sweep_on_dask_gives_the_local_numbers(tmp_path):
    distributed = pytest.importorskip("distributed")
    exp = apply_overrides(None, motions=["balance"], groups=["hip_abductors"], levels=[1.0, 0.2], fatigue=True,
                          fatigue_cap_s=1.5)
    a = run_sweep(exp, tmp_path / "a", workers=2)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None, silence_logs=40) as cluster:
        dk = run_sweep(exp, tmp_path / "dask", scheduler=cluster)
    cols = ["episode_id", "time_to_failure_s", "ttf_censored", "fatigue_first_group", "fatigue_most_group",
            "fatigue_most_mf", "effort"]
    pd.testing.assert_frame_equal(a.episodes[cols].reset_index(drop=True), dk.episodes[cols].reset_index(drop=True))
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "a" / "fatigue.csv"),
                                  pd.read_csv(tmp_path / "dask" / "fatigue.csv"))
