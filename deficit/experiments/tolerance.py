"""The tolerance rule — one implementation: the sweep's tolerance.csv, the report and the thesis
comparison all call it.

An *experiment* is one (motion, target, side): a motion with one weakened muscle set, run at
strength levels (high to low) with several seeds each.

- A level *succeeds* (is tolerated) when its success rate over the seeds with an outcome is at
  least `tolerate_rate` (the sweep's `--tolerate-rate`, default 0.8; 1.0 is "all seeds"); the
  named rules "all", "majority" and "any" are also available: `level_verdict`, `rule_label`.
  Each level's rate comes with a 95 % Wilson score interval (`wilson_interval`).
- Going down from the strongest level, the *tolerated level* is the lowest level of the unbroken
  run of succeeding levels, the *first failing level* the one right below it (NaN when none):
  `tolerance_walk`. A level whose unfinished seeds could still change its outcome stops the walk.
- Episodes that ended in `error:*` (they raised, their worker died, they timed out) have no
  outcome (`is_error_reason`): they count as unfinished, never as failures. 'diverged' is an
  outcome (the simulation blew up) and a failure.
- An experiment failing at 100 % strength measures the controller, not the weakness:
  `baseline_failures` says so.

- `--refine STEP` bisects between the tolerated and the first failing level until they are at most
  STEP apart (`bisection_midpoint`: survival adds the midpoints' episodes, `refine_configs`; the
  capacity criterion solves the midpoints' reserves, deficit.experiments.capacity).

- An experiment whose success rate rises at a lower level (a higher rate below a lower one) is
  *non-monotone* (`is_monotone`): tolerance.csv says so (`monotone`), the sweep warns.

Levels are named two ways: `level_key` in stored column names (tolerance.csv `frames_0.8`) and
`level_percent` on screen ("80%").
"""
from __future__ import annotations

import math
from typing import Any, Iterable, Sequence

from deficit.sim.records import REASON_ERROR_PREFIX, EpisodeConfig

EXPERIMENT_KEY = ["motion", "target", "side"]  # one experiment: a motion with one weakened set on one side


def level_key(level: float) -> str:
    """How a level is spelled in stored column names (tolerance.csv frames_<L>, success_<L>):
    1.0 -> '1.0', 0.8 -> '0.8', 0.25 -> '0.25'."""
    return repr(round(float(level), 6))


def level_percent(level: float) -> str:
    """How a level is shown to a reader: 0.8 -> '80%'; a level --refine added keeps its digits
    (0.675 -> '67.5%', 0.69375 -> '69.38%')."""
    pct = float(level) * 100
    if abs(pct - round(pct)) < 1e-6:
        return f"{pct:.0f}%"
    return f"{pct:.2f}".rstrip("0").rstrip(".") + "%"


def is_error_reason(reason: Any) -> bool:
    """True for 'error:*' fall reasons: the episode did not run to an outcome (it raised, its
    worker died, it timed out). Such an episode is not a failure of the motion: it is left out of
    tolerance tables (its row is incomplete) and rerun when the sweep resumes. 'diverged' is an
    outcome (the simulation blew up) and stays a failure."""
    return isinstance(reason, str) and reason.startswith(REASON_ERROR_PREFIX)


SUCCESS_RULES = ("majority", "all", "any")
DEFAULT_TOLERATE_RATE = 0.8  # a level is tolerated when >= 80 % of its seeds succeed (issue 17)
WILSON_Z = 1.959963984540054  # two-sided 95 %: the 0.975 quantile of the standard normal

def check_tolerate_rate(rate: Any, where: str = "tolerate_rate") -> float:
    """`rate` as a float in (0, 1], or ValueError naming `where`."""
    if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not (0.0 < float(rate) <= 1.0):
        raise ValueError(f"{where}: {rate!r} is not a success rate in (0, 1] (e.g. 0.8; 1.0 = all seeds)")
    return float(rate)


