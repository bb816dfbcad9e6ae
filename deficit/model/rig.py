"""Rig: the roles a character's bodies and joints play for the controllers and the outcome checks.

Controllers and the recorder never name bodies of one particular skeleton; they ask the rig:

    rig = rig_for(character)
    rig.foot["right"]          body that carries the right sole (the humanoid's "right_ankle", MASS's "TalusR")
    rig.foot_bodies            every body allowed to touch the ground (feet and toes)
    rig.leg_joints["left"]     (hip, knee, ankle) joint names of the left leg, root to foot
    rig.end_effectors          bodies whose position relative to the pelvis measures tracking
    rig.sole_point, sole_half  sole centre in the foot's link frame and the sole's half length/width
    rig.kp, rig.kd             PD gains per DoF (spec.dof_names order)

Two rigs exist: the built-in humanoid's (DeepMimic's gains and the foot box of humanoid.urdf) and
one built from a Lee 2019 (MASS) model (foot = talus box plus the toe boxes; gains scaled by mass).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from deficit.skeleton.humanoid import FOOT_BODIES, SOLE_HALF_M, SOLE_POINT_M, STANDING_PELVIS_M, HumanoidSpec

DEFAULT_FALL_HEIGHT_M = 0.55  # humanoid pelvis height below which it has fallen (standing: 0.88 m)


def fall_height_m(rig, override: float | None = None) -> float:
    """The pelvis height below which the character has fallen (episodes, the torque-only runner and
    training rollouts all use it): `override` if given, else DEFAULT_FALL_HEIGHT_M scaled by the
    character's standing pelvis height (the humanoid's ratio is exactly 1)."""
    if override is not None:
        return override
    return DEFAULT_FALL_HEIGHT_M * (rig.pelvis_height_m / STANDING_PELVIS_M)

# DeepMimic's PD gains for the humanoid (humanoid3d character file), per joint class
KP = {"chest": 1000, "neck": 100, "hip": 500, "knee": 500, "ankle": 400, "shoulder": 400, "elbow": 300}
KD = {"chest": 100, "neck": 10, "hip": 50, "knee": 50, "ankle": 40, "shoulder": 40, "elbow": 30}
HUMANOID_MASS_KG = 45.0  # the humanoid the gains were tuned for (DeepMimic's, at scale 0.25)

# realistic caps for a 45 kg body, N·m (brief); per DoF: deficit.sim.torque_only.torque_limit_vector
REALISTIC_LIMITS = {"chest": 80, "neck": 20, "hip": 90, "knee": 80, "ankle": 60, "shoulder": 40, "elbow": 20}

# joint names of other skeletons -> the humanoid's gain class (MASS: deficit.model.mass.importer.JOINT_NAMES)
GAIN_CLASS = {"abdomen": "chest", "chest": "chest", "neck": "neck", "head": "neck", "clavicle": "chest",
              "shoulder": "shoulder", "elbow": "elbow", "wrist": "wrist", "hip": "hip", "knee": "knee",
              "ankle": "ankle", "medial": "toes", "lateral": "toes"}
EXTRA_KP = {"wrist": 60, "toes": 60}
EXTRA_KD = {"wrist": 6, "toes": 6}
SIDES = ("right", "left")


def joint_kind(joint: str) -> str:
    """'right_hip' -> 'hip', 'right_toes_medial' -> 'medial', 'chest' -> 'chest'."""
    return joint.split("_")[-1]


@dataclass
class Rig:
    spec: HumanoidSpec
    name: str
    foot: dict  # side -> body carrying the sole
    foot_bodies: tuple  # bodies allowed to touch the ground
    shank: dict  # side -> body
    thigh: dict  # side -> body
    leg_joints: dict  # side -> (hip, knee, ankle) joint names
    trunk_bodies: tuple
    end_effectors: tuple
    sole_point: np.ndarray  # (3,) sole centre in the foot link frame
    sole_half: np.ndarray  # (2,) half length (forward, x) and half width (z)
    leg_length_m: float  # hip to sole at the rest pose
    gain_class: dict  # joint name -> class
    kp: np.ndarray = field(default=None)
    kd: np.ndarray = field(default=None)
    pelvis_height_m: float = 0.0  # rest-pose pelvis (link 0) height with the feet on the ground
    gain_scale: float = 1.0  # gains and realistic torque caps relative to the 45 kg humanoid's
    fall_bodies: tuple = ()  # bodies without ground collision whose bounding box reaching the ground is a fall

    @property
    def dof_joint(self) -> list[str]:
        return [d.split(".")[0] for d in self.spec.dof_names]

    def leg_dofs(self, side: str) -> np.ndarray:
        """DoF indices (in spec.dof_names order) of the side's hip, knee and ankle, hip first."""
        joints = set(self.leg_joints[side])
        return np.array([i for i, j in enumerate(self.dof_joint) if j in joints])

    def sole_corners(self) -> np.ndarray:
        """(4, 3) sole corners in the foot link frame."""
        hx, hz = self.sole_half
        return np.array([self.sole_point + np.array([sx * hx, 0.0, sz * hz]) for sx in (-1, 1) for sz in (-1, 1)])


