"""Tables derived from stored results: tolerance, per-level summaries, compensation ranking.

All functions take tidy episode tables (see `results.EPISODE_COLUMNS`) or a `Results` and return
pandas DataFrames; none of them plot or simulate.

Definitions used throughout:

- An *experiment* is one (motion, target, side): a motion with one weakened muscle set.
- A level *succeeds* when its success rate is at least the tolerate rate (default 0.8, as the
  sweep's tolerance.csv; 1.0 = all seeds; the named rules "all", "majority" and "any" are
  available); each rate comes with its 95 % Wilson interval, and a row whose rate rises at a
  lower level is flagged non-monotone. The *tolerated level* is the lowest level of the unbroken
  run of succeeding levels from the strongest down; the *first failing level* is the level right
  below that run (NaN when every level tested succeeded). While a sweep runs, a level whose
  missing seeds could still change its outcome stops the walk; a row with any level missing
  episodes is marked incomplete. Episodes that ended in `error:*` (they raised, their worker
  died, they timed out) have no outcome: they count as missing, never as failures (the rule is
  `deficit.experiments.tolerance.tolerance_walk`, the one the sweep's tolerance.csv uses).
- *Compensation* of a muscle at a level: its mean activation in the weakened episode minus its mean
  activation in the level-1.0 episode of the same motion and seed, both averaged over the time
  both episodes were alive (a fall shortens an episode; comparing over the common window keeps
  the late part of the baseline clip out of the comparison).
"""
from __future__ import annotations

import math
import re
from functools import lru_cache

import numpy as np
import pandas as pd

from deficit.experiments.tolerance import (  # the one tolerance rule and level names
    DEFAULT_TOLERATE_RATE, baseline_failures, capacity_tolerance_table, is_monotone, level_key, level_percent, level_verdict, outcome_episodes,
    rule_label, tolerance_walk, wilson_interval, with_capacity,
)
from .load import KEY, LEVEL_DECIMALS, Results, split_muscles


def _level_verdict(n_success: int, n_done: int, n_planned: int, rule: str | float) -> bool | None:
    """True/False once the level's outcome is decided under `rule`, None while unfinished seeds
    could still change it (deficit.experiments.tolerance.level_verdict)."""
    return level_verdict(n_success, n_done, n_planned, rule)


