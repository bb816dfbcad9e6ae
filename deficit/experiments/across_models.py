"""Cross-model agreement (issue 17 §3): the same experiment on two characters, side by side.

    check_same_experiment(a, b)              the two result sets' experiments, or SameExperimentError
    capacity_ratio(model, motion, target)    the group's strength relative to the motion's demand
    across_models_table(a, b, ratio_fn)      one row per (motion, target, side): both models' thresholds,
                                             agree/differ, both capacity ratios and their ratio

*The same experiment*: the same motion kinds (clip names without their folder and suffix: `walk` on the
humanoid and `PATH/motion/walk.bvh` on the Lee 2019 model are both `walk`), the same weakened targets and
sides, the same grid levels; on two different models. Anything else is refused, naming what differs.

*Agreement* per criterion (survival, and capacity where both result sets have it): the two first failing
levels within one step of the grid (`deficit.experiments.tolerance.within_one_step`, the one rule; the
thresholds themselves come from the one tolerance rule, `tolerance_walk`, through each result set's table).

*Capacity ratio* of a group on a model for a motion (`capacity_ratio`):

    ratio = C_g / D_a

- a: the group's main action, `deficit model check`'s (deficit.model.inspect.PRIMARY_AXES: gluteus medius
  -> hip abduction, plantar flexors -> plantarflexion, ...; another group: the action about the DoF where
  its right-side moment arms sum largest at the rest pose, in their direction), one of the named actions of
  deficit.model.inspect.ACTIONS, whose test posture is used.
- C_g: the group's own maximum isometric moment of a (its right-side muscles acting in a's direction fully
  activated at a's test posture, force-length at the pose, no velocity, no passive moment:
  deficit.model.inspect.joint_capacity_n_m with members), at calibration 1 (f0 / the muscle file's
  calibration, the human-strength level of `deficit model check`), per kg of body mass.
- D_a: the motion's demand of a, the clip's own inverse dynamics (`deficit motion demand`: the 99th
  percentile of the joint moment in a's direction, per kg, the larger side), so no controller enters it.

`ratio_sim` is the same at the muscle file's calibration (what the episodes simulate: ratio x calibration),
and `ratio_of_ratios` = ratio on the first model / ratio on the second. A group that is relatively weaker
on one model (a smaller ratio) should tolerate no more weakness there; the table puts the thresholds beside
the ratios so a reader can see whether they do.
"""
from __future__ import annotations

import math
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable

from deficit.experiments.tolerance import EXPERIMENT_KEY, within_one_step

RATIO_COLUMNS = ("action", "capacity_nm_per_kg", "demand_nm_per_kg", "ratio", "calibration", "ratio_sim")


class SameExperimentError(ValueError):
    """The two result sets are not the same experiment (the message names what differs)."""


def motion_kind(motion: str) -> str:
    """A motion's name without its folder and suffix: what two models' clips of one motion share."""
    return Path(str(motion)).stem


def _describe(values) -> str:
    return ", ".join(sorted(map(str, values))) or "none"


def check_same_experiment(a: dict[str, Any], b: dict[str, Any], names: tuple[str, str] = ("first", "second")) -> None:
    """Raise SameExperimentError unless `a` and `b` (each {"model", "experiments": {(motion kind, target,
    side)}, "levels": [...]}) are the same experiment on two different models; the message names every
    difference."""
    why = []
    if str(a["model"]) == str(b["model"]):
        why.append(f"both are on model {a['model']!r} (compare two different characters)")
    ka = {m for m, _t, _s in a["experiments"]}
    kb = {m for m, _t, _s in b["experiments"]}
    if ka != kb:
        why.append(f"motions differ ({names[0]}: {_describe(ka)}; {names[1]}: {_describe(kb)})")
    ta = {(t, s) for _m, t, s in a["experiments"]}
    tb = {(t, s) for _m, t, s in b["experiments"]}
    if ta != tb:
        fmt = lambda ts: _describe(f"{t} ({s})" for t, s in ts)  # noqa: E731
        why.append(f"weakened targets differ (only in {names[0]}: {fmt(ta - tb)}; only in {names[1]}: {fmt(tb - ta)})")
    la = sorted({round(float(x), 6) for x in a["levels"]}, reverse=True)
    lb = sorted({round(float(x), 6) for x in b["levels"]}, reverse=True)
    if la != lb:
        why.append(f"levels differ ({names[0]}: {', '.join(f'{x:g}' for x in la)}; "
                   f"{names[1]}: {', '.join(f'{x:g}' for x in lb)})")
    if why:
        raise SameExperimentError("not the same experiment: " + "; ".join(why))


