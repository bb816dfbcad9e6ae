"""`deficit render`: an animated GIF of a stored episode (re-simulated), optionally beside another."""
from __future__ import annotations

from pathlib import Path

import typer
from rich.text import Text

from . import _common as C
from ._common import err_console as console
from ._common import fail as _fail
from ._common import warn as _warn


MIN_WIDTH, MIN_HEIGHT = 64, 48  # as deficit.report.render.render_episodes


def _check_reproduced(stored, result) -> str | None:
    """A warning when the re-simulated episode does not reproduce the stored row."""
    if stored.row is None or result is None:
        return None
    try:
        want = int(stored.row["survived_frames"])
        ok = bool(stored.row["success"])
    except (KeyError, TypeError, ValueError):
        return None
    if want != result.survived_frames or ok != bool(result.success):
        return (f"episode {stored.config.episode_id()}: the re-simulation survived {result.survived_frames} frames "
                f"(success={result.success}), the stored row says {want} (success={ok}); the code or the model "
                "files changed since the sweep (see manifest.json)")
    return None


def render(
    results_dir: Path = typer.Argument(..., help="A sweep's results directory (deficit sweep --out)."),
    episode: str = typer.Option(..., "--episode", "-e",
                                help="Episode id (episode_id column of episodes.csv; a unique prefix is enough)."),
    out: Path = typer.Option(Path("episode.gif"), "--out", "-o",
                             help="GIF to write (FILE.gif; missing parent directories are created)."),
    compare: str = typer.Option(None, "--compare", "-c",
                                help="A second episode id, drawn on the right (e.g. the failing level)."),
    fps: float = typer.Option(15.0, "--fps", help="Frames per second of the GIF (> 0, at most 30, the recording rate)."),
    max_seconds: float = typer.Option(None, "--max-seconds", help="Stop each episode after this many simulated s (> 0)."),
    width: int = typer.Option(480, "--width", help=f"Width of one episode's panel, px (>= {MIN_WIDTH})."),
    height: int = typer.Option(360, "--height", help=f"Height, px (>= {MIN_HEIGHT})."),
):
    """Re-simulate a stored episode and write an animated GIF: the character with its muscles drawn as
    polylines going from white to red, and thicker, with activation (MuscleVAE appendix C.3).

    Episodes are deterministic, so the GIF shows exactly the stored episode; the results directory is only read.

    Headless (PyBullet TinyRenderer). With --compare the GIF is twice as wide and lasts as long as the longer episode.

    Example: deficit render results/balance --episode 9665b6c0805e545e --compare 172832c9b50f8136 -o weak_vs_full.gif
    """
    from ..report.render.gif import RECORD_HZ, RenderError, render_episodes
    from ..report.render.stored import resolve_episode

    # every argument is checked before anything is simulated
    C.finite_number(fps, "--fps", low=0.0, low_open=True, high=RECORD_HZ, what="frame rate")
    max_seconds = C.duration(max_seconds, "--max-seconds")
    C.integer(width, "--width", low=MIN_WIDTH)
    C.integer(height, "--height", low=MIN_HEIGHT)
    C.output_file(out, "--out", suffixes=(".gif",), what="GIF file")
    try:
        first = resolve_episode(results_dir, episode)
        second = resolve_episode(results_dir, compare) if compare else None
    except RenderError as e:
        _fail(str(e))
    except OSError as e:
        _fail(C.os_error_message(e))
    except (TypeError, KeyError, AttributeError, ValueError) as e:  # stored files of the wrong shape
        _fail(f"{results_dir}: malformed results ({type(e).__name__}: {e}); expected the plan.json, "
              "manifest.json and parts/ that deficit sweep writes")
    for st in (first, second):
        for w in (st.warnings if st else []):
            _warn(w)
    try:
        info = render_episodes(first.config, out, compare=second.config if second else None, fps=fps,
                               width=width, height=height, max_seconds=max_seconds)
    except RenderError as e:
        _fail(str(e))
    except OSError as e:
        _fail(f"--out {out}: {C.os_error_message(e)}")
    for st, res in zip([first, second], info.results):
        if st is not None:
            w = _check_reproduced(st, res)
            if w:
                _warn(w)
    for label, res in zip(info.labels, info.results):
        outcome = ("stopped (--max-seconds)" if res is None else
                   f"survived {res.survived_frames}/{res.clip_frames} frames, success={res.success}"
                   + (f" ({res.fall_reason})" if res.fall_reason else ""))
        console.print(Text(f"{label}: {outcome}"), highlight=False, soft_wrap=True)
    C.say(f"wrote {info.path} ({info.frames} frames, {info.size[0]}x{info.size[1]})")
