"""`deficit run`, `deficit policy info`, `deficit train`, `deficit bench baseline`."""
from __future__ import annotations

import json
import math

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from ..control.registry import coordinator_kinds, layer_kinds, or_list
from . import _common as C
from ._common import fail

console = Console(emoji=False, highlight=False)


def parse_strength(items: list[str], character) -> dict[str, float]:
    """NAME=LEVEL items (NAME: group, muscle, base name or 'all'; optional side suffix NAME@left)."""
    out: dict[str, float] = {}
    for it in items or []:
        if "=" not in it:
            raise ValueError(f"--strength {it!r}: expected NAME=LEVEL, e.g. gluteus_medius=0.6")
        name, lvl = it.split("=", 1)
        side = "both"
        if "@" in name:
            name, side = name.split("@", 1)
        try:
            level = float(lvl)
        except ValueError:
            raise ValueError(f"--strength {it!r}: level {lvl!r} is not a number") from None
        if not 0.0 <= level <= 1.0 or math.isnan(level):
            raise ValueError(f"--strength {it!r}: level {level} is outside [0, 1]")
        for m in character.resolve(name, side):
            out[m] = min(out.get(m, 1.0), level)
    return out


def run(
    motion: str = typer.Option(..., "--motion", "-m", help="walk | balance | jumping_jack | FILE.bvh"),
    policy: str = typer.Option(None, "--policy", help="Policy checkpoint (default: the motion's built-in policy)."),
    strength: list[str] = typer.Option(None, "--strength", "-s",
                                       help="NAME=LEVEL (group, muscle or 'all'; NAME@left/right for one side); repeatable."),
    seed: int = typer.Option(0, "--seed", help="Random seed (an integer >= 0)."),
    duration: float = typer.Option(None, "--duration",
                                   help="Simulated seconds, > 0 (default: walk 20 s, others clip + 1 s)."),
    model: str = typer.Option("humanoid", "--model"),
    coordinator: str = typer.Option(None, "--coordinator", help=f"{' | '.join(coordinator_kinds())} (default: the policy's)."),
    layer: str = typer.Option(None, "--layer", help=f"Trajectory layer without --policy: {' | '.join(layer_kinds())} "
                                                    "(default: the motion's)."),
    render: str = typer.Option(None, "--render", help="Also write an animated GIF of the episode (FILE.gif)."),
    json_out: bool = typer.Option(False, "--json", help="Print JSON."),
):
    """Run one episode and print its outcome.

    Example: deficit run --motion walk --strength gluteus_medius=0.6 --seed 1 --json
    """
    from deficit.sim.episode import RECORD_HZ

    C.integer(seed, "--seed", low=0)
    for flag, kind, kinds in (("--coordinator", coordinator, coordinator_kinds()), ("--layer", layer, layer_kinds())):
        if kind is not None and kind not in kinds:  # the registry's controllers (deficit.control.registry)
            fail(f"{flag} {kind!r}: expected {or_list(kinds)}")
    duration = C.duration(duration, frame_hz=RECORD_HZ)
    if render:  # refused before the episode is simulated
        C.output_file(render, "--render", suffixes=(".gif",), what="GIF file")

    from ..model import load_character
    from deficit.sim.records import EpisodeConfig
    from deficit.sim.episode import run_episode

    try:
        ch = load_character(model)
        st = parse_strength(strength, ch)
        opts = {"coordinator": coordinator} if coordinator else {}
        if layer:
            opts["layer"] = layer
        cfg = EpisodeConfig(motion=motion, model=model, policy=policy, strength=st, seed=seed, duration_s=duration,
                            target=",".join(s.split("=")[0] for s in (strength or [])), options=opts)
        res = run_episode(cfg, traces=True)
    except (KeyError, ValueError, FileNotFoundError, NotImplementedError) as e:
        fail(str(e).strip('"'))
    if render:
        from ..report.render.gif import RenderError, render_episode_gif

        try:
            out = render_episode_gif(cfg, render)
        except RenderError as e:
            fail(f"--render {render}: {e}")
        except OSError as e:
            fail(f"--render {render}: {C.os_error_message(e)}")
        if not json_out:
            C.say(f"wrote {out}")
    d = {
        "motion": motion, "seed": seed, "survived_frames": res.survived_frames, "clip_frames": res.clip_frames,
        "success": res.success, "survived": res.survived, "achieved": res.achieved, "fall_reason": res.fall_reason,
        "fall_time_s": None if math.isnan(res.fall_time_s) else res.fall_time_s,
        "tracking_error_rad": res.tracking_error_rad, "ee_deviation_m": res.ee_deviation_m,
        "pelvis_deviation_m": res.pelvis_deviation_m, "effort": res.effort, "torque_shortfall": res.torque_shortfall,
        "wall_time_s": res.wall_time_s, "sim_time_s": res.sim_time_s, "strength": st,
        "group_activation": res.group_activation,
        "flights": getattr(res, "flights", 0), "reference_flights": getattr(res, "reference_flights", 0),
    }
    if json_out:
        print(json.dumps(d, indent=1, default=float))
        return
    console.print(f"[bold]{escape(motion)}[/bold] seed {seed}: survived {res.survived_frames}/{res.clip_frames} frames, "
                  f"success={res.success} (survived={res.survived}, achieved={res.achieved})"
                  + (f", {escape(res.fall_reason)} at {res.fall_time_s:.2f} s" if res.fall_reason else ""))
    console.print(f"tracking error {res.tracking_error_rad:.3f} rad, torque shortfall {res.torque_shortfall:.3f}, "
                  f"effort {res.effort:.2f}, {res.sim_time_s / res.wall_time_s:.2f}x real time")
    t = Table("group", "mean activation", "peak activation")
    for g, v in sorted(res.group_activation.items()):
        t.add_row(escape(g), f"{v['mean']:.3f}", f"{v['peak']:.3f}")
    console.print(t)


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


