"""The built-in character: PyBullet's DeepMimic humanoid, loaded as DeepMimic loads it.

Conventions (used everywhere in deficit):
    world      Y up, gravity (0, -9.81, 0), ground plane y = 0 (DeepMimic's setup).
    character  faces +X at zero root rotation; its right side is +Z.
    bodies     "base" (floating base, ~0 kg) carries "root" (the pelvis, link 0, fixed to base),
               then chest, neck, {right,left}_{hip,knee,ankle} (thigh, shank, foot) and
               {right,left}_{shoulder,elbow,wrist} (upper arm, forearm, hand).
    joints     spherical joints: quaternion (x, y, z, w) of the child frame in the parent frame;
               their velocity and generalized force are 3-vectors in the *child* frame
               (measured: PyBullet reports the relative angular velocity in the child frame).
               Revolute joints (knees, elbows) rotate about local +Z; flexion is negative.
    lengths    metres, after DeepMimic's globalScaling = 0.25.
"""
from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

GLOBAL_SCALING = 0.25  # DeepMimic loads humanoid.urdf at quarter scale
GRAVITY_MPS2 = 9.81
DEFAULT_SIM_HZ = 240.0  # DeepMimic's simulation rate (characters may set their own: Character.sim_hz)
DEFAULT_TIMESTEP_S = 1.0 / DEFAULT_SIM_HZ
SIM_HZ_RANGE = (60.0, 10000.0)  # physics rates a character or an episode may ask for
STANDING_PELVIS_M = 0.889540  # the humanoid's (DeepMimic's) base height standing, feet on the ground
DEFAULT_SOLVER_ITERATIONS = 10  # as DeepMimic sets; PyBullet's default 50 halves speed

URDF_RELPATH = "humanoid/humanoid.urdf"
LINK_FRICTION = 0.9  # lateral friction of every humanoid link, as DeepMimic sets it
# the foot: box centre (0.045, -0.0225, 0), size (0.177, 0.055, 0.09) in the ankle (foot) link frame
FOOT_BODIES = ("right_ankle", "left_ankle")  # the bodies allowed to touch the ground
SOLE_POINT_M = np.array([0.045, -0.05, 0.0])  # middle of the sole in the foot frame
SOLE_HALF_M = np.array([0.0885, 0.045])  # half length (x) and half width (z) of the sole
# Torsional ("spinning") friction of the soles. PyBullet touches the ground in 1-4 points, and a point
# transmits no moment about the contact normal, so a foot standing on its heel or toe edge (landing,
# pushing off) can spin freely, which a sole cannot: its contact is a patch. A circular patch of
# radius r under uniform pressure resists twisting up to (2/3) mu r N (Coulomb friction integrated over
# the disc; e.g. K. L. Johnson, Contact Mechanics, 1985, ch. 7); Bullet's limit per contact point is
# (foot spinning x ground mu + ground spinning x foot mu) N = 0.02 x 0.9 N = 0.018 m x N, i.e. r = 3 cm,
# a heel's or a forefoot's patch. Measured (issue 16, muscle_whole_body balance at calibration 1 with
# activation dynamics): the feet's spins on an edge ended 3 of 10 episodes; README "Foot contact".
FOOT_SPINNING_FRICTION_M = 0.02


def pybullet_data_path() -> str:
    import pybullet_data

    return pybullet_data.getDataPath()


def humanoid_urdf_path() -> str:
    path = os.path.join(pybullet_data_path(), URDF_RELPATH)
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: pybullet_data has no humanoid.urdf (is pybullet==3.2.7 installed?)")
    return path


@dataclass(frozen=True)
class JointSpec:
    """One URDF joint of the humanoid; `index` is PyBullet's joint/link index."""

    name: str
    index: int
    kind: str  # "spherical" | "revolute" | "fixed"
    parent: str  # parent body name
    child: str  # child body name (= joint name in this URDF)
    origin_m: np.ndarray  # (3,) joint origin in the parent link frame, scaled
    axis: np.ndarray  # (3,) for revolute joints, local axis

    @property
    def ndof(self) -> int:
        return {"spherical": 3, "revolute": 1, "fixed": 0}[self.kind]


