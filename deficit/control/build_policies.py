"""Build the shipped policies: deficit/assets/policies/{walk,balance,jumping_jack}.pt

    python -m deficit.control.build_policies [--motion walk ...] [--seconds 8] [--epochs 300]

Each holds the motion's trajectory layer, the static-optimization coordinator (the default) and a
trained network coordinator (alternate, `--coordinator network`), with the training settings and
the network's measured realization error.
"""
from __future__ import annotations

import argparse
import json

from ..model import asset_path, load_character
from deficit.control.coordinators.static_optimization import StaticOptimization
from .policy import BUILTIN_MOTIONS, default_policy, save_policy
from .train import collect_states, realization_error, train_network


def build(motion: str, seconds: float = 8.0, seeds: int = 2, epochs: int = 300, batch: int = 64) -> dict:
    ch = load_character("humanoid")
    pol = default_policy(motion, ch)
    data = collect_states(pol.layer, ch, seconds, list(range(seeds)))
    net, info = train_network(ch, data, epochs=epochs, batch=batch)
    so = StaticOptimization(len(ch.spec.dof_names), len(ch.muscle_names))
    info["realization_error_network"] = realization_error(net, ch, data)
    info["realization_error_static_optimization"] = realization_error(so, ch, data)
    info["rollout_seconds_per_seed"] = seconds
    info["rollout_seeds"] = seeds
    dest = asset_path(f"policies/{motion}.pt")
    save_policy(dest, pol, ch, training=info, alternates={"network": net})
    return {"motion": motion, "path": str(dest), **{k: v for k, v in info.items() if k != "loss_history"}}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m deficit.control.build_policies")
    ap.add_argument("--motion", nargs="*", default=list(BUILTIN_MOTIONS))
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--epochs", type=int, default=300)
    a = ap.parse_args(argv)
    for m in a.motion:
        print(json.dumps(build(m, a.seconds, epochs=a.epochs)), flush=True)


if __name__ == "__main__":
    main()
