"""Experiment files: what a sweep weakens, over which motions, levels and seeds.

A YAML file (see experiments/example.yaml) is validated by the pydantic models below; errors
name the field path (`motions.1.levels.0: 1.2 is outside [0, 1]`). Command-line flags override
the file (`apply_overrides`). Nothing here loads the character: group and muscle names are
checked against it when the sweep is expanded (`deficit.experiments.plan.expand`).

    name: thesis_walk             # optional label
    model: humanoid
    levels: [1.0, 0.8, 0.6, 0.4, 0.2]
    seeds: 3                      # N -> seeds 0..N-1, or an explicit list [0, 7, 11]
    side: both                    # left | right | both, or a list of them (each swept)
    groups: [gluteus_medius]      # each swept on its own ...
    muscles: []
    together: false               # ... or all named ones weakened at once
    duration_s: null              # null = clip length + hold_s (the motion's default)
    thresholds: {ee_tolerance_m: 0.3, pelvis_tolerance_m: 0.5}
    motions:
      - walk                      # a built-in name or a clip path (relative to this file)
      - motion: balance           # or a mapping overriding any of the fields above
        side: [left, right]
        groups: [hip_abductors]
"""
from __future__ import annotations

import difflib
import os
import sys
from pathlib import Path
from typing import Any, Iterable, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from deficit.control.registry import coordinator_kinds, layer_kinds, or_list
from deficit.experiments.fatigue import DEFAULT_FATIGUE_CAP_S, DEFAULT_SWEEP_RECRUITMENT, FATIGUE_RECRUITMENTS
from deficit.motion.builtins import BUILTIN_NAMES

DEFAULT_LEVELS = (1.0, 0.8, 0.6, 0.4, 0.2)
BUILTIN_MOTIONS_FALLBACK = BUILTIN_NAMES  # the one list (deficit.motion.builtins)
CLIP_SUFFIXES = (".bvh", ".txt", ".json")

Side = Literal["left", "right", "both"]


class ExperimentError(ValueError):
    """A bad experiment: the message names the file and field."""


def builtin_motions() -> tuple[str, ...]:
    """Names of the packaged clips (deficit.motion.clips.BUILTIN_NAMES; a test keeps the copy
    here equal to it, so that validating an experiment does not import the motion stack)."""
    clips = sys.modules.get("deficit.motion.clips")
    return tuple(getattr(clips, "BUILTIN_NAMES", BUILTIN_MOTIONS_FALLBACK))


def _levels(v: Any) -> list[float]:
    if isinstance(v, str):
        v = parse_levels(v)
    if isinstance(v, (int, float)):
        v = [v]
    out: list[float] = []
    for x in v:
        x = float(x)
        if not (0.0 <= x <= 1.0):  # also rejects NaN
            raise ValueError(f"{x:g} is outside [0, 1]")
        x = round(x, 6)
        if x not in out:
            out.append(x)
    if not out:
        raise ValueError("no levels")
    return sorted(out, reverse=True)


def parse_levels(text: str) -> list[float]:
    """'1,0.8,0.6' or '1 0.8 0.6' -> [1.0, 0.8, 0.6]; raises ValueError naming a bad item."""
    items = [t for t in text.replace(",", " ").split() if t]
    out = []
    for t in items:
        try:
            out.append(float(t))
        except ValueError:
            raise ValueError(f"{t!r} is not a number") from None
    return out


def _seeds(v: Any) -> list[int]:
    expected = "expected a count (an integer >= 1) or a list of seeds (integers >= 0)"
    if isinstance(v, bool) or not isinstance(v, (int, list, tuple)):
        raise ValueError(f"{v!r}: {expected}")
    if isinstance(v, int):
        if v < 1:
            raise ValueError(f"{v} must be >= 1 (a count of seeds), or give a list of seeds")
        return list(range(v))
    seeds: list[int] = []
    for s in v:
        if isinstance(s, bool) or not isinstance(s, int) or s < 0:
            raise ValueError(f"seed {s!r} is not a non-negative integer")
        if s not in seeds:
            seeds.append(s)
    if not seeds:
        raise ValueError("no seeds")
    return seeds


