"""The tolerance rule (deficit.experiments.tolerance): success rates, Wilson intervals, the
tolerate-rate rule and the non-monotone flag. Expected numbers are derived here, independently."""
from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from deficit.experiments.tolerance import (
    DEFAULT_TOLERATE_RATE,
    is_monotone,
    level_verdict,
    rule_label,
    tolerance_table,
    tolerance_walk,
    wilson_interval,
)
from deficit.sim.records import EpisodeConfig

Z = 1.959964  # the 0.975 normal quantile, to 6 decimals


def wilson_closed_form(k: int, n: int, z: float = Z) -> tuple[float, float]:
    """Wilson (1927): the roots p of (k/n - p)^2 = z^2 p (1 - p) / n, i.e. of
    (1 + z^2/n) p^2 - (2 k/n + z^2/n) p + (k/n)^2 = 0, solved by the quadratic formula."""
    ph = k / n
    a = 1 + z * z / n
    b = -(2 * ph + z * z / n)
    c = ph * ph
    disc = math.sqrt(b * b - 4 * a * c)
    return (-b - disc) / (2 * a), (-b + disc) / (2 * a)


@pytest.mark.parametrize("k,n", [(3, 3), (0, 10), (8, 10), (1, 2), (5, 7), (0, 1), (10, 10), (2, 3)])
def test_wilson_interval_matches_closed_form(k, n):
    lo, hi = wilson_interval(k, n)
    want_lo, want_hi = wilson_closed_form(k, n)
    assert lo == pytest.approx(max(0.0, want_lo), abs=1e-6)
    assert hi == pytest.approx(min(1.0, want_hi), abs=1e-6)
    assert 0.0 <= lo <= k / n <= hi <= 1.0


def test_wilson_interval_known_values():
    assert wilson_interval(3, 3) == pytest.approx((0.4385, 1.0), abs=1e-4)
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert all(math.isnan(v) for v in wilson_interval(0, 0))


def test_rate_rule_verdicts():
    assert DEFAULT_TOLERATE_RATE == 0.8
    assert rule_label(0.8) == "rate>=0.8" and rule_label(1.0) == "rate>=1" and rule_label("all") == "all"
    # 10 seeds: 8 of 10 is tolerated at 0.8, 7 is not; at 1.0 only 10 of 10
    assert level_verdict(8, 10, 10, 0.8) is True
    assert level_verdict(7, 10, 10, 0.8) is False
    assert level_verdict(9, 10, 10, 1.0) is False and level_verdict(10, 10, 10, 1.0) is True
    # undecided while the missing seeds could still change it
    assert level_verdict(6, 8, 10, 0.8) is None  # 8/10 still possible
    assert level_verdict(5, 7, 10, 0.8) is None  # 5 + 3 missing = 8 of 10: still possible
    assert level_verdict(4, 7, 10, 0.8) is False  # at most 7 of 10
    assert level_verdict(8, 8, 10, 0.8) is True
    # rate 1.0 is the "all seeds" rule on every case
    for k in range(4):
        for done in range(k, 4):
            assert level_verdict(k, done, 3, 1.0) == level_verdict(k, done, 3, "all")
    for bad in (0, 0.0, 1.2, -0.1, math.nan, True):
        with pytest.raises(ValueError):
            level_verdict(1, 1, 1, bad)


def test_monotone():
    assert is_monotone([(1.0, 1.0), (0.8, 1.0), (0.6, 0.5), (0.4, 0.0)])
    assert not is_monotone([(1.0, 1.0), (0.8, 0.5), (0.6, 1.0)])
    assert is_monotone([(1.0, 1.0), (0.8, math.nan), (0.6, 0.5)])


def _table(outcome: dict[float, list[int]], **kw):
    cfgs, rows = [], []
    for L, succ in outcome.items():
        for seed, ok in enumerate(succ):
            cfgs.append(EpisodeConfig(motion="m", strength={"a": L}, target="a", level=L, seed=seed))
            rows.append({"motion": "m", "target": "a", "side": "both", "level": L, "seed": seed,
                         "success": bool(ok), "survived_frames": 60 if ok else 30, "clip_frames": 60,
                         "fall_reason": "" if ok else "pelvis_low"})
    return tolerance_table(pd.DataFrame(rows), cfgs, **kw).iloc[0]


