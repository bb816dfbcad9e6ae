"""Reading a MASS model's files: the skeleton and muscle paths, metadata.txt, and the skeleton XML
(<Node>, <Body>, <Joint>) and muscle XML (<Unit>, <Waypoint>) into MassNode / MassUnit, in MASS's
world (faces +Z; `SOURCE_TO_WORLD` turns it into deficit's). Malformed input: MassFormatError.
"""
from __future__ import annotations

import difflib
import os
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deficit.skeleton.humanoid import DEFAULT_SIM_HZ, SIM_HZ_RANGE


# MASS (faces +Z, right = -X) -> deficit (faces +X, right = +Z): +90 degrees about Y
SOURCE_TO_WORLD = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])


class MassFormatError(ValueError):
    """A MASS skeleton or muscle file is malformed; the message names the file and the element."""


@dataclass
class MassNode:
    name: str
    parent: str | None
    body_type: str  # Box | Sphere | Capsule
    mass_kg: float
    size: tuple  # Box (sx, sy, sz); Sphere (r,); Capsule (r, height)
    contact: bool
    body_R: np.ndarray  # (3, 3) body orientation in the MASS world (orthonormalized)
    body_p: np.ndarray  # (3,) body centre, MASS world
    joint_type: str  # Free | Ball | Revolute | Weld
    joint_p: np.ndarray  # (3,) joint origin, MASS world
    joint_R: np.ndarray
    axis: np.ndarray | None
    lower: np.ndarray | None
    upper: np.ndarray | None
    bvh: str | None
    endeffector: bool


@dataclass
class MassUnit:
    name: str
    f0: float
    lm: float
    lt: float
    pen_angle: float
    lmax: float
    waypoints: list  # [(body, p (3,) MASS world)]


# ---------------------------------------------------------------------------------------- paths


def resolve_paths(arg: str) -> tuple[Path, Path]:
    """(skeleton xml, muscle xml) from 'DIR' or 'SKELETON.xml,MUSCLES.xml'."""
    arg = arg.strip()
    if "," in arg:
        parts = [Path(os.path.expanduser(s.strip())) for s in arg.split(",")]
        if len(parts) != 2:
            raise ValueError(f"mass:{arg}: expected a directory or two files 'human.xml,muscle.xml'")
        for f in parts:
            if not f.is_file():
                raise FileNotFoundError(f"mass:{arg}: {f} is not a file")
        return parts[0], parts[1]
    d = Path(os.path.expanduser(arg))
    if not d.is_dir():
        if d.is_file():
            raise ValueError(f"mass:{arg}: a single file was given; give the directory or 'human.xml,muscle.xml'")
        raise FileNotFoundError(f"mass:{arg}: no such directory")
    skel = d / "human.xml"
    if not skel.is_file():
        raise FileNotFoundError(f"mass:{arg}: {skel} not found (a MASS directory holds human.xml and a muscle XML)")
    cands = sorted(p for p in d.glob("muscle*.xml") if p.is_file())
    if not cands:
        raise FileNotFoundError(f"mass:{arg}: no muscle*.xml in {d}")
    if len(cands) > 1:
        meta = d / "metadata.txt"
        named = None
        if meta.is_file():
            for line in meta.read_text(errors="replace").splitlines():
                t = line.split()
                if len(t) >= 2 and t[0] == "muscle_file":
                    named = Path(t[1]).name
        pick = [c for c in cands if c.name == named]
        if not pick:
            raise ValueError(f"mass:{arg}: several muscle files ({', '.join(c.name for c in cands)}); "
                             f"name one: mass:{d}/human.xml,{d}/{cands[0].name}")
        return skel, pick[0]
    return skel, cands[0]


def read_sim_hz(meta: Path) -> float:
    """The `sim_hz N` line of a MASS metadata.txt (the rate MASS simulates the model at), else 240."""
    for lineno, line in enumerate(meta.read_text(errors="replace").splitlines(), start=1):
        t = line.split()
        if t and t[0] == "sim_hz":
            try:
                hz = float(t[1]) if len(t) >= 2 else float("nan")
            except ValueError:
                hz = float("nan")
            lo, hi = SIM_HZ_RANGE
            if not (np.isfinite(hz) and lo <= hz <= hi):
                raise MassFormatError(f"{meta}:{lineno}: sim_hz {' '.join(t[1:]) or '(missing)'}: "
                                      f"expected a physics rate in Hz between {lo:g} and {hi:g}")
            return hz
    return DEFAULT_SIM_HZ


