"""The capacity criterion (issue 17 §1): can the weakened muscles still produce the healthy motion?

After van der Krogt et al. 2012 and Steele et al. 2012 (and the reserve criteria of CMC / Static
Optimization studies): the healthy motion is the full-strength (100 %) episode of the same motion
and seed, re-simulated deterministically (`record_healthy`, no other forward simulation). At every
recorded frame (30 Hz) it keeps the muscle state of that instant: moment arms G (ndof × M), the
force per unit activation c (f0 f_l f_v at strength 1), the passive force p and the activations a,
the joint torques those muscles apply, τ_h = G (a∘c + p), and the ground contacts (points, their
Jacobians J over the floating base, friction frames, the forces λ_h PyBullet applied). With λ_h,
τ_h produced the healthy accelerations: M q̈ + h = Sᵀ τ_h + Jᵀ λ_h.

At level s of a weakened muscle set (scale vector σ: s on the set, 1 elsewhere), per frame
(`reserves`), with the motion (q, q̇, q̈) fixed, any (τ, λ) with Sᵀ τ + Jᵀ λ = Sᵀ τ_h + Jᵀ λ_h
reproduces it: the six root rows keep the body's net external wrench, the joint rows give
τ = τ_h + J_jᵀ (λ_h − λ). So

    min_{u, β}  ‖W (G (c∘u) + G (σ∘p) + J_jᵀ D β − τ_h − J_jᵀ λ_h)‖² + ‖W_r (J_rᵀ D β − J_rᵀ λ_h)‖² + ε ‖(u, β)‖²
    0 ≤ u ≤ σ (u = σ∘a, a ∈ [0, 1]),   0 ≤ β ≤ CONTACT_FORCE_MAX   (λ = D β: Bullet's friction pyramid)
    reserve r = τ_h + J_jᵀ λ_h − G (σ∘p) − G (c∘u) − J_jᵀ D β    (N·m per DoF: what the muscles cannot give)

with W = diag(1 / peak_j), peak_j the healthy peak |τ_h| of DoF j (floored at PEAK_FLOOR_FRACTION
of the largest, so a DoF that carries almost nothing is not weighted without bound), W_r = ROOT_WEIGHT
over the body weight (the root rows are kept to a fraction of a percent), ε = EFFORT_WEIGHT (tiny: the
residual is minimized first), τ_p(σ) = G (σ∘p) (passive force scales with f0 as in the episodes; G p
with `keep_passive_force`). `contacts="fixed"` drops β (the contact forces stay λ_h). The solver is
the coordinators' exact active-set bounded least squares (deficit.control.coordinators.solvers).

Why "monotone by construction": only the upper bounds σ depend on the level, so a weaker level's
feasible set is a subset of a stronger one's and the optimum (the weighted residual plus ε‖x‖²)
can only grow (`reserve_total`, exact when passive force is kept; with scaled passive force the
passive term also moves, so it holds up to that term: measured, and flagged per row by
`monotone_capacity`, as is a worst action's share falling). At 100 % the healthy activations and
contact forces are feasible with zero residual, so the reserve is zero up to the ε term.

Per DoF ("action": hip flexion/extension, ab/adduction, rotation, knee, ankle, shoulder... one per
joint axis, `action_label`) the reserve's RMS over frames and its peak |r| are divided by that
DoF's healthy peak moment. The criterion (`reserve_rms`) is the worst DoF's RMS ratio; a level is
*reproducible* when reserve_rms <= the reserve tolerance (default 5 %, `--reserve-tolerance`), and
the one tolerance rule (tolerance.tolerance_walk) gives the capacity threshold.

Not modelled: the contact points are the healthy episode's (a weaker character could also step
differently, which is what survival measures), and a compliant tendon's c and p are its equilibrium
at the healthy activation (a linearization).
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from deficit.experiments.tolerance import NEGLIGIBLE_RESERVE
from deficit.sim.records import EpisodeConfig, stable_hash

CAPACITY_VERSION = 2  # part files of another version are recomputed
CRITERIA = ("survival", "capacity", "both")
DEFAULT_CRITERION = "both"
DEFAULT_RESERVE_TOLERANCE = 0.05  # reserve RMS <= 5 % of the healthy peak joint moment (CMC/SO reserve criteria)
EFFORT_WEIGHT = 1e-6  # ε: the residual first; effort only breaks ties
PEAK_FLOOR_FRACTION = 0.05  # a DoF's peak moment is floored at this fraction of the largest DoF peak
SOLVER_TOL = 1e-10
SOLVER_MAX_ITER = 500


# --------------------------------------------------------------------------------------------
# Anatomical names of the DoFs

_AXIS_ACTIONS = {
    "hip": {"x": "hip ab/adduction", "y": "hip rotation", "z": "hip flexion/extension"},
    "knee": {"": "knee flexion/extension"},
    "ankle": {"x": "ankle inversion/eversion", "y": "ankle rotation", "z": "ankle plantar/dorsiflexion"},
    "shoulder": {"x": "shoulder ab/adduction", "y": "shoulder rotation", "z": "shoulder flexion/extension"},
    "elbow": {"": "elbow flexion/extension"},
    "chest": {"x": "trunk lateral bending", "y": "trunk rotation", "z": "trunk flexion/extension"},
    "neck": {"x": "neck lateral bending", "y": "neck rotation", "z": "neck flexion/extension"},
}


def action_label(dof: str) -> str:
    """'right_hip.x' -> 'right hip ab/adduction'; unknown DoFs keep their name."""
    joint, _, axis = dof.partition(".")
    side, _, base = joint.partition("_") if joint.startswith(("left_", "right_")) else ("", "", joint)
    name = _AXIS_ACTIONS.get(base, {}).get(axis)
    if name is None:
        return dof
    return f"{side} {name}" if side else name


# --------------------------------------------------------------------------------------------
# The healthy motion


@dataclass
class HealthyMotion:
    """The healthy (100 %) episode's muscle state per recorded frame (F frames)."""

    time_s: np.ndarray  # (F,)
    moment_arms: np.ndarray  # (F, ndof, M): G, N·m per N
    capacity_n: np.ndarray  # (F, M): force per unit activation at full strength
    passive_n: np.ndarray  # (F, M): passive force at full strength
    activation: np.ndarray  # (F, M)
    dof_names: list[str]
    muscle_names: list[str]
    episode_id: str = ""
    survived_frames: int = 0
    clip_frames: int = 0
    success: bool = True
    wall_time_s: float = math.nan
    # contacts with the ground per frame (None: not recorded): world Jacobians of the contact points
    # (K, 3, nv) over the floating base (6 root rows first, then the joint DoFs), contact frames
    # (K, 3, 3) rows normal (into the body), lateral 1, lateral 2, and the healthy forces on the body
    # (K, 3) as PyBullet reports them; mu the combined friction coefficient; mass_kg the body's
    contact_jacobian: list | None = None
    contact_frame: list | None = None
    contact_force_n: list | None = None
    mu: float = 0.0
    mass_kg: float = 0.0
    # the joint moments to reproduce (F, ndof), when they are not the muscles' own (a clip's inverse
    # dynamics: deficit.experiments.clip_capacity); None: tau_h = G (a c + p) of the episode
    demand_nm: np.ndarray | None = None

    @property
    def has_contacts(self) -> bool:
        return self.contact_jacobian is not None

    @property
    def torque_nm(self) -> np.ndarray:
        """(F, ndof) τ_h = G (a∘c + p): the joint torques of the healthy muscles (or `demand_nm`)."""
        if self.demand_nm is not None:
            return np.asarray(self.demand_nm, dtype=float)
        f = self.activation * self.capacity_n + self.passive_n
        return np.einsum("fjm,fm->fj", self.moment_arms, f)

    @property
    def peak_nm(self) -> np.ndarray:
        """(ndof,) healthy peak |joint moment| per DoF."""
        t = self.torque_nm
        return np.abs(t).max(axis=0) if len(t) else np.zeros(len(self.dof_names))