def _sides(v: Any) -> list[str]:
    if isinstance(v, str):
        v = [v]
    out = []
    for s in v:
        if s not in ("left", "right", "both"):
            raise ValueError(f"{s!r} is not one of left, right, both")
        if s not in out:
            out.append(s)
    if not out:
        raise ValueError("no side")
    return out


# Episode options (`options:` in a file; EpisodeConfig.options): name -> (what is expected, check).
# Only these reach the simulation (deficit.sim.episode.run_episode, deficit.control.policy.load_policy);
# anything else is refused with the closest valid names, instead of silently running the default.
def _sim_hz_range() -> tuple[float, float]:
    try:
        from deficit.skeleton.humanoid import SIM_HZ_RANGE

        return tuple(SIM_HZ_RANGE)
    except Exception:  # noqa: BLE001
        return (60.0, 10000.0)


def _is_number(v: Any) -> bool:
    import math

    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


EPISODE_OPTIONS: dict[str, tuple[str, Any]] = {
    "sim_hz": ("a physics rate in Hz between {lo:g} and {hi:g} (null: the character's)",
               lambda v: v is None or (_is_number(v) and _sim_hz_range()[0] <= v <= _sim_hz_range()[1])),
    # controller kinds: the registry's (deficit.control.registry)
    "coordinator": (f"{or_list(coordinator_kinds())} (null: the policy's)",
                    lambda v: v is None or v in coordinator_kinds()),
    "layer": (f"{or_list(layer_kinds())} (null: the motion's)",
              lambda v: v is None or v in layer_kinds()),
    "activation_dynamics": ("none or first_order", lambda v: v in ("none", "first_order")),
    "fatigue": ("true or false", lambda v: isinstance(v, bool)),
    # which 3CC-r `fatigue: true` runs (deficit.muscles.activation.FATIGUE_RECRUITMENT)
    "fatigue_recruitment": ("rate_limited (MuscleVAE's L_D = L_R = 50/s, the default) or instant (L -> infinity)",
                            lambda v: v in ("rate_limited", "instant")),
    # end the episode at its first failure, a lost tracking included (deficit sweep --fatigue sets it)
    "stop_at_failure": ("true or false", lambda v: isinstance(v, bool)),
    # a label, no physics: the no-fatigue reference episode of a fatigue sweep (deficit.experiments.fatigue)
    "fatigue_reference": ("true or false", lambda v: isinstance(v, bool)),
    "f0_scale": ("a finite number > 0", lambda v: _is_number(v) and v > 0),
    "coordinator_every": ("an integer >= 1", lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 1),
    # a TEST PERTURBATION (deficit.sim.perturb), only when a file asks for it: a lateral push at the pelvis
    "push": ("a test push: {{impulse_n_s: N·s > 0, at: mid-stance or s, after_s, window_s, direction: left|right}} "
             "(deficit.sim.perturb)", lambda v: _push_problem(v) is None),
}


def _push_problem(v: Any) -> str | None:
    from deficit.sim.perturb import push_problem

    return push_problem(v)


def option_problem(options: Any) -> str | None:
    """Why `options` cannot be an episode's options (None: they can)."""
    if not isinstance(options, dict):
        return f"expected a mapping of option names to values, got {type(options).__name__}"
    for k, v in options.items():
        if k not in EPISODE_OPTIONS:
            close = difflib.get_close_matches(str(k), list(EPISODE_OPTIONS), n=3, cutoff=0.5)
            hint = f"closest: {', '.join(close)}" if close else f"valid: {', '.join(EPISODE_OPTIONS)}"
            return f"{k}: unknown option; {hint}"
        what, ok = EPISODE_OPTIONS[k]
        if not ok(v):
            lo, hi = _sim_hz_range()
            return f"{k}: {v!r}: expected {what.format(lo=lo, hi=hi)}"
    return None


def check_options(options: Any, where: str = "options") -> dict:
    """`options` if valid, else ExperimentError('WHERE.KEY: VALUE: expected ...')."""
    why = option_problem(options)
    if why is not None:
        raise ExperimentError(f"{where}: {why}")
    return options