def compute_tolerance(
    episodes: pd.DataFrame, rule: str | float = DEFAULT_TOLERATE_RATE, levels: list[float] | None = None,
    expected_seeds: int | dict[str, int] | None = None,
) -> pd.DataFrame:
    """One row per (motion, target, side), in the tolerance.csv layout of the sweep.

    Columns: motion, target, side, seeds, rule, tolerated_level, first_failing_level, monotone,
    incomplete, then for each level L (strongest first): frames_L (mean survived frames over
    seeds), success_L (seeds that succeeded), rate_L, rate_lo_L, rate_hi_L (success rate and its
    95 % Wilson interval), n_L (episodes present). `rule`: a tolerate rate in (0, 1] or a name. Levels default to all levels in `episodes`;
    expected_seeds (from the manifest; an int or motion -> int) tells a running sweep's missing
    seeds from a sweep with fewer seeds. While seeds are missing, a level whose outcome they could
    still change stops the walk down (as the sweep's own table does).
    """
    label = rule_label(rule)  # ValueError for an unknown rule
    ep = episodes.copy()
    ep["level"] = ep["level"].astype(float).round(LEVEL_DECIMALS)
    if levels is None:
        levels = sorted(ep["level"].unique(), reverse=True)
    seeds_seen = ep.groupby(KEY)["seed"].nunique().to_dict() if len(ep) else {}
    ep = outcome_episodes(ep)  # errored episodes: not run to an outcome, so missing
    for key in seeds_seen:  # an experiment whose episodes all errored still gets its (incomplete) row
        if not ((ep["motion"] == key[0]) & (ep["target"] == key[1]) & (ep["side"] == key[2])).any():
            ep = pd.concat([ep, pd.DataFrame([dict(zip(KEY, key), level=math.nan, seed=-1, success=False,
                                                   survived_frames=math.nan)])], ignore_index=True)
    rows = []
    for key, grp in ep.groupby(KEY, sort=True):
        row = dict(zip(KEY, key))
        expected = expected_seeds.get(key[0]) if isinstance(expected_seeds, dict) else expected_seeds
        row["seeds"] = max(int(seeds_seen.get(key, 0)), expected or 0)
        incomplete = False
        per_level = []
        for level in levels:
            at = grp[grp["level"] == level]
            n, k = len(at), int(at["success"].astype(bool).sum())
            row[f"frames_{level_key(level)}"] = float(at["survived_frames"].mean()) if n else math.nan
            row[f"success_{level_key(level)}"] = k if n else math.nan
            row[f"rate_{level_key(level)}"] = k / n if n else math.nan
            row[f"rate_lo_{level_key(level)}"], row[f"rate_hi_{level_key(level)}"] = wilson_interval(k, n)
            row[f"n_{level_key(level)}"] = n
            if n < row["seeds"]:
                incomplete = True
            per_level.append((level, k, n, row["seeds"] if n else max(row["seeds"], 1)))
        # not run yet, or unfinished seeds could still change it: the walk stops there
        tolerated, failing = tolerance_walk(per_level, rule)
        row["rule"] = label
        row["tolerated_level"] = tolerated
        row["first_failing_level"] = failing
        row["monotone"] = is_monotone([(L, k / n if n else math.nan) for L, k, n, _p in per_level])
        row["incomplete"] = incomplete
        rows.append(row)
    head = KEY + ["seeds", "rule", "tolerated_level", "first_failing_level", "monotone", "incomplete"]
    table = pd.DataFrame(rows)
    if table.empty:
        return pd.DataFrame(columns=head)
    return table[head + [c for c in table.columns if c not in head]]


_LEVEL_COL = re.compile(r"^(frames|success|n)_(.+)$")


def _normalize_tolerance_csv(tol: pd.DataFrame) -> pd.DataFrame:
    """Rename frames_<L> columns whatever the sweep's level spelling (0.8, 80, 0.80)."""
    renames = {}
    for col in tol.columns:
        match = _LEVEL_COL.match(str(col))
        if not match:
            continue
        try:
            level = float(match.group(2).rstrip("%"))
        except ValueError:
            continue
        if level > 1.0:
            level /= 100.0
        renames[col] = f"{match.group(1)}_{level_key(round(level, LEVEL_DECIMALS))}"
    tol = tol.rename(columns=renames)
    for col in ("tolerated_level", "first_failing_level"):
        tol[col] = pd.to_numeric(tol.get(col), errors="coerce")
        tol[col] = tol[col].where(tol[col] <= 1.0, tol[col] / 100.0)
    if "incomplete" not in tol.columns:
        if "complete" in tol.columns:  # the sweep's spelling
            done = tol["complete"].map(lambda v: str(v).strip().lower() in ("true", "1", "1.0"))
            tol["incomplete"] = ~done
        else:
            tol["incomplete"] = False
    for col in KEY:
        tol[col] = tol[col].fillna("").astype(str)
    return tol


CAPACITY_NOTE = (
    "Two criteria, side by side. Survival: the weakened character, simulated, still performs the motion "
    "(no fall, tracking kept) in enough seeds; it depends on the controller's compensation and on chance. "
    "Capacity (van der Krogt et al. 2012; Steele et al. 2012): for each frame of the healthy (100 %) episode, "
    "the weakened muscles' activations and the ground contact forces (within friction, the body's net external "
    "force and moment kept) are solved to reproduce its accelerations (kinematics fixed, no forward simulation, "
    "deterministic); the reserve is the joint moment they cannot give. A level is reproducible when the worst "
    "action's reserve RMS is at most {tol} of its healthy peak moment (reserve criteria of CMC/SO studies); the "
    "column names the action that needs the most reserve. It says what the muscles can do for the healthy "
    "motion, not whether a controller finds another way (a shorter step, a lean): that is survival's question. "
    "Simplifications: the contact points are the healthy episode's; with --capacity-contacts fixed the contact "
    "forces are too.")
