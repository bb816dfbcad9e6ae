"""Importer for Lee et al. 2019 (MASS) characters: `--model mass:PATH`.

PATH is a directory holding `human.xml` and one muscle XML (`muscle*.xml`; with several, the one
named in the directory's `metadata.txt` `muscle_file` line), or the two files comma-separated
(skeleton first). Nothing of a MASS model ships with deficit: the files are read where the user
keeps them and the generated URDF goes to a cache outside the package:
`$DEFICIT_CACHE/mass/<sha256 of both inputs>/` (default `~/.cache/deficit`).

What is read, and how (the rules of MASS's DART builder and muscle code, re-implemented):
    skeleton   <Node name parent> with <Body type=Box|Sphere|Capsule mass size|radius,height>
               and a world <Transformation linear (row-major) translation> (orthonormalized column by
               column, Gram-Schmidt, as MASS does), and <Joint type=Free|Ball|Revolute|Weld> with a
               world <Transformation>, `axis` (revolute), `lower`/`upper`, `bvh`.
               Free root -> PyBullet floating base ("base", 0.1 g) with the root body fixed to it as
               link 0 (as deficit's humanoid); Ball -> spherical; Revolute -> revolute about the
               file's axis (rotated, and negated when its largest component is negative: MASS's
               knee +X becomes +Z, flexion negative, as the humanoid's knee); Weld -> fixed.
               Revolute limits become URDF limits (passive constraints, as DART enforces them in
               MASS); PyBullet has no spherical limits, so Ball limits are recorded but not
               enforced. No joint damping (MASS's DART joints have 0.4), no motors (disabled at load).
    frames     each link frame sits at its parent joint's origin with zero rotation at the rest
               pose (deficit's muscle layer assumes world-aligned rest frames); the collision box
               keeps the body's orientation (collision origin rpy) and mass/inertia are the box's.
               Every body gets its collision box, but as in MASS only contact="On" bodies (feet and
               toes) collide; a fall of the others is seen from their bounding boxes.
    world      MASS characters face +Z with their right at -X; deficit's convention is facing +X
               with the right at +Z (Y up in both). The importer rotates the whole model by +90°
               about Y (`SOURCE_TO_WORLD`); lengths, masses, moment arms are unchanged.
               BVH clips are converted with the same rotation (`MassModel.pose_from_bvh`).
    muscles    <Unit name f0 lm lt pen_angle lmax> with <Waypoint body p(world, rest pose)>.
               First and last waypoint: on their body. Intermediate waypoints (MASS's LBS rule):
               the body whose parent-joint origin is nearest (over all bodies) is found; if that
               distance d is below 0.08 m, the waypoint is blended between that body (weight
               1/sqrt(d)) and its parent body (weight 1/sqrt(d_parent), d_parent = distance to the
               parent's own joint origin), normalized; the root alone when the nearest joint is the
               root's. Otherwise it stays on the body the file names. (As in MASS the file's body is
               then ignored, even when the nearest joint belongs to another limb.)
               Normalized length: MASS computes l_mt = l / l_mt0 (rest length), l_m = l_mt - lt and
               f_l(l_m / lm); deficit's eq. 23 l̄ = (l / l_ori - l_Tnorm) / l_MTnorm is the same with
               l_Tnorm = lt and l_MTnorm = lm. f0 is taken as is (no mass scaling, calibration 1).
               pen_angle and lmax are read but, as in MASS, unused.
    names      "L_Gluteus_Medius1" -> muscle "gluteus_medius1_l" (base name gluteus_medius1, side
               left), groups: its family ("gluteus_medius", trailing digits dropped) plus the
               functional groups of `FAMILY_GROUPS`. `source` keeps the MASS name.
"""
from __future__ import annotations

import difflib
import hashlib
import json
import os
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from deficit.skeleton.humanoid import DEFAULT_SIM_HZ, LINK_FRICTION, SIM_HZ_RANGE, BodySpec, HumanoidSpec, JointSpec, disable_motors, dof_names_of
from deficit.muscles.muscleset import MuscleDef, MuscleSetFile

LBS_RADIUS_M = 0.08  # MASS: intermediate waypoints closer than this to a joint origin are blended
BASE_MASS_KG = 1e-4  # the floating base carrying the root body (as humanoid.urdf's "base")
# MASS (faces +Z, right = -X) -> deficit (faces +X, right = +Z): +90 degrees about Y
SOURCE_TO_WORLD = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
URDF_VERSION = 4  # bump when the generated URDF changes (part of the cache key)