class Thresholds(BaseModel):
    """Outcome thresholds (see deficit.sim.records.EpisodeConfig)."""

    model_config = ConfigDict(extra="forbid")

    fall_height_m: float | None = Field(None, gt=0, allow_inf_nan=False)
    success_frames: int | None = Field(None, ge=1)
    ee_tolerance_m: float = Field(0.3, gt=0, allow_inf_nan=False)
    pelvis_tolerance_m: float = Field(0.5, gt=0, allow_inf_nan=False)
    hold_s: float = Field(1.0, ge=0, allow_inf_nan=False)
    keep_passive_force: bool = False


class MotionSpec(BaseModel):
    """One motion of an experiment; unset fields inherit the experiment's."""

    model_config = ConfigDict(extra="forbid")

    motion: str = Field(min_length=1)
    policy: str | None = None
    groups: list[str] | None = None
    muscles: list[str] | None = None
    together: bool | None = None
    side: list[str] | None = None
    levels: list[float] | None = None
    seeds: list[int] | None = None
    duration_s: float | None = Field(None, gt=0, allow_inf_nan=False)

    @field_validator("levels", mode="before")
    @classmethod
    def _v_levels(cls, v):
        return None if v is None else _levels(v)

    @field_validator("seeds", mode="before")
    @classmethod
    def _v_seeds(cls, v):
        return None if v is None else _seeds(v)

    @field_validator("side", mode="before")
    @classmethod
    def _v_side(cls, v):
        return None if v is None else _sides(v)


