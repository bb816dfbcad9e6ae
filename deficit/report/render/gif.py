"""Rendering episodes to an animated GIF.

    render_episode_gif(config, "out.gif")                    # one episode
    render_episode_gif(baseline, "cmp.gif", compare=weak)    # two episodes side by side

The episode is re-simulated through deficit.sim (episodes are deterministic: the same
`EpisodeConfig` reproduces a stored episode exactly); its frame callback draws every kept frame
(`draw.draw_frame`). This is the only report module that simulates; it never writes to a results
directory.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from deficit.sim.records import EpisodeConfig
from .draw import (
    BACKGROUND, CAMERA_HEIGHT_FRACTION, CAMERA_SMOOTHING, CAMERA_YAW_SMOOTHING, LEGEND_MIN_WIDTH_PX, _draw_caption,
    _draw_legend, _draw_outcome, _to_palette, draw_frame, episode_label,
)


RECORD_HZ = 30.0  # deficit.sim.episode records (and calls frame_callback) at this rate


class RenderError(ValueError):
    """A bad render request (unknown episode id, unreadable results directory, ...)."""


# --------------------------------------------------------------------------------------------
# Recording frames of one episode


def kept_frame(k: int, fps: float) -> bool:
    """Whether recorded frame k (1-based, at RECORD_HZ) is a frame of a GIF at `fps`."""
    return math.floor(k * fps / RECORD_HZ + 1e-9) > math.floor((k - 1) * fps / RECORD_HZ + 1e-9)


def expected_frame_count(recorded_frames: int, fps: float) -> int:
    """GIF frames of an episode whose simulation called frame_callback `recorded_frames` times."""
    fps = min(float(fps), RECORD_HZ)
    return int(math.floor(recorded_frames * fps / RECORD_HZ + 1e-9))


@dataclass
class _Panel:
    """The frames of one episode, recorded by its frame callback."""

    config: EpisodeConfig
    width: int
    height: int
    fps: float
    max_seconds: float | None
    label: str = ""
    frames: list = field(default_factory=list)  # PIL images, palette mode (small in memory)
    times: list = field(default_factory=list)
    peak_activation: list = field(default_factory=list)
    result: Any = None
    stopped_early: bool = False
    _k: int = 0
    _target: np.ndarray | None = None
    _yaw: float = 0.0
    _styled: bool = False

    def callback(self, sim, t_s: float, activation: np.ndarray) -> None:
        if self.max_seconds is not None and t_s > self.max_seconds + 1e-9:
            self.stopped_early = True
            raise _StopRender
        self._k += 1
        self._update_camera(sim)
        if not kept_frame(self._k, self.fps):
            return
        img = draw_frame(sim, activation, self._target, self.width, self.height, style=not self._styled,
                         yaw=self._yaw)
        self._styled = True
        _draw_caption(img, self.label, f"t = {t_s:5.2f} s")
        if self.width >= LEGEND_MIN_WIDTH_PX:
            _draw_legend(img)
        self.frames.append(_to_palette(img))
        self.times.append(float(t_s))
        self.peak_activation.append(float(np.max(activation)) if len(activation) else 0.0)

    def _update_camera(self, sim) -> None:
        pos, orn = sim.p.getBasePositionAndOrientation(sim.body)
        pelvis = np.asarray(pos, dtype=float)
        fwd = np.asarray(sim.p.getMatrixFromQuaternion(orn), dtype=float).reshape(3, 3)[:, 0]
        flat = math.hypot(fwd[0], fwd[2])
        yaw = math.atan2(-fwd[2], fwd[0]) if flat > 0.3 else None  # about +Y; 0 = facing +X
        if self._target is None:
            self._target = np.array([pelvis[0], CAMERA_HEIGHT_FRACTION * pelvis[1], pelvis[2]])
            self._yaw = yaw or 0.0
            return
        self._target[0] += CAMERA_SMOOTHING * (pelvis[0] - self._target[0])
        self._target[2] += CAMERA_SMOOTHING * (pelvis[2] - self._target[2])
        if yaw is not None:
            d = (yaw - self._yaw + math.pi) % (2 * math.pi) - math.pi
            self._yaw += CAMERA_YAW_SMOOTHING * d

    def outcome_text(self) -> str:
        r = self.result
        if self.stopped_early or r is None:
            return f"stopped at {self.max_seconds:g} s (max_seconds)" if self.max_seconds else "stopped"
        if r.success:
            return f"SUCCESS: {r.survived_frames}/{r.clip_frames} frames"
        why = r.fall_reason or "failed"
        when = f" at {r.fall_time_s:.2f} s" if r.fall_time_s == r.fall_time_s else ""
        return f"FAILED: {why}{when} ({r.survived_frames}/{r.clip_frames} frames)"


class _StopRender(Exception):
    """Raised from the frame callback to end an episode at max_seconds."""


# --------------------------------------------------------------------------------------------
# Rendering episodes


@dataclass
class RenderInfo:
    """What `render_episodes` did: the GIF, its frames and each episode's re-simulated result."""

    path: Path
    frames: int
    size: tuple[int, int]
    results: list  # EpisodeResult | None (None: stopped at max_seconds)
    labels: list[str]


