"""Cross-model agreement (issue 17 §3): `deficit report RESULTS --compare OTHER`, its rules and ratios.

The synthetic pair (deficit.report.synthetic) is the same walk experiment on two "models" whose
thresholds are known: gluteus medius first fails at 40 % on one and 80 % on the other (two steps:
differ), plantar flexors at 40 % and 60 % (one step: agree), gluteus maximus never (agree). The
capacity ratios there come from a stand-in function with known numbers; the real one is checked on the
humanoid (and on the Lee 2019 model when its files are present).
"""
from __future__ import annotations

import math
import os
from pathlib import Path

import pandas as pd
import pytest

from deficit.experiments.across_models import (
    SameExperimentError, capacity_ratio, check_same_experiment, main_action, motion_kind,
)
from deficit.experiments.tolerance import grid_step, within_one_step
from deficit.report.synthetic import write_synthetic_results

LEVELS = (1.0, 0.8, 0.6, 0.4, 0.2)
MASS_REF = Path(os.environ.get("DEFICIT_MASS_REF", Path(__file__).resolve().parents[2] / "shared" / "reference" / "mass"))
needs_mass = pytest.mark.skipif(not (MASS_REF / "human.xml").is_file(), reason=f"Lee 2019 model not at {MASS_REF}")


def test_within_one_step_on_the_grid():
    assert grid_step(LEVELS) == pytest.approx(0.2)
    assert within_one_step(0.4, 0.6, LEVELS) and within_one_step(0.4, 0.4, LEVELS)
    assert not within_one_step(0.4, 0.8, LEVELS)
    # NaN: none fails down to 20 %, one step below it
    assert within_one_step(math.nan, 0.2, LEVELS) and within_one_step(math.nan, math.nan, LEVELS)
    assert not within_one_step(math.nan, 0.4, LEVELS)
    assert within_one_step(1.0, 0.8, LEVELS) and not within_one_step(1.0, 0.6, LEVELS)  # fails at full strength
    assert within_one_step(0.55, 0.4, LEVELS) and not within_one_step(0.65, 0.4, LEVELS)  # refined levels


def test_not_the_same_experiment_names_what_differs():
    a = {"model": "humanoid", "experiments": {("walk", "gluteus_medius", "both")}, "levels": LEVELS}
    check_same_experiment(a, dict(a, model="mass:/data/mass"))
    with pytest.raises(SameExperimentError, match=r"both are on model 'humanoid'"):
        check_same_experiment(a, dict(a))
    b = {"model": "mass:/d", "experiments": {("balance", "gluteus_medius", "both"), ("balance", "soleus", "left")},
         "levels": (1.0, 0.5)}
    with pytest.raises(SameExperimentError) as e:
        check_same_experiment(a, b, ("here", "there"))
    msg = str(e.value)
    assert "motions differ (here: walk; there: balance)" in msg
    assert "weakened targets differ (only in here: none; only in there: soleus (left))" in msg
    assert "levels differ (here: 1, 0.8, 0.6, 0.4, 0.2; there: 1, 0.5)" in msg
    assert motion_kind("/data/mass/motion/walk.bvh") == motion_kind("walk") == "walk"


def _fake_ratio(model, motion, target, side):
    # known numbers: capacity 2 on the humanoid, 1 on the other, demand 0.5 everywhere
    cap = 2.0 if model == "humanoid" else 1.0
    return {"action": "hip_abduction", "capacity_nm_per_kg": cap, "demand_nm_per_kg": 0.5, "ratio": cap / 0.5,
            "calibration": 3.0 if model == "humanoid" else 1.0, "ratio_sim": cap / 0.5 * (3.0 if model == "humanoid" else 1.0)}


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    root = tmp_path_factory.mktemp("across")
    a = write_synthetic_results(root / "humanoid_walk", motions=("walk",))
    b = write_synthetic_results(root / "mass_walk", motions=("walk",), model="mass:/data/mass",
                                first_failing={"gluteus_medius": 0.8, "plantar_flexors": 0.6})
    return a, b