def rule_label(rule: "str | float" = DEFAULT_TOLERATE_RATE) -> str:
    """How a rule is written in tables (tolerance.csv `rule`): 0.8 -> 'rate>=0.8', 'all' -> 'all'."""
    if isinstance(rule, str):
        if rule not in SUCCESS_RULES:
            raise ValueError(f"unknown success rule {rule!r}; use one of {SUCCESS_RULES} or a rate in (0, 1]")
        return rule
    return f"rate>={check_tolerate_rate(rule):g}"


def wilson_interval(k: int, n: int, z: float = WILSON_Z) -> tuple[float, float]:
    """95 % Wilson score interval (lo, hi) of a success rate k/n; (NaN, NaN) when n == 0.

    centre = (p + z²/2n) / (1 + z²/n), half width = z sqrt(p(1-p)/n + z²/4n²) / (1 + z²/n)."""
    if n <= 0:
        return math.nan, math.nan
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo = 0.0 if k <= 0 else max(0.0, centre - half)  # exact at the edges (no rounding below 1)
    hi = 1.0 if k >= n else min(1.0, centre + half)
    return lo, hi


def is_monotone(rates: Iterable[tuple[float, float]]) -> bool:
    """False when a lower level has a higher success rate than a higher level ((level, rate)
    pairs; NaN rates, levels without outcomes, are skipped)."""
    best_below = -math.inf
    for _level, rate in sorted(((L, r) for L, r in rates if not math.isnan(r)), key=lambda t: t[0]):
        if rate < best_below - 1e-12:
            return False
        best_below = max(best_below, rate)
    return True


def level_verdict(n_success: int, n_done: int, n_planned: int,
                  rule: "str | float" = DEFAULT_TOLERATE_RATE) -> bool | None:
    """True/False once a level's outcome is decided under `rule`, None while unfinished seeds
    could still change it. `rule` is a tolerate rate in (0, 1] (the level is tolerated when at
    least that fraction of its seeds succeed; the default 0.8, 1.0 = all seeds) or a named rule
    ("all", "majority", "any"). n_done counts episodes with an outcome (errored episodes are not
    done); the rate is judged over the planned seeds, so an undecided level stays undecided."""
    n_planned = max(n_planned, n_done)
    best, worst = n_success + (n_planned - n_done), n_success  # remaining seeds all pass / fail
    if not isinstance(rule, str):
        rate = check_tolerate_rate(rule)
        ok = lambda k: k >= rate * n_planned - 1e-9  # noqa: E731
    elif rule == "all":
        ok = lambda k: k == n_planned  # noqa: E731
    elif rule == "majority":
        ok = lambda k: 2 * k > n_planned  # noqa: E731
    elif rule == "any":
        ok = lambda k: k > 0  # noqa: E731
    else:
        raise ValueError(f"unknown success rule {rule!r}; use one of {SUCCESS_RULES}")
    if ok(worst):
        return True
    if not ok(best):
        return False
    return None


def tolerance_walk(per_level: Iterable[tuple[float, int, int, int]],
                   rule: "str | float" = DEFAULT_TOLERATE_RATE) -> tuple[float, float]:
    """(tolerated level, first failing level) from (level, n_success, n_done, n_planned) per level.

    Going down from the strongest level: a decided success extends the tolerated run, a decided
    failure is the first failing level and ends the walk, an undecided level (seeds still to run,
    or errored) ends it with both levels provisional. NaN where there is none."""
    tolerated = failing = math.nan
    for level, n_success, n_done, n_planned in sorted(per_level, key=lambda t: -t[0]):
        verdict = level_verdict(n_success, n_done, n_planned, rule) if n_done or n_planned else None
        if verdict is True:
            tolerated = level
            continue
        if verdict is False:
            failing = level
        break
    return tolerated, failing


