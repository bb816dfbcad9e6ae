"""Walk trajectory layer: PyBullet's trained DeepMimic policy, read without TensorFlow.

Pipeline per control tick (30 Hz):  197-d state (exactly DeepMimic's pybullet env getState)
  -> actor MLP (numpy) -> 36-d action (angle-axis targets of 8 spherical joints + 4 hinge angles)
  -> PD targets.  Per simulation step (240 Hz): stable-PD torques toward those targets on the
whole-body mass matrix (Tan et al. 2011, as pybullet_utils.pd_controller_stable does for the
floating base), clipped to DeepMimic's max forces. The torques are *returned* (desired torques for
the muscle coordinator); nothing is applied here.

Time convention: `t_s` passed to `desired_torques` / `reference_pose` is episode time (0 at
`reset`). When `reset` starts at a random phase the layer adds its own offset: reference time =
`t_start_s + t_s`.
"""
from __future__ import annotations

import os
from itertools import chain

import numpy as np

from deficit.skeleton.humanoid import humanoid_spec
from deficit.skeleton.kinematics import axis_angle_to_quat, quat_to_rotvec, rotvec_to_quat
from deficit.skeleton.kinematics import quat_conj as qconj
from deficit.skeleton.kinematics import quat_mul as qmul
from deficit.motion.deepmimic import deepmimic_motion_path, load_deepmimic_motion
from deficit.motion.trajectory import ReferenceTrajectory
from deficit.control.registry import LayerBase, PolicyError
from deficit.control.tfckpt import TensorBundle

# DeepMimic's pybullet env (humanoid_stable_pd.py / pybullet_deep_mimic_env.py), per joint:
# kp, kd, max force (N·m)
DEEPMIMIC_GAINS: dict[str, tuple[float, float, float]] = {
    "chest": (1000.0, 100.0, 200.0),
    "neck": (100.0, 10.0, 50.0),
    "right_hip": (500.0, 50.0, 200.0),
    "right_knee": (500.0, 50.0, 150.0),
    "right_ankle": (400.0, 40.0, 90.0),
    "right_shoulder": (400.0, 40.0, 100.0),
    "right_elbow": (300.0, 30.0, 60.0),
    "left_hip": (500.0, 50.0, 200.0),
    "left_knee": (500.0, 50.0, 150.0),
    "left_ankle": (400.0, 40.0, 90.0),
    "left_shoulder": (400.0, 40.0, 100.0),
    "left_elbow": (300.0, 30.0, 60.0),
}
# order of joints in the 36-d action (= order of actuated joints in PyBullet index order)
ACTION_JOINTS = [
    "chest", "neck", "right_hip", "right_knee", "right_ankle", "right_shoulder", "right_elbow",
    "left_hip", "left_knee", "left_ankle", "left_shoulder", "left_elbow",
]
STATE_SIZE = 197
DEEPMIMIC_LINK_FRICTION = 0.9  # humanoid_stable_pd.py sets lateralFriction=0.9 on every link
ACTION_SIZE = 36
NUM_LINKS = 15


def default_checkpoint_path(name: str = "humanoid3d_walk_COMenabled") -> str:
    import pybullet_data

    return os.path.join(pybullet_data.getDataPath(), "data", "policies", "humanoid3d", f"{name}.ckpt")


