"""Seeing an episode: an animated GIF of the character and its muscles (issue 6, section 3).

    render_episode_gif(config, "out.gif")                    # one episode
    render_episode_gif(baseline, "cmp.gif", compare=weak)    # two episodes side by side

The episode is re-simulated (episodes are deterministic: the same `EpisodeConfig` reproduces a
stored episode exactly) and drawn headless: PyBullet's TinyRenderer draws the body and the
ground, and each muscle is drawn on top as its routed polyline, projected with the same camera
matrices. Following MuscleVAE (appendix C.3) the colour goes linearly from white (a = 0) to red
(a = 1) and the line width grows with activation. Muscle segments hidden behind the body (by the
renderer's depth buffer) are drawn faded, so that the near side reads first.

This is the only report module that simulates; it never writes to a results directory
(`resolve_episode` below only reads one, to find an episode's full config: plan.json holds every
planned EpisodeConfig; without it the config is expanded from manifest.json's experiment or, last,
rebuilt from the episode's row plus that experiment, with a warning if its id does not match).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from deficit.sim.records import EpisodeConfig

RECORD_HZ = 30.0  # deficit.sim.episode records (and calls frame_callback) at this rate

# Look
BACKGROUND = (236, 238, 242)
GROUND_RGBA = (0.62, 0.66, 0.70, 1.0)
BODY_RGBA = (0.33, 0.36, 0.42, 1.0)
MIN_WIDTH_PX = 1.0
MAX_WIDTH_PX = 5.0
LEGEND_MIN_WIDTH_PX = 400  # narrower panels get no activation key (it would cover the caption)
HIDDEN_ALPHA = 0.35  # opacity of muscle segments behind the body
CAMERA_FOV_DEG = 40.0
CAMERA_DISTANCE_M = 3.2
# from the target to the eye, in the character's heading frame: in front (+X), to its right (+Z), a
# little above
CAMERA_DIRECTION = np.array([0.45, 0.12, 0.88])
CAMERA_HEIGHT_FRACTION = 0.95  # of the initial pelvis height; fixed, so that a fall is seen
CAMERA_SMOOTHING = 0.15  # per recorded frame; the camera follows the pelvis over the ground
CAMERA_YAW_SMOOTHING = 0.04  # per recorded frame; ... and, slowly, the pelvis's heading


class RenderError(ValueError):
    """A bad render request (unknown episode id, unreadable results directory, ...)."""


# --------------------------------------------------------------------------------------------
# Colours, widths, projection (pure functions; tested without a simulation)


def activation_color(a: float) -> tuple[int, int, int]:
    """White (a=0) to red (a=1), linear (MuscleVAE C.3)."""
    a = float(np.clip(a, 0.0, 1.0)) if math.isfinite(a) else 0.0
    gb = int(round(255 * (1.0 - a)))
    return (255, gb, gb)


def activation_width(a: float, scale: float = 1.0) -> int:
    """Polyline width in pixels, MIN_WIDTH_PX at a=0 to MAX_WIDTH_PX at a=1 (times `scale`)."""
    a = float(np.clip(a, 0.0, 1.0)) if math.isfinite(a) else 0.0
    return max(1, int(round((MIN_WIDTH_PX + (MAX_WIDTH_PX - MIN_WIDTH_PX) * a) * scale)))


def project(points: np.ndarray, view: Sequence[float], proj: Sequence[float], width: int, height: int):
    """World points (N,3) -> pixel x, y (N,) and depth-buffer value (N,) for PyBullet's
    column-major view/projection matrices; depth is in [0, 1] like getCameraImage's depth."""
    V = np.asarray(view, dtype=float).reshape(4, 4).T
    P = np.asarray(proj, dtype=float).reshape(4, 4).T
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    h = np.concatenate([pts, np.ones((len(pts), 1))], axis=1)
    clip = h @ (P @ V).T
    w = clip[:, 3]
    w = np.where(np.abs(w) < 1e-9, 1e-9, w)
    ndc = clip[:, :3] / w[:, None]
    x = (ndc[:, 0] + 1.0) * 0.5 * width
    y = (1.0 - ndc[:, 1]) * 0.5 * height
    depth = 0.5 * ndc[:, 2] + 0.5
    return x, y, depth, w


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


def _style_scene(sim) -> None:
    """Ground and body colours that let white muscles show (visuals only, no physics)."""
    p = sim.p
    try:
        p.changeVisualShape(sim.plane, -1, rgbaColor=list(GROUND_RGBA))
        for link in range(-1, p.getNumJoints(sim.body)):
            p.changeVisualShape(sim.body, link, rgbaColor=list(BODY_RGBA))
    except Exception:  # a body without visual shapes: keep its colours
        pass


