"""Inverse dynamics of a clip (deficit.experiments.inverse_dynamics, `deficit motion demand`).

The independent check: PyBullet simulates the humanoid in free fall (no contact) under known,
smoothly varying joint torques; the recorded states, turned back into torques by this module's
inverse dynamics (same v ordering, q̈ by differences), must give those torques, and the root rows
must be explained by gravity alone (residual ~0)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from deficit.model import load_character
from deficit.experiments.inverse_dynamics import Demand, clip_demand, inverse_dynamics, summarize
from deficit.skeleton.dynamics import state_velocity


@pytest.fixture(scope="module")
def humanoid():
    return load_character("humanoid")


def _free_world(humanoid):
    """A PyBullet world with the humanoid 3 m up, no collisions, revolute joints mid-range (no limit
    forces), and a tracking layer (its kinematics) reset on it."""
    from deficit.control.registry import make_layer
    from deficit.sim.torque_only import _World

    world = _World(humanoid, 1.0 / humanoid.sim_hz)
    p, body = world.p, world.body
    layer = make_layer("tracking", "balance", {}, character=humanoid)
    layer.reset(p, body, world.io, np.random.default_rng(0))
    for link in range(-1, p.getNumJoints(body)):
        p.setCollisionFilterGroupMask(body, link, 0, 0)
    q0 = []
    for j in humanoid.spec.actuated_joints:
        if j.kind == "spherical":
            q0.append(np.array([0.0, 0.0, 0.0, 1.0]))
        else:
            lo, hi = p.getJointInfo(body, j.index)[8:10]
            q0.append(0.5 * (lo + hi) if hi > lo else 0.0)
    return world, layer, q0


def _velocity_parts(spec, v):
    out, k = [], 6
    for j in spec.actuated_joints:
        if j.kind == "spherical":
            out.append(v[k:k + 3])
            k += 3
        else:
            out.append(float(v[k]))
            k += 1
    return out


def test_bias_forces_agree_with_pybullets_forward_step_on_a_rotated_moving_body(humanoid):
    """h(q, v) = -M(q) a with a PyBullet's acceleration of one step without torque (semi-implicit
    Euler: a is taken at the step's start). PyBullet's own calculateInverseDynamics fails this once
    the base is rotated (why deficit has its own)."""
    from deficit.skeleton.dynamics import bias_forces
    from deficit.skeleton.kinematics import rotvec_to_quat

    world, layer, q0 = _free_world(humanoid)
    p, io = world.p, world.io
    try:
        rng = np.random.default_rng(3)
        q = [rotvec_to_quat(rng.normal(0, 0.5, 3)) if np.ndim(x) else x for x in q0]
        base_q = rotvec_to_quat(rng.normal(0, 0.5, 3))
        v0 = 3.0 * rng.normal(size=6 + len(humanoid.spec.dof_names))
        io.reset([0.0, 3.0, 0.0], base_q, q, base_lin_vel=v0[:3], base_ang_vel=v0[3:6],
                 joint_qd=_velocity_parts(humanoid.spec, v0))
        st = io.read()
        v = state_velocity(st)
        io.apply_torques(np.zeros(len(humanoid.spec.dof_names)))
        p.stepSimulation()
        dt = p.getPhysicsEngineParameters()["fixedTimeStep"]
        a = (state_velocity(io.read()) - v) / dt
        M = layer.kin.fk_state(st).mass_matrix()
        h = bias_forces(layer.kin, st.base_pos, st.base_quat, st.joint_q, v)
    finally:
        p.disconnect()
    assert float(np.abs(h).max()) > 400.0  # gravity alone is 441 N on the base
    np.testing.assert_allclose(h, -M @ a, atol=1e-3)


def test_inverse_dynamics_recovers_pybullets_applied_torques_in_free_fall(humanoid):
    world, layer, q0 = _free_world(humanoid)
    p, io = world.p, world.io
    try:
        st = io.read()
        io.reset([0.0, 3.0, 0.0], st.base_quat, q0)
        nd = len(humanoid.spec.dof_names)
        rng = np.random.default_rng(1)
        # torques scaled by each DoF's inertia: accelerations of a few rad/s^2, velocities well under
        # PyBullet's joint velocity clamp
        Md = np.diag(layer.kin.fk_state(io.read()).mass_matrix())[6:]
        amp, freq, phase = Md * rng.uniform(1.0, 8.0, nd), rng.uniform(1.0, 4.0, nd), rng.uniform(0, 2 * np.pi, nd)
        dt = p.getPhysicsEngineParameters()["fixedTimeStep"]
        states, taus = [io.read()], []
        for k in range(48):
            tau = amp * np.sin(2 * np.pi * freq * k * dt + phase)
            io.apply_torques(tau)
            p.stepSimulation()
            states.append(io.read())
            taus.append(tau)
    finally:
        p.disconnect()
    v = np.array([state_velocity(s) for s in states])
    qdd = (v[1:] - v[:-1]) / dt  # PyBullet's step: v_{k+1} = v_k + dt a(q_k, v_k)
    poses = [(np.asarray(s.base_pos), np.asarray(s.base_quat), s.joint_q) for s in states[:-1]]
    tau_id, root, _ = inverse_dynamics(layer, poses, v[:-1], qdd, np.zeros((len(poses), 2), bool))
    taus = np.array(taus)
    assert float(np.abs(v[:, 6:]).max()) > 1.0  # the body really moved
    np.testing.assert_allclose(tau_id, taus, atol=1e-3 * float(np.abs(taus).max()))
    assert float(np.abs(root).max()) < 1e-2  # N / N·m: free fall is gravity alone (the body weighs 441 N)


def test_walk_clip_demand_is_human_scale_and_its_stance_carries_the_body(humanoid):
    d = clip_demand("walk", humanoid)
    s = summarize(d, humanoid)
    peak = s["peak_joint_moment_nm_per_kg"]
    # Winter 2009 (normal gait, Table A.9 ranges as quoted in issue 16): hip 0.5-1.2, knee 0.4-0.8,
    # ankle plantarflexion 1.3-1.6 N·m/kg. The clip (not a controller) asks about that; checked with
    # margins so the test reads the physics, not the last digit
    assert 0.5 < peak["hip_flexion"] < 2.0 and 0.5 < peak["hip_extension"] < 2.5
    assert 0.3 < peak["knee_extension"] < 1.2
    assert 1.0 < peak["ankle_plantarflexion"] < 2.0
    # the feet carry the body: vertical force peaks above body weight (the double-hump of walking)
    assert 1.0 < s["vertical_grf_peak_bw"]["right"] < 1.6
    assert s["root_residual"]["force_rms_bw"] < 0.15
    json.dumps(s)  # JSON-able


def test_demand_summary_of_a_character_without_the_humanoids_joints_says_so(humanoid):
    class _Spec:
        mass_kg = 10.0
        dof_names = ["a.x"]

    class _Char:
        name = "toy"
        spec = _Spec()

    d = Demand(np.array([0.0, 0.1]), np.array([[1.0], [-2.0]]), np.zeros((2, 6)), np.zeros((2, 2, 3)), ["a.x"])
    s = summarize(d, _Char())
    assert s["peak_joint_moment_nm_per_kg"] == {} and "not the humanoid" in s["note"]
    assert s["peak_joint_moment_per_joint_nm_per_kg"]["a"] == pytest.approx(np.percentile([1.0, 2.0], 99) / 10.0)


# --------------------------------------------------------------------------------------------
# The capacity criterion on the clip (deficit.experiments.clip_capacity, `deficit motion capacity`)


@pytest.fixture(scope="module")
def walk_clip_motion(humanoid):
    from deficit.experiments.clip_capacity import clip_motion

    return clip_motion("walk", humanoid, calibration=1.0, rate_hz=15.0)


def test_clip_capacity_reads_the_demand_against_capacities_known_from_the_model(humanoid, walk_clip_motion):
    """Expected outcomes derived from other numbers, not from this criterion: the walk's elbow demand
    is 0.03 N·m/kg (`deficit motion demand walk`) against an elbow-flexor capacity of 1.1 N·m/kg at
    calibration 1 (`deficit model check`), so even 20 % of it (0.22) is ample: reproducible at every
    level. Everything at 20 % gives plantarflexion 0.2 x 2.9 = 0.59 N·m/kg against the clip's 1.3:
    not reproducible."""
    from deficit.experiments.clip_capacity import clip_capacity

    elbow = clip_capacity("walk", humanoid, "elbow_flexors", healthy=walk_clip_motion)
    assert all(r["reproducible"] for r in elbow["levels"]) and elbow["capacity_threshold"] == 0.2
    assert elbow["levels"][0]["excess_rms"] == 0.0  # full strength adds nothing by definition
    everything = clip_capacity("walk", humanoid, "all", levels=(1.0, 0.2), healthy=walk_clip_motion)
    low = everything["levels"][-1]
    assert low["level"] == 0.2 and not low["reproducible"] and low["excess_rms"] > 0.1
    assert everything["capacity_threshold"] == 1.0 and everything["first_failing_level"] == 0.2


def test_clip_motion_demand_replaces_the_muscle_torques(walk_clip_motion):
    hm = walk_clip_motion
    assert hm.demand_nm is not None and hm.torque_nm.shape == (len(hm.time_s), len(hm.dof_names))
    np.testing.assert_array_equal(hm.torque_nm, hm.demand_nm)
    assert hm.has_contacts and all(len(J) == len(f) for J, f in zip(hm.contact_jacobian, hm.contact_force_n))


def test_motion_capacity_cli_json_and_bad_input():
    from typer.testing import CliRunner

    from deficit.cli import app

    r = CliRunner().invoke(app, ["motion", "capacity", "walk", "-g", "elbow_flexors", "--levels", "1,0.2", "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.output[r.output.index("{"):])
    res = out["results"][0]
    assert res["target"] == "elbow_flexors" and [x["level"] for x in res["levels"]] == [1.0, 0.2]
    bad = CliRunner().invoke(app, ["motion", "capacity", "walk", "-g", "elbow_flexors", "--levels", "0,1"])
    assert bad.exit_code == 2 and "--levels" in bad.output


@pytest.mark.slow
def test_thesis_clip_capacity_of_the_walk_experiments_is_cached(tmp_path, monkeypatch):
    """The thesis reproduction's capacity column on the clips (deficit.experiments.thesis): one row per
    walk_each target on its planned levels, stored and reused (~35 s, then nothing recomputed), the same in two
    worker processes."""
    import deficit.experiments.clip_capacity as CC
    from deficit.experiments.thesis import CLIP_CAPACITY_FILE, thesis_clip_capacity

    r = thesis_clip_capacity(tmp_path, ["walk_each"])
    assert {k.split(":")[1] for k in r} >= {"gluteus_medius", "plantar_flexors", "quadriceps"}
    gm = r["walk_each:gluteus_medius"]
    assert [x["level"] for x in gm["levels"]] == [1.0, 0.8, 0.6, 0.4, 0.2] and gm["levels"][0]["excess_rms"] == 0.0
    assert (tmp_path / CLIP_CAPACITY_FILE).is_file()

    def no_recompute(*a, **k):
        raise AssertionError("recomputed a stored clip capacity")

    monkeypatch.setattr(CC, "clip_motion", no_recompute)
    assert thesis_clip_capacity(tmp_path, ["walk_each"]) == json.loads(json.dumps(r))
    # in two worker processes (as make reproduce-thesis runs it): the same numbers, job by job
    monkeypatch.undo()
    two = thesis_clip_capacity(tmp_path / "two", ["walk_each"], workers=2)
    assert json.loads(json.dumps(two)) == json.loads(json.dumps(r))  # (JSON's NaN is one object: NaN rows compare)


def test_sweep_capacity_source_clip_matches_motion_capacity(tmp_path, humanoid):
    """`deficit sweep --criterion capacity --capacity-source clip`: the sweep's resumable capacity
    machinery on the clip's own inverse dynamics (no episode runs) gives the thresholds of `deficit
    motion capacity` (a different path through the same criterion: the two must agree level by level)."""
    import pandas as pd
    from typer.testing import CliRunner

    from deficit.cli import app
    from deficit.experiments.clip_capacity import clip_capacity, clip_motion

    out = tmp_path / "sweep"
    r = CliRunner().invoke(app, ["sweep", "--motion", "walk", "--group", "gluteus_medius", "--levels", "1,0.4,0.2",
                                 "--criterion", "capacity", "--capacity-source", "clip", "--out", str(out), "--json"])
    assert r.exit_code == 0, r.output
    cap = pd.read_csv(out / "capacity.csv").sort_values("level", ascending=False)
    assert list(cap["source"]) == ["clip"] * 3 and list(cap["healthy_episode_id"]) == ["clip:walk"] * 3
    assert not (out / "episodes.parquet").exists() or len(pd.read_parquet(out / "episodes.parquet")) == 0
    ref = clip_capacity("walk", humanoid, "gluteus_medius", levels=(1.0, 0.4, 0.2),
                        healthy=clip_motion("walk", humanoid, calibration=1.0))
    np.testing.assert_allclose(cap["reserve_rms"].to_numpy(), [x["excess_rms"] for x in ref["levels"]], atol=1e-9)
    tol = pd.read_csv(out / "tolerance.csv").iloc[0]
    # measured: excess 2.8 % at 40 %, 6.5 % at 20 % (left hip ab/adduction); 60 % / 40 % before gluteus maximus and
    # adductor longus took Rajagopal's paths (5.5 % at 40 %)
    assert tol["tolerated_level_capacity"] == ref["capacity_threshold"] == 0.4
    assert tol["first_failing_level_capacity"] == ref["first_failing_level"] == 0.2
    bad = CliRunner().invoke(app, ["sweep", "--motion", "walk", "--group", "gluteus_medius", "--criterion", "capacity",
                                   "--capacity-source", "video", "--out", str(tmp_path / "bad")])
    assert bad.exit_code == 2 and "--capacity-source" in bad.output