CLIP_CAPACITY_NOTE = (
    " These capacity rows were measured on the clip itself (--capacity-source clip): the demand is the clip's own "
    "inverse dynamics with the muscles at human strength (calibration 1), no controller and no episode; a level's "
    "reserve is what the weakness adds over full strength (the ball-joint ankle leaves some demand unmet even then).")


def with_capacity_columns(tol: pd.DataFrame, results: Results) -> pd.DataFrame:
    """`tol` with the capacity criterion's columns (deficit.experiments.tolerance.capacity_tolerance_table
    of capacity.csv, at the sweep's reserve tolerance); experiments with only a capacity result get a
    row of their own (a --criterion capacity sweep)."""
    cap = results.capacity
    if cap is None or not len(cap):
        return tol
    rt = (results.manifest.get("config") or {}).get("reserve_tolerance")
    from deficit.experiments.capacity import DEFAULT_RESERVE_TOLERANCE

    cap_tol = capacity_tolerance_table(cap, DEFAULT_RESERVE_TOLERANCE if rt is None else float(rt))
    cap_tol = cap_tol.rename(columns={c: f"reserve_rms_{level_key(float(c[len('reserve_rms_'):]))}"
                                      for c in cap_tol.columns if c.startswith("reserve_rms_")})
    merged = with_capacity(tol, cap_tol, how="outer")
    if "incomplete" in merged:
        merged["incomplete"] = merged["incomplete"].astype(object).fillna(False).astype(bool)
    return merged.sort_values(KEY).reset_index(drop=True)


def tolerance_table(results: Results, rule: str | float = DEFAULT_TOLERATE_RATE) -> tuple[pd.DataFrame, str]:
    """The tolerance table and where it came from ('tolerance.csv' or 'recomputed ...'), with the
    capacity criterion's columns when the results have capacity.csv.

    tolerance.csv is used when it covers every experiment in the episodes and the sweep is not
    in progress; otherwise the table is recomputed from the episodes with `rule`.
    """
    tol, source = _survival_tolerance_table(results, rule)
    return with_capacity_columns(tol, results), source


def _survival_tolerance_table(results: Results, rule: str | float) -> tuple[pd.DataFrame, str]:
    computed = compute_tolerance(results.episodes, rule=rule,
                                 expected_seeds=results.expected_seeds())
    tol = results.tolerance_csv
    if tol is not None and not results.in_progress and set(KEY) <= set(tol.columns):
        tol = _normalize_tolerance_csv(tol)
        have = set(map(tuple, tol[KEY].to_numpy()))
        need = set(map(tuple, computed[KEY].to_numpy()))
        if need <= have:
            # keep per-level episode counts from the episodes (the csv does not carry them)
            n_cols = [c for c in computed.columns if c.startswith("n_")]
            tol = tol.drop(columns=[c for c in n_cols if c in tol.columns])
            tol = tol.merge(computed[KEY + n_cols], on=KEY, how="left")
            if "rule" not in tol.columns:  # a sweep from before issue 17: its rule was all seeds
                tol["rule"] = "all"
            if "monotone" not in tol.columns:
                tol = tol.merge(computed[KEY + ["monotone"]], on=KEY, how="left")
            return tol.sort_values(KEY).reset_index(drop=True), "tolerance.csv"
    words = ({"all": "all", "majority": "a majority of", "any": "any of"}[rule] if isinstance(rule, str)
             else f"at least {float(rule):.0%} of")
    source = f"recomputed from {len(results.episodes)} episodes (a level succeeds when " \
             f"{words} its seeds succeed)"
    return computed, source


