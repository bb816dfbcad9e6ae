"""Writing a results directory: episodes as they finish, consolidation, the manifest, the lock.

    store_result(out, result, err, groups)   trace, then the part file (the commit mark)
    consolidate(out_dir)                     episodes.parquet/.csv, tolerance.csv, errors.json
    prepare_dir(out, plan, ...)              create or check the directory, write manifest/plan

The results are written by the sweep's process only (workers return results), under `dir_lock`,
each file atomically (fileio), so a killed worker or a killed sweep can never leave a
half-written file that looks complete. A directory whose manifest has another fingerprint is
refused (`check_dir`). File layout: deficit.experiments.layout.
"""
from __future__ import annotations

import contextlib
import os
import platform
from pathlib import Path
from typing import Any, Mapping, Sequence

from deficit import __version__
from deficit.experiments.checks import verified_rows
from deficit.experiments.errors import SweepError
from deficit.experiments.fatigue import FATIGUE_CSV, fatigue_table, is_reference, split_reference
from deficit.experiments.fileio import atomic_write_csv, atomic_write_json, atomic_write_parquet, read_json, write_traces
from deficit.experiments.layout import (
    ERRORS,
    ERRORS_HISTORY,
    LOCK,
    MANIFEST,
    PARTS_DIR,
    PLAN,
    TRACES_DIR,
    load_plan,
)
from deficit.experiments.plan import SweepPlan
from deficit.experiments.provenance import changed_files, files_hashes, git_commit, library_versions, utc_now
from deficit.experiments.tolerance import (
    DEFAULT_TOLERATE_RATE, capacity_tolerance_table, is_error_reason, tolerance_table, with_capacity,
)
from deficit.sim.records import RESULT_SCHEMA_VERSION, EpisodeConfig, EpisodeResult, result_to_row, rows_to_frame

def store_result(out: Path, result: EpisodeResult, err: str, groups: Sequence[str]) -> dict[str, Any]:
    eid = result.episode_id
    result.trace_sha256 = ""
    if result.traces is not None:
        result.trace_sha256 = write_traces(out / TRACES_DIR / f"{eid}.parquet", result.traces, eid)
    rec = result_to_row(result, groups)
    rec.update({"_schema": RESULT_SCHEMA_VERSION, "_error": err, "_finished": utc_now(),
                "_cpu_time_s": float(result.cpu_time_s)})
    # The part file is the commit mark: written last, atomically.
    atomic_write_json(out / PARTS_DIR / f"{eid}.json", rec)
    return rec


def consolidate(out_dir: str | os.PathLike, *, finalize: bool = False):
    """Rebuild episodes.parquet, episodes.csv, tolerance.csv and errors.json from the finished
    episodes, each file atomically.

    Works on a sweep in progress (only finished episodes appear; tolerance.csv says which rows
    are complete). With `finalize` and every planned episode finished, the parts/ files are
    removed afterwards (episodes.parquet then holds them all). Returns (episodes, tolerance)
    DataFrames."""
    out = Path(out_dir)
    plan = load_plan(out)
    configs = [EpisodeConfig.from_dict(c) for c in plan["configs"]]
    rows, _ = verified_rows(out, configs)  # stored rows that fail the resume checks are left out
    return write_tables(out, configs, plan["groups"], rows, finalize=finalize)


