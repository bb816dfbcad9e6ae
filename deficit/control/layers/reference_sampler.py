"""The tracking layer's reference: a clip resampled at the control (= physics) rate.

`ResampledReference(ref, kin, rig, hz)` holds, per physics step, the root pose and joint angles, their
velocities (central differences; root and COM velocities and accelerations from cubic splines
through the clip's frames, low-passed for mocap), the contacts and next take-off, the COM, end
effectors and sole centres of the reference pose (the character's own kinematics and rig).

The construction is batched (ReferenceTrajectory.poses_at, Kinematics.fk_batch, one product per array):
each step's values are the bits the per-step pose_at / fk calls gave (tests/test_fast_paths.py), 4-16x
faster (a MASS walk's 13,101 steps: 2.96 -> 0.23 s once its kernels are compiled).

`resampled_reference(ref, kin, rig, hz)` is the same object, built once per process for the same
clip content, body and rate (issue 18: building it was 0.3-0.5 s of every balance or jumping-jack
episode's set-up, 2.4 s of a MASS walk's). The cache key is the sha256 of everything the
construction reads (the clip's frames, fps, contacts, loop offset and low-pass cut-off; the body's
tree, masses, COMs, inertias and joint axes; the rig's end effectors, feet and sole point; the
rate), so a hit is bit for bit the object a fresh build gives. Users only read it; the one memo it
carries (BalanceMixin's `_Ly`, the clip's yaw momentum per step) is a pure function of the clip and
the body, both in the key. `DEFICIT_REFERENCE_CACHE=0` (or `set_cache_enabled(False)`) builds a
fresh one every time.
"""
from __future__ import annotations

import hashlib
import os
from collections import OrderedDict

import numpy as np

from deficit.model.rig import Rig
from deficit.motion.trajectory import ReferenceTrajectory
from deficit.skeleton.dynamics import Kinematics
from deficit.skeleton.kinematics import quat_conj, quat_mul, quat_to_rotvec

SIM_HZ = 240.0  # the rate before a layer's reset() reads the world's time step
FK_BLOCK = 1024  # reference poses whose frames are computed at once (kin.fk_batch)


def _continuous_signs(q: np.ndarray) -> np.ndarray:
    """(n, 4) quaternions with each one's sign flipped where needed so that consecutive ones have a
    non-negative dot product, deciding in order as `if np.dot(q[i], q[i - 1]) < 0: q[i] = -q[i]`
    did: the dot with an already flipped predecessor is exactly the negated dot of the originals, so
    the decisions follow from the originals' dots (summed as np.dot sums 4-vectors)."""
    from deficit.motion.trajectory import _dot4

    n = q.shape[0]
    if n < 2:
        return q.copy()
    d = _dot4(q[1:], q[:-1])
    flip = np.zeros(n, dtype=bool)
    prev = False
    for i in range(1, n):
        di = d[i - 1]
        prev = bool(di > 0.0) if prev else bool(di < 0.0)  # (s_{i-1} d_i) < 0 with s = -1 when flipped
        flip[i] = prev
    return np.where(flip[:, None], -q, q)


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
        # the clip at every physics step: ref.pose_at(i / hz), batched (the same bits per step)
        rp, rq, jq = ref.poses_at(np.arange(n) / hz)
        self.root_pos = np.array(rp, dtype=float).reshape(n, 3)
        self.root_quat = np.array(rq, dtype=float).reshape(n, 4)
        self.q_sph = np.zeros((n, len(self.sph), 4))
        self.q_rev = np.zeros((n, len(self.rev)))
        for k, name in enumerate(self.sph):
            self.q_sph[:, k] = jq[name]
        for k, name in enumerate(self.rev):
            self.q_rev[:, k] = jq[name]
        for k in range(len(self.sph)):
            self.q_sph[:, k] = _continuous_signs(self.q_sph[:, k])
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
        # each flight frame's flight: its first and its last frame (-1 outside flights)
        self.flight_start = np.full(n, -1)
        self.flight_end = np.full(n, -1)
        k = 0
        while k < n:
            if air[k]:
                k1 = k
                while k1 + 1 < n and air[k1 + 1]:
                    k1 += 1
                self.flight_start[k:k1 + 1], self.flight_end[k:k1 + 1] = k, k1
                k = k1 + 1
            else:
                k += 1
        # kinematics of the reference
        self.com = np.zeros((n, 3))
        self.ee = np.zeros((n, len(rig.end_effectors), 3))
        self.soles = np.zeros((n, 2, 3))
        ee_idx = [kin.body_index[b] for b in rig.end_effectors]
        foot_idx = [kin.body_index[rig.foot[s]] for s in ("right", "left")]
        self.joint_lists = []
        # Frames of every step's reference pose at once (kin.fk_batch: kin.fk's bits); the COM and the
        # soles with Frames' own expressions per step
        # (in blocks of FK_BLOCK steps: a MASS walk's 13,101 steps of frames would be ~40 MB at once)
        mass, total = kin.mass, kin.total_mass
        sole_point = rig.sole_point
        for s0 in range(0, n, FK_BLOCK):
            blk = slice(s0, min(n, s0 + FK_BLOCK))
            Rb, Pb, Cb = kin.fk_batch(self.root_pos[blk], self.root_quat[blk], self.q_sph[blk], self.q_rev[blk])
            self.com[blk] = (mass @ Cb) / total  # Frames.com_total of each step (one matrix-vector product each)
            self.ee[blk] = Pb[:, ee_idx]
            for s, b in enumerate(foot_idx):
                self.soles[blk, s] = Pb[:, b] + Rb[:, b] @ sole_point
        # smooth velocities/accelerations: cubic splines through the clip's own frames
        from scipy.interpolate import make_interp_spline

        tf = np.arange(ref.num_frames) / ref.fps
        ts = np.arange(n) / hz
        # the COM of every clip frame (kin.fk of its joint dict, batched; Frames.com_total per frame)
        nfr = ref.num_frames
        _, _, Cf = kin.fk_batch(ref.root_pos, ref.root_quat,
                                np.stack([np.asarray(ref.joint_q[k], dtype=float).reshape(nfr, 4) for k in self.sph], axis=1)
                                if self.sph else np.zeros((nfr, 0, 4)),
                                np.stack([np.asarray(ref.joint_q[k], dtype=float).reshape(nfr) for k in self.rev], axis=1)
                                if self.rev else np.zeros((nfr, 0)))
        com_f = (mass @ Cf) / total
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