def _simulate_panel(config: EpisodeConfig, width: int, height: int, fps: float,
                    max_seconds: float | None, label: str) -> _Panel:
    from deficit.sim.episode import run_episode

    panel = _Panel(config, width, height, fps, max_seconds, label=label)
    try:
        panel.result = run_episode(config, traces=False, frame_callback=panel.callback)
    except _StopRender:
        panel.result = None
    if not panel.frames:
        raise RenderError(f"episode {config.episode_id()} ({label}) ended before its first frame "
                          f"(fell at once, or --max-seconds is too small)")
    return panel


def _gif_durations(n: int, fps: float, hold_last_s: float) -> list[int]:
    """Per-frame durations in ms, in GIF's 10 ms units, summing to the right total time."""
    out, acc_prev = [], 0
    for i in range(1, n + 1):
        acc = int(round(i * 100.0 / fps)) * 10  # cumulative, rounded to centiseconds
        out.append(max(20, acc - acc_prev))
        acc_prev = acc
    if out:
        out[-1] += int(round(hold_last_s * 100)) * 10
    return out


def render_episodes(config: EpisodeConfig, out_path, compare: EpisodeConfig | None = None, fps: float = 15,
                    width: int = 480, height: int = 360, max_seconds: float | None = None,
                    hold_last_s: float = 1.0) -> RenderInfo:
    """Re-simulate `config` (and `compare`, drawn on its right) and write an animated GIF.

    Each panel is width x height pixels; with `compare` the GIF is 2*width wide and lasts as long
    as the longer episode (the shorter one holds its last frame, with its outcome). The last frame
    is held `hold_last_s` longer. fps is at most the recording rate, 30 Hz."""
    from PIL import Image

    fps = float(fps)
    if not (0 < fps <= RECORD_HZ):
        raise RenderError(f"fps must be in (0, {RECORD_HZ:g}], got {fps:g}")
    if width < 64 or height < 48:
        raise RenderError(f"frame size {width}x{height} is too small (at least 64x48)")
    if max_seconds is not None and max_seconds <= 0:
        raise RenderError(f"max_seconds must be positive, got {max_seconds:g}")
    out = Path(out_path)
    if out.suffix.lower() != ".gif":
        raise RenderError(f"{out}: the output must be a .gif file")
    configs = [config] + ([compare] if compare is not None else [])
    panels = [_simulate_panel(c, width, height, fps, max_seconds, episode_label(c)) for c in configs]
    for pan in panels:  # the outcome on the panel's last frame
        last = pan.frames[-1].convert("RGB")
        ok = None if pan.result is None else bool(pan.result.success)
        _draw_outcome(last, pan.outcome_text(), ok)
        pan.frames[-1] = _to_palette(last)
    n = max(len(p.frames) for p in panels)
    if len(panels) == 1:
        frames = panels[0].frames
    else:
        frames = []
        for i in range(n):
            canvas = Image.new("RGB", (width * len(panels), height), BACKGROUND)
            for j, pan in enumerate(panels):
                canvas.paste(pan.frames[min(i, len(pan.frames) - 1)].convert("RGB"), (j * width, 0))
            for j in range(1, len(panels)):  # a divider
                canvas.paste((40, 40, 40), (j * width - 1, 0, j * width + 1, height))
            frames.append(_to_palette(canvas))
            if i < n - 1:  # free what is no longer needed
                for pan in panels:
                    if i < len(pan.frames) - 1:
                        pan.frames[i] = None
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    frames[0].save(tmp, format="GIF", save_all=True, append_images=frames[1:], loop=0,
                   duration=_gif_durations(len(frames), fps, hold_last_s), disposal=1, optimize=False)
    tmp.replace(out)
    return RenderInfo(path=out, frames=len(frames), size=(width * len(panels), height),
                      results=[p.result for p in panels], labels=[p.label for p in panels])


def render_episode_gif(config: EpisodeConfig, out_path, compare: EpisodeConfig | None = None, fps=15,
                       width=480, height=360, max_seconds=None) -> Path:
    """Re-simulate one episode (and optionally a second, side by side) and write an animated GIF of
    the character with its muscles coloured white -> red and thickened by activation. Returns the
    GIF's path. Used by `deficit run --render` and `deficit render`."""
    return render_episodes(config, out_path, compare=compare, fps=fps, width=width, height=height,
                           max_seconds=max_seconds).path