def camera_matrices(p, target: np.ndarray, width: int, height: int, yaw: float = 0.0):
    """View and projection matrices (PyBullet, column-major) of the camera looking at `target`
    from CAMERA_DIRECTION turned by `yaw` (rad, about +Y) with the character's heading."""
    c, s_ = math.cos(yaw), math.sin(yaw)
    Ry = np.array([[c, 0.0, s_], [0.0, 1.0, 0.0], [-s_, 0.0, c]])
    d = Ry @ (CAMERA_DIRECTION / np.linalg.norm(CAMERA_DIRECTION))
    eye = np.asarray(target, dtype=float) + CAMERA_DISTANCE_M * d
    view = p.computeViewMatrix(eye.tolist(), list(map(float, target)), [0.0, 1.0, 0.0])
    proj = p.computeProjectionMatrixFOV(CAMERA_FOV_DEG, width / height, 0.05, 20.0)
    return view, proj


def draw_frame(sim, activation: np.ndarray, target: np.ndarray, width: int, height: int, style: bool = True,
               yaw: float = 0.0):
    """One RGB PIL image of the live simulation `sim` with its muscles drawn on top."""
    from PIL import Image, ImageDraw

    p = sim.p
    if style:
        _style_scene(sim)
    view, proj = camera_matrices(p, target, width, height, yaw)
    _, _, rgba, depth, _ = p.getCameraImage(width, height, viewMatrix=view, projectionMatrix=proj,
                                            renderer=p.ER_TINY_RENDERER, shadow=0,
                                            lightDirection=[0.6, 1.0, 0.8])
    rgba = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)
    depth = np.asarray(depth, dtype=np.float32).reshape(height, width)
    img = Image.fromarray(rgba[:, :, :3].copy(), "RGB")
    # TinyRenderer leaves the background (depth 1) black or grey: paint it
    bg = depth >= 0.99999
    if bg.any():
        arr = np.asarray(img).copy()
        arr[bg] = BACKGROUND
        img = Image.fromarray(arr, "RGB")

    pos, rot = sim.link_frames()
    lines = sim.muscles.anchor_polylines(pos, rot)
    act = np.asarray(activation, dtype=float).reshape(-1)
    # low activations first so that red ones stay on top; among equals, far segments first
    segs = []  # (hidden, a, -depth, x0, y0, x1, y1) per polyline segment
    scale = max(0.6, min(2.0, height / 360.0))
    for i, poly in enumerate(lines):
        if len(poly) < 2:
            continue
        x, y, z, w = project(poly, view, proj, width, height)
        if np.any(w <= 0):
            continue
        a = float(act[i]) if i < len(act) else 0.0
        for k in range(len(poly) - 1):
            mx, my = 0.5 * (x[k] + x[k + 1]), 0.5 * (y[k] + y[k + 1])
            mz = 0.5 * (z[k] + z[k + 1])
            ix, iy = int(mx), int(my)
            hidden = False
            if 0 <= ix < width and 0 <= iy < height:
                hidden = bool(depth[iy, ix] < mz - 2e-4)
            segs.append((hidden, a, -mz, x[k], y[k], x[k + 1], y[k + 1]))
    segs.sort(key=lambda s: (s[1], s[2]))
    hidden = [s for s in segs if s[0]]
    if hidden:  # behind the body: faded, under everything else
        layer = Image.new("RGBA", img.size, (0, 0, 0, 0))
        dh = ImageDraw.Draw(layer)
        for _, a, _, x0, y0, x1, y1 in hidden:
            dh.line([(x0, y0), (x1, y1)], fill=activation_color(a) + (255,), width=activation_width(a, scale))
        layer.putalpha(layer.getchannel("A").point(lambda v: int(v * HIDDEN_ALPHA)))
        img = Image.alpha_composite(img.convert("RGBA"), layer).convert("RGB")
    dv = ImageDraw.Draw(img)
    for hid, a, _, x0, y0, x1, y1 in segs:
        if hid:
            continue
        col = activation_color(a)
        wpx = activation_width(a, scale)
        dv.line([(x0, y0), (x1, y1)], fill=col, width=wpx)
        if wpx >= 3:  # round the joints of thick polylines
            r = wpx / 2.0
            dv.ellipse([x1 - r, y1 - r, x1 + r, y1 + r], fill=col)
    return img


def _to_palette(img):
    from PIL import Image

    return img.quantize(colors=256, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE)


# --------------------------------------------------------------------------------------------
# Captions


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: one bitmap size
        return ImageFont.load_default()