@dataclass(frozen=True)
class BodySpec:
    name: str
    index: int  # PyBullet link index, -1 for the base
    mass_kg: float
    com_m: np.ndarray  # (3,) centre of mass in the link frame
    shape: str  # "sphere" | "capsule" | "box" | "none"
    shape_size_m: tuple  # sphere (r,), capsule (length, r) along local y, box (sx, sy, sz)
    shape_origin_m: np.ndarray  # (3,) collision shape centre in the link frame


@dataclass(frozen=True)
class HumanoidSpec:
    """Static description of the humanoid read from the URDF (no PyBullet connection)."""

    bodies: dict[str, BodySpec]
    joints: list[JointSpec]  # in PyBullet index order (15 joints)
    dof_names: list[str] = field(default_factory=list)  # e.g. "right_hip.x", "right_knee"

    @property
    def actuated_joints(self) -> list[JointSpec]:
        return [j for j in self.joints if j.ndof > 0]

    @property
    def mass_kg(self) -> float:
        return float(sum(b.mass_kg for b in self.bodies.values()))

    def joint(self, name: str) -> JointSpec:
        for j in self.joints:
            if j.name == name:
                return j
        raise KeyError(f"unknown joint {name!r}; valid: {[j.name for j in self.joints]}")

    def parent_of(self, body: str) -> str | None:
        for j in self.joints:
            if j.child == body:
                return j.parent
        return None

    def ancestors(self, body: str) -> list[str]:
        """Bodies from `body` up to the base, `body` included."""
        out = [body]
        while (p := self.parent_of(out[-1])) is not None:
            out.append(p)
        return out


def _vec(s: str | None) -> np.ndarray:
    return np.array([float(v) for v in (s or "0 0 0").split()], dtype=float)


@lru_cache(maxsize=1)
def humanoid_spec() -> HumanoidSpec:
    """Parse humanoid.urdf into a HumanoidSpec, lengths scaled by GLOBAL_SCALING."""
    s = GLOBAL_SCALING
    path = humanoid_urdf_path()
    with open(path, "rb") as fh:  # the shipped file ends in a NUL byte
        root = ET.fromstring(fh.read().replace(b"\x00", b""))
    link_elems = {l.get("name"): l for l in root.findall("link")}
    joints: list[JointSpec] = []
    for i, je in enumerate(root.findall("joint")):
        kind = je.get("type")
        kind = {"continuous": "revolute"}.get(kind, kind)
        org = je.find("origin")
        axis_e = je.find("axis")
        joints.append(
            JointSpec(
                name=je.get("name"),
                index=i,
                kind=kind,
                parent=je.find("parent").get("link"),
                child=je.find("child").get("link"),
                origin_m=_vec(org.get("xyz") if org is not None else None) * s,
                axis=_vec(axis_e.get("xyz")) if axis_e is not None else np.array([1.0, 0, 0]),
            )
        )
    index_of = {"base": -1} | {j.child: j.index for j in joints}
    bodies: dict[str, BodySpec] = {}
    for name, le in link_elems.items():
        inertial = le.find("inertial")
        mass = float(inertial.find("mass").get("value")) if inertial is not None else 0.0
        com = _vec(inertial.find("origin").get("xyz")) * s if inertial is not None else np.zeros(3)
        shape, size, sorg = "none", (), np.zeros(3)
        col = le.find("collision")
        if col is not None:
            g = col.find("geometry")
            o = col.find("origin")
            sorg = _vec(o.get("xyz") if o is not None else None) * s
            if (e := g.find("sphere")) is not None:
                shape, size = "sphere", (float(e.get("radius")) * s,)
            elif (e := g.find("capsule")) is not None:
                shape, size = "capsule", (float(e.get("length")) * s, float(e.get("radius")) * s)
            elif (e := g.find("box")) is not None:
                shape, size = "box", tuple(_vec(e.get("size")) * s)
        bodies[name] = BodySpec(name, index_of[name], mass, com, shape, size, sorg)
    return HumanoidSpec(bodies=bodies, joints=joints, dof_names=dof_names_of(joints))


