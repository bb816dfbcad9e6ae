"""Episode GIFs (issue 6, section 3): `deficit render` and `render_episode_gif`.

Fast tests simulate about 2.5 s of the balance clip in all, at small frame sizes."""
from __future__ import annotations

import json

import numpy as np
import pytest
import typer
from PIL import Image
from typer.testing import CliRunner

from deficit.cli.render import render as render_cmd
from deficit.report.render import draw, gif, stored
from deficit.sim.records import EpisodeConfig

W, H = 160, 120


def _app():
    app = typer.Typer()
    app.command()(render_cmd)

    @app.command("noop")  # a second command keeps typer from collapsing the app into one command
    def _noop():
        pass

    return app


def _run_cli(*args):
    res = CliRunner().invoke(_app(), ["render", *map(str, args)])
    return res, res.output  # click >= 8.2: stdout and stderr together


def _gif_frames(path):
    im = Image.open(path)
    out = []
    for k in range(im.n_frames):
        im.seek(k)
        out.append(np.asarray(im.convert("RGB")).astype(int))
    return im.size, out


def _red_pixels(rgb) -> int:
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    return int(((r > 190) & (g < 110) & (b < 110)).sum())


@pytest.fixture(scope="module")
def configs(character):
    full = EpisodeConfig(motion="balance", duration_s=1.2)
    weak_m = character.resolve("hip_abductors", "right")
    weak = EpisodeConfig(motion="balance", duration_s=1.2, strength={m: 0.2 for m in weak_m},
                         target="hip_abductors", side="right", level=0.2)
    return full, weak


@pytest.fixture(scope="module")
def reference(configs):
    """The full-strength episode simulated without rendering."""
    from deficit.sim.episode import run_episode

    return run_episode(configs[0], traces=False)


@pytest.fixture(scope="module")
def results_dir(tmp_path_factory, configs, reference):
    """A results directory as `deficit sweep` writes it (plan.json + one finished part)."""
    d = tmp_path_factory.mktemp("results")
    full, weak = configs
    (d / "plan.json").write_text(json.dumps({"fingerprint": "x", "groups": [],
                                             "configs": [full.to_dict(), weak.to_dict()]}))
    (d / "manifest.json").write_text(json.dumps({"kind": "deficit.sweep", "config": {}}))
    (d / "parts").mkdir()
    row = {"episode_id": full.episode_id(), "motion": "balance", "target": "", "muscles": "", "side": "both",
           "level": 1.0, "seed": 0, "survived_frames": reference.survived_frames, "clip_frames": reference.clip_frames,
           "success": reference.success, "fall_reason": reference.fall_reason}
    (d / "parts" / f"{full.episode_id()}.json").write_text(json.dumps(row))
    return d


def test_colour_and_width_go_white_to_red_and_thicker():
    assert draw.activation_color(0.0) == (255, 255, 255)
    assert draw.activation_color(1.0) == (255, 0, 0)
    assert draw.activation_color(0.5) == (255, 128, 128)
    assert draw.activation_color(float("nan")) == (255, 255, 255)
    widths = [draw.activation_width(a) for a in np.linspace(0, 1, 6)]
    assert widths[0] == 1 and widths[-1] == 5 and widths == sorted(widths)
    assert [gif.kept_frame(k, 15) for k in range(1, 7)] == [False, True, False, True, False, True]
    assert gif.expected_frame_count(36, 10) == 12 and gif.expected_frame_count(45, 30) == 45


def test_high_activation_draws_red_muscles_zero_draws_none(character):
    from deficit.engine import MuscleSim

    sim = MuscleSim(character)
    try:
        target = np.array([0.0, 0.85, 0.0])
        M = sim.muscles.M
        zero = np.asarray(draw.draw_frame(sim, np.zeros(M), target, W * 2, H * 2)).astype(int)
        high = np.asarray(draw.draw_frame(sim, np.ones(M), target, W * 2, H * 2)).astype(int)
    finally:
        sim.close()
    assert zero.std() > 10  # not blank: ground, sky, body
    assert _red_pixels(zero) == 0
    assert _red_pixels(high) > 300
    assert (np.abs(high - zero).sum(axis=2) > 0).sum() > 500