def _draw_caption(img, title: str, line2: str = "", color=(20, 22, 28)) -> None:
    from PIL import ImageDraw

    d = ImageDraw.Draw(img)
    size = max(10, int(round(img.height / 26)))
    f = _font(size)
    y = 4
    for text in (title, line2):
        if not text:
            continue
        d.text((6, y), text, fill=color, font=f, stroke_width=2, stroke_fill=BACKGROUND)
        y += size + 3


def _draw_outcome(img, text: str, ok: bool | None) -> None:
    """The outcome in a box at the bottom left: green success, red failure, grey unknown."""
    from PIL import ImageDraw

    d = ImageDraw.Draw(img)
    size = max(10, int(round(img.height / 24)))
    f = _font(size)
    x0, y0, x1, y1 = d.textbbox((0, 0), text, font=f)
    pad = 4
    bx, by = 6, img.height - (y1 - y0) - 3 * pad - 2
    d.rectangle([bx, by, bx + (x1 - x0) + 2 * pad, by + (y1 - y0) + 2 * pad + 2],
                fill=(90, 94, 102) if ok is None else (30, 120, 60) if ok else (170, 20, 20))
    d.text((bx + pad, by + pad - y0), text, fill=(255, 255, 255), font=f)


def _draw_legend(img) -> None:
    """A small key in the top-right corner: colour and width for activation 0 -> 1."""
    from PIL import ImageDraw

    d = ImageDraw.Draw(img)
    scale = max(0.6, min(2.0, img.height / 360.0))
    f = _font(max(9, int(round(img.height / 30))))
    pad = int(round(5 * scale))
    t0 = "activation 0"
    tw = d.textlength(t0, font=f)
    tw1 = d.textlength("1", font=f)
    bar = int(round(60 * scale))
    box_w = int(pad + tw + pad + bar + pad + tw1 + pad)
    box_h = int(round(20 * scale))
    x1, y0 = img.width - 4, 4
    x0 = x1 - box_w
    d.rectangle([x0, y0, x1, y0 + box_h], fill=(60, 64, 72))
    yc = y0 + box_h / 2
    d.text((x0 + pad, yc), t0, fill=(255, 255, 255), font=f, anchor="lm")
    bx = x0 + pad + tw + pad
    n = 8
    for i in range(n):
        a = i / (n - 1)
        d.line([(bx + bar * i / n, yc), (bx + bar * (i + 1) / n, yc)], fill=activation_color(a),
               width=activation_width(a, scale))
    d.text((bx + bar + pad, yc), "1", fill=(255, 255, 255), font=f, anchor="lm")


def episode_label(config: EpisodeConfig) -> str:
    """'balance | right_leg (right) 80% | seed 0'; 'walk | full strength | seed 1'."""
    weak = {k: v for k, v in config.strength.items() if float(v) < 1.0}
    if not weak:
        what = "full strength"
    else:
        name = config.target or (next(iter(weak)) if len(weak) == 1 else f"{len(weak)} muscles")
        side = f" ({config.side})" if config.side != "both" else ""
        levels = sorted({round(float(v), 6) for v in weak.values()})
        lvl = f"{100 * levels[0]:.0f}%" if len(levels) == 1 else f"{100 * levels[0]:.0f}-{100 * levels[-1]:.0f}%"
        what = f"{name}{side} {lvl}"
    motion = Path(config.motion).stem if ("/" in config.motion or config.motion.endswith(".bvh")) else config.motion
    return f"{motion} | {what} | seed {config.seed}"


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


# --------------------------------------------------------------------------------------------
# Finding an episode's config in a results directory


@dataclass
class StoredEpisode:
    """An episode of a results directory: its full config, its stored row (None if not finished)
    and where the config came from ('plan.json', 'manifest.json' or 'row+manifest')."""

    config: EpisodeConfig
    row: dict | None
    source: str
    warnings: list[str] = field(default_factory=list)


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _stored_rows(root: Path) -> dict[str, dict]:
    from ..sweep import finished_rows

    rows = finished_rows(root)
    if not rows and (root / "episodes.csv").is_file():  # a directory copied without parquet
        import pandas as pd

        try:
            rows = {str(r["episode_id"]): r for r in pd.read_csv(root / "episodes.csv").to_dict("records")}
        except Exception:
            rows = {}
    return rows


