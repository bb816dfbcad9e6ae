"""Sweeps: run every planned episode not yet stored, storing each as it ends.

    plan = expand(experiment, character)          # deficit.experiments.plan
    summary = run_sweep(experiment, "results/x", workers=2)

The flow: plan (expand) -> preflight -> results directory checked and locked (store) -> stored
episodes verified (checks) -> the rest run by an executor (local processes or Dask) -> each
result stored at once -> consolidated tables (tolerance: the one rule) -> SweepSummary.

Resuming: an episode is done when its part file (or its episodes.parquet row) exists, agrees
with plan.json and its trace has the sha256 recorded with it; a rerun of the same sweep runs only
the missing ones. Stored episodes that fail these checks are moved to rejected/ (never deleted)
and run again; episodes that ended in `error:*` (they raised, their worker died, they timed out)
have no outcome: they are run again too, and until then they count in no tolerance row (the row
is incomplete, the sweep not complete). A directory whose manifest has another fingerprint is
refused. No plotting here.
"""
from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from deficit import __version__
from deficit.experiments.checks import verified_rows
from deficit.experiments.config import Experiment
from deficit.experiments.errors import SweepError
from deficit.experiments.executors import DEFAULT_EPISODE_FN, LocalWorkers, episode_fn_ref, run_dask, run_local
from deficit.experiments.fatigue import fatigue_table, is_reference, split_reference, with_references
from deficit.experiments.fileio import atomic_write_json, read_json, remove_temp_files
from deficit.experiments.layout import MANIFEST, PARTS_DIR, PLAN, REJECTED_DIR, TRACES_DIR
from deficit.experiments.plan import SweepPlan, expand, load_character, preflight
from deficit.experiments.provenance import files_hashes, git_commit, utc_now
from deficit.experiments.sharing import EpisodeSharing
from deficit.experiments.store import (
    check_dir,
    check_output_dir,
    dir_lock,
    prepare_dir,
    record_error_history,
    store_result,
    write_tables,
)
from deficit.experiments.capacity import CRITERIA, DEFAULT_CRITERION, DEFAULT_RESERVE_TOLERANCE
from deficit.experiments.tolerance import (
    DEFAULT_TOLERATE_RATE, baseline_failures, is_error_reason, level_percent, refine_configs,
)
from deficit.sim.records import REASON_DIVERGED, REASON_ERROR_PREFIX

__all__ = ["DEFAULT_EPISODE_FN", "CONSOLIDATE_EVERY_S", "SweepSummary", "run_sweep"]

CONSOLIDATE_EVERY_S = 10.0  # s between consolidations while running (a report can read them)


@dataclass
class SweepSummary:
    out_dir: Path
    fingerprint: str
    total: int
    skipped: int  # already finished before this run
    ran: int  # episodes simulated in this run
    failed: int  # episodes recorded as 'diverged' or 'error:*' in this run
    interrupted: bool
    wall_s: float
    run_wall_s: float  # from all workers ready to the last result
    sim_time_s: float  # simulated s of the episodes run now
    episodes: Any = None  # DataFrame
    tolerance: Any = None  # DataFrame
    errors: list[tuple[str, str]] = field(default_factory=list)  # (episode_id, message)
    warnings: list[str] = field(default_factory=list)  # e.g. model files changed since the first run
    retried: int = 0  # episodes stored as error:* by an earlier run, run again now
    rejected: list[tuple[str, str]] = field(default_factory=list)  # (episode_id, reason) set aside
    errored: int = 0  # planned episodes whose stored result is error:* (no outcome) after this run
    complete: bool = False  # every planned episode has an outcome (none missing, none error:*)
    criterion: str = "both"  # survival | capacity | both: what this run measured
    capacity: dict[str, Any] | None = None  # run_capacity's info (jobs, ran, reused, errors, wall s)
    fatigue: Any = None  # DataFrame: fatigue_table of the episodes (times to failure), None without fatigue
    shared: int = 0  # episodes stored in this run from an identical episode's simulation (sharing)

    def to_json(self) -> dict[str, Any]:
        return {
            "out_dir": str(self.out_dir),
            "fingerprint": self.fingerprint,
            "complete": self.complete,
            "total": self.total,
            "skipped": self.skipped,
            "ran": self.ran,
            "shared": self.shared,
            "failed": self.failed,
            "retried": self.retried,
            "errored": self.errored,
            "rejected": [{"episode_id": e, "reason": r} for e, r in self.rejected],
            "interrupted": self.interrupted,
            "warnings": self.warnings,
            "wall_s": round(self.wall_s, 3),
            "run_wall_s": round(self.run_wall_s, 3),
            "sim_time_s": round(self.sim_time_s, 3),
            "criterion": self.criterion,
            "capacity": None if self.capacity is None else {
                **{k: v for k, v in self.capacity.items() if k != "errors"},
                "errors": [{"target": t, "error": e} for t, e in self.capacity.get("errors", [])]},
            "tolerance": json.loads(self.tolerance.to_json(orient="records")) if self.tolerance is not None else [],
            "fatigue": (json.loads(self.fatigue.to_json(orient="records"))
                        if self.fatigue is not None and len(self.fatigue) else None),
        }


