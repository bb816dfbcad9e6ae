"""`deficit motion info | retarget | preview` through typer's CliRunner on the sub-app."""
from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from deficit.cli.motion import app
from deficit.motion.bvh.write import write_bvh

runner = CliRunner()


def _cmu(tmp_path):
    from test_retarget import cmu_fixture

    p = tmp_path / "cmu.bvh"
    write_bvh(p, cmu_fixture())
    return p


def test_help_has_examples():
    for cmd in ("info", "retarget", "preview"):
        r = runner.invoke(app, [cmd, "--help"])
        assert r.exit_code == 0 and "Example: deficit motion " + cmd in r.output


def test_info_builtin_walk_json():
    r = runner.invoke(app, ["info", "walk", "--json"])
    assert r.exit_code == 0, r.output
    info = json.loads(r.output)
    assert info["preset"] == "humanoid" and info["frames"] == 191 and info["fps"] == pytest.approx(30)
    assert info["duration_s"] == pytest.approx(6.3333, abs=1e-3)
    assert info["mapping_coverage"]["unmapped"] == [] and info["loop"] is True
    assert len(info["contacts"]["right_foot"]) >= 4
    assert info["quality"]["ground_penetration_cm"] < 1.0


def test_info_and_retarget_cmu(tmp_path):
    src = _cmu(tmp_path)
    r = runner.invoke(app, ["info", str(src), "--json"])
    assert r.exit_code == 0, r.output
    info = json.loads(r.output)
    assert info["preset"] == "cmu" and info["up_axis"] == "+Z" and info["unit"] == "cm"
    # 13 = root, chest, 5 joints per side and a neck or head
    assert info["mapping_coverage"]["mapped"] == info["mapping_coverage"]["required"] == 13
    out = tmp_path / "out.bvh"
    r = runner.invoke(app, ["retarget", str(src), "-o", str(out)])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["info", str(out)])
    assert r.exit_code == 0 and "preset: humanoid" in r.output and "3 frames" in r.output


def test_preview_writes_png(tmp_path):
    from PIL import Image

    out = tmp_path / "strip.png"
    r = runner.invoke(app, ["preview", "walk", "-o", str(out), "--frames", "2", "--width", "80", "--height", "100",
                            "--views", "side"])
    assert r.exit_code == 0, r.output
    im = np.asarray(Image.open(out).convert("RGB"))
    assert im.shape == (100 + 18, 160, 3)
    assert im[:100].std() > 10  # something was drawn


def test_errors_are_one_line(tmp_path):
    r = runner.invoke(app, ["info", "no_such_clip"])
    assert r.exit_code == 2 and "walk, balance, jumping_jack" in r.output
    bad = tmp_path / "bad.bvh"
    bad.write_text("HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 0\n  CHANNELS 3 Xposition Yposition Zpos\n}\nMOTION\n")
    r = runner.invoke(app, ["retarget", str(bad), "-o", str(tmp_path / "o.bvh")])
    assert r.exit_code == 2 and f"{bad}:5" in r.output and "unknown channel name 'Zpos'" in r.output
    assert "Traceback" not in r.output
    from test_retarget import cmu_fixture

    p = tmp_path / "paw.bvh"
    write_bvh(p, cmu_fixture(rename={"LeftFoot": "LeftPaw"}))
    r = runner.invoke(app, ["info", str(p)])
    assert r.exit_code == 1 and "unmapped: left_ankle" in r.output
    r = runner.invoke(app, ["retarget", str(p), "-o", str(tmp_path / "o.bvh")])
    assert r.exit_code == 2 and "left_ankle" in r.output
