"""Muscle-aware whole-body controller, task side (issue 16): `--layer muscle_whole_body` together
with `--coordinator muscle_whole_body` (deficit/control/coordinators/muscle_wholebody.py).

One problem per physics step decides the muscle activations a ∈ [lo, hi] ⊂ [0, 1] (the
activations reachable this step: activation dynamics), the contact forces f = V β at the support
points (β ≥ 0, V the 4 edges of a linearised friction cone) and, through the floating-base
equations of motion, the accelerations:

    M(q) q̈ + h(q, q̇) = Sᵀ (A a + τ_p) + J_cᵀ V β,    A = G diag(cap),  τ_p = G f_passive,

the muscles' moment arms G, active capacities cap = f0 s f_l f_v (carrying the strength scales
of the deficit) and passive forces as the muscle step evaluates them. Sᵀ has zero root rows: no
root force, no reserve torque, no motor. With q̈ = M⁻¹ (Sᵀ (A a + τ_p) + J_cᵀ V β − h) every task
below is linear in x = (a, β):

    |W_c  (J_c q̈ + k_v J_c q̇)|²                         support points do not slide
    |W_com (Σ f / m + g − a_com*)|²                       COM (Newton: exact)
    |W_L  (Σ (p_k − c) × f_k − L̇*)|²                     angular momentum about the COM (optional)
    |W_o  (ω̇_pelvis − α*)|²                              pelvis orientation
    |W_foot (ω̇_foot − α_flat)|²                          stance soles kept flat
    |W_sw (p̈_swing − a_swing*)|²                         swing soles (walks: SIMBICON placement)
    |W_cop (moment of f about the sole centre)|²          centre of pressure kept off the edges
    |W_j  (q̈_j − q̈_j*)|²                                 every joint: PD toward the clip
    |W_lim (q̈_j − PD back inside the limit)|²            hinges kept inside their stops
    + ε Σ a² + ε_β Σ β²

This module (the layer) builds the rows in (q̈, β) from the state and the clip; the coordinator,
which receives G, cap and f_passive from the episode, substitutes q̈ and solves the bounded least
squares with the compiled active-set solver of static optimization. The layer's own
`desired_torques` returns the torques the coordinator realized at the previous step (so the
episode's torque-shortfall statistic is ~0 by construction, not a measure of this controller).

The pair is plugged without touching the episode loop's contract: the coordinator is bound to
its layer once per episode (`bind_layer`, called by deficit.sim.episode when a coordinator has it).
Settings depend only on the clip's content: walking (a looping clip without flight phases) holds
the COM gently horizontally and lets only the sole corners near the ground push; stance clips hold
the COM firmly.

Hops (clips with flight phases only; the methods _hop_* and _flight_*): a constant-acceleration push to
the clip's flight-time take-off speed, the model in flight from the push's end to the clip's touch-down
(no support rows; soles and joints follow the clip's flight from the model's take-off on), no
unloading before a two-foot take-off, lighter arm rows in push, flight and landing; the model's flight
timed by the model, not the clock (option `hop_touchdown`: a model landing before the clip ends its flight
and waits at the clip's landing frame; one still pushing when the clip's flight begins keeps pushing at the
clip's last contact frame, at most takeoff_wait_s). README "muscle_whole_body hops" and "Hop timing":
measured at calibration 1 with activation dynamics over seeds 0-9, the first hop of the jumping jack leaves
the ground in 9 of 10 seeds, the second in 4, no later one (the first landing is 0.30 m wide where the clip's
is 0.60, the push-to-flight switch saturates the muscles); every seed falls within 1.6-4.0 s, and tracking is
lost at ≈1.5 s because the shoulders cannot hold the clip's overhead arms.

Walking-only rules (2026-12-17, README "Walking through the muscle-aware controller"): the clip's contacts
extended by sole height (its labels have no double support), a landing foot keeps its swing row until it
touches, a lifting foot still on the ground stays an unpinned, unloaded support, the heel may rise in the
last heel_off_s of a contact, the horizontal COM held by velocity. Torque-only they lengthen the walks
(OpenSim trial 0.9 -> 1.6 s); through the muscles with activation dynamics the walk still falls by 1.2 s.

Measured on the current muscle file (calibration 1 = f0_scale 1/3 of the file's 3.0, first-order activation
dynamics 10/40 ms, 2026-12-17), since the soles have torsional friction (deficit.skeleton.humanoid.
FOOT_SPINNING_FRICTION_M: a foot on one or two PyBullet contact points no longer spins freely, which ended
every failing episode before): the balance clip succeeds in 9 of 10 seeds (seeds 0-9; seed 4 falls at 6.0 s;
without the friction also 9 of 10 on this file, seed 0 falling at 1.67 s). Before it: the balance clip
succeeded in 7 of 10 seeds on the muscle file before the hip-rotation routing (9 of 10 with the friction)
(seeds 1 and 6 fail at 8.5 s, shifting back onto both feet) and in 9 of 10 on the file before the
quadriceps' condyle wrap (seeds 0-9; seed 0 falls at 4.8 s:
its right foot spun 57° on the ground in the first 0.3 s, where the model's four sticking sole corners
met PyBullet's one or two contact points and the solver hit its iteration cap), with peak hip abduction
0.9-1.1 and plantarflexion 0.6-1.2 N·m/kg. The defaults that do it: the angular momentum about the COM
damped (w_am 1; without it 4/10) and a stance clip's horizontal COM held firmly (w_com_h 100; with w_am 1
and 10: 7/10, the failures drift off the foot over 1-2 s of the static one-leg stance). (At the time the walk
fell within 1 s and the jumping jack never left the ground; see the walking and hop notes above.)

Measured earlier (old anatomy, calibration 1 = options f0_scale 0.5, first-order activation dynamics 10/40 ms,
2026-12-17, OMP/OPENBLAS threads 1): the balance clip (10.9 s, 4.7 s on the right foot) succeeds
5/5 seeds (tracking + static optimization: 5/5), with the right hip abductors at 80 % and 60 %
(seed 0; tracking + SO: 80 % ok) and falls at 40 % (3.4 s; tracking + SO 3.2 s). The walk falls
after 1.27-1.3 s (DeepMimic + SO: 0.53-0.8 s); without activation dynamics 1.6-1.93 s
(DeepMimic + SO 1.2-1.43 s). Torque-only (ideal joint torques in place of the muscles) the same
task set also falls within 3 s on the walk: the walking tasks, not the muscles, are what fails.
Jumping jack: stands 4 s but makes no hop. ~3x slower than real time (balance 10.9 s in 31-34 s).
"""
from __future__ import annotations