def healthy_config(config: EpisodeConfig) -> EpisodeConfig:
    """The full-strength episode of `config`'s motion, seed and settings (no weakened muscle: the
    same simulation as the sweep's 100 % episodes, bit for bit)."""
    return dataclasses.replace(config, strength={}, target="", side="both", level=1.0)


def record_healthy(config: EpisodeConfig) -> HealthyMotion:
    """Re-simulate the healthy episode of `config` (deterministic) and record its muscle state at
    every recorded frame. Reading the state changes nothing in the simulation (pure evaluations)."""
    from deficit.sim.episode import run_episode
    from deficit.skeleton.dynamics import Kinematics

    cfg = healthy_config(config)
    rec: dict[str, list] = {"t": [], "G": [], "c": [], "p": [], "a": [], "J": [], "E": [], "f": []}
    names: dict[str, Any] = {}

    def on_frame(sim, t_s, activation):
        layer = sim.muscles
        if not names:
            names["dofs"] = list(sim.spec.dof_names)
            names["muscles"] = list(layer.names)
            names["kin"] = Kinematics(sim.spec)
            names["bodies"] = [names["kin"].body_index[j.child] for j in sim.spec.joints]
            names["mu"] = {}
        kin = names["kin"]
        fr = kin.fk_state(sim.io.read())
        J, E, F = [], [], []
        for c in sim.p.getContactPoints(sim.body, sim.plane):
            link = int(c[3])
            body = 0 if link < 0 else names["bodies"][link]
            if link not in names["mu"]:  # Bullet combines friction as the product of the two bodies'
                names["mu"][link] = min(10.0, float(sim.p.getDynamicsInfo(sim.plane, -1)[1])
                                        * float(sim.p.getDynamicsInfo(sim.body, link)[1]))
            n, t1, t2 = np.array(c[7]), np.array(c[11]), np.array(c[13])
            J.append(fr.point_jacobian(body, np.array(c[5], dtype=float)))
            E.append(np.stack([n, t1, t2]))
            F.append(float(c[9]) * n + float(c[10]) * t1 + float(c[12]) * t2)  # the force on the body
        rec["J"].append(np.array(J).reshape(len(J), 3, kin.nv))
        rec["E"].append(np.array(E).reshape(len(E), 3, 3))
        rec["f"].append(np.array(F).reshape(len(F), 3))
        names["mass"] = kin.total_mass
        G, length = layer.moment_arms_fast(*sim.link_pos_quat())
        st = layer.muscle_state(length, sim.timestep_s)  # reads the l̄ history, does not advance it
        rec["t"].append(float(t_s))
        rec["G"].append(np.array(G, dtype=float))
        rec["c"].append(np.array(st.active_capacity_n, dtype=float))
        rec["p"].append(np.array(st.passive_n, dtype=float))
        rec["a"].append(np.array(activation, dtype=float))

    t0 = time.perf_counter()
    res = run_episode(cfg, traces=False, frame_callback=on_frame)
    if not rec["t"]:
        raise RuntimeError(f"healthy episode {cfg.episode_id()} ({cfg.motion}, seed {cfg.seed}) recorded no frame")
    return HealthyMotion(
        time_s=np.asarray(rec["t"]), moment_arms=np.stack(rec["G"]), capacity_n=np.stack(rec["c"]),
        passive_n=np.stack(rec["p"]), activation=np.stack(rec["a"]), dof_names=names["dofs"],
        muscle_names=names["muscles"], episode_id=cfg.episode_id(), survived_frames=int(res.survived_frames),
        clip_frames=int(res.clip_frames), success=bool(res.success), wall_time_s=time.perf_counter() - t0,
        contact_jacobian=rec["J"], contact_frame=rec["E"], contact_force_n=rec["f"],
        mu=min(names["mu"].values()) if names["mu"] else 0.0, mass_kg=float(names["mass"]))


