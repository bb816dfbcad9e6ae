"""Planning: an experiment expanded into the episodes it stands for (`expand` -> SweepPlan).

    plan = expand(experiment, character)     # every EpisodeConfig, in a fixed order; the fingerprint

`resolve_name` turns group/muscle names into the character's muscles (unknown names list the
closest valid ones), `content_identity` gives each episode the content hashes that stand for
path strings in its id, and `preflight` fails before any episode when something every episode
needs is wrong (a bad option, a missing clip or policy, a policy that does not fit).
"""
from __future__ import annotations

import difflib
import hashlib
import json
import os
from dataclasses import dataclass, field
from typing import Any

from deficit.experiments.config import Experiment
from deficit.experiments.errors import SweepError, UnknownNameError
from deficit.experiments.fatigue import fatigue_options, with_references
from deficit.experiments.provenance import sha256_file
from deficit.sim.records import RESULT_SCHEMA_VERSION, TOGETHER_SEPARATOR, EpisodeConfig, canonical_json, stable_hash


@dataclass
class Target:
    """What one row of the tolerance table weakens: names of groups and/or muscles."""

    label: str
    names: list[tuple[str, str]]  # (kind "group"|"muscle", name)


@dataclass
class SweepPlan:
    experiment: dict[str, Any]  # the resolved experiment (JSON)
    configs: list[EpisodeConfig]
    groups: list[str]  # the character's groups: one act_mean__/act_peak__ column pair each
    groups_full: dict[str, list[str]]  # group -> full muscle names, all sides
    muscle_names: list[str]
    fingerprint: str
    seeds: dict[str, list[int]] = field(default_factory=dict)  # motion -> seeds

    def episode_ids(self) -> list[str]:
        return [c.episode_id() for c in self.configs]


def _targets(exp: Experiment, spec) -> list[Target]:
    groups = exp.motion_value(spec, "groups")
    muscles = exp.motion_value(spec, "muscles")
    together = exp.motion_value(spec, "together")
    names = [("group", g) for g in groups] + [("muscle", m) for m in muscles]
    if not names:
        raise SweepError(
            f"motion {spec.motion!r}: nothing to weaken: give --group or --muscle (or groups/muscles in the config)"
        )
    seen: set[tuple[str, str]] = set()
    uniq = [n for n in names if not (n in seen or seen.add(n))]
    if together and len(uniq) > 1:
        return [Target(TOGETHER_SEPARATOR.join(n for _, n in uniq), uniq)]
    return [Target(n, [(k, n)]) for k, n in uniq]


def resolve_name(character, kind: str, name: str, side: str) -> list[str]:
    """Full muscle names of group/muscle `name` on `side`; unknown names list close matches."""
    groups = dict(character.groups)
    muscle_names = list(character.muscle_names)
    if kind == "group":
        pool = sorted(groups) + ["all"]
    else:
        bases = sorted({b for v in groups.values() for b in v})
        pool = bases + [m for m in muscle_names if m not in bases]
    known = name in pool
    try:
        resolved = list(character.resolve(name, side)) if (known or kind == "muscle") else None
    except KeyError:
        resolved = None
    if resolved is None and name == "all" and kind == "group":
        resolved = muscle_names
    if resolved is None or (kind == "group" and not known):
        close = difflib.get_close_matches(name, pool, n=5, cutoff=0.5)
        if not close:
            close = difflib.get_close_matches(name.lower(), [p.lower() for p in pool], n=5, cutoff=0.3)
        hint = f"; closest: {', '.join(close)}" if close else ""
        listing = ""
        if kind == "group" and name in muscle_names + [b for v in groups.values() for b in v]:
            listing = " (that is a muscle: use --muscle)"
        elif kind == "group" and not close:
            listing = f"; groups are: {', '.join(sorted(groups))}"
        raise UnknownNameError(f"unknown {kind} {name!r}{hint}{listing}")
    if not resolved:
        raise UnknownNameError(f"{kind} {name!r} has no muscles on side {side!r}")
    bad = [m for m in resolved if m not in muscle_names]
    if bad:
        raise SweepError(f"{kind} {name!r} resolved to muscles the character lacks: {bad}")
    return resolved


