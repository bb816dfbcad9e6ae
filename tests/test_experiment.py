"""Experiment files: validation with field paths, defaults, CLI overrides, path checks."""
from __future__ import annotations

from pathlib import Path

import pytest

from deficit.experiments.config import (
    DEFAULT_LEVELS,
    ExperimentError,
    apply_overrides,
    experiment_from_dict,
    load_experiment,
    parse_levels,
)

ROOT = Path(__file__).resolve().parent.parent


def test_example_yaml_is_valid_and_expands():
    exp = load_experiment(ROOT / "experiments" / "example.yaml")
    assert [m.motion for m in exp.motions] == ["walk", "balance", "jumping_jack"]
    assert exp.seeds == [0, 1, 2] and exp.levels == list(DEFAULT_LEVELS)
    bal = exp.motions[1]
    assert exp.motion_value(bal, "side") == ["left", "right"]
    assert exp.motion_value(exp.motions[0], "side") == ["both"]
    assert exp.motion_value(bal, "groups") == ["hip_abductors", "plantar_flexors", "leg"]
    from deficit.model import load_character
    from deficit.experiments.plan import expand

    plan = expand(exp, load_character(exp.model))
    # walk 2 groups x 1 side, balance 3 x 2 sides, jumping jack 4 x 1; 5 levels x 3 seeds
    assert len(plan.configs) == (2 + 6 + 4) * 5 * 3


@pytest.mark.parametrize(
    "data, message",
    [
        ({"motions": ["walk"], "levels": [1.0, 1.2]}, "levels: 1.2 is outside [0, 1]"),
        ({"motions": ["walk", {"motion": "balance", "levels": [0.5, -0.1]}]}, "motions.1.levels: -0.1 is outside [0, 1]"),
        ({"motions": ["walk"], "side": "middle"}, "side: 'middle' is not one of left, right, both"),
        ({"motions": ["walk"], "seeds": 0}, "seeds: 0 must be >= 1"),
        ({"motions": ["walk"], "thresholds": {"ee_tolerance": 0.2}}, "thresholds.ee_tolerance: unknown field (did you mean ee_tolerance_m"),
        ({"motions": [{"motion": "walk", "group": ["x"]}]}, "motions.0.group: unknown field (did you mean groups"),
        ({"motions": []}, "motions: List should have at least 1 item"),
        ({"levels": [1.0]}, "motions: Field required"),
        ({"motions": ["walk", "walk"]}, "motion 'walk' is listed twice"),
        ({"motions": ["walk"], "thresholds": {"success_frames": 0}}, "thresholds.success_frames: Input should be greater than or equal to 1"),
        # seeds: a count >= 1 or a list of integers >= 0, never a string read letter by letter
        ({"motions": ["walk"], "seeds": "three"}, "seeds: 'three': expected a count (an integer >= 1) or a list of seeds (integers >= 0)"),
        ({"motions": ["walk"], "seeds": 2.5}, "seeds: 2.5: expected a count"),
        ({"motions": ["walk"], "seeds": [0, -5]}, "seeds: seed -5 is not a non-negative integer"),
        ({"motions": [{"motion": "walk", "seeds": "abc"}]}, "motions.0.seeds: 'abc': expected a count"),
        ({"motions": ["walk"], "duration_s": float("inf")}, "duration_s: Input should be a finite number"),
        ({"motions": ["walk"], "thresholds": {"ee_tolerance_m": float("nan")}}, "thresholds.ee_tolerance_m: Input should be a finite number"),
        # options: only the ones the simulation reads, with values it can use
        ({"motions": ["walk"], "options": {"coordinatr": "network"}}, "options: coordinatr: unknown option; closest: coordinator"),
        ({"motions": ["walk"], "options": {"zzz": 1}}, "options: zzz: unknown option; valid: sim_hz, coordinator, layer"),
        ({"motions": ["walk"], "options": {"sim_hz": "fast"}}, "options: sim_hz: 'fast': expected a physics rate in Hz between 60 and 10000"),
        ({"motions": ["walk"], "options": {"sim_hz": 1e9}}, "options: sim_hz: 1000000000.0: expected a physics rate"),
        ({"motions": ["walk"], "options": {"sim_hz": True}}, "options: sim_hz: True: expected a physics rate"),
        ({"motions": ["walk"], "options": {"f0_scale": -1}}, "options: f0_scale: -1: expected a finite number > 0"),
        ({"motions": ["walk"], "options": {"activation_dynamics": "second_order"}}, "options: activation_dynamics: 'second_order': expected none or first_order"),
        ({"motions": ["walk"], "options": {"coordinator_every": 1.5}}, "options: coordinator_every: 1.5: expected an integer >= 1"),
        ({"motions": ["walk"], "options": {"fatigue": "yes"}}, "options: fatigue: 'yes': expected true or false"),
        ({"motions": ["walk"], "options": {"coordinator": "netwrok"}}, "options: coordinator: 'netwrok': expected static_optimization, network or muscle_whole_body"),
        ({"motions": ["walk"], "options": {"layer": "whole-body"}}, "options: layer: 'whole-body': expected deepmimic_walk, tracking, whole_body or muscle_whole_body"),
    ],
)
def test_errors_name_the_field(data, message):
    with pytest.raises(ExperimentError) as e:
        experiment_from_dict(data, "exp.yaml")
    assert message in str(e.value), str(e.value)
    assert str(e.value).startswith("exp.yaml: ")


