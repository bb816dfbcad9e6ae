"""`deficit sweep`: a thin typer wrapper around deficit.experiments.sweep.run_sweep.

Mounted by the app as `app.command("sweep")(sweep)`. The hidden options --episode-fn and
--character (MODULE:NAME) swap in another episode function / character factory: tests use them
to drive a real subprocess sweep with a fast fake.
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer


def _fmt_level(x) -> str:
    from deficit.experiments.tolerance import level_percent

    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else level_percent(x)


def _summary_title(summary) -> str:
    retried = f", {summary.retried} of them retried after an error" if summary.retried else ""
    rejected = f", {len(summary.rejected)} set aside as invalid and rerun" if summary.rejected else ""
    state = "complete" if summary.complete else (
        f"INCOMPLETE: {summary.errored} episode(s) ended in an error, rerun to retry them" if summary.errored
        else "incomplete")
    cap = getattr(summary, "capacity", None)
    if getattr(summary, "criterion", "both") == "capacity" and cap is not None:
        return (f"{summary.out_dir}  (capacity of {cap['jobs']} experiment(s): {cap['reused']} reused, {cap['ran']} "
                f"computed in {cap['healthy_wall_s'] + cap['solve_wall_s']:.1f} s; {state})")
    capacity = (f"; capacity of {cap['jobs']} experiment(s): {cap['reused']} reused, {cap['ran']} computed"
                if cap is not None else "")
    n_shared = getattr(summary, "shared", 0)
    shared = f", {n_shared} shared (simulated once with an identical episode)" if n_shared else ""
    return (f"{summary.out_dir}  ({summary.total} episodes: {summary.skipped} reused, {summary.ran} run{retried}"
            f"{shared}{rejected}, {summary.failed} failed to run or diverged{capacity}; {state})")


def _summary_table(summary):
    from rich.table import Table
    from rich.text import Text

    tol = summary.tolerance
    survival = getattr(summary, "criterion", "both") in ("survival", "both")
    capacity = "tolerated_level_capacity" in tol.columns
    levels = [c[len("frames_"):] for c in tol.columns if c.startswith("frames_")]
    rule = str(tol["rule"].iloc[0]) if "rule" in tol.columns and len(tol) else ""
    title = _summary_title(summary)
    if survival and rule:
        title += f"\nsurvival: tolerated when success {rule.replace('rate', 'rate ')}"
    if capacity and len(tol):
        rt = tol["reserve_tolerance"].dropna()
        if len(rt):
            title += (f"\ncapacity: reproducible when the worst action's reserve RMS <= {float(rt.iloc[0]):.0%} of its "
                      "healthy peak moment (cells: reserve RMS)")
    table = Table(title=Text(title))  # Text: paths and names shown verbatim, never markup
    cols = ["motion", "target", "side"]
    if survival:
        cols += ["tolerated", "first failing"]
    if capacity:
        cols += ["capacity\ntolerated", "capacity\nfirst failing", "worst action"]
    for col in cols:
        table.add_column(col)
    for lab in levels:
        head = _fmt_level(float(lab)) + ("\nsucc (frames)" if survival else "") + ("\nreserve" if capacity else "")
        table.add_column(head, justify="right")
    for _, r in tol.iterrows():
        cells = [Path(str(r["motion"])).name, str(r["target"]), str(r["side"])]
        if survival:
            cells += [_fmt_level(r["tolerated_level"]), _fmt_level(r["first_failing_level"])]
            if "monotone" in tol.columns and not bool(r["monotone"]):
                cells[3] += " (non-monotone)"
            if "errors" in tol.columns and int(r.get("errors", 0) or 0):
                cells[3] += f" (incomplete: {int(r['errors'])} error)"
        if capacity:
            cap_cells = [_fmt_level(r["tolerated_level_capacity"]), _fmt_level(r["first_failing_level_capacity"]),
                         str(r.get("worst_action_capacity") or "")]
            if r.get("complete_capacity") is False or (isinstance(r.get("complete_capacity"), float)
                                                       and math.isnan(r.get("complete_capacity"))):
                cap_cells[0] += " (incomplete)"
            if "monotone_capacity" in tol.columns and r.get("monotone_capacity") is False:
                cap_cells[0] += " (non-monotone)"
            cells += cap_cells
        for lab in levels:
            parts = []
            if survival:
                s, f = r[f"success_{lab}"], r[f"frames_{lab}"]
                if not (isinstance(s, float) and math.isnan(s)):
                    fr = "-" if math.isnan(f) else f"{f:.0f}"
                    parts.append(f"{int(s)}/{int(r['seeds'])} ({fr})")
            if capacity:
                v = r.get(f"reserve_rms_{lab}", math.nan)
                if isinstance(v, (int, float)) and not math.isnan(v):
                    parts.append(f"{100 * v:.1f}%")
            cells.append("\n".join(parts))
        table.add_row(*[Text(c) for c in cells])
    return table


def _fatigue_table(fat):
    """The times to failure per level (deficit.experiments.fatigue.fatigue_table's rows)."""
    from rich.table import Table
    from rich.text import Text

    from deficit.sim.fatigue import FATIGUE_THRESHOLD

    table = Table(title=Text(f"fatigue to failure: time to failure in s ('>' censored at the cap); the group whose "
                             f"force-weighted M_F first reached {FATIGUE_THRESHOLD:.0%}, and the most fatigued at the end"))
    has_ref = "ref_seeds" in fat and bool((fat["ref_seeds"] > 0).any())
    cols = ("motion", "target", "side", "level", "ttf s", "cens.", "first", "most (M_F)", "failure") + (
        ("no fatigue: ttf s", "fatigue decides") if has_ref else ())
    for col in cols:
        table.add_column(col, justify="right" if col in ("level", "ttf s", "cens.", "no fatigue: ttf s") else "left")
    for _, r in fat.iterrows():
        ttf = f"{r['ttf_mean_s']:.1f}" if r["seeds"] == 1 else f"{r['ttf_mean_s']:.1f} ({r['ttf_min_s']:.1f}-{r['ttf_max_s']:.1f})"
        if r["censored"] == r["seeds"]:
            ttf = f">{r['cap_s']:g}"
        first = f"{r['first_group']} at {r['first_s_mean']:.1f} s" if r["first_group"] else "-"
        most = f"{r['most_group']} ({r['most_mf_mean']:.2f})" if r["most_group"] else "-"
        level = _fmt_level(r["level"]) + ("" if bool(r["monotone"]) else " (non-monotone)")
        cells = [Path(str(r["motion"])).name, str(r["target"]), str(r["side"]), level, ttf,
                 f"{int(r['censored'])}/{int(r['seeds'])}", first, most, str(r["fall_reasons"])]
        if has_ref:
            if int(r["ref_seeds"]) == 0:
                cells += ["-", "-"]
            else:
                rt = f">{r['cap_s']:g}" if r["ref_censored"] == r["ref_seeds"] else f"{r['ref_ttf_mean_s']:.1f}"
                d = r["fatigue_decides"]
                verdict = "-" if d is None or d != d else ("yes" if d else "no")
                cells += [rt, f"{verdict} ({int(r['decides_seeds'])}/{int(r['paired_seeds'])})"]
        table.add_row(*[Text(c) for c in cells])
    return table


def _warn(msg: str) -> None:
    from ._common import warn  # verbatim: no rich markup in paths or messages

    warn(msg)


def cap_workers(workers: int) -> tuple[int, str | None]:
    """(workers, warning) with workers capped to the cores this process may run on: one
    episode is single-threaded, so more local workers than cores only share them."""
    import os

    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    if workers <= cores:
        return workers, None
    return cores, (f"--workers {workers}: this machine gives this process {cores} core(s); using {cores} workers "
                   "(more would only share the cores; the results do not depend on the number of workers)")


def _load_ref(ref: str):
    from deficit.experiments.executors import resolve_ref

    return resolve_ref(ref)


def sweep(
    motion: Annotated[Optional[list[str]], typer.Option("--motion", "-m", help="Built-in motion (walk, balance, jumping_jack) or a clip file; repeatable.")] = None,
    group: Annotated[Optional[list[str]], typer.Option("--group", "-g", help="Muscle group to weaken; repeatable, each swept on its own.")] = None,
    muscle: Annotated[Optional[list[str]], typer.Option("--muscle", help="Single muscle to weaken; repeatable.")] = None,
    together: Annotated[Optional[bool], typer.Option("--together/--separately", help="Weaken all named groups/muscles at once (label 'a+b').")] = None,
    side: Annotated[Optional[list[str]], typer.Option("--side", help="left, right or both (default both); repeatable.")] = None,
    levels: Annotated[Optional[str], typer.Option("--levels", help="Strength levels in [0, 1], e.g. '1,0.8,0.6,0.4,0.2' (the default).")] = None,
    seeds: Annotated[Optional[int], typer.Option("--seeds", min=1, help="Seeds per level: 0..N-1 (default 1).")] = None,
    workers: Annotated[int, typer.Option("--workers", "-j", min=1, help="Local worker processes; more than the cores this process may use are capped to that number (with a warning).")] = 1,
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="Results directory (default results/<motion>-<fingerprint>). Rerun to resume.")] = None,
    policy: Annotated[Optional[str], typer.Option("--policy", help="Policy checkpoint (default: the motion's packaged policy).")] = None,
    model: Annotated[Optional[str], typer.Option("--model", help="Character name (default humanoid).")] = None,
    config: Annotated[Optional[Path], typer.Option("--config", "-c", help="Experiment YAML; flags override it.")] = None,
    scheduler: Annotated[Optional[str], typer.Option("--scheduler", help="Dask scheduler address tcp://HOST:PORT instead of local workers.")] = None,
    duration: Annotated[Optional[float], typer.Option("--duration", help="Simulated seconds per episode (default: clip + hold).")] = None,
    tolerate_rate: Annotated[Optional[float], typer.Option("--tolerate-rate", help="A level is tolerated when at least this fraction of its seeds succeed, in (0, 1] (default 0.8; 1 = all seeds). Analysis only: changing it on a finished sweep reruns nothing.")] = None,
    refine: Annotated[Optional[float], typer.Option("--refine", help="After the grid, bisect between the last tolerated and the first failing level to this step (e.g. 0.05), per target and criterion (survival: more planned episodes, same sweep; capacity: more solved levels, exact); resumable.")] = None,
    criterion: Annotated[Optional[str], typer.Option("--criterion", help="survival (run the episodes), capacity (the reserve the weakened muscles need to produce the healthy motion; only the healthy episode is simulated) or both (default).")] = None,
    reserve_tolerance: Annotated[Optional[float], typer.Option("--reserve-tolerance", help="capacity: a level is reproducible when the worst action's reserve RMS is at most this fraction of its healthy peak joint moment (default 0.05). Analysis only.")] = None,
    capacity_contacts: Annotated[Optional[str], typer.Option("--capacity-contacts", help="capacity: 'redistribute' (default: the contact forces are variables too, within friction, the body's net external force and moment kept) or 'fixed' (the healthy episode's contact forces).")] = None,
    capacity_source: Annotated[Optional[str], typer.Option("--capacity-source", help="capacity: 'episode' (default: the healthy episode's muscle torques, i.e. the controller's) or 'clip' (the clip's own inverse dynamics with the muscles at human strength, calibration 1: `deficit motion capacity`; no controller in it).")] = None,
    fatigue: Annotated[Optional[bool], typer.Option("--fatigue/--no-fatigue", help="Fatigue to failure: 3CC-r fatigue on, every level run until its first failure (a fall or the tracking lost) or --fatigue-cap-s, looping a looping clip (others hold their last frame); records the time to failure (censored at the cap) and which group fatigued first / most (fatigue.csv). Survival criterion only; no --duration.")] = None,
    fatigue_cap_s: Annotated[Optional[float], typer.Option("--fatigue-cap-s", help="With --fatigue: simulated s after which an episode that has not failed is stopped and its time to failure censored (default 120).")] = None,
    fatigue_recruitment: Annotated[Optional[str], typer.Option("--fatigue-recruitment", help="With --fatigue: 'instant' (default: 3CC-r with L_D, L_R -> infinity, so only fatigue limits the muscles, as the episodes have no activation dynamics) or 'rate_limited' (MuscleVAE's L_D = L_R = 50/s, whose rate limit alone makes the stable-PD balance fall in 1 s and the walk in 0.2 s).")] = None,
    fatigue_reference: Annotated[Optional[bool], typer.Option("--fatigue-reference/--no-fatigue-reference", help="With --fatigue: also run every episode with fatigue off (same seed, stop rule and cap; default on), so fatigue.csv says whether fatigue or the controller ended it (fatigue_decides).")] = None,
    episode_timeout: Annotated[Optional[float], typer.Option("--episode-timeout", help="Wall s after which a local episode is recorded as error:Timeout (retried on resume).")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print a JSON summary on stdout (progress goes to stderr).")] = False,
    episode_fn: Annotated[Optional[str], typer.Option("--episode-fn", hidden=True)] = None,
    character_ref: Annotated[Optional[str], typer.Option("--character", hidden=True)] = None,
    healthy_fn: Annotated[Optional[str], typer.Option("--healthy-fn", hidden=True)] = None,
) -> None:
    """Sweep muscle strength levels over motions and record survival, tolerance and activations.

    Each --group/--muscle is swept on its own over the levels (or all at once with --together),
    on each --side, for --seeds seeds. Every finished episode is stored at once: kill the sweep
    and rerun the same command to run only the missing episodes.

    Exit codes: 0 complete; 2 bad input (nothing run); 3 incomplete: episodes ended in error:*
    (raised, worker died, timed out) and have no outcome; rerun the same command to retry them;
    130 interrupted.

    Example:

        deficit sweep --motion walk --group gluteus_medius --group plantar_flexors --seeds 3 --workers 2 --out results/walk_gm

        deficit sweep --config experiments/example.yaml --workers 2
    """
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from deficit.experiments.config import ExperimentError, apply_overrides, load_experiment, parse_levels
    from deficit.experiments.errors import SweepError
    from deficit.experiments.plan import expand, load_character
    from deficit.experiments.sweep import run_sweep

    err_console = Console(stderr=True)
    out_console = err_console if json_out else Console()

    def fail(msg: str, code: int = 2):
        from ._common import fail as _common_fail  # one home for CLI failure messages (markup-free)
        _common_fail(msg, code)

    try:
        lv = None
        if levels is not None:
            try:
                lv = parse_levels(levels)
            except ValueError as e:
                fail(f"--levels: {e}")
        exp = load_experiment(config) if config is not None else None
        exp = apply_overrides(exp, motions=motion, groups=group, muscles=muscle, together=together, side=side,
                              levels=lv, seeds=seeds, policy=policy, model=model, duration_s=duration,
                              tolerate_rate=tolerate_rate, refine=refine, criterion=criterion,
                              reserve_tolerance=reserve_tolerance, capacity_contacts=capacity_contacts,
                              capacity_source=capacity_source, fatigue=fatigue, fatigue_cap_s=fatigue_cap_s,
                              fatigue_recruitment=fatigue_recruitment, fatigue_reference=fatigue_reference)
        character = _load_ref(character_ref)() if character_ref else load_character(exp.model)
        plan = expand(exp, character)
        if out is None:
            stem = exp.name or "-".join(Path(m.motion).stem for m in exp.motions)
            out = Path("results") / f"{stem}-{plan.fingerprint[:8]}"
    except (ExperimentError, SweepError, KeyError, FileNotFoundError, NotImplementedError, ValueError) as e:
        fail(str(e) if not isinstance(e, KeyError) or isinstance(e, SweepError) else str(e.args[0]))
    if scheduler is None:
        workers, capped = cap_workers(workers)
        if capped:
            _warn(capped)

    progress = Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("episodes"),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
        console=err_console,
    )
    task = progress.add_task("sweep", total=len(plan.configs))
    state = {"first": None}

    def on_progress(done: int, total: int, row) -> None:
        if exp.criterion == "capacity":  # no episode runs: no episode progress bar
            return
        if row is None:  # start: already-finished episodes do not count toward the ETA
            progress.start()  # only now: the checks before the first episode print plain errors
            state["first"] = done
            progress.reset(task, total=total - done, completed=0)
            progress.update(task, description=f"sweep ({done} reused)" if done else "sweep")
            return
        progress.update(task, completed=done - state["first"])

    try:
        try:
            summary = run_sweep(plan, out, workers=workers, scheduler=scheduler, episode_fn=episode_fn,
                                character=character, progress=on_progress, episode_timeout_s=episode_timeout,
                                healthy_fn=healthy_fn)
        finally:
            progress.stop()
    except KeyboardInterrupt:
        err_console.print(f"interrupted: finished episodes are stored in {out}; rerun the same command to resume",
                          highlight=False, soft_wrap=True)
        raise typer.Exit(130)
    except (SweepError, FileNotFoundError) as e:
        fail(str(e))
    except OSError as e:  # a results directory that became unwritable during the run
        fail(f"{e.filename or out}: {e.strerror or e}; finished episodes are stored in {out}")

    if json_out:
        sys.stdout.write(json.dumps(summary.to_json(), indent=2, allow_nan=True) + "\n")
    out_console.print(_summary_table(summary))
    if summary.fatigue is not None and len(summary.fatigue):
        out_console.print(_fatigue_table(summary.fatigue))
    for w in summary.warnings:
        _warn(w)
    for eid, msg in summary.errors[:5]:
        _warn(f"episode {eid}: {msg}")
    if len(summary.errors) > 5:
        err_console.print(f"... and {len(summary.errors) - 5} more (see {out}/errors.json)")
    if not json_out:
        wrote = ("episodes.parquet, episodes.csv, " if summary.criterion != "capacity" else "") + "tolerance.csv, "
        wrote += ("capacity.csv, capacity/, " if summary.criterion != "survival" else "") + (
            "fatigue.csv, " if summary.fatigue is not None and len(summary.fatigue) else "") + (
            "traces/, " if summary.criterion != "capacity" else "") + "manifest.json"
        out_console.print(f"wrote {out}/{wrote}")
    if summary.errored:  # no outcome for them: the sweep is not done, whatever the summary table shows
        err_console.print(f"incomplete: {summary.errored} episodes errored; rerun the same command to retry them",
                          highlight=False, soft_wrap=True)
        raise typer.Exit(3)
    cap_errors = len((summary.capacity or {}).get("errors", []))
    if cap_errors:
        err_console.print(f"incomplete: the capacity criterion of {cap_errors} experiment(s) errored; rerun the same "
                          "command to retry them", highlight=False, soft_wrap=True)
        raise typer.Exit(3)
