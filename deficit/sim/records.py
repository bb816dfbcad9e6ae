"""Episode data types and the result schema.

`EpisodeConfig` is everything one episode needs; `deficit.sim.episode.run_episode(config)` returns an
`EpisodeResult`. The sweep turns each result into one row of `episodes.parquet`/`episodes.csv`
(`result_to_row`) and one `traces/<episode_id>.parquet` file (deficit.experiments.fileio, which
also writes every file crash-safely); the tolerance rule is deficit.experiments.tolerance.

Result schema — Version History
    1  first version: the columns in `EPISODE_COLUMNS` plus `act_mean__<group>` and
       `act_peak__<group>` for every muscle group of the character; traces with `time_s`,
       `phase` and one float32 activation column per muscle.
       Later additions within version 1 (older files lack them and stay readable):
       `trace_sha256` (sha256 of the episode's trace file; '' when it has none), and
       `EpisodeConfig.identity` (content hashes that replace path strings in the episode id),
       `reserve_rms`, `reserve_peak`, `reserve_worst_action` (the capacity criterion of the
       episode's target and level, deficit.experiments.capacity; filled when the sweep
       consolidates, NaN / '' without a capacity result);
       `time_to_failure_s`, `ttf_censored`, `fatigue_first_group`, `fatigue_first_s`,
       `fatigue_most_group`, `fatigue_most_mf` (fatigue to failure, deficit.sim.fatigue: set by
       episodes with 3CC-r on, NaN / False / '' otherwise and in older files);
       `fatigue_reference` (True for the no-fatigue reference episode a fatigue sweep runs beside
       each fatigued one, deficit.experiments.fatigue; from the episode option of that name; False
       otherwise and in older files).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

RESULT_SCHEMA_VERSION = 1


SIDES = ("left", "right", "both")

# Per-episode columns, in file order; the per-group activation columns follow them.
EPISODE_COLUMNS: tuple[str, ...] = (
    "episode_id",
    "motion",
    "target",
    "muscles",
    "side",
    "level",
    "seed",
    "survived_frames",
    "clip_frames",
    "survived",
    "achieved",
    "success",
    "fall_reason",
    "fall_time_s",
    "tracking_error_rad",
    "ee_deviation_m",
    "pelvis_deviation_m",
    "effort",
    "torque_shortfall",
    "wall_time_s",
    "sim_time_s",
    "trace_sha256",
    "reserve_rms",
    "reserve_peak",
    "reserve_worst_action",
    "time_to_failure_s",
    "ttf_censored",
    "fatigue_first_group",
    "fatigue_first_s",
    "fatigue_most_group",
    "fatigue_most_mf",
    "fatigue_reference",
)
CAPACITY_EPISODE_COLUMNS = ("reserve_rms", "reserve_peak", "reserve_worst_action")  # later additions within v1
FATIGUE_EPISODE_COLUMNS = ("time_to_failure_s", "ttf_censored", "fatigue_first_group", "fatigue_first_s",
                           "fatigue_most_group", "fatigue_most_mf", "fatigue_reference")  # later additions within v1
INT_COLUMNS = ("seed", "survived_frames", "clip_frames")
BOOL_COLUMNS = ("survived", "achieved", "success", "ttf_censored", "fatigue_reference")
STR_COLUMNS = ("episode_id", "motion", "target", "muscles", "side", "fall_reason", "trace_sha256",
               "reserve_worst_action", "fatigue_first_group", "fatigue_most_group")
ACT_MEAN_PREFIX = "act_mean__"
ACT_PEAK_PREFIX = "act_peak__"
MUSCLE_SEPARATOR = ";"  # in the `muscles` column
TOGETHER_SEPARATOR = "+"  # in the `target` label of muscles weakened together

# Fall reasons the sweep itself assigns (the simulation assigns the others).
REASON_DIVERGED = "diverged"
REASON_ERROR_PREFIX = "error:"  # no outcome: see deficit.experiments.tolerance.is_error_reason


# --------------------------------------------------------------------------------------------
# Episode configuration


# EpisodeConfig fields that name what was weakened and how, not what is simulated (the strength
# dict carries the scales): `EpisodeConfig.physics_id` leaves them out
LABEL_FIELDS = ("target", "side", "level")


@dataclass
class EpisodeConfig:
    """Everything one episode needs; its `episode_id()` names its result files.

    model              character name for `deficit.model.load_character`
    motion             built-in clip name ("walk", "balance", "jumping_jack") or a clip path
    policy             checkpoint path, or None for the motion's default policy
    strength           muscle name -> force scale in [0, 1] (scales f0); muscles not listed are
                       at full strength. The sweep fills it with the weakened muscles at `level`.
    target             label of what is weakened (group/muscle name; "a+b" for several at once)
    side               "left" | "right" | "both": which side(s) of the target are weakened
    level              strength scale of the weakened muscles, in [0, 1]
    seed               seeds the episode's random initial perturbation (SeedSequence/PCG64)
    duration_s         simulated time, s; None = the clip's length + `hold_s` (walk: the
                       motion's default duration)
    hold_s             s of holding the last pose after a non-looping clip, when duration is None
    fall_height_m      a fall is the pelvis lower than this, m; None = the character's default
    success_frames     frames (at the clip's rate) to survive and achieve for success;
                       None = the whole episode
    ee_tolerance_m     "achieved" needs mean end-effector deviation relative to the pelvis <= this
    pelvis_tolerance_m "achieved" needs the pelvis within this distance of the reference
    keep_passive_force True: a deficit scales active force only (default scales f0, hence also
                       the passive force, as OpenSim and MASS do)
    options            further settings passed to the simulation (str -> JSON value); part of
                       the episode id
    identity           what identifies the files the episode reads, by content: field name ->
                       'sha256:<hex>' for a clip path ("motion"), a policy file ("policy") or an
                       imported model ("model"). In the episode id these replace the path
                       strings, so moving the data keeps the ids and editing a file changes them.
                       Empty (built-in names, no policy file): the id is the historical one. The
                       sweep fills it (deficit.experiments.plan.expand).
    """

    motion: str = "walk"
    model: str = "humanoid"
    policy: str | None = None
    strength: dict[str, float] = field(default_factory=dict)
    target: str = ""
    side: str = "both"
    level: float = 1.0
    seed: int = 0
    duration_s: float | None = None
    hold_s: float = 1.0
    fall_height_m: float | None = None
    success_frames: int | None = None
    ee_tolerance_m: float = 0.3
    pelvis_tolerance_m: float = 0.5
    keep_passive_force: bool = False
    options: dict[str, Any] = field(default_factory=dict)
    identity: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.side not in SIDES:
            raise ValueError(f"side: {self.side!r} is not one of {', '.join(SIDES)}")
        if not (0.0 <= float(self.level) <= 1.0):
            raise ValueError(f"level: {self.level} is outside [0, 1]")
        for name, s in self.strength.items():
            if not (0.0 <= float(s) <= 1.0) or math.isnan(float(s)):
                raise ValueError(f"strength[{name!r}]: {s} is outside [0, 1]")

    @property
    def muscles(self) -> list[str]:
        """The weakened muscles (the keys of `strength`, in the order given)."""
        return list(self.strength)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-compatible dict (the resolved config); `from_dict` inverts it."""
        d = dataclasses.asdict(self)
        d["level"] = float(self.level)
        d["seed"] = int(self.seed)
        d["strength"] = {str(k): float(v) for k, v in self.strength.items()}
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "EpisodeConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"EpisodeConfig: unknown fields {sorted(unknown)}")
        return cls(**{k: (dict(v) if isinstance(v, Mapping) else v) for k, v in d.items()})

    def identity_dict(self) -> dict[str, Any]:
        """What the episode id hashes: the resolved config with the `identity` content hashes in
        place of the fields they identify (and without an empty `identity`, as before it existed)."""
        d = self.to_dict()
        ident = d.pop("identity", None) or {}
        for k, v in ident.items():
            d[k] = str(v)
        return d

    def physics_id(self) -> str:
        """Hash (16 hex digits) of what the simulation reads: `identity_dict` without the fields that
        only label the episode (LABEL_FIELDS: target, side, level) and without strength entries of
        1.0 (full strength is no deficit: `Character.strength_vector` leaves unlisted muscles at 1).

        Episodes with the same physics_id give the same result but for their identity fields: every
        target's 100 % episodes of a seed are one simulation (a sweep runs it once and shares it:
        deficit.experiments.sharing)."""
        d = self.identity_dict()
        for k in LABEL_FIELDS:
            d.pop(k, None)
        d["strength"] = {k: v for k, v in d["strength"].items() if v != 1.0}
        return stable_hash(d)[:16]

    def episode_id(self) -> str:
        """Stable short hash (16 hex digits) of the resolved config (`identity_dict`).

        Key order of `strength`/`options` does not matter; every other field does, except the
        path strings that `identity` replaces by content hashes."""
        return stable_hash(self.identity_dict())[:16]


def canonical_json(obj: Any) -> str:
    """JSON with sorted keys and no whitespace: the input of every hash we store."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=True, default=str)


def stable_hash(obj: Any) -> str:
    return hashlib.sha256(canonical_json(obj).encode("utf-8")).hexdigest()


# --------------------------------------------------------------------------------------------
# Episode result


@dataclass
class EpisodeTraces:
    """Per-step recordings of one episode.

    time_s        (N,) float64, s since the episode start
    phase         (N,) float64 in [0, 1), the clip phase (gait phase for walk)
    activations   (N, M) float32 in [0, 1], columns in `muscle_names` order
    muscle_names  M names, exactly as in the character's muscle set
    """

    time_s: np.ndarray
    phase: np.ndarray
    activations: np.ndarray
    muscle_names: list[str]

    def __post_init__(self) -> None:
        self.time_s = np.asarray(self.time_s, dtype=np.float64).reshape(-1)
        self.phase = np.asarray(self.phase, dtype=np.float64).reshape(-1)
        self.activations = np.asarray(self.activations, dtype=np.float32)
        self.muscle_names = [str(m) for m in self.muscle_names]
        n = self.time_s.shape[0]
        if self.activations.ndim != 2 or self.activations.shape != (n, len(self.muscle_names)):
            raise ValueError(
                f"traces: activations shape {self.activations.shape} != (N={n}, M={len(self.muscle_names)})"
            )
        if self.phase.shape != (n,):
            raise ValueError(f"traces: phase shape {self.phase.shape} != ({n},)")
        if len(set(self.muscle_names)) != len(self.muscle_names):
            raise ValueError("traces: duplicate muscle names")

    def is_finite(self) -> bool:
        return bool(np.isfinite(self.activations).all() and np.isfinite(self.time_s).all())


@dataclass
class EpisodeResult:
    """The outcome of one episode: one row of episodes.parquet plus optional traces.

    Identity (copied from the config; `for_config` fills them):
        episode_id, motion, target, muscles (weakened, list), side, level, seed
    Outcome:
        survived_frames     frames survived, at the clip's frame rate
        clip_frames         frames of the episode at the clip's rate (the success requirement
                            when the config's success_frames is None)
        survived            no body other than the feet touched the ground and the pelvis stayed
                            above fall_height_m, to the end
        achieved            tracking stayed within tolerance (ee/pelvis), to the end
        success             survived and achieved to the end
        fall_reason         '' | 'body_contact:<body>' | 'pelvis_low' | 'tracking_lost' |
                            'diverged' | 'error:<ExceptionType>' | ...
        fall_time_s         simulated s of the first failure; NaN if none
    Measures (means over the simulated part of the episode):
        tracking_error_rad  mean joint-angle tracking error, rad
        ee_deviation_m      mean end-effector deviation relative to the pelvis, m
        pelvis_deviation_m  mean pelvis distance from the reference, m
        effort              sum over muscles and steps of a^2 dt, s
        torque_shortfall    RMS over steps of |tau_desired - tau_realized| / |tau_desired|, dimensionless
        wall_time_s         wall-clock s spent in the episode
        sim_time_s          simulated s
        group_activation    group -> {"mean": mean over time and the group's muscles (all
                            sides), "peak": max over time and those muscles}
    Fatigue to failure (episodes with 3CC-r on; rules: deficit.sim.fatigue):
        time_to_failure_s   s to the first failure, or the simulated time when none (censored)
        ttf_censored        True: no failure before the episode's end (the cap)
        fatigue_first_group group@side whose force-weighted M_F first reached the threshold ('' none)
        fatigue_first_s     when it did, s (NaN: none)
        fatigue_most_group  group@side with the largest force-weighted M_F at the end
        fatigue_most_mf     that fraction
        fatigue_reference   True: the no-fatigue reference episode of a fatigue sweep (3CC-r off, the same
                            seed, stop rule and cap as its fatigued twin); from the config's options
    traces: EpisodeTraces or None (run_episode(..., traces=False))
    """

    episode_id: str = ""
    motion: str = ""
    target: str = ""
    muscles: list[str] = field(default_factory=list)
    side: str = "both"
    level: float = 1.0
    seed: int = 0
    survived_frames: int = 0
    clip_frames: int = 0
    survived: bool = False
    achieved: bool = False
    success: bool = False
    fall_reason: str = ""
    fall_time_s: float = math.nan
    tracking_error_rad: float = math.nan
    ee_deviation_m: float = math.nan
    pelvis_deviation_m: float = math.nan
    effort: float = math.nan
    torque_shortfall: float = math.nan
    wall_time_s: float = math.nan
    sim_time_s: float = 0.0
    trace_sha256: str = ""  # sha256 of the stored trace file (set by the sweep when it writes it)
    # the capacity criterion at this episode's target and level (set when the sweep consolidates)
    reserve_rms: float = math.nan
    reserve_peak: float = math.nan
    reserve_worst_action: str = ""
    time_to_failure_s: float = math.nan
    ttf_censored: bool = False
    fatigue_first_group: str = ""
    fatigue_first_s: float = math.nan
    fatigue_most_group: str = ""
    fatigue_most_mf: float = math.nan
    fatigue_reference: bool = False
    group_activation: dict[str, dict[str, float]] = field(default_factory=dict)
    traces: EpisodeTraces | None = None
    cpu_time_s: float = math.nan  # CPU s of the episode's process (set by the sweep; not a column)

    @classmethod
    def for_config(cls, config: EpisodeConfig, **measures: Any) -> "EpisodeResult":
        """A result whose identity fields come from `config`; `measures` fill the rest."""
        r = cls(**measures)
        r.set_identity(config)
        return r

    def set_identity(self, config: EpisodeConfig) -> None:
        self.episode_id = config.episode_id()
        self.motion = config.motion
        self.target = config.target
        self.muscles = config.muscles
        self.side = config.side
        self.level = float(config.level)
        self.seed = int(config.seed)
        # from the config, so an episode that raised (failure_result) is still told apart
        self.fatigue_reference = bool(config.options.get("fatigue_reference", False))

    def summary_dict(self) -> dict[str, Any]:
        """JSON-compatible dict of everything but the traces."""
        d = {c: getattr(self, c) for c in EPISODE_COLUMNS}
        d["muscles"] = list(self.muscles)
        d["group_activation"] = {g: dict(v) for g, v in self.group_activation.items()}
        return d


def failure_result(config: EpisodeConfig, reason: str, *, wall_time_s: float = math.nan) -> EpisodeResult:
    """The row recorded for an episode that raised or diverged: a failure with `reason`."""
    return EpisodeResult.for_config(
        config,
        fall_reason=reason,
        fall_time_s=math.nan,
        wall_time_s=wall_time_s,
    )


def group_activation_from_traces(
    traces: EpisodeTraces, groups_full: Mapping[str, Sequence[str]]
) -> dict[str, dict[str, float]]:
    """Mean and peak activation per group from traces.

    groups_full: group -> full muscle names (all sides). A group none of whose muscles are in
    the traces gets NaN."""
    index = {m: i for i, m in enumerate(traces.muscle_names)}
    out: dict[str, dict[str, float]] = {}
    for g, names in groups_full.items():
        cols = [index[m] for m in names if m in index]
        if not cols or traces.activations.shape[0] == 0:
            out[g] = {"mean": math.nan, "peak": math.nan}
            continue
        a = traces.activations[:, cols]
        out[g] = {"mean": float(a.mean()), "peak": float(a.max())}
    return out


# --------------------------------------------------------------------------------------------
# Rows


def episode_columns(groups: Iterable[str]) -> list[str]:
    cols = list(EPISODE_COLUMNS)
    for g in groups:
        cols += [ACT_MEAN_PREFIX + g, ACT_PEAK_PREFIX + g]
    return cols


def _float(x: Any) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


def result_to_row(result: EpisodeResult, groups: Iterable[str]) -> dict[str, Any]:
    """One row of episodes.parquet: every column of `episode_columns(groups)`.

    Groups missing from `result.group_activation` get NaN."""
    row: dict[str, Any] = {}
    for c in EPISODE_COLUMNS:
        v = getattr(result, c)
        if c == "muscles":
            v = MUSCLE_SEPARATOR.join(v) if not isinstance(v, str) else v
        elif c in INT_COLUMNS:
            v = int(v)
        elif c in BOOL_COLUMNS:
            v = bool(v)
        elif c in STR_COLUMNS:
            v = str(v)
        else:
            v = _float(v)
        row[c] = v
    for g in groups:
        ga = result.group_activation.get(g, {})
        row[ACT_MEAN_PREFIX + g] = _float(ga.get("mean", math.nan))
        row[ACT_PEAK_PREFIX + g] = _float(ga.get("peak", math.nan))
    return row


def numeric_fields_finite(result: EpisodeResult) -> bool:
    """False when a measure that every finished episode has is NaN/inf (a diverged run)."""
    for c in ("effort", "sim_time_s"):
        v = _float(getattr(result, c))
        if not math.isfinite(v):
            return False
    for g in result.group_activation.values():
        for v in g.values():
            if math.isinf(_float(v)):
                return False
    return True


def rows_to_frame(rows: Sequence[Mapping[str, Any]], groups: Iterable[str]):
    """A pandas DataFrame with the schema's column order and dtypes."""
    import pandas as pd

    cols = episode_columns(groups)
    df = pd.DataFrame(list(rows), columns=cols)
    for c in INT_COLUMNS:
        df[c] = df[c].astype("int64")
    for c in BOOL_COLUMNS:  # a later addition missing from older rows is False, never NaN -> True
        df[c] = df[c].where(df[c].notna(), False).astype("bool")
    for c in STR_COLUMNS:
        df[c] = df[c].astype("object").fillna("").astype(str)
    for c in cols:
        if c not in INT_COLUMNS and c not in BOOL_COLUMNS and c not in STR_COLUMNS:
            df[c] = df[c].astype("float64")
    return df
