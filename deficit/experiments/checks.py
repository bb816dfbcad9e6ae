"""Checks of stored episodes: can a stored row stand for the planned episode?

A row must be the planned episode (plan.json), hold possible values, and its trace must be the
file written with it (the sha256 recorded in the row). The sweep runs these checks on resume
(`verified_rows(..., set_aside=True)`: rejected files are moved to rejected/, never deleted, and
the episodes run again); readers such as the report run them without moving anything.
"""
from __future__ import annotations

import datetime as _dt
import math
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

from deficit.experiments.fileio import atomic_write_json, read_json
from deficit.experiments.layout import PARTS_DIR, PLAN, REJECTED_DIR, TRACES_DIR, completed_parts, consolidated_rows
from deficit.experiments.provenance import sha256_file, utc_now
from deficit.experiments.tolerance import is_error_reason
from deficit.sim.records import ACT_MEAN_PREFIX, ACT_PEAK_PREFIX, MUSCLE_SEPARATOR, REASON_DIVERGED, EpisodeConfig

_NONNEG_MEASURES = ("tracking_error_rad", "ee_deviation_m", "pelvis_deviation_m", "effort", "torque_shortfall",
                    "wall_time_s", "fall_time_s")


def _is_int(v) -> bool:
    import numbers

    return isinstance(v, numbers.Integral) and not isinstance(v, bool) and type(v).__name__ != "bool_"


def _is_bool(v) -> bool:
    return isinstance(v, bool) or type(v).__name__ == "bool_"


def _number(v) -> float | None:
    """v as a float if it is a number (NaN included), else None."""
    import numbers

    if v is None:
        return math.nan  # NaN measures may come back as None (parquet nulls)
    if isinstance(v, bool) or type(v).__name__ == "bool_" or not isinstance(v, numbers.Real):
        return None
    return float(v)


