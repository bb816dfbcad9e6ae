"""Writing a `Bvh` as BVH text (the hierarchy depth first, then the motion in file column order).
"""
from __future__ import annotations

import os

import numpy as np

from .data import Bvh


# ----------------------------------------------------------------------------------------------
# writing


def _fmt(v) -> str:
    return format(float(v), ".10g")


def format_bvh(bvh: Bvh, precision: int = 10) -> str:
    """BVH text of `bvh` (values with `precision` significant digits; 10 keeps angles to 1e-7 deg)."""
    out = ["HIERARCHY"]
    order: list[int] = []
    kids: dict[int, list[int]] = {}
    for i, j in enumerate(bvh.joints):
        kids.setdefault(j.parent, []).append(i)

    def vec(v):
        return " ".join(format(float(x), f".{precision}g") for x in v)

    def head(i: int, depth: int):
        j = bvh.joints[i]
        order.append(i)
        ind = "  " * depth
        out.append(f"{ind}{'ROOT' if j.parent < 0 else 'JOINT'} {j.name}")
        out.append(f"{ind}{{")
        out.append(f"{ind}  OFFSET {vec(j.offset)}")
        if j.channels or j.parent < 0:
            out.append(f"{ind}  CHANNELS {len(j.channels)}" + "".join(" " + c for c in j.channels))

    def tail(i: int, depth: int):
        j = bvh.joints[i]
        ind = "  " * depth
        if j.end_site is not None:
            out.append(f"{ind}  End Site")
            out.append(f"{ind}  {{")
            out.append(f"{ind}    OFFSET {vec(j.end_site)}")
            out.append(f"{ind}  }}")
        out.append(f"{ind}}}")

    roots = kids.get(-1, [])
    if len(roots) != 1:
        raise ValueError(f"a BVH needs exactly one root joint, got {len(roots)}")
    # depth first without recursion (any depth): (joint, depth, opened?)
    todo: list[tuple[int, int, bool]] = [(roots[0], 0, False)]
    while todo:
        i, depth, opened = todo.pop()
        if opened:
            tail(i, depth)
            continue
        head(i, depth)
        todo.append((i, depth, True))
        todo.extend((c, depth + 1, False) for c in reversed(kids.get(i, [])))
    out.append("MOTION")
    out.append(f"Frames: {bvh.num_frames}")
    out.append(f"Frame Time: {format(bvh.frame_time_s, '.10g')}")
    fmt = f"%.{precision}g"
    cols = np.concatenate([np.arange(bvh.num_channels)[bvh.channel_columns(i)] for i in order]).astype(int) \
        if bvh.num_channels else np.zeros(0, dtype=int)
    body = "\n".join(" ".join(fmt % x for x in row) for row in bvh.motion[:, cols])
    return "\n".join(out) + "\n" + body + ("\n" if body else "")


def write_bvh(path: str | os.PathLike, bvh: Bvh, precision: int = 10) -> None:
    """Write `bvh` to `path` (creating parent folders). See `format_bvh`."""
    path = os.fspath(path)
    d = os.path.dirname(path)
    if d:
        os.makedirs(d, exist_ok=True)
    with open(path, "w", encoding="utf-8", newline="\n") as fh:
        fh.write(format_bvh(bvh, precision))