# ----------------------------------------------------------------------------------------------
# quaternion helpers (x, y, z, w), vectorized over leading axes


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4)."""
    u = q[..., :3]
    w = q[..., 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


# ----------------------------------------------------------------------------------------------
# the policy


class DeepMimicActor:
    """The actor of a DeepMimic PPO checkpoint: a = (MLP((s - s_mean) / s_std)) * a_std + a_mean.

    MLP: dense 1024 relu, dense 512 relu, dense 36 linear (fc_2layers_1024units). Evaluated in
    float64 (TF used float32): measured 1.0 ms against 2.1 ms per call with this machine's BLAS.
    """

    def __init__(self, checkpoint_path: str | None = None, dtype=np.float64):
        path = checkpoint_path or default_checkpoint_path()
        b = TensorBundle(path)
        g = lambda n: b.tensor(n).astype(dtype)  # noqa: E731
        self.path = path
        self.weights = [
            (g("agent/main/actor/0/dense/kernel"), g("agent/main/actor/0/dense/bias")),
            (g("agent/main/actor/1/dense/kernel"), g("agent/main/actor/1/dense/bias")),
            (g("agent/main/actor/dense/kernel"), g("agent/main/actor/dense/bias")),
        ]
        self.s_mean = g("agent/resource/s_norm/mean")
        self.s_std = g("agent/resource/s_norm/std")
        self.a_mean = g("agent/resource/a_norm/mean")
        self.a_std = g("agent/resource/a_norm/std")
        shapes = [w.shape for w, _ in self.weights]
        if shapes[0][0] != STATE_SIZE or shapes[-1][1] != ACTION_SIZE:
            raise ValueError(f"{path}: actor shapes {shapes}, expected ({STATE_SIZE}, .) ... (., {ACTION_SIZE})")
        if self.s_mean.shape != (STATE_SIZE,) or self.a_mean.shape != (ACTION_SIZE,):
            raise ValueError(f"{path}: normalizer sizes {self.s_mean.shape}, {self.a_mean.shape}")

    def __call__(self, s: np.ndarray) -> np.ndarray:
        h = (np.asarray(s, dtype=self.s_mean.dtype) - self.s_mean) / self.s_std
        (w0, b0), (w1, b1), (w2, b2) = self.weights
        h = np.maximum(h @ w0 + b0, 0.0)
        h = np.maximum(h @ w1 + b1, 0.0)
        return (h @ w2 + b2) * self.a_std + self.a_mean


def action_to_targets(action: np.ndarray) -> dict:
    """36-d action -> {joint: (4,) quaternion xyzw or float angle} (angle first, then axis)."""
    a = np.asarray(action, dtype=float)
    out, k = {}, 0
    for name in ACTION_JOINTS:
        if name.endswith(("knee", "elbow")):
            out[name] = float(a[k])
            k += 1
        else:
            out[name] = axis_angle_to_quat(a[k + 1 : k + 4], a[k])
            k += 4
    return out


# ----------------------------------------------------------------------------------------------
# the layer


class DeepMimicWalkLayer(LayerBase):
    """Trajectory layer for walking: DeepMimic policy -> PD targets (30 Hz) -> stable-PD torques.

    Parameters
    ----------
    checkpoint_path   TF checkpoint prefix (default pybullet_data's humanoid3d_walk_COMenabled)
    motion_path       DeepMimic clip (default pybullet_data's humanoid3d_walk.txt); only its
                      cycle time (phase) and the initial state come from it
    random_phase      reset at a phase drawn from the rng (else phase 0)
    init_angle_noise_rad, init_vel_noise_radps   std of the initial perturbation (per DoF)
    mass_matrix_every recompute the mass matrix (and the stable-PD system inverse) every N calls
                      (1 = every 240 Hz step, as DeepMimic; 4 = 60 Hz)
    bias_every        recompute the bias forces (inverse dynamics at zero acceleration) every N calls
    max_forces        per-joint clip of the stable-PD torques (default DeepMimic's); None = no clip
    link_friction     lateral friction set on every humanoid link at reset (DeepMimic's 0.9; the
                      URDF default 0.5 makes the policy fall in 4 of 5 seeds); None leaves it alone
    """

    name = kind = "deepmimic_walk"

    @classmethod
    def for_motion(cls, motion, config, character=None, duration_s=None):
        """DeepMimic's walk on the built-in humanoid (its clip and policy are its own, not `motion`'s)."""
        from deficit.control.policy import imported_model

        if imported_model(character) is not None:
            raise PolicyError(f"the DeepMimic walk layer drives only the built-in humanoid, not {character.name!r}")
        return cls(**config)

    def __init__(
        self,
        checkpoint_path: str | None = None,
        motion_path: str | None = None,
        control_hz: float = 30.0,
        timestep_s: float = 1.0 / 240.0,
        random_phase: bool = False,
        init_angle_noise_rad: float = 0.02,
        init_vel_noise_radps: float = 0.05,
        mass_matrix_every: int = 1,
        bias_every: int = 1,
        max_forces: dict | None | str = "deepmimic",
        gains: dict | None = None,
        link_friction: float | None = DEEPMIMIC_LINK_FRICTION,
    ):
        self.spec = humanoid_spec()
        self.actor = DeepMimicActor(checkpoint_path)
        self.motion_path = motion_path or deepmimic_motion_path("walk")
        self.reference: ReferenceTrajectory = load_deepmimic_motion(self.motion_path)
        self.control_hz = float(control_hz)
        self.timestep_s = float(timestep_s)
        self.random_phase = random_phase
        self.link_friction = link_friction
        self.init_angle_noise_rad = init_angle_noise_rad
        self.init_vel_noise_radps = init_vel_noise_radps
        self.mass_matrix_every = max(1, int(mass_matrix_every))
        self.bias_every = max(1, int(bias_every))
        gains = {**DEEPMIMIC_GAINS, **(gains or {})}
        joints = self.spec.actuated_joints
        if [j.name for j in joints] != ACTION_JOINTS:
            raise RuntimeError(f"humanoid joints {[j.name for j in joints]} differ from DeepMimic's")
        self._sph = [i for i, j in enumerate(joints) if j.kind == "spherical"]
        self._rev = [i for i, j in enumerate(joints) if j.kind == "revolute"]
        # padded 43-layout (pybullet flags=1): base 7 (pos 3 + quat 4 / lin 3 + ang 3 + pad),
        # spherical 4 (3 + pad), revolute 1
        kp43, kd43, dof_in_43, sph_slots, rev_slots = [0.0] * 7, [0.0] * 7, [], [], []
        k = 7
        for j in joints:
            kp, kd, _ = gains[j.name]
            if j.kind == "spherical":
                kp43 += [kp] * 3 + [0.0]
                kd43 += [kd] * 3 + [0.0]
                dof_in_43 += [k, k + 1, k + 2]
                sph_slots.append(k)
                k += 4
            else:
                kp43.append(kp)
                kd43.append(kd)
                dof_in_43.append(k)
                rev_slots.append(k)
                k += 1
        self._n43 = k
        self._kp43 = np.array(kp43)
        self._kd43 = np.array(kd43)
        self._dof_in_43 = np.array(dof_in_43)
        self._sph_slots = np.array(sph_slots)
        self._rev_slots = np.array(rev_slots)
        self._zero43 = [0.0] * k
        self._EJ = np.eye(k)[:, self._dof_in_43]
        self._link_ids = list(range(NUM_LINKS))
        # action layout: per joint in ACTION_JOINTS order, spherical = (angle, axis x, y, z), hinge = angle
        act_angle, act_axis, act_rev, ia = [], [], [], 0
        for j in joints:
            if j.kind == "spherical":
                act_angle.append(ia)
                act_axis.append([ia + 1, ia + 2, ia + 3])
                ia += 4
            else:
                act_rev.append(ia)
                ia += 1
        self._act_angle, self._act_axis, self._act_rev = np.array(act_angle), np.array(act_axis), np.array(act_rev)
        # dof_names positions of the spherical (8, 3) and revolute (4,) DoFs
        sph_dofs, rev_dofs, d = [], [], 0
        for j in joints:
            if j.kind == "spherical":
                sph_dofs += [d, d + 1, d + 2]
            else:
                rev_dofs.append(d)
            d += j.ndof
        self._sph_dofs = np.array(sph_dofs)
        self._rev_dofs = np.array(rev_dofs)
        self._conj32 = np.tile([-1.0, -1.0, -1.0, 1.0], len(self._sph))
        self._ndof = d
        self.kp = self._kp43[self._dof_in_43]
        self.kd = self._kd43[self._dof_in_43]
        if max_forces == "deepmimic":
            mf = {n: g[2] for n, g in gains.items()}
        else:
            mf = max_forces
        if mf is None:
            self.max_forces = None
        else:
            lim = []
            for j in joints:
                lim += [float(mf[j.name])] * j.ndof
            self.max_forces = np.array(lim)
        self._cycle_s = self.reference.duration_s
        self.t_start_s = 0.0
        self.reset_counters()

    # -- bookkeeping ----------------------------------------------------------------------------

    def reset_counters(self):
        self._next_action_t = 0.0
        self._targets = None
        self._target_sph = None  # (8, 4)
        self._target_rev = None  # (4,)
        self._calls = 0
        self._W = None
        self._WA = None
        self._h = None
        self.last_state_vector = None
        self.last_action = None

    def phase(self, t_s: float) -> float:
        return float(((self.t_start_s + t_s) / self._cycle_s) % 1.0)

    def reference_pose(self, t_s: float):
        return self.reference.pose_at(self.t_start_s + t_s)

    def reference_velocity(self, t_ref: float):
        """DeepMimic's finite-difference velocities of the segment containing t_ref (clip time).

        Returns base_lin_vel (world), base_ang_vel (world), [per actuated joint qd (child frame)].
        """
        ref = self.reference
        t = t_ref % ref.duration_s if ref.loop else min(max(t_ref, 0.0), ref.duration_s)
        dt = 1.0 / ref.fps
        i0 = min(int(np.floor(t * ref.fps)), ref.num_frames - 2)
        i1 = i0 + 1
        lin = (ref.root_pos[i1] - ref.root_pos[i0]) / dt
        ang = quat_to_rotvec(qmul(ref.root_quat[i1], qconj(ref.root_quat[i0]))) / dt
        qd = []
        for j in self.spec.actuated_joints:
            q = ref.joint_q[j.name]
            if j.kind == "spherical":
                qd.append(quat_to_rotvec(qmul(qconj(q[i0]), q[i1])) / dt)
            else:
                qd.append(float((q[i1] - q[i0]) / dt))
        return lin, ang, qd

    # -- contract -------------------------------------------------------------------------------

    def reset(self, p, body, io, rng: np.random.Generator) -> None:
        """Put the character on the reference (random phase if configured) plus a small perturbation."""
        self.reset_counters()
        if self.link_friction is not None:
            for j in range(-1, p.getNumJoints(body)):
                p.changeDynamics(body, j, lateralFriction=self.link_friction)
        self.t_start_s = float(rng.uniform(0.0, self._cycle_s)) if self.random_phase else 0.0
        pos, quat, jq = self.reference.pose_at(self.t_start_s)
        lin, ang, qd = self.reference_velocity(self.t_start_s)
        joint_q, joint_qd = [], []
        for j, v in zip(self.spec.actuated_joints, qd):
            q = jq[j.name]
            if j.kind == "spherical":
                dq = rotvec_to_quat(rng.normal(0.0, self.init_angle_noise_rad, 3))
                joint_q.append(qmul(np.asarray(q), dq))
                joint_qd.append(np.asarray(v) + rng.normal(0.0, self.init_vel_noise_radps, 3))
            else:
                joint_q.append(float(q) + float(rng.normal(0.0, self.init_angle_noise_rad)))
                joint_qd.append(float(v) + float(rng.normal(0.0, self.init_vel_noise_radps)))
        io.reset(pos, quat, joint_q, lin, ang, joint_qd)

    def state_vector(self, p, body, t_s: float) -> np.ndarray:
        """DeepMimic's 197-d state: phase, root height, 15 links x (pos, quat wxyz), 15 x (v, w).

        Link quantities are PyBullet's link (centre-of-mass frame) states, expressed relative to
        the root in the heading frame (rotation about +Y that cancels the root's yaw).
        """
        base_pos, bq = p.getBasePositionAndOrientation(body)
        x, y, z, w = bq
        # root forward axis (R @ e_x) and heading = atan2(-f_z, f_x)
        fx = 1.0 - 2.0 * (y * y + z * z)
        fz = 2.0 * (x * z - w * y)
        heading = np.arctan2(-fz, fx)
        c, sn = np.cos(-heading), np.sin(-heading)
        R = np.array([[c, 0.0, sn], [0.0, 1.0, 0.0], [-sn, 0.0, c]])
        hy, hw = np.sin(-heading / 2), np.cos(-heading / 2)
        Lh = np.array([[hw, 0, hy, 0], [0, hw, 0, hy], [-hy, 0, hw, 0], [0, -hy, 0, hw]])
        ls = p.getLinkStates(body, self._link_ids, computeLinkVelocity=1, computeForwardKinematics=1)
        arr = np.array([l[0] + l[1] + l[6] + l[7] for l in ls])  # (15, 13)
        pos_l = (arr[:, 0:3] - np.asarray(base_pos)) @ R.T
        orn_l = arr[:, 3:7] @ Lh.T
        orn_l *= np.where(orn_l[:, 3:4] < 0, -1.0, 1.0)
        vel_l = arr[:, 7:13].reshape(-1, 3) @ R.T  # lin, ang interleaved per link
        out = np.empty(STATE_SIZE)
        out[0] = self.phase(t_s)
        out[1] = base_pos[1]
        blk = out[2:107].reshape(NUM_LINKS, 7)
        blk[:, 0:3] = pos_l
        blk[:, 3] = orn_l[:, 3]
        blk[:, 4:7] = orn_l[:, 0:3]
        out[107:] = vel_l.ravel()
        return out

    def _update_targets(self, p, body, t_s):
        s = self.state_vector(p, body, t_s)
        a = np.asarray(self.actor(s), dtype=float)
        self.last_state_vector, self.last_action = s, a
        self._target_sph = axis_angle_to_quat(a[self._act_axis], a[self._act_angle])
        self._target_rev = a[self._act_rev].copy()
        self._targets = True
        # q (x) t = R(t) q for each spherical target t = (x, y, z, w)
        R = np.zeros((len(self._sph) * 4, len(self._sph) * 4))
        for k, (x, y, z, w) in enumerate(self._target_sph):
            R[4 * k : 4 * k + 4, 4 * k : 4 * k + 4] = [
                [w, z, -y, x],
                [-z, w, x, y],
                [y, -x, w, z],
                [-x, -y, -z, w],
            ]
        self._Rblk = R

    def action_targets(self) -> dict:
        """Current PD targets {joint: quaternion xyzw (4,) or hinge angle}, None before the first tick."""
        if self._targets is None:
            return None
        out = {}
        for k, i in enumerate(self._sph):
            out[ACTION_JOINTS[i]] = self._target_sph[k].copy()
        for k, i in enumerate(self._rev):
            out[ACTION_JOINTS[i]] = float(self._target_rev[k])
        return out

    def desired_torques(self, p, body, io, state, t_s: float) -> np.ndarray:
        """(28,) stable-PD torques toward the policy's current PD targets (dof_names order)."""
        if self._targets is None or t_s >= self._next_action_t - 1e-7:
            self._update_targets(p, body, t_s)
            self._next_action_t += 1.0 / self.control_hz
            while self._next_action_t <= t_s + 1e-7:
                self._next_action_t += 1.0 / self.control_hz
        return self.stable_pd(p, body, state)

    # -- stable PD ------------------------------------------------------------------------------

    def _q43(self, state):
        """pybullet's padded (flags=1) generalized position / velocity lists."""
        n = self._n43
        q43 = np.zeros(n)
        qd43 = np.zeros(n)
        q43[0:3] = state.base_pos
        q43[3:7] = state.base_quat
        qd43[0:3] = state.base_lin_vel
        qd43[3:6] = state.base_ang_vel
        for k, i in enumerate(self._sph):
            s0 = self._sph_slots[k]
            q43[s0 : s0 + 4] = state.joint_q[i]
            qd43[s0 : s0 + 3] = state.joint_qd[i]
        for k, i in enumerate(self._rev):
            q43[self._rev_slots[k]] = state.joint_q[i]
            qd43[self._rev_slots[k]] = state.joint_qd[i]
        return q43.tolist(), qd43.tolist()

    def stable_pd(self, p, body, state) -> np.ndarray:
        """Stable PD (Tan et al. 2011) on the floating-base mass matrix, as pybullet_utils does:

            qdd = (M + Kd dt)^-1 (tau_pd - c),   tau = tau_pd - Kd dt qdd,
            tau_pd = Kp (q_target - q) - Kd qd    (spherical error: child-frame rotation vector)

        M (and the inverse) are refreshed every `mass_matrix_every` calls, the bias forces c
        (gravity, Coriolis; inverse dynamics at zero acceleration) every `bias_every` calls.
        """
        k = self._calls
        self._calls += 1
        need_m = self._W is None or k % self.mass_matrix_every == 0
        need_c = need_m or k % self.bias_every == 0
        if need_m or need_c:
            q_list, qd_list = self._q43(state)
            if need_m:
                n = self._n43
                M = np.fromiter(chain.from_iterable(p.calculateMassMatrix(body, q_list, flags=1)), float, n * n)
                M = M.reshape(n, n)
                M[np.diag_indices(n)] += self._kd43 * self.timestep_s
                # rows J of (M + Kd dt)^-1 (symmetric): solve against the joint columns of I
                AinvJ = np.linalg.solve(M, self._EJ).T  # (28, 43)
                WA = (self._kd43[self._dof_in_43] * self.timestep_s)[:, None] * AinvJ
                self._WA = WA
                self._W = np.eye(len(self._dof_in_43)) - WA[:, self._dof_in_43]
            c = np.asarray(p.calculateInverseDynamics(body, q_list, qd_list, self._zero43, flags=1))
            self._h = self._WA @ c
        # PD torque in dof_names order. err_q = conj(cur) (x) target = Rblk @ conj(cur) (one matvec)
        jq = state.joint_q
        cur = np.concatenate([jq[i] for i in self._sph])  # (32,)
        e = (self._Rblk @ (cur * self._conj32)).reshape(-1, 4)
        e *= np.sign(e[:, 3:4] + 1e-300)  # shortest path: w >= 0
        v = e[:, :3]
        sn = np.sqrt((v * v).sum(axis=1))
        scale = 2.0 * np.arctan2(sn, e[:, 3]) / np.maximum(sn, 1e-12)
        scale[sn < 1e-12] = 2.0
        err = np.empty(self._ndof)
        err[self._sph_dofs] = (v * scale[:, None]).ravel()
        err[self._rev_dofs] = self._target_rev - np.array([jq[i] for i in self._rev])
        jqd = state.joint_qd
        qd = np.empty(self._ndof)
        qd[self._sph_dofs] = np.concatenate([jqd[i] for i in self._sph])
        qd[self._rev_dofs] = [jqd[i] for i in self._rev]
        pd = self.kp * err - self.kd * qd
        tau = self._W @ pd + self._h
        if self.max_forces is not None:
            tau = np.clip(tau, -self.max_forces, self.max_forces)
        return tau