def test_cli_renders_a_stored_episode(results_dir, configs, reference, tmp_path):
    full, _ = configs
    out = tmp_path / "full.gif"
    res, text = _run_cli(results_dir, "--episode", full.episode_id()[:8], "-o", out, "--fps", 10,
                         "--width", W, "--height", H)
    assert res.exit_code == 0, text
    # rendering does not perturb the episode: the re-simulation reproduced the stored row
    assert "warning" not in text.lower(), text
    assert f"survived {reference.survived_frames}/36 frames" in text
    size, frames = _gif_frames(out)
    assert size == (W, H)
    # frame_callback runs at every recorded frame up to (not at) the frame a fall is detected
    recorded = reference.clip_frames if reference.survived else reference.survived_frames - 1
    assert len(frames) == gif.expected_frame_count(recorded, 10)
    if reference.success:
        assert len(frames) == 12
    for f in frames:
        assert f.std() > 10  # not blank
    assert max(np.abs(a - b).sum() for a, b in zip(frames, frames[1:])) > 0  # it moves (the clock at least)
    # muscles are drawn, tinted by their activation (standing: low, so pink rather than red)
    assert max(int((((f[..., 0].astype(int) - f[..., 1]) > 25) & (f[..., 0] > 150)).sum()) for f in frames) > 0


def test_compare_puts_two_episodes_side_by_side(configs, tmp_path):
    full, weak = configs
    out = gif.render_episode_gif(full, tmp_path / "cmp.gif", compare=weak, fps=10, width=W, height=H,
                               max_seconds=0.5)
    size, frames = _gif_frames(out)
    assert size == (2 * W, H)
    assert len(frames) == gif.expected_frame_count(15, 10) == 5
    left, right = frames[-1][:, :W], frames[-1][:, W:]
    assert left.std() > 10 and right.std() > 10
    # the weakened stance-leg abductors and their helpers work harder: more red on the right
    assert _red_pixels(right) >= _red_pixels(left)


def test_unknown_episode_lists_valid_ids(results_dir, configs, tmp_path):
    full, weak = configs
    res, text = _run_cli(results_dir, "--episode", "deadbeefdeadbeef", "-o", tmp_path / "x.gif")
    assert res.exit_code == 2
    assert "deadbeefdeadbeef" in text and "valid ids (2)" in text
    assert full.episode_id() in text and weak.episode_id() in text
    assert "hip_abductors (right) 20%" in text and "not run yet" in text
    assert not (tmp_path / "x.gif").exists()
    with pytest.raises(gif.RenderError, match="no such results directory"):
        stored.resolve_episode(tmp_path / "nope", "abcd")


def test_config_rebuilt_from_row_and_manifest_without_plan(tmp_path, configs):
    full, weak = configs
    d = tmp_path / "r"
    (d / "parts").mkdir(parents=True)
    exp = {"model": "humanoid", "motions": [{"motion": "balance", "duration_s": 1.2}], "thresholds": {},
           "options": {}}
    (d / "manifest.json").write_text(json.dumps({"config": exp}))
    row = {"episode_id": weak.episode_id(), "motion": "balance", "target": "hip_abductors",
           "muscles": ";".join(weak.strength), "side": "right", "level": 0.2, "seed": 0, "survived_frames": 36,
           "success": True}
    (d / "parts" / f"{weak.episode_id()}.json").write_text(json.dumps(row))
    st = stored.resolve_episode(d, weak.episode_id())
    assert st.config.episode_id() == weak.episode_id(), st.warnings
    assert st.row["level"] == 0.2


def test_bad_requests_are_clear_errors(configs, tmp_path):
    full, _ = configs
    with pytest.raises(gif.RenderError, match=".gif"):
        gif.render_episode_gif(full, tmp_path / "x.mp4")
    with pytest.raises(gif.RenderError, match="fps"):
        gif.render_episode_gif(full, tmp_path / "x.gif", fps=60)


@pytest.mark.slow
def test_walk_render_full_size(tmp_path):
    cfg = EpisodeConfig(motion="walk", duration_s=4.0)
    info = gif.render_episodes(cfg, tmp_path / "walk.gif")
    r = info.results[0]
    recorded = r.clip_frames if r.survived else r.survived_frames - 1
    assert info.frames == gif.expected_frame_count(recorded, 15) and info.size == (480, 360)
    size, frames = _gif_frames(tmp_path / "walk.gif")
    assert len(frames) == info.frames and max(_red_pixels(f) for f in frames) > 0