def load_character(model: str):
    from deficit.model import load_character as _load  # the lead's API

    return _load(model)


def _is_builtin_motion(motion: str, character) -> bool:
    from deficit.experiments.config import builtin_motions

    return getattr(character, "source", None) is None and motion in builtin_motions()


def _clip_file(motion: str, character) -> str:
    """The file a motion (a path, or a clip name of an imported model) is read from."""
    if os.path.isfile(motion):
        return motion
    if getattr(character, "source", None) is not None:
        from deficit.control.policy import motion_source

        try:
            return str(motion_source(motion, character)[1])
        except Exception as e:  # noqa: BLE001 (a bad name: said once, before any episode)
            raise SweepError(f"motion {motion!r}: {e}") from None
    raise SweepError(f"motion {motion!r}: clip file {motion} not found (is it still there?)")


def _file_identity(path: str, what: str) -> str:
    try:
        return "sha256:" + sha256_file(path)
    except OSError as e:
        raise SweepError(f"{what} {path}: cannot be read ({e.strerror or e})") from None


def content_identity(motion: str, policy: str | None, model: str, character, _cache: dict | None = None) -> dict[str, str]:
    """EpisodeConfig.identity: the content hashes that stand for path strings in episode ids.

    A clip given as a path (and every clip of an imported model) is identified by its sha256, a
    policy file by its sha256, an imported model (mass:PATH) by the sha256 of its skeleton, muscle
    and metadata files. Built-in motion names without a policy file on the built-in character
    get none, so their episode ids are the ones they always had."""
    cache = {} if _cache is None else _cache

    def h(path: str, what: str) -> str:
        key = (what, os.path.abspath(path))
        if key not in cache:
            cache[key] = _file_identity(path, what)
        return cache[key]

    ident: dict[str, str] = {}
    if not _is_builtin_motion(motion, character):
        ident["motion"] = h(_clip_file(motion, character), "clip")
    if policy:
        ident["policy"] = h(policy, "policy file")
    src = getattr(character, "source", None)
    if src is not None:
        key = ("model", str(model))
        if key not in cache:
            paths = [p for p in (getattr(src, "skeleton_path", None), getattr(src, "muscle_path", None),
                                 getattr(src, "metadata_path", None)) if p is not None]
            if not paths:
                paths = list(getattr(character, "model_files", []) or [])
            combined = hashlib.sha256()
            for p in paths:
                combined.update(h(str(p), "model file").encode())
            cache[key] = "sha256:" + combined.hexdigest()
        ident["model"] = cache[key]
    return ident