# MASS node -> deficit joint name (joint names give the DoF names, e.g. "right_hip.x")
JOINT_NAMES = {
    "Pelvis": "root", "Spine": "abdomen", "Torso": "chest", "Neck": "neck", "Head": "head",
    "FemurR": "right_hip", "TibiaR": "right_knee", "TalusR": "right_ankle",
    "FootThumbR": "right_toes_medial", "FootPinkyR": "right_toes_lateral",
    "FemurL": "left_hip", "TibiaL": "left_knee", "TalusL": "left_ankle",
    "FootThumbL": "left_toes_medial", "FootPinkyL": "left_toes_lateral",
    "ShoulderR": "right_clavicle", "ArmR": "right_shoulder", "ForeArmR": "right_elbow", "HandR": "right_wrist",
    "ShoulderL": "left_clavicle", "ArmL": "left_shoulder", "ForeArmL": "left_elbow", "HandL": "left_wrist",
}

# muscle family (snake case, trailing digits dropped) -> functional groups besides the family itself
FAMILY_GROUPS = {
    "gluteus_maximus": ["hip_extensors"],
    "gluteus_medius": ["hip_abductors"],
    "gluteus_minimus": ["hip_abductors"],
    "tensor_fascia_lata": ["hip_abductors"],
    "psoas_major": ["iliopsoas", "hip_flexors"],
    "iliacus": ["iliopsoas", "hip_flexors"],
    "semimembranosus": ["hamstrings", "hip_extensors", "knee_flexors"],
    "semitendinosus": ["hamstrings", "hip_extensors", "knee_flexors"],
    "bicep_femoris_longus": ["hamstrings", "biceps_femoris", "hip_extensors", "knee_flexors"],
    "bicep_femoris_short": ["biceps_femoris", "knee_flexors"],
    "rectus_femoris": ["quadriceps", "hip_flexors", "knee_extensors"],
    "vastus_medialis": ["quadriceps", "vasti", "knee_extensors"],
    "vastus_lateralis": ["quadriceps", "vasti", "knee_extensors"],
    "vastus_intermedius": ["quadriceps", "vasti", "knee_extensors"],
    "tibialis_anterior": ["dorsiflexors"],
    "gastrocnemius_lateral_head": ["gastrocnemius", "gastrocnemius_lateralis", "plantar_flexors", "triceps_surae"],
    "gastrocnemius_medial_head": ["gastrocnemius", "gastrocnemius_medialis", "plantar_flexors", "triceps_surae"],
    "soleus": ["plantar_flexors", "triceps_surae"],
    "supraspinatus": ["shoulder_abductors", "rotator_cuff"],
    "deltoid": ["shoulder_abductors"],
    "trapezius": ["shoulder_abductors", "scapular"],
    "serratus_anterior": ["shoulder_abductors", "scapular"],
    "infraspinatus": ["rotator_cuff"],
    "subscapularis": ["rotator_cuff"],
    "bicep_brachii_long_head": ["biceps", "elbow_flexors"],
    "bicep_brachii_short_head": ["biceps", "elbow_flexors"],
    "brachialis": ["elbow_flexors"],
    "brachioradialis": ["elbow_flexors"],
    "triceps_long_head": ["triceps", "elbow_extensors"],
    "triceps_lateral_head": ["triceps", "elbow_extensors"],
    "triceps_medial_head": ["triceps", "elbow_extensors"],
    "adductor_brevis": ["hip_adductors"],
    "adductor_longus": ["hip_adductors"],
    "adductor_magnus": ["hip_adductors"],
    "gracilis": ["hip_adductors", "knee_flexors"],
    "pectineus": ["hip_adductors", "hip_flexors"],
    "peroneus_brevis": ["peronei"],
    "peroneus_longus": ["peronei"],
    "peroneus_tertius": ["peronei"],
}
COMPOSITE_GROUPS = {
    "quadriceps_femoris": ["quadriceps"],
    "hamstrings_all": ["hamstrings", "biceps_femoris"],
}

# primary axes of the thesis groups in deficit's frame: the same DoF names and signs as the humanoid's
# (deficit/model/inspect.py), because the import rotates the model and flips the knee axis to +Z
from deficit.model.inspect import PRIMARY_AXES  # noqa: E402  (same DoF names and signs as the humanoid)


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


# ------------------------------------------------------------------------------------ the model


def _snake(s: str) -> str:
    return re.sub(r"_+", "_", s.strip().lower())


