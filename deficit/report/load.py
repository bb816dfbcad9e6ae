"""Read a sweep's results directory (complete or still in progress) for the report.

The directory contract (written by `deficit sweep`):

    episodes.parquet / episodes.csv   one row per episode (see `EPISODE_COLUMNS`)
    traces/<episode_id>.parquet        time_s, phase, one float32 activation column per muscle
    tolerance.csv                      one row per (motion, target, side)
    manifest.json                      version, commit, config, hashes, seeds, times, groups
    parts/                             present while a sweep runs: episode rows written so far

Nothing here simulates; a report is derived from stored results only. Files that cannot be
read (a part being written, a truncated trace) are skipped and listed in `Results.warnings`, as
are parts that fail the sweep's checks against plan.json and their trace's sha256
(deficit.experiments.checks.part_problems; nothing is moved).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from deficit.experiments.checks import part_problems
from deficit.experiments.fatigue import split_reference

EPISODE_COLUMNS = [
    "episode_id", "motion", "target", "muscles", "side", "level", "seed",
    "survived_frames", "clip_frames", "survived", "achieved", "success", "fall_reason",
    "fall_time_s", "tracking_error_rad", "ee_deviation_m", "pelvis_deviation_m", "effort",
    "torque_shortfall", "wall_time_s", "sim_time_s",
]
KEY = ["motion", "target", "side"]  # one experiment: a motion with one weakened set on one side
BOOL_COLUMNS = ("survived", "achieved", "success")
LEVEL_DECIMALS = 6  # levels are compared after rounding: 0.6000000001 and 0.6 are one level


@dataclass
class Results:
    """Everything the report reads from one results directory."""

    root: Path
    episodes: pd.DataFrame
    manifest: dict
    tolerance_csv: pd.DataFrame | None
    in_progress: bool
    warnings: list[str] = field(default_factory=list)
    capacity: pd.DataFrame | None = None  # capacity.csv (the capacity criterion's rows), None if absent
    # a fatigue sweep's no-fatigue reference episodes (deficit.experiments.fatigue.split_reference): kept
    # out of `episodes` (every table and figure but the fatigue section reads the fatigued episodes)
    fatigue_reference: pd.DataFrame | None = None

    @property
    def motions(self) -> list[str]:
        return sorted(self.episodes["motion"].unique()) if len(self.episodes) else []

    @property
    def levels(self) -> list[float]:
        """All levels present, strongest first."""
        return sorted(self.episodes["level"].unique(), reverse=True) if len(self.episodes) else []

    def trace_path(self, episode_id: str) -> Path:
        return self.root / "traces" / f"{episode_id}.parquet"

    def load_trace(self, episode_id: str, columns: list[str] | None = None) -> pd.DataFrame | None:
        """The activation trace of one episode, or None if absent or unreadable.

        columns: muscles to read (time_s and phase are always read); missing ones are ignored.
        """
        path = self.trace_path(episode_id)
        if not path.is_file():
            return None
        try:
            if columns is None:
                trace = pd.read_parquet(path)
            else:
                import pyarrow.parquet as pq

                have = set(pq.read_schema(path).names)
                wanted = [c for c in ["time_s", "phase", *columns] if c in have]
                trace = pd.read_parquet(path, columns=list(dict.fromkeys(wanted)))
        except Exception as exc:  # a trace being written by a running sweep
            self.warnings.append(f"skipped unreadable trace {path.name}: {exc}")
            return None
        if "time_s" not in trace.columns:
            self.warnings.append(f"skipped trace {path.name}: no time_s column")
            return None
        return trace

    def expected_seeds(self) -> int | dict[str, int] | None:
        """Seeds per level the sweep was configured with: manifest 'seeds' (a list, a count, or
        motion -> list as `deficit sweep` writes it) or config 'seeds'."""
        for value in (self.manifest.get("seeds"), (self.manifest.get("config") or {}).get("seeds")):
            if isinstance(value, dict) and value:
                return {str(m): len(v) if isinstance(v, list) else int(v) for m, v in value.items()}
            if isinstance(value, list) and value:
                return len(value)
            if isinstance(value, int) and not isinstance(value, bool) and value > 0:
                return value
        return None

    def groups(self) -> dict[str, list[str]]:
        """Group -> muscles: from the manifest if it has them, else from single-target episodes."""
        # `deficit sweep` writes the names in "groups" and the membership in "groups_full"
        for key in ("groups", "groups_full"):
            groups = self.manifest.get(key)
            if isinstance(groups, dict) and groups:
                return {str(g): list(m) for g, m in groups.items()}
        inferred: dict[str, set[str]] = {}
        for target, muscles in zip(self.episodes["target"], self.episodes["muscles"]):
            if "+" in str(target):
                continue
            inferred.setdefault(str(target), set()).update(split_muscles(muscles))
        return {g: sorted(m) for g, m in sorted(inferred.items())}


def split_muscles(value) -> list[str]:
    """The ';'-joined muscles column as a list (empty for NaN / '')."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return []
    return [m for m in str(value).split(";") if m]


def _read_table(path: Path) -> pd.DataFrame:
    if path.suffix == ".parquet":
        return pd.read_parquet(path)
    if path.suffix == ".csv":
        return pd.read_csv(path)
    if path.suffix == ".json":
        data = json.loads(path.read_text())
        return pd.DataFrame(data if isinstance(data, list) else [data])
    raise ValueError(f"unknown table format: {path.name}")