def metadata_path(arg: str) -> Path | None:
    """metadata.txt of a 'mass:DIR' model, or None (two files given, or no metadata.txt)."""
    arg = arg.strip()
    if "," in arg:
        return None
    meta = Path(os.path.expanduser(arg)) / "metadata.txt"
    return meta if meta.is_file() else None


# -------------------------------------------------------------------------------------- parsing


def _floats(s: str | None, n: int, where: str, attr: str) -> np.ndarray:
    if s is None:
        raise MassFormatError(f"{where}: missing attribute '{attr}'")
    try:
        v = [float(x) for x in s.split()]
    except ValueError:
        raise MassFormatError(f"{where}: attribute {attr}={s!r}: expected {n} numbers") from None
    if len(v) < n:
        raise MassFormatError(f"{where}: attribute {attr}={s!r}: expected {n} numbers, got {len(v)}")
    return np.array(v[:n])


def orthonormalize(M: np.ndarray) -> np.ndarray:
    """Gram-Schmidt on the columns (MASS's Orthonormalize)."""
    u0 = M[:, 0]
    u1 = M[:, 1] - (u0 @ M[:, 1]) / (u0 @ u0) * u0
    u2 = M[:, 2] - (u0 @ M[:, 2]) / (u0 @ u0) * u0 - (u1 @ M[:, 2]) / (u1 @ u1) * u1
    return np.stack([u / np.linalg.norm(u) for u in (u0, u1, u2)], axis=1)


def _transform(elem, where: str) -> tuple[np.ndarray, np.ndarray]:
    t = elem.find("Transformation")
    if t is None:
        raise MassFormatError(f"{where}: missing <Transformation>")
    lin = _floats(t.get("linear"), 9, where + "/Transformation", "linear").reshape(3, 3)
    tr = _floats(t.get("translation"), 3, where + "/Transformation", "translation")
    R = orthonormalize(lin)
    if not np.all(np.isfinite(R)):
        raise MassFormatError(f"{where}/Transformation: linear is singular")
    return R, tr


def _xml_root(path: Path, tag: str):
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise MassFormatError(f"{path}: not valid XML: {e}") from None
    if root.tag != tag:
        raise MassFormatError(f"{path}: expected root element <{tag}>, got <{root.tag}>")
    return root