# --------------------------------------------------------------------------------------------
# The reserve at one level


def dof_weights(healthy: HealthyMotion) -> np.ndarray:
    """1 / peak_j with the peak floored at PEAK_FLOOR_FRACTION of the largest (ndof,)."""
    peak = healthy.peak_nm
    top = float(peak.max()) if len(peak) else 0.0
    floor = max(PEAK_FLOOR_FRACTION * top, 1e-9)
    return 1.0 / np.maximum(peak, floor)


CONTACT_MODES = ("redistribute", "fixed")
DEFAULT_CONTACTS = "redistribute"
ROOT_WEIGHT = 100.0  # the six root rows (the body's net external wrench) are kept, heavily weighted
CONTACT_FORCE_MAX = 10.0  # per friction-pyramid edge, in body weights
PYRAMID_SIGNS = ((1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0))


def _contact_terms(healthy: HealthyMotion, f: int):
    """(Jt_root (6, 4K), Jt_joint (ndof, 4K), Jt_joint λ_h (ndof,), Jt_root λ_h (6,)) of frame f, in
    units of the body weight per edge: each contact's force is Σ_e β_e (n + μ (±t1 ±t2)), β_e >= 0
    (the pyramid of Bullet's friction box |f_t,i| <= μ f_n), β in body weights."""
    J = healthy.contact_jacobian[f]
    K = len(J)
    if K == 0:
        return None
    E = healthy.contact_frame[f]
    mg = healthy.mass_kg * 9.81
    edges = np.empty((K, 3, 4))
    for e, (s1, s2) in enumerate(PYRAMID_SIGNS):
        edges[:, :, e] = E[:, 0] + healthy.mu * (s1 * E[:, 1] + s2 * E[:, 2])
    JtD = np.einsum("kin,kie->nke", J, edges).reshape(J.shape[2], 4 * K) * mg  # (nv, 4K)
    lam_h = healthy.contact_force_n[f]
    lam = np.einsum("kin,ki->n", J, lam_h)  # (nv,) generalized force of λ_h
    # λ_h on the edges (a warm start): β_(s1,s2) = (f_n + s1 f_1/μ + s2 f_2/μ) / 4, clipped at 0
    fn, f1, f2 = (np.einsum("ki,ki->k", E[:, i], lam_h) for i in range(3))
    mu = max(healthy.mu, 1e-9)
    beta = np.stack([(fn + s1 * f1 / mu + s2 * f2 / mu) / 4 for s1, s2 in PYRAMID_SIGNS], axis=1)
    return JtD[:6], JtD[6:], lam[6:], lam[:6], np.clip(beta.reshape(-1) / mg, 0.0, CONTACT_FORCE_MAX)