def test_tolerance_table_rates_intervals_rule_and_monotone():
    # 10 seeds: 100 %: 10, 80 %: 9, 60 %: 8, 40 %: 10 (non-monotone), 20 %: 3
    outcome = {1.0: [1] * 10, 0.8: [1] * 9 + [0], 0.6: [1] * 8 + [0] * 2, 0.4: [1] * 10, 0.2: [1] * 3 + [0] * 7}
    t = _table(outcome)
    assert t.rule == "rate>=0.8"
    assert t.tolerated_level == 0.4 and t.first_failing_level == 0.2
    assert not t.monotone
    for L, succ in outcome.items():
        k, n = sum(succ), len(succ)
        assert t[f"rate_{L!r}"] == pytest.approx(k / n)
        lo, hi = wilson_closed_form(k, n)
        assert t[f"rate_lo_{L!r}"] == pytest.approx(max(0, lo), abs=1e-6)
        assert t[f"rate_hi_{L!r}"] == pytest.approx(min(1, hi), abs=1e-6)
    # the old rule: all seeds
    t1 = _table(outcome, tolerate_rate=1.0)
    assert t1.rule == "rate>=1" and t1.tolerated_level == 1.0 and t1.first_failing_level == 0.8
    # a monotone experiment
    t = _table({1.0: [1, 1, 1], 0.8: [1, 1, 0], 0.6: [0, 0, 0]})
    assert t.monotone and t.tolerated_level == 1.0 and t.first_failing_level == 0.8


def test_errors_are_excluded_from_rates():
    cfgs, rows = [], []
    for seed, reason in enumerate(["", "", "error:WorkerDied"]):
        cfgs.append(EpisodeConfig(motion="m", strength={"a": 1.0}, target="a", level=1.0, seed=seed))
        rows.append({"motion": "m", "target": "a", "side": "both", "level": 1.0, "seed": seed,
                     "success": reason == "", "survived_frames": 60 if not reason else 0, "clip_frames": 60,
                     "fall_reason": reason})
    t = tolerance_table(pd.DataFrame(rows), cfgs).iloc[0]
    assert t["rate_1.0"] == 1.0 and t["success_1.0"] == 2 and t.errors == 1 and not t.complete
    assert t["rate_lo_1.0"] == pytest.approx(wilson_closed_form(2, 2)[0], abs=1e-6)
    # the errored seed could still fail (2 of 3 < 0.8): undecided, not tolerated yet
    assert math.isnan(t.tolerated_level) and math.isnan(t.first_failing_level)


def test_walk_with_rate():
    per = [(1.0, 5, 5, 5), (0.8, 4, 5, 5), (0.6, 3, 5, 5)]
    assert tolerance_walk(per, 0.8) == (0.8, 0.6)
    assert tolerance_walk(per, 1.0) == (1.0, 0.8)
    np.testing.assert_equal(tolerance_walk([(1.0, 3, 5, 5)], 0.8), (math.nan, 1.0))


def test_report_table_and_success_curve_show_rates_intervals_and_the_flag(tmp_path):
    """The report's recomputed table says the rule and flags a non-monotone row; level_summary
    carries the Wilson interval and the survival figure draws it (builds as PNG and SVG)."""
    from deficit.report import plots as P
    from deficit.report import tables as T

    rows = []
    outcome = {1.0: [1] * 5, 0.8: [1, 1, 1, 0, 0], 0.6: [1] * 4 + [0], 0.4: [0] * 5}
    for L, succ in outcome.items():
        for seed, ok in enumerate(succ):
            rows.append({"episode_id": f"{L}-{seed}", "motion": "walk", "target": "a", "side": "both", "level": L,
                         "seed": seed, "success": bool(ok), "survived_frames": 60 if ok else 30, "clip_frames": 60,
                         "fall_reason": "" if ok else "pelvis_low", "sim_time_s": 2.0, "effort": 1.0,
                         "torque_shortfall": 0.0})
    ep = pd.DataFrame(rows)
    tol = T.compute_tolerance(ep)
    r = tol.iloc[0]
    assert r.rule == "rate>=0.8" and r.tolerated_level == 1.0 and r.first_failing_level == 0.8 and not r.monotone
    assert r["rate_lo_0.8"] == pytest.approx(wilson_closed_form(3, 5)[0], abs=1e-6)
    shown = T.tolerance_display(tol, [1.0, 0.8, 0.6, 0.4]).iloc[0]
    assert shown["rule"] == "rate ≥ 0.8" and "non-monotone" in shown["note"]
    summary = T.level_summary(ep)
    at = summary[summary.level == 0.8].iloc[0]
    np.testing.assert_allclose([at.success_lo, at.success_hi], wilson_closed_form(3, 5), atol=1e-6)
    plot = P.survival_curves(summary, "walk", [1.0, 0.8, 0.6, 0.4], tmp_path)
    assert plot.png.stat().st_size > 0 and plot.svg.stat().st_size > 0
    assert "Wilson" in plot.caption
