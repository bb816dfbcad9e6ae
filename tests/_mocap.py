"""BVH text generators for the mocap tests: real-world layouts written by the tests themselves.

Nothing here is copied from a real clip: proportions are round textbook numbers (metres) and the
motion is a few sinusoids. What is imitated is the *layout* of files as users get them:

    cmu_like_text     the CMU database in cgspeed's "cmuconvert" BVH: ROOT Hips, zero-offset
                      LHipJoint / RHipJoint / LowerBack / Neck / LeftShoulder / finger bones,
                      6 + 30 x 3 channels ZYX, CMU ASF length units (0.0254 / 0.45 m), Y up
                      facing +Z, CRLF line endings with a few bare-LF lines, frame 0 a T-pose
                      added by the converter
    daz_like_text     the Daz/Poser naming (hip, abdomen, chest, neck, head, rCollar, rShldr,
                      rForeArm, rHand, rButtock, rThigh, rShin, rFoot and l...), cm, Y up
    skeleton_text     any skeleton given as (name, parent, offset, channels, end site) rows
"""
from __future__ import annotations

import numpy as np

ASF_UNIT_M = 0.0254 / 0.45  # one CMU ASF length unit in metres
ZYX = ("Zrotation", "Yrotation", "Xrotation")

# a two-joint clip for parser tests (test_bvh, test_mocap_robustness): line 20 is the last frame
SMALL = """HIERARCHY
ROOT Hips
{
  OFFSET 0 100 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Knee
  {
    OFFSET 0 -40 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 -40 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.0333333
1 90 2 0 0 0 0 0 0
1 90 2 90 0 0 30 0 0
"""
POS = ("Xposition", "Yposition", "Zposition")


def _num(v: float) -> str:
    return "0" if v == 0 else f"{v:.5f}"


def skeleton_text(joints, motion: np.ndarray, frame_time: float = 1 / 120, newline: str = "\n",
                  bare_lf_lines: tuple[str, ...] = (), frames_value: str | None = None,
                  frame_time_value: str | None = None, indent: str = "\t") -> str:
    """BVH text of `joints` [(name, parent name | None, (3,) offset, channels, end site | None)]
    in the given order (each joint's children follow it in list order), with `motion` (T, C).

    `bare_lf_lines`: line prefixes that end in "\\n" even when `newline` is "\\r\\n" (cmuconvert).
    """
    kids: dict = {}
    for row in joints:
        kids.setdefault(row[1], []).append(row)
    out: list[str] = ["HIERARCHY"]

    def emit(row, depth):
        name, parent, off, ch, end = row
        ind = indent * depth
        out.append(f"{ind}{'ROOT' if parent is None else 'JOINT'} {name}")
        out.append(f"{ind}{{")
        out.append(f"{ind}{indent}OFFSET " + " ".join(_num(v) for v in off))
        out.append(f"{ind}{indent}CHANNELS {len(ch)} " + " ".join(ch) + (" " if parent is None else ""))
        for c in kids.get(name, []):
            emit(c, depth + 1)
        if end is not None:
            out.extend([f"{ind}{indent}End Site", f"{ind}{indent}{{",
                        f"{ind}{indent}{indent}OFFSET " + " ".join(_num(v) for v in end), f"{ind}{indent}}}"])
        out.append(f"{ind}}}")

    emit(kids[None][0], 0)
    assert [ln.split()[1] for ln in out if ln.strip().startswith(("ROOT", "JOINT"))] == [r[0] for r in joints], \
        "rows must be in depth-first order (the channel columns follow them)"
    out.append("MOTION")
    out.append(f"Frames: {frames_value if frames_value is not None else len(motion)}")
    out.append(f"Frame Time: {frame_time_value if frame_time_value is not None else format(frame_time, '.7f')}")
    for row in np.asarray(motion, float):
        out.append(" ".join(f"{v:.4f}" for v in row))
    text = ""
    for line in out:
        bare = any(line.startswith(p) for p in bare_lf_lines)
        text += line + ("\n" if bare else newline)
    return text


# ----------------------------------------------------------------------------------------------
# CMU (cmuconvert) layout