def test_the_report_shows_both_models_side_by_side(pair, tmp_path):
    from deficit.report.html import render_report

    a, b = pair
    rep = render_report(a, tmp_path / "r.html", compare=b, ratio_fn=_fake_ratio)
    rows = {r["target"]: r for r in rep.summary["across_models"]}
    assert set(rows) == {"gluteus_medius", "plantar_flexors", "gluteus_maximus",
                         "gluteus_medius+plantar_flexors+gluteus_maximus"}
    gm, pf, gmax = rows["gluteus_medius"], rows["plantar_flexors"], rows["gluteus_maximus"]
    assert (gm["tolerated_a"], gm["first_failing_a"], gm["tolerated_b"], gm["first_failing_b"]) == (0.6, 0.4, 1.0, 0.8)
    assert gm["survival_agree"] is False and pf["survival_agree"] is True and gmax["survival_agree"] is True
    assert (pf["first_failing_a"], pf["first_failing_b"]) == (0.4, 0.6)
    assert gmax["first_failing_a"] is None and gmax["tolerated_a"] == 0.2  # NaN in JSON: none fails
    assert gm["capacity_agree"] is None  # no capacity results on either side
    assert (gm["ratio_a"], gm["ratio_b"], gm["ratio_of_ratios"]) == (4.0, 2.0, 2.0)
    assert (gm["model_a"], gm["model_b"]) == ("humanoid", "mass:/data/mass")
    page = rep.html.read_text()
    assert "Across models" in page and "<b>differ</b>" in page and "2.00 / 0.50 → <b>4.00</b>" in page
    assert "Survival: 3 of 4 experiments agree within one step." in page
    csv = pd.read_csv(rep.tables["across_models"])
    assert list(csv["ratio_of_ratios"]) == [2.0] * 4


def test_a_different_experiment_is_refused_with_what_differs(pair, tmp_path):
    from typer.testing import CliRunner

    from deficit.cli import app

    a, _b = pair
    other = write_synthetic_results(tmp_path / "coarse", motions=("walk",), model="mass:/data/mass",
                                    levels=(1.0, 0.6, 0.2))
    res = CliRunner().invoke(app, ["report", str(a), "-o", str(tmp_path / "r.html"), "--compare", str(other)])
    assert res.exit_code == 2, res.output
    assert "not the same experiment: levels differ" in res.output and str(other) in res.output
    assert not (tmp_path / "r.html").exists()
    same = write_synthetic_results(tmp_path / "same_model", motions=("walk",))
    res = CliRunner().invoke(app, ["report", str(a), "-o", str(tmp_path / "r.html"), "--compare", str(same)])
    assert res.exit_code == 2 and "both are on model 'humanoid'" in res.output
    res = CliRunner().invoke(app, ["report", str(a), "--compare", str(tmp_path / "missing")])
    assert res.exit_code == 2 and "no such results directory" in res.output


def test_capacity_ratio_on_the_humanoid_walk():
    from deficit.model import load_character
    from deficit.model.inspect import capacities

    h = load_character("humanoid")
    assert main_action(h, "gluteus_medius").name == "hip_abduction"
    assert main_action(h, "plantar_flexors").name == "ankle_plantarflexion"
    r = capacity_ratio("humanoid", "walk", "gluteus_medius")
    assert r["ratio"] == pytest.approx(r["capacity_nm_per_kg"] / r["demand_nm_per_kg"], rel=1e-12)
    assert r["ratio_sim"] == pytest.approx(r["ratio"] * 3.0, rel=1e-12) and r["calibration"] == 3.0
    # the group alone gives less than every hip abductor together (`deficit model check`: 1.53 N·m/kg)
    assert 0.2 < r["capacity_nm_per_kg"] < capacities(h)["capacity_nm_per_kg"]["hip_abduction"]
    # the clip's hip abduction demand, README "What the clip asks" (`deficit motion demand walk`): 1.22 N·m/kg
    assert r["demand_nm_per_kg"] == pytest.approx(1.22, abs=0.01)
    assert math.isnan(capacity_ratio("humanoid", "walk", "gluteus_medius+soleus")["ratio"])


@needs_mass
def test_capacity_ratio_on_the_lee_model_walk():
    model = f"mass:{MASS_REF}"
    r = capacity_ratio(model, "walk", "gluteus_medius")
    assert r["action"] == "hip_abduction" and r["calibration"] == 1.0
    # DESIGN.md (facts computed from the Lee model): gluteus medius hip abduction Σ f0·r ≈ 125 N·m at rest
    # with force-length factor 1; at the pose (f_l <= 1) the capacity is at most that, on 61.4 kg
    assert 0.8 * 125 / 61.4 < r["capacity_nm_per_kg"] <= 1.02 * 125 / 61.4
    # README "What the clip asks" (`deficit motion demand walk --model mass:PATH`): hip abduction 1.08 N·m/kg
    assert r["demand_nm_per_kg"] == pytest.approx(1.08, abs=0.01)
    assert r["ratio"] == pytest.approx(r["capacity_nm_per_kg"] / r["demand_nm_per_kg"], rel=1e-12)
