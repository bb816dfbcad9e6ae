"""The muscle-aware whole-body controller (issue 16): `--layer muscle_whole_body` with
`--coordinator muscle_whole_body` decides activations and contact forces in one solve.

Fast tier: standing at calibration 1 (f0_scale 1 / the file's calibration) stays up (with first-order
activation dynamics, 5 of 6 seeds at least: slow tier),
actuated only through the Hill muscles (no motor, no external force, applied torques = the
muscles'), activations within their bounds; with every muscle at strength 0 the same controller
falls (nothing else holds the body); same seed, same numbers; the pair is refused when split; the
compiled bounded least squares agrees with scipy's BVLS. Slow tier: the whole balance clip.
"""
from __future__ import annotations

import numpy as np
import pytest

import deficit.sim.episode as sim_module
from deficit.control.registry import PolicyError
from deficit.sim.records import EpisodeConfig

from test_engine import MOTOR, STATE_CHANGES, _Recorder

PAIR = {"layer": "muscle_whole_body", "coordinator": "muscle_whole_body"}
from deficit.model import load_character

CAL = load_character("humanoid").muscles.calibration  # the muscle file's (3.0): its forces / CAL = calibration 1
# activation = excitation in the fast tests; first-order dynamics: test_stands_with_activation_dynamics
CAL1 = {"f0_scale": 1.0 / CAL, "activation_dynamics": "none"}


def _config(duration_s, seed=0, strength=None, **options):
    return EpisodeConfig(motion="balance", seed=seed, duration_s=duration_s, strength=strength or {},
                         options={**PAIR, **CAL1, **options})


def test_standing_at_calibration_1_only_through_muscles(character, monkeypatch):
    rec = _Recorder(monkeypatch, character)
    # calibration 1 as a strength scale of 1 / CAL on every muscle (f0 s, passive force scaled too: the
    # same forces as f0_scale 1 / CAL), so the recorder's independent muscle evaluation carries it
    half = {m: 1.0 / CAL for m in character.muscle_names}
    r = sim_module.run_episode(_config(1.5, strength=half, f0_scale=1.0))
    assert r.survived and r.success, (r.fall_reason, r.fall_time_s)
    assert not rec.bad, rec.bad[:3]
    (sim,) = rec.sims
    n_steps = int(round(1.5 / sim.timestep_s))
    setup = [c for c in rec.calls if c[1] == 0]
    after = [c for c in rec.calls if c[1] > 0 or c[0] == "setJointMotorControlMultiDofArray"]
    for name, _, args, kwargs in setup:  # the default motors are switched off
        if name in ("setJointMotorControl2", "setJointMotorControlMultiDof"):
            assert not np.any(kwargs.get("force", 0.0)) and not kwargs.get("positionGain", 0)
    assert not [c for c in after if c[0] in STATE_CHANGES]
    motor = [c for c in after if c[0] in MOTOR]
    assert {c[0] for c in motor} == {"setJointMotorControlMultiDofArray"} and len(motor) == n_steps
    worst = max(float(np.abs(ref - applied).max()) for ref, applied in rec.ref_tau)
    size = max(float(np.abs(ref).max()) for ref, _ in rec.ref_tau)
    assert size > 10.0 and worst <= 1e-7 * size
    act = r.traces.activations
    assert act.min() >= 0.0 and act.max() <= 1.0
    assert 0.0 < float(act.mean()) < 0.2  # quiet standing: low activations (measured ~0.02)


@pytest.mark.slow
def test_stands_with_activation_dynamics():
    """First-order activation dynamics (10/40 ms), calibration 1, 6 seeds: measured 6 of 6 stand 1.5 s on
    the issue-15 anatomy. Single outcomes are fragile (a 1-ulp variant of the kernel, or calibration 1
    given as a strength scale instead of f0_scale, lost tracking at 0.27 s on seed 0), hence a rate."""
    ok = [sim_module.run_episode(_config(1.5, seed=s, activation_dynamics="first_order"), traces=False).success
          for s in range(6)]
    assert sum(ok) >= 5, ok


def test_zero_strength_falls(character):
    r = sim_module.run_episode(_config(1.0, strength={m: 0.0 for m in character.muscle_names}), traces=False)
    assert not r.survived and r.fall_reason == "pelvis_low" and r.fall_time_s < 0.5, (r.fall_reason, r.fall_time_s)


