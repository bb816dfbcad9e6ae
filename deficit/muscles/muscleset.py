"""Muscle-set files: landmarks per body, muscles as origin/via/insertion landmark paths.

File format (YAML, `schema_version: 1`; see deficit/assets/humanoid_muscles.yaml):

    landmarks:                 # right-side positions, body-local metres; left side = mirror z -> -z
      greater_trochanter: {body: right_hip, pos: [x, y, z]}
    muscles:
      - name: gluteus_medius_anterior     # one entry per side is generated: *_r and *_l
        groups: [gluteus_medius, hip_abductors]
        f0_n: 300.0                        # literature max isometric force, adult (see `scaling`)
        path: [iliac_crest_anterior, {at: greater_trochanter, offset: [0, 0.01, 0]}]
        # optional: l_tnorm (default 0.2), l_mtnorm (default 1.0), side: both|center, source: ...

Body names on the right side (right_hip, ...) are mapped to the left side by swapping the prefix;
`center` muscles (none by default) would keep their bodies. Anchor positions, once mirrored, are
turned into arrays by `MuscleSet` for vectorized evaluation.
"""
from __future__ import annotations

import difflib
import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from deficit.skeleton.humanoid import HumanoidSpec

SIDES = ("right", "left")
SUFFIX = {"right": "_r", "left": "_l"}


class MuscleSetError(ValueError):
    """A muscle-set file is malformed; the message names the file and the entry."""


@dataclass
class MuscleDef:
    name: str  # with side suffix, e.g. gluteus_medius_anterior_r
    base_name: str  # without side suffix
    side: str  # right | left
    groups: list[str]
    f0_n: float  # character-scaled maximal isometric force
    f0_literature_n: float
    l_tnorm: float
    l_mtnorm: float
    anchors: list[tuple[str, np.ndarray]]  # (body name, body-local position m)
    source: str = ""
    # optional explicit LBS weights, one list per anchor of (body name, body-local position m, weight);
    # when given, MuscleLayer uses them as they are instead of its own blending rule (MASS imports)
    blend: list[list[tuple[str, np.ndarray, float]]] | None = None
    no_blend: frozenset = frozenset()  # anchor indices marked `blend: false` (kept on their body)


def _mirror_body(body: str, side: str) -> str:
    if side == "left" and body.startswith("right_"):
        return "left_" + body[len("right_"):]
    return body


@dataclass
class MuscleSetFile:
    path: Path
    data: dict
    sha256: str
    muscles: list[MuscleDef] = field(default_factory=list)
    group_members: dict[str, list[str]] = field(default_factory=dict)  # group -> base names
    mass_scale: float = 1.0  # f0_character / f0_literature (mass ratio x calibration)
    calibration: float = 1.0