def tolerance_table(df, configs: Sequence[EpisodeConfig], tolerate_rate: "str | float" = DEFAULT_TOLERATE_RATE):
    """One row per (motion, target, side) of the plan.

    rule                 the rule applied (`rule_label`: 'rate>=0.8')
    tolerated_level      lowest level L such that L and every higher planned level are tolerated
                         (success rate >= tolerate_rate); NaN if the highest level already fails
    first_failing_level  going down from the highest level, the first level not tolerated; NaN
                         if none is
    monotone             False when a lower level has a higher success rate than a higher one
    frames_<L>           mean survived frames over the finished seeds at level L
    success_<L>          number of seeds successful at level L
    rate_<L>             success_<L> / seeds with an outcome at L (NaN when none)
    rate_lo_<L>, rate_hi_<L>  its 95 % Wilson score interval
    complete             every planned episode of the row has an outcome; while not, a level
                         with unfinished seeds and no failure stops the walk (unknown yet)
    errors               planned episodes of the row that ended in error:* (no outcome: they
                         count as unfinished, never as failures, and are rerun on resume)

    The rule itself is `tolerance_walk` (also used by the report and the thesis
    comparison)."""
    import numpy as np
    import pandas as pd

    keys: dict[tuple[str, str, str], dict[str, Any]] = {}
    for c in configs:
        k = (c.motion, c.target, c.side)
        d = keys.setdefault(k, {"muscles": ";".join(c.muscles), "levels": {}})
        d["levels"].setdefault(float(c.level), set()).add(int(c.seed))
    all_levels = sorted({float(c.level) for c in configs}, reverse=True)
    records = []
    errored = df["fall_reason"].map(is_error_reason).astype(bool) if len(df) and "fall_reason" in df else None
    n_errors = {}
    if errored is not None and errored.any():
        n_errors = df[errored].groupby(["motion", "target", "side"], sort=False).size().to_dict()
        df = df[~errored]  # errors are not outcomes: those episodes have not finished
    by_key = {k: g for k, g in df.groupby(["motion", "target", "side"], sort=False)} if len(df) else {}
    for k, d in keys.items():
        g = by_key.get(k)
        levels = sorted(d["levels"], reverse=True)
        seeds = max(len(s) for s in d["levels"].values())
        rec: dict[str, Any] = {
            "motion": k[0],
            "target": k[1],
            "side": k[2],
            "muscles": d["muscles"],
            "seeds": seeds,
            "clip_frames": int(g["clip_frames"].max()) if g is not None and len(g) else 0,
            "tolerated_level": math.nan,
            "first_failing_level": math.nan,
        }
        complete = True
        per_level = {}
        for L in levels:
            gl = g[np.isclose(g["level"], L)] if g is not None else None
            n_done = 0 if gl is None else len(gl)
            n_succ = 0 if gl is None else int(gl["success"].sum())
            per_level[L] = (n_done, n_succ, len(d["levels"][L]))
            if n_done < len(d["levels"][L]):
                complete = False
        # a failure, or unfinished seeds: the walk down stops there
        tolerated, failing = tolerance_walk([(L, n_succ, n_done, n_plan) for L, (n_done, n_succ, n_plan)
                                             in per_level.items()], tolerate_rate)
        rec["rule"] = rule_label(tolerate_rate)
        rec["monotone"] = is_monotone([(L, n_succ / n_done if n_done else math.nan)
                                       for L, (n_done, n_succ, _n) in per_level.items()])
        rec["tolerated_level"] = tolerated
        rec["first_failing_level"] = failing
        rec["complete"] = complete
        rec["errors"] = int(n_errors.get(k, 0))
        for L in all_levels:
            lab = level_key(L)
            if L in per_level:
                gl = g[np.isclose(g["level"], L)] if g is not None else None
                rec[f"frames_{lab}"] = float(gl["survived_frames"].mean()) if gl is not None and len(gl) else math.nan
                n_done, n_succ, _n = per_level[L]
                rec[f"success_{lab}"] = n_succ
                rec[f"rate_{lab}"] = n_succ / n_done if n_done else math.nan
                rec[f"rate_lo_{lab}"], rec[f"rate_hi_{lab}"] = wilson_interval(n_succ, n_done)
            else:
                rec[f"frames_{lab}"] = math.nan
                rec[f"success_{lab}"] = math.nan
                rec[f"rate_{lab}"] = rec[f"rate_lo_{lab}"] = rec[f"rate_hi_{lab}"] = math.nan
        records.append(rec)
    cols = ["motion", "target", "side", "muscles", "seeds", "clip_frames", "rule", "tolerated_level",
            "first_failing_level", "monotone", "complete", "errors"]
    for L in all_levels:
        lab = level_key(L)
        cols += [f"frames_{lab}", f"success_{lab}", f"rate_{lab}", f"rate_lo_{lab}", f"rate_hi_{lab}"]
    return pd.DataFrame(records, columns=cols)