def reserves(healthy: HealthyMotion, scale: np.ndarray, keep_passive_force: bool = False,
             weights: np.ndarray | None = None, contacts: str = DEFAULT_CONTACTS,
             info: dict | None = None) -> tuple[np.ndarray, float]:
    """(reserve (F, ndof) N·m, objective) at strength scales `scale` (M,) in [0, 1].

    contacts "redistribute" (when the motion has its contacts recorded): the contact forces are
    variables too, in their friction pyramids, with the body's net external wrench (the six root
    rows of the equations of motion) kept as in the healthy frame, so the load can move, e.g. between
    the feet in double support; "fixed": the healthy contact forces (in τ_h).

    objective = mean over frames of the minimized ‖W r‖² (+ root rows) + ε‖x‖²: the quantity a
    weaker level can never make smaller (nested feasible sets, same objective). `info` (a dict)
    receives root_residual: the largest change of the body's net external force or moment (N, N·m
    about the base origin) over the frames, in body weights (0 with fixed contacts)."""
    from deficit.control.coordinators.solvers import active_set_ridge

    if contacts not in CONTACT_MODES:
        raise ValueError(f"contacts: {contacts!r} is not one of {', '.join(CONTACT_MODES)}")
    scale = np.clip(np.asarray(scale, dtype=float), 0.0, 1.0)
    M = len(healthy.muscle_names)
    if scale.shape != (M,):
        raise ValueError(f"strength scales: expected {M} values, got shape {scale.shape}")
    free_contacts = contacts == "redistribute" and healthy.has_contacts
    w = dof_weights(healthy) if weights is None else np.asarray(weights, dtype=float)
    mg = max(healthy.mass_kg * 9.81, 1e-9)
    w_root = ROOT_WEIGHT * np.array([1 / mg] * 3 + [1 / mg] * 3)  # N and N·m (about the base origin, ~1 m)
    tau = healthy.torque_nm
    out = np.zeros_like(tau)
    total = 0.0
    root_residual = 0.0
    F = len(healthy.time_s)
    for f in range(F):
        G = healthy.moment_arms[f]
        p = healthy.passive_n[f] if keep_passive_force else healthy.passive_n[f] * scale
        need = tau[f] - G @ p
        Am = G * healthy.capacity_n[f][None, :]
        ct = _contact_terms(healthy, f) if free_contacts else None
        if ct is None:
            A = np.ascontiguousarray(Am * w[:, None])
            b = np.ascontiguousarray(need * w)
            lo, hi = np.zeros(M), np.ascontiguousarray(scale)
            x0 = np.minimum(healthy.activation[f], hi)  # the healthy activations, clipped: a warm start
        else:
            Jr, Jj, lam_j, lam_r, beta_h = ct
            nb = Jr.shape[1]
            need = need + lam_j
            A = np.ascontiguousarray(np.vstack([np.hstack([Am, Jj]) * w[:, None],
                                                np.hstack([np.zeros((6, M)), Jr]) * w_root[:, None]]))
            b = np.ascontiguousarray(np.concatenate([need * w, lam_r * w_root]))
            lo = np.zeros(M + nb)
            hi = np.concatenate([scale, np.full(nb, CONTACT_FORCE_MAX)])
            x0 = np.concatenate([np.minimum(healthy.activation[f], scale), beta_h])
        x, _ = active_set_ridge(A, b, EFFORT_WEIGHT, lo, hi, x0, SOLVER_TOL, SOLVER_MAX_ITER)
        u = x[:M]
        r = need - Am @ u - (ct[1] @ x[M:] if ct is not None else 0.0)
        if ct is not None:
            root_residual = max(root_residual, float(np.abs(ct[0] @ x[M:] - ct[3]).max()) / mg)
        out[f] = r
        res = A @ x - b
        total += float(res @ res) + EFFORT_WEIGHT * float(x @ x)
    if info is not None:
        info["root_residual"] = root_residual
    return out, total / max(F, 1)