class Experiment(BaseModel):
    """A sweep: motions x targets x sides x levels x seeds."""

    model_config = ConfigDict(extra="forbid")

    name: str | None = None
    model: str = "humanoid"
    motions: list[MotionSpec] = Field(min_length=1)
    policy: str | None = None
    groups: list[str] = Field(default_factory=list)
    muscles: list[str] = Field(default_factory=list)
    together: bool = False
    side: list[str] = Field(default_factory=lambda: ["both"])
    levels: list[float] = Field(default_factory=lambda: list(DEFAULT_LEVELS))
    seeds: list[int] = Field(default_factory=lambda: [0])
    duration_s: float | None = Field(None, gt=0, allow_inf_nan=False)
    thresholds: Thresholds = Field(default_factory=Thresholds)
    options: dict[str, Any] = Field(default_factory=dict)
    # analysis, not episodes (not in the fingerprint): a level is tolerated when at least this
    # fraction of its seeds succeed (deficit.experiments.tolerance; 1.0 = all seeds)
    tolerate_rate: float = Field(0.8, gt=0, le=1, allow_inf_nan=False)
    # after the grid, bisect between the last tolerated and the first failing level down to this
    # level step (null: no refinement), per criterion; survival's refined levels are added episodes,
    # not a new sweep; capacity's are more solved levels (capacity.csv `refined`)
    refine: float | None = Field(None, gt=0, lt=1, allow_inf_nan=False)
    # which criteria the sweep measures (issue 17 §1): "survival" (the episodes), "capacity" (can the
    # weakened muscles produce the healthy motion: reserves, no forward simulation but the healthy
    # episode's), or "both"; analysis, not episodes (not in the fingerprint)
    criterion: Literal["survival", "capacity", "both"] = "both"
    # capacity: a level is reproducible when the worst action's reserve RMS <= this fraction of that
    # action's healthy peak joint moment (reserve criteria of CMC/SO studies)
    reserve_tolerance: float = Field(0.05, gt=0, allow_inf_nan=False)
    # capacity: the contact forces are variables (in their friction pyramids, the body's net external
    # wrench kept: load may move between the feet) or stay the healthy episode's
    capacity_contacts: Literal["redistribute", "fixed"] = "redistribute"
    # capacity: what it reproduces: the healthy episode's muscle torques, or the clip's own inverse
    # dynamics at human strength (calibration 1; deficit.experiments.clip_capacity)
    capacity_source: Literal["episode", "clip"] = "episode"
    # fatigue to failure (issue 17 §3; deficit.experiments.fatigue): every episode runs with 3CC-r on
    # until its first failure or fatigue_cap_s (its duration), recording the time to failure
    fatigue: bool = False
    fatigue_cap_s: float = Field(DEFAULT_FATIGUE_CAP_S, gt=0, allow_inf_nan=False)
    fatigue_recruitment: Literal[FATIGUE_RECRUITMENTS] = DEFAULT_SWEEP_RECRUITMENT
    # with fatigue: beside every fatigued episode its twin with 3CC-r off (same seed, stop rule, cap),
    # so fatigue.csv can say whether fatigue or the controller ended it (fatigue_decides)
    fatigue_reference: bool = True

    @field_validator("motions", mode="before")
    @classmethod
    def _v_motions(cls, v):
        if isinstance(v, (str, dict)):
            v = [v]
        if not isinstance(v, list):
            return v
        return [{"motion": m} if isinstance(m, str) else m for m in v]

    @field_validator("levels", mode="before")
    @classmethod
    def _v_levels(cls, v):
        return _levels(v)

    @field_validator("seeds", mode="before")
    @classmethod
    def _v_seeds(cls, v):
        return _seeds(v)

    @field_validator("side", mode="before")
    @classmethod
    def _v_side(cls, v):
        return _sides(v)

    @field_validator("options", mode="after")
    @classmethod
    def _v_options(cls, v):
        why = option_problem(v)
        if why is not None:
            raise ValueError(why)
        return v

    @field_validator("groups", "muscles", mode="before")
    @classmethod
    def _v_names(cls, v):
        if isinstance(v, str):
            v = [v]
        return v

    @model_validator(mode="after")
    def _v_fatigue(self):
        if not self.fatigue:
            return self
        durations = [self.duration_s] + [m.duration_s for m in self.motions]
        if any(d is not None for d in durations):
            raise ValueError("duration_s (--duration) cannot be given with fatigue (--fatigue): each episode runs "
                             "to its first failure or fatigue_cap_s (--fatigue-cap-s); give that instead")
        clash = {k: self.options[k] for k in ("fatigue", "activation_dynamics", "stop_at_failure",
                                              "fatigue_recruitment", "fatigue_reference") if k in self.options}
        if clash:
            raise ValueError(f"options: {clash} cannot be set in a fatigue sweep (it sets 3CC-r fatigue, its "
                             "recruitment (fatigue_recruitment, --fatigue-recruitment) and stop_at_failure itself)")
        if self.criterion != "survival":
            if "criterion" in self.model_fields_set and self.criterion == "capacity":
                raise ValueError("criterion (--criterion) capacity cannot be given with fatigue (--fatigue): a "
                                 "fatigue sweep measures the episodes' times to failure; the capacity criterion "
                                 "has no time in it")
            self.criterion = "survival"  # capacity has no time in it: a fatigue sweep is episodes only
        return self

    @model_validator(mode="after")
    def _v_unique_motions(self):
        seen = set()
        for i, m in enumerate(self.motions):
            if m.motion in seen:
                raise ValueError(f"motions.{i}: motion {m.motion!r} is listed twice")
            seen.add(m.motion)
        return self

    # resolved per-motion values ------------------------------------------------------------
    def motion_value(self, spec: MotionSpec, name: str):
        v = getattr(spec, name)
        return getattr(self, name) if v is None else v


# the `deficit sweep` flag that sets each experiment field (errors about flag values name the flag)
FIELD_FLAGS = {"motions": "--motion", "groups": "--group", "muscles": "--muscle", "together": "--together",
               "side": "--side", "levels": "--levels", "seeds": "--seeds", "policy": "--policy",
               "model": "--model", "duration_s": "--duration", "tolerate_rate": "--tolerate-rate",
               "refine": "--refine", "criterion": "--criterion", "reserve_tolerance": "--reserve-tolerance",
               "capacity_contacts": "--capacity-contacts", "capacity_source": "--capacity-source",
               "fatigue": "--fatigue", "fatigue_cap_s": "--fatigue-cap-s",
               "fatigue_recruitment": "--fatigue-recruitment",
               "fatigue_reference": "--fatigue-reference/--no-fatigue-reference"}


