"""Micro-benchmark: cost of the muscle layer against the bare physics step (issue 2 §6), the median
µs per 240 Hz step of several runs."""
from __future__ import annotations

import statistics
import time

import numpy as np


def _standing_sim(character, muscles: bool):
    from deficit.engine import MuscleSim
    from deficit.skeleton.kinematics import rest_pose

    sim = MuscleSim(character)
    sim.reset([0, 0.889, 0], [0, 0, 0, 1], rest_pose(character.spec))
    return sim


def bench_muscle_step(repeats: int = 7, steps: int = 480) -> dict:
    """Median µs per 240 Hz step: bare stepSimulation vs. muscle layer + stepSimulation.

    Both runs start from the same standing pose and apply the same kind of load: the bare run
    applies zero torques through the same one-call API, the muscle run evaluates lengths, Hill
    forces and torques of every muscle at 10% activation every step.
    """
    from deficit.model import load_character

    ch = load_character("humanoid")
    bare, full = [], []
    for _ in range(repeats):
        sim = _standing_sim(ch, muscles=False)
        zero = np.zeros(sim.io.ndof)
        t = time.perf_counter()
        for _ in range(steps):
            sim.io.apply_torques(zero)
            sim.p.stepSimulation()
        bare.append((time.perf_counter() - t) / steps * 1e6)
        sim.close()
        sim = _standing_sim(ch, muscles=True)
        u = np.full(sim.muscles.M, 0.1)
        t = time.perf_counter()
        for _ in range(steps):
            sim.step(u)
        full.append((time.perf_counter() - t) / steps * 1e6)
        sim.close()
    b, f = statistics.median(bare), statistics.median(full)
    return {"muscles": len(ch.muscle_names), "bare_step_us": round(b, 1), "muscle_step_us": round(f, 1),
            "ratio": round(f / b, 2), "target_ratio": 2.0, "repeats": repeats, "steps": steps}