def _gains(spec: HumanoidSpec, gain_class: dict, scale: float):
    kp, kd = [], []
    for d in spec.dof_names:
        c = gain_class[d.split(".")[0]]
        kp.append({**KP, **EXTRA_KP}[c] * scale)
        kd.append({**KD, **EXTRA_KD}[c] * scale)
    return np.array(kp, dtype=float), np.array(kd, dtype=float)


def humanoid_rig(spec: HumanoidSpec) -> Rig:
    gain_class = {j.name: joint_kind(j.name) for j in spec.actuated_joints}
    rig = Rig(
        spec=spec, name="humanoid",
        foot={s: f"{s}_ankle" for s in SIDES}, foot_bodies=FOOT_BODIES,
        shank={s: f"{s}_knee" for s in SIDES}, thigh={s: f"{s}_hip" for s in SIDES},
        leg_joints={s: (f"{s}_hip", f"{s}_knee", f"{s}_ankle") for s in SIDES},
        trunk_bodies=("root", "chest", "neck"),
        end_effectors=("right_wrist", "left_wrist", "right_ankle", "left_ankle", "neck"),
        sole_point=SOLE_POINT_M.copy(), sole_half=SOLE_HALF_M.copy(),
        leg_length_m=0.85, gain_class=gain_class, pelvis_height_m=STANDING_PELVIS_M,
    )
    rig.kp, rig.kd = _gains(spec, gain_class, 1.0)
    return rig


