"""Plain functions behind `deficit model info` and `deficit model check`."""
from __future__ import annotations

import numpy as np

from deficit.model import Character
from deficit.skeleton.kinematics import forward_kinematics, rest_pose

# primary axes per group for `model check`: (dof on the right side, sign of the primary action)
PRIMARY_AXES = {
    "gluteus_maximus": ("right_hip.z", -1, "hip extension"),
    "gluteus_medius": ("right_hip.x", -1, "hip abduction"),
    "iliopsoas": ("right_hip.z", +1, "hip flexion"),
    "hamstrings": ("right_knee", -1, "knee flexion"),
    "quadriceps": ("right_knee", +1, "knee extension"),
    "vasti": ("right_knee", +1, "knee extension"),
    "tibialis_anterior": ("right_ankle.z", +1, "dorsiflexion"),
    "gastrocnemius": ("right_ankle.z", -1, "plantarflexion"),
    "soleus": ("right_ankle.z", -1, "plantarflexion"),
    "plantar_flexors": ("right_ankle.z", -1, "plantarflexion"),
    "shoulder_abductors": ("right_shoulder.x", -1, "shoulder abduction"),
}
CHECK_LEVELS = (1.0, 0.6, 0.2)


def model_info(character: Character) -> dict:
    spec = character.spec
    ms = character.muscles.muscles
    return {
        "model": character.name,
        "muscle_file": str(character.muscles.path),
        "muscle_file_sha256": character.muscles.sha256,
        "mass_kg": round(spec.mass_kg, 4),
        "f0_scale": character.muscles.mass_scale,
        "bodies": [{"name": b.name, "index": b.index, "mass_kg": b.mass_kg} for b in spec.bodies.values()],
        "dofs": list(spec.dof_names),
        "muscles": [{"name": m.name, "groups": m.groups, "side": m.side, "f0": round(m.f0_n, 3),
                     "f0_literature_n": m.f0_literature_n, "anchors": len(m.anchors), "source": m.source}
                    for m in ms],
        "groups": {g: character.resolve(g, "both") for g in character.groups},
    }


def _rest(character: Character):
    layer = character.muscle_layer()
    pos, rot = forward_kinematics(character.spec, np.zeros(3), np.array([0, 0, 0, 1.0]), rest_pose(character.spec))
    G, length = layer.moment_arms(pos, rot)
    st = layer.muscle_state(length, 0.0)
    return layer, G, st


def model_check(character: Character) -> dict:
    """Max torque per DoF and direction at the rest pose, full activation, at 100% and per group at 60/20%."""
    layer, G, st = _rest(character)
    names = character.muscle_names
    dofs = character.spec.dof_names
    cap = st.active_capacity_n  # at strength 1

    def max_torques(scale: np.ndarray) -> dict:
        T = G * (cap * scale)[None, :]
        return {d: {"positive": float(T[k][T[k] > 0].sum()), "negative": float(T[k][T[k] < 0].sum())}
                for k, d in enumerate(dofs)}

    out: dict = {"model": character.name, "pose": "rest", "full_strength": max_torques(np.ones(len(names))),
                 "groups": {}}
    for g in character.groups:
        members = character.resolve(g, "both")
        idx = [names.index(m) for m in members]
        entry: dict = {"muscles": members, "levels": {}}
        for lvl in CHECK_LEVELS[1:]:
            s = np.ones(len(names))
            s[idx] = lvl
            entry["levels"][str(lvl)] = max_torques(s)
        right = [names.index(m) for m in character.resolve(g, "right")]
        if g in PRIMARY_AXES:
            dof, sign, action = PRIMARY_AXES[g]
            k = dofs.index(dof)
            entry["primary_axis"] = {"dof": dof, "action": action,
                                     "moment_arms_m": {names[i]: float(G[k, i]) for i in right},
                                     "mean_moment_arm_m": float(np.mean([sign * G[k, i] for i in right]))}
        else:
            # the DoF where the group's summed |moment arm| is largest
            k = int(np.argmax(np.abs(G[:, right]).sum(1)))
            entry["primary_axis"] = {"dof": dofs[k], "moment_arms_m": {names[i]: float(G[k, i]) for i in right}}
        out["groups"][g] = entry
    return out
