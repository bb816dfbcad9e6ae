"""The skeleton of a character: bodies, joints and their kinematics and dynamics (no muscles).

    humanoid   the skeleton spec (HumanoidSpec, BodySpec, JointSpec) and the DeepMimic humanoid's URDF
    kinematics forward kinematics, quaternion helpers (the one home of both)
    dynamics   Kinematics: point Jacobians, whole-body mass matrix, bias forces (numba)
    state      StateIO: reading and setting a character's state in PyBullet, applying joint torques

The lowest stage: it imports nothing else of deficit.
"""