def write_tables(out: Path, configs: Sequence[EpisodeConfig], groups: Sequence[str],
                  rows_by_id: Mapping[str, dict], *, finalize: bool = False,
                  tolerate_rate: float = DEFAULT_TOLERATE_RATE, reserve_tolerance: float | None = None,
                  capacity_contacts: str | None = None, capacity_source: str | None = None):
    """episodes.parquet/.csv, tolerance.csv, errors.json, (when out/capacity/ holds capacity
    results of this plan) capacity.csv, with the capacity columns in tolerance.csv and the
    episodes' reserve_* columns, and (when episodes carry a time to failure) fatigue.csv.
    Returns (episodes, tolerance)."""
    from deficit.experiments.capacity import CAPACITY_CSV, DEFAULT_RESERVE_TOLERANCE, load_capacity

    ids = [c.episode_id() for c in configs]
    rows = [rows_by_id[i] for i in ids if i in rows_by_id]
    df = rows_to_frame(rows, groups)
    # Episodes that failed before loading their clip have clip_frames 0: take their motion's.
    if len(df):
        good = df[df["clip_frames"] > 0].groupby("motion")["clip_frames"].max()
        fill = (df["clip_frames"] == 0) & df["motion"].isin(good.index)
        df.loc[fill, "clip_frames"] = df.loc[fill, "motion"].map(good).astype("int64")
    # a fatigue sweep's no-fatigue references are in episodes.* and fatigue.csv, not in the tolerance rows
    tol = tolerance_table(split_reference(df)[0], [c for c in configs if not is_reference(c)], tolerate_rate)
    if reserve_tolerance is None or capacity_contacts is None or capacity_source is None:  # the sweep's own settings (a reader's consolidate())
        m = read_json(out / MANIFEST)
        mc = ((m or {}).get("config") or {}) if isinstance(m, dict) else {}
        if reserve_tolerance is None and mc.get("reserve_tolerance") is not None:
            reserve_tolerance = float(mc["reserve_tolerance"])
        if capacity_contacts is None:
            capacity_contacts = mc.get("capacity_contacts")
        if capacity_source is None:
            capacity_source = mc.get("capacity_source")
    cap = load_capacity(out, configs, capacity_contacts or "redistribute", capacity_source or "episode")
    if cap is not None:
        rt = DEFAULT_RESERVE_TOLERANCE if reserve_tolerance is None else reserve_tolerance
        tol = with_capacity(tol, capacity_tolerance_table(cap, rt))
        _fill_episode_reserves(df, cap)
        atomic_write_csv(out / CAPACITY_CSV, cap)
    fat = fatigue_table(df)
    if len(fat):  # episodes with a time to failure (3CC-r on): fatigue.csv
        atomic_write_csv(out / FATIGUE_CSV, fat)
    errors = {r["episode_id"]: r.get("_error", "") for r in rows if r.get("_error")}
    atomic_write_json(out / ERRORS, errors)
    atomic_write_parquet(out / "episodes.parquet", df)
    atomic_write_csv(out / "episodes.csv", df)
    atomic_write_csv(out / "tolerance.csv", tol)
    if finalize and len(rows) == len(ids) and not any(is_error_reason(r.get("fall_reason")) for r in rows):
        for i in ids:  # every planned episode has an outcome, all in episodes.parquet now
            (out / PARTS_DIR / f"{i}.json").unlink(missing_ok=True)
    return df, tol


def _fill_episode_reserves(df, cap) -> None:
    """The episodes' reserve_rms / reserve_peak / reserve_worst_action from the capacity rows of
    their (motion, target, side, level) (in place; deterministic, so every seed gets its level's)."""
    if not len(df):
        return
    key = lambda m, t, s, L: (str(m), str(t), str(s), round(float(L), 6))  # noqa: E731
    by = {key(r.motion, r.target, r.side, r.level): r for r in cap.itertuples(index=False)}
    hits = [by.get(key(m, t, s, L)) for m, t, s, L in zip(df["motion"], df["target"], df["side"], df["level"])]
    df["reserve_rms"] = [float(h.reserve_rms) if h is not None else float("nan") for h in hits]
    df["reserve_peak"] = [float(h.reserve_peak) if h is not None else float("nan") for h in hits]
    df["reserve_worst_action"] = [str(h.worst_action) if h is not None else "" for h in hits]


