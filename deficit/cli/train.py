"""`deficit train`: fit a network coordinator (policy checkpoint) for a motion.
"""
from __future__ import annotations

import json

import typer
from rich.console import Console

from . import _common as C
from ._common import fail


console = Console(emoji=False, highlight=False)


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