def outcome_episodes(episodes):
    """The episodes (a DataFrame) that have an outcome: without those that ended in `error:*`."""
    if "fall_reason" not in episodes.columns or episodes.empty:
        return episodes
    return episodes[~episodes["fall_reason"].map(is_error_reason).astype(bool)]


def baseline_failures(episodes) -> list[str]:
    """One warning per experiment whose full-strength (100 %) episodes did not all succeed: there the
    motion fails without any deficit, so its tolerated level measures the controller, not the
    weakness (e.g. the Lee 2019 walk over a 20 s episode)."""
    import numpy as np
    import pandas as pd

    out = []
    episodes = outcome_episodes(episodes)  # an error is no outcome: it does not fail the baseline
    full = episodes[np.isclose(episodes["level"], 1.0)]
    for key, grp in full.groupby(EXPERIMENT_KEY):
        ok = int(grp["success"].astype(bool).sum())
        if ok < len(grp):
            reasons = grp.loc[~grp["success"].astype(bool), "fall_reason"].replace("", "not achieved")
            frames = pd.to_numeric(grp["survived_frames"], errors="coerce").dropna()
            clip = pd.to_numeric(grp["clip_frames"], errors="coerce").dropna()
            alive = (f"; survived {int(frames.min())}-{int(frames.max())} of {int(clip.max())} frames"
                     if len(frames) and len(clip) else "")
            why = ", ".join(sorted(set(map(str, reasons))))
            out.append(f"{' / '.join(map(str, key))}: fails at 100 % strength in {len(grp) - ok} of {len(grp)} "
                       f"seeds ({why}{alive}): the motion fails without any deficit, so its tolerated level "
                       f"says nothing about the weakness; shorten the episode or fix the baseline first")
    return out


def grid_step(levels: Iterable[float]) -> float:
    """The step of a level grid: the largest gap between consecutive levels (0.2 for 1, 0.8, ..., 0.2);
    NaN with fewer than two levels."""
    lv = sorted({round(float(x), 6) for x in levels}, reverse=True)
    return max((a - b for a, b in zip(lv, lv[1:])), default=math.nan)


def within_one_step(first_failing_a: float, first_failing_b: float, levels: Iterable[float]) -> bool:
    """Do two thresholds of the same experiment agree within one step of its level grid? Compared on the
    first failing level (the tolerated level is the grid level right above it); NaN (none fails down to the
    lowest level) counts as one step below the lowest level. The one agreement rule (the report's "Across
    models" section; the OpenSim comparison, deficit.osim.capacity)."""
    lv = sorted({round(float(x), 6) for x in levels}, reverse=True)
    step = grid_step(lv)
    if math.isnan(step):
        step = 0.0
    below = (lv[-1] if lv else 0.0) - step

    def pos(x):
        return below if x is None or math.isnan(float(x)) else float(x)

    return abs(pos(first_failing_a) - pos(first_failing_b)) <= step + 1e-9


def check_refine_step(step: Any) -> float:
    """`step` as a float in (0, 1), or ValueError naming --refine."""
    if isinstance(step, bool) or not (isinstance(step, (int, float)) and 0 < step < 1):
        raise ValueError(f"--refine {step!r}: expected a level step in (0, 1), e.g. 0.05")
    return float(step)