def muscle_family(base: str) -> str:
    return re.sub(r"\d+$", "", base)


def lbs_blend(nodes: list[MassNode], body: str, p: np.ndarray, intermediate: bool,
              radius: float = LBS_RADIUS_M) -> list[tuple[str, float]]:
    """MASS's anchor rule: [(body, weight)] for a waypoint at world position p (rest pose)."""
    if not intermediate:
        return [(body, 1.0)]
    d = np.array([np.linalg.norm(p - n.joint_p) for n in nodes])
    i = int(np.argmin(d))
    if d[i] >= radius:
        return [(body, 1.0)]
    out = [(nodes[i].name, 1.0 / np.sqrt(max(d[i], 1e-12)))]
    if nodes[i].parent is not None:
        k = [n.name for n in nodes].index(nodes[i].parent)
        out.append((nodes[k].name, 1.0 / np.sqrt(max(d[k], 1e-12))))
    tot = sum(w for _, w in out)
    return [(b, w / tot) for b, w in out]


def _rpy(R: np.ndarray) -> tuple[float, float, float]:
    """URDF rpy (R = Rz(y) Ry(p) Rx(r)) of a rotation matrix."""
    from scipy.spatial.transform import Rotation

    if np.linalg.det(R) < 0:  # a reflected box is the same box
        R = R.copy()
        R[:, 2] *= -1
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gimbal lock: scipy still returns an exact decomposition
        e = Rotation.from_matrix(R).as_euler("xyz")  # extrinsic x, y, z = Rz Ry Rx
    if not np.allclose(Rotation.from_euler("xyz", e).as_matrix(), R, atol=1e-6):
        raise RuntimeError("rpy decomposition failed")
    return float(e[0]), float(e[1]), float(e[2])


def _box_inertia(m: float, s) -> np.ndarray:
    sx, sy, sz = s
    return m / 12.0 * np.array([sy * sy + sz * sz, sx * sx + sz * sz, sx * sx + sy * sy])


def _shape_inertia(node: MassNode) -> np.ndarray:
    m = node.mass_kg
    if node.body_type == "Box":
        return _box_inertia(m, node.size)
    if node.body_type == "Sphere":
        return np.full(3, 0.4 * m * node.size[0] ** 2)
    r, h = node.size  # capsule along local z (DART and URDF): cylinder + two hemispheres, approximated
    ixx = m * (3 * r * r + h * h) / 12.0
    return np.array([ixx, ixx, 0.5 * m * r * r])


def cache_dir() -> Path:
    return Path(os.environ.get("DEFICIT_CACHE") or os.path.expanduser("~/.cache/deficit"))


@dataclass
class MassModel:
    skeleton_path: Path
    muscle_path: Path
    sha256: str  # of both input files (and the URDF generator version)
    nodes: list[MassNode]
    units: list[MassUnit]
    spec: HumanoidSpec
    muscles: MuscleSetFile
    urdf_path: Path
    base_pos: tuple  # rest-pose base position with the lowest collision point on the ground
    bvh_map: dict  # MASS node name -> BVH joint name
    end_effectors: list
    link_origin_world: dict  # body -> rest-pose link origin, deficit world, relative to the base
    notes: list = field(default_factory=list)
    metadata_path: Path | None = None  # the directory's metadata.txt, when there is one
    sim_hz: float = DEFAULT_SIM_HZ  # physics rate: metadata.txt's sim_hz (MASS: 600), else 240

    # ---------------------------------------------------------------- BVH (MASS's BVH rules)
    def pose_from_bvh(self, bvh, frame: int, ground_offset: np.ndarray | None = None):
        """(base_pos, base_quat, joint_q) of one frame of a MASS-format BVH clip, in deficit's world.

        As MASS: each mapped body's joint takes its BVH joint's local rotation (channels composed in
        file order), the root translation is the BVH root position x 0.01 (cm -> m) with frame 0's
        height removed (so the first frame stands at the rest height, as MASS's GetTargetPositions
        does), revolute joints take the axis component of the rotation's axis-angle vector, and
        unmapped joints stay at zero. Quaternions are (x, y, z, w).
        """
        from scipy.spatial.transform import Rotation

        W = SOURCE_TO_WORLD
        root = self.nodes[0]
        rname = self.bvh_map.get(root.name)
        if rname is None:
            raise ValueError(f"{self.skeleton_path}: the root node has no bvh name")
        names = bvh.names() if callable(getattr(bvh, "names", None)) else bvh.names
        missing = [b for b in self.bvh_map.values() if b not in names]
        if missing:
            raise ValueError(f"BVH has no joint(s) {missing} named in {self.skeleton_path}")
        rots = {}
        for b in set(self.bvh_map.values()):
            q = bvh.local_quats(bvh.index(b))[frame]
            rots[b] = Rotation.from_quat(q).as_matrix()
        ri = bvh.index(rname)
        tr = bvh.local_translations(ri)
        pos = 0.01 * np.asarray(tr[frame], dtype=float)
        pos[1] -= 0.01 * float(tr[0][1])
        pelvis_world = W @ (root.joint_p + pos)
        base_pos = np.array(self.base_pos) + pelvis_world - W @ root.joint_p
        Rb = W @ rots[rname] @ W.T
        base_quat = Rotation.from_matrix(Rb).as_quat()
        joint_q = []
        for j in self.spec.actuated_joints:
            bname = self.bvh_map.get(j.child)
            R = np.eye(3) if bname is None else W @ rots[bname] @ W.T
            if j.kind == "spherical":
                joint_q.append(Rotation.from_matrix(R).as_quat())
            else:
                aa = Rotation.from_matrix(R).as_rotvec()
                v = float(aa @ j.axis)
                joint_q.append((v + np.pi) % (2 * np.pi) - np.pi)
        return base_pos, base_quat, joint_q