def row_problem(rec: Mapping[str, Any], cfg: EpisodeConfig, trace_path: Path | None,
                traces_expected: bool = True) -> str | None:
    """Why a stored row cannot be the planned episode `cfg` (None: it can).

    Identity: episode_id, target, side, level, seed and the weakened muscles must be the plan's
    (the motion too, unless the plan identifies its clip by content: then the data may have
    moved). Values: integer frame counts with 0 <= survived_frames <= clip_frames, booleans,
    non-negative finite-or-NaN measures, activations in [0, 1]; an error row cannot be a success.
    Trace: when the row records `trace_sha256`, the trace file must exist with that sha256; rows
    written before the hash was recorded need a readable trace unless they have no outcome."""
    eid = cfg.episode_id()
    if rec.get("episode_id") != eid:
        return f"episode_id {rec.get('episode_id')!r} is not {eid}"
    for k in ("target", "side"):
        if str(rec.get(k)) != str(getattr(cfg, k)):
            return f"{k} {rec.get(k)!r} is not the plan's {getattr(cfg, k)!r}"
    if str(rec.get("motion")) != cfg.motion and "motion" not in cfg.identity:
        return f"motion {rec.get('motion')!r} is not the plan's {cfg.motion!r}"
    level = _number(rec.get("level"))
    if level is None or level != float(cfg.level):
        return f"level {rec.get('level')!r} is not the plan's {cfg.level!r}"
    if not _is_int(rec.get("seed")) or int(rec["seed"]) != int(cfg.seed):
        return f"seed {rec.get('seed')!r} is not the plan's {cfg.seed!r}"
    if str(rec.get("muscles")) != MUSCLE_SEPARATOR.join(cfg.muscles):
        return "weakened muscles are not the plan's"
    sf, cf = rec.get("survived_frames"), rec.get("clip_frames")
    if not (_is_int(sf) and _is_int(cf)) or not (0 <= int(cf) and 0 <= int(sf) <= max(int(cf), 0)):
        return f"survived_frames {sf!r} / clip_frames {cf!r}: expected integers with 0 <= survived <= clip"
    for k in ("survived", "achieved", "success"):
        if not _is_bool(rec.get(k)):
            return f"{k} {rec.get(k)!r} is not a boolean"
    reason = rec.get("fall_reason")
    if not isinstance(reason, str):
        return f"fall_reason {reason!r} is not a string"
    if (is_error_reason(reason) or reason == REASON_DIVERGED) and bool(rec.get("success")):
        return f"success with fall_reason {reason!r}"
    for k in _NONNEG_MEASURES + ("sim_time_s",):
        v = _number(rec.get(k))
        if v is None or v < 0 or math.isinf(v) or (k == "sim_time_s" and math.isnan(v)):
            return f"{k} {rec.get(k)!r}: expected a number >= 0" + ("" if k == "sim_time_s" else " or NaN")
    for k, v in rec.items():
        if isinstance(k, str) and k.startswith((ACT_MEAN_PREFIX, ACT_PEAK_PREFIX)):
            x = _number(v)
            if x is None or not (math.isnan(x) or -1e-6 <= x <= 1.0 + 1e-6):
                return f"{k} {v!r}: expected an activation in [0, 1] or NaN"
    if trace_path is None:
        return None
    sha = rec.get("trace_sha256")
    if isinstance(sha, str) and sha:
        if not trace_path.is_file():
            return f"its trace {trace_path.name} is missing"
        try:
            if sha256_file(trace_path) != sha:
                return f"its trace {trace_path.name} is not the file written with it (sha256 differs)"
        except OSError as e:
            return f"its trace {trace_path.name} cannot be read ({e.strerror or e})"
        return None
    if "trace_sha256" in rec and sha == "":
        return None  # written without a trace (traces off, or the episode ended before one)
    # written before trace hashes were recorded: the trace must at least be a whole parquet file
    if trace_path.is_file():
        try:
            import pyarrow.parquet as pq

            pq.read_metadata(trace_path)
        except Exception as e:  # noqa: BLE001
            return f"its trace {trace_path.name} is unreadable ({type(e).__name__})"
    elif traces_expected and not is_error_reason(reason) and reason != REASON_DIVERGED:
        return f"its trace {trace_path.name} is missing"
    return None


def _set_aside(out: Path, eid: str, reason: str, rec: Mapping[str, Any] | None, part: Path | None,
               move_trace: bool = True) -> dict[str, Any]:
    """Set a rejected episode aside in rejected/: its part file is moved there (a consolidated
    row is written there as JSON), with `move_trace` its trace too (not when another stored row of
    the episode is valid: the trace is that row's), and the reason is appended to
    rejected/rejected.json. Nothing is deleted."""
    rej = out / REJECTED_DIR
    rej.mkdir(exist_ok=True)
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%S%fZ")
    files = []
    dest = rej / f"{eid}.{stamp}.json"
    if part is not None and part.is_file():
        os.replace(part, dest)
    else:
        atomic_write_json(dest, dict(rec or {}))
    files.append(dest.name)
    trace = out / TRACES_DIR / f"{eid}.parquet"
    if move_trace and trace.is_file():
        tdest = rej / f"{eid}.{stamp}.parquet"
        os.replace(trace, tdest)
        files.append(tdest.name)
    entry = {"episode_id": eid, "reason": reason, "time": utc_now(),
             "from": "parts" if part is not None else "episodes.parquet", "files": files}
    index = read_json(rej / "rejected.json")
    index = index if isinstance(index, list) else []
    index.append(entry)
    atomic_write_json(rej / "rejected.json", index)
    return entry


def _unusable_part(p: Path, readable: bool, by_id: Mapping[str, EpisodeConfig]) -> str | None:
    """Why part file `p` holds no row of a planned episode at all (None: it claims to hold one)."""
    if not readable:
        rec = read_json(p)
        inner = rec.get("episode_id") if isinstance(rec, dict) else None
        return (f"its episode_id {inner!r} is not its file name" if inner is not None and inner != p.stem
                else "the part file is not a readable episode row")
    if p.stem not in by_id:
        return "not an episode of this sweep's plan.json"
    return None