def dof_names_of(joints: list[JointSpec]) -> list[str]:
    """Generalized-coordinate names: NAME.x/.y/.z (child-frame axes) for ball joints, NAME for hinges."""
    out: list[str] = []
    for j in joints:
        if j.kind == "spherical":
            out += [f"{j.name}.x", f"{j.name}.y", f"{j.name}.z"]
        elif j.kind == "revolute":
            out.append(j.name)
    return out


# ----------------------------------------------------------------------------------------------
# PyBullet world


def make_world(p, timestep_s: float = DEFAULT_TIMESTEP_S, solver_iterations: int = DEFAULT_SOLVER_ITERATIONS):
    """Configure a connected pybullet client `p` (a BulletClient or the module) and add the ground.

    Returns the plane's body id.
    """
    p.resetSimulation()
    p.setAdditionalSearchPath(pybullet_data_path())
    p.setGravity(0.0, -GRAVITY_MPS2, 0.0)
    p.setTimeStep(timestep_s)
    p.setPhysicsEngineParameter(numSolverIterations=solver_iterations, deterministicOverlappingPairs=1)
    # DeepMimic's y-up ground: the z-up implicit plane rotated by -90 degrees about x
    quat = p.getQuaternionFromEuler([-np.pi / 2, 0.0, 0.0])
    plane = p.loadURDF("plane_implicit.urdf", [0, 0, 0], quat, useMaximalCoordinates=True)
    p.changeDynamics(plane, -1, lateralFriction=0.9)
    return plane


def load_humanoid(p, base_pos=(0.0, STANDING_PELVIS_M, 0.0), base_quat=(0, 0, 0, 1)) -> int:
    """Load the humanoid with every joint motor disabled (muscles are the only actuators)."""
    flags = p.URDF_MAINTAIN_LINK_ORDER | p.URDF_USE_SELF_COLLISION_EXCLUDE_ALL_PARENTS
    body = p.loadURDF(
        humanoid_urdf_path(), list(base_pos), list(base_quat), globalScaling=GLOBAL_SCALING,
        useFixedBase=False, flags=flags,
    )
    p.changeDynamics(body, -1, linearDamping=0, angularDamping=0)
    for link in range(-1, p.getNumJoints(body)):
        # DeepMimic sets 0.9 on every link (URDF default 0.5); its walk policy needs it (measured:
        # with 0.5 it falls in 4 of 5 seeds within 10 s, with 0.9 it walks 5 of 5)
        p.changeDynamics(body, link, lateralFriction=LINK_FRICTION)
    for link in range(p.getNumJoints(body)):
        if p.getJointInfo(body, link)[12].decode() in FOOT_BODIES:
            p.changeDynamics(body, link, spinningFriction=FOOT_SPINNING_FRICTION_M)
    disable_motors(p, body)
    return body


def disable_motors(p, body: int) -> None:
    """Turn off PyBullet's default joint motors (velocity motors on revolute, position on spherical)."""
    for j in range(p.getNumJoints(body)):
        kind = p.getJointInfo(body, j)[2]
        p.changeDynamics(body, j, linearDamping=0, angularDamping=0, jointDamping=0)
        if kind == p.JOINT_SPHERICAL:
            p.setJointMotorControlMultiDof(
                body, j, p.POSITION_CONTROL, targetPosition=[0, 0, 0, 1], positionGain=0,
                velocityGain=0, force=[0, 0, 0],
            )
        elif kind == p.JOINT_REVOLUTE:
            p.setJointMotorControl2(body, j, p.VELOCITY_CONTROL, targetVelocity=0, force=0)