@dataclass
class LevelReserve:
    """What one level needs beyond the muscles, normalized by the healthy peak moments."""

    level: float
    reserve_rms: float  # worst DoF: RMS over frames of |r_j| / peak_j
    reserve_peak: float  # worst DoF: max over frames of |r_j| / peak_j
    worst_action: str  # DoF name of the worst RMS ratio ('' when no reserve at all)
    reserve_total: float  # sqrt(objective): the monotone-by-construction aggregate
    root_residual: float = 0.0  # redistributed contacts: largest change of the net external wrench, body weights
    rms_by_dof: dict[str, float] = field(default_factory=dict)
    peak_by_dof: dict[str, float] = field(default_factory=dict)


def level_reserve(healthy: HealthyMotion, level: float, scale: np.ndarray, keep_passive_force: bool = False,
                  weights: np.ndarray | None = None, contacts: str = DEFAULT_CONTACTS) -> LevelReserve:
    w = dof_weights(healthy) if weights is None else weights
    info: dict = {}
    r, obj = reserves(healthy, scale, keep_passive_force, w, contacts, info)
    rn = np.abs(r) * w[None, :]
    rms = np.sqrt(np.mean(rn ** 2, axis=0)) if len(rn) else np.zeros(len(w))
    peak = rn.max(axis=0) if len(rn) else np.zeros(len(w))
    k = int(np.argmax(rms)) if len(rms) else 0
    dofs = healthy.dof_names
    return LevelReserve(level=float(level), reserve_rms=float(rms[k]) if len(rms) else 0.0,
                        reserve_peak=float(peak.max()) if len(peak) else 0.0,
                        worst_action=dofs[k] if len(rms) and rms[k] > 0 else "",
                        reserve_total=math.sqrt(max(obj, 0.0)), root_residual=info.get("root_residual", 0.0),
                        rms_by_dof={d: float(v) for d, v in zip(dofs, rms)},
                        peak_by_dof={d: float(v) for d, v in zip(dofs, peak)})


def scale_vector(muscle_names: Sequence[str], muscles: Iterable[str], level: float) -> np.ndarray:
    """(M,) strength scales: `level` on `muscles`, 1 elsewhere (names exactly as in the model)."""
    index = {m: i for i, m in enumerate(muscle_names)}
    s = np.ones(len(muscle_names))
    for m in muscles:
        if m not in index:
            raise KeyError(f"muscle {m!r} is not in the healthy episode's muscle set")
        s[index[m]] = float(level)
    return s


# --------------------------------------------------------------------------------------------
# Experiments of a plan: one capacity job per (motion, target, side)


@dataclass
class CapacityJob:
    """One experiment's capacity rows: the weakened muscles at each planned level, measured on
    the healthy episode of `seed` (the experiment's lowest planned seed)."""

    motion: str
    target: str
    side: str
    muscles: list[str]
    levels: list[float]  # strongest first
    seed: int
    healthy: EpisodeConfig  # the full-strength episode to re-simulate
    keep_passive_force: bool
    contacts: str = "redistribute"  # CONTACT_MODES (defined below)
    source: str = "episode"  # CAPACITY_SOURCES: the healthy episode, or the clip's own inverse dynamics

    @property
    def key(self) -> str:
        """Names the part file: changes when anything the rows depend on changes."""
        k = {"v": CAPACITY_VERSION, "healthy": self.healthy.episode_id(), "target": self.target,
             "side": self.side, "muscles": self.muscles,
             "keep_passive": bool(self.keep_passive_force), "contacts": self.contacts}
        if self.source != "episode":  # (episode-based keys as before: stored results stay valid)
            k["source"] = self.source
        return stable_hash(k)[:16]