def verified_rows(out: Path, configs: Sequence[EpisodeConfig], *, traces_expected: bool = True,
                  set_aside: bool = False) -> tuple[dict[str, dict], list[tuple[str, str]]]:
    """(episode_id -> stored row that passes `row_problem`, [(episode_id or file, reason)] of the
    rest). A valid part wins over the consolidated row; an invalid part falls back to a valid
    consolidated row. Part files of episodes not in the plan are rejected too. With `set_aside`
    (the sweep, under its lock) the rejected files are moved to rejected/; without (a reader), they
    are only left out. Rows of planned episodes get the plan's motion string (a clip identified by
    content may have moved since)."""
    by_id = {c.episode_id(): c for c in configs}
    parts = completed_parts(out)
    consolidated = consolidated_rows(out)
    good: dict[str, dict] = {}
    rejected: list[tuple[str, str]] = []
    parts_dir = out / PARTS_DIR
    unreadable: set[str] = set()
    if parts_dir.is_dir():
        for p in sorted(parts_dir.iterdir()):
            if p.suffix != ".json" or p.name.startswith("."):
                continue
            why = _unusable_part(p, p.stem in parts, by_id)
            if why is None:
                continue
            rejected.append((p.stem, why))
            unreadable.add(p.stem)
            if set_aside:  # a planned episode's trace is judged with its other stored row, below
                _set_aside(out, p.stem, why, None, p, move_trace=p.stem not in by_id)
    pdir = out / PARTS_DIR
    for eid, cfg in by_id.items():
        trace = out / TRACES_DIR / f"{eid}.parquet"
        bad = []
        for rec, part in ((parts.get(eid), pdir / f"{eid}.json"), (consolidated.get(eid), None)):
            if rec is None:
                continue
            why = row_problem(rec, cfg, trace, traces_expected)
            if why is None:
                rec = dict(rec)
                rec["motion"] = cfg.motion
                if "trace_sha256" not in rec:  # stored before trace hashes: record the trace's now
                    rec["trace_sha256"] = sha256_file(trace) if trace.is_file() else ""
                good[eid] = rec
                break
            bad.append((why, rec, part))
        for i, (why, rec, part) in enumerate(bad):
            rejected.append((eid, why))
            if set_aside:  # the trace goes with the last stored row when none is valid (no stale trace left)
                _set_aside(out, eid, why, rec, part, move_trace=eid not in good and i == len(bad) - 1)
        if set_aside and not bad and eid not in good and eid in unreadable and trace.is_file():
            _set_aside(out, eid, "the trace of the unreadable part above", {}, None)
    return good, rejected


def part_problems(out_dir: str | os.PathLike) -> dict[str, str]:
    """Part file name -> why it cannot stand for a planned episode, for a reader (the report):
    the resume checks (plan.json identity, possible values, the trace's sha256) without moving
    anything. {} when the directory has no readable plan.json (nothing to check against)."""
    out = Path(out_dir)
    plan = read_json(out / PLAN)
    try:
        by_id = {c.episode_id(): c for c in (EpisodeConfig.from_dict(d) for d in plan["configs"])}
    except (TypeError, KeyError, ValueError):
        return {}
    parts_dir = out / PARTS_DIR
    readable = completed_parts(out)
    problems: dict[str, str] = {}
    for p in sorted(parts_dir.iterdir()) if parts_dir.is_dir() else []:
        if p.suffix != ".json" or p.name.startswith("."):
            continue
        why = _unusable_part(p, p.stem in readable, by_id)
        if why is None:
            why = row_problem(readable[p.stem], by_id[p.stem], out / TRACES_DIR / f"{p.stem}.parquet")
        if why is not None:
            problems[p.name] = why
    return problems