def load_muscle_file(path: str | Path, spec: HumanoidSpec) -> MuscleSetFile:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: muscle-set file not found")
    raw = path.read_bytes()
    try:
        data = yaml.safe_load(raw)
    except yaml.YAMLError as e:
        raise MuscleSetError(f"{path}: not valid YAML: {e}") from None
    if not isinstance(data, dict) or data.get("schema_version") != 1:
        raise MuscleSetError(f"{path}: expected a mapping with 'schema_version: 1'")
    out = MuscleSetFile(path=path, data=data, sha256=hashlib.sha256(raw).hexdigest())

    scaling = data.get("scaling", {})
    ref_mass = float(scaling.get("reference_mass_kg", spec.mass_kg))
    calibration = float(scaling.get("calibration", 1.0))
    if not calibration > 0:
        raise MuscleSetError(f"{path}: scaling.calibration: expected a positive factor, got {calibration!r}")
    out.calibration = calibration
    # f0 scales with body mass, times the documented calibration factor
    out.mass_scale = spec.mass_kg / ref_mass * calibration

    landmarks = data.get("landmarks") or {}
    for lname, lm in landmarks.items():
        if not isinstance(lm, dict) or "body" not in lm or "pos" not in lm:
            raise MuscleSetError(f"{path}: landmarks.{lname}: expected {{body: NAME, pos: [x, y, z]}}")
        if lm["body"] not in spec.bodies:
            close = difflib.get_close_matches(lm["body"], list(spec.bodies), n=3)
            raise MuscleSetError(f"{path}: landmarks.{lname}.body: unknown body {lm['body']!r}; did you mean {close}?")
        if len(lm["pos"]) != 3:
            raise MuscleSetError(f"{path}: landmarks.{lname}.pos: expected 3 numbers, got {lm['pos']!r}")

    seen = set()
    for i, m in enumerate(data.get("muscles") or []):
        where = f"{path}: muscles[{i}]"
        for key in ("name", "groups", "f0_n", "path"):
            if key not in m:
                raise MuscleSetError(f"{where}: missing field '{key}'")
        where = f"{path}: muscles[{i}] ({m['name']})"
        if m["name"] in seen:
            raise MuscleSetError(f"{where}: duplicate muscle name")
        seen.add(m["name"])
        if len(m["path"]) < 2:
            raise MuscleSetError(f"{where}.path: a muscle needs at least 2 anchors")
        f0 = float(m["f0_n"])
        if not f0 > 0:
            raise MuscleSetError(f"{where}.f0_n: expected a positive force in N, got {m['f0_n']!r}")
        right_anchors = []
        no_blend = set()
        for k, a in enumerate(m["path"]):
            if isinstance(a, str):
                a = {"at": a}
            if a.get("blend", True) is False:
                no_blend.add(k)
            if "at" in a:
                if a["at"] not in landmarks:
                    close = difflib.get_close_matches(a["at"], list(landmarks), n=3)
                    raise MuscleSetError(f"{where}.path[{k}]: unknown landmark {a['at']!r}; did you mean {close}?")
                lm = landmarks[a["at"]]
                body, pos = lm["body"], np.asarray(lm["pos"], dtype=float) + np.asarray(a.get("offset", [0, 0, 0]), dtype=float)
            elif "body" in a and "pos" in a:
                body, pos = a["body"], np.asarray(a["pos"], dtype=float)
                if body not in spec.bodies:
                    raise MuscleSetError(f"{where}.path[{k}].body: unknown body {body!r}")
            else:
                raise MuscleSetError(f"{where}.path[{k}]: expected a landmark name, {{at: LANDMARK}} or {{body: B, pos: [x,y,z]}}")
            right_anchors.append((body, pos))
        for side in SIDES:
            anchors = []
            for body, pos in right_anchors:
                if side == "left":
                    pos = pos * np.array([1.0, 1.0, -1.0])
                anchors.append((_mirror_body(body, side), pos))
            out.muscles.append(
                MuscleDef(
                    name=m["name"] + SUFFIX[side], base_name=m["name"], side=side, groups=list(m["groups"]),
                    f0_n=f0 * out.mass_scale, f0_literature_n=f0,
                    l_tnorm=float(m.get("l_tnorm", data.get("defaults", {}).get("l_tnorm", 0.2))),
                    l_mtnorm=float(m.get("l_mtnorm", data.get("defaults", {}).get("l_mtnorm", 1.0))),
                    anchors=anchors, source=str(m.get("source", "")), no_blend=frozenset(no_blend),
                )
            )
        for g in m["groups"]:
            out.group_members.setdefault(g, []).append(m["name"])
    # composite groups: union of other groups
    for g, members in (data.get("composite_groups") or {}).items():
        names: list[str] = []
        for mem in members:
            if mem in out.group_members:
                names += [n for n in out.group_members[mem] if n not in names]
            elif mem in seen:
                names.append(mem) if mem not in names else None
            else:
                raise MuscleSetError(f"{path}: composite_groups.{g}: unknown group or muscle {mem!r}")
        out.group_members[g] = names
    return out
