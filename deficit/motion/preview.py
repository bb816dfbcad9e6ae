"""Kinematic previews: a strip of frames of a clip on the humanoid, rendered headless (TinyRenderer).

The character is posed frame by frame (no physics) in a DIRECT PyBullet client; the camera
follows the pelvis horizontally. Rows: side view (from the character's right, +Z) and front view
(from +X); a thin line marks the ground, and each tile is labelled with its time and with the
feet in contact (R, L).
"""
from __future__ import annotations

import numpy as np

from .trajectory import ReferenceTrajectory

VIEWS = {"side": np.array([0.0, 0.0, 1.0]), "front": np.array([1.0, 0.0, 0.0]),
         "back": np.array([-1.0, 0.0, 0.0]), "left": np.array([0.0, 0.0, -1.0])}


def render_frames(traj: ReferenceTrajectory, times_s: list[float], views=("side", "front"),
                  width: int = 240, height: int = 300, distance_m: float = 3.4):
    """Render the clip at `times_s`: returns {view: [PIL.Image (height x width), ...]}."""
    import pybullet
    from PIL import Image
    from pybullet_utils.bullet_client import BulletClient

    from deficit.skeleton.humanoid import humanoid_spec, load_humanoid, make_world
    from deficit.skeleton.state import StateIO

    p = BulletClient(pybullet.DIRECT)
    try:
        make_world(p)
        body = load_humanoid(p)
        spec = humanoid_spec()
        sio = StateIO(p, body, spec)
        names = [j.name for j in spec.actuated_joints]
        colors = {"right": [0.85, 0.35, 0.3, 1], "left": [0.3, 0.45, 0.85, 1]}
        for js in spec.joints:
            side = js.child.split("_")[0]
            p.changeVisualShape(body, js.index, rgbaColor=colors.get(side, [0.8, 0.8, 0.75, 1]))
        proj = p.computeProjectionMatrixFOV(fov=40, aspect=width / height, nearVal=0.1, farVal=20)
        out = {v: [] for v in views}
        for t in times_s:
            pos, quat, jq = traj.pose_at(float(t))
            sio.reset(pos, quat, [jq[n] for n in names])
            target = np.array([pos[0], 0.95, pos[2]])
            for v in views:
                eye = target + distance_m * VIEWS[v] + np.array([0, 0.15, 0])
                view = p.computeViewMatrix(eye.tolist(), target.tolist(), [0, 1, 0])
                _, _, rgba, _, _ = p.getCameraImage(width, height, view, proj, renderer=p.ER_TINY_RENDERER,
                                                    shadow=0, lightDirection=[0.4, 1.0, 0.6])
                img = np.reshape(np.asarray(rgba, dtype=np.uint8), (height, width, 4))[:, :, :3]
                out[v].append(Image.fromarray(img))
        return out
    finally:
        p.disconnect()


def preview_strip(traj: ReferenceTrajectory, path: str, frames: int = 8, views=("side", "front"),
                  width: int = 240, height: int = 300, t0_s: float = 0.0, t1_s: float | None = None) -> str:
    """Write a PNG strip of `frames` evenly spaced times in [t0, t1] (default: whole clip); returns path."""
    from PIL import Image, ImageDraw

    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    for v in views:
        if v not in VIEWS:
            raise ValueError(f"unknown view {v!r}; valid: {', '.join(VIEWS)}")
    t1 = traj.duration_s if t1_s is None else min(t1_s, traj.duration_s)
    times = list(np.linspace(t0_s, t1, frames)) if frames > 1 else [t0_s]
    imgs = render_frames(traj, times, views, width, height)
    strip = Image.new("RGB", (width * frames, height * len(views) + 18), (255, 255, 255))
    d = ImageDraw.Draw(strip)
    for r, v in enumerate(views):
        for c, im in enumerate(imgs[v]):
            strip.paste(im, (c * width, r * height))
            d.text((c * width + 4, r * height + 4), f"{v} t={times[c]:.2f}s", fill=(0, 0, 0))
    for c, t in enumerate(times):
        lab = ""
        if traj.contacts is not None:
            k = min(int(round(t * traj.fps)), traj.num_frames - 1)
            lab = "contact: " + ("R" if traj.contacts[k, 0] else "-") + ("L" if traj.contacts[k, 1] else "-")
        d.text((c * width + 4, height * len(views) + 3), lab, fill=(0, 0, 0))
    strip.save(path)
    return path
