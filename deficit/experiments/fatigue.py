"""Fatigue-to-failure sweeps (issue 17 §3): the episodes' settings and the table of times to failure.

`deficit sweep --fatigue` runs every level with 3CC-r fatigue on until its first failure (the
outcome rule of deficit.sim.outcome, a lost tracking included) or the cap (`--fatigue-cap-s`,
default DEFAULT_FATIGUE_CAP_S: the episodes' duration; a looping clip, the walk, repeats, the
others hold their last frame as any episode longer than its clip does). `fatigue_options` is the
one place that turns an experiment into those episode settings; the per-episode columns and
their rules (time to failure, censoring, the group that fatigued first / most) are
deficit.sim.fatigue's; `fatigue_table` summarizes them per level (fatigue.csv, the sweep's and
the report's tables).

The no-fatigue reference (on by default, `--no-fatigue-reference` skips it): beside every fatigued
episode the sweep runs its twin with 3CC-r off (the same seed, stop rule and cap; `reference_config`,
the one place that makes it), marked by the episode option and column `fatigue_reference`. Its time
to failure says what the controller alone does at that level, so `fatigue_decides` (the one rule,
below) can say whether fatigue ended the fatigued episode.

Why a default cap of 120 s: 3CC-r with MuscleVAE's rates (F = 0.01/s, R = 0.002/s, r = 2) holds a
constant demand u until M_R runs out, at T(u) = -ln(1 - (1 - u) rR / (F u)) / (rR) (README
"Fatigue to failure"; tests/test_fatigue.py checks the model against it): 26 s at u = 0.8, 128 s
at 0.5, 229 s at 0.4, never below u* = rR / (F + rR) = 0.29. 120 s covers the muscles driven
at about half their strength or more, at ~1 min of wall time per episode that reaches it.
"""
from __future__ import annotations

import math
from typing import Any

from deficit.experiments.tolerance import EXPERIMENT_KEY, is_error_reason, is_monotone

DEFAULT_FATIGUE_CAP_S = 120.0
# which 3CC-r a fatigue sweep runs (episode option fatigue_recruitment, deficit.muscles.activation):
# "instant" (L_D, L_R -> infinity: only fatigue limits the muscles, as the episodes' default has no
# activation dynamics) or "rate_limited" (MuscleVAE's L_D = L_R = 50/s; the stable-PD layers fall
# within a second with it, fatigue or not)
FATIGUE_RECRUITMENTS = ("instant", "rate_limited")
DEFAULT_SWEEP_RECRUITMENT = "instant"
FATIGUE_CSV = "fatigue.csv"
# fatigue_decides: the no-fatigue twin "lasts clearly longer" when it lasts at least this factor
# longer and at least this many s longer than the fatigued episode (the measured walk: 18.3 vs 16.6 s
# at 60 %, 2.4 vs 1.2 s at 20 % are the controller's failures, the chaos of two diverging runs; 120 s
# (censored) vs 89 s at 100 % is fatigue's)
FATIGUE_DECIDES_RATIO = 1.5
FATIGUE_DECIDES_MIN_S = 2.0  # s
REFERENCE_OPTION = "fatigue_reference"  # episode option (and column) marking a no-fatigue reference episode


def fatigue_options(options: dict[str, Any], recruitment: str) -> dict[str, Any]:
    """The episode options of a fatigue-to-failure episode: `options` with 3CC-r on, its
    recruitment, and the episode stopping at its first failure."""
    return {**options, "fatigue": True, "fatigue_recruitment": recruitment, "stop_at_failure": True}


def reference_config(config):
    """The no-fatigue reference of a fatigue-to-failure episode: the same config (seed, strength,
    cap, thresholds) with 3CC-r off and its recruitment dropped, still stopping at the first failure,
    marked with the option `fatigue_reference` (so its id, its stored row and its column differ)."""
    import dataclasses

    opts = {k: v for k, v in config.options.items() if k not in ("fatigue", "fatigue_recruitment")}
    return dataclasses.replace(config, options={**opts, "stop_at_failure": True, REFERENCE_OPTION: True},
                               strength=dict(config.strength), identity=dict(config.identity))


def is_reference(config) -> bool:
    """True for a no-fatigue reference episode's config (`reference_config`)."""
    return bool(config.options.get(REFERENCE_OPTION, False))