# What the criterion reproduces: "episode", the healthy (100 %) episode's muscle torques (record_healthy);
# "clip", the clip's own inverse dynamics with the muscles at human strength (calibration 1;
# deficit.experiments.clip_capacity), no controller in it. With "clip" the full-strength muscles need not
# meet the whole demand (the humanoid's ball-joint ankle), so a level's reserve_rms is what the weakness
# adds: the worst DoF's increase of its reserve RMS ratio over full strength (job_rows).
CAPACITY_SOURCES = ("episode", "clip")
DEFAULT_CAPACITY_SOURCE = "episode"


def capacity_jobs(configs: Sequence[EpisodeConfig], contacts: str = "redistribute",
                  source: str = DEFAULT_CAPACITY_SOURCE) -> list[CapacityJob]:
    """One job per (motion, target, side) of the planned episodes, in plan order."""
    by: dict[tuple[str, str, str], list[EpisodeConfig]] = {}
    for c in configs:
        by.setdefault((c.motion, c.target, c.side), []).append(c)
    jobs = []
    for (motion, target, side), cs in by.items():
        seed = min(int(c.seed) for c in cs)
        first = next(c for c in cs if int(c.seed) == seed)
        levels = sorted({round(float(c.level), 6) for c in cs}, reverse=True)
        jobs.append(CapacityJob(motion, target, side, list(first.muscles), levels, seed, healthy_config(first),
                                bool(first.keep_passive_force), contacts, source))
    return jobs


def job_rows(job: CapacityJob, healthy: HealthyMotion, levels: Sequence[float] | None = None,
             refined: bool = False) -> list[dict[str, Any]]:
    """capacity.csv rows of `job`, one per level (CAPACITY_COLUMNS + reserve_rms__<dof>): its planned
    levels, or `levels` (`refined`: levels the --refine bisection added, not planned)."""
    rows = []
    w = dof_weights(healthy)
    base = None
    if healthy.demand_nm is not None:  # a demand the full-strength muscles need not meet: judge what a level adds
        base = level_reserve(healthy, 1.0, np.ones(len(healthy.muscle_names)), job.keep_passive_force, w, job.contacts)
    for L in (job.levels if levels is None else levels):
        lr = level_reserve(healthy, L, scale_vector(healthy.muscle_names, job.muscles, L), job.keep_passive_force, w,
                           job.contacts)
        if base is not None:
            excess = {d: lr.rms_by_dof[d] - base.rms_by_dof[d] for d in lr.rms_by_dof}
            worst = max(excess, key=excess.get)
            lr = dataclasses.replace(lr, reserve_rms=max(0.0, excess[worst]), worst_action=worst)
        row = {
            "motion": job.motion, "target": job.target, "side": job.side, "muscles": ";".join(job.muscles),
            "level": float(L), "refined": bool(refined), "seed": int(job.seed),
            "healthy_episode_id": healthy.episode_id,
            "healthy_frames": int(len(healthy.time_s)), "healthy_success": bool(healthy.success),
            "reserve_rms": lr.reserve_rms, "reserve_peak": lr.reserve_peak,
            # no action named when nothing needs a reserve to speak of (solver-level, < 0.1 % of the peak)
            "worst_action": action_label(lr.worst_action) if lr.reserve_rms >= NEGLIGIBLE_RESERVE else "",
            "worst_dof": lr.worst_action if lr.reserve_rms >= NEGLIGIBLE_RESERVE else "", "reserve_total": lr.reserve_total,
            "contacts": job.contacts if healthy.has_contacts else "fixed", "root_residual": lr.root_residual,
            "error": "", "source": job.source,
            "reserve_rms_full_strength": 0.0 if base is None else base.reserve_rms,
            "worst_dof_full_strength": "" if base is None else base.worst_action,
        }
        for d in healthy.dof_names:
            row[f"reserve_rms__{d}"] = lr.rms_by_dof[d]
        rows.append(row)
    return rows


CAPACITY_COLUMNS = ("motion", "target", "side", "muscles", "level", "refined", "seed", "healthy_episode_id", "healthy_frames",
                    "healthy_success", "reserve_rms", "reserve_peak", "worst_action", "worst_dof", "reserve_total",
                    "contacts", "root_residual", "error")
CAPACITY_DIR = "capacity"  # <results>/capacity/<job key>.json: one experiment's rows, written atomically
CAPACITY_CSV = "capacity.csv"