# ------------------------------------------------------------------------------------------ capacity ratio

def main_action(character, target: str):
    """The named action (deficit.model.inspect.Action) a group mainly produces, or None (see module doc)."""
    import numpy as np

    from deficit.model.inspect import ACTIONS, PRIMARY_AXES, _rest

    if target in PRIMARY_AXES:
        dof, sign, _label = PRIMARY_AXES[target]
    else:
        try:
            right = character.resolve(target, "right")
        except KeyError:
            return None
        _layer, G, _st = _rest(character)
        names = list(character.muscle_names)
        cols = [names.index(m) for m in right if m in names]
        if not cols:
            return None
        summed = G[:, cols].sum(axis=1)
        k = int(np.argmax(np.abs(summed)))
        dof, sign = character.spec.dof_names[k], int(np.sign(summed[k]) or 1)
    for a in ACTIONS:
        if a.dof == dof and a.sign == sign:
            return a
    return None


@lru_cache(maxsize=8)
def _clip_peaks(model: str, motion: str) -> tuple[tuple[str, float], ...]:
    from deficit.experiments.inverse_dynamics import clip_demand, summarize
    from deficit.model import load_character

    character = load_character(model)
    return tuple(sorted(summarize(clip_demand(motion, character), character)["peak_joint_moment_nm_per_kg"].items()))


def capacity_ratio(model: str, motion: str, target: str, side: str = "both") -> dict[str, Any]:
    """The capacity ratio of `target` on `model` for `motion` (module docstring): {"action",
    "capacity_nm_per_kg" (calibration 1), "demand_nm_per_kg" (the clip's), "ratio", "calibration" (the
    muscle file's), "ratio_sim" (at it)}, with "note" and NaN where it cannot be computed (a target of
    several groups, a group without a named main action, a character without these joints). `side` does
    not enter: capacities are the right side's, demands the larger side's."""
    from deficit.model import load_character
    from deficit.model.inspect import _angles_for, joint_capacity_n_m

    nan = math.nan
    out: dict[str, Any] = {"action": "", "capacity_nm_per_kg": nan, "demand_nm_per_kg": nan, "ratio": nan,
                           "calibration": nan, "ratio_sim": nan}
    character = load_character(model)
    out["calibration"] = float(character.muscles.calibration)
    if "+" in str(target):
        return out | {"note": "several groups weakened together: no single main action"}
    action = main_action(character, target)
    if action is None:
        return out | {"note": f"{target}: no named main action (deficit.model.inspect.ACTIONS)"}
    out["action"] = action.name
    try:
        members = list(character.resolve(target, "right"))
        moment = joint_capacity_n_m(character, character.muscle_layer(), action.dof, action.sign,
                                    _angles_for(action, action.test_angle_deg), members=members, passive=False)
    except (KeyError, ValueError) as e:
        return out | {"note": f"{target}: capacity not computed ({e})"}
    cap = moment / float(character.muscles.calibration) / float(character.spec.mass_kg)
    demand = dict(_clip_peaks(model, motion)).get(action.name, nan)
    out.update(capacity_nm_per_kg=float(cap), demand_nm_per_kg=float(demand))
    if demand > 1e-9:
        out.update(ratio=cap / demand, ratio_sim=cap * out["calibration"] / demand)
    else:
        out["note"] = f"the motion asks no {action.name.replace('_', ' ')}"
    return out