ProgressFn = Callable[[int, int, "dict[str, Any] | None"], None]


def run_sweep(
    experiment: Experiment | SweepPlan,
    out_dir: str | os.PathLike,
    *,
    workers: int = 1,
    scheduler=None,
    episode_fn: str | Callable | None = None,
    character=None,
    traces: bool = True,
    progress: ProgressFn | None = None,
    episode_timeout_s: float | None = None,
    consolidate_every_s: float = CONSOLIDATE_EVERY_S,
    criterion: str | None = None,
    healthy_fn: str | Callable | None = None,
    episode_cache: str | os.PathLike | None = None,
    pool: LocalWorkers | None = None,
) -> SweepSummary:
    """Run every episode of `experiment` not yet stored in `out_dir`, storing each as it ends.

    workers     local worker processes (spawn); ignored with `scheduler`
    scheduler   Dask scheduler address 'tcp://HOST:PORT', a distributed.Client or a cluster
    episode_fn  'module:function' or a module-level function (config, *, traces) ->
                EpisodeResult; default deficit.sim.episode.run_episode
    progress    called as progress(done, total, row) after each stored episode (row None at start)
    criterion   'survival' (the episodes), 'capacity' (the reserves the weakened muscles need to
                produce the healthy motion: deficit.experiments.capacity; runs only the healthy
                episode), 'both'; default the experiment's `criterion` (default both)
    healthy_fn  'module:function' or a function (EpisodeConfig) -> capacity.HealthyMotion; default
                capacity.record_healthy (tests swap in a synthetic motion)
    episode_cache  a directory where finished results are kept by what they simulate, for later
                sweeps (`make reproduce-thesis` shares one among its experiments)
    pool        local worker processes to use and leave running (executors.LocalWorkers; the thesis
                keeps one for all its sweeps); default: the sweep starts its own once, for its grid
                and every refinement round, and stops them at the end

    Episodes that simulate the same thing (every target's 100 % episode of a seed) are simulated
    once and the result stored under each of their ids (deficit.experiments.sharing; with the
    simulation's episode function only).

    On resume, stored episodes are checked against the plan and their traces' sha256
    (`verified_rows`): the ones that fail are set aside in rejected/ and run again, as are
    episodes stored as error:* (their earlier tracebacks go to errors_history.json).

    Raises SweepError for a foreign or unwritable results directory, a bad option, clip or
    policy, UnknownNameError for bad names. KeyboardInterrupt is re-raised after the finished
    episodes are consolidated."""
    t_start = time.perf_counter()
    if episode_timeout_s is not None and not (isinstance(episode_timeout_s, (int, float))
                                              and math.isfinite(episode_timeout_s) and episode_timeout_s > 0):
        raise SweepError(f"--episode-timeout {episode_timeout_s!r}: expected a finite number of seconds > 0")
    if isinstance(experiment, SweepPlan):
        plan = experiment
    else:
        if character is None:
            character = load_character(experiment.model)
        plan = expand(experiment, character)
    out = Path(out_dir)
    rate = float(plan.experiment.get("tolerate_rate", DEFAULT_TOLERATE_RATE))
    reserve_tol = float(plan.experiment.get("reserve_tolerance", DEFAULT_RESERVE_TOLERANCE))
    cap_contacts = str(plan.experiment.get("capacity_contacts") or "redistribute")
    cap_source = str(plan.experiment.get("capacity_source") or "episode")
    criterion = criterion or plan.experiment.get("criterion") or DEFAULT_CRITERION
    if criterion not in CRITERIA:
        raise SweepError(f"--criterion {criterion!r}: expected one of {', '.join(CRITERIA)}")
    survival, capacity = criterion in ("survival", "both"), criterion in ("capacity", "both")
    fn_ref = episode_fn_ref(episode_fn)
    if capacity and healthy_fn is None and fn_ref != DEFAULT_EPISODE_FN:
        # the healthy motion is the real simulation's: with another episode function (a test's fake)
        # there is none to measure unless a healthy_fn comes with it
        if cap_source == "clip":
            pass  # the clip's inverse dynamics needs no episode: the capacity criterion runs as asked
        elif not survival:
            raise SweepError(f"--criterion capacity: the episode function {fn_ref} is not the simulation's, and no "
                             "healthy-motion function was given to go with it")
        else:
            capacity, criterion = False, "survival"
    refine = plan.experiment.get("refine") if survival else None
    cap_refine = plan.experiment.get("refine") if capacity else None  # both criteria bisect, each its own
    if workers < 1:
        raise SweepError(f"--workers must be >= 1, got {workers}")
    run_info = {
        "start_time": utc_now(),
        "end_time": None,
        **git_commit(),
        "deficit_version": __version__,
        "workers": workers if scheduler is None else None,
        "scheduler": None if scheduler is None else str(getattr(scheduler, "scheduler_address", scheduler)),
        "episode_fn": fn_ref,
        "criterion": criterion,
        "status": "running",
    }
    if fn_ref == DEFAULT_EPISODE_FN:
        preflight(plan, character)
    files = files_hashes(plan, character)
    sharing = EpisodeSharing(enabled=fn_ref == DEFAULT_EPISODE_FN, cache_dir=episode_cache, files=files)
    check_output_dir(out)
    check_dir(out, plan, files)  # before the lock file is created: a refused directory stays untouched
    with dir_lock(out):
        plan = with_stored_refinements(out, plan)  # levels an earlier --refine run added stay planned
        manifest = prepare_dir(out, plan, character, run_info, files)
        for d in (out / PARTS_DIR, out / TRACES_DIR):
            d.mkdir(exist_ok=True)
            remove_temp_files(d)
        remove_temp_files(out)
        ids = plan.episode_ids()
        done, rejected = verified_rows(out, plan.configs, traces_expected=traces, set_aside=True)
        retry = {i: r for i, r in done.items() if is_error_reason(r.get("fall_reason"))}
        if retry:
            record_error_history(out, retry)
        rows = dict(done)  # episode_id -> row: everything stored, kept for consolidation (errors until rerun)
        todo = [c for c, i in zip(plan.configs, ids) if i not in done or i in retry] if survival else []
        total = len(plan.configs)
        n_done = len(done) - len(retry)
        run_info["reused"], run_info["retried"], run_info["rejected"] = n_done, len(retry), len(rejected)
        if progress:
            progress(n_done, total, None)
        ran = failed = 0
        sim_time = 0.0
        errors: list[tuple[str, str]] = []
        t_ready = [time.perf_counter()]
        interrupted = False

        def mark_ready():
            t_ready[0] = time.perf_counter()

        last_consolidate = [time.monotonic()]
        streams: list = []

        def record(result, err, simulated: bool) -> None:
            nonlocal ran, n_done, failed, sim_time
            rec = store_result(out, result, err, plan.groups)
            rows[result.episode_id] = rec
            n_done += 1
            if simulated:
                ran += 1
                sim_time += float(result.sim_time_s or 0.0)
            reason = result.fall_reason
            if reason == REASON_DIVERGED or reason.startswith(REASON_ERROR_PREFIX):
                failed += 1
                errors.append((result.episode_id, f"{reason}: {err.strip().splitlines()[-1] if err else ''}"))
            if progress:
                progress(n_done, total, rec)
            if time.monotonic() - last_consolidate[0] > consolidate_every_s:
                write_tables(out, plan.configs, plan.groups, rows, tolerate_rate=rate,
                             reserve_tolerance=reserve_tol, capacity_contacts=cap_contacts,
                             capacity_source=cap_source)
                last_consolidate[0] = time.monotonic()

        def run_batch(batch) -> None:
            batch, ready = sharing.split(batch)  # one simulation per physics; cached results at once
            for _cfg, result, err in ready:
                record(result, err, simulated=False)
            if not batch:
                return
            if scheduler is not None:
                stream = run_dask(batch, fn_ref, scheduler, traces=traces, groups_full=plan.groups_full,
                                  on_ready=mark_ready)
            else:
                stream = run_local(batch, fn_ref, workers, traces=traces, groups_full=plan.groups_full,
                                   timeout_s=episode_timeout_s, on_ready=mark_ready, pool=workers_pool)
            streams.append(stream)
            try:
                for cfg, result, err in stream:
                    record(result, err, simulated=True)
                    for _twin, twin_result, twin_err in sharing.finished(cfg, result, err):
                        record(twin_result, twin_err, simulated=False)
            finally:
                stream.close()  # stops the workers now, not when the traceback is freed
                streams.remove(stream)

        cap_info = None
        # (a pool of another episode function's workers is not this sweep's: it starts its own)
        own_pool = scheduler is None and (pool is None or pool.fn_ref != fn_ref)
        workers_pool = LocalWorkers(fn_ref) if own_pool else pool
        try:
            run_batch(todo)
            while refine:  # bisection rounds: each adds the midpoints' episodes to the plan, then runs them
                _df, tol_now = write_tables(out, plan.configs, plan.groups, rows, tolerate_rate=rate,
                                            reserve_tolerance=reserve_tol, capacity_contacts=cap_contacts,
                                     capacity_source=cap_source)
                extra = refine_configs(tol_now, [c for c in plan.configs if not is_reference(c)], refine)
                if not extra:
                    break
                if plan.experiment.get("fatigue") and plan.experiment.get("fatigue_reference", True):
                    extra = with_references(extra)  # a bisected level gets its no-fatigue twins too
                plan.configs.extend(extra)
                write_plan(out, plan)
                new_ids = [c.episode_id() for c in extra]
                ids.extend(new_ids)
                total = len(plan.configs)
                batch = [c for c, i in zip(extra, new_ids) if i not in rows]
                if progress:
                    progress(n_done, total, None)
                run_batch(batch)
            if capacity:  # deterministic, no forward simulation but the healthy episode's: after the episodes
                from deficit.experiments.capacity import run_capacity
                from deficit.experiments.executors import resolve_ref

                hf = None if healthy_fn is None else resolve_ref(healthy_fn)
                cap_info = run_capacity(out, plan.configs, healthy_fn=hf, contacts=cap_contacts, refine=cap_refine,
                                        reserve_tolerance=reserve_tol, source=cap_source,
                                        sharing=sharing if hf is None else None)
                run_info["capacity"] = {k: v for k, v in cap_info.items() if k != "errors"} | {
                    "errors": len(cap_info["errors"])}
        except KeyboardInterrupt:
            interrupted = True
            raise
        finally:
            for stream in list(streams):
                stream.close()
            if own_pool:
                workers_pool.close()
            t_end = time.perf_counter()
            df, tol = write_tables(out, plan.configs, plan.groups, rows, finalize=True, tolerate_rate=rate,
                                   reserve_tolerance=reserve_tol, capacity_contacts=cap_contacts,
                                     capacity_source=cap_source)
            n_errored = sum(1 for i in ids if i in rows and is_error_reason(rows[i].get("fall_reason")))
            complete_survival = all(i in rows for i in ids) and n_errored == 0
            complete_capacity = bool(len(tol)) and "complete_capacity" in tol and bool(
                tol["complete_capacity"].fillna(False).astype(bool).all())
            complete = ((complete_survival or not survival) and (complete_capacity or not capacity))
            run_info["end_time"] = utc_now()
            run_info["ran"] = ran
            run_info["shared"] = sharing.shared  # stored from an identical episode's simulation
            run_info["errored"] = n_errored
            run_info["status"] = "interrupted" if interrupted else ("complete" if complete else "incomplete")
            manifest["end_time"] = run_info["end_time"]
            manifest["complete"] = complete_survival  # the episodes of plan.json (what readers check)
            manifest["complete_capacity"] = complete_capacity
            manifest["runs"][-1] = run_info
            atomic_write_json(out / MANIFEST, manifest)
    warnings = list(run_info.get("warnings", []))
    if rejected:
        shown = "; ".join(f"{e}: {r}" for e, r in rejected[:3]) + ("; ..." if len(rejected) > 3 else "")
        warnings.append(f"{len(rejected)} stored episode result(s) failed the resume checks and were set aside in "
                        f"{out / REJECTED_DIR} (see rejected.json there; nothing deleted), then run again: {shown}")
    if n_errored:
        warnings.append(_errored_warning(df, n_errored))
    if cap_info and cap_info["errors"]:
        warnings += [f"capacity of {t}: {e} (stored under {out}/capacity/; rerun the same command to retry)"
                     for t, e in cap_info["errors"][:5]]
    if capacity:
        warnings += capacity_baseline_warnings(out, plan.configs, cap_contacts, cap_source)
    return SweepSummary(
        out_dir=out,
        fingerprint=plan.fingerprint,
        total=total,
        skipped=len(done) - len(retry),
        retried=len(retry),
        rejected=rejected,
        errored=n_errored,
        complete=complete,
        ran=ran,
        shared=sharing.shared,
        failed=failed,
        interrupted=interrupted,
        wall_s=time.perf_counter() - t_start,
        run_wall_s=t_end - t_ready[0] if ran else 0.0,
        sim_time_s=sim_time,
        episodes=df,
        tolerance=tol,
        errors=errors,
        # a fatigue sweep's 100 % episodes are meant to fail (in time): no "fails without any deficit" warning
        warnings=warnings + ((([] if plan.experiment.get("fatigue") else _baseline_warnings(split_reference(df)[0]))
                              + non_monotone_warnings(tol)) if survival else []),
        criterion=criterion,
        capacity=cap_info,
        fatigue=fatigue_table(df),
    )


