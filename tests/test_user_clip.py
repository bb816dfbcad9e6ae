"""An episode from a user's BVH file, given by its path (issue 13: no test ran one).

The file is made here with deficit's own writer: the built-in balance clip resampled to 30 fps and
cut to 4 s (so neither its content nor its length is the built-in file's), under a directory and a
name of the user's own (spaces included). It runs through the Python API and through `deficit run`.
"""
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from deficit.cli import app
from deficit.motion.clips import builtin_path, load_motion
from deficit.motion.humanoid_bvh import trajectory_to_bvh
from deficit.sim.records import EpisodeConfig
from deficit.sim.episode import run_episode


CLIP_S = 4.0  # the user's clip: the first 4 s of the balance clip (its single support starts at 2.62 s)


@pytest.fixture(scope="module")
def user_clip(tmp_path_factory):
    path = tmp_path_factory.mktemp("user") / "my sessions" / "stand on the right leg.bvh"
    trajectory_to_bvh(load_motion("balance", fps=30), path)
    # cut to its first 4 s, as a user editing the file would (a clip of its own length)
    text = path.read_text().splitlines()
    i = next(k for k, line in enumerate(text) if line.startswith("Frames:"))
    n = int(round(CLIP_S * 30)) + 1
    path.write_text("\n".join(text[:i] + [f"Frames: {n}"] + text[i + 1:i + 2 + n]) + "\n")
    assert path.read_bytes() != Path(builtin_path("balance")).read_bytes()  # not the built-in file
    return path


def test_user_clip_is_read_back_from_its_path(user_clip):
    clip, builtin = load_motion(str(user_clip)), load_motion("balance")
    assert clip.fps == pytest.approx(30.0) and builtin.fps == pytest.approx(60.0)
    assert clip.duration_s == pytest.approx(CLIP_S) and builtin.duration_s > 9.0
    # every second frame of the 60 fps clip, within the writer's precision (1e-6 m)
    np.testing.assert_allclose(clip.root_pos, builtin.root_pos[:2 * clip.num_frames:2], atol=1e-6)


def test_episode_from_a_user_bvh_path(character, user_clip):
    """From the file's path, its default length (the file's 4 s + 1 s hold = 150 frames, not the
    built-in clip's 327): success, and the left leg leaves the ground as the clip has it (measured
    2.47 s on the right leg alone)."""
    left = character.spec.bodies["left_ankle"].index
    right = character.spec.bodies["right_ankle"].index
    right_only = []
    r = run_episode(EpisodeConfig(motion=str(user_clip), seed=0), traces=False,
                    frame_callback=lambda sim, t, a: right_only.append(
                        {link for link, _ in sim.contacts()} & {left, right} == {right}))
    assert r.success, (r.fall_reason, r.fall_time_s)
    assert r.survived_frames == r.clip_frames == 150 and r.motion == str(user_clip)
    assert sum(right_only) / 30.0 > 1.5, sum(right_only) / 30.0


def test_deficit_run_from_a_user_bvh_path(user_clip):
    """`deficit run --motion PATH`: the file's own length (4 s + 1 s hold), success."""
    res = CliRunner().invoke(app, ["run", "--motion", str(user_clip), "--json"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout[res.stdout.index("{"):])
    assert d["motion"] == str(user_clip)
    assert d["success"] and d["survived_frames"] == d["clip_frames"] == 150, d
