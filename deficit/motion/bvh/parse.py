"""Reading BVH text, with every check of its content.

Our own parser (see motions/README.md, "Why our own BVH code"): one pass over the text, motion
data parsed by numpy, and every malformed input reported as a `BVHError` naming the file, the
line, the offending value and what was expected.
"""
from __future__ import annotations

import os

import numpy as np

from .data import BVHError, Bvh, BvhJoint, CHANNEL_NAMES


_CHANNEL_CANON = {c.lower(): c for c in CHANNEL_NAMES}

# Accepted ranges: finite values beyond these are not motion capture (a 1e300 angle, a 1e-300 s
# frame) and would only fail later without a file or a line (SVD did not converge, a 1e300-frame
# resampling). Lengths are in file units, so the bound is generous for mm files too (1 km).
FRAME_TIME_RANGE_S = (1e-4, 10.0)  # 10 kHz .. 0.1 Hz
MAX_LENGTH = 1e6  # |OFFSET|, |End Site|, |position channel| in file units
MAX_ANGLE_DEG = 1e5  # |rotation channel| in degrees (~280 turns: unwrapped spins are fine)


# ----------------------------------------------------------------------------------------------
# reading


class _Tokens:
    """Whitespace tokens of the HIERARCHY section with their 1-based line numbers."""

    def __init__(self, path: str, lines: list[str], start: int, stop: int):
        self.path = path
        self.lines = lines
        self.items: list[tuple[str, int]] = []
        for ln in range(start, stop):
            for tok in lines[ln].replace("{", " { ").replace("}", " } ").split():
                self.items.append((tok, ln + 1))
        self.k = 0
        self.last_line = min(stop + 1, len(lines))  # the MOTION line (1-based), or the last line

    def peek(self) -> tuple[str, int] | None:
        return self.items[self.k] if self.k < len(self.items) else None

    def next(self, expected: str) -> tuple[str, int]:
        if self.k >= len(self.items):
            if "'}'" in expected:
                raise BVHError(self.path, self.last_line, f"unbalanced braces: the HIERARCHY ends here with "
                                                          f"a joint still open; expected {expected}")
            raise BVHError(self.path, self.last_line, f"HIERARCHY ends early: expected {expected}")
        t = self.items[self.k]
        self.k += 1
        return t

    def rest_of_line(self, line: int) -> list[str]:
        out = []
        while self.k < len(self.items) and self.items[self.k][1] == line and self.items[self.k][0] not in "{}":
            out.append(self.items[self.k][0])
            self.k += 1
        return out

    def floats(self, n: int, what: str) -> np.ndarray:
        vals = []
        for _ in range(n):
            tok, ln = self.next(f"{n} numbers for {what}")
            try:
                vals.append(float(tok))
            except ValueError:
                raise BVHError(self.path, ln, f"non-numeric value {tok!r} in {what}; expected {n} numbers") from None
        return np.array(vals, dtype=float)


def _check_lengths(path: str, line: int, vals: np.ndarray, what: str) -> np.ndarray:
    bad = np.nonzero(~(np.abs(vals) < MAX_LENGTH))[0]
    if len(bad):
        raise BVHError(path, line, f"{what}: value {vals[bad[0]]!r} is out of range; expected a finite "
                                   f"length with |x| < {MAX_LENGTH:g} (file units)")
    return vals


class _Open:
    """A joint whose '{' has been read and whose '}' has not (the parser's explicit stack)."""

    __slots__ = ("name", "index", "line", "offset", "offset_line", "channels", "end_site")

    def __init__(self, name: str, index: int, line: int):
        self.name, self.index, self.line = name, index, line
        self.offset = None
        self.offset_line = line
        self.channels: tuple[str, ...] = ()
        self.end_site = None