def bisection_midpoint(tolerated: float, failing: float, step: float) -> float | None:
    """The next level of `--refine STEP`'s bisection between a tolerated level and the first failing
    one below it (rounded to 1e-6, as levels are keyed), or None when there is none to add: either
    level undecided (NaN: fails at full strength, never fails, or unfinished) or the two already at
    most `step` apart. The one bisection rule of both criteria (survival: `refine_configs`; capacity:
    deficit.experiments.capacity)."""
    if math.isnan(tolerated) or math.isnan(failing) or tolerated - failing <= step + 1e-9:
        return None
    return round((tolerated + failing) / 2, 6)


def refine_configs(tol, configs: Sequence[EpisodeConfig], step: float) -> list[EpisodeConfig]:
    """The next bisection round of `--refine STEP`: for every tolerance row (a `tolerance_table`)
    whose tolerated and first failing levels are both decided and more than `step` apart, the
    episodes at their midpoint (rounded to 1e-6), one per seed of the row's planned levels, copied
    from the row's config at the tolerated level with only the level (and the weakened muscles'
    strength) changed. Empty when every row is resolved to `step` (or undecided: errors or
    unfinished seeds stop the walk, hence the bisection, until they have outcomes)."""
    import dataclasses

    check_refine_step(step)
    by_key: dict[tuple[str, str, str], dict[float, list[EpisodeConfig]]] = {}
    for c in configs:
        by_key.setdefault((c.motion, c.target, c.side), {}).setdefault(round(float(c.level), 6), []).append(c)
    planned = {c.episode_id() for c in configs}
    out: list[EpisodeConfig] = []
    for _, r in tol.iterrows():
        hi, lo = float(r["tolerated_level"]), float(r["first_failing_level"])
        mid = bisection_midpoint(hi, lo, step)
        levels = by_key.get((r["motion"], r["target"], r["side"]), {})
        if mid is None or mid in levels or round(hi, 6) not in levels:
            continue
        for c in sorted(levels[round(hi, 6)], key=lambda c: c.seed):
            new = dataclasses.replace(c, level=mid, strength={m: mid for m in c.strength})
            if new.episode_id() not in planned:
                out.append(new)
    return out


# --------------------------------------------------------------------------------------------
# The capacity criterion's thresholds (deficit.experiments.capacity computes the reserves)

CAPACITY_TOLERANCE_COLUMNS = ("reserve_tolerance", "tolerated_level_capacity", "first_failing_level_capacity",
                              "worst_action_capacity", "monotone_capacity", "complete_capacity")


NEGLIGIBLE_RESERVE = 1e-3  # reserve RMS below 0.1 % of the peak moment: solver-level, no worst action named


def check_reserve_tolerance(value: Any, where: str = "reserve_tolerance") -> float:
    """`value` as a float > 0 (a fraction of the healthy peak joint moment), or ValueError naming `where`."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (0.0 < float(value) < math.inf):
        raise ValueError(f"{where}: {value!r} is not a reserve tolerance > 0 (a fraction of the healthy peak joint "
                         "moment, e.g. 0.05)")
    return float(value)


def capacity_levels(rows: Iterable[dict], reserve_tolerance: float) -> list[tuple[float, int, int, int]]:
    """The capacity rows of one experiment as `tolerance_walk`'s (level, n_success, n_done, n_planned):
    one deterministic "seed" per level, reproducible when reserve_rms <= reserve_tolerance; a row
    that errored (or has no reserve) is undecided."""
    out = []
    for r in rows:
        v = float(r["reserve_rms"])
        err = r.get("error")
        done = 0 if ((isinstance(err, str) and err) or math.isnan(v)) else 1
        out.append((float(r["level"]), int(done and v <= reserve_tolerance + 1e-12), done, 1))
    return out


def capacity_thresholds(rows: Iterable[dict], reserve_tolerance: float) -> tuple[float, float]:
    """(tolerated level, first failing level) of one experiment's capacity rows (the one walk)."""
    return tolerance_walk(capacity_levels(rows, reserve_tolerance), 1.0)