def expand(exp: Experiment, character=None) -> SweepPlan:
    """All episodes of `exp`, in a fixed order: motion, target, side, level (high to low), seed.

    Raises UnknownNameError (with the closest valid names) for a bad group/muscle."""
    if character is None:
        character = load_character(exp.model)
    groups = list(character.groups)
    groups_full = {}
    for g in groups:
        try:
            groups_full[g] = list(character.resolve(g, "both"))
        except KeyError:
            groups_full[g] = [m for base in character.groups[g] for m in character.resolve(base, "both")]
    th = exp.thresholds
    configs: list[EpisodeConfig] = []
    seeds_by_motion: dict[str, list[int]] = {}
    hash_cache: dict = {}
    for spec in exp.motions:
        targets = _targets(exp, spec)
        sides = exp.motion_value(spec, "side")
        levels = exp.motion_value(spec, "levels")
        seeds = exp.motion_value(spec, "seeds")
        seeds_by_motion[spec.motion] = list(seeds)
        policy = exp.motion_value(spec, "policy")
        duration = exp.motion_value(spec, "duration_s")
        options = dict(exp.options)
        if exp.fatigue:  # fatigue to failure: 3CC-r on, each episode to its first failure or the cap
            options, duration = fatigue_options(options, exp.fatigue_recruitment), exp.fatigue_cap_s
        identity = content_identity(spec.motion, policy, exp.model, character, hash_cache)
        for target in targets:
            for side in sides:
                muscles: list[str] = []
                for kind, name in target.names:
                    for m in resolve_name(character, kind, name, side):
                        if m not in muscles:
                            muscles.append(m)
                for level in levels:
                    for seed in seeds:
                        configs.append(
                            EpisodeConfig(
                                motion=spec.motion,
                                model=exp.model,
                                policy=policy,
                                strength={m: float(level) for m in muscles},
                                target=target.label,
                                side=side,
                                level=float(level),
                                seed=int(seed),
                                duration_s=duration,
                                hold_s=th.hold_s,
                                fall_height_m=th.fall_height_m,
                                success_frames=th.success_frames,
                                ee_tolerance_m=th.ee_tolerance_m,
                                pelvis_tolerance_m=th.pelvis_tolerance_m,
                                keep_passive_force=th.keep_passive_force,
                                options=dict(options),
                                identity=dict(identity),
                            )
                        )
    if exp.fatigue and exp.fatigue_reference:  # each fatigued episode followed by its no-fatigue twin
        configs = with_references(configs)
    ids = [c.episode_id() for c in configs]
    dup = {i for i in ids if ids.count(i) > 1}
    if dup:
        raise SweepError(f"the experiment lists the same episode twice ({len(dup)} duplicates)")
    fingerprint = stable_hash({"schema": RESULT_SCHEMA_VERSION, "episodes": sorted(ids), "groups": groups})
    return SweepPlan(
        experiment=exp.model_dump(mode="json"),
        configs=configs,
        groups=groups,
        groups_full=groups_full,
        muscle_names=list(character.muscle_names),
        fingerprint=fingerprint,
        seeds=seeds_by_motion,
    )


def preflight(plan: SweepPlan, character=None) -> None:
    """Fail before any episode when something every episode needs is wrong: an unknown option or
    a bad option value, a missing or unreadable clip or policy file, a policy that does not fit
    the character or clip (otherwise every episode would be recorded as an error and the sweep
    would end with a table of failures). Each distinct (motion, policy, options) is loaded once,
    here in the parent process (episodes run in their own processes: nothing loaded here reaches
    them)."""
    from deficit.experiments.config import ExperimentError, check_options

    for opts in {canonical(c.options) for c in plan.configs}:
        try:
            check_options(json.loads(opts), "options")
        except ExperimentError as e:
            raise SweepError(str(e)) from None
    for motion in sorted({c.motion for c in plan.configs}):
        try:
            from deficit.control.policy import motion_source
        except ImportError:
            return
        try:
            _, path = motion_source(motion, character)
        except (FileNotFoundError, ValueError) as e:
            raise SweepError(str(e)) from None
        if not os.path.isfile(path):
            raise SweepError(f"motion {motion!r}: clip file {path} is missing (is this motion installed?)")
    for policy in sorted({c.policy for c in plan.configs if c.policy}):
        if not os.path.isfile(policy):
            raise SweepError(f"policy file {policy} not found")
    if not plan.configs:
        return
    if character is None:
        character = load_character(plan.configs[0].model)
    from deficit.control.policy import load_policy

    seen = set()
    for c in plan.configs:
        key = (c.motion, c.policy, canonical(c.options))
        if key in seen:
            continue
        seen.add(key)
        try:
            load_policy(c.policy, c.motion, character, dict(c.options), duration_s=c.duration_s)
        except Exception as e:  # noqa: BLE001 (said once here rather than as every episode's error)
            what = f"policy {c.policy}" if c.policy else "its default policy"
            msg = str(e.args[0]) if isinstance(e, KeyError) and e.args else str(e)
            raise SweepError(f"motion {c.motion!r} with {what}: cannot be loaded: {msg or type(e).__name__}") from None


def canonical(obj: Any) -> str:
    return canonical_json(obj)