def test_same_seed_same_numbers():
    a = sim_module.run_episode(_config(0.4, seed=3))
    b = sim_module.run_episode(_config(0.4, seed=3))
    np.testing.assert_array_equal(a.traces.activations, b.traces.activations)
    assert a.effort == b.effort


def test_the_pair_is_refused_when_split():
    with pytest.raises(PolicyError, match="muscle_whole_body"):
        sim_module.run_episode(EpisodeConfig(motion="balance", duration_s=0.1,
                                             options={"layer": "muscle_whole_body"}), traces=False)
    with pytest.raises(PolicyError, match="muscle_whole_body"):
        sim_module.run_episode(EpisodeConfig(motion="balance", duration_s=0.1,
                                             options={"coordinator": "muscle_whole_body"}), traces=False)


def test_bounded_least_squares_matches_bvls():
    from scipy.optimize import lsq_linear

    from deficit.control.coordinators.muscle_wholebody import bounded_ls

    rng = np.random.default_rng(0)
    n, m, nb = 40, 120, 16
    # rows of very different scales, as the controller's (light feet next to the trunk)
    A = rng.normal(size=(n, m + nb)) * np.logspace(0, 4, n)[:, None]
    b = rng.normal(size=n) * np.logspace(0, 4, n)
    eps = 1e-2
    lo = np.zeros(m + nb)
    hi = np.concatenate([np.ones(m), np.full(nb, 1e9)])
    x, it = bounded_ls(A, b, eps, lo, hi, np.zeros(m + nb), 1e-7, 500, 3)
    ref = lsq_linear(np.vstack([A, np.sqrt(eps) * np.eye(m + nb)]), np.concatenate([b, np.zeros(m + nb)]),
                     bounds=(lo, np.minimum(hi, 1e6)), method="bvls", tol=1e-12)

    def f(z):
        r = A @ z - b
        return 0.5 * r @ r + 0.5 * eps * z @ z

    assert np.all(x >= lo) and np.all(x <= hi)
    assert f(x) <= f(ref.x) * (1 + 1e-3), (f(x), f(ref.x), it)


@pytest.mark.slow
def test_balance_clip_at_calibration_1_without_activation_dynamics():
    """The whole balance clip (9.9 s + 1 s hold; 4.7 s on the right foot alone) at calibration 1,
    activation = excitation."""
    r = sim_module.run_episode(_config(None), traces=False)
    assert r.success, (r.fall_reason, r.fall_time_s)


@pytest.mark.slow
def test_balance_clip_at_calibration_1_with_activation_dynamics():
    """Issue 16's setting (calibration 1, first-order activation dynamics 10/40 ms), the whole balance
    clip. Measured over seeds 0-9 on the current muscle file with the soles' torsional friction: 9 succeed
    (seed 4 falls at 6.0 s: README "muscle_whole_body", "Foot contact"; without that friction 9 of 10 here too,
    7 of 10 on the file before the hip-rotation routing); here seeds 0-3 (~3 min), measured 4 of 4."""
    ok = [sim_module.run_episode(_config(None, seed=s, activation_dynamics="first_order"), traces=False).success
          for s in range(4)]
    assert sum(ok) >= 3, ok


def test_hop_settings_only_for_clips_with_flight(character):
    """The hop code paths (model flight, push, lighter arm rows) are switched on by the clip's content
    only: the jumping jack has frames with neither foot in contact; balance and the walk (a looping clip,
    its last frame excepted) do not, and keep their settings (w_com 10, w_com_h 100 / 1)."""
    from deficit.control.registry import make_layer

    lay = {m: make_layer("muscle_whole_body", m, {}, character=character) for m in ("jumping_jack", "balance", "walk")}
    assert lay["jumping_jack"].params["flight"] and not lay["balance"].params["flight"] and not lay["walk"].params["flight"]
    assert (lay["balance"].params["w_com"], lay["balance"].params["w_com_h"]) == (10.0, 100.0)
    assert (lay["walk"].params["w_com"], lay["walk"].params["w_com_h"]) == (10.0, 1.0)
    assert (lay["jumping_jack"].params["w_com"], lay["jumping_jack"].params["w_com_h"]) == (30.0, 10.0)
    # the reference's flight table (one home: the resampled reference, beside next_flight): each flight's
    # frames carry its first and last frame, both feet off in between and a foot down right after
    ref = lay["jumping_jack"]._ensure_ref()
    air = ~np.asarray(ref.contacts, bool).any(axis=1)
    starts = sorted(set(int(f) for f in ref.next_flight if f >= 0))
    assert len(starts) >= 5 and np.array_equal(ref.flight_start >= 0, air)
    for f0 in starts:
        f1 = int(ref.flight_end[f0])
        assert ref.flight_start[f0] == f0 and air[f0:f1 + 1].all() and (f1 + 1 == ref.n or not air[f1 + 1])


