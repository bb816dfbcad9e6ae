"""Drawing one frame of a live simulation headless: PyBullet's TinyRenderer draws the body and the
ground, and each muscle is drawn on top as its routed polyline, projected with the same camera
matrices. Following MuscleVAE (appendix C.3) the colour goes linearly from white (a = 0) to red
(a = 1) and the line width grows with activation. Muscle segments hidden behind the body (by the
renderer's depth buffer) are drawn faded, so that the near side reads first. Captions, the
outcome line and the activation key are drawn with PIL.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np

from deficit.sim.records import EpisodeConfig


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
