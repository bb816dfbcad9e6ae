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


def assert_wrapped_moment_arms_match_fd(layer, spec, poses, n_engaged, fd_moment_arms, min_engaged=1):
    """At every pose (with at least `min_engaged` wraps engaged, n_engaged(pos, rot) counting them) the
    layer's analytic moment arms equal finite differences of its path lengths (fd_moment_arms) to 1e-6 m."""
    for q in poses:
        pos, rot = frames(spec, q)
        assert n_engaged(pos, rot) >= min_engaged
        G, _ = layer.moment_arms(pos, rot)
        G_fd = fd_moment_arms(layer, spec, q)
        assert np.abs(G - G_fd).max() < 1e-6, np.abs(G - G_fd).max()


def assert_compiled_step_matches_numpy(ref, fast, spec, poses, n_engaged, a):
    """The compiled per-step pass (fast.step_fast) gives the numpy path's (ref.step) lengths and torques
    at every pose, each with at least one wrap engaged (n_engaged(pos, rot) counting them)."""
    from scipy.spatial.transform import Rotation

    for q in poses:
        pos, rot = frames(spec, q)
        assert n_engaged(pos, rot) >= 1
        quat = Rotation.from_matrix(rot).as_quat()
        t1, s1 = ref.step(pos, rot, a, 1 / 240)
        t2, s2 = fast.step_fast(pos, quat, a, 1 / 240)
        assert np.allclose(s1.length_m, s2.length_m, atol=1e-12)
        assert np.allclose(t1, t2, rtol=1e-9, atol=1e-8), np.abs(t1 - t2).max()