def parse_skeleton(path: Path) -> list[MassNode]:
    root = _xml_root(path, "Skeleton")
    nodes: list[MassNode] = []
    names: set[str] = set()
    for i, n in enumerate(root.findall("Node")):
        name = n.get("name")
        where = f"{path}: <Node #{i}{' name=' + repr(name) if name else ''}>"
        if not name:
            raise MassFormatError(f"{where}: missing attribute 'name'")
        if name in names:
            raise MassFormatError(f"{where}: duplicate node name")
        parent = n.get("parent", "None")
        parent = None if parent == "None" else parent
        if parent is not None and parent not in names:
            close = difflib.get_close_matches(parent, list(names), n=3)
            raise MassFormatError(f"{where}: parent {parent!r} is not a node defined before it"
                                  + (f" (did you mean {close}?)" if close else ""))
        if parent is None and nodes:
            raise MassFormatError(f"{where}: a second root (parent=\"None\"); only the first node may be the root")
        b = n.find("Body")
        if b is None:
            raise MassFormatError(f"{where}: missing <Body>")
        bw = where + "/Body"
        btype = b.get("type")
        if btype == "Box":
            size = tuple(_floats(b.get("size"), 3, bw, "size"))
        elif btype == "Sphere":
            size = (float(_floats(b.get("radius"), 1, bw, "radius")[0]),)
        elif btype == "Capsule":
            size = (float(_floats(b.get("radius"), 1, bw, "radius")[0]), float(_floats(b.get("height"), 1, bw, "height")[0]))
        else:
            raise MassFormatError(f"{bw}: type={btype!r}: expected Box, Sphere or Capsule")
        if min(size) <= 0:
            raise MassFormatError(f"{bw}: shape dimensions must be positive, got {size}")
        mass = float(_floats(b.get("mass"), 1, bw, "mass")[0])
        if not mass > 0:
            raise MassFormatError(f"{bw}: mass must be positive, got {mass}")
        bR, bp = _transform(b, bw)
        j = n.find("Joint")
        if j is None:
            raise MassFormatError(f"{where}: missing <Joint>")
        jw = where + "/Joint"
        jtype = j.get("type")
        if jtype not in ("Free", "Ball", "Revolute", "Weld"):
            raise MassFormatError(f"{jw}: type={jtype!r}: expected Free, Ball, Revolute or Weld")
        if (jtype == "Free") != (parent is None):
            raise MassFormatError(f"{jw}: the root node needs a Free joint and only the root may have one")
        jR, jp = _transform(j, jw)
        axis = lower = upper = None
        if jtype == "Revolute":
            axis = _floats(j.get("axis"), 3, jw, "axis")
            if np.linalg.norm(axis) < 1e-9:
                raise MassFormatError(f"{jw}: axis is zero")
            axis = axis / np.linalg.norm(axis)
            lower = _floats(j.get("lower"), 1, jw, "lower") if j.get("lower") is not None else None
            upper = _floats(j.get("upper"), 1, jw, "upper") if j.get("upper") is not None else None
        elif jtype == "Ball":
            lower = _floats(j.get("lower"), 3, jw, "lower") if j.get("lower") is not None else None
            upper = _floats(j.get("upper"), 3, jw, "upper") if j.get("upper") is not None else None
        if not np.allclose(jR, np.eye(3), atol=1e-6):
            # deficit's muscle layer needs world-aligned rest frames; MASS's own files all have this
            raise MassFormatError(f"{jw}/Transformation: only identity joint rotations are supported "
                                  f"(link frames must be world-aligned at the rest pose)")
        nodes.append(MassNode(name, parent, btype, mass, size, b.get("contact", "Off") == "On", bR, bp, jtype,
                              jp, jR, axis, lower, upper, j.get("bvh"), n.get("endeffector") == "True"))
        names.add(name)
    if not nodes:
        raise MassFormatError(f"{path}: no <Node> elements")
    return nodes


def parse_muscles(path: Path, body_names: list[str]) -> list[MassUnit]:
    root = _xml_root(path, "Muscle")
    units: list[MassUnit] = []
    seen: set[str] = set()
    for i, u in enumerate(root.findall("Unit")):
        name = u.get("name")
        where = f"{path}: <Unit #{i}{' name=' + repr(name) if name else ''}>"
        if not name:
            raise MassFormatError(f"{where}: missing attribute 'name'")
        if name in seen:
            raise MassFormatError(f"{where}: duplicate muscle name")
        seen.add(name)
        if not re.match(r"^[LR]_", name):
            raise MassFormatError(f"{where}: muscle names must start with L_ or R_ (the side)")
        vals = {}
        for a in ("f0", "lm", "lt"):
            vals[a] = float(_floats(u.get(a), 1, where, a)[0])
        for a in ("pen_angle", "lmax"):
            vals[a] = float(_floats(u.get(a), 1, where, a)[0]) if u.get(a) is not None else 0.0
        if not vals["f0"] > 0:
            raise MassFormatError(f"{where}: f0 must be positive, got {vals['f0']}")
        if not vals["lm"] > 0 or not 0 <= vals["lt"] < 1:
            raise MassFormatError(f"{where}: expected lm > 0 and 0 <= lt < 1, got lm={vals['lm']} lt={vals['lt']}")
        wps = []
        for k, w in enumerate(u.findall("Waypoint")):
            ww = f"{where}/<Waypoint #{k}>"
            body = w.get("body")
            if body not in body_names:
                close = difflib.get_close_matches(str(body), body_names, n=3)
                raise MassFormatError(f"{ww}: unknown body {body!r}" + (f"; did you mean {close}?" if close else ""))
            wps.append((body, _floats(w.get("p"), 3, ww, "p")))
        if len(wps) < 2:
            raise MassFormatError(f"{where}: a muscle needs at least 2 waypoints, got {len(wps)}")
        units.append(MassUnit(name, vals["f0"], vals["lm"], vals["lt"], vals["pen_angle"], vals["lmax"], wps))
    if not units:
        raise MassFormatError(f"{path}: no <Unit> elements")
    return units