def with_references(configs) -> list:
    """`configs` with each fatigued episode followed by its no-fatigue reference (the sweep's order:
    an interrupted sweep has both of a pair or the fatigued one first)."""
    out = []
    for c in configs:
        out.append(c)
        if c.options.get("fatigue") and not is_reference(c):
            out.append(reference_config(c))
    return out


def split_reference(df):
    """(fatigued or ordinary episodes, no-fatigue reference episodes) of an episode table: the rows
    whose `fatigue_reference` is True are the references (files without the column have none)."""
    if df is None or "fatigue_reference" not in df.columns or not len(df):
        return df, (df.iloc[0:0] if df is not None else df)
    ref = df["fatigue_reference"].fillna(False).astype(bool)
    return df[~ref], df[ref]


def fatigue_decides(ttf_s: float, censored: bool, ref_ttf_s: float, ref_censored: bool) -> bool | None:
    """Did fatigue decide this episode's outcome? The one rule (fatigue.csv `fatigue_decides`):

    True when the fatigued episode failed (not censored) and its no-fatigue twin (same seed, stop rule
    and cap) either reached the cap without failing (censored) or lasted clearly longer:
    ref_ttf_s >= FATIGUE_DECIDES_RATIO * ttf_s and ref_ttf_s >= ttf_s + FATIGUE_DECIDES_MIN_S.
    False otherwise (the fatigued episode did not fail, or the twin failed about as soon: the
    controller, not fatigue, ended it). None when either time is missing (an error: no outcome)."""
    if ttf_s is None or ref_ttf_s is None or math.isnan(float(ttf_s)) or math.isnan(float(ref_ttf_s)):
        return None
    if bool(censored):
        return False
    if bool(ref_censored):
        return True
    t, ref = float(ttf_s), float(ref_ttf_s)
    return bool(ref >= FATIGUE_DECIDES_RATIO * t - 1e-9 and ref >= t + FATIGUE_DECIDES_MIN_S - 1e-9)


def level_decides(decided: list) -> bool | None:
    """A level's `fatigue_decides` from its seeds' (`fatigue_decides` per pair, None skipped): True
    when fatigue decided in more than half of the paired seeds; None without a pair."""
    vals = [bool(d) for d in decided if d is not None]
    if not vals:
        return None
    return 2 * sum(vals) > len(vals)