def tolerance_display(tol: pd.DataFrame, levels: list[float], survival: bool = True) -> pd.DataFrame:
    """The tolerance table as strings for the page: one column per level 'frames (k/n)' (and
    'reserve x%' with the capacity criterion). survival=False (a --criterion capacity sweep): only
    the capacity columns."""
    def tolerated(row) -> str:
        if not pd.isna(row["tolerated_level"]):
            return level_percent(row["tolerated_level"])
        undecided = bool(row["incomplete"]) and pd.isna(row["first_failing_level"])
        return "pending" if undecided else "none"

    out = pd.DataFrame({
        "target": tol["target"].str.replace("+", " + ", regex=False),  # lets long sets wrap
        "side": tol["side"],
        "tolerated": [tolerated(r) for _, r in tol.iterrows()],
        "first failing": tol["first_failing_level"].map(lambda v: "—" if pd.isna(v) else level_percent(v)),
    })
    for level in levels:
        key = level_key(level)
        cells = []
        for _, row in tol.iterrows():
            frames, k = row.get(f"frames_{key}"), row.get(f"success_{key}")
            n = row.get(f"n_{key}", row.get("seeds"))
            if frames is None or pd.isna(frames):
                cells.append("—")
            else:
                n_txt = "" if n is None or pd.isna(n) else f"/{int(n)}"
                k_txt = "?" if k is None or pd.isna(k) else f"{int(k)}"
                seeds = row.get("seeds")
                left = 0 if n is None or pd.isna(n) or pd.isna(seeds) else int(seeds) - int(n)
                left_txt = f" +{left}" if left > 0 else ""  # seeds still to run
                cells.append(f"{frames:.0f} ({k_txt}{n_txt}{left_txt})")
        out[level_percent(level)] = cells
    if "rule" in tol.columns:  # which rule decided "tolerated"
        out.insert(2, "rule", tol["rule"].fillna("all").astype(str).str.replace("rate>=", "rate ≥ ", regex=False))
    if "tolerated_level_capacity" in tol.columns:  # the capacity criterion beside survival
        def cap_level(v, row, failing=False) -> str:
            if not pd.isna(v):
                return level_percent(v)
            if pd.isna(row.get("complete_capacity")):
                return "—"  # no capacity result for this row
            if failing:
                return "—"
            return "none" if bool(row.get("complete_capacity")) else "pending"

        at = out.columns.get_loc("first failing") + 1
        out.insert(at, "capacity tolerated", [cap_level(r["tolerated_level_capacity"], r) for _, r in tol.iterrows()])
        out.insert(at + 1, "capacity first failing",
                   [cap_level(r["first_failing_level_capacity"], r, True) for _, r in tol.iterrows()])
        out.insert(at + 2, "worst action", [str(r.get("worst_action_capacity") or "") for _, r in tol.iterrows()])
        for level in levels:
            col = level_percent(level)
            res = tol.get(f"reserve_rms_{level_key(level)}")
            if res is None or col not in out.columns:
                continue
            out[col] = [c if pd.isna(v) else (f"{c} · reserve {100 * v:.1f}%" if c != "—" else f"reserve {100 * v:.1f}%")
                        for c, v in zip(out[col], res)]

    def note(row) -> str:
        words = ["incomplete"] if bool(row["incomplete"]) else []
        mono = row.get("monotone", True)
        if not (mono is None or pd.isna(mono)) and str(mono).strip().lower() in ("false", "0", "0.0"):
            words.append("non-monotone: a lower level succeeds more often")
        cmono = row.get("monotone_capacity", True)
        if not (cmono is None or pd.isna(cmono)) and str(cmono).strip().lower() in ("false", "0", "0.0"):
            words.append("capacity non-monotone: a lower level needs less reserve (passive force)")
        return "; ".join(words)

    out["note"] = [note(r) for _, r in tol.iterrows()]
    if not survival:
        out = out.drop(columns=[c for c in ("rule", "tolerated", "first failing") if c in out.columns])
        out["note"] = [n.replace("incomplete", "").strip("; ") for n in out["note"]]
    return out


