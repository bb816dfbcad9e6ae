import numpy as np

from deficit.skeleton.kinematics import axis_angle_to_quat, forward_kinematics


def random_pose(spec, rng, scale=0.6):
    """Random joint configuration (rotations up to ~`scale` rad; knees flexed, elbows flexed)."""
    q = []
    for j in spec.actuated_joints:
        if j.kind == "spherical":
            q.append(axis_angle_to_quat(rng.normal(size=3), rng.uniform(0, scale)))
        elif "knee" in j.name:
            q.append(-rng.uniform(0.05, 1.5))
        else:
            q.append(rng.uniform(0.05, 1.5))
    return q


def frames(spec, q, base_pos=(0.1, 0.9, -0.2), base_quat=(0.0, 0.0, 0.0, 1.0)):
    return forward_kinematics(spec, np.asarray(base_pos), np.asarray(base_quat), q)