def test_yaml_problems_are_clear(tmp_path):
    with pytest.raises(ExperimentError, match="experiment file not found"):
        load_experiment(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("motions: [walk\n")
    with pytest.raises(ExperimentError, match="not valid YAML"):
        load_experiment(bad)
    bad.write_text("- walk\n")
    with pytest.raises(ExperimentError, match="top level must be a mapping"):
        load_experiment(bad)
    bad.write_text("motions: [my_clip.bvh]\ngroups: [soleus]\n")
    with pytest.raises(ExperimentError, match=r"motions.0.motion: clip file 'my_clip.bvh' not found"):
        load_experiment(bad)
    bad.write_text("motions: [wlak]\n")
    with pytest.raises(ExperimentError, match="Did you mean walk"):
        load_experiment(bad)
    bad.write_text("motions: [walk]\npolicy: nothere.pt\n")
    with pytest.raises(ExperimentError, match="policy: policy file 'nothere.pt' not found"):
        load_experiment(bad)
    bad.write_bytes("name: Stärke\nmotions: [walk]\n".encode("latin-1"))  # not UTF-8: the file and line are named
    with pytest.raises(ExperimentError) as e:
        load_experiment(bad)
    assert str(e.value).startswith(f"{bad}: line 1: not UTF-8 text (byte 0xe4 at offset 8)"), str(e.value)
    bad.write_bytes(b"motions: [walk]\ngroups: [x]\n\xff\xfe\n")
    with pytest.raises(ExperimentError, match=r"bad.yaml: line 3: not UTF-8"):
        load_experiment(bad)


def test_clip_and_policy_paths_are_relative_to_the_file(tmp_path):
    (tmp_path / "clips").mkdir()
    (tmp_path / "clips" / "mine.bvh").write_text("HIERARCHY\n")
    (tmp_path / "p.pt").write_bytes(b"x")
    f = tmp_path / "e.yaml"
    f.write_text("motions:\n  - motion: clips/mine.bvh\n    policy: p.pt\ngroups: [soleus]\n")
    exp = load_experiment(f)
    assert exp.motions[0].motion == str((tmp_path / "clips" / "mine.bvh").resolve())
    assert exp.motions[0].policy == str((tmp_path / "p.pt").resolve())


def test_flags_override_the_file():
    exp = experiment_from_dict({
        "motions": ["walk", {"motion": "balance", "side": ["left", "right"], "groups": ["leg"], "levels": [1.0, 0.5]}],
        "groups": ["gluteus_medius"], "seeds": [3, 4],
    })
    o = apply_overrides(exp, levels=[1.0, 0.6], seeds=2, side=["left"])
    for m in o.motions:
        assert o.motion_value(m, "levels") == [1.0, 0.6]
        assert o.motion_value(m, "side") == ["left"]
        assert o.motion_value(m, "seeds") == [0, 1]
    assert o.motion_value(o.motions[1], "groups") == ["leg"]  # not overridden: kept
    o = apply_overrides(exp, groups=["soleus"], together=True)
    assert all(o.motion_value(m, "groups") == ["soleus"] for m in o.motions) and o.together
    o = apply_overrides(exp, motions=["balance"])
    assert [m.motion for m in o.motions] == ["balance"] and o.motions[0].side == ["left", "right"]
    assert apply_overrides(exp, model="humanoid").model == "humanoid"
    with pytest.raises(ExperimentError, match="no motion"):
        apply_overrides(None, groups=["x"])
    with pytest.raises(ExperimentError, match="--levels: 2 is outside"):
        apply_overrides(None, motions=["walk"], levels=[2])
    # errors in flag values name the flag
    for kw, message in [({"seeds": -5}, "--seeds: -5 must be >= 1"), ({"seeds": [0, -5]}, "--seeds: seed -5"),
                        ({"duration_s": -1.0}, "--duration: Input should be greater than 0"),
                        ({"duration_s": float("nan")}, "--duration: Input should be a finite number"),
                        ({"side": ["middle"]}, "--side: 'middle' is not one of left, right, both")]:
        with pytest.raises(ExperimentError) as e:
            apply_overrides(None, motions=["walk"], **kw)
        assert str(e.value).startswith(message), (kw, str(e.value))


def test_options_are_the_ones_the_simulation_reads():
    """EPISODE_OPTIONS lists exactly the option names deficit.sim.episode and the policy loader read, and
    accepts a valid value of each (an option added there must be added here, or it is refused)."""
    import re

    from deficit.experiments.config import EPISODE_OPTIONS, check_options

    src = "".join(f.read_text() for f in sorted((ROOT / "deficit" / "sim").glob("*.py")))
    src += (ROOT / "deficit" / "control" / "policy.py").read_text()
    src += (ROOT / "deficit" / "muscles" / "activation.py").read_text()  # episode_activation_kind
    read = set(re.findall(r"options\.get\(\"(\w+)\"", src))
    assert read and read == set(EPISODE_OPTIONS), read ^ set(EPISODE_OPTIONS)
    good = {"sim_hz": 600, "coordinator": "network", "layer": "whole_body", "activation_dynamics": "first_order",
            "fatigue": True, "fatigue_recruitment": "instant", "stop_at_failure": True, "f0_scale": 1.5,
            "coordinator_every": 2, "fatigue_reference": True,  # a label: a fatigue sweep's no-fatigue reference
            "push": {"impulse_n_s": 10.0, "at": "mid-stance"}}  # the test perturbation (deficit.sim.perturb)
    assert set(good) == set(EPISODE_OPTIONS)
    assert check_options(good) == good
    exp = experiment_from_dict({"motions": ["walk"], "options": good})
    assert exp.options == good


def test_levels_normalized():
    exp = experiment_from_dict({"motions": ["walk"], "levels": [0.2, 1, 0.6000000001, 0.6]})
    assert exp.levels == [1.0, 0.6, 0.2]
    assert parse_levels("1, 0.8 0.6") == [1.0, 0.8, 0.6]
    with pytest.raises(ValueError, match="'x' is not a number"):
        parse_levels("1,x")


def test_builtin_motion_names_match_the_motion_package():
    from deficit.experiments.config import BUILTIN_MOTIONS_FALLBACK
    from deficit.motion.clips import BUILTIN_NAMES

    assert tuple(BUILTIN_NAMES) == BUILTIN_MOTIONS_FALLBACK
