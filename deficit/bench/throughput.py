"""Sweep throughput: episodes per minute and simulated s per wall s per worker, 1 vs 2 workers.

    python -m deficit.bench.throughput [--motion balance] [--episodes 8] [--duration 3] [--repeat 3] [--json]

Each worker count runs the same episodes (level 1.0, seeds 0..N-1, so every episode has the
same length and the workers stay balanced) into a fresh temporary directory. Throughput is
measured from the moment every worker has imported the simulation (the start-up cost is
reported apart: it is paid once per sweep, not per episode); "steady" throughput also leaves
out each worker's first episode. On a shared machine read `worker_cpu_share`: Linux shares CPU
between sessions (autogroups), so extra workers only help when cores are free.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Sequence


def _one_run(plan, n: int, episode_fn, character) -> dict[str, Any]:
    from deficit.experiments.sweep import run_sweep

    with tempfile.TemporaryDirectory(prefix=f"deficit-bench-{n}w-") as tmp:
        cpu0 = _children_cpu_s()
        t0 = time.perf_counter()
        stamps: list[float] = []
        episode_cpu: list[float] = []

        def on_progress(done, total, row):
            if row is not None:
                stamps.append(time.perf_counter())
                episode_cpu.append(float(row.get("_cpu_time_s", float("nan"))))

        s = run_sweep(plan, Path(tmp) / "r", workers=n, episode_fn=episode_fn, character=character,
                      progress=on_progress)
        wall = time.perf_counter() - t0
        cpu = _children_cpu_s() - cpu0  # the workers' CPU time (they are joined by now)
    if s.failed:
        raise RuntimeError(f"bench episodes failed: {s.errors[:3]}")
    run = s.run_wall_s
    # steady state: after each worker's first episode (imports, JIT caches, first policy load)
    steady = 60.0 * (len(stamps) - n) / (stamps[-1] - stamps[n - 1]) if len(stamps) > n else None
    return {
        "episodes_per_min": round(60.0 * s.ran / run, 3),
        "steady_episodes_per_min": round(steady, 3) if steady else None,
        "sim_s_per_wall_s": round(s.sim_time_s / run, 3),
        "sim_s_per_wall_s_per_worker": round(s.sim_time_s / run / n, 3),
        "wall_s": round(wall, 3),
        "startup_s": round(wall - run, 3),
        "run_wall_s": round(run, 3),
        "sim_time_s": round(s.sim_time_s, 3),
        # CPU the workers got per wall second each: ~1.0 on idle cores; below that the machine
        # is shared (Linux autogroups share CPU between sessions, not processes)
        "worker_cpu_share": round(cpu / wall / n, 3),
        "worker_cpu_s": round(cpu, 3),
        # CPU s inside an episode (start-up excluded); the median leaves out each worker's
        # first episode (lazy imports, JIT cache loads)
        "episode_cpu_s_median": round(statistics.median(episode_cpu), 3),
        "load_avg_1min": _loadavg()[0] if _loadavg() else None,
    }


def bench_sweep(
    motion: str = "balance",
    group: str | None = None,
    episodes: int = 8,
    duration_s: float | None = 3.0,
    workers: Sequence[int] = (1, 2),
    *,
    repeat: int = 1,
    episode_fn: str | Callable | None = None,
    character=None,
) -> dict[str, Any]:
    """Run the same `episodes` episodes with each worker count, `repeat` times interleaved
    (1, 2, 1, 2, ...); reports the best run of each count (the least disturbed by other work).

    Returns {"motion", "episodes", "duration_s", "cpu_count", "workers": {n: best run},
    "runs": {n: [every run]}, "speedup": best episodes/min of max n / of min n,
    "speedup_at_full_cpu_share": n_hi/n_lo x the ratio of an episode's CPU cost}. A run has
    episodes_per_min, steady_episodes_per_min, sim_s_per_wall_s(_per_worker), startup_s,
    worker_cpu_share, episode_cpu_s_median, ..."""
    from deficit.experiments.config import apply_overrides
    from deficit.experiments.plan import expand, load_character

    if character is None:
        character = load_character("humanoid")
    if group is None:
        group = "gluteus_medius" if "gluteus_medius" in character.groups else sorted(character.groups)[0]
    exp = apply_overrides(None, motions=[motion], groups=[group], levels=[1.0], seeds=episodes, duration_s=duration_s)
    plan = expand(exp, character)
    out: dict[str, Any] = {
        "motion": motion,
        "group": group,
        "episodes": episodes,
        "duration_s": duration_s,
        "repeat": repeat,
        "cpu_count": os.cpu_count(),
        "load_avg_before": _loadavg(),
        "workers": {},
        "runs": {n: [] for n in workers},
    }
    for _ in range(max(1, repeat)):
        for n in workers:
            out["runs"][n].append(_one_run(plan, n, episode_fn, character))
    for n in workers:
        out["workers"][n] = max(out["runs"][n], key=lambda r: r["episodes_per_min"])
    lo, hi = min(workers), max(workers)
    w_lo, w_hi = out["workers"][lo], out["workers"][hi]
    out["speedup"] = round(w_hi["episodes_per_min"] / w_lo["episodes_per_min"], 3)
    if w_lo["steady_episodes_per_min"] and w_hi["steady_episodes_per_min"]:
        out["steady_speedup"] = round(w_hi["steady_episodes_per_min"] / w_lo["steady_episodes_per_min"], 3)
    cpu_lo = min(r["episode_cpu_s_median"] for r in out["runs"][lo])
    cpu_hi = min(r["episode_cpu_s_median"] for r in out["runs"][hi])
    # projected speedup if every worker had a core of its own: cache/memory contention between
    # the workers shows up as a higher CPU cost per episode
    out["speedup_at_full_cpu_share"] = round(hi / lo * cpu_lo / cpu_hi, 3)
    out["load_avg_after"] = _loadavg()
    return out


def _children_cpu_s() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _loadavg():
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deficit.bench.throughput", description=__doc__.split("\n\n")[0])
    ap.add_argument("--motion", default="balance")
    ap.add_argument("--group", default=None)
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--duration", type=float, default=3.0, help="simulated s per episode")
    ap.add_argument("--workers", default="1,2", help="worker counts to compare, e.g. 1,2")
    ap.add_argument("--repeat", type=int, default=1, help="interleaved repetitions; the best of each is reported")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    res = bench_sweep(args.motion, args.group, args.episodes, args.duration,
                      [int(w) for w in args.workers.split(",")], repeat=args.repeat)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    print(f"sweep bench: {res['episodes']} x {res['motion']} episodes of {res['duration_s']} s, "
          f"{res['cpu_count']} cpus, load {res['load_avg_before']}, best of {res['repeat']}")
    print(f"{'workers':>7} {'episodes/min':>13} {'sim s/wall s/worker':>20} {'start-up s':>11} {'cpu share':>10}")
    for n, r in res["workers"].items():
        print(f"{n:>7} {r['episodes_per_min']:>13.2f} {r['sim_s_per_wall_s_per_worker']:>20.2f} "
              f"{r['startup_s']:>11.2f} {r['worker_cpu_share']:>10.2f}")
    print(f"steady state (after each worker's first episode): "
          + ", ".join(f"{n} workers {r['steady_episodes_per_min']} episodes/min" for n, r in res["workers"].items())
          + f"; speedup {res.get('steady_speedup')}")
    print(f"speedup {max(res['workers'])} vs {min(res['workers'])} workers: {res['speedup']:.2f}x "
          f"(with a full core per worker: {res.get('speedup_at_full_cpu_share', float('nan')):.2f}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