def _planned_configs(root: Path, warnings: list[str]) -> tuple[dict[str, EpisodeConfig], str]:
    plan = _read_json(root / "plan.json")
    if isinstance(plan, dict) and isinstance(plan.get("configs"), list):
        out = {}
        for d in plan["configs"]:
            try:
                c = EpisodeConfig.from_dict(d)
            except (TypeError, ValueError) as e:
                warnings.append(f"plan.json: skipped a config that does not load ({e})")
                continue
            out[c.episode_id()] = c
        return out, "plan.json"
    manifest = _read_json(root / "manifest.json")
    if isinstance(manifest, dict) and isinstance(manifest.get("config"), dict):
        try:
            from ..experiment import Experiment
            from ..sweep import expand

            plan = expand(Experiment.model_validate(manifest["config"]))
            return {c.episode_id(): c for c in plan.configs}, "manifest.json"
        except Exception as e:  # an experiment this version cannot expand
            warnings.append(f"manifest.json: could not expand its experiment config ({type(e).__name__}: {e})")
    return {}, ""


def _config_from_row(row: dict, manifest: dict | None) -> EpisodeConfig:
    """Best-effort config of a stored row when the planned configs are not available: the row's
    identity (motion, muscles, level, seed, ...) plus the manifest experiment's settings."""
    exp = (manifest or {}).get("config") or {}
    th = exp.get("thresholds") or {}
    motion = str(row["motion"])
    spec = next((m for m in exp.get("motions", []) if isinstance(m, dict) and m.get("motion") == motion), {})

    def val(name, default=None):
        v = spec.get(name)
        return exp.get(name, default) if v is None else v

    muscles = [m for m in str(row.get("muscles") or "").split(";") if m]
    level = float(row["level"])
    return EpisodeConfig(
        motion=motion, model=exp.get("model", "humanoid"), policy=val("policy"),
        strength={m: level for m in muscles}, target=str(row.get("target") or ""),
        side=str(row.get("side") or "both"), level=level, seed=int(row["seed"]),
        duration_s=val("duration_s"), hold_s=th.get("hold_s", 1.0), fall_height_m=th.get("fall_height_m"),
        success_frames=th.get("success_frames"), ee_tolerance_m=th.get("ee_tolerance_m", 0.3),
        pelvis_tolerance_m=th.get("pelvis_tolerance_m", 0.5),
        keep_passive_force=th.get("keep_passive_force", False), options=dict(exp.get("options") or {}),
    )


def _describe(eid: str, c: EpisodeConfig | None, row: dict | None) -> str:
    label = episode_label(c) if c is not None else (
        f"{row.get('motion')} | {row.get('target') or 'full strength'} ({row.get('side')}) "
        f"{100 * float(row.get('level', 1)):.0f}% | seed {row.get('seed')}" if row else "")
    if row is None:
        status = "not run yet"
    else:
        status = "success" if bool(row.get("success")) else f"failed: {row.get('fall_reason') or '?'}"
    return f"  {eid}  {label}  [{status}]"


MAX_LISTED = 40


def resolve_episode(results_dir, episode_id: str) -> StoredEpisode:
    """The full EpisodeConfig of episode `episode_id` (or a unique prefix of it, >= 4 characters)
    of a sweep's results directory. Raises RenderError listing the valid ids when it is unknown."""
    root = Path(results_dir)
    if not root.is_dir():
        raise RenderError(f"{root}: no such results directory")
    warnings: list[str] = []
    configs, source = _planned_configs(root, warnings)
    rows = _stored_rows(root)
    if not configs and not rows:
        raise RenderError(f"{root}: not a sweep results directory (no plan.json, manifest.json or episodes)")
    ids = list(configs) + [i for i in rows if i not in configs]
    eid = str(episode_id).strip()
    if eid not in configs and eid not in rows:
        matches = [i for i in ids if len(eid) >= 4 and i.startswith(eid)]
        if len(matches) == 1:
            eid = matches[0]
        else:
            listed = "\n".join(_describe(i, configs.get(i), rows.get(i)) for i in ids[:MAX_LISTED])
            more = f"\n  ... and {len(ids) - MAX_LISTED} more (see {root / 'episodes.csv'})" if len(ids) > MAX_LISTED else ""
            what = "is ambiguous" if matches else "is not an episode of"
            raise RenderError(f"episode id {episode_id!r} {what} {root}; valid ids ({len(ids)}):\n{listed}{more}")
    row = rows.get(eid)
    if eid in configs:
        return StoredEpisode(configs[eid], row, source, warnings)
    cfg = _config_from_row(row, _read_json(root / "manifest.json"))
    if cfg.episode_id() != eid:
        warnings.append(
            f"episode {eid}: the results directory stores no full config for it (no plan.json entry); the config "
            f"was rebuilt from its row and the manifest's experiment, and its id is {cfg.episode_id()}, not {eid}: "
            "the re-simulation may differ from the stored episode")
    return StoredEpisode(cfg, row, "row+manifest", warnings)