def _hash_inputs(skel: Path, mus: Path) -> str:
    h = hashlib.sha256()
    for f in (skel, mus):
        h.update(f.read_bytes())
        h.update(b"\0")
    h.update(f"deficit-mass-urdf-v{URDF_VERSION}".encode())
    return h.hexdigest()


def build_mass_model(arg: str) -> MassModel:
    skel_path, mus_path = resolve_paths(arg)
    nodes = parse_skeleton(skel_path)
    body_names = [n.name for n in nodes]
    units = parse_muscles(mus_path, body_names)
    sha = _hash_inputs(skel_path, mus_path)
    W = SOURCE_TO_WORLD
    by_name = {n.name: n for n in nodes}
    root = nodes[0]

    # link frames: at the parent joint's origin, world-aligned; positions relative to the root joint
    origin = {n.name: W @ (n.joint_p - root.joint_p) for n in nodes}
    # lowest collision point at the rest pose -> base height
    lowest = np.inf
    for n in nodes:
        c = W @ (n.body_p - root.joint_p)
        R = W @ n.body_R
        if n.body_type == "Box":
            half = np.abs(R) @ (np.asarray(n.size) / 2)
            lowest = min(lowest, c[1] - half[1])
        elif n.body_type == "Sphere":
            lowest = min(lowest, c[1] - n.size[0])
        else:
            r, h = n.size
            lowest = min(lowest, c[1] - abs(R[1, 2]) * h / 2 - r)
    base_pos = (0.0, float(-lowest), 0.0)

    # ---- spec (PyBullet order: base, root body as link 0 (fixed), then the nodes in file order)
    joints = [JointSpec("root", 0, "fixed", "base", root.name, np.zeros(3), np.array([1.0, 0, 0]))]
    idx = {root.name: 0}
    used_names = {"root"}
    for n in nodes[1:]:
        jname = JOINT_NAMES.get(n.name, n.name)
        if jname in used_names:
            jname = n.name
        used_names.add(jname)
        kind = {"Ball": "spherical", "Revolute": "revolute", "Weld": "fixed"}[n.joint_type]
        axis = W @ n.axis if n.axis is not None else np.array([1.0, 0, 0])
        if n.axis is not None and axis[np.argmax(np.abs(axis))] < 0:
            axis = -axis  # e.g. MASS's knee axis +X becomes -Z: use +Z (flexion negative, as the humanoid's)
        i = len(joints)
        idx[n.name] = i
        joints.append(JointSpec(jname, i, kind, n.parent, n.name, origin[n.name] - origin[n.parent], axis))
    bodies = {"base": BodySpec("base", -1, BASE_MASS_KG, np.zeros(3), "none", (), np.zeros(3))}
    for n in nodes:
        c = W @ (n.body_p - root.joint_p) - origin[n.name]
        size = tuple(float(v) for v in n.size)
        shape = {"Box": "box", "Sphere": "sphere", "Capsule": "capsule"}[n.body_type]
        if shape == "capsule":
            size = (size[1], size[0])  # BodySpec: (length, r)
        bodies[n.name] = BodySpec(n.name, idx[n.name], n.mass_kg, c, shape, size, c)
    spec = HumanoidSpec(bodies=bodies, joints=joints, dof_names=dof_names_of(joints))

    # ---- muscles
    mfile = MuscleSetFile(path=mus_path, data={"format": "MASS muscle XML", "skeleton": str(skel_path),
                                               "units": len(units)}, sha256=sha)
    for u in units:
        side = "left" if u.name.startswith("L_") else "right"
        base = _snake(u.name[2:])
        fam = muscle_family(base)
        groups = [fam] + [g for g in FAMILY_GROUPS.get(fam, []) if g != fam]
        blend, anchors = [], []
        nw = len(u.waypoints)
        for k, (body, p) in enumerate(u.waypoints):
            entries = lbs_blend(nodes, body, p, 0 < k < nw - 1)
            pw = W @ (p - root.joint_p)
            ent = [(b, pw - origin[b], float(w)) for b, w in entries]
            blend.append(ent)
            anchors.append((ent[0][0], ent[0][1]))  # MASS applies an anchor's force to this body
        mfile.muscles.append(MuscleDef(
            name=f"{base}_{'l' if side == 'left' else 'r'}", base_name=base, side=side, groups=groups,
            f0_n=u.f0, f0_literature_n=u.f0, l_tnorm=u.lt, l_mtnorm=u.lm, anchors=anchors,
            source=f"MASS {u.name} ({mus_path.name})", blend=blend))
        for g in groups:
            members = mfile.group_members.setdefault(g, [])
            if base not in members:
                members.append(base)
    for g, parts in COMPOSITE_GROUPS.items():
        names: list[str] = []
        for part in parts:
            names += [b for b in mfile.group_members.get(part, []) if b not in names]
        if names and g not in mfile.group_members:
            mfile.group_members[g] = names

    notes = []
    for u in units:
        for k, (body, p) in enumerate(u.waypoints[1:-1], start=1):
            ent = lbs_blend(nodes, body, p, True)
            if body not in [b for b, _ in ent]:
                notes.append(f"{u.name} waypoint {k}: file body {body}, blended on {[b for b, _ in ent]} (MASS rule)")

    bvh_map = {n.name: n.bvh for n in nodes if n.bvh}
    urdf = cache_dir() / "mass" / sha / "character.urdf"
    if not urdf.exists():
        _write_urdf(urdf, nodes, spec, origin, root, sha, skel_path, mus_path)
    meta = metadata_path(arg)
    return MassModel(skel_path, mus_path, sha, nodes, units, spec, mfile, urdf, base_pos, bvh_map,
                     [n.name for n in nodes if n.endeffector], origin, notes, meta,
                     read_sim_hz(meta) if meta is not None else DEFAULT_SIM_HZ)