def test_hop_timing_follows_the_model_not_the_clock(character):
    """Hops (option `hop_touchdown`): a model landing before the clip ends its flight there and the rows
    hold the clip's landing frame until the clock reaches it (no second take-off within that flight); a
    model still on the ground when the clip's flight begins keeps pushing at the clip's last contact frame
    for at most takeoff_wait_s, then is in flight as before; a late take-off flies as long as the clip's
    flight. Measured why (README "muscle_whole_body hops"): by the clock alone the model was in flight,
    without support rows, with both feet on the ground (residuals of the limit and joint rows 1e7-1e9)."""
    from deficit.control.registry import make_layer

    lay = make_layer("muscle_whole_body", "jumping_jack", {}, character=character)
    ref = lay._ensure_ref()
    lay._air_until, lay._hop, lay._land_hold, lay._wait_hold = -1, None, -1, -1
    f0 = int(sorted(set(int(f) for f in ref.next_flight if f >= 0))[0])
    f1 = int(ref.flight_end[f0])
    # in flight since 5 steps before the clip's flight; a foot touches while the COM descends, mid-flight
    lay._air_until, lay._hop = f1, (f0 - 5, f0)
    i = f0 + 10
    assert lay._hop_airborne(None, 0.3, ref, i, ["right"])  # rising: still in flight
    assert not lay._hop_airborne(None, -0.3, ref, i, ["right"])  # descending and touching: landed
    assert lay._hop_clock(i) == f1 + 1 and lay._hop_clock(i + 1) == f1 + 1  # the clip's landing frame, held
    assert not lay._hop_airborne(None, 0.5, ref, i + 1, [])  # no new flight within the clip's flight
    assert lay._hop_clock(f1 + 5) == f1 + 5  # the clock has passed the clip's landing: the clip again
    # a model still on the ground at the clip's flight start (the take-off rule not met): the clip waits
    lay._air_until, lay._hop, lay._land_hold = -1, None, -1
    lay._hop_takeoff = lambda *a: False
    assert not lay._hop_airborne(None, 0.4, ref, f0, ["right", "left"])
    assert lay._hop_clock(f0) == f0 - 1
    late = f0 + int(np.ceil(lay.params["takeoff_wait_s"] * ref.hz))
    assert lay._hop_airborne(None, 0.4, ref, late, ["right", "left"])  # waited long enough: in flight
    assert lay._hop == (late, f0) and lay._air_until == late + f1 - f0  # as long as the clip's flight
    assert lay._hop_clock(late) == late
    # the option off: the clock alone (in flight at the clip's flight start, whatever touches)
    off = make_layer("muscle_whole_body", "jumping_jack", {"hop_touchdown": False}, character=character)
    off._air_until, off._hop, off._land_hold, off._wait_hold = -1, None, -1, -1
    assert off._hop_airborne(None, 0.4, ref, f0, ["right", "left"]) and off._air_until == f1