def cmu_like_joints(unit_m: float = ASF_UNIT_M):
    """The cmuconvert hierarchy, textbook proportions (m) converted to `unit_m` units, Y up, facing +Z.

    Zero-offset bones exactly where the converter puts them: LHipJoint, RHipJoint, LowerBack,
    Neck, LeftShoulder, RightShoulder, the finger bases and thumbs.
    """
    u = 1.0 / unit_m
    rows = [("Hips", None, (0, 0, 0), POS + ZYX, None)]
    for S, s, x in (("Left", "L", 1.0), ("Right", "R", -1.0)):  # left is +X (facing +Z, Y up)
        rows += [
            (f"{s}HipJoint", "Hips", (0, 0, 0), ZYX, None),
            (f"{S}UpLeg", f"{s}HipJoint", (x * 0.09 * u, -0.10 * u, 0.03 * u), ZYX, None),
            (f"{S}Leg", f"{S}UpLeg", (x * 0.02 * u, -0.42 * u, 0), ZYX, None),
            (f"{S}Foot", f"{S}Leg", (0, -0.41 * u, 0), ZYX, None),
            (f"{S}ToeBase", f"{S}Foot", (0, -0.03 * u, 0.12 * u), ZYX, (0, 0, 0.06 * u)),
        ]
    rows += [
        ("LowerBack", "Hips", (0, 0, 0), ZYX, None),
        ("Spine", "LowerBack", (0, 0.11 * u, -0.01 * u), ZYX, None),
        ("Spine1", "Spine", (0, 0.11 * u, 0), ZYX, None),
        ("Neck", "Spine1", (0, 0, 0), ZYX, None),
        ("Neck1", "Neck", (0, 0.10 * u, 0.005 * u), ZYX, None),
        ("Head", "Neck1", (0, 0.10 * u, 0), ZYX, (0, 0.10 * u, 0)),
    ]
    for S, s, x in (("Left", "L", 1.0), ("Right", "R", -1.0)):
        rows += [
            (f"{S}Shoulder", "Spine1", (0, 0, 0), ZYX, None),
            (f"{S}Arm", f"{S}Shoulder", (x * 0.19 * u, 0.06 * u, -0.01 * u), ZYX, None),
            (f"{S}ForeArm", f"{S}Arm", (x * 0.29 * u, 0, 0), ZYX, None),
            (f"{S}Hand", f"{S}ForeArm", (x * 0.21 * u, 0, 0), ZYX, None),
            (f"{S}FingerBase", f"{S}Hand", (0, 0, 0), ZYX, None),
            (f"{S}HandIndex1", f"{S}FingerBase", (x * 0.03 * u, 0, 0), ZYX, (x * 0.03 * u, 0, 0)),
            (f"{s}Thumb", f"{S}Hand", (0, 0, 0), ZYX, (x * 0.02 * u, 0, 0.02 * u)),
        ]
    # depth-first file order as cmuconvert writes it: left leg, right leg, back (neck, left arm, right arm)
    return rows


def _channel_index(rows):
    col, k = {}, 0
    for name, _p, _o, ch, _e in rows:
        for c in ch:
            col[(name, c)] = k
            k += 1
    return col, k


def cmu_like_motion(rows, frames: int = 241, fps: float = 120.0, speed_mps: float = 1.2, unit_m: float = ASF_UNIT_M,
                    tpose: bool = True, stand: bool = False) -> np.ndarray:
    """(frames, C): a synthetic walk along +Z (or standing still), frame 0 a T-pose when `tpose`."""
    col, C = _channel_index(rows)
    t = np.arange(frames) / fps
    m = np.zeros((frames, C))
    w = 2 * np.pi * 0.9  # gait cycles per second
    amp = 0.0 if stand else 1.0
    m[:, col[("Hips", "Yposition")]] = 0.95 / unit_m + amp * 0.01 / unit_m * np.cos(2 * w * t)
    m[:, col[("Hips", "Zposition")]] = amp * speed_mps * t / unit_m
    for S, sign in (("Left", 1.0), ("Right", -1.0)):
        ph = sign * w * t
        m[:, col[(f"{S}UpLeg", "Xrotation")]] = amp * -25 * np.sin(ph)
        m[:, col[(f"{S}Leg", "Xrotation")]] = amp * 30 * (1 + np.sin(ph + 1.2))
        m[:, col[(f"{S}Foot", "Xrotation")]] = amp * 10 * np.sin(ph)
        m[:, col[(f"{S}Arm", "Zrotation")]] = -sign * 70  # arms down from the T-pose
        m[:, col[(f"{S}Arm", "Xrotation")]] = amp * 15 * np.sin(ph)
        m[:, col[(f"{S}ForeArm", "Yrotation")]] = sign * 20
    if tpose:
        m[0] = 0.0
        m[0, col[("Hips", "Xposition")]] = m[1, col[("Hips", "Xposition")]]
        m[0, col[("Hips", "Yposition")]] = m[1, col[("Hips", "Yposition")]]
        m[0, col[("Hips", "Zposition")]] = m[1, col[("Hips", "Zposition")]]
    return m