def error_rows(job: CapacityJob, message: str) -> list[dict[str, Any]]:
    return [{"motion": job.motion, "target": job.target, "side": job.side, "muscles": ";".join(job.muscles),
             "level": float(L), "refined": False, "seed": int(job.seed),
             "healthy_episode_id": job.healthy.episode_id(),
             "healthy_frames": 0, "healthy_success": False, "reserve_rms": math.nan, "reserve_peak": math.nan,
             "worst_action": "", "worst_dof": "", "reserve_total": math.nan, "contacts": job.contacts,
             "root_residual": math.nan,
             "error": message} for L in job.levels]


HealthyFn = Callable[[EpisodeConfig], HealthyMotion]


def _next_refinement(rows: dict[float, dict[str, Any]], reserve_tolerance: float, step: float) -> float | None:
    """The next level the bisection of one job needs (tolerance.bisection_midpoint between its capacity
    tolerated and first failing level over every level solved so far), None when it is resolved to `step`
    or undecided (fails at full strength, never fails down to the lowest level, an errored level)."""
    from deficit.experiments.tolerance import bisection_midpoint, capacity_thresholds

    tolerated, failing = capacity_thresholds(sorted(rows.values(), key=lambda r: -float(r["level"])),
                                             reserve_tolerance)
    mid = bisection_midpoint(tolerated, failing, step)
    return None if mid is None or mid in rows else mid


def _stored_rows(part: Any) -> dict[float, dict[str, Any]]:
    """level -> row of a stored part file that can be reused (this version, no error), else {}."""
    if not (isinstance(part, dict) and part.get("version") == CAPACITY_VERSION and not part.get("error")):
        return {}
    out = {}
    for r in part.get("rows", []):
        if isinstance(r, dict) and not r.get("error") and "level" in r:
            out[round(float(r["level"]), 6)] = r
    return out