@pytest.mark.slow
def test_jumping_jack_first_hop_leaves_the_ground_with_activation_dynamics():
    """Issue 16's setting (calibration 1, first-order activation dynamics), the jumping jack's first
    2 s (one flight of the clip, 0.133 s from 1.346 s): both feet leave the ground (PyBullet contact
    points, the episode's flight counter: >= MIN_FLIGHT_S without foot contact) and the character has
    not fallen. Measured seeds 0-2: flights 0.113 / 0.071 / 0.083 s, take-off 0.71 m/s (README
    "muscle_whole_body hops"); the whole clip is not survived yet (falls at 2.4-4.8 s, seeds 0-9)."""
    r = sim_module.run_episode(EpisodeConfig(motion="jumping_jack", seed=0, duration_s=2.0,
                                             options={**PAIR, "f0_scale": 1.0 / CAL,
                                                      "activation_dynamics": "first_order"}), traces=False)
    assert r.reference_flights == 1
    assert r.flights >= 1, (r.flights, r.fall_reason, r.fall_time_s)
    assert r.survived, (r.fall_reason, r.fall_time_s)


@pytest.mark.slow
def test_jumping_jack_whole_clip_hop_count_with_activation_dynamics():
    """The whole jumping jack at issue 16's setting, seed 0: at least the measured hop count and survival
    (README "Hop timing": seeds 0-9 make 2,2,1,2,1,0,1,1,1,2 hops and fall at 1.6-4.0 s; seed 0 two hops
    and a fall at 4.03 s; one hop and 3.07 s before the hop timing rules and the lighter flight-foot rows).
    Fewer than two hops, or a fall before 3.8 s, fails."""
    r = sim_module.run_episode(EpisodeConfig(motion="jumping_jack", seed=0,
                                             options={**PAIR, "f0_scale": 1.0 / CAL,
                                                      "activation_dynamics": "first_order"}), traces=False)
    assert r.reference_flights >= 2 and r.flights >= 2, (r.flights, r.fall_reason, r.fall_time_s)
    assert r.survived or r.fall_time_s > 3.8, (r.fall_reason, r.fall_time_s)


def test_walking_contacts_add_double_support_and_leave_stance_clips_alone(character):
    """Walking: the clip's labelled contacts (which ask a foot to move slower than 0.4 m/s, so they cut the
    rolling heel strike and toe-off) are extended over the steps where the clip's lowest sole corner stays
    near its ground. Measured on the built-in walk: double support 5% of the steps labelled, 27.5%
    extended (healthy gait: ~20-25% of the cycle, Perry & Burnfield 2010, two double supports of ~10-12%
    each). A stance clip keeps its labels exactly."""
    from deficit.control.registry import make_layer

    walk = make_layer("muscle_whole_body", "walk", {}, character=character, duration_s=2.0)
    assert walk.params["walking"]
    ref = walk._ensure_ref()
    ext = walk._walking_contacts(ref)
    lab = np.asarray(ref.contacts, bool)
    assert (ext | lab).sum() == ext.sum()  # a superset of the labels
    assert lab.all(axis=1).mean() < 0.1
    assert 0.15 < ext.all(axis=1).mean() < 0.35, ext.all(axis=1).mean()
    off = make_layer("muscle_whole_body", "walk", {"walk_contact_height_m": 0.0}, character=character, duration_s=2.0)
    assert np.array_equal(off._walking_contacts(off._ensure_ref()), lab)
    bal = make_layer("muscle_whole_body", "balance", {}, character=character, duration_s=2.0)
    assert not bal.params["walking"]
    bref = bal._ensure_ref()
    assert np.array_equal(bal._walking_contacts(bref), np.asarray(bref.contacts, bool))
    assert bal._heel_off_flat(["right"], bref, 0) == ["right"] and bal._lifting_feet(["right"], ["right", "left"]) == []


@pytest.mark.slow
def test_walk_at_calibration_1_lasts_longer_with_the_walking_support_rules():
    """Issue 16's setting on the built-in walk, seeds 0-2 (~40 s). Measured 2026-12-17 (README "Walking
    through the muscle-aware controller"): survival 30/27/27 frames (sum 84) with the walking rules off
    (support_lifting False, walk_com_h_pos True, heel_off_s 0, walk_contact_height_m 0, walk_landing
    False: the controller before them), 33/35/32 (sum 100) with them. Still a fall within 1.2 s."""
    frames = [sim_module.run_episode(EpisodeConfig(motion="walk", seed=s, duration_s=4.0, options={
        **PAIR, "f0_scale": 1.0 / CAL, "activation_dynamics": "first_order"}), traces=False).survived_frames
        for s in range(3)]
    assert sum(frames) >= 92, frames