# ----------------------------------------------------------------------------------------------
# the in-process cache (issue 18)

CACHE_SIZE = 8  # clips x bodies x rates kept per process; a MASS walk's is a few MB
_CACHE: "OrderedDict[str, ResampledReference]" = OrderedDict()
_enabled = os.environ.get("DEFICIT_REFERENCE_CACHE", "1").strip() not in ("0", "false", "no", "off")


def set_cache_enabled(on: bool) -> bool:
    """Turn the cache on/off (returns the previous setting); off also empties it."""
    global _enabled
    prev, _enabled = _enabled, bool(on)
    if not _enabled:
        _CACHE.clear()
    return prev


def clear_cache() -> None:
    _CACHE.clear()


def _feed(h, x) -> None:
    """Hash x's type, shape and bytes (arrays), or its repr (scalars, strings, None)."""
    if isinstance(x, np.ndarray):
        a = np.ascontiguousarray(x)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    else:
        h.update(repr(x).encode())
    h.update(b"|")


def reference_key(ref: ReferenceTrajectory, kin: Kinematics, rig: Rig, hz: float) -> str:
    """sha256 of every input ResampledReference(ref, kin, rig, hz) and its users' memo read."""
    h = hashlib.sha256()
    t = type(ref)
    _feed(h, f"{t.__module__}.{t.__qualname__}")
    for x in (float(ref.fps), np.asarray(ref.root_pos, float), np.asarray(ref.root_quat, float), bool(ref.loop),
              np.asarray(ref.cycle_offset_m, float), getattr(ref, "lowpass_hz", None)):
        _feed(h, x)
    _feed(h, None if ref.contacts is None else np.asarray(ref.contacts, bool))
    for name in ref.joint_q:  # insertion order too: pose_at returns the dict in it
        _feed(h, name)
        _feed(h, np.asarray(ref.joint_q[name]))
    for x in (tuple(kin.body_names), kin.parent, kin.origin, kin.mass, kin.com_local, kin.inertia_local,
              tuple((j.name, j.kind) for j in kin.act), kin._rev_axes, kin.dof_axis_local):
        _feed(h, x)
    for x in (tuple(rig.end_effectors), tuple(sorted(rig.foot.items())), np.asarray(rig.sole_point, float)):
        _feed(h, x)
    _feed(h, float(hz))
    return h.hexdigest()


def resampled_reference(ref: ReferenceTrajectory, kin: Kinematics, rig: Rig, hz: float = SIM_HZ) -> ResampledReference:
    """ResampledReference(ref, kin, rig, hz), shared by every episode of the process with the same key."""
    if not _enabled:
        out = ResampledReference(ref, kin, rig, hz=hz)
        out.cache_key = None
        return out
    key = reference_key(ref, kin, rig, hz)
    out = _CACHE.get(key)
    if out is None:
        out = ResampledReference(ref, kin, rig, hz=hz)
        out.cache_key = key
        _CACHE[key] = out
        while len(_CACHE) > CACHE_SIZE:
            _CACHE.popitem(last=False)
    else:
        _CACHE.move_to_end(key)
    return out