def capacity_baseline_warnings(out: Path, configs, contacts: str = "redistribute", source: str = "episode") -> list[str]:
    """Capacity rows measured on a healthy episode that did not succeed (its recorded frames end at
    the fall): the reserves then cover only the part of the motion that was performed."""
    from deficit.experiments.capacity import load_capacity

    cap = load_capacity(out, configs, contacts, source)
    if cap is None or not len(cap):
        return []
    bad = cap[(cap["error"] == "") & ~cap["healthy_success"].astype(bool)]
    return [f"{Path(str(m)).name} seed {int(sd)}: the healthy (100 %) episode the capacity criterion re-simulates did "
            f"not succeed ({int(fr)} frames recorded): its reserves cover only the frames before the failure"
            for (m, sd), fr in bad.groupby(["motion", "seed"])["healthy_frames"].max().items()]


def with_stored_refinements(out: Path, plan: SweepPlan) -> SweepPlan:
    """A copy of `plan` with the episodes that an earlier `--refine` run of the same sweep (same
    fingerprint: the grid's) added to out/plan.json: refinement grows plan.json, it is not another
    sweep, and a rerun (with or without --refine) keeps those episodes rather than rejecting them."""
    import dataclasses

    from deficit.sim.records import EpisodeConfig

    plan = dataclasses.replace(plan, configs=list(plan.configs))
    stored = read_json(out / PLAN) if (out / PLAN).is_file() else None
    if not isinstance(stored, dict) or stored.get("fingerprint") != plan.fingerprint:
        return plan
    have = set(plan.episode_ids())
    for d in stored.get("configs", []):
        try:
            c = EpisodeConfig.from_dict(d)
        except (TypeError, ValueError):
            continue
        if c.episode_id() not in have:
            plan.configs.append(c)
            have.add(c.episode_id())
    return plan