def level_summary(episodes: pd.DataFrame) -> pd.DataFrame:
    """Per (motion, target, side, level): episodes, success fraction, survival and cost statistics.

    survival_frac = survived_frames / clip_frames; effort_rate = effort / sim_time_s (a^2 per
    simulated second, so short, failed episodes are not counted as cheap). Episodes that ended in
    `error:*` have no outcome and are left out (failure_table still lists them).
    """
    ep = outcome_episodes(episodes).copy()
    ep["survival_frac"] = ep["survived_frames"] / ep["clip_frames"].where(ep["clip_frames"] > 0)
    sim = pd.to_numeric(ep["sim_time_s"], errors="coerce")
    ep["effort_rate"] = pd.to_numeric(ep["effort"], errors="coerce") / sim.where(sim > 0)
    ep["torque_shortfall"] = pd.to_numeric(ep["torque_shortfall"], errors="coerce")
    ep["success_f"] = ep["success"].astype(float)
    agg = ep.groupby(KEY + ["level"]).agg(
        n=("episode_id", "size"),
        success_frac=("success_f", "mean"),
        n_success=("success_f", "sum"),
        # 95 % Wilson interval of success_frac (added below)
        survival_mean=("survival_frac", "mean"),
        survival_min=("survival_frac", "min"),
        survival_max=("survival_frac", "max"),
        frames_mean=("survived_frames", "mean"),
        effort_rate_mean=("effort_rate", "mean"),
        effort_rate_min=("effort_rate", "min"),
        effort_rate_max=("effort_rate", "max"),
        shortfall_mean=("torque_shortfall", "mean"),
        shortfall_min=("torque_shortfall", "min"),
        shortfall_max=("torque_shortfall", "max"),
    )
    agg = agg.reset_index()
    ci = [wilson_interval(int(k), int(n)) for k, n in zip(agg["n_success"], agg["n"])]
    agg["success_lo"] = [c[0] for c in ci]
    agg["success_hi"] = [c[1] for c in ci]
    return agg.sort_values(KEY + ["level"], ascending=[True, True, True, False])


def failure_table(episodes: pd.DataFrame) -> pd.DataFrame:
    """Failed episodes grouped by experiment and level: how many, why, when."""
    failed = episodes[~episodes["success"].astype(bool)]
    if failed.empty:
        return pd.DataFrame(columns=KEY + ["level", "failed", "of", "reasons", "mean_fall_time_s"])
    totals = episodes.groupby(KEY + ["level"]).size().rename("of")
    rows = []
    for key, grp in failed.groupby(KEY + ["level"]):
        reasons = grp["fall_reason"].replace("", "not achieved").value_counts()
        rows.append({
            **dict(zip(KEY + ["level"], key)),
            "failed": len(grp), "of": int(totals.loc[key]),
            "reasons": ", ".join(f"{r} ×{c}" for r, c in reasons.items()),
            "mean_fall_time_s": pd.to_numeric(grp["fall_time_s"], errors="coerce").mean(),
        })
    return pd.DataFrame(rows).sort_values(KEY + ["level"], ascending=[True, True, True, False])


# ---------------------------------------------------------------- compensation

def baseline_level(episodes: pd.DataFrame, motion: str) -> float:
    """1.0, or the strongest level run for the motion if a sweep left 1.0 out."""
    levels = episodes.loc[episodes["motion"] == motion, "level"]
    return 1.0 if np.isclose(levels, 1.0).any() or levels.empty else float(levels.max())


def find_baseline(episodes: pd.DataFrame, row: pd.Series, level: float | None = None) -> pd.Series | None:
    """The full-strength episode of the same motion and seed (same target and side preferred)."""
    if level is None:
        level = baseline_level(episodes, row["motion"])
    base = episodes[(episodes["motion"] == row["motion"]) & (episodes["seed"] == row["seed"])
                    & (np.isclose(episodes["level"], level))]
    if base.empty:
        return None
    same = base[(base["target"] == row["target"]) & (base["side"] == row["side"])]
    return (same if len(same) else base).iloc[0]


def muscle_columns(trace: pd.DataFrame) -> list[str]:
    return [c for c in trace.columns if c not in ("time_s", "phase")]


