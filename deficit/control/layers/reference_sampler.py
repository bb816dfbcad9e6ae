"""The tracking layer's reference: a clip resampled at the control (= physics) rate.

`ResampledReference(ref, kin, rig, hz)` holds, per physics step, the root pose and joint angles, their
velocities (central differences; root and COM velocities and accelerations from cubic splines
through the clip's frames, low-passed for mocap), the contacts and next take-off, the COM, end
effectors and sole centres of the reference pose (the character's own kinematics and rig).
"""
from __future__ import annotations

import numpy as np

from deficit.model.rig import Rig
from deficit.motion.trajectory import ReferenceTrajectory
from deficit.skeleton.dynamics import Kinematics
from deficit.skeleton.kinematics import quat_conj, quat_mul, quat_to_rotvec

SIM_HZ = 240.0  # the rate before a layer's reset() reads the world's time step


class ResampledReference:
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