# ------------------------------------------------------------------------------------------ URDF


def _write_urdf(path: Path, nodes, spec: HumanoidSpec, origin, root, sha, skel_path, mus_path) -> None:
    W = SOURCE_TO_WORLD
    f = lambda v: " ".join(f"{float(x):.9g}" for x in v)  # noqa: E731
    out = ['<?xml version="1.0"?>',
           f'<!-- generated by deficit from {skel_path} and {mus_path} (sha256 {sha}); not for redistribution -->',
           '<robot name="mass_character">',
           '  <link name="base"><inertial><origin xyz="0 0 0" rpy="0 0 0"/>'
           f'<mass value="{BASE_MASS_KG}"/><inertia ixx="{BASE_MASS_KG}" ixy="0" ixz="0" iyy="{BASE_MASS_KG}" iyz="0" izz="{BASE_MASS_KG}"/>'
           '</inertial></link>']
    jspec = {j.child: j for j in spec.joints}
    for n in nodes:
        c = W @ (n.body_p - root.joint_p) - origin[n.name]
        Rb = W @ n.body_R
        rpy = _rpy(Rb)
        # inertia in the link frame, off-diagonal terms dropped: PyBullet expresses a spherical joint's
        # rotation in the child's inertial frame, so a rotated inertial frame (rpy) would make its joint
        # quaternions disagree with the link frames (measured: 6 cm FK error at the knee). MASS's boxes
        # are near axis permutations of the link frame, so the dropped terms are small.
        I = np.diag(Rb @ np.diag(_shape_inertia(n)) @ Rb.T)
        if n.body_type == "Box":
            geom = f'<box size="{f(n.size)}"/>'
        elif n.body_type == "Sphere":
            geom = f'<sphere radius="{n.size[0]:.9g}"/>'
        else:
            geom = f'<capsule radius="{n.size[0]:.9g}" length="{n.size[1]:.9g}"/>'
        out.append(f'  <link name="{n.name}">')
        out.append(f'    <inertial><origin xyz="{f(c)}" rpy="0 0 0"/><mass value="{n.mass_kg:.9g}"/>'
                   f'<inertia ixx="{I[0]:.9g}" ixy="0" ixz="0" iyy="{I[1]:.9g}" iyz="0" izz="{I[2]:.9g}"/></inertial>')
        out.append(f'    <collision><origin xyz="{f(c)}" rpy="{f(rpy)}"/><geometry>{geom}</geometry></collision>')
        out.append(f'    <visual><origin xyz="{f(c)}" rpy="{f(rpy)}"/><geometry>{geom}</geometry></visual>')
        out.append('  </link>')
        j = jspec[n.name]
        jtype = {"fixed": "fixed", "spherical": "spherical", "revolute": "revolute"}[j.kind]
        out.append(f'  <joint name="{j.name}" type="{jtype}"><parent link="{j.parent}"/><child link="{n.name}"/>'
                   f'<origin xyz="{f(j.origin_m)}" rpy="0 0 0"/>')
        if j.kind != "fixed":
            out.append(f'    <axis xyz="{f(j.axis)}"/>')  # spherical: unused, silences PyBullet's warning
        if j.kind == "revolute":
            lo = float(n.lower[0]) if n.lower is not None else -np.pi
            hi = float(n.upper[0]) if n.upper is not None else np.pi
            if float(j.axis @ (W @ n.axis)) < 0:  # axis flipped at import: angles change sign
                lo, hi = -hi, -lo
            out.append(f'    <limit lower="{lo:.9g}" upper="{hi:.9g}" effort="0" velocity="100"/>')
        out.append('  </joint>')
    out.append('</robot>')
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    tmp.write_text("\n".join(out) + "\n")
    os.replace(tmp, path)
    (path.parent / "inputs.json").write_text(json.dumps({"skeleton": str(skel_path), "muscles": str(mus_path),
                                                         "sha256": sha}, indent=1))