def write_plan(out: Path, plan: SweepPlan) -> None:
    """plan.json as prepare_dir writes it, with the configs planned so far (refinement adds some)."""
    atomic_write_json(out / PLAN, {"fingerprint": plan.fingerprint, "groups": plan.groups,
                                   "configs": [c.to_dict() for c in plan.configs]})


def _errored_warning(df, n_errored: int) -> str:
    from collections import Counter

    reasons = Counter(r for r in df["fall_reason"] if is_error_reason(r))
    why = ", ".join(f"{r} x{n}" for r, n in sorted(reasons.items()))
    return (f"{n_errored} episode(s) ended in an error ({why}): errors are not outcomes, so these episodes count "
            "in no tolerance row (their rows are incomplete, not failed) and the sweep is not complete; rerun the "
            "same command to run them again (tracebacks in errors.json)")


def non_monotone_warnings(tol) -> list[str]:
    """One line per tolerance row whose success rate rises at a lower level (`monotone` False):
    the outcome is noisy there, and the tolerated level should be read with its intervals."""
    if tol is None or len(tol) == 0 or "monotone" not in tol:
        return []
    out = []
    for _, r in tol[~tol["monotone"].astype(bool)].iterrows():
        rates = [(c[len("rate_"):], r[c]) for c in tol.columns
                 if c.startswith("rate_") and not c.startswith(("rate_lo_", "rate_hi_"))]
        shown = ", ".join(f"{level_percent(float(L))} {v:.0%}" for L, v in rates if v == v)
        out.append(f"{Path(str(r['motion'])).name} / {r['target']} / {r['side']}: non-monotone outcome (a lower level "
                   f"has a higher success rate than a higher one: {shown}); read its tolerated level with the "
                   "rates' 95 % intervals in tolerance.csv, or run more seeds")
    return out


def _baseline_warnings(df) -> list[str]:
    """Experiments that fail at 100 % strength (tolerance.baseline_failures); episodes that ended
    in an error are no outcome and do not count."""
    if df is None or len(df) == 0 or "success" not in df:
        return []
    return baseline_failures(df[~df["fall_reason"].map(is_error_reason).astype(bool)])