def _parse_hierarchy(tk: _Tokens, joints: list[BvhJoint], root_line: int, root_name: str) -> None:
    """Joints from the ROOT's '{' to its '}'. Iterative (an explicit stack, no recursion): any depth
    parses; a joint name used twice is refused (roles, --mapping and reports address joints by name)."""
    path = tk.path
    seen: dict[str, int] = {}
    stack: list[_Open] = []

    def open_joint(name: str, parent: int, line: int) -> None:
        if name in seen:
            raise BVHError(path, line, f"duplicate joint name {name!r} (first defined on line {seen[name]}); "
                                       "expected every joint name to be unique")
        seen[name] = line
        tok, ln = tk.next(f"'{{' after joint {name!r}")
        if tok != "{":
            raise BVHError(path, ln, f"expected '{{' after joint {name!r}, found {tok!r}")
        stack.append(_Open(name, len(joints), line))
        joints.append(BvhJoint(name=name, parent=parent, offset=np.zeros(3)))

    open_joint(root_name, -1, root_line)
    while stack:
        cur = stack[-1]
        name = cur.name
        tok, ln = tk.next(f"'}}' closing joint {name!r} (opened on line {cur.line})")
        up = tok.upper()
        if tok == "}":
            stack.pop()
            if cur.offset is None:
                raise BVHError(path, cur.line, f"joint {name!r} has no OFFSET")
            j = joints[cur.index]
            j.offset = cur.offset
            j.channels = cur.channels
            j.end_site = cur.end_site
            continue
        if up == "OFFSET":
            cur.offset = _check_lengths(path, ln, tk.floats(3, f"OFFSET of joint {name!r}"),
                                        f"OFFSET of joint {name!r}")
        elif up == "CHANNELS":
            ntok, nln = tk.next("channel count")
            try:
                n = int(ntok)
                if not 0 <= n <= 6:
                    raise ValueError
            except ValueError:
                raise BVHError(path, nln, f"joint {name!r}: CHANNELS count {ntok!r} is not an integer 0..6") from None
            chans = []
            for _ in range(n):
                c, cln = tk.next(f"{n} channel names for joint {name!r}")
                canon = _CHANNEL_CANON.get(c.lower())
                if canon is None:
                    raise BVHError(path, cln, f"joint {name!r}: unknown channel name {c!r}; expected one of "
                                              f"{', '.join(CHANNEL_NAMES)}")
                if canon in chans:
                    raise BVHError(path, cln, f"joint {name!r}: channel {canon} listed twice")
                chans.append(canon)
            cur.channels = tuple(chans)
        elif up in ("JOINT", "ROOT"):
            if up == "ROOT":
                raise BVHError(path, ln, f"ROOT inside joint {name!r}: missing '}}' before it? "
                                         "(only one ROOT hierarchy is supported)")
            parts = tk.rest_of_line(ln)
            if not parts:
                raise BVHError(path, ln, "JOINT without a name")
            joints[cur.index].channels = cur.channels  # channels come before children in valid files
            open_joint(" ".join(parts), cur.index, ln)
        elif up == "END":
            site, sln = tk.next("'Site' after 'End'")
            if site.upper() != "SITE":
                raise BVHError(path, sln, f"expected 'End Site', found 'End {site}'")
            b, bln = tk.next("'{' after End Site")
            if b != "{":
                raise BVHError(path, bln, f"expected '{{' after End Site of joint {name!r}, found {b!r}")
            o, oln = tk.next("OFFSET in End Site")
            if o.upper() != "OFFSET":
                raise BVHError(path, oln, f"expected OFFSET in End Site of joint {name!r}, found {o!r}")
            cur.end_site = _check_lengths(path, oln, tk.floats(3, f"End Site OFFSET of joint {name!r}"),
                                          f"End Site OFFSET of joint {name!r}")
            c, cln = tk.next("'}' closing End Site")
            if c != "}":
                raise BVHError(path, cln, f"expected '}}' closing End Site of joint {name!r}, found {c!r}")
        elif up == "MOTION":
            raise BVHError(path, ln, f"unbalanced braces: MOTION reached while joint {name!r} "
                                     f"(line {cur.line}) is still open; expected '}}'")
        else:
            raise BVHError(path, ln, f"joint {name!r}: unexpected {tok!r}; expected OFFSET, CHANNELS, "
                                     "JOINT, End Site or '}'")


