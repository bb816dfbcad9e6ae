"""Tracking controller (trajectory layer) for balance, jumping jacks and any user clip.

Desired joint torques, every physics step (240 Hz; a MASS model's own rate), are the sum of
  1. stable PD (Tan et al. 2011) toward the reference pose, on the whole-body mass matrix of the
     floating base (our own, deficit.skeleton.dynamics; cached for `mass_matrix_every` steps):
     tau = [M (M + dt Kd)^-1 (Kp (q_ref - q - dt qd) + Kd (qd_ref - qd))]_actuated;
  2. gravity compensation of every joint that is not in a supporting leg (its subtree's weight);
  3. balance through the supporting legs (Coros et al. 2010, "virtual model"): a centre-of-mass
     force F = m (g + a_ff + Kp e_c + Kd e_v), the COM target expressed relative to the actual
     feet, its implied centre of pressure clamped to the support, the load split between the feet
     by that centre of pressure, each foot's share mapped to its leg by the transpose of a
     foot-rooted COM Jacobian; a pelvis pitch/roll torque (damped with the trunk's angular
     velocity) through the stance hips; each ankle's torque clamped so its centre of pressure
     stays on the sole.
  4. jumps (clip contacts say both feet are off the ground): the push is the reference's
     constant-acceleration COM profile fed forward in F; the whole-body angular momentum about
     the COM is damped through the centre of pressure (ground moment (cop - c) x F = -am_gain L,
     on by default for clips with flight phases; with it the take-off pitch momentum is small
     and the body does not rotate forward in flight); in flight no gravity compensation, stiffer
     leg gains, and foot placement: the hip targets are rotated so the feet land where the
     predicted landing COM needs them.
  5. walks (looping clips without flight): SIMBICON swing-foot placement; everything the clip
     says in world coordinates (COM offsets and velocities, pelvis orientation, swing thigh) is
     asked in the character's heading frame, so the walk may turn instead of fighting its own
     heading; the whole-body yaw momentum about the COM is steered toward the clip's
     (dL_ref/dt + yaw_gain (L_ref - L)) by opposite horizontal forces at the two soles in double
     support and through the stance chain, capped at yaw_max_nm_per_kg, in single support.

No external or root forces: the torques returned are the only actuation.
"""
from __future__ import annotations

import time

import numpy as np

from deficit.skeleton.dynamics import (
    GRAVITY, Kinematics, cross3, inertia_from_pybullet, quat_conj, quat_mul, quat_to_mat, quat_to_rotvec,
    rotvec_to_quat, state_velocity,
)
from deficit.model.rig import REALISTIC_LIMITS, Rig, humanoid_rig, rig_for  # noqa: F401 (REALISTIC_LIMITS re-exported)
from deficit.skeleton.humanoid import SOLE_POINT_M, humanoid_spec
from deficit.motion.trajectory import ReferenceTrajectory

SIM_HZ = 240.0  # the rate before reset() reads the world's time step
SOLE_POINT = SOLE_POINT_M  # the built-in humanoid's (the rig holds every character's own)