def train(
    motion: str = typer.Option(..., "--motion", "-m", help="walk | balance | jumping_jack | FILE.bvh"),
    out: str = typer.Option(None, "--out", "-o", help="Checkpoint to write (default: policies/<motion>.pt)."),
    seconds: float = typer.Option(8.0, "--seconds", help="Seconds of rollouts per seed for the training states (> 0)."),
    seeds: int = typer.Option(2, "--seeds", help="Rollout seeds 0..N-1 (N >= 1)."),
    epochs: int = typer.Option(300, "--epochs", help="Training epochs (>= 1)."),
    batch: int = typer.Option(64, "--batch", help="Minibatch size (>= 1)."),
    seed: int = typer.Option(0, "--seed", help="Training seed (an integer >= 0)."),
    model: str = typer.Option("humanoid", "--model", help="Character: humanoid or mass:PATH."),
    json_out: bool = typer.Option(False, "--json"),
):
    """Train what the motion needs (the muscle-coordination network) on CPU and write a checkpoint.

    Example: deficit train --motion balance --out balance.pt
    """
    from pathlib import Path

    from rich.progress import Progress

    from ..control.policy import default_policy, motion_source, save_policy
    from ..control.train import collect_states, realization_error, train_network
    from ..model import load_character

    from deficit.sim.episode import RECORD_HZ

    seconds = C.duration(seconds, "--seconds", frame_hz=RECORD_HZ)
    C.integer(seeds, "--seeds", low=1)
    C.integer(epochs, "--epochs", low=1)
    C.integer(batch, "--batch", low=1)
    C.integer(seed, "--seed", low=0)
    if out:  # refused before the rollouts and the training
        C.output_file(out, "--out", what="checkpoint file")
    try:
        ch = load_character(model)
        mid, _ = motion_source(motion, ch)
        pol = default_policy(motion, ch)
    except (FileNotFoundError, ValueError, KeyError) as e:
        fail(str(e))
    dest = Path(out or f"policies/{mid}.pt")
    if not out:
        C.output_file(dest, "--out", what="checkpoint file")
    with Progress(console=console, transient=True) as prog:
        t1 = prog.add_task("rollouts", total=int(seconds * seeds) + 1)
        data = collect_states(pol.layer, ch, seconds, list(range(seeds)), progress=lambda: prog.advance(t1))
        t2 = prog.add_task("training", total=epochs)
        net, info = train_network(ch, data, epochs=epochs, batch=batch, seed=seed,
                                  progress=lambda e, l: prog.advance(t2))
    err_net = realization_error(net, ch, data)
    info["realization_error_network"] = err_net
    # static optimization stays the default coordinator; the trained network is the alternate
    try:
        save_policy(dest, pol, ch, training=info, alternates={"network": net})
    except OSError as e:
        fail(f"--out {dest}: {C.os_error_message(e)}")
    d = {"checkpoint": str(dest), "motion": mid, "samples": info["samples"], "train_time_s": info["train_time_s"],
         "final_loss": info["loss_history"][-1], "realization_error_network": err_net}
    if json_out:
        print(json.dumps(d, indent=1))
    else:
        console.print(d)


bench_app = typer.Typer(help="Benchmarks.", no_args_is_help=True)


@bench_app.command("baseline")
def bench_baseline(seeds: int = typer.Option(10, "--seeds", help="Seeds 0..N-1 per motion (N >= 1)."),
                   motions: list[str] = typer.Option(["walk", "balance", "jumping_jack"], "--motion"),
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