def _format_validation_error(err: ValidationError, source: str, flags: bool = False) -> str:
    lines = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(top level)"
        if flags and e["loc"] and e["loc"][0] in FIELD_FLAGS:
            # `--levels: 2 is outside [0, 1]`, not `command line: levels: ...`
            msg = e["msg"][len("Value error, "):] if e["msg"].startswith("Value error, ") else e["msg"]
            field_ = e["loc"][-1] if e["loc"][0] == "motions" else e["loc"][0]
            lines.append(f"{FIELD_FLAGS.get(str(field_), FIELD_FLAGS[e['loc'][0]])}: {msg}")
            continue
        msg = e["msg"]
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, ") :]
        if e["type"] == "extra_forbidden":
            field_name = str(e["loc"][-1])
            parent = Experiment if len(e["loc"]) == 1 else (MotionSpec if e["loc"][0] == "motions" else Thresholds)
            close = difflib.get_close_matches(field_name, list(parent.model_fields), n=3, cutoff=0.5)
            msg = "unknown field" + (f" (did you mean {', '.join(close)}?)" if close else "")
        lines.append(f"{source}: {loc}: {msg}")
    return "\n".join(lines)


def experiment_from_dict(data: Any, source: str = "experiment") -> Experiment:
    if not isinstance(data, dict):
        raise ExperimentError(f"{source}: the top level must be a mapping, got {type(data).__name__}")
    try:
        return Experiment.model_validate(data)
    except ValidationError as err:
        raise ExperimentError(_format_validation_error(err, source)) from None


def load_experiment(path: str | os.PathLike) -> Experiment:
    """Read and validate a YAML experiment; clip and policy paths become absolute (relative
    paths are taken relative to the file's directory)."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise ExperimentError(f"{path}: experiment file not found")
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise ExperimentError(f"{path}: cannot read the experiment file ({err.strerror or err})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        line = raw[: err.start].count(b"\n") + 1
        raise ExperimentError(f"{path}: line {line}: not UTF-8 text (byte 0x{raw[err.start]:02x} at offset "
                              f"{err.start}); save the file as UTF-8") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise ExperimentError(f"{path}: not valid YAML: {err}") from None
    exp = experiment_from_dict(data, str(path))
    return resolve_paths(exp, base_dir=path.parent, source=str(path))


def apply_overrides(
    exp: Experiment | None,
    *,
    motions: Iterable[str] | None = None,
    groups: Iterable[str] | None = None,
    muscles: Iterable[str] | None = None,
    together: bool | None = None,
    side: Iterable[str] | None = None,
    levels: Iterable[float] | str | None = None,
    seeds: int | Iterable[int] | None = None,
    policy: str | None = None,
    model: str | None = None,
    duration_s: float | None = None,
    tolerate_rate: float | None = None,
    refine: float | None = None,
    criterion: str | None = None,
    reserve_tolerance: float | None = None,
    capacity_contacts: str | None = None,
    capacity_source: str | None = None,
    fatigue: bool | None = None,
    fatigue_cap_s: float | None = None,
    fatigue_recruitment: str | None = None,
    fatigue_reference: bool | None = None,
    base_dir: str | os.PathLike | None = None,
) -> Experiment:
    """The experiment with command-line flags applied (None/empty = not given).

    A flag replaces the file's value everywhere, including per-motion overrides; `motions`
    replaces the motion list but keeps the file's per-motion settings of motions it names."""
    motions = list(motions or [])
    groups = list(groups or [])
    muscles = list(muscles or [])
    side = list(side or [])
    if exp is None:
        if not motions:
            raise ExperimentError("no motion: give --motion NAME (or --config FILE)")
        data: dict[str, Any] = {"motions": [{"motion": m} for m in motions]}
    else:
        data = exp.model_dump(mode="python")
        if motions:
            by_name = {m["motion"]: m for m in data["motions"]}
            data["motions"] = [by_name.get(m, {"motion": m}) for m in motions]
    per_motion_clear: list[str] = []
    if groups or muscles:
        data["groups"], data["muscles"] = groups, muscles
        per_motion_clear += ["groups", "muscles"]
    if together is not None:
        data["together"] = together
        per_motion_clear.append("together")
    if side:
        data["side"] = side
        per_motion_clear.append("side")
    if levels is not None:
        data["levels"] = levels
        per_motion_clear.append("levels")
    if seeds is not None:
        data["seeds"] = seeds
        per_motion_clear.append("seeds")
    if policy is not None:
        data["policy"] = policy
        per_motion_clear.append("policy")
    if duration_s is not None:
        data["duration_s"] = duration_s
        per_motion_clear.append("duration_s")
    # experiment-wide settings given on the command line replace the file's
    for key, value in (("model", model), ("tolerate_rate", tolerate_rate), ("refine", refine),
                       ("criterion", criterion), ("reserve_tolerance", reserve_tolerance),
                       ("capacity_contacts", capacity_contacts), ("capacity_source", capacity_source),
                       ("fatigue", fatigue), ("fatigue_cap_s", fatigue_cap_s),
                       ("fatigue_recruitment", fatigue_recruitment), ("fatigue_reference", fatigue_reference)):
        if value is not None:
            data[key] = value
    for m in data["motions"]:
        for k in per_motion_clear:
            m[k] = None
    # flags name their fields as flags in errors
    try:
        out = Experiment.model_validate(data)
    except ValidationError as err:
        raise ExperimentError(_format_validation_error(err, "command line", flags=True)) from None
    return resolve_paths(out, base_dir=Path(base_dir) if base_dir else Path.cwd(), source="command line")