def _mat_to_quat(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat()


def _heading(R: np.ndarray) -> float:
    """Heading (rad about +Y) of a frame: the angle of its +X axis in the ground plane."""
    return float(np.arctan2(-R[2, 0], R[0, 0]))


def _rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def torque_limit_vector(limits: dict | None = None, rig: Rig | None = None) -> np.ndarray:
    """Per-dof caps from {'hip': 90, ...} (joint class) or {'right_hip': 90, ...} (default: the humanoid)."""
    return (rig or humanoid_rig(humanoid_spec())).torque_limits(limits)


class _Resampled:
    """The reference sampled at the simulation rate with velocities, COM and end effectors."""

    def __init__(self, ref: ReferenceTrajectory, kin: Kinematics, rig: Rig, hz: float = SIM_HZ):
        self.hz = hz
        self.act = kin.act
        n = int(round(ref.duration_s * hz)) + 1
        self.n = n
        act = kin.act
        self._order = None
        self.sph = [j.name for j in act if j.kind == "spherical"]
        self.rev = [j.name for j in act if j.kind == "revolute"]
        self.root_pos = np.zeros((n, 3))
        self.root_quat = np.zeros((n, 4))
        self.q_sph = np.zeros((n, len(self.sph), 4))
        self.q_rev = np.zeros((n, len(self.rev)))
        for i in range(n):
            rp, rq, jq = ref.pose_at(i / hz)
            self.root_pos[i], self.root_quat[i] = rp, rq
            for k, name in enumerate(self.sph):
                self.q_sph[i, k] = jq[name]
            for k, name in enumerate(self.rev):
                self.q_rev[i, k] = jq[name]
        for k in range(len(self.sph)):
            q = self.q_sph[:, k]
            for i in range(1, n):
                if np.dot(q[i], q[i - 1]) < 0:
                    q[i] = -q[i]
        # velocities: spherical child-frame angular velocity, central differences
        qn = np.concatenate([self.q_sph[1:], self.q_sph[-1:]])
        qp = np.concatenate([self.q_sph[:1], self.q_sph[:-1]])
        dq = quat_mul(quat_conj(qp), qn)
        steps = np.full(n, 2.0)
        steps[0] = steps[-1] = 1.0
        self.w_sph = quat_to_rotvec(dq) * (hz / steps)[:, None, None]
        self.w_rev = np.gradient(self.q_rev, 1.0 / hz, axis=0) if n > 1 else np.zeros_like(self.q_rev)
        # contacts at sim rate (nearest clip frame)
        if ref.contacts is not None:
            idx = np.clip(np.round(np.arange(n) / hz * ref.fps).astype(int), 0, ref.num_frames - 1)
            self.contacts = np.asarray(ref.contacts, bool)[idx]
        else:
            self.contacts = np.ones((n, 2), bool)
        # next take-off (first flight index after i, or -1)
        air = ~self.contacts.any(axis=1)
        self.next_flight = np.full(n, -1)
        nxt = -1
        for k in range(n - 1, -1, -1):
            if air[k] and (k == 0 or not air[k - 1]):
                nxt = k
            self.next_flight[k] = nxt if not air[k] else -1
        # kinematics of the reference
        self.com = np.zeros((n, 3))
        self.ee = np.zeros((n, len(rig.end_effectors), 3))
        self.soles = np.zeros((n, 2, 3))
        ee_idx = [kin.body_index[b] for b in rig.end_effectors]
        foot_idx = [kin.body_index[rig.foot[s]] for s in ("right", "left")]
        self.joint_lists = []
        for i in range(n):
            F = kin.fk(self.root_pos[i], self.root_quat[i], self.joint_list(i))
            self.com[i] = F.com_total
            self.ee[i] = F.pos[ee_idx]
            for s, b in enumerate(foot_idx):
                self.soles[i, s] = F.pos[b] + F.R[b] @ rig.sole_point
        # smooth velocities/accelerations: cubic splines through the clip's own frames
        from scipy.interpolate import make_interp_spline

        tf = np.arange(ref.num_frames) / ref.fps
        ts = np.arange(n) / hz
        com_f = np.array([kin.fk(ref.root_pos[f], ref.root_quat[f], {k: ref.joint_q[k][f] for k in ref.joint_q}).com_total
                          for f in range(ref.num_frames)])
        deg = 3 if ref.num_frames > 3 else 1
        cutoff = getattr(ref, "lowpass_hz", None)
        for attr, data in (("com", com_f), ("root", np.asarray(ref.root_pos, float))):
            if cutoff and ref.num_frames > 12:
                # mocap: velocities and accelerations of the low-passed trajectory (biomechanics'
                # usual 6 Hz Butterworth, zero lag); differentiating raw 120 fps markers gave 3 g
                # of pelvis acceleration on MASS's walk and made the character bounce
                from scipy.signal import butter, filtfilt

                b_, a_ = butter(2, cutoff / (0.5 * ref.fps))
                data = filtfilt(b_, a_, data, axis=0, padtype="odd")
            sp = make_interp_spline(tf, data, k=deg, axis=0)
            setattr(self, attr + "_vel", sp.derivative(1)(ts))
            setattr(self, attr + "_acc", sp.derivative(2)(ts) if deg > 1 else np.zeros((n, 3)))

    def joint_list(self, i: int) -> list:
        if self._order is None:
            self._order = [(j.kind == "spherical", (self.sph if j.kind == "spherical" else self.rev).index(j.name))
                           for j in self.act]
        return [self.q_sph[i, k] if is_s else float(self.q_rev[i, k]) for is_s, k in self._order]

    def index(self, t_s: float) -> int:
        return int(min(max(round(t_s * self.hz), 0), self.n - 1))


class TrackingLayer:
    """Trajectory layer: PD tracking of a reference + balance feedback through the stance legs."""

    name = "tracking"

    def __init__(
        self,
        reference: ReferenceTrajectory,
        gain_scale: float = 1.0,
        flight_gain_scale: float = 3.0,
        com_kp: float = 60.0,
        com_kd: float = 14.0,
        height_kp: float = 150.0,
        height_kd: float = 25.0,
        orient_kp: float = 300.0,
        orient_kd: float = 30.0,
        mass_matrix_every: int = 4,
        init_noise_rad: float = 0.02,
        init_vel_noise: float = 0.05,
        foot_placement: bool = True,
        cop_margin: float = 0.01,
        contact_height_m: float = 0.02,
        late_takeoff_s: float = 0.08,
        placement_kv: float = 0.08,
        placement_gain: float = 1.5,
        am_gain: float | None = None,
        early_takeoff: float = 0.0,
        drift_gain: float | None = None,
        drift_vmax: float = 0.05,
        place_abs: float = 0.5,
        place_abs_max: float = 0.03,
        corner_contact: bool = True,
        swing_cd: float | None = None,
        swing_cv: float | None = None,
        swing_max_rad: float = 0.4,
        walking: bool | None = None,
        heading_frame: bool | None = None,
        yaw_gain: float | None = None,
        yaw_max_nm_per_kg: float = 0.2,
        character=None,
    ):
        self.reference = reference
        self.name = f"tracking:{reference.name}"
        self.params = dict(
            gain_scale=gain_scale, flight_gain_scale=flight_gain_scale, com_kp=com_kp, com_kd=com_kd,
            height_kp=height_kp, height_kd=height_kd, orient_kp=orient_kp, orient_kd=orient_kd,
            mass_matrix_every=mass_matrix_every, init_noise_rad=init_noise_rad, init_vel_noise=init_vel_noise,
            foot_placement=foot_placement, cop_margin=cop_margin, contact_height_m=contact_height_m,
            late_takeoff_s=late_takeoff_s, placement_kv=placement_kv, placement_gain=placement_gain,
            am_gain=am_gain, early_takeoff=early_takeoff, drift_gain=drift_gain, drift_vmax=drift_vmax,
            place_abs=place_abs, place_abs_max=place_abs_max, corner_contact=corner_contact,
            swing_cd=swing_cd, swing_cv=swing_cv, swing_max_rad=swing_max_rad, walking=walking,
            heading_frame=heading_frame, yaw_gain=yaw_gain, yaw_max_nm_per_kg=yaw_max_nm_per_kg,
        )
        if walking is None:  # a looping clip without flight phases
            walking = bool(getattr(reference, "loop", False)) and not self._has_flight(reference)
        self.params["walking"] = walking
        if heading_frame is None:  # walking: the clip's world quantities follow the character's heading
            self.params["heading_frame"] = walking
        if yaw_gain is None:  # walking: whole-body yaw momentum tracks the clip's
            self.params["yaw_gain"] = 60.0 if walking else 0.0
        if swing_cd is None:  # SIMBICON-style swing-foot placement: walking clips only
            self.params["swing_cd"] = 0.5 if walking else 0.0
        if swing_cv is None:
            self.params["swing_cv"] = 0.2 if walking else 0.0
        if am_gain is None:  # angular-momentum damping through the centre of pressure: jumps only
            c = reference.contacts
            self.params["am_gain"] = 25.0 if self._has_flight(reference) else 0.0
        if drift_gain is None:  # pull back toward the clip's absolute position: jumps only
            self.params["drift_gain"] = 0.7 if self._has_flight(reference) else 0.0
        self.character = character
        self.rig = rig_for(character)
        self.spec = self.rig.spec
        self.kin = Kinematics(self.spec)
        self.nd = len(self.spec.dof_names)
        self._ref = None
        self._set_rate(SIM_HZ)
        self._setup_gains()

    def _set_rate(self, hz: float) -> None:
        """Control (= physics) rate: the stable PD predicts one physics step ahead."""
        self.control_hz = float(hz)
        self.dt = 1.0 / self.control_hz

    @staticmethod
    def _has_flight(reference) -> bool:
        c = reference.contacts
        return c is not None and not np.asarray(c, bool).any(axis=1).all()

    # ------------------------------------------------------------------------------------------
    def _setup_gains(self):
        spec, kin, rig = self.spec, self.kin, self.rig
        g = self.params["gain_scale"]
        self.kp = rig.kp * g
        self.kd = rig.kd * g
        self.dof_joint = rig.dof_joint
        self.leg_dofs = {side: rig.leg_dofs(side) for side in ("right", "left")}
        self.sph_slices = []  # (dof slice, index in q_sph)
        self.rev_dofs = []
        s, r, k = 0, 0, 0
        for j in kin.act:
            if j.kind == "spherical":
                self.sph_slices.append(k)
                k += 3
            else:
                self.rev_dofs.append(k)
                k += 1
        self.sph_slices = np.array(self.sph_slices)
        self.rev_dofs = np.array(self.rev_dofs)
        self.sph_dof_idx = (self.sph_slices[:, None] + np.arange(3)[None, :]).ravel()
        self.hip_dofs = {s: kin.dof_slices[rig.leg_joints[s][0]] for s in ("right", "left")}
        self.ankle_dofs = {s: kin.dof_slices[rig.leg_joints[s][2]] for s in ("right", "left")}
        self.foot_body = {s: kin.body_index[rig.foot[s]] for s in ("right", "left")}
        self.thigh_body = {s: kin.body_index[rig.thigh[s]] for s in ("right", "left")}
        self.shank_body = {s: kin.body_index[rig.shank[s]] for s in ("right", "left")}
        self.trunk_bodies = [kin.body_index[b] for b in rig.trunk_bodies]
        self.sole_point = rig.sole_point
        self.sole_half = rig.sole_half
        self._corners = np.array([[sx * rig.sole_half[0], 0.0, sz * rig.sole_half[1]] for sx in (-1, 1) for sz in (-1, 1)])
        self._sph_index = {j.name: k for k, j in enumerate([j for j in kin.act if j.kind == "spherical"])}
        # for gravity compensation: dof -> its body (joint child)
        self.dof_body = kin.dof_body[6:]

    def _ensure_ref(self):
        if self._ref is None:
            self._ref = _Resampled(self.reference, self.kin, self.rig, hz=self.control_hz)
            self._ref.mass_key = (tuple(self.kin.mass), self.control_hz)
        return self._ref

    @property
    def duration_s(self) -> float:
        return self.reference.duration_s

    def reference_pose(self, t_s: float):
        return self.reference.pose_at(t_s)

    # ------------------------------------------------------------------------------------------
    def reset(self, p, body, io, rng: np.random.Generator) -> None:
        self.kin = Kinematics(self.spec, inertia_from_pybullet(p, body, self.spec))
        self._inertia_diag = np.einsum("bii->bi", self.kin.inertia_local)
        # control at the world's physics rate (240 Hz; a MASS model's own sim_hz, e.g. 600)
        self._set_rate(round(1.0 / p.getPhysicsEngineParameters()["fixedTimeStep"], 6))
        # the resampled reference depends only on the clip, the body's masses and the rate: build it once
        if self._ref is None or self._ref.mass_key != (tuple(self.kin.mass), self.control_hz):
            self._ref = None
        ref = self._ensure_ref()
        pr = self.params
        qs = ref.joint_list(0)
        joint_q, joint_qd = [], []
        w0 = ref.w_sph[0]
        for (is_s, k), q in zip(ref._order, qs):
            if is_s:
                dq = rotvec_to_quat(rng.normal(0.0, pr["init_noise_rad"], 3))
                joint_q.append(quat_mul(q, dq))
                joint_qd.append(w0[k] + rng.normal(0.0, pr["init_vel_noise"], 3))
            else:
                joint_q.append(float(q) + rng.normal(0.0, pr["init_noise_rad"]))
                joint_qd.append(float(ref.w_rev[0, k]) + rng.normal(0.0, pr["init_vel_noise"]))
        root_pos = ref.root_pos[0].copy()
        root_quat = ref.root_quat[0].copy()
        # put the lowest sole corner on the ground
        F = self.kin.fk(root_pos, root_quat, joint_q)
        low = np.inf
        for s in ("right", "left"):
            b = self.foot_body[s]
            for cx in (-self.sole_half[0], self.sole_half[0]):
                for cz in (-self.sole_half[1], self.sole_half[1]):
                    pt = F.pos[b] + F.R[b] @ (self.sole_point + np.array([cx, 0.0, cz]))
                    low = min(low, pt[1])
        root_pos[1] -= low - 0.0005
        lin = ref.root_vel[0] + rng.normal(0.0, pr["init_vel_noise"], 3) * np.array([1, 0.2, 1])
        io.reset(root_pos, root_quat, joint_q, base_lin_vel=lin, base_ang_vel=(0, 0, 0), joint_qd=joint_qd)
        self._M = None
        self._A = None
        self._step = 0
        self._airborne = False
        self._push_acc = 0.0
        self._land_i = None
        self._last_stance_t = 0.0
        self.last = {}

    # ------------------------------------------------------------------------------------------
    def _read(self, state):
        """(frames, generalized velocity) of a state; remembers the base orientation."""
        self._base_quat = np.asarray(state.base_quat, float)
        return self.kin.fk_state(state), state_velocity(state)

    def desired_torques(self, p, body, io, state, t_s: float) -> np.ndarray:
        ref = self._ensure_ref()
        kin = self.kin
        pr = self.params
        i = ref.index(t_s)
        F, v = self._read(state)
        qd = v[6:]
        self._Rh = self._heading_rotation(ref, i) if pr["heading_frame"] else None
        # --- which feet support: the clip's contacts, confirmed by the actual feet ------------
        c_ref = ref.contacts[i]
        soles_y = {sd: (F.pos[self.foot_body[sd]] + F.R[self.foot_body[sd]] @ self.sole_point)[1] for sd in ("right", "left")}
        down = {sd: soles_y[sd] < pr["contact_height_m"] for sd in soles_y}
        if pr["corner_contact"]:
            # a supporting foot is down when any sole corner is near the ground (a tilted foot on
            # its heel or toe still carries load; the sole centre alone would call it airborne)
            low = self._sole_low(F)
            touch = {sd: down[sd] or low[sd] < pr["contact_height_m"] for sd in soles_y}
        else:
            touch = down
        ref_stance = [sd for sd, c in zip(("right", "left"), c_ref) if c]
        early = False
        nf = ref.next_flight[i]
        if ref_stance and pr["early_takeoff"] > 0 and nf >= 0 and (nf - i) < 0.15 * ref.hz:
            # take off as soon as the push has produced the clip's take-off speed: pushing on
            # with straight legs only drags the feet and pitches the body
            cvy = float(F.com_jacobian()[1] @ v)
            early = cvy >= pr["early_takeoff"] * ref.com_vel[nf][1]
        if early:
            stance = []
            self._last_stance_t = -1e9
        elif ref_stance:
            stance = [sd for sd in ref_stance if touch[sd]]
            self._push_acc = ref.root_acc[i][1]
            self._last_stance_t = t_s
        else:
            # clip in flight: keep pushing while the feet are still on the ground (late take-off)
            stance = [sd for sd in ("right", "left") if down[sd]] if (t_s - self._last_stance_t) < pr["late_takeoff_s"] else []
        airborne_ref = not stance
        # --- PD errors ----------------------------------------------------------------------------
        jq = state.joint_q
        q_sph = np.array([jq[k] for k in kin._sph_pos])
        q_rev = np.array([jq[k] for k in kin._rev_pos], dtype=float)
        qr_sph = ref.q_sph[i].copy()
        qr_rev = ref.q_rev[i]
        if airborne_ref:
            qr_sph = self._flight_targets(F, v, ref, i, qr_sph, t_s)
        elif len(ref_stance) == 1 and (pr["swing_cd"] or pr["swing_cv"]):
            qr_sph = self._swing_targets(F, v, ref, i, qr_sph, ref_stance[0])
        nd = self.nd
        e = np.empty(nd)
        e[self.sph_dof_idx] = quat_to_rotvec(quat_mul(quat_conj(q_sph), qr_sph)).ravel()
        e[self.rev_dofs] = qr_rev - q_rev
        qd_ref = np.empty(nd)
        qd_ref[self.sph_dof_idx] = ref.w_sph[i].ravel()
        qd_ref[self.rev_dofs] = ref.w_rev[i]
        kp, kd = self.kp, self.kd
        if airborne_ref:
            gs = np.ones(nd)
            for s in ("right", "left"):
                gs[self.leg_dofs[s]] = pr["flight_gain_scale"]
            kp, kd = kp * gs, kd * gs
        tau_pd = kp * (e - self.dt * qd) + kd * (qd_ref - qd)
        # stable PD filter through the (cached) mass matrix
        if self._M is None or self._step % pr["mass_matrix_every"] == 0 or airborne_ref != getattr(self, "_air_prev", False):
            M = F.mass_matrix()
            A = M.copy()
            A[np.arange(6, 6 + nd), np.arange(6, 6 + nd)] += self.dt * kd
            self._M = M
            self._Ainv = np.linalg.inv(A)
        self._air_prev = airborne_ref
        full = np.zeros(6 + nd)
        full[6:] = tau_pd
        tau = (self._M @ (self._Ainv @ full))[6:]
        # --- gravity compensation of free joints and balance through the stance legs ------------
        if not airborne_ref:
            tau += self._balance(F, v, ref, i, stance, push_acc=None if ref_stance else self._push_acc)
        self._step += 1
        return tau

    # ------------------------------------------------------------------------------------------
    def _sole_low(self, F) -> dict:
        """Height of each foot's lowest sole corner."""
        out = {}
        for sd in ("right", "left"):
            b = self.foot_body[sd]
            pts = F.pos[b] + (self.sole_point + self._corners) @ F.R[b].T
            out[sd] = float(pts[:, 1].min())
        return out

    def _gravity_comp(self, F, exclude_dofs) -> np.ndarray:
        kin = self.kin
        ax, org = F.dof_axes()
        csub = F.subtree_com()
        b = self.dof_body
        # torque to hold each dof's subtree: (axis x (c_sub - o)) . (m_sub g y)
        r = csub[b] - org[6:]
        a = ax[6:]
        t = (a[:, 2] * r[:, 0] - a[:, 0] * r[:, 2]) * kin.sub_mass[b] * GRAVITY
        t[exclude_dofs] = 0.0
        return t

    def _balance(self, F, v, ref, i, stance, push_acc=None) -> np.ndarray:
        kin = self.kin
        pr = self.params
        m = kin.total_mass
        stance_dofs = np.concatenate([self.leg_dofs[s] for s in stance])
        tau = self._gravity_comp(F, stance_dofs)
        # COM state
        Jc = F.com_jacobian()
        c = F.com_total
        cv = Jc @ v
        # COM target relative to the actual supporting feet
        soles, sup_act, sup_ref = self._support(F, ref, i, stance)
        c_tgt = c.copy()
        Rh = self._Rh
        off = ref.com[i] - sup_ref
        c_tgt[[0, 2]] = sup_act[[0, 2]] + (off if Rh is None else Rh @ off)[[0, 2]]
        a = np.zeros(3)
        v_tgt = ref.com_vel[i].copy() if Rh is None else Rh @ ref.com_vel[i]
        a_ref = ref.com_acc[i] if Rh is None else Rh @ ref.com_acc[i]
        if pr["drift_gain"] > 0.0:
            # hops drift: ask for a small horizontal COM velocity back toward the clip's absolute
            # COM, so the take-off (and the landing placed under the predicted COM) undo the drift
            v_tgt[[0, 2]] += np.clip(pr["drift_gain"] * (ref.com[i] - c)[[0, 2]], -pr["drift_vmax"], pr["drift_vmax"])
        a[[0, 2]] = pr["com_kp"] * (c_tgt - c)[[0, 2]] + pr["com_kd"] * (v_tgt - cv)[[0, 2]] + a_ref[[0, 2]]
        # vertical: pelvis height (not COM height, arms move) with the reference acceleration
        y, yv = F.pos[1, 1], v[1]
        if push_acc is not None:  # late take-off: continue the push
            a[[0, 2]] = pr["com_kd"] * (v_tgt - cv)[[0, 2]]
            a[1] = push_acc
        else:
          a[1] = ref.root_acc[i][1] + pr["height_kp"] * (ref.root_pos[i][1] + (sup_act[1] - sup_ref[1]) - y) + pr["height_kd"] * (ref.root_vel[i][1] - yv)
        Fc = m * (a + np.array([0.0, GRAVITY, 0.0]))
        Fc[1] = max(Fc[1], 0.0)
        # implied centre of pressure, clamped to the support polygon (bounding box of the soles)
        h = max(c[1] - sup_act[1], 0.3)
        cop = c[[0, 2]] - Fc[[0, 2]] * h / max(Fc[1], 1e-6)
        # whole-body angular momentum about the COM (pitch, roll) damped by moving the COP:
        # ground moment about the COM = (cop - c) x F, so Ldot_z = dx Fy (+h Fx), Ldot_x = -dz Fy (-h Fz)
        dcop = np.zeros(2)
        if pr["am_gain"] > 0.0:
            L = self._centroidal_am(F, v, c)
            self._L = L
            Ld = -pr["am_gain"] * L
            fy = max(Fc[1], 1e-6)
            dcop = np.array([Ld[2] / fy, -Ld[0] / fy])
            cop = cop + dcop
        sxz = np.array([soles[s][[0, 2]] for s in stance])
        half = self.sole_half - pr["cop_margin"]
        cop_c = np.clip(cop, sxz.min(0) - half, sxz.max(0) + half)
        if np.any(cop_c != cop):  # the angular-momentum shift has priority over the COM force
            Fc[[0, 2]] = (c[[0, 2]] - (cop_c - dcop)) * max(Fc[1], 1e-6) / h
        # load split by the centre of pressure
        if len(stance) == 2:
            pr_, pl_ = soles["right"][[0, 2]], soles["left"][[0, 2]]
            d = pr_ - pl_
            alpha = float(np.clip(np.dot(cop_c - pl_, d) / max(np.dot(d, d), 1e-9), 0.0, 1.0))
            shares = {"right": alpha, "left": 1.0 - alpha}
        else:
            shares = {stance[0]: 1.0}
        # trunk orientation torque (pitch/roll only), damped with the trunk's angular velocity
        mt = kin.mass[self.trunk_bodies]
        wt = mt @ F.body_angular_velocities(v)[self.trunk_bodies] / mt.sum()
        q_root = self._base_quat
        q_tgt = ref.root_quat[i] if Rh is None else quat_mul(_mat_to_quat(Rh), ref.root_quat[i])
        q_err = quat_mul(q_tgt, quat_conj(q_root))
        T = pr["orient_kp"] * quat_to_rotvec(q_err) - pr["orient_kd"] * wt
        T[1] = 0.0  # no pelvis yaw through the legs (walking: the yaw momentum below)
        ax, org = F.dof_axes()
        csub = F.subtree_com()
        My = self._yaw_moment(F, v, c, ref, i) if pr["yaw_gain"] > 0.0 else 0.0
        couple = Ty = None
        if My != 0.0 and len(stance) == 2:
            # double support: the yaw moment from a pair of opposite horizontal forces at the two soles,
            # f at the right and -f at the left: ((p_r - p_l) x f)_y = My for f = My/|d|^2 (d_z, 0, -d_x)
            d = soles["right"] - soles["left"]
            d[1] = 0.0
            couple = My / max(float(d @ d), 1e-4) * np.array([d[2], 0.0, -d[0]])
        elif My != 0.0:
            # single support: through the stance ankle, which MASS's muscles turn about its long axis
            # with only 5-20 N·m (measured), so capped
            cap = pr["yaw_max_nm_per_kg"] * m
            Ty = np.array([0.0, float(np.clip(My, -cap, cap)), 0.0])
        for s in stance:
            share = shares[s]
            Fi = share * Fc
            dofs = self.leg_dofs[s]
            # foot-rooted COM Jacobian: joint moves everything outside its child subtree
            bchild = self.dof_body[dofs]
            msub = kin.sub_mass[bchild]
            mup = m - msub
            cup = (m * c - msub[:, None] * csub[bchild]) / mup[:, None]
            Jf = -(mup[:, None] / m) * cross3(ax[6 + dofs], cup - org[6 + dofs])
            t_leg = Jf @ Fi
            # pelvis torque through this hip (hip torque acts on the pelvis with opposite sign)
            hs = self.hip_dofs[s]
            t_leg[:3] += -(ax[hs] @ (share * T))
            if Ty is not None:  # a world yaw torque on the body through the whole chain, foot to pelvis
                t_leg += -(ax[6 + dofs] @ Ty)
            # clamp the ankle torque so its centre of pressure stays on the sole
            t_leg[-3:] = self._clamp_ankle(F, s, t_leg[-3:], Fi, soles[s], dcop)
            tau[dofs] += t_leg
            if couple is not None:
                # ground force +-couple at this sole: the leg pushes its sole the other way (pelvis-rooted
                # sole Jacobian: hip flexion/extension and ab/adduction make the yaw moment, not the ankle)
                g = couple if s == "right" else -couple
                tau[dofs] += cross3(ax[6 + dofs], soles[s] - org[6 + dofs]) @ (-g)
        self.last = dict(cop=cop_c, F=Fc, shares=shares, com=c, com_tgt=c_tgt, dcop=dcop, L=getattr(self, "_L", None))
        return tau

    def _heading_rotation(self, ref, i) -> np.ndarray:
        """Rotation about +Y by the pelvis heading minus the clip's: the clip's COM offsets, velocities
        and orientations, turned by it, are asked of the character in its own heading (a walk may turn)."""
        return _rot_y(_heading(quat_to_mat(self._base_quat)) - _heading(quat_to_mat(ref.root_quat[i])))

    def _yaw_moment(self, F, v, c, ref, i) -> float:
        """World yaw moment (N·m) that brings the whole-body yaw momentum about the COM to the clip's:
        dL_ref/dt + yaw_gain (L_ref - L). Mocap walking swings L_y by +-1.4 N·m·s every step (MASS's
        walk); left alone, the character's went the other way and spun it about the stance foot."""
        Lr = self._ref_yaw_momentum
        dLr = (Lr(ref, min(i + 1, ref.n - 1)) - Lr(ref, max(i - 1, 0))) * ref.hz / 2.0
        return self.params["yaw_gain"] * (Lr(ref, i) - float(self._centroidal_am(F, v, c)[1])) + dLr

    def _ref_yaw_momentum(self, ref, i) -> float:
        """The clip's whole-body angular momentum about its COM, vertical component (N·m·s)."""
        cache = getattr(ref, "_Ly", None)
        if cache is None:
            cache = ref._Ly = {}
        if i not in cache:
            ip, inx = max(i - 1, 0), min(i + 1, ref.n - 1)
            dq = quat_mul(ref.root_quat[inx], quat_conj(ref.root_quat[ip]))
            w_root = quat_to_rotvec(dq) * ref.hz / max(inx - ip, 1)
            jw = [ref.w_sph[i][k] if is_s else np.array([ref.w_rev[i, k]]) for is_s, k in ref._order]
            vr = np.concatenate([ref.root_vel[i], w_root] + [np.atleast_1d(x) for x in jw])
            Fr = self.kin.fk(ref.root_pos[i], ref.root_quat[i], ref.joint_list(i))
            cache[i] = float(Fr.momentum(vr, Fr.com_total)[0][1])
        return cache[i]

    def _support(self, F, ref, i, stance):
        """({side: sole centre}, actual support point, the clip's support point) for the stance feet:
        the sole of the one stance foot or the midpoint of both (zeros when none)."""
        soles = {s: F.pos[self.foot_body[s]] + F.R[self.foot_body[s]] @ self.sole_point for s in ("right", "left")}
        if len(stance) == 2:
            return soles, 0.5 * (soles["right"] + soles["left"]), 0.5 * (ref.soles[i, 0] + ref.soles[i, 1])
        if stance:
            si = 0 if stance[0] == "right" else 1
            return soles, soles[stance[0]], ref.soles[i, si]
        return soles, np.zeros(3), np.zeros(3)

    def _centroidal_am(self, F, v, c) -> np.ndarray:
        """Whole-body angular momentum about the COM (world), N·m·s."""
        return F.momentum(v, c)[0]

    def _clamp_ankle(self, F, side, t_local, Fi, sole, dcop=None) -> np.ndarray:
        b = self.foot_body[side]
        R = F.R[b]
        tw = R @ t_local  # world torque the ankle applies to the foot
        o = F.pos[b]
        fy = max(Fi[1], 1e-6)
        hgt = o[1] - sole[1]  # ankle height above the sole
        # ground moment about the ankle must cancel: tw = -(cop - o) x Fi
        dx = -(tw[2] + hgt * Fi[0]) / fy
        dz = (tw[0] - hgt * Fi[2]) / fy
        if dcop is not None:
            dx += dcop[0]
            dz += dcop[1]
        # sole rectangle relative to the ankle (world-aligned approx.)
        cx = sole[0] - o[0]
        cz = sole[2] - o[2]
        m = self.params["cop_margin"]
        sh = self.sole_half
        dx_c = np.clip(dx, cx - sh[0] + m, cx + sh[0] - m)
        dz_c = np.clip(dz, cz - sh[1] + m, cz + sh[1] - m)
        tw = tw.copy()
        tw[2] = -(dx_c * fy + hgt * Fi[0])
        tw[0] = dz_c * fy + hgt * Fi[2]
        return R.T @ tw

    def _flat_stance_feet(self, F, qr_sph, stance) -> np.ndarray:
        """Walking: each stance ankle's target lays the sole flat on the ground under the actual shank,
        keeping the foot's present heading (no twist against the ground's friction)."""
        qr_sph = qr_sph.copy()
        for sd in stance:
            fb = self.foot_body[sd]
            R_flat = _rot_y(_heading(F.R[fb]))
            ak = self._sph_index[self.rig.leg_joints[sd][2]]
            q = _mat_to_quat(F.R[self.shank_body[sd]].T @ R_flat)
            qr_sph[ak] = q if np.dot(q, qr_sph[ak]) >= 0 else -q
        return qr_sph

    def _swing_targets(self, F, v, ref, i, qr_sph, stance: str):
        """Single support of a walk: the swing thigh keeps the reference's world orientation (in the
        character's heading frame) and is rotated so the foot lands farther when the COM is ahead of /
        faster than the reference relative to the stance foot (SIMBICON, Yin et al. 2007:
        theta = theta_ref + cd d + cv v, here as foot displacement cd (d - d_ref) + cv (v - v_ref))."""
        pr = self.params
        sw = "left" if stance == "right" else "right"
        si = 0 if stance == "right" else 1
        c = F.com_total
        cv = F.com_jacobian() @ v
        fb = self.foot_body[stance]
        sole = F.pos[fb] + F.R[fb] @ self.sole_point
        Rh = self._Rh if self._Rh is not None else np.eye(3)
        d_err = (c - sole) - Rh @ (ref.com[i] - ref.soles[i, si])
        v_err = cv - Rh @ ref.com_vel[i]
        delta = pr["swing_cd"] * d_err + pr["swing_cv"] * v_err
        L = self.rig.leg_length_m
        rot = np.clip(np.array([-delta[2] / L, 0.0, delta[0] / L]), -pr["swing_max_rad"], pr["swing_max_rad"])
        qr_sph = qr_sph.copy()
        hk = self._sph_index[self.rig.leg_joints[sw][0]]
        Rp = F.R[1]
        R_thigh_w = quat_to_mat(rotvec_to_quat(rot)) @ (Rh @ quat_to_mat(ref.root_quat[i]) @ quat_to_mat(qr_sph[hk]))
        qr_sph[hk] = _mat_to_quat(Rp.T @ R_thigh_w)
        self.last = dict(swing_delta=delta, swing=sw)
        return qr_sph

    def _flight_targets(self, F, v, ref, i, qr_sph, t_s):
        """In flight: legs keep the reference's world orientation (whatever the pelvis does), are
        rotated so the feet land under the predicted landing COM, and the feet are kept flat."""
        kin = self.kin
        pr = self.params
        qr_sph = qr_sph.copy()
        # next touch-down frame of the clip
        if self._land_i is None or self._land_i < i:
            j = i if ref.next_flight[i] < 0 else ref.next_flight[i]
            while j < ref.n - 1 and not ref.contacts[j].any():
                j += 1
            self._land_i = j
        j = self._land_i
        c = F.com_total
        cv = F.com_jacobian() @ v
        # time to fall to the clip's touch-down COM height
        dy = c[1] - ref.com[j][1]
        tl = (cv[1] + np.sqrt(max(cv[1] ** 2 + 2 * GRAVITY * dy, 0.0))) / GRAVITY
        Rp = F.R[1]
        Rp_ref = quat_to_mat(ref.root_quat[i])
        deltas = {}
        for sd, si in (("right", 0), ("left", 1)):
            hk = self._sph_index[self.rig.leg_joints[sd][0]]
            delta = np.zeros(3)
            if pr["foot_placement"]:
                fb = self.foot_body[sd]
                sole = F.pos[fb] + F.R[fb] @ self.sole_point
                # foot relative to the COM: clip vs actual, plus a velocity (Raibert-style) term
                delta = (ref.soles[i, si] - ref.com[i]) - (sole - c) + pr["placement_kv"] * (cv - ref.com_vel[i])
                if pr["place_abs"] > 0.0:
                    # land a little toward the clip's absolute spot (undoes drift over the hops)
                    c_land = c + cv * tl
                    delta[[0, 2]] += np.clip(pr["place_abs"] * (ref.com[j] - c_land)[[0, 2]], -pr["place_abs_max"], pr["place_abs_max"])
                delta[1] = 0.0
            deltas[sd] = delta
            L = self.rig.leg_length_m
            # rotation (world) moving the foot by delta: about +Z moves it +x, about +X moves it -z
            rot = pr["placement_gain"] * np.array([-delta[2] / L, 0.0, delta[0] / L])
            rot = np.clip(rot, -0.35, 0.35)
            R_thigh_ref_w = Rp_ref @ quat_to_mat(qr_sph[hk])
            R_thigh_w = quat_to_mat(rotvec_to_quat(rot)) @ R_thigh_ref_w
            R_hip = Rp.T @ R_thigh_w
            qr_sph[hk] = _mat_to_quat(R_hip)
            # ankle: foot flat in the world given the actual shank
            ak = self._sph_index[self.rig.leg_joints[sd][2]]
            R_shank = F.R[self.shank_body[sd]]
            qr_sph[ak] = _mat_to_quat(R_shank.T)
        self.last = dict(flight_delta=deltas, t_land=tl)
        return qr_sph


# ================================================================================================
# validation runner


def run_torque_only(
    layer: TrackingLayer,
    seed: int,
    hold_s: float = 1.0,
    torque_limits: dict | None = None,
    torque_scale: float = 1.0,
    pelvis_min_m: float = 0.5,
    ee_tol_m: float = 0.3,
    pelvis_tol_m: float = 0.5,
    duration_s: float | None = None,
    frames_at: tuple = (),
    stop_on_fail: bool = True,
    trace_every: int = 0,
) -> dict:
    """Run one episode with the layer's torques applied directly (nothing else acting).

    Returns a dict: success, survived, achieved, fall_reason, t_end_s, duration_s, peak_torque
    (joint -> N·m applied), peak_desired (before caps), flights [(t_start, t_end)], mean_ee_dev_m,
    max_pelvis_dev_m, realtime_factor, step_us, and `frames` (t -> state) for the requested times.
    """
    import pybullet
    from pybullet_utils.bullet_client import BulletClient

    from deficit.skeleton.humanoid import load_humanoid, make_world
    from deficit.skeleton.state import StateIO

    p = BulletClient(pybullet.DIRECT)
    try:
        hz = SIM_HZ if layer.character is None else layer.character.sim_hz
        dt = 1.0 / hz
        plane = make_world(p, timestep_s=dt)
        body = load_humanoid(p) if layer.character is None else layer.character.load(p)
        spec = layer.spec
        io = StateIO(p, body, spec)
        rng = np.random.default_rng(seed)
        layer.reset(p, body, io, rng)
        ref = layer._ensure_ref()
        kin = layer.kin
        T = (layer.duration_s if duration_s is None else duration_s) + hold_s
        n = int(round(T * hz))
        lim = layer.rig.torque_limits(torque_limits) if torque_limits is not None else None
        foot_links = {spec.bodies[b].index for b in layer.rig.foot_bodies}
        peak = np.zeros(layer.nd)
        peak_des = np.zeros(layer.nd)
        ee_idx = [kin.body_index[b] for b in layer.rig.end_effectors]
        flights, in_air_since = [], None
        ee_devs, pelvis_dev_max = [], 0.0
        fall_reason, survived, achieved = None, True, True
        frames = {}
        trace = []
        frame_steps = {int(round(t * hz)): t for t in frames_at}
        check_every = max(1, int(round(hz / 30.0)))  # outcome checks at 30 Hz
        t_ctrl = 0.0
        wall0 = time.perf_counter()
        k = 0
        for k in range(n):
            t = k * dt
            state = io.read()
            c0 = time.perf_counter()
            tau_des = layer.desired_torques(p, body, io, state, t)
            t_ctrl += time.perf_counter() - c0
            tau = tau_des * torque_scale
            if lim is not None:
                tau = np.clip(tau, -lim, lim)
            peak_des = np.maximum(peak_des, np.abs(tau_des))
            peak = np.maximum(peak, np.abs(tau))
            io.apply_torques(tau)
            p.stepSimulation()
            if k in frame_steps:
                frames[frame_steps[k]] = io.read()
            # --- outcome checks --------------------------------------------------------------
            cps = p.getContactPoints(bodyA=body, bodyB=plane)
            links = {cp[3] for cp in cps}
            bad = links - foot_links
            bad |= {spec.bodies[b].index for b in layer.rig.fall_bodies
                    if p.getAABB(body, spec.bodies[b].index)[0][1] < 0.0}
            if bad and survived:
                survived = False
                fall_reason = f"link {sorted(bad)} ({[spec.joints[l].child if l >= 0 else 'base' for l in sorted(bad)]}) touched the ground at t={t:.2f}s"
            feet_down = bool(links & foot_links)
            if not feet_down and in_air_since is None:
                in_air_since = t
            elif feet_down and in_air_since is not None:
                flights.append((in_air_since, t))
                in_air_since = None
            if k % check_every == 0:
                s2 = io.read()
                Fa = kin.fk_state(s2)
                j = ref.index(t)
                rel_a = Fa.pos[ee_idx] - Fa.pos[1]
                rel_r = ref.ee[j] - ref.root_pos[j]
                dev = float(np.mean(np.linalg.norm(rel_a - rel_r, axis=1)))
                ee_devs.append(dev)
                pdev = float(np.linalg.norm(Fa.pos[1] - ref.root_pos[j]))
                pelvis_dev_max = max(pelvis_dev_max, pdev)
                if Fa.pos[1, 1] < pelvis_min_m and survived:
                    survived = False
                    fall_reason = f"pelvis low ({Fa.pos[1, 1]:.2f} m) at t={t:.2f}s"
                if (dev > ee_tol_m or pdev > pelvis_tol_m) and achieved:
                    achieved = False
                    if fall_reason is None:
                        fall_reason = f"tracking lost at t={t:.2f}s (ee dev {dev:.2f} m, pelvis dev {pdev:.2f} m)"
            if trace_every and k % trace_every == 0:
                s2 = io.read()
                trace.append(dict(t=t, base=np.asarray(s2.base_pos), ref=ref.root_pos[ref.index(t)].copy(),
                                  links=sorted(links), tau=tau.copy(), last=dict(layer.last)))
            if stop_on_fail and not (survived and achieved):
                break
        wall = time.perf_counter() - wall0
        steps = k + 1
        names = spec.dof_names
        def per_joint(vec):
            out = {}
            for d, val in zip(names, vec):
                j = d.split(".")[0]
                out[j] = max(out.get(j, 0.0), float(val))
            return out
        return dict(
            seed=seed, success=bool(survived and achieved and steps == n), survived=survived, achieved=achieved,
            fall_reason=fall_reason, t_end_s=steps * dt, duration_s=T,
            peak_torque=per_joint(peak), peak_desired=per_joint(peak_des),
            flights=[(round(a, 4), round(b, 4), round(b - a, 4)) for a, b in flights],
            mean_ee_dev_m=float(np.mean(ee_devs)) if ee_devs else 0.0,
            max_ee_dev_m=float(np.max(ee_devs)) if ee_devs else 0.0,
            max_pelvis_dev_m=pelvis_dev_max,
            realtime_factor=steps * dt / wall, step_us=wall / steps * 1e6, control_us=t_ctrl / steps * 1e6,
            frames=frames, trace=trace,
        )
    finally:
        p.disconnect()