def parse_bvh(text: str, path: str = "<bvh>") -> Bvh:
    """Parse BVH text. Raises BVHError (file, line, what was expected) on malformed input."""
    lines = text.splitlines()
    n = len(lines)
    k = 0
    while k < n and not lines[k].strip():
        k += 1
    if k >= n:
        raise BVHError(path, None, "empty file; expected 'HIERARCHY'")
    if lines[k].strip().upper() != "HIERARCHY":
        raise BVHError(path, k + 1, f"expected 'HIERARCHY' as the first line, found {lines[k].strip()[:40]!r}")
    motion_line = None
    for m in range(k + 1, n):
        if lines[m].strip().upper().startswith("MOTION"):
            motion_line = m
            break
    stop = motion_line if motion_line is not None else n
    tk = _Tokens(path, lines, k + 1, stop)
    joints: list[BvhJoint] = []
    tok = tk.next("ROOT")
    if tok[0].upper() != "ROOT":
        raise BVHError(path, tok[1], f"expected ROOT, found {tok[0]!r}")
    parts = tk.rest_of_line(tok[1])
    if not parts:
        raise BVHError(path, tok[1], "ROOT without a name")
    _parse_hierarchy(tk, joints, tok[1], " ".join(parts))
    extra = tk.peek()
    if extra is not None:
        if extra[0] == "}":
            raise BVHError(path, extra[1], "unbalanced braces: '}' with no open joint")
        raise BVHError(path, extra[1], f"unexpected {extra[0]!r} after the ROOT hierarchy; "
                                       "expected MOTION (only one ROOT is supported)")
    if motion_line is None:
        raise BVHError(path, n, "no MOTION section; expected 'MOTION' after the hierarchy")

    # MOTION header
    def header(idx: int, key: str) -> tuple[str, int]:
        while idx < n and not lines[idx].strip():
            idx += 1
        if idx >= n:
            raise BVHError(path, n, f"truncated MOTION section: missing '{key}' line")
        s = lines[idx].strip()
        if not s.lower().startswith(key.lower()):
            raise BVHError(path, idx + 1, f"missing '{key}': expected a line '{key} <value>', found {s[:40]!r}")
        return s[len(key):].strip(), idx

    v, i_frames = header(motion_line + 1, "Frames:")
    try:
        num_frames = int(v)
        if num_frames < 0:
            raise ValueError
    except ValueError:
        raise BVHError(path, i_frames + 1, f"Frames: {v!r} is not a non-negative integer") from None
    v, i_ft = header(i_frames + 1, "Frame Time:")
    try:
        frame_time = float(v)
    except ValueError:
        raise BVHError(path, i_ft + 1, f"Frame Time: {v!r} is not a number (seconds per frame)") from None
    if not frame_time > 0 or not np.isfinite(frame_time):
        raise BVHError(path, i_ft + 1, f"Frame Time: {v!r} must be a positive number of seconds")
    lo, hi = FRAME_TIME_RANGE_S
    if not lo <= frame_time <= hi:
        raise BVHError(path, i_ft + 1, f"Frame Time: {v!r} is out of range; expected {lo:g} to {hi:g} "
                                       f"seconds per frame ({1 / hi:g} to {1 / lo:g} fps)")

    nchan = sum(len(j.channels) for j in joints)
    data_lines: list[tuple[int, list[str]]] = []
    for m in range(i_ft + 1, n):
        toks = lines[m].split()
        if not toks:
            continue
        if len(data_lines) == num_frames:
            raise BVHError(path, m + 1, f"more frame lines than 'Frames: {num_frames}' (line {i_frames + 1}) "
                                        "declares")
        if len(toks) != nchan:
            raise BVHError(path, m + 1, f"frame {len(data_lines) + 1} has {len(toks)} values; expected {nchan} "
                                        f"(one per channel of the hierarchy)")
        data_lines.append((m + 1, toks))
    if len(data_lines) < num_frames:
        raise BVHError(path, n, f"truncated MOTION section: 'Frames: {num_frames}' (line {i_frames + 1}) but "
                                f"only {len(data_lines)} frame lines found")
    flat = [t for _, toks in data_lines for t in toks]
    try:
        motion = np.array(flat, dtype=float).reshape(num_frames, nchan)
    except ValueError:
        for ln, toks in data_lines:
            for c, t in enumerate(toks):
                try:
                    float(t)
                except ValueError:
                    raise BVHError(path, ln, f"non-numeric value {t!r} in column {c + 1}; expected a number") from None
        raise
    if not np.all(np.isfinite(motion)):
        r, c = np.argwhere(~np.isfinite(motion))[0]
        raise BVHError(path, data_lines[r][0], f"value {data_lines[r][1][c]!r} in column {c + 1} is not finite")
    if motion.size:
        chans = [(j.name, ch) for j in joints for ch in j.channels]
        limit = np.array([MAX_ANGLE_DEG if ch.endswith("rotation") else MAX_LENGTH for _, ch in chans])
        over = np.abs(motion) >= limit[None, :]
        if over.any():
            r, c = np.argwhere(over)[0]
            jn, ch = chans[c]
            what = f"|angle| < {MAX_ANGLE_DEG:g} degrees" if ch.endswith("rotation") else \
                f"|x| < {MAX_LENGTH:g} (file units)"
            raise BVHError(path, data_lines[r][0], f"value {data_lines[r][1][c]!r} in column {c + 1} "
                                                   f"({jn} {ch}) is out of range; expected {what}")
    bvh = Bvh(joints=joints, frame_time_s=frame_time, motion=motion, path=path)
    bvh.lines = {"Frames": i_frames + 1, "Frame Time": i_ft + 1, "MOTION": motion_line + 1}
    return bvh


def read_bvh(path: str | os.PathLike) -> Bvh:
    """Read a BVH file. Raises BVHError on malformed input, FileNotFoundError if missing."""
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8-sig", errors="strict") as fh:
            text = fh.read()
    except UnicodeDecodeError as e:
        raise BVHError(path, None, f"not a text file ({e.reason} at byte {e.start}); expected BVH text") from None
    return parse_bvh(text, path)