def load_urdf_character(p, model: MassModel, base_pos=None, base_quat=(0, 0, 0, 1)) -> int:
    """Load the generated URDF into PyBullet with every joint motor disabled."""
    if not model.urdf_path.exists():
        _write_urdf(model.urdf_path, model.nodes, model.spec, model.link_origin_world, model.nodes[0],
                    model.sha256, model.skeleton_path, model.muscle_path)
    flags = p.URDF_MAINTAIN_LINK_ORDER | p.URDF_USE_INERTIA_FROM_FILE
    body = p.loadURDF(str(model.urdf_path), list(base_pos if base_pos is not None else model.base_pos),
                      list(base_quat), useFixedBase=False, flags=flags)
    n = p.getNumJoints(body)
    if n != len(model.spec.joints):
        raise RuntimeError(f"{model.urdf_path}: PyBullet loaded {n} joints, expected {len(model.spec.joints)}")
    for j in model.spec.joints:
        info = p.getJointInfo(body, j.index)
        if info[12].decode() != j.child:
            raise RuntimeError(f"{model.urdf_path}: link {j.index} is {info[12].decode()}, expected {j.child}")
    p.changeDynamics(body, -1, linearDamping=0, angularDamping=0)
    for link in range(-1, n):
        p.changeDynamics(body, link, lateralFriction=LINK_FRICTION)
    # as MASS: only bodies with contact="On" (the feet) collide; the others have no contact at all
    # (a shank box reaches 4 cm from the ground at toe-off in MASS's own walk). Falls of those bodies
    # are seen by the recorder from their bounding boxes (deficit.model.rig.Rig.fall_bodies).
    for j in model.spec.joints:
        if not _node(model, j.child).contact:
            p.setCollisionFilterGroupMask(body, j.index, 0, 0)
    disable_motors(p, body)
    return body


def _node(model: MassModel, name: str) -> MassNode:
    for nd in model.nodes:
        if nd.name == name:
            return nd
    raise KeyError(name)


def mass_character(arg: str):
    """The Character for 'mass:ARG' (ARG without the prefix)."""
    from . import Character

    m = build_mass_model(arg)
    return Character(name=f"mass:{arg}", spec=m.spec, muscles=m.muscles, source=m, base_pos=m.base_pos,
                     primary_axes=PRIMARY_AXES, sim_hz=m.sim_hz)
