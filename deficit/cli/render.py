"""`deficit render`: an animated GIF of a stored episode (re-simulated), optionally beside another."""
from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.text import Text

console = Console(stderr=True)


def _fail(msg: str) -> None:
    console.print(Text.assemble(("error: ", "red"), msg), highlight=False, soft_wrap=True)
    raise typer.Exit(2)


def _warn(msg: str) -> None:
    console.print(Text.assemble(("warning: ", "yellow"), msg), highlight=False, soft_wrap=True)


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
    out: Path = typer.Option(Path("episode.gif"), "--out", "-o", help="GIF to write."),
    compare: str = typer.Option(None, "--compare", "-c",
                                help="A second episode id, drawn on the right (e.g. the failing level)."),
    fps: float = typer.Option(15.0, "--fps", help="Frames per second of the GIF (at most 30, the recording rate)."),
    max_seconds: float = typer.Option(None, "--max-seconds", help="Stop each episode after this many simulated s."),
    width: int = typer.Option(480, "--width", help="Width of one episode's panel, px."),
    height: int = typer.Option(360, "--height", help="Height, px."),
):
    """Re-simulate a stored episode and write an animated GIF: the character with its muscles drawn as
    polylines going from white to red, and thicker, with activation (MuscleVAE appendix C.3).

    Episodes are deterministic, so the GIF shows exactly the stored episode; the results directory is only read.

    Headless (PyBullet TinyRenderer). With --compare the GIF is twice as wide and lasts as long as the longer episode.

    Example: deficit render results/balance --episode 9665b6c0805e545e --compare 172832c9b50f8136 -o weak_vs_full.gif
    """
    from ..report.render import RenderError, render_episodes, resolve_episode

    try:
        first = resolve_episode(results_dir, episode)
        second = resolve_episode(results_dir, compare) if compare else None
    except RenderError as e:
        _fail(str(e))
    for st in (first, second):
        for w in (st.warnings if st else []):
            _warn(w)
    try:
        info = render_episodes(first.config, out, compare=second.config if second else None, fps=fps,
                               width=width, height=height, max_seconds=max_seconds)
    except RenderError as e:
        _fail(str(e))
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
    print(f"wrote {info.path} ({info.frames} frames, {info.size[0]}x{info.size[1]})")