# ------------------------------------------------------------------------------------------ the table

RatioFn = Callable[[str, str, str, str], dict]


def across_models_table(a: dict[str, Any], b: dict[str, Any], ratio_fn: RatioFn | None = capacity_ratio):
    """One row per (motion, target, side) of two result sets of the same experiment on two models.

    a, b: {"model", "name" (how the reader calls it), "survival" (False: no episodes, a --criterion capacity
    set), "tolerance" (the report's tolerance table: motion,
    target, side, tolerated_level, first_failing_level, and the capacity columns when present), "levels"}.
    Columns: motion (its kind), target, side; per model m in (a, b) with suffix _a / _b: model, tolerated,
    first_failing (survival), tolerated_capacity, first_failing_capacity (NaN without), action,
    capacity_nm_per_kg, demand_nm_per_kg, ratio, ratio_sim; then survival_agree, capacity_agree (None where
    a criterion is missing on either side), ratio_of_ratios (ratio_a / ratio_b).
    Raises SameExperimentError when they are not the same experiment."""
    import pandas as pd

    def summary(r):
        tol = r["tolerance"]
        return {"model": r["model"], "levels": r["levels"],
                "experiments": {(motion_kind(m), str(t), str(s)) for m, t, s in zip(tol["motion"], tol["target"], tol["side"])}}

    check_same_experiment(summary(a), summary(b), (a.get("name", "first"), b.get("name", "second")))
    levels = a["levels"]

    def by_key(r):
        return {(motion_kind(row["motion"]), str(row["target"]), str(row["side"])): row
                for _, row in r["tolerance"].iterrows()}

    ra, rb = by_key(a), by_key(b)
    has_cap = all("first_failing_level_capacity" in r["tolerance"].columns
                  and r["tolerance"]["tolerated_level_capacity"].notna().any() for r in (a, b))
    has_survival = bool(a.get("survival", True) and b.get("survival", True))  # a --criterion capacity set has none
    rows = []
    ratio_cache: dict = {}
    for key in sorted(ra):
        rec: dict[str, Any] = dict(zip(EXPERIMENT_KEY, key))
        for suffix, r, row in (("_a", a, ra[key]), ("_b", b, rb[key])):
            rec["model" + suffix] = str(r["model"])
            rec["tolerated" + suffix] = float(row.get("tolerated_level", math.nan)) if has_survival else math.nan
            rec["first_failing" + suffix] = float(row.get("first_failing_level", math.nan)) if has_survival else math.nan
            rec["tolerated_capacity" + suffix] = float(row.get("tolerated_level_capacity", math.nan)) if has_cap else math.nan
            rec["first_failing_capacity" + suffix] = (float(row.get("first_failing_level_capacity", math.nan))
                                                      if has_cap else math.nan)
            ck = (str(r["model"]), str(row["motion"]), key[1], key[2])
            if ratio_fn is None:
                ratio = {c: math.nan for c in RATIO_COLUMNS} | {"action": ""}
            else:
                if ck not in ratio_cache:
                    ratio_cache[ck] = ratio_fn(*ck)
                ratio = ratio_cache[ck]
            for c in RATIO_COLUMNS:
                rec[c + suffix] = ratio.get(c, math.nan if c != "action" else "")
            rec["note" + suffix] = ratio.get("note", "")
        rec["survival_agree"] = (within_one_step(rec["first_failing_a"], rec["first_failing_b"], levels)
                                 if has_survival else None)
        rec["capacity_agree"] = (within_one_step(rec["first_failing_capacity_a"], rec["first_failing_capacity_b"], levels)
                                 if has_cap else None)
        ra_, rb_ = float(rec["ratio_a"]), float(rec["ratio_b"])
        rec["ratio_of_ratios"] = ra_ / rb_ if rb_ > 0 and math.isfinite(ra_) else math.nan
        rows.append(rec)
    tab = pd.DataFrame(rows)
    for c in ("survival_agree", "capacity_agree"):
        tab[c] = tab[c].astype(object)
    return tab
