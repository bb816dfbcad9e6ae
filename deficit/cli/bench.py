"""`deficit bench baseline`: episodes of the built-in motions at full strength, several seeds.
"""
from __future__ import annotations

import json

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from ..motion.builtins import BUILTIN_NAMES
from . import _common as C


console = Console(emoji=False, highlight=False)


bench_app = typer.Typer(help="Benchmarks.", no_args_is_help=True)


@bench_app.command("baseline")
def bench_baseline(seeds: int = typer.Option(10, "--seeds", help="Seeds 0..N-1 per motion (N >= 1)."),
                   motions: list[str] = typer.Option(list(BUILTIN_NAMES), "--motion"),
                   json_out: bool = typer.Option(False, "--json")):
    """At 100% strength, each clip over N seeds: successes and mean tracking error (issue 4 acceptance).

    Example: deficit bench baseline --seeds 10 --json
    """
    from deficit.sim.records import EpisodeConfig
    from deficit.sim.episode import run_episode

    C.integer(seeds, "--seeds", low=1)
    out = {"motions": {}}
    for m in motions:
        succ, errs, rows = 0, [], []
        for s in range(seeds):
            r = run_episode(EpisodeConfig(motion=m, seed=s), traces=False)
            succ += int(r.success)
            errs.append(r.tracking_error_rad)
            rows.append({"seed": s, "success": r.success, "survived_frames": r.survived_frames,
                         "clip_frames": r.clip_frames, "fall_reason": r.fall_reason,
                         "realtime_factor": r.sim_time_s / r.wall_time_s})
            if not json_out:
                C.say(f"{m} seed {s}: success={r.success} frames {r.survived_frames}/{r.clip_frames} "
                      f"{r.fall_reason}")
        out["motions"][m] = {"successes": succ, "seeds": seeds,
                             "mean_tracking_error_rad": float(sum(errs) / len(errs)), "episodes": rows}
    if json_out:
        print(json.dumps(out, indent=1))
    else:
        t = Table("motion", "successes", "mean tracking error (rad)")
        for m, v in out["motions"].items():
            t.add_row(escape(m), f"{v['successes']}/{v['seeds']}", f"{v['mean_tracking_error_rad']:.3f}")
        console.print(t)
