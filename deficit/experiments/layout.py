"""A results directory: what it holds, and reading what is stored in it.

    manifest.json            versions, git commit, resolved config, file hashes, runs
    plan.json                every planned EpisodeConfig (what "complete" means)
    parts/<episode_id>.json  one finished episode's row, written atomically when it finishes
    traces/<episode_id>.parquet
    episodes.parquet, episodes.csv, tolerance.csv   consolidated from parts/, atomically
    errors.json, errors_history.json   tracebacks of error:* episodes (now / retried since)
    rejected/                stored episodes that failed the resume checks, set aside with a reason

Readers here take the files as they are; `checks.verified_rows` tells which stored rows can be
trusted (they agree with plan.json and their trace's sha256), `store` writes.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Iterable

from deficit.experiments.errors import SweepError
from deficit.experiments.fileio import read_json

MANIFEST = "manifest.json"
PLAN = "plan.json"
PARTS_DIR = "parts"
TRACES_DIR = "traces"
LOCK = ".lock"
ERRORS = "errors.json"  # episode_id -> traceback of episodes recorded as error:* / diverged
ERRORS_HISTORY = "errors_history.json"  # earlier error:* outcomes of episodes run again since
REJECTED_DIR = "rejected"  # stored episodes that failed the resume checks, set aside with a reason


def completed_parts(out_dir: str | os.PathLike, ids: Iterable[str] | None = None) -> dict[str, dict]:
    """episode_id -> row, for every complete part file (of `ids`, if given).

    A part file is one flat JSON row (the episodes.parquet columns) plus "_"-prefixed
    bookkeeping keys (_error, _finished, _schema)."""
    parts = Path(out_dir) / PARTS_DIR
    want = set(ids) if ids is not None else None
    out = {}
    if not parts.is_dir():
        return out
    for p in parts.iterdir():
        if p.name.startswith(".") or p.suffix != ".json":
            continue
        eid = p.stem
        if want is not None and eid not in want:
            continue
        rec = read_json(p)
        if isinstance(rec, dict) and rec.get("episode_id") == eid and "level" in rec:
            out[eid] = rec
    return out


def consolidated_rows(out: Path) -> dict[str, dict]:
    """episode_id -> row of an existing episodes.parquet (parts are removed once a sweep is
    complete, so the consolidated table also counts as finished episodes)."""
    path = out / "episodes.parquet"
    if not path.is_file():
        return {}
    import pandas as pd

    try:
        df = pd.read_parquet(path)
    except Exception:
        return {}
    errors = read_json(out / ERRORS) or {}
    rows = {}
    for r in df.to_dict("records"):
        r["_error"] = errors.get(r["episode_id"], "")
        rows[str(r["episode_id"])] = r
    return rows


def finished_rows(out_dir: str | os.PathLike, ids: Iterable[str] | None = None) -> dict[str, dict]:
    out = Path(out_dir)
    rows = consolidated_rows(out)
    if ids is not None:
        want = set(ids)
        rows = {k: v for k, v in rows.items() if k in want}
    rows.update(completed_parts(out, ids))
    return rows


def load_plan(out_dir: Path) -> dict[str, Any]:
    plan = read_json(out_dir / PLAN)
    if not isinstance(plan, dict):
        raise SweepError(f"{out_dir}: no readable {PLAN}; is this a sweep results directory?")
    return plan


def load_episodes(out_dir: str | os.PathLike):
    """episodes.parquet of a results directory as a DataFrame."""
    import pandas as pd

    return pd.read_parquet(Path(out_dir) / "episodes.parquet")
