"""`deficit policy info`: what a policy checkpoint holds.
"""
from __future__ import annotations

import json

import typer
from rich.console import Console
from rich.markup import escape

from ._common import fail


console = Console(emoji=False, highlight=False)


policy_app = typer.Typer(help="Inspect policy checkpoints.", no_args_is_help=True)


@policy_app.command("info")
def policy_info(file: str = typer.Argument(..., help="Checkpoint (.pt) or a built-in motion name."),
                json_out: bool = typer.Option(False, "--json")):
    """Show a checkpoint's metadata: format, character and muscle-set hash, motion and clip hash, rates,
    layers, training settings, library versions.

    Example: deficit policy info walk --json
    """
    from ..control.policy import BUILTIN_MOTIONS, PolicyError, builtin_policy_path, read_checkpoint

    path = builtin_policy_path(file) if file in BUILTIN_MOTIONS else file
    try:
        ck = read_checkpoint(path)
    except (PolicyError, FileNotFoundError) as e:
        fail(str(e))
    except IsADirectoryError:
        fail(f"{path}: is a directory; expected a policy checkpoint (.pt)")
    meta = {k: v for k, v in ck.items() if k != "coordinator"}
    meta["coordinator"] = {k: v for k, v in ck["coordinator"].items() if k not in ("state_dict",)}
    meta["coordinator"]["config"] = {k: v for k, v in meta["coordinator"].get("config", {}).items() if k != "pairs"}
    meta["path"] = str(path)
    if json_out:
        print(json.dumps(meta, indent=1, default=str))
        return
    for k, v in meta.items():
        console.print(f"[bold]{escape(str(k))}[/bold]: {escape(str(v))}", soft_wrap=True)