def windowed_means(trace: pd.DataFrame, t_end_s: float, columns: list[str]) -> pd.Series:
    """Mean of `columns` over time_s <= t_end_s."""
    window = trace[trace["time_s"] <= t_end_s + 1e-9]
    if window.empty:
        return pd.Series(np.nan, index=columns)
    return window[columns].astype(np.float64).mean()


def compensation_deltas(results: Results) -> tuple[pd.DataFrame, str]:
    """Per weakened episode and muscle: mean activation minus the same-seed baseline's.

    Returns (deltas, unit) with unit 'muscle' (from traces) or 'group' (from act_mean__G columns,
    when no traces are stored). Columns: motion, target, side, level, seed, muscle, weakened,
    baseline_mean, delta.
    """
    ep = results.episodes
    base_levels = {m: baseline_level(ep, m) for m in ep["motion"].unique()}
    weak = ep[ep["level"] < ep["motion"].map(base_levels) - 1e-9]
    records: list[dict] = []
    parts: list[pd.DataFrame] = []  # one frame per weakened episode, its muscles as rows

    @lru_cache(maxsize=16)
    def baseline_trace(episode_id: str):
        return results.load_trace(episode_id)

    for _, row in weak.iterrows():
        base = find_baseline(ep, row)
        if base is None:
            continue
        trace = results.load_trace(row["episode_id"])
        btrace = baseline_trace(base["episode_id"])
        if trace is None or btrace is None or trace.empty or btrace.empty:
            continue
        cols = [c for c in muscle_columns(trace) if c in btrace.columns]
        t_end = min(float(trace["time_s"].max()), float(btrace["time_s"].max()))
        now = windowed_means(trace, t_end, cols).to_numpy()
        then = windowed_means(btrace, t_end, cols).to_numpy()
        weakened = set(split_muscles(row["muscles"]))
        n = len(cols)
        parts.append(pd.DataFrame({
            "motion": [row["motion"]] * n, "target": [row["target"]] * n, "side": [row["side"]] * n,
            "level": [row["level"]] * n, "seed": [row["seed"]] * n, "muscle": cols,
            "weakened": [m in weakened for m in cols], "baseline_mean": then, "delta": now - then,
        }))
    if parts:
        return pd.concat(parts, ignore_index=True), "muscle"

    # No traces: fall back on the per-group mean activations of the episode table.
    groups = [c[len("act_mean__"):] for c in ep.columns if c.startswith("act_mean__")]
    for _, row in weak.iterrows():
        base = find_baseline(ep, row)
        if base is None:
            continue
        targets = set(str(row["target"]).split("+"))
        for g in groups:
            now, then = row[f"act_mean__{g}"], base[f"act_mean__{g}"]
            if pd.isna(now) or pd.isna(then):
                continue
            records.append({
                "motion": row["motion"], "target": row["target"], "side": row["side"],
                "level": row["level"], "seed": row["seed"], "muscle": g,
                "weakened": g in targets, "baseline_mean": float(then),
                "delta": float(now) - float(then),
            })
    cols = KEY + ["level", "seed", "muscle", "weakened", "baseline_mean", "delta"]
    return pd.DataFrame(records, columns=cols), "group"