import numpy as np

from deficit.control.layers.balance import _heading, _rot_y
from deficit.control.layers.tracking import TrackingLayer
from deficit.control.layers.wholebody import WholeBodyLayer, _clip_norm, flat_step_counts, joint_pd_accelerations, limit_accelerations
from deficit.control.registry import PolicyError
from deficit.skeleton.dynamics import GRAVITY
from deficit.skeleton.kinematics import quat_conj, quat_mul, quat_to_rotvec


def _skew(r: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])


class MuscleWholeBodyLayer(TrackingLayer):
    """Task rows of the muscle-aware whole-body controller (the coordinator solves them)."""

    name = kind = "muscle_whole_body"

    # PyBullet's bias forces (flags=1 maps) are the whole-body layer's
    _pb_maps = WholeBodyLayer._pb_maps
    _bias = WholeBodyLayer._bias

    def __init__(self, reference, character=None, *, omega_legs: float = 12.0, omega_upper: float = 10.0,
                 omega_swing: float = 16.0, com_kp: float = 30.0, com_kd: float = 10.0, orient_kp: float = 100.0,
                 orient_kd: float = 20.0, mu: float = 0.7, w_contact: float = 30.0, w_com: float = 10.0,
                 w_com_h: float | None = None, w_com_hop: float = 30.0, w_orient: float = 1.0, w_joint: float = 1.0, w_upper: float = 3.0,
                 w_stance_joint: float = 0.1, contact_kv: float = 20.0, w_swing: float = 10.0,
                 swing_kp: float = 100.0, swing_kd: float = 20.0, w_foot: float = 10.0, foot_kp: float = 200.0,
                 foot_kd: float = 30.0, cop_margin: float = 0.015, w_cop: float = 1.0, w_cop_pitch: float = 0.1,
                 w_am: float = 1.0, am_kd: float = 5.0, a_com_max: float = 6.0, alpha_max: float = 30.0,
                 flat_steps: int = 0, limit_margin: float | None = 0.15, w_limit: float = 30.0,
                 limit_kp: float = 400.0, limit_kd: float = 40.0, corner_height_m: float | str | None = "auto",
                 unload_s: float = 0.2, w_unload: float = 3.0, joint_inertia_weight: bool = False,
                 qdd_max: float | None = None, flight: bool | None = None, takeoff_margin: float = 1.15,
                 takeoff_window_s: float = 0.15, push_window_s: float = 0.4, w_flight_foot: float = 3.0,
                 flight_foot_kp: float = 200.0, flight_foot_kd: float = 25.0, w_hop_upper: float = 0.3, hop_land_s: float = 0.3, hop_touchdown: bool = True,
                 takeoff_wait_s: float = 0.1,
                 support_lifting: bool = True, walk_com_h_pos: bool = False, heel_off_s: float = 0.25,
                 walk_contact_height_m: float = 0.025, walk_landing: bool = True, **tracking):
        tracking.setdefault("mass_matrix_every", 1)
        if tracking.get("walking") is None:
            # a looping clip without flight phases; a looping clip's last frame is its first pose again,
            # so its contacts are not its own (the built-in walk's last frame has none: the tracking
            # layer's rule, which reads every frame, calls the walk a clip with flight)
            c = reference.contacts
            c = None if c is None else np.asarray(c, bool)
            if c is not None and getattr(reference, "loop", False) and len(c) > 1:
                c = c[:-1]
            tracking["walking"] = bool(getattr(reference, "loop", False)) and (c is None or bool(c.any(axis=1).all()))
        super().__init__(reference, character=character, **tracking)
        self.name = f"muscle_whole_body:{reference.name}"
        self.params.update(omega_legs=omega_legs, omega_upper=omega_upper, omega_swing=omega_swing,
                           wb_com_kp=com_kp, wb_com_kd=com_kd, wb_orient_kp=orient_kp, wb_orient_kd=orient_kd,
                           mu=mu, w_contact=w_contact, w_com=w_com, w_com_h=w_com_h, w_com_hop=w_com_hop, w_orient=w_orient,
                           w_joint=w_joint, w_upper=w_upper, w_stance_joint=w_stance_joint, contact_kv=contact_kv,
                           w_swing=w_swing, swing_kp=swing_kp, swing_kd=swing_kd, w_foot=w_foot, foot_kp=foot_kp,
                           foot_kd=foot_kd, cop_margin_wb=cop_margin, w_cop=w_cop, w_cop_pitch=w_cop_pitch,
                           w_am=w_am, am_kd=am_kd, a_com_max=a_com_max, alpha_max=alpha_max,
                           flat_steps=flat_steps, limit_margin=limit_margin, w_limit=w_limit, limit_kp=limit_kp,
                           limit_kd=limit_kd, corner_height_m=corner_height_m, unload_s=unload_s,
                           w_unload=w_unload, joint_inertia_weight=joint_inertia_weight, qdd_max=qdd_max,
                           flight=flight, takeoff_margin=takeoff_margin, takeoff_window_s=takeoff_window_s,
                           push_window_s=push_window_s, w_flight_foot=w_flight_foot, flight_foot_kp=flight_foot_kp, flight_foot_kd=flight_foot_kd,
                           w_hop_upper=w_hop_upper, hop_land_s=hop_land_s, hop_touchdown=hop_touchdown, takeoff_wait_s=takeoff_wait_s,
                           support_lifting=support_lifting, walk_com_h_pos=walk_com_h_pos, heel_off_s=heel_off_s,
                           walk_contact_height_m=walk_contact_height_m, walk_landing=walk_landing)
        # settings by the clip's content (walking: a looping clip without flight, the tracking layer's
        # rule): a walk lets the COM fall toward the swing side horizontally (the next step catches
        # it) and lands heel or toe first (only the sole corners near the ground push); a stance
        # clip holds the COM firmly over the support (w_com_h 100: at 10 the balance clip's static
        # one-leg stance drifted off the foot over 1-2 s in 5 of 10 seeds at calibration 1, README)
        walking = bool(self.params["walking"])
        if flight is None:  # hops: a clip that is not a walk and has frames with neither foot in contact
            self.params["flight"] = (not walking) and self._has_flight(reference)
        if w_com_h is None:
            # hops: 10 (at 100 the stance legs stay straight: a crouch moves the COM horizontally first, and
            # the jumping jack's push never began, COM 0.87 m where the clip crouches to 0.78 m)
            self.params["w_com_h"] = 1.0 if walking else (10.0 if self.params["flight"] else 100.0)
        if self.params["flight"]:
            # hops: the vertical COM row firmer (30, was 10: the crouch and push then follow the clip,
            # 0.771/0.802 m where the clip has 0.779/0.802 at 1.1/1.2 s, instead of 0.809/0.845)
            self.params["w_com"] = w_com_hop
        if corner_height_m == "auto":
            self.params["corner_height_m"] = 0.01 if walking else None
        leg = np.zeros(self.nd, bool)
        for s in ("right", "left"):
            leg[self.leg_dofs[s]] = True
        self._is_leg = leg
        self._V = np.array([[mu, 1.0, 0.0], [-mu, 1.0, 0.0], [0.0, 1.0, mu], [0.0, 1.0, -mu]]).T  # (3, 4)
        self._pb = None
        self._flat_count = {}
        h = self.rig.sole_half - cop_margin
        self._inset_corners = np.array([[sx * h[0], 0.0, sz * h[1]] for sx in (-1, 1) for sz in (-1, 1)])
        sp = self.spec
        self._foot_links = {sp.bodies[b].index: (s, self.kin.body_index[b]) for s in ("right", "left")
                            for b in self.rig.foot_bodies if b == self.rig.foot[s] or sp.parent_of(b) == self.rig.foot[s]}
        self._air_until = -1  # the model is in flight up to this clip frame (hops)
        self._land_hold = -1  # landed before the clip: the clip's landing frame, held until the clock reaches it
        self._wait_hold = -1  # still pushing in the clip's flight: the clip's last contact frame (this step)
        self.bound = False  # set by the coordinator (bind_layer)
        self.problem = None
        self.last_torque = None

    def reset(self, p, body, io, rng) -> None:
        super().reset(p, body, io, rng)
        self._flat_count = {}
        self.problem = None
        self.last_torque = None
        self._air_until = -1
        self._hop = None
        self._land_hold = -1
        self._wait_hold = -1

    # ------------------------------------------------------------------------------------------
    def desired_torques(self, p, body, io, state, t_s: float) -> np.ndarray:
        if not self.bound:
            raise PolicyError("layer muscle_whole_body plans activations itself: use it with "
                              "coordinator muscle_whole_body (--coordinator muscle_whole_body)")
        if self._pb is None:
            self._pb_maps(p, body)
        self.problem = self._build(p, body, state, t_s)
        self._step += 1
        return self.last_torque if self.last_torque is not None else np.zeros(self.nd)

    def _com_target(self, soles, ref, i, stance, Rh) -> np.ndarray:
        """The clip's COM relative to the actual feet: in double support relative to each sole,
        blended by where the clip's COM lies between its two soles (a weight shift onto one foot ends
        over the actual foot, whatever the actual stance width); in single support relative to the sole."""
        rc = ref.com[i]
        if len(stance) == 2:
            sr, sl = ref.soles[i, 0], ref.soles[i, 1]
            d = (sr - sl)[[0, 2]]
            u = float(np.clip(np.dot((rc - sl)[[0, 2]], d) / max(float(d @ d), 1e-9), 0.0, 1.0))
            return u * (soles["right"] + Rh @ (rc - sr)) + (1.0 - u) * (soles["left"] + Rh @ (rc - sl))
        si = 0 if stance[0] == "right" else 1
        return soles[stance[0]] + Rh @ (rc - ref.soles[i, si])

    # --- hops (clips with flight phases only) -------------------------------------------------------
    @staticmethod
    def _flight_s(ref, nf) -> float:
        """Duration of the clip's flight starting at frame nf (ref.flight_end: its last frame), s."""
        return (ref.flight_end[nf] - nf + 1) / ref.hz

    def _hop_airborne(self, F, vy, ref, i, touching=()) -> bool:
        """The model's flight: the clip's flight phase, or, within takeoff_window_s before it while the
        clip's COM rises, as soon as the COM rises at the clip's take-off height above the feet (the legs
        are extended: pushing on with straight legs only keeps the feet on the ground). Held until the
        clip lands (or as long as the clip's flight lasts from a late take-off on). Remembers (model
        take-off frame, the clip's flight start frame) in self._hop.

        Hop timing follows the model, not the clock (option `hop_touchdown`): a model still on the ground
        when the clip's flight begins keeps pushing, the clip held at its last contact frame, until it
        takes off by the same rule (at most takeoff_wait_s; self._hop_clock); a model landing before
        the clip (a foot touching while the COM descends) ends its flight there, the clip held at its
        landing frame until the clock reaches it. Measured on the jumping jack (README "muscle_whole_body
        hops"): without these the model, in flight by the clock, pushed its feet on the ground with no
        support in the model (the limit and joint rows' residuals 1e7-1e9)."""
        pr = self.params
        self._wait_hold = -1
        if i <= self._air_until:
            if pr["hop_touchdown"] and touching and vy < 0.0:
                self._land_hold = int(ref.flight_end[self._hop[1]]) + 1
                self._air_until = i - 1
                return False
            return True
        if self._land_hold > i:
            return False  # landed before the clip (still in its flight): no new flight
        if not ref.contacts[i].any():
            f0 = int(ref.flight_start[i])
            if pr["hop_touchdown"]:
                if self._hop is not None and self._hop[1] == f0:
                    return False  # this flight is flown and landed
                if touching and i - f0 < pr["takeoff_wait_s"] * ref.hz and not self._hop_takeoff(F, vy, ref, f0 - 1, f0):
                    self._wait_hold = f0 - 1  # still on the ground: the clip waits at its take-off
                    return False
            fe = int(ref.flight_end[f0])
            self._air_until, self._hop = max(fe, i + fe - f0), (i, f0)
            return True
        nf = int(ref.next_flight[i])
        if nf < 0 or (nf - i) > pr["takeoff_window_s"] * ref.hz:
            return False
        if self._hop_takeoff(F, vy, ref, i, nf):
            self._air_until, self._hop = int(ref.flight_end[nf]), (i, nf)
            return True
        return False

    def _hop_takeoff(self, F, vy, ref, i, nf) -> bool:
        """The take-off rule: the COM rising at the clip's take-off height above the feet (flight at nf)
        while the clip's COM rises at frame i."""
        soles = self._soles(F)
        h = float(F.com_total[1] - 0.5 * (soles["right"][1] + soles["left"][1]))
        return vy > 0.0 and h >= self._hop_h_takeoff(ref, nf) and ref.com_vel[i][1] > 0.0

    def _hop_clock(self, i) -> int:
        """The clip frame the rows follow (hops): the clip's last contact frame while the model, late,
        still pushes in the clip's flight; the clip's landing frame while the model, landed before the
        clip, waits for the clip's clock (each at most the clip's flight: 0.13-0.15 s on the jumping jack)."""
        if self._wait_hold >= 0:
            return self._wait_hold
        return max(i, self._land_hold)

    def _hop_frame(self, ref, i) -> int:
        """The clip frame a model in flight follows: the clip's flight start + the steps since the
        model's take-off, at most the clip's last flight frame."""
        i_to, f0 = self._hop
        return min(f0 + (i - i_to), int(ref.flight_end[f0]))

    def _hop_v_need(self, ref, nf) -> float:
        """Take-off vertical COM speed for the clip's flight starting at frame nf, m/s."""
        return self.params["takeoff_margin"] * GRAVITY * self._flight_s(ref, nf) / 2.0

    @staticmethod
    def _hop_h_takeoff(ref, nf) -> float:
        """The clip's COM height above its soles at the last contact frame before the flight at nf, m."""
        k = max(nf - 1, 0)
        return float(ref.com[k][1] - 0.5 * (ref.soles[k, 0, 1] + ref.soles[k, 1, 1]))

    def _hop_pushing(self, ref, i) -> bool:
        """A hop's push: the clip's COM rising within push_window_s before its next flight."""
        nf = int(ref.next_flight[i])
        return 0 <= nf - i <= self.params["push_window_s"] * ref.hz and ref.com_vel[i][1] > 0.0

    def _hop_push_acc(self, ref, i, h, vy, a_y) -> float:
        """A hop's push (the clip's COM rising within push_window_s before a flight): the constant vertical
        COM acceleration that reaches the take-off speed v = takeoff_margin g T_f / 2 (T_f the clip's
        flight) at the clip's take-off height above the support (h: the actual COM height above it, m);
        elsewhere a_y (the clip's, PD)."""
        nf = int(ref.next_flight[i])
        if nf < 0 or (nf - i) > self.params["push_window_s"] * ref.hz or ref.com_vel[i][1] <= 0.0:
            return a_y
        v_need = self._hop_v_need(ref, nf)
        h_to = self._hop_h_takeoff(ref, nf)
        return (v_need ** 2 - max(vy, 0.0) ** 2) / (2.0 * max(h_to - h, 0.02))

    def _flight_feet(self, add, F, v, c, cv, ref, i, stance, c_ref, Rh, air) -> None:
        """Feet without support in a hop's flight or landing (not yet touching where the clip has
        contact). In the model's flight each sole follows the clip's flight from its take-off on (the
        clip's frame f0 + steps since the model's take-off, to the clip's last flight frame): its
        height above the ground as the clip's (the feet leave the ground however early the push ended)
        and its horizontal place relative to the COM as the clip's. Landing: the clip's sole relative to
        the COM, vertically too (the legs reach for the ground).

        Weight w_flight_foot 3: at 10 the rows asked 40-57 m/s² per sole at the push-to-flight switch and
        saturated the leg muscles (jumping jack, seeds 0-9, calibration 1, activation dynamics: 13 hops
        leave the ground instead of 8, mean fall 3.23 s instead of 3.62 s)."""
        pr = self.params
        soles = self._soles(F)
        j = self._hop_frame(ref, i) if air else i
        for si, sw in enumerate(("right", "left")):
            if sw in stance or (stance and not c_ref[si]):  # supported, or a swing row of the stance block
                continue
            Js = F.point_jacobian(self.foot_body[sw], soles[sw])
            p_des = c + Rh @ (ref.soles[j, si] - ref.com[j])
            v_des = cv + Rh @ (self._sole_vel[j, si] - ref.com_vel[j])
            if air:
                p_des[1], v_des[1] = ref.soles[j, si, 1], self._sole_vel[j, si, 1]
            a_ft = pr["flight_foot_kp"] * (p_des - soles[sw]) + pr["flight_foot_kd"] * (v_des - Js @ v)
            add(Js, None, a_ft, pr["w_flight_foot"], "flight_" + sw)

    # --- walking: a foot the clip lifts while the physics still has it on the ground -------------
    def _walking_contacts(self, ref) -> np.ndarray:
        """(n, 2) the clip's foot contacts at the simulation rate. Walking (option `walk_contact_height_m`
        > 0): each labelled contact run is extended backward (heel strike) and forward (toe-off) over the
        steps where the clip's lowest sole corner stays within walk_contact_height_m of the clip's ground.
        The clip's labels (deficit.motion.contacts.detect_contacts) also ask the foot to move slower than
        0.4 m/s, which cuts the rolling heel strike and toe-off: measured, every walk clip (the built-in
        walk, the OpenSim trial, MASS's walk, CMU 35_02) then has no double support at all, so the
        controller held the landing foot in the air while the body fell forward over the pushing foot's
        toes (OpenSim trial, torque-only: physical COP 15-40 cm behind the COM from 0.1 s on)."""
        c = np.asarray(ref.contacts, bool).copy()
        hgt = self.params["walk_contact_height_m"]
        if not self.params["walking"] or not hgt:
            return c
        n = c.shape[0]
        corners = self.rig.sole_corners()  # (4, 3) in the foot frame
        low = np.zeros((n, 2))
        kin = self.kin
        for s0 in range(0, n, 2048):
            blk = slice(s0, min(n, s0 + 2048))
            Rb, Pb, _ = kin.fk_batch(ref.root_pos[blk], ref.root_quat[blk], ref.q_sph[blk], ref.q_rev[blk])
            for si, sd in enumerate(("right", "left")):
                b = kin.body_index[self.rig.foot[sd]]
                pts = Pb[:, b][:, None, :] + np.einsum("tab,kb->tka", Rb[:, b], corners)
                low[blk, si] = pts[:, :, 1].min(axis=1)
        near = low - np.percentile(low, 2) < hgt
        for si in range(2):
            col = c[:, si].copy()
            for k in range(1, n):  # forward: toe-off
                if col[k - 1] and near[k, si]:
                    col[k] = True
            for k in range(n - 2, -1, -1):  # backward: heel strike
                if col[k + 1] and near[k, si]:
                    col[k] = True
            c[:, si] = col
        return c

    def _com_target_walking(self, c_tgt, c) -> np.ndarray:
        """Walking only (option `walk_com_h_pos`, default off = False): the horizontal COM is regulated
        by its velocity alone (the next foot placement, not the stance foot, corrects its position, as in
        SIMBICON); the clip's COM-to-sole offset jumps at each landing when the actual step length differs
        from the clip's, which asked for a_com_max forward (measured on the OpenSim trial: target 0.25 m
        ahead of the COM after the first heel strike)."""
        if not self.params["walking"] or self.params["walk_com_h_pos"]:
            return c_tgt
        out = np.array(c_tgt, float)
        out[[0, 2]] = c[[0, 2]]
        return out

    def _heel_off_flat(self, stance, ref, i) -> list:
        """The stance feet brought flat. Walking (option `heel_off_s` > 0): a stance foot whose clip contact
        ends within heel_off_s follows the clip's ankle instead (the heel rises in terminal stance and the
        forefoot corners carry the load; held flat, the stance leg has to bend and the pelvis sank 6 cm
        below the clip's by the end of the first stance of the OpenSim trial)."""
        hs = self.params["heel_off_s"]
        if not self.params["walking"] or not hs:
            return list(stance)
        sides = {"right": 0, "left": 1}
        return [sd for sd in stance if self._lift[i, sides[sd]] > hs * ref.hz]

    def _swing_feet(self, stance, touching, c_ref) -> list:
        """The feet given a swing row: not in stance and not in contact in the clip; walking (option
        `walk_landing`) also a foot the clip has landed that has not touched the ground yet (it keeps its
        swing target, the clip's sole on the ground, instead of being left to the joint PD alone:
        measured on the OpenSim trial, torque-only, the right foot touched 0.2 s after the clip's
        heel strike while the body fell forward over the left toes)."""
        sides = {"right": 0, "left": 1}
        landing = self.params["walking"] and self.params["walk_landing"]
        if not landing:
            return [sw for sw in ("right", "left") if sw not in stance and not c_ref[sides[sw]]]
        # and only a foot off the ground: a lifting foot still on it is unloaded and left to the joint
        # PD (measured, trial torque-only seeds 0/1: 1.67/1.6 s; with a swing row on it too 1.1/1.07 s)
        return [sw for sw in ("right", "left") if sw not in stance and sw not in touching]

    def _lifting_feet(self, stance, touching) -> list:
        """Walking only: the feet PyBullet reports on the ground that the clip has already lifted (a
        toe-off that lags the clip, a swing foot that lands early). They stay in the model as support
        (their contact points can push, as the physics lets them) but are not pinned and are unloaded,
        so the swing row lifts them; without this, the model's support is smaller than the physics' and
        the swing row pulls against the ground (measured: residual of swing_left 6e4 at 0.4 s on the
        OpenSim trial, README "Walking through the muscle-aware controller")."""
        if not self.params["walking"] or not self.params["support_lifting"]:
            return []
        return [sd for sd in touching if sd not in stance]

    def _unload_lifting(self, add, stance, lifting, counts, nb, m_tot) -> None:
        """The normal force of each lifting foot driven to zero (weight w_unload, per kg as the COM rows)."""
        if not lifting:
            return
        k0 = sum(counts[:len(stance)])
        for sd, npts in zip(lifting, counts[len(stance):]):
            Fy = np.zeros((1, nb))
            for k in range(k0, k0 + npts):
                Fy[0, 4 * k:4 * k + 4] = self._V[1]
            add(None, Fy / m_tot, np.zeros(1), self.params["w_unload"], "lift_" + sd)
            k0 += npts

    def _build(self, p, body, state, t_s: float) -> dict:
        ref = self._ensure_ref()
        if getattr(self, "_sole_vel_ref", None) is not ref:
            self._sole_vel = np.gradient(ref.soles, 1.0 / ref.hz, axis=0) if ref.n > 1 else np.zeros_like(ref.soles)
            self._sole_vel_ref = ref
        if getattr(self, "_lift_ref", None) is not ref:
            self._contacts = self._walking_contacts(ref)
            # steps until each foot's clip contact ends (a large number when it does not end soon)
            n_ = ref.contacts.shape[0]
            lift = np.full((n_, 2), 10 ** 9)
            for si in range(2):
                nxt = 10 ** 9
                for k in range(n_ - 1, -1, -1):
                    if not self._contacts[k, si]:
                        nxt = k
                    lift[k, si] = nxt - k
            self._lift, self._lift_ref = lift, ref
        kin, pr, nd = self.kin, self.params, self.nd
        nv = 6 + nd
        i = ref.index(t_s)
        F, v = self._read(state)
        qd = v[6:]
        cpts = []
        for cp in p.getContactPoints(bodyA=body):
            hit = self._foot_links.get(cp[3])
            if hit is not None and cp[2] != body:
                cpts.append((hit[0], hit[1], np.asarray(cp[5], float)))
        touching = [sd for sd in ("right", "left") if any(c[0] == sd for c in cpts)]
        Jc = F.com_jacobian()
        c = F.com_total
        cv = Jc @ v
        air = False
        if pr["flight"]:
            air = self._hop_airborne(F, float(cv[1]), ref, i, touching)
            i = self._hop_clock(i)  # the clip frame the rows follow: held while the model is early or late
        self._Rh = self._heading_rotation(ref, i) if pr["heading_frame"] else None
        Rh = self._Rh if self._Rh is not None else np.eye(3)
        # --- support ---------------------------------------------------------------------------
        c_ref = self._contacts[i]
        ref_stance = [sd for sd, c in zip(("right", "left"), c_ref) if c]
        flat = self._flat_count = flat_step_counts(cpts, self._flat_count)
        stance = [sd for sd in ref_stance if sd in touching] or touching
        lifting = self._lifting_feet(stance, touching)
        # contact points: a flat stance sole's inset corners; a foot touching on an edge or a corner:
        # PyBullet's contact points on it (a heel strike, a toe-off), so the model is never without
        # the support that the physics has
        corners, bodies, flat_feet, counts = [], [], [], []
        for sd in stance + lifting:
            b = self.foot_body[sd]
            if pr["flat_steps"] <= 0 or flat[sd] >= pr["flat_steps"]:
                pts = F.pos[b] + (self.sole_point + self._inset_corners) @ F.R[b].T
                if pr["corner_height_m"] is not None:
                    # a heel strike or a toe-off: only the corners near the ground can push
                    low = pts[:, 1] < pts[:, 1].min() + pr["corner_height_m"]
                    pts = pts[low]
                if len(pts) == 4:
                    flat_feet.append(sd)
                pb = [b] * len(pts)
            else:
                sel = [c for c in cpts if c[0] == sd]
                pts = np.array([c[2] for c in sel])
                pb = [c[1] for c in sel]
            corners += list(pts)
            bodies += pb
            counts.append(len(pts))
        if air:  # hops, from take-off to the clip's touch-down: no support in the model, whatever touches
            stance, corners, bodies, flat_feet, counts = [], [], [], [], []
        nc = len(corners)
        nb = 4 * nc
        Jcs = [F.point_jacobian(b, pt) for b, pt in zip(bodies, corners)]
        JV = np.zeros((nv, nb))
        for k, J in enumerate(Jcs):
            JV[:, 4 * k:4 * k + 4] = J.T @ self._V
        # --- joint PD targets -------------------------------------------------------------------
        ij = self._hop_frame(ref, i) if air else i  # a hop's flight: the clip's flight from the model's take-off on
        qr_sph = ref.q_sph[ij].copy()
        flat_targets = self._heel_off_flat(stance, ref, ij)
        if flat_targets:
            qr_sph = self._flat_stance_feet(F, qr_sph, flat_targets)
        q_rev, qdd_j = joint_pd_accelerations(self, kin, state, ref, ij, qr_sph, qd, stance, pr)
        M = F.mass_matrix()
        # --- rows ---------------------------------------------------------------------------------
        rows_q, rows_b, rhs, labels = [], [], [], []

        def add(Aq, Ab, r, wgt, label=""):
            wgt = np.broadcast_to(np.asarray(wgt, float), (Aq.shape[0] if Aq is not None else Ab.shape[0],))
            rows_q.append(wgt[:, None] * Aq if Aq is not None else np.zeros((len(wgt), nv)))
            rows_b.append(wgt[:, None] * Ab if Ab is not None else np.zeros((len(wgt), nb)))
            rhs.append(wgt * r)
            labels.extend([label] * len(wgt))

        m_tot = float(np.sum(kin.mass))
        soles, sup_act, sup_ref = self._support(F, ref, i, stance)
        sides = {"right": 0, "left": 1}
        c_tgt = a_com = None
        if stance:
            c_tgt = self._com_target(soles, ref, i, stance, Rh)
            c_tgt = self._com_target_walking(c_tgt, c)
            a_ff = Rh @ ref.com_acc[i]
            a_com = a_ff + pr["wb_com_kp"] * (c_tgt - c) + pr["wb_com_kd"] * (Rh @ ref.com_vel[i] - cv)
            a_com = _clip_norm(a_com - a_ff, pr["a_com_max"]) + a_ff
            if pr["flight"]:
                a_com[1] = self._hop_push_acc(ref, i, float(c[1] - sup_act[1]), float(cv[1]), a_com[1])
            # support points do not slide (a lifting foot's points may: it is leaving the ground)
            for J in Jcs[:sum(counts[:len(stance)])]:
                add(J, None, -pr["contact_kv"] * (J @ v), pr["w_contact"], "contact")
            # COM, exactly: m c'' = Σ f + m g
            Fsum = np.zeros((3, nb))
            for k in range(nc):
                Fsum[:, 4 * k:4 * k + 4] = self._V
            add(None, Fsum / m_tot, a_com - np.array([0.0, -GRAVITY, 0.0]),
                [pr["w_com_h"], pr["w_com"], pr["w_com_h"]], "com")
            if pr["w_am"]:
                # angular momentum about the COM, exactly: L' = Σ (p_k - c) x f_k
                L = F.momentum(v, c)[0]
                Am = np.zeros((3, nb))
                for k in range(nc):
                    Am[:, 4 * k:4 * k + 4] = _skew(corners[k] - c) @ self._V
                add(None, Am, -pr["am_kd"] * L, pr["w_am"], "am")
            # centre of pressure near each flat sole's centre
            if pr["w_cop"] or pr["w_cop_pitch"]:
                wcop = np.array([pr["w_cop"], 0.0, pr["w_cop_pitch"]])
                k0 = 0
                for sd, npts in zip(stance, counts):
                    if sd in flat_feet:
                        Am = np.zeros((3, nb))
                        for k in range(k0, k0 + npts):
                            Am[:, 4 * k:4 * k + 4] = _skew(corners[k] - soles[sd]) @ self._V
                        add(None, Am / m_tot, np.zeros(3), wcop, "cop_" + sd)  # per kg, as the COM rows
                    k0 += npts
            # a stance foot the clip is about to lift is unloaded first (its normal force ramped to zero
            # over unload_s), so the support does not vanish from the model at once
            if pr["w_unload"] and len(stance) == 2:
                k0 = 0
                for sd, npts in zip(stance, counts):
                    left_steps = self._lift[i, sides[sd]]
                    u = 1.0 - left_steps / max(pr["unload_s"] * ref.hz, 1.0)
                    if pr["flight"] and i + left_steps == ref.next_flight[i]:
                        u = 0.0  # a hop's take-off: both feet push to the end (the flight rule takes over)
                    if u > 0.0:
                        Fy = np.zeros((1, nb))
                        for k in range(k0, k0 + npts):
                            Fy[0, 4 * k:4 * k + 4] = self._V[1]
                        add(None, Fy / m_tot, np.zeros(1), pr["w_unload"] * u, "unload_" + sd)
                    k0 += npts
            self._unload_lifting(add, stance, lifting, counts, nb, m_tot)
            # stance soles stay flat
            ax, _ = F.dof_axes()
            for sd in flat_targets:  # every supporting sole is brought flat (also one landing on an edge)
                b = self.foot_body[sd]
                Jw = ax.T.copy()
                Jw[:, :3] = 0.0
                Jw[:, ~kin.anc[b]] = 0.0
                R_flat = _rot_y(_heading(F.R[b]))
                from scipy.spatial.transform import Rotation

                tilt = Rotation.from_matrix(R_flat @ F.R[b].T).as_rotvec()
                add(Jw, None, pr["foot_kp"] * tilt - pr["foot_kd"] * (Jw @ v), pr["w_foot"], "flat_" + sd)
            # swing soles where the clip has them relative to the COM (+ SIMBICON placement on walks)
            st0 = stance[0]
            d_err = (c - soles[st0]) - Rh @ (ref.com[i] - ref.soles[i, sides[st0]])
            v_err = cv - Rh @ ref.com_vel[i]
            place = pr["swing_cd"] * d_err + pr["swing_cv"] * v_err
            place[1] = 0.0
            for sw in self._swing_feet(stance, touching, c_ref):
                si = sides[sw]
                Js = F.point_jacobian(self.foot_body[sw], soles[sw])
                p_des = c + Rh @ (ref.soles[i, si] - ref.com[i]) + place
                p_des[1] = ref.soles[i, si][1]
                v_des = cv + Rh @ (self._sole_vel[i, si] - ref.com_vel[i])
                v_des[1] = self._sole_vel[i, si][1]
                a_sw = pr["swing_kp"] * (p_des - soles[sw]) + pr["swing_kd"] * (v_des - Js @ v)
                add(Js, None, a_sw, pr["w_swing"], "swing_" + sw)
            # pelvis orientation (damped with the pelvis's angular velocity)
            q_err = quat_mul(ref.root_quat[i], quat_conj(self._base_quat))
            if self._Rh is not None:
                from scipy.spatial.transform import Rotation

                q_err = quat_mul(Rotation.from_matrix(Rh @ Rotation.from_quat(ref.root_quat[i]).as_matrix()).as_quat(),
                                 quat_conj(self._base_quat))
            alpha = pr["wb_orient_kp"] * quat_to_rotvec(q_err) - pr["wb_orient_kd"] * v[3:6]
            alpha = _clip_norm(alpha, pr["alpha_max"])
            Ao = np.zeros((3, nv))
            Ao[:, 3:6] = np.eye(3)
            add(Ao, None, alpha, pr["w_orient"], "pelvis")
        if pr["flight"]:
            self._flight_feet(add, F, v, c, cv, ref, i, stance, c_ref, Rh, air)
        Aj = np.zeros((nd, nv))
        Aj[:, 6:] = np.eye(nd)
        wj = np.where(self._is_leg, pr["w_joint"], pr["w_upper"])
        for sd in stance:
            wj[self.leg_dofs[sd]] *= pr["w_stance_joint"]
        if pr["flight"] and (air or self._hop_pushing(ref, i) or
                             (self._air_until >= 0 and i - self._air_until <= pr["hop_land_s"] * ref.hz)):
            # a hop's push and flight: the arms' and trunk's PD rows lighter (w_upper 3 -> 0.3). At 3 the
            # deltoids saturate raising the arms during the push, stay active into the flight (activation
            # dynamics), and the arms' upward acceleration keeps the feet pressed on the ground: no flight
            wj[~self._is_leg] = pr["w_hop_upper"]
        if pr["qdd_max"] is not None:  # a bounded PD demand: an error a joint's muscles cannot correct asks a bounded effort
            qdd_j = np.clip(qdd_j, -pr["qdd_max"], pr["qdd_max"])
        if pr["joint_inertia_weight"]:
            # each joint's PD row in torque-like units (its own inertia): a light distal axis (a foot's
            # twist) is no longer worth saturating the muscles that barely reach it
            Md = np.diag(M)[6:]
            wj = wj * np.sqrt(Md / np.median(Md))
        add(Aj, None, qdd_j, wj, "joint")
        for dof, qdd_lim in limit_accelerations(self, q_rev, qd, pr):
            row = np.zeros((1, nv))
            row[0, 6 + dof] = 1.0
            add(row, None, np.array([qdd_lim]), pr["w_limit"], "limit")
        h = self._bias(p, body, state, v)
        self.last = dict(stance=stance, flat=flat_feet, com=c, com_vel=cv, com_tgt=c_tgt, a_com=a_com, n_contacts=nc,
                         air=bool(air), touching=touching,
                         lifting=lifting, com_vel_ref=Rh @ ref.com_vel[i], corners=np.array(corners),
                         com_sole_err=d_err if stance else None)  # COM relative to the stance sole minus the clip's
        return dict(M=M, h=h, JV=JV, Tq=np.vstack(rows_q), Ub=np.vstack(rows_b), r=np.concatenate(rhs),
                    nb=nb, nc=nc, V=self._V, labels=labels)
