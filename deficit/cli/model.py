"""`deficit model info|check`"""
from __future__ import annotations

import json

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from ._common import fail

app = typer.Typer(help="Inspect and check a character's muscle model.", no_args_is_help=True)
console = Console(emoji=False, highlight=False)

MODEL_HELP = "Character: 'humanoid' (built-in) or mass:PATH."


def _character(model: str):
    from ..model import load_character

    try:
        return load_character(model)
    except KeyError as e:
        fail(e.args[0] if e.args else e)
    except (NotImplementedError, FileNotFoundError, ValueError) as e:
        fail(e)


@app.command("info")
def info(model: str = typer.Option("humanoid", "--model", help=MODEL_HELP),
         json_out: bool = typer.Option(False, "--json", help="Print JSON instead of tables.")):
    """Bodies, DoFs, masses, muscles (groups, side, f0, anchors) and groups.

    Example: deficit model info --json | jq '.groups.gluteus_medius'
    """
    from deficit.model.inspect import model_info

    d = model_info(_character(model))
    if json_out:
        print(json.dumps(d, indent=1))
        return
    console.print(f"[bold]{escape(str(d['model']))}[/bold]: {d['mass_kg']} kg, {len(d['bodies'])} bodies, "
                  f"{len(d['dofs'])} actuated DoFs, {len(d['muscles'])} muscles (f0 x {d['f0_scale']:.3f})")
    t = Table("muscle", "side", "f0 (N)", "anchors", "groups")
    for m in d["muscles"]:
        t.add_row(escape(m["name"]), escape(m["side"]), f"{m['f0']:.1f}", str(m["anchors"]),
                  escape(", ".join(m["groups"])))
    console.print(t)
    g = Table("group", "muscles")
    for name, members in d["groups"].items():
        g.add_row(escape(name), str(len(members)))
    console.print(g)


@app.command("check")
def check(model: str = typer.Option("humanoid", "--model", help=MODEL_HELP),
          json_out: bool = typer.Option(False, "--json", help="Print JSON instead of tables.")):
    """Max muscle torque per DoF and direction at the rest pose (100%, and each group at 60%/20%),
    and each group's moment arms about its primary axis.

    Example: deficit model check --json > check.json
    """
    from deficit.model.inspect import model_check

    d = model_check(_character(model))
    if json_out:
        print(json.dumps(d, indent=1))
        return
    t = Table("DoF", "max + (N·m)", "max - (N·m)", title="Full strength, full activation, rest pose")
    for dof, v in d["full_strength"].items():
        t.add_row(escape(dof), f"{v['positive']:.1f}", f"{v['negative']:.1f}")
    console.print(t)
    g = Table("group", "primary DoF", "mean moment arm (cm)", "max torque at 60% / 20% (N·m)")
    for name, e in d["groups"].items():
        pa = e["primary_axis"]
        dof = pa["dof"]
        mm = pa.get("mean_moment_arm_m")
        sgn = "negative" if sum(pa["moment_arms_m"].values()) < 0 else "positive"
        l60 = e["levels"]["0.6"][dof][sgn]
        l20 = e["levels"]["0.2"][dof][sgn]
        g.add_row(escape(name), escape(dof), "" if mm is None else f"{100 * mm:.2f}", f"{l60:.1f} / {l20:.1f}")
    console.print(g)