def compensation_ranking(deltas: pd.DataFrame, include_weakened: bool = True) -> pd.DataFrame:
    """Rank muscles per experiment by how much their mean activation rose as strength fell.

    Columns: motion, target, side, rank, muscle, weakened, baseline_mean, rise (delta averaged over
    seeds at the lowest level with data), rise_pct (rise / baseline_mean * 100), at_level,
    seeds, then delta_L (mean over seeds) for every level below 1.0. Rank 1 = largest rise.
    """
    if deltas.empty:
        return pd.DataFrame(columns=KEY + ["rank", "muscle", "weakened", "baseline_mean", "rise",
                                           "rise_pct", "at_level", "seeds"])
    d = deltas if include_weakened else deltas[~deltas["weakened"]]
    per_level = d.groupby(KEY + ["muscle", "level"]).agg(
        delta=("delta", "mean"), baseline_mean=("baseline_mean", "mean"),
        weakened=("weakened", "any"), seeds=("seed", "nunique"),
    ).reset_index()
    out = []
    for key, grp in per_level.groupby(KEY):
        lowest = grp["level"].min()
        wide = grp.pivot(index="muscle", columns="level", values="delta")
        wide = wide[sorted(wide.columns, reverse=True)]
        wide.columns = [f"delta_{level_key(c)}" for c in wide.columns]
        at_low = grp[grp["level"] == lowest].set_index("muscle")
        info = grp.groupby("muscle").agg(weakened=("weakened", "any"),
                                         baseline_mean=("baseline_mean", "mean"))
        table = info.join(at_low[["delta", "seeds"]].rename(columns={"delta": "rise"})).join(wide)
        table["at_level"] = lowest
        table["rise_pct"] = 100.0 * table["rise"] / table["baseline_mean"].where(table["baseline_mean"] > 1e-9)
        table = table.sort_values("rise", ascending=False).reset_index()
        table.insert(0, "rank", np.arange(1, len(table) + 1))
        for i, k in enumerate(KEY):
            table.insert(i, k, key[i])
        out.append(table)
    ranking = pd.concat(out, ignore_index=True)
    head = KEY + ["rank", "muscle", "weakened", "baseline_mean", "rise", "rise_pct", "at_level", "seeds"]
    return ranking[head + [c for c in ranking.columns if c not in head]]


def top_compensators(ranking: pd.DataFrame, motion: str, target: str, side: str, k: int = 4) -> list[str]:
    """The k muscles outside the weakened set whose activation rose most (rise > 0)."""
    r = ranking[(ranking["motion"] == motion) & (ranking["target"] == target)
                & (ranking["side"] == side) & (~ranking["weakened"].astype(bool))
                & (ranking["rise"] > 0)]
    return list(r.sort_values("rise", ascending=False)["muscle"].head(k))


# ---------------------------------------------------------------- gait cycles

def phase_wraps(phase: np.ndarray) -> int:
    """How many times the phase wrapped from ~1 back to ~0 (completed cycles)."""
    phase = np.asarray(phase, dtype=float)
    return int(np.sum(np.diff(phase) < -0.5)) if phase.size > 1 else 0


def cycle_average(trace: pd.DataFrame, columns: list[str], n_bins: int = 50) -> pd.DataFrame:
    """Average `columns` over cycles by phase: rows = phase bins over 0-100 % of the cycle.

    trace: time_s, phase in [0, 1) and the columns (several episodes may be concatenated).
    Fewer bins than n_bins are used when a cycle has fewer samples (a 30 Hz trace of a 1.2 s
    cycle has 36), and a bin left empty is interpolated from its neighbours around the cycle.
    Returns columns cycle_pct (bin centres, %), n (samples per bin), then <col> (mean) and
    <col>__std for each column.
    """
    phase = np.clip(trace["phase"].to_numpy(dtype=float), 0.0, np.nextafter(1.0, 0.0))
    samples_per_cycle = len(phase) / (phase_wraps(phase) + 1)
    n_bins = int(max(4, min(n_bins, samples_per_cycle)))
    bins = np.minimum((phase * n_bins).astype(int), n_bins - 1)
    centres = (np.arange(n_bins) + 0.5) / n_bins
    out = {"cycle_pct": centres * 100.0, "n": np.bincount(bins, minlength=n_bins)}
    df = pd.DataFrame(trace[columns].to_numpy(dtype=float), columns=columns)
    df["bin"] = bins
    grouped = df.groupby("bin")
    means = grouped.mean().reindex(range(n_bins))
    stds = grouped.std(ddof=0).reindex(range(n_bins))
    filled = out["n"] > 0
    for c in columns:
        for name, values in ((c, means[c].to_numpy()), (f"{c}__std", stds[c].to_numpy())):
            if filled.any() and not filled.all():
                xs = centres[filled]
                values = np.interp(centres, xs, values[filled], period=1.0)
            out[name] = values
    return pd.DataFrame(out)