def _looks_like_path(ref: str) -> bool:
    return os.sep in ref or "/" in ref or ref.lower().endswith(CLIP_SUFFIXES)


def _model_clip(ref: str, model: str | None) -> bool:
    """True when `ref` names one of an imported MASS model's own clips (<model dir>/motion/REF.bvh),
    which `deficit run --model mass:DIR --motion REF` takes."""
    if not (model or "").startswith("mass:") or _looks_like_path(ref):
        return False
    try:
        from deficit.model.mass.files import resolve_paths as mass_paths

        skeleton, _ = mass_paths(model[len("mass:"):])
    except (OSError, ValueError):
        return False  # a bad model is reported when the character is loaded
    return (skeleton.parent / "motion" / f"{ref}.bvh").is_file()


def resolve_motion(ref: str, base_dir: Path, where: str, model: str | None = None) -> str:
    """A built-in motion name or a clip name of the (imported) model as is, or an existing clip
    path made absolute."""
    names = builtin_motions()
    if ref in names or _model_clip(ref, model):
        return ref
    p = Path(ref).expanduser()
    if not p.is_absolute():
        for cand in (base_dir / p, Path.cwd() / p):
            if cand.is_file():
                return str(cand.resolve())
    elif p.is_file():
        return str(p.resolve())
    if _looks_like_path(ref):
        raise ExperimentError(f"{where}: clip file {ref!r} not found")
    close = difflib.get_close_matches(ref, names, n=3, cutoff=0.4)
    hint = f" Did you mean {', '.join(close)}?" if close else ""
    raise ExperimentError(
        f"{where}: {ref!r} is neither a built-in motion ({', '.join(names)}) nor a clip file.{hint}"
    )


def resolve_policy(ref: str | None, base_dir: Path, where: str) -> str | None:
    if ref is None:
        return None
    p = Path(ref).expanduser()
    cands = [p] if p.is_absolute() else [base_dir / p, Path.cwd() / p]
    for c in cands:
        if c.is_file():
            return str(c.resolve())
    raise ExperimentError(f"{where}: policy file {ref!r} not found")


def resolve_paths(exp: Experiment, *, base_dir: Path, source: str) -> Experiment:
    data = exp.model_dump(mode="python")
    data["policy"] = resolve_policy(data["policy"], base_dir, f"{source}: policy")
    for i, m in enumerate(data["motions"]):
        m["motion"] = resolve_motion(m["motion"], base_dir, f"{source}: motions.{i}.motion", data.get("model"))
        m["policy"] = resolve_policy(m["policy"], base_dir, f"{source}: motions.{i}.policy")
    return Experiment.model_validate(data)