def _is_temporary(path: Path) -> bool:
    name = path.name
    return name.startswith((".", "~")) or name.endswith((".tmp", ".partial", ".part"))


def _coerce_bool(series: pd.Series) -> pd.Series:
    if series.dtype == bool:
        return series
    mapping = {"true": True, "false": False, "1": True, "0": False, "1.0": True, "0.0": False}
    return series.map(lambda v: mapping.get(str(v).strip().lower(), False)).astype(bool)


def normalize_episodes(episodes: pd.DataFrame) -> pd.DataFrame:
    """Types the report relies on: bools, rounded float levels, int seeds and frames."""
    ep = episodes.copy()
    for col in ("motion", "target", "side", "muscles", "fall_reason"):
        if col not in ep.columns:
            ep[col] = ""
        ep[col] = ep[col].fillna("").astype(str)
    ep["episode_id"] = ep["episode_id"].astype(str)
    ep["level"] = pd.to_numeric(ep["level"], errors="coerce").round(LEVEL_DECIMALS)
    ep["seed"] = pd.to_numeric(ep["seed"], errors="coerce").fillna(-1).astype(int)
    for col in ("survived_frames", "clip_frames"):
        ep[col] = pd.to_numeric(ep.get(col, 0), errors="coerce").fillna(0).astype(int)
    for col in BOOL_COLUMNS:
        ep[col] = _coerce_bool(ep[col]) if col in ep.columns else False
    for col in EPISODE_COLUMNS:
        if col not in ep.columns:
            ep[col] = float("nan")
    ep = ep.dropna(subset=["level"])
    return ep.reset_index(drop=True)


def load_results(results_dir: str | Path) -> Results:
    """Read a results directory; works on a sweep still in progress (parts/ only).

    Raises FileNotFoundError if the directory holds no episode rows at all.
    """
    root = Path(results_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"results directory not found: {root}")
    warnings: list[str] = []
    frames: list[pd.DataFrame] = []

    for name in ("episodes.parquet", "episodes.csv"):
        path = root / name
        if path.is_file():
            try:
                frames.append(_read_table(path))
                break  # the csv is the same table; read it only if the parquet is unreadable
            except Exception as exc:
                warnings.append(f"could not read {name}: {exc}")

    parts_dir = root / "parts"
    n_parts = 0
    if parts_dir.is_dir():
        invalid = part_problems(root)  # the sweep's resume checks (plan.json, trace sha256); moves nothing
        for path in sorted(parts_dir.rglob("*")):
            if not path.is_file() or _is_temporary(path):
                continue
            if path.suffix not in (".parquet", ".csv", ".json"):
                continue
            if path.parent == parts_dir and path.name in invalid:
                warnings.append(f"skipped invalid part {path.relative_to(root)}: {invalid[path.name]}")
                continue
            try:
                table = _read_table(path)
            except Exception as exc:  # a part being written right now
                warnings.append(f"skipped unreadable part {path.relative_to(root)}: {exc}")
                continue
            if "episode_id" in table.columns and "level" in table.columns:
                frames.append(table)
                n_parts += 1

    capacity = None
    cap_path = root / "capacity.csv"
    if cap_path.is_file():
        try:
            capacity = pd.read_csv(cap_path, keep_default_na=False, na_values=["", "NaN", "nan"])
            for col in ("worst_action", "error", "target", "side", "motion"):
                if col in capacity.columns:
                    capacity[col] = capacity[col].astype(object).fillna("").astype(str)
            capacity["level"] = pd.to_numeric(capacity["level"], errors="coerce").round(LEVEL_DECIMALS)
        except Exception as exc:
            warnings.append(f"could not read capacity.csv: {exc}")
            capacity = None
    if not frames and capacity is not None:  # a --criterion capacity sweep: no episodes were run
        frames.append(pd.DataFrame(columns=EPISODE_COLUMNS))
    if not frames:
        raise FileNotFoundError(
            f"no episodes in {root}: expected episodes.parquet, episodes.csv or parts/"
        )
    episodes = pd.concat(frames, ignore_index=True)
    episodes = episodes.drop_duplicates(subset="episode_id", keep="last")
    episodes = normalize_episodes(episodes)
    if "fatigue_reference" in episodes.columns:
        episodes["fatigue_reference"] = _coerce_bool(episodes["fatigue_reference"])
    episodes, references = split_reference(episodes)
    episodes, references = episodes.reset_index(drop=True), references.reset_index(drop=True)

    manifest: dict = {}
    manifest_path = root / "manifest.json"
    if manifest_path.is_file():
        try:
            manifest = json.loads(manifest_path.read_text())
        except Exception as exc:
            warnings.append(f"could not read manifest.json: {exc}")

    tolerance = None
    tol_path = root / "tolerance.csv"
    if tol_path.is_file():
        try:
            tolerance = pd.read_csv(tol_path)
        except Exception as exc:
            warnings.append(f"could not read tolerance.csv: {exc}")

    # A finished sweep has merged its parts into episodes.parquet and removed them; its manifest
    # says complete (when it has that key).
    in_progress = (n_parts > 0 or not (root / "episodes.parquet").is_file()
                   or manifest.get("complete") is False)
    if capacity is not None and not len(episodes):
        in_progress = not bool(manifest.get("complete_capacity", True))
    return Results(root, episodes, manifest, tolerance, in_progress, warnings, capacity, references)
