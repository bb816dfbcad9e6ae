"""Name-mapping presets: which joint of a source BVH skeleton drives which part of the humanoid.

A mapping assigns *roles* to source joint names. Each role is the source joint whose rotation
drives one humanoid segment (or, for the optional roles, marks where a bone ends):

    root                pelvis (the source's hips joint)           -> humanoid root
    chest               the uppermost spine joint                  -> chest
    neck, head          neck / head joints (at least one)          -> neck (head if present)
    {side}_hip          thigh joint (e.g. LeftUpLeg)               -> {side}_hip
    {side}_knee         shank joint (LeftLeg)                      -> {side}_knee (hinge)
    {side}_ankle        foot joint (LeftFoot)                      -> {side}_ankle
    {side}_toe          toe joint (optional: foot direction)
    {side}_shoulder     upper-arm joint (LeftArm)                  -> {side}_shoulder
    {side}_elbow        forearm joint (LeftForeArm)                -> {side}_elbow (hinge)
    {side}_wrist        hand joint (optional if the forearm has an End Site)

Presets: CMU/cgspeed (no prefix), MotionBuilder (`Character1_` prefix, any digit), Mixamo
(`mixamorig:` prefix), Daz/Poser (`hip, abdomen, chest, rShldr, rThigh, rShin, rFoot`, ...), and
`humanoid` (the character's own skeleton, URDF joint names).
A user mapping is a YAML file of `role: source joint name` lines (optionally under `joints:`),
with optional `up_axis` (e.g. "+Y"), `forward_axis` and `name`.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field

SIDES = ("right", "left")
LIMB_ROLES = ("hip", "knee", "ankle", "toe", "shoulder", "elbow", "wrist")
ROLES: tuple[str, ...] = ("root", "chest", "neck", "head") + tuple(
    f"{s}_{r}" for s in SIDES for r in LIMB_ROLES
)
REQUIRED_ROLES: tuple[str, ...] = ("root", "chest") + tuple(
    f"{s}_{r}" for s in SIDES for r in ("hip", "knee", "ankle", "shoulder", "elbow")
)
OPTIONAL_ROLES: tuple[str, ...] = tuple(r for r in ROLES if r not in REQUIRED_ROLES)


class MappingError(ValueError):
    """A mapping that cannot drive the humanoid (file/line when it came from a YAML file)."""

    def __init__(self, message: str, file: str | None = None, line: int | None = None,
                 unmapped: list[str] | None = None):
        self.file, self.line, self.unmapped = file, line, list(unmapped or [])
        where = ""
        if file:
            where = f"{file}:{line}: " if line else f"{file}: "
        super().__init__(where + message)


# base names (without prefix) tried in order for each role
_BASE = {
    "root": ["Hips", "Pelvis", "hip", "root"],
    "chest": ["Spine3", "Spine2", "Spine1", "Chest", "Spine", "thorax", "upperback"],
    "neck": ["Neck", "Neck1", "lowerneck", "neck"],
    "head": ["Head", "head"],
}
_LIMB_BASE = {
    "hip": ["{S}UpLeg", "{S}Thigh", "{s}femur", "{S}Hip"],
    "knee": ["{S}Leg", "{S}Shin", "{s}tibia", "{S}Knee"],
    "ankle": ["{S}Foot", "{s}foot", "{S}Ankle"],
    "toe": ["{S}ToeBase", "{S}Toe", "{S}Toes", "{s}toes", "{S}Toe_End"],
    "shoulder": ["{S}Arm", "{S}UpperArm", "{s}humerus", "{S}Shoulder"],
    "elbow": ["{S}ForeArm", "{S}LowerArm", "{s}radius", "{S}Elbow"],
    "wrist": ["{S}Hand", "{s}wrist", "{s}hand", "{S}Wrist"],
}
for _side, _S, _s in (("right", "Right", "r"), ("left", "Left", "l")):
    for _role, _cands in _LIMB_BASE.items():
        _BASE[f"{_side}_{_role}"] = [c.format(S=_S, s=_s) for c in _cands]


@dataclass(frozen=True)
class Preset:
    name: str
    description: str
    prefix: str  # regex matched at the start of every mapped joint name
    candidates: dict[str, list[str]] = field(default_factory=lambda: dict(_BASE))


# Daz / Poser: hip, abdomen, chest, neck, head, {s}Collar, {s}Shldr, {s}ForeArm, {s}Hand, {s}Buttock,
# {s}Thigh, {s}Shin, {s}Foot (s = r | l), as in Poser and DAZ Studio exports and the "Daz-friendly"
# BVH conversion of the CMU database; Genesis 3/8 split some bones into Bend + Twist (lThighBend,
# lShldrBend, lForearmBend) and the spine into Lower/Upper: the Bend joint drives the segment (the
# Twist joint's rotation is not transferred) and the upper spine/neck joint the chest/neck.
_DAZ = {
    "root": ["hip", "Hip", "hips"],
    "chest": ["chestUpper", "chest", "Chest", "chestLower", "abdomen2", "abdomenUpper"],
    "neck": ["neckLower", "neck", "Neck", "neckUpper"],
    "head": ["head", "Head"],
}
_DAZ_LIMB = {
    "hip": ["{s}Thigh", "{s}ThighBend"],
    "knee": ["{s}Shin"],
    "ankle": ["{s}Foot"],
    "toe": ["{s}Toe", "{s}Toes", "{s}Metatarsals"],
    "shoulder": ["{s}Shldr", "{s}ShldrBend"],
    "elbow": ["{s}ForeArm", "{s}ForearmBend", "{s}Forearm"],
    "wrist": ["{s}Hand"],
}
for _side, _s in (("right", "r"), ("left", "l")):
    for _role, _cands in _DAZ_LIMB.items():
        _DAZ[f"{_side}_{_role}"] = [c.format(s=_s) for c in _cands]

PRESETS: dict[str, Preset] = {
    "cmu": Preset("cmu", "CMU / cgspeed naming (Hips, LeftUpLeg, LeftLeg, LeftFoot, Spine1, LeftArm, ...)", ""),
    "motionbuilder": Preset("motionbuilder", "MotionBuilder naming (Character1_Hips, Character1_LeftUpLeg, ...)",
                            r"Character\d*_"),
    "mixamo": Preset("mixamo", "Mixamo naming (mixamorig:Hips, mixamorig:LeftUpLeg, ...)", r"mixamorig\d*[:_]"),
    "daz": Preset("daz", "Daz / Poser naming (hip, abdomen, chest, neck, head, rShldr, rForeArm, rThigh, rShin, "
                         "rFoot, ...)", "", dict(_DAZ)),
}

# the humanoid's own skeleton: URDF joint names drive themselves (no retargeting)
HUMANOID_JOINTS = ("chest", "neck", "right_hip", "right_knee", "right_ankle", "right_shoulder", "right_elbow",
                   "left_hip", "left_knee", "left_ankle", "left_shoulder", "left_elbow")


def is_humanoid_skeleton(names: list[str]) -> bool:
    s = set(names)
    return names[:1] == ["root"] and all(j in s for j in HUMANOID_JOINTS)


def _match_preset(preset: Preset, names: list[str]) -> dict[str, str]:
    """role -> source joint name for one preset (only roles it finds)."""
    pre = re.compile(preset.prefix) if preset.prefix else None
    by_base: dict[str, str] = {}
    for n in names:
        if pre is not None:
            m = pre.match(n)
            if not m:
                continue
            base = n[m.end():]
        else:
            base = n
        by_base.setdefault(base, n)
    out = {}
    for role, cands in preset.candidates.items():
        for c in cands:
            if c in by_base:
                out[role] = by_base[c]
                break
    return out


def detect_preset(names: list[str]) -> tuple[str, dict[str, str]]:
    """Best preset for these joint names: (preset name, role -> joint name).

    The preset covering most required roles wins; ties go to the one with a prefix (more
    specific). Returns ("humanoid", {...}) for the character's own skeleton and ("none", {})
    when nothing matches at all.
    """
    if is_humanoid_skeleton(names):
        return "humanoid", {j: j for j in ("root",) + HUMANOID_JOINTS}
    best, best_map, best_key = "none", {}, (-1, -1, -1)
    for name, p in PRESETS.items():
        m = _match_preset(p, names)
        key = (sum(r in m for r in REQUIRED_ROLES), len(m), 1 if p.prefix else 0)
        if key > best_key:
            best, best_map, best_key = name, m, key
    if best_key[0] <= 0:
        return "none", {}
    return best, best_map


def missing_roles(mapping: dict[str, str]) -> list[str]:
    miss = [r for r in REQUIRED_ROLES if r not in mapping]
    if "neck" not in mapping and "head" not in mapping:
        miss.append("neck|head")
    return miss


# what a mapping must cover: the required roles and one of neck / head (13 in all)
REQUIRED_GROUPS: tuple[str, ...] = REQUIRED_ROLES + ("neck|head",)


def mapping_coverage(mapping: dict[str, str], names: list[str] | None = None) -> dict:
    """{"required": 13, "mapped": 0..13, "unmapped": [...]}: roles mapped to joints of the file
    (`names`; a role naming a joint the file lacks is unmapped)."""
    have = {r: j for r, j in mapping.items() if names is None or j in names}
    miss = missing_roles(have)
    return {"required": len(REQUIRED_GROUPS), "mapped": len(REQUIRED_GROUPS) - len(miss), "unmapped": miss}


def load_mapping_yaml(path: str | os.PathLike) -> tuple[dict[str, str], dict]:
    """Read a user mapping: returns (role -> source joint, options {up_axis, forward_axis, name, lines}).

    Errors name the file, the line and the expected roles.
    """
    import yaml

    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
    except FileNotFoundError:
        raise MappingError("mapping file not found", file=path) from None
    try:
        node = yaml.compose(text)
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        raise MappingError(f"not valid YAML: {getattr(e, 'problem', e)}", file=path,
                           line=(mark.line + 1) if mark else None) from None
    if not isinstance(data, dict):
        raise MappingError("expected a mapping of 'role: source joint name' lines", file=path, line=1)
    lines: dict[str, int] = {}

    def collect(n):
        if isinstance(n, yaml.MappingNode):
            for k, v in n.value:
                lines[str(k.value)] = k.start_mark.line + 1
                collect(v)

    collect(node)
    options = {k: data.pop(k) for k in ("up_axis", "forward_axis", "name", "preset") if k in data}
    joints = data.pop("joints", None)
    if joints is None:
        joints = data
    elif data:
        k = next(iter(data))
        raise MappingError(f"unknown key {k!r}; expected joints, up_axis, forward_axis, name", file=path,
                           line=lines.get(k))
    if not isinstance(joints, dict):
        raise MappingError("'joints' must map roles to source joint names", file=path, line=lines.get("joints"))
    mapping = {}
    for role, src in joints.items():
        role = str(role)
        if role not in ROLES:
            raise MappingError(f"unknown role {role!r}; valid roles: {', '.join(ROLES)}", file=path,
                               line=lines.get(role))
        if not isinstance(src, str) or not src:
            raise MappingError(f"role {role!r}: expected a source joint name, got {src!r}", file=path,
                               line=lines.get(role))
        mapping[role] = src
    options["lines"] = lines
    return mapping, options