def capacity_tolerance_table(capacity, reserve_tolerance: float):
    """One row per (motion, target, side) of a capacity table (deficit.experiments.capacity rows).

    A level is *reproducible* when its reserve_rms (the worst action's reserve RMS / that action's
    healthy peak moment) is <= `reserve_tolerance`; the thresholds come from the same walk as
    survival's (`tolerance_walk`, one deterministic "seed" per level: rate 1), a level whose
    capacity job errored is undecided and stops it. Every row counts, the levels `--refine` added
    by bisection (capacity rows with `refined` True) too: the thresholds are then exact to that step.

    reserve_tolerance             the tolerance applied
    tolerated_level_capacity      lowest level L such that L and every higher level are reproducible
    first_failing_level_capacity  the first level (going down) that needs more reserve; NaN if none
    worst_action_capacity         the action with the largest reserve at the first failing level (else
                                  at the lowest level), '' when none needs any
    monotone_capacity             False when reserve_rms falls at a lower level (possible only through
                                  the passive force, which weakening also scales)
    complete_capacity             every level has a reserve (no job errored)
    reserve_rms_<L>, reserve_peak_<L>  per level"""
    import pandas as pd

    tol = check_reserve_tolerance(reserve_tolerance)
    records = []
    if capacity is None or len(capacity) == 0:
        return pd.DataFrame(columns=list(EXPERIMENT_KEY) + list(CAPACITY_TOLERANCE_COLUMNS))
    for k, g in capacity.groupby(EXPERIMENT_KEY, sort=False):
        g = g.sort_values("level", ascending=False)
        per_level = capacity_levels(g.to_dict("records"), tol)
        tolerated, failing = tolerance_walk(per_level, 1.0)
        rms = [(float(r["level"]), float(r["reserve_rms"])) for _, r in g.iterrows()]
        at = g[g["level"] == failing] if not math.isnan(failing) else g.iloc[[-1]]
        worst = str(at["worst_action"].iloc[0]) if len(at) else ""
        if len(at) and not (float(at["reserve_rms"].iloc[0]) >= NEGLIGIBLE_RESERVE):
            worst = ""  # needs no reserve to speak of: no action to name
        rec = {"motion": k[0], "target": k[1], "side": k[2], "reserve_tolerance": tol,
               "tolerated_level_capacity": tolerated, "first_failing_level_capacity": failing,
               "worst_action_capacity": worst,
               "monotone_capacity": _reserves_monotone(rms),
               "complete_capacity": all(d for _L, _k, d, _n in per_level)}
        for _, r in g.iterrows():
            lab = level_key(float(r["level"]))
            rec[f"reserve_rms_{lab}"] = float(r["reserve_rms"])
            rec[f"reserve_peak_{lab}"] = float(r["reserve_peak"])
        records.append(rec)
    return pd.DataFrame(records)


def _reserves_monotone(rms: Iterable[tuple[float, float]], slack: float = 1e-6) -> bool:
    """False when a lower level needs a smaller reserve than a higher one (beyond `slack`, solver
    noise); (level, reserve_rms) pairs, NaN skipped."""
    vals = [v for _L, v in sorted(((L, v) for L, v in rms if not math.isnan(v)), key=lambda t: -t[0])]
    return all(b >= a - slack for a, b in zip(vals, vals[1:]))


def with_capacity(tol, capacity_tol, how: str = "left"):
    """The survival tolerance table with the capacity columns beside it (joined on the experiment;
    how="outer" also keeps experiments that have only a capacity result, as a --criterion capacity
    sweep's report needs); rows without a capacity result get NaN / ''."""
    if capacity_tol is None or len(capacity_tol) == 0:
        return tol
    cap_cols = [c for c in capacity_tol.columns if c not in EXPERIMENT_KEY]
    merged = tol.drop(columns=[c for c in cap_cols if c in tol.columns]).merge(
        capacity_tol, on=list(EXPERIMENT_KEY), how=how)
    if "worst_action_capacity" in merged:
        merged["worst_action_capacity"] = merged["worst_action_capacity"].fillna("").astype(str)
    return merged
