"""The imported MASS model: `MassModel` (spec, muscles, URDF, MASS's BVH rule `pose_from_bvh`),
`build_mass_model` (skeleton -> HumanoidSpec in deficit's world) and `mass_character` (--model mass:PATH).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from deficit.skeleton.humanoid import DEFAULT_SIM_HZ, BodySpec, HumanoidSpec, JointSpec, dof_names_of
from deficit.model.inspect import PRIMARY_AXES  # the humanoid's DoF names and signs: the import rotates the model to them
from deficit.muscles.muscleset import MuscleSetFile
from .files import (
    SOURCE_TO_WORLD, MassNode, MassUnit, metadata_path, parse_muscles, parse_skeleton, read_sim_hz, resolve_paths,
)
from .muscles import build_muscle_set
from .urdf import BASE_MASS_KG, _hash_inputs, _write_urdf, cache_dir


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


def build_mass_model(arg: str) -> MassModel:
    skel_path, mus_path = resolve_paths(arg)
    nodes = parse_skeleton(skel_path)
    body_names = [n.name for n in nodes]
    units = parse_muscles(mus_path, body_names)
    sha = _hash_inputs(skel_path, mus_path)
    W = SOURCE_TO_WORLD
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

    mfile, notes = build_muscle_set(nodes, units, origin, root, skel_path, mus_path, sha)

    bvh_map = {n.name: n.bvh for n in nodes if n.bvh}
    urdf = cache_dir() / "mass" / sha / "character.urdf"
    if not urdf.exists():
        _write_urdf(urdf, nodes, spec, origin, root, sha, skel_path, mus_path)
    meta = metadata_path(arg)
    return MassModel(skel_path, mus_path, sha, nodes, units, spec, mfile, urdf, base_pos, bvh_map,
                     [n.name for n in nodes if n.endeffector], origin, notes, meta,
                     read_sim_hz(meta) if meta is not None else DEFAULT_SIM_HZ)


def mass_character(arg: str):
    """The Character for 'mass:ARG' (ARG without the prefix)."""
    from .. import Character

    m = build_mass_model(arg)
    return Character(name=f"mass:{arg}", spec=m.spec, muscles=m.muscles, source=m, base_pos=m.base_pos,
                     primary_axes=PRIMARY_AXES, sim_hz=m.sim_hz)