def fatigue_table(df):
    """One row per (motion, target, side, level) of the episodes that carry a time to failure:

    seeds            episodes with an outcome at the level
    ttf_mean_s, ttf_min_s, ttf_max_s   time to failure over the seeds, s (a censored episode counts
                     at its cap: the mean is then a lower bound)
    censored         episodes that reached the cap without failing
    cap_s            the episodes' planned duration, the cap (clip_frames at the recording rate)
    first_group      the group@side that fatigued first (deficit.sim.fatigue) in most seeds ('' none)
    first_s_mean     mean time it reached the threshold over the seeds where it did, s
    most_group       the group@side most fatigued at the end in most seeds, most_mf_mean its mean M_F
    fall_reasons     the failures' reasons, ';'-joined (sorted, unique)
    monotone         per experiment: False when a weaker level has a longer mean time to failure
                     than a stronger one (not true by construction: reported, not assumed)
    With the no-fatigue references (episodes with `fatigue_reference` True; NaN / 0 / None without):
    ref_seeds, ref_ttf_mean_s, ref_ttf_min_s, ref_ttf_max_s, ref_censored, ref_fall_reasons
                     the same for the reference episodes (3CC-r off, same seeds, stop rule and cap)
    paired_seeds     seeds with both a fatigued and a reference outcome
    decides_seeds    of them, those where fatigue decided the outcome (`fatigue_decides`)
    fatigue_decides  the level's verdict (`level_decides`: more than half the pairs; None: no pair)
    ref_monotone     `monotone` of the references' mean times

    Episodes that ended in error:* have no outcome and are left out. Empty without fatigued episodes."""
    import numpy as np
    import pandas as pd

    from deficit.sim.outcome import RECORD_HZ

    cols = EXPERIMENT_KEY + ["level", "seeds", "ttf_mean_s", "ttf_min_s", "ttf_max_s", "censored", "cap_s",
                             "first_group", "first_s_mean", "most_group", "most_mf_mean", "fall_reasons", "monotone",
                             "ref_seeds", "ref_ttf_mean_s", "ref_ttf_min_s", "ref_ttf_max_s", "ref_censored",
                             "ref_fall_reasons", "paired_seeds", "decides_seeds", "fatigue_decides", "ref_monotone"]
    if df is None or not len(df) or "time_to_failure_s" not in df:
        return pd.DataFrame(columns=cols)
    df, refs = split_reference(df)
    ok = lambda d: d[d["time_to_failure_s"].notna() & ~d["fall_reason"].map(is_error_reason).astype(bool)]  # noqa: E731
    ep, refs = ok(df), ok(refs)
    if not len(ep):
        return pd.DataFrame(columns=cols)
    ref_by = {k: g for k, g in refs.groupby(EXPERIMENT_KEY + ["level"], sort=False)} if len(refs) else {}

    def mode(values) -> str:
        vals = [str(v) for v in values if isinstance(v, str) and v]
        if not vals:
            return ""
        counts = pd.Series(vals).value_counts()
        return sorted(counts[counts == counts.max()].index)[0]  # ties: alphabetical, deterministic

    records = []
    for key, g in ep.groupby(EXPERIMENT_KEY + ["level"], sort=False):
        ttf = g["time_to_failure_s"].astype(float)
        cens = g["ttf_censored"].astype(bool)
        first_s = g["fatigue_first_s"].astype(float)
        rg = ref_by.get(key)
        ref: dict = {"ref_seeds": 0, "ref_ttf_mean_s": math.nan, "ref_ttf_min_s": math.nan, "ref_ttf_max_s": math.nan,
                     "ref_censored": 0, "ref_fall_reasons": "", "paired_seeds": 0, "decides_seeds": 0,
                     "fatigue_decides": None}
        if rg is not None and len(rg):
            rt = rg["time_to_failure_s"].astype(float)
            ref.update({"ref_seeds": int(len(rg)), "ref_ttf_mean_s": float(rt.mean()), "ref_ttf_min_s": float(rt.min()),
                        "ref_ttf_max_s": float(rt.max()), "ref_censored": int(rg["ttf_censored"].astype(bool).sum()),
                        "ref_fall_reasons": ";".join(sorted({str(r) for r in rg["fall_reason"] if r}))})
            twin = {int(s): (float(t), bool(c)) for s, t, c in zip(rg["seed"], rt, rg["ttf_censored"])}
            decided = [fatigue_decides(float(t), bool(c), *twin[int(s)])
                       for s, t, c in zip(g["seed"], ttf, cens) if int(s) in twin]
            ref.update({"paired_seeds": len(decided), "decides_seeds": sum(1 for d in decided if d),
                        "fatigue_decides": level_decides(decided)})
        records.append(dict(zip(EXPERIMENT_KEY + ["level"], key)) | ref | {
            "seeds": int(len(g)),
            "ttf_mean_s": float(ttf.mean()), "ttf_min_s": float(ttf.min()), "ttf_max_s": float(ttf.max()),
            "censored": int(cens.sum()),
            "cap_s": float(g["clip_frames"].astype(float).max()) / RECORD_HZ,
            "first_group": mode(g["fatigue_first_group"]),
            "first_s_mean": float(first_s.mean()) if first_s.notna().any() else math.nan,
            "most_group": mode(g["fatigue_most_group"]),
            "most_mf_mean": float(g["fatigue_most_mf"].astype(float).mean()),
            "fall_reasons": ";".join(sorted({str(r) for r in g["fall_reason"] if r})),
        })
    tab = pd.DataFrame(records)
    tab["monotone"] = True
    tab["ref_monotone"] = True
    for _key, g in tab.groupby(EXPERIMENT_KEY, sort=False):
        tab.loc[g.index, "monotone"] = is_monotone(zip(g["level"].astype(float), g["ttf_mean_s"]))
        tab.loc[g.index, "ref_monotone"] = is_monotone(zip(g["level"].astype(float), g["ref_ttf_mean_s"]))
    tab["fatigue_decides"] = tab["fatigue_decides"].astype(object)
    tab = tab.sort_values(EXPERIMENT_KEY + ["level"], ascending=[True, True, True, False], kind="stable")
    tab["level"] = tab["level"].astype(float).round(6)
    return tab[cols].reset_index(drop=True).astype(
        {"monotone": bool, "ref_monotone": bool, "censored": np.int64, "seeds": np.int64, "ref_seeds": np.int64,
         "ref_censored": np.int64, "paired_seeds": np.int64, "decides_seeds": np.int64})