def mass_rig(model) -> Rig:
    """The rig of an imported MASS model (deficit.model.mass.importer.MassModel)."""
    from deficit.model.mass.files import SOURCE_TO_WORLD as W

    spec = model.spec
    child = {j.name: j.child for j in spec.joints}
    need = [f"{s}_{k}" for s in SIDES for k in ("hip", "knee", "ankle", "wrist")] + ["chest", "neck"]
    missing = [n for n in need if n not in child]
    if missing:
        raise ValueError(f"{model.skeleton_path}: no node maps to joint(s) {missing}; the rig needs a pelvis, "
                         "two legs (femur, tibia, talus) and two arms")
    root = model.nodes[0]
    nodes = {n.name: n for n in model.nodes}
    origin = model.link_origin_world  # rest-pose link origins relative to the root joint
    foot = {s: child[f"{s}_ankle"] for s in SIDES}
    toes = {s: [j.child for j in spec.joints if j.parent == foot[s]] for s in SIDES}

    def corners(n):  # rest-pose world box corners (relative to the root joint)
        c = W @ (n.body_p - root.joint_p)
        R = W @ n.body_R
        h = np.asarray(n.size, float) / 2 if n.body_type == "Box" else np.full(3, float(n.size[0]))
        return np.array([c + R @ (h * np.array([a, b, d])) for a in (-1, 1) for b in (-1, 1) for d in (-1, 1)])

    # sole: bottom of the talus box, from its heel to the toe joints (toes are stiffly PD-held)
    s0 = "right"
    tal = corners(nodes[foot[s0]])
    o = origin[foot[s0]]
    x_lo = float(tal[:, 0].min())
    x_hi = max([float(tal[:, 0].max())] + [float(origin[t][0]) for t in toes[s0]])
    z_lo, z_hi = float(tal[:, 2].min()), float(tal[:, 2].max())
    bottom = min(float(c[:, 1].min()) for n in [foot[s0]] + toes[s0] for c in [corners(nodes[n])])
    sole_point = np.array([0.5 * (x_lo + x_hi), bottom, 0.5 * (z_lo + z_hi)]) - o
    # width: the talus box's own horizontal half-extent across the foot (its bounding box in the
    # world is wider because the box is turned out ~12 degrees; a centre of pressure allowed there
    # rolls the foot onto its edge)
    tnode = nodes[foot[s0]]
    Rt = W @ tnode.body_R
    half_t = np.asarray(tnode.size, float) / 2
    across = np.abs(Rt[2, :])  # how much each box axis points across the foot (world z)
    half_w = float(half_t[np.argmax(across * (np.abs(Rt[1, :]) < 0.5))])
    sole_half = np.array([0.5 * (x_hi - x_lo), min(half_w, 0.5 * (z_hi - z_lo))])
    # mirror for the left foot: the rig uses one sole point; check the model is symmetric enough
    oL = origin[foot["left"]]
    talL = corners(nodes[foot["left"]])
    zc_L = 0.5 * (float(talL[:, 2].min()) + float(talL[:, 2].max())) - oL[2]
    if abs(zc_L + sole_point[2]) > 0.01:
        raise ValueError(f"{model.skeleton_path}: left and right feet are not mirror images (sole centres "
                         f"{sole_point[2]:+.3f} / {zc_L:+.3f} m)")
    sole_point[2] = 0.0  # symmetric: centre the sole on the ankle's sagittal line
    leg_length = float(origin[child["right_hip"]][1] - (o[1] + sole_point[1] + 0.0))
    gain_class = {j.name: GAIN_CLASS.get(joint_kind(j.name), "chest") for j in spec.actuated_joints}
    trunk = tuple(child[n] for n in ("root", "abdomen", "chest", "neck", "head") if n in child)
    ee = (child["right_wrist"], child["left_wrist"], foot["right"], foot["left"], child.get("head", child["neck"]))
    rig = Rig(
        spec=spec, name="mass", foot=foot,
        foot_bodies=tuple(b for s in SIDES for b in [foot[s]] + toes[s]),
        shank={s: child[f"{s}_knee"] for s in SIDES}, thigh={s: child[f"{s}_hip"] for s in SIDES},
        leg_joints={s: (f"{s}_hip", f"{s}_knee", f"{s}_ankle") for s in SIDES},
        trunk_bodies=trunk, end_effectors=ee, sole_point=sole_point, sole_half=sole_half,
        leg_length_m=leg_length, gain_class=gain_class, pelvis_height_m=float(model.base_pos[1]),
        gain_scale=spec.mass_kg / HUMANOID_MASS_KG,
        # MASS's contact="Off" bodies do not collide; all but the shanks (their boxes reach 4 cm from
        # the ground at toe-off in MASS's walk) count as fallen when their box reaches the ground
        fall_bodies=tuple(n.name for n in model.nodes if not n.contact and n.name not in
                          {child[f"{s}_knee"] for s in SIDES}),
    )
    rig.kp, rig.kd = _gains(spec, gain_class, rig.gain_scale)
    return rig


def rig_for(character) -> Rig:
    """The rig of a deficit Character (the built-in humanoid or an imported MASS model)."""
    if character is None or character.source is None:
        from deficit.skeleton.humanoid import humanoid_spec

        return humanoid_rig(character.spec if character is not None else humanoid_spec())
    return mass_rig(character.source)