def run_capacity(out, configs: Sequence[EpisodeConfig], *, healthy_fn: HealthyFn | None = None,
                 progress: Callable[[int, int], None] | None = None,
                 contacts: str = "redistribute", refine: float | None = None,
                 reserve_tolerance: float = DEFAULT_RESERVE_TOLERANCE,
                 source: str = DEFAULT_CAPACITY_SOURCE, sharing=None) -> dict[str, Any]:
    """Compute every capacity job of `configs` not yet stored under out/capacity/ (resumable: each
    job's rows are written atomically as they are solved; a healthy episode is re-simulated once for
    all jobs that share it, and only when a job misses a level). A job that raises is stored with its
    `error` (retried on the next run).

    refine (`--refine STEP`): after its planned levels, each job is bisected between its capacity
    tolerated and first failing level (at `reserve_tolerance`) until the two are at most STEP apart
    (tolerance.bisection_midpoint, the survival criterion's rule): one more row per midpoint, with
    `refined` True, stored as soon as it is solved, so a killed refinement resumes. The criterion is
    deterministic and the reserve grows as strength falls (module docstring), so the bisection is exact:
    the level where reserve_rms crosses the tolerance lies between the two refined thresholds. Nothing
    is refined for a job that fails at 100 % or never fails down to its lowest planned level.

    sharing (a sweep's deficit.experiments.sharing.EpisodeSharing): the healthy motions are kept in its
    cache directory, if it has one, for the other experiments of the clip.

    Returns {"jobs", "ran", "reused", "refined" (levels bisection added in this run), "errors":
    [(target, message)], "healthy_wall_s", "solve_wall_s"}."""
    from pathlib import Path

    from deficit.experiments.fileio import atomic_write_json, read_json, remove_temp_files
    from deficit.experiments.tolerance import check_refine_step, check_reserve_tolerance

    if source not in CAPACITY_SOURCES:
        raise ValueError(f"capacity_source: {source!r} is not one of {', '.join(CAPACITY_SOURCES)}")
    if healthy_fn is None:
        if source == "clip":
            from deficit.experiments.clip_capacity import clip_healthy as healthy_fn
        else:
            healthy_fn = record_healthy
    if sharing is not None:  # a sweep's EpisodeSharing: the healthy motions kept in its cache, if it has one
        healthy_fn = sharing.memo(f"healthy-{source}", healthy_fn)
    root = Path(out) / CAPACITY_DIR
    root.mkdir(parents=True, exist_ok=True)
    remove_temp_files(root)
    if contacts not in CONTACT_MODES:
        raise ValueError(f"capacity_contacts: {contacts!r} is not one of {', '.join(CONTACT_MODES)}")
    step = None if refine is None else check_refine_step(refine)
    tol = check_reserve_tolerance(reserve_tolerance)
    jobs = capacity_jobs(configs, contacts, source)
    todo = []
    for j in jobs:
        have = _stored_rows(read_json(root / f"{j.key}.json"))
        missing = [L for L in j.levels if round(float(L), 6) not in have]
        if missing or (step is not None and _next_refinement(have, tol, step) is not None):
            todo.append((j, have, missing))
    info: dict[str, Any] = {"jobs": len(jobs), "ran": 0, "reused": len(jobs) - len(todo), "refined": 0, "errors": [],
                            "healthy_wall_s": 0.0, "solve_wall_s": 0.0}
    cache: dict[str, HealthyMotion | Exception] = {}
    done = info["reused"]
    if progress:
        progress(done, len(jobs))

    def write(j: CapacityJob, rows: list[dict[str, Any]], err: str) -> None:
        rows = sorted(rows, key=lambda r: -float(r["level"]))
        atomic_write_json(root / f"{j.key}.json", {"version": CAPACITY_VERSION, "key": j.key, "error": err,
                                                    "rows": rows})

    for j, have, missing in todo:
        hid = j.healthy.episode_id()
        if hid not in cache:
            for k in [k for k in cache if k != hid]:
                del cache[k]  # one healthy recording in memory at a time (jobs are in plan order)
            t0 = time.perf_counter()
            try:
                cache[hid] = healthy_fn(j.healthy)
            except Exception as e:  # noqa: BLE001 (stored with the job, retried next run)
                cache[hid] = e
            info["healthy_wall_s"] += time.perf_counter() - t0
        h = cache[hid]
        t0 = time.perf_counter()
        err = ""
        if isinstance(h, Exception):
            err = f"healthy episode {hid}: {type(h).__name__}: {h}"
        else:
            try:
                rows = dict(have)
                if missing:
                    rows.update({round(float(r["level"]), 6): r for r in job_rows(j, h, missing)})
                    write(j, list(rows.values()), "")
                while step is not None:  # the bisection, one solved level at a time
                    mid = _next_refinement(rows, tol, step)
                    if mid is None:
                        break
                    rows[mid] = job_rows(j, h, [mid], refined=True)[0]
                    write(j, list(rows.values()), "")
                    info["refined"] += 1
            except Exception as e:  # noqa: BLE001
                err = f"{type(e).__name__}: {e}"
        if err:
            write(j, error_rows(j, err), err)
            info["errors"].append((j.target, err))
        info["solve_wall_s"] += time.perf_counter() - t0
        info["ran"] += 1
        done += 1
        if progress:
            progress(done, len(jobs))
    return info


def load_capacity(out, configs: Sequence[EpisodeConfig] | None = None, contacts: str = "redistribute",
                  source: str = DEFAULT_CAPACITY_SOURCE):
    """capacity rows stored under out/capacity/ as a DataFrame (None when there are none); with
    `configs`, only the jobs of those configs (the current plan), at their planned levels."""
    from pathlib import Path

    import pandas as pd

    from deficit.experiments.fileio import read_json

    root = Path(out) / CAPACITY_DIR
    if not root.is_dir():
        return None
    want = None
    if configs is not None:
        want = {j.key: set(j.levels) for j in capacity_jobs(configs, contacts, source)}
    rows = []
    for p in sorted(root.glob("*.json")):
        if p.name.startswith("."):
            continue
        part = read_json(p)
        if not isinstance(part, dict) or part.get("version") != CAPACITY_VERSION:
            continue
        if want is not None and p.stem not in want:
            continue
        for r in part.get("rows", []):  # the planned levels, and those --refine's bisection added
            if want is None or round(float(r["level"]), 6) in want[p.stem] or r.get("refined") is True:
                rows.append(r)
    if not rows:
        return None
    df = pd.DataFrame(rows)
    cols = list(CAPACITY_COLUMNS) + sorted(c for c in df.columns if c not in CAPACITY_COLUMNS)
    df = df.reindex(columns=cols)
    df["error"] = df["error"].fillna("").astype(str)
    df["refined"] = df["refined"].eq(True)  # parts written before --refine have none: planned levels
    for c in ("worst_action", "worst_dof"):
        df[c] = df[c].fillna("").astype(str)
    return df