def cmu_like_text(frames: int = 241, fps: float = 120.0, stand: bool = False, tpose: bool = True,
                  unit_m: float = ASF_UNIT_M, **kw) -> str:
    rows = cmu_like_joints(unit_m)
    m = cmu_like_motion(rows, frames, fps, unit_m=unit_m, stand=stand, tpose=tpose)
    return skeleton_text(rows, m, 1.0 / fps, newline="\r\n",
                         bare_lf_lines=("ROOT", "Frames:", "Frame Time:"), **kw)


# ----------------------------------------------------------------------------------------------
# Daz / Poser layout

def daz_like_text(frames: int = 121, fps: float = 30.0) -> str:
    """Daz/Poser naming (the "Daz-friendly" CMU conversion's hierarchy), cm, Y up, facing +Z."""
    u = 100.0
    rows = [("hip", None, (0, 0.95 * u, 0), POS + ("Zrotation", "Xrotation", "Yrotation"), None),
            ("abdomen", "hip", (0, 0.10 * u, 0), ("Zrotation", "Xrotation", "Yrotation"), None),
            ("chest", "abdomen", (0, 0.20 * u, 0), ("Zrotation", "Xrotation", "Yrotation"), None),
            ("neck", "chest", (0, 0.22 * u, 0), ("Zrotation", "Xrotation", "Yrotation"), None),
            ("head", "neck", (0, 0.08 * u, 0), ("Zrotation", "Xrotation", "Yrotation"), (0, 0.18 * u, 0))]
    for s, x in (("l", 1.0), ("r", -1.0)):
        rows += [
            (f"{s}Collar", "chest", (x * 0.03 * u, 0.18 * u, 0), ("Xrotation", "Yrotation", "Zrotation"), None),
            (f"{s}Shldr", f"{s}Collar", (x * 0.16 * u, 0, 0), ("Zrotation", "Yrotation", "Xrotation"), None),
            (f"{s}ForeArm", f"{s}Shldr", (x * 0.29 * u, 0, 0), ("Xrotation", "Zrotation", "Yrotation"), None),
            (f"{s}Hand", f"{s}ForeArm", (x * 0.22 * u, 0, 0), ("Zrotation", "Yrotation", "Xrotation"),
             (x * 0.08 * u, 0, 0)),
        ]
    for s, x in (("r", -1.0), ("l", 1.0)):
        rows += [
            (f"{s}Buttock", "hip", (x * 0.09 * u, 0, 0), ("Zrotation", "Xrotation", "Yrotation"), None),
            (f"{s}Thigh", f"{s}Buttock", (0, -0.08 * u, 0), ("Zrotation", "Xrotation", "Yrotation"), None),
            (f"{s}Shin", f"{s}Thigh", (0, -0.42 * u, 0), ("Zrotation", "Xrotation", "Yrotation"), None),
            (f"{s}Foot", f"{s}Shin", (0, -0.41 * u, 0), ("Zrotation", "Xrotation", "Yrotation"),
             (0, -0.05 * u, 0.14 * u)),
        ]
    col, C = _channel_index(rows)
    t = np.arange(frames) / fps
    m = np.zeros((frames, C))
    m[:, col[("hip", "Yposition")]] = 0.95 * u
    m[:, col[("hip", "Zposition")]] = 1.0 * u * t
    w = 2 * np.pi * 0.9
    for s, sign in (("l", 1.0), ("r", -1.0)):
        m[:, col[(f"{s}Thigh", "Xrotation")]] = -25 * np.sin(sign * w * t)
        m[:, col[(f"{s}Shin", "Xrotation")]] = 30 * (1 + np.sin(sign * w * t + 1.2))
        m[:, col[(f"{s}Shldr", "Zrotation")]] = -sign * 70
    return skeleton_text(rows, m, 1.0 / fps)


def chain_text(depth: int, frames: int = 2) -> str:
    """A ROOT with a `depth`-deep chain of 1-channel joints (deep-hierarchy tests)."""
    lines = ["HIERARCHY", "ROOT j0", "{", "OFFSET 0 0 0", "CHANNELS 3 Xposition Yposition Zposition"]
    for k in range(1, depth):
        lines += [f"JOINT j{k}", "{", "OFFSET 0 1 0", "CHANNELS 1 Zrotation"]
    lines += ["End Site", "{", "OFFSET 0 1 0", "}"]
    lines += ["}"] * depth
    nch = 3 + (depth - 1)
    lines += ["MOTION", f"Frames: {frames}", "Frame Time: 0.0333333"]
    lines += [" ".join(["0"] * nch)] * frames
    return "\n".join(lines) + "\n"