@contextlib.contextmanager
def dir_lock(out: Path):
    import fcntl

    out.mkdir(parents=True, exist_ok=True)
    fd = os.open(out / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise SweepError(f"{out}: another sweep is writing to this directory") from None
        yield
    finally:
        os.close(fd)


def check_output_dir(out: Path) -> None:
    """Raise SweepError (naming the path) unless `out` can hold a sweep's results: it or its
    nearest existing parent must be a writable directory (probed by creating and removing a
    temporary file: permission bits say nothing when run as root). Creates nothing that stays."""
    import tempfile

    anc = out
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if not anc.is_dir():
        what = "is a file" if anc == out else f"is under {anc}, which is a file"
        raise SweepError(f"--out {out}: {what}, not a directory; nothing was written")
    probe_dirs = [anc] + [anc / d for d in (PARTS_DIR, TRACES_DIR) if anc == out and (anc / d).is_dir()]
    for d in probe_dirs:
        try:
            fd, tmp = tempfile.mkstemp(prefix=".write-probe.", suffix=".tmp", dir=d)
            os.close(fd)
            os.unlink(tmp)
        except OSError as e:
            raise SweepError(f"--out {out}: cannot write in {d} ({e.strerror or e}); nothing was written") from None


def check_dir(out: Path, plan: SweepPlan, files: Mapping[str, Mapping[str, str]] | None = None) -> dict[str, Any] | None:
    """Raise SweepError unless `out` is new, empty, or holds this very sweep (same
    fingerprint); returns its manifest if it has one. Touches nothing. `files` (the current
    sha256 of the model files, clips and policies) lets a refusal say which file changed."""
    manifest_path = out / MANIFEST
    if manifest_path.exists():
        manifest = read_json(manifest_path)
        if not isinstance(manifest, dict) or "fingerprint" not in manifest:
            raise SweepError(f"{out}: {MANIFEST} is unreadable; refusing to write here")
        if manifest["fingerprint"] != plan.fingerprint:
            changed = changed_files(manifest, files)
            why = f" (changed since: {', '.join(changed)}; episodes are identified by file content)" if changed else ""
            raise SweepError(
                f"{out} holds the results of a different sweep (fingerprint {manifest['fingerprint'][:12]}, "
                f"this sweep {plan.fingerprint[:12]}){why}; nothing was written. Use another --out."
            )
        return manifest
    if out.exists() and not out.is_dir():
        raise SweepError(f"{out} is a file, not a results directory")
    entries = [p.name for p in out.iterdir() if p.name != LOCK] if out.exists() else []
    if entries:
        raise SweepError(
            f"{out} is not empty and holds no sweep manifest ({', '.join(sorted(entries)[:5])}); "
            "refusing to write there. Use an empty or new --out."
        )
    return None


def prepare_dir(out: Path, plan: SweepPlan, character, run_info: dict[str, Any],
                 files: Mapping[str, Mapping[str, str]] | None = None) -> dict[str, Any]:
    """Create or check the results directory; returns the manifest (already on disk)."""
    manifest_path = out / MANIFEST
    files = dict(files) if files is not None else files_hashes(plan, character)
    manifest = check_dir(out, plan, files)
    if manifest is not None:
        warnings = []
        for kind, now in files.items():
            # by content: a clip or policy identified by its sha256 may have moved since
            if sorted(manifest.get("files", {}).get(kind, {}).values()) != sorted(now.values()):
                changed = changed_files(manifest, {kind: now})
                warnings.append(f"{kind} files changed since the first run of this sweep"
                                + (f": {', '.join(changed)}" if changed else ""))
        run_info["warnings"] = warnings
        if manifest.get("config") != plan.experiment:  # same episodes, data moved: record where it is now
            run_info["previous_config"] = manifest.get("config")
            manifest["config"] = plan.experiment
        if manifest.get("files") != files:
            run_info["files"] = files  # the first run's stay in manifest["files"]
        manifest.setdefault("runs", []).append(run_info)
        manifest["complete"] = False
    else:
        manifest = {
            "kind": "deficit.sweep",
            "schema": RESULT_SCHEMA_VERSION,
            "deficit_version": __version__,
            **git_commit(),
            "fingerprint": plan.fingerprint,
            "config": plan.experiment,
            "episodes": len(plan.configs),
            "seeds": plan.seeds,
            "levels": sorted({c.level for c in plan.configs}, reverse=True),
            "groups": plan.groups_full,  # group -> muscle names (both sides), in the character's order
            "muscle_names": plan.muscle_names,
            "files": files,
            "libraries": library_versions(),
            "platform": platform.platform(),
            "start_time": run_info["start_time"],
            "end_time": None,
            "complete": False,
            "runs": [run_info],
        }
    atomic_write_json(manifest_path, manifest)
    # Rewritten on every run (same content for the same fingerprint): a run killed between the
    # two writes leaves a directory that the next run completes.
    atomic_write_json(
        out / PLAN,
        {"fingerprint": plan.fingerprint, "groups": plan.groups, "configs": [c.to_dict() for c in plan.configs]},
    )
    return manifest


def record_error_history(out: Path, retry: Mapping[str, Mapping[str, Any]]) -> None:
    """Append the error:* results about to be run again to errors_history.json (kept for good)."""
    hist = read_json(out / ERRORS_HISTORY)
    hist = hist if isinstance(hist, list) else []
    now = utc_now()
    for eid, r in retry.items():
        hist.append({"episode_id": eid, "fall_reason": r.get("fall_reason"), "error": r.get("_error", ""),
                     "finished": r.get("_finished"), "retried": now})
    atomic_write_json(out / ERRORS_HISTORY, hist)
