"""What every `deficit` command shares: one way to report a failure, and the checks of its arguments.

Text from files and from the command line (paths, names, exception messages) is printed verbatim:
never parsed as rich markup (`[bold]`) or emoji codes (`root:x:0`), never highlighted, never wrapped.
"""
from __future__ import annotations

import errno
import math
import os
import sys
from pathlib import Path
from typing import NoReturn

import typer
from rich.console import Console
from rich.text import Text

# markup/emoji/highlight off: only the Text styles below colour anything, user text is shown as is
err_console = Console(stderr=True, markup=False, emoji=False, highlight=False)
out_console = Console(markup=False, emoji=False, highlight=False)

MAX_DURATION_S = 86400.0  # a day of simulated time; beyond it a "duration" is a typo


def error(msg: object) -> None:
    """Print `error: MSG` to stderr, MSG verbatim."""
    err_console.print(Text.assemble(("error: ", "red"), str(msg)), soft_wrap=True)


def warn(msg: object) -> None:
    """Print `warning: MSG` to stderr, MSG verbatim."""
    err_console.print(Text.assemble(("warning: ", "yellow"), str(msg)), soft_wrap=True)


def fail(msg: object, code: int = 2) -> NoReturn:
    """Print `error: MSG` to stderr (MSG verbatim) and end the command with exit code `code`."""
    error(msg)
    raise typer.Exit(code)


def say(*parts: object) -> None:
    """Print to stdout, verbatim (no markup, emoji or highlighting)."""
    out_console.print(Text(" ".join(map(str, parts))), soft_wrap=True)


def os_error_message(e: OSError) -> str:
    """`PATH: reason` for an OSError (e.g. `/r/out.json: Permission denied`)."""
    reason = e.strerror or str(e)
    if e.filename is None:
        return reason
    where = str(e.filename) + (f" -> {e.filename2}" if e.filename2 is not None else "")
    return f"{where}: {reason}"


# ---------------------------------------------------------------------------------------------
# Numeric flags


def finite_number(value: float, flag: str, *, low: float | None = None, high: float | None = None,
                  low_open: bool = False, what: str = "number") -> float:
    """`value` if finite and within the bounds, else fail naming `flag` and the value."""
    v = float(value)
    ok = math.isfinite(v)
    if ok and low is not None:
        ok = v > low if low_open else v >= low
    if ok and high is not None:
        ok = v <= high
    if not ok:
        lo = "" if low is None else (f"> {low:g}" if low_open else f">= {low:g}")
        hi = "" if high is None else f"<= {high:g}"
        bounds = " and ".join(b for b in (lo, hi) if b)
        fail(f"{flag} {v:g}: expected a finite {what}" + (f" {bounds}" if bounds else ""))
    return v


def duration(value: float | None, flag: str = "--duration", *, frame_hz: float | None = None) -> float | None:
    """A simulated duration in seconds: None (the default) or finite, > 0 and at most a day; with
    `frame_hz`, at least one frame at that rate (a shorter episode has no frame to judge)."""
    if value is None:
        return None
    v = finite_number(value, flag, low=0.0, low_open=True, high=MAX_DURATION_S, what="number of seconds")
    if frame_hz is not None and v < 1.0 / frame_hz - 1e-9:
        fail(f"{flag} {v:g}: shorter than one recorded frame; expected at least 1/{frame_hz:g} s "
             f"= {1.0 / frame_hz:.4g} s")
    return v


def integer(value: int, flag: str, *, low: int = 0) -> int:
    """An integer flag that must be >= low (seeds >= 0, counts >= 1)."""
    if value < low:
        fail(f"{flag} {value}: expected an integer >= {low}")
    return int(value)


# ---------------------------------------------------------------------------------------------
# Output paths: refused before any work is done, with the path and what was expected


def _nearest_existing(p: Path) -> Path:
    anc = p
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    return anc


def output_file(path: str | os.PathLike, flag: str, *, suffixes: tuple[str, ...] = (),
                what: str = "file", hint: str = "") -> Path:
    """Check that `path` can be written as a file (its directories created where missing).

    Fails (exit 2) naming `flag` and the path when: it is an existing directory; one of its parent
    directories is a regular file; the directory it goes in is not writable; it exists and is not
    writable; it does not end in one of `suffixes` (when given; this also keeps a typo from
    overwriting results such as episodes.csv). `hint` is appended to the message. Nothing is
    created. (Run as root, permissions are not refused here; the write itself then decides.)"""
    p = Path(path)
    name = f"{flag} {p}" if flag else str(p)
    tail = f" ({hint})" if hint else ""

    def refuse(why: str) -> NoReturn:
        fail(f"{name}: {why}{tail}")

    if suffixes and p.suffix.lower() not in suffixes:
        refuse(f"expected a {what} ending in {' or '.join(suffixes)}")
    if p.is_dir():
        refuse(f"is a directory; expected a {what}")
    anc = _nearest_existing(p.parent)
    if not anc.is_dir():
        refuse(f"{anc} is a file, not a directory; expected a {what} in a directory")
    if p.exists():
        if not os.access(p, os.W_OK):
            refuse(f"the {what} exists and is not writable")
    elif not os.access(anc, os.W_OK | os.X_OK):
        refuse(f"directory {anc} is not writable")
    return p


def is_expected_error(e: BaseException) -> bool:
    """Errors that are the user's (a file, a value), shown as one line: OS errors about a path,
    undecodable text, and deficit's own error types. Anything else is a bug: its traceback stays."""
    if isinstance(e, (FileNotFoundError, FileExistsError, PermissionError, IsADirectoryError,
                      NotADirectoryError, UnicodeDecodeError)):
        return True
    if isinstance(e, OSError) and (e.filename is not None
                                   or e.errno in (errno.ENOSPC, errno.EROFS, errno.EDQUOT)):
        return True
    mod = type(e).__module__ or ""
    return (mod == "deficit" or mod.startswith("deficit.")) and isinstance(e, (ValueError, RuntimeError, KeyError))


def expected_error_message(e: BaseException) -> str:
    if isinstance(e, OSError):
        return os_error_message(e)
    if isinstance(e, UnicodeDecodeError):
        return f"cannot read text as {e.encoding}: {e.reason} at byte {e.start}"
    msg = str(e.args[0]) if isinstance(e, KeyError) and e.args else str(e)
    return msg or type(e).__name__


def run_guarded(app, args: list[str] | None = None, prog_name: str = "deficit") -> None:
    """Run a typer app as a console script: the expected errors of `is_expected_error` end the
    process with a one-line `error: ...` on stderr and exit code 2 instead of a traceback."""
    try:
        app(args=args, prog_name=prog_name)
    except Exception as e:  # noqa: BLE001 (re-raised unless expected)
        if not is_expected_error(e):
            raise
        error(expected_error_message(e))
        sys.exit(2)
