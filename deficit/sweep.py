"""Sweeps: expand an experiment into episodes, run them, store the results.

    plan = expand(experiment, character)          # list of EpisodeConfig, fingerprint
    summary = run_sweep(experiment, "results/x", workers=2)

Layout of a results directory:

    manifest.json            versions, git commit, resolved config, file hashes, runs
    plan.json                every planned EpisodeConfig (what "complete" means)
    parts/<episode_id>.json  one finished episode's row, written atomically when it finishes
    traces/<episode_id>.parquet
    episodes.parquet, episodes.csv, tolerance.csv   consolidated from parts/, atomically

Resuming: an episode is done when its part file (or its episodes.parquet row) exists, agrees
with plan.json and its trace has the sha256 recorded with it; a rerun of the same sweep runs only
the missing ones. Stored episodes that fail these checks are moved to rejected/ (never deleted)
and run again; episodes that ended in `error:*` (they raised, their worker died, they timed out)
have no outcome: they are run again too, and until then they count in no tolerance row (the row
is incomplete, the sweep not complete). A directory whose manifest has another fingerprint is
refused. The results are written by this process only (workers return results), so a killed
worker or a killed sweep can never leave a half-written file that looks complete. No plotting
here.
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import difflib
import hashlib
import importlib
import json
import math
import os
import platform
import signal
import subprocess
import sys
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

from . import __version__
from .experiment import Experiment
from deficit.sim.records import (
    ACT_MEAN_PREFIX,
    ACT_PEAK_PREFIX,
    MUSCLE_SEPARATOR,
    REASON_DIVERGED,
    REASON_ERROR_PREFIX,
    RESULT_SCHEMA_VERSION,
    TOGETHER_SEPARATOR,
    EpisodeConfig,
    EpisodeResult,
    atomic_write_csv,
    atomic_write_json,
    atomic_write_parquet,
    failure_result,
    group_activation_from_traces,
    is_error_reason,
    numeric_fields_finite,
    remove_temp_files,
    result_to_row,
    rows_to_frame,
    sha256_file,
    stable_hash,
    tolerance_walk,
    write_traces,
)

DEFAULT_EPISODE_FN = "deficit.sim.episode:run_episode"
MANIFEST = "manifest.json"
PLAN = "plan.json"
PARTS_DIR = "parts"
TRACES_DIR = "traces"
LOCK = ".lock"
ERRORS = "errors.json"  # episode_id -> traceback of episodes recorded as error:* / diverged
ERRORS_HISTORY = "errors_history.json"  # earlier error:* outcomes of episodes run again since
REJECTED_DIR = "rejected"  # stored episodes that failed the resume checks, set aside with a reason
CONSOLIDATE_EVERY_S = 10.0  # s between consolidations while running (a report can read them)


class SweepError(RuntimeError):
    """A sweep that cannot run: bad names, a foreign results directory, a broken worker."""


class UnknownNameError(SweepError, KeyError):
    def __str__(self) -> str:  # KeyError would repr() the message
        return str(self.args[0]) if self.args else ""


# --------------------------------------------------------------------------------------------
# Expansion


@dataclass
class Target:
    """What one row of the tolerance table weakens: names of groups and/or muscles."""

    label: str
    names: list[tuple[str, str]]  # (kind "group"|"muscle", name)


@dataclass
class SweepPlan:
    experiment: dict[str, Any]  # the resolved experiment (JSON)
    configs: list[EpisodeConfig]
    groups: list[str]  # the character's groups: one act_mean__/act_peak__ column pair each
    groups_full: dict[str, list[str]]  # group -> full muscle names, all sides
    muscle_names: list[str]
    fingerprint: str
    seeds: dict[str, list[int]] = field(default_factory=dict)  # motion -> seeds

    def episode_ids(self) -> list[str]:
        return [c.episode_id() for c in self.configs]


def level_label(level: float) -> str:
    """How a level appears in tolerance.csv column names: 1.0 -> '1.0', 0.8 -> '0.8'."""
    return repr(round(float(level), 6))


def _targets(exp: Experiment, spec) -> list[Target]:
    groups = exp.motion_value(spec, "groups")
    muscles = exp.motion_value(spec, "muscles")
    together = exp.motion_value(spec, "together")
    names = [("group", g) for g in groups] + [("muscle", m) for m in muscles]
    if not names:
        raise SweepError(
            f"motion {spec.motion!r}: nothing to weaken: give --group or --muscle (or groups/muscles in the config)"
        )
    seen: set[tuple[str, str]] = set()
    uniq = [n for n in names if not (n in seen or seen.add(n))]
    if together and len(uniq) > 1:
        return [Target(TOGETHER_SEPARATOR.join(n for _, n in uniq), uniq)]
    return [Target(n, [(k, n)]) for k, n in uniq]


def resolve_name(character, kind: str, name: str, side: str) -> list[str]:
    """Full muscle names of group/muscle `name` on `side`; unknown names list close matches."""
    groups = dict(character.groups)
    muscle_names = list(character.muscle_names)
    if kind == "group":
        pool = sorted(groups) + ["all"]
    else:
        bases = sorted({b for v in groups.values() for b in v})
        pool = bases + [m for m in muscle_names if m not in bases]
    known = name in pool
    try:
        resolved = list(character.resolve(name, side)) if (known or kind == "muscle") else None
    except KeyError:
        resolved = None
    if resolved is None and name == "all" and kind == "group":
        resolved = muscle_names
    if resolved is None or (kind == "group" and not known):
        close = difflib.get_close_matches(name, pool, n=5, cutoff=0.5)
        if not close:
            close = difflib.get_close_matches(name.lower(), [p.lower() for p in pool], n=5, cutoff=0.3)
        hint = f"; closest: {', '.join(close)}" if close else ""
        listing = ""
        if kind == "group" and name in muscle_names + [b for v in groups.values() for b in v]:
            listing = " (that is a muscle: use --muscle)"
        elif kind == "group" and not close:
            listing = f"; groups are: {', '.join(sorted(groups))}"
        raise UnknownNameError(f"unknown {kind} {name!r}{hint}{listing}")
    if not resolved:
        raise UnknownNameError(f"{kind} {name!r} has no muscles on side {side!r}")
    bad = [m for m in resolved if m not in muscle_names]
    if bad:
        raise SweepError(f"{kind} {name!r} resolved to muscles the character lacks: {bad}")
    return resolved


def load_character(model: str):
    from .model import load_character as _load  # the lead's API

    return _load(model)


def _is_builtin_motion(motion: str, character) -> bool:
    from .experiment import builtin_motions

    return getattr(character, "source", None) is None and motion in builtin_motions()


def _clip_file(motion: str, character) -> str:
    """The file a motion (a path, or a clip name of an imported model) is read from."""
    if os.path.isfile(motion):
        return motion
    if getattr(character, "source", None) is not None:
        from .control.policy import motion_source

        try:
            return str(motion_source(motion, character)[1])
        except Exception as e:  # noqa: BLE001 (a bad name: said once, before any episode)
            raise SweepError(f"motion {motion!r}: {e}") from None
    raise SweepError(f"motion {motion!r}: clip file {motion} not found (is it still there?)")


def _file_identity(path: str, what: str) -> str:
    try:
        return "sha256:" + sha256_file(path)
    except OSError as e:
        raise SweepError(f"{what} {path}: cannot be read ({e.strerror or e})") from None


def content_identity(motion: str, policy: str | None, model: str, character, _cache: dict | None = None) -> dict[str, str]:
    """EpisodeConfig.identity: the content hashes that stand for path strings in episode ids.

    A clip given as a path (and every clip of an imported model) is identified by its sha256, a
    policy file by its sha256, an imported model (mass:PATH) by the sha256 of its skeleton, muscle
    and metadata files. Built-in motion names without a policy file on the built-in character
    get none, so their episode ids are the ones they always had."""
    cache = {} if _cache is None else _cache

    def h(path: str, what: str) -> str:
        key = (what, os.path.abspath(path))
        if key not in cache:
            cache[key] = _file_identity(path, what)
        return cache[key]

    ident: dict[str, str] = {}
    if not _is_builtin_motion(motion, character):
        ident["motion"] = h(_clip_file(motion, character), "clip")
    if policy:
        ident["policy"] = h(policy, "policy file")
    src = getattr(character, "source", None)
    if src is not None:
        key = ("model", str(model))
        if key not in cache:
            paths = [p for p in (getattr(src, "skeleton_path", None), getattr(src, "muscle_path", None),
                                 getattr(src, "metadata_path", None)) if p is not None]
            if not paths:
                paths = list(getattr(character, "model_files", []) or [])
            combined = hashlib.sha256()
            for p in paths:
                combined.update(h(str(p), "model file").encode())
            cache[key] = "sha256:" + combined.hexdigest()
        ident["model"] = cache[key]
    return ident


def expand(exp: Experiment, character=None) -> SweepPlan:
    """All episodes of `exp`, in a fixed order: motion, target, side, level (high to low), seed.

    Raises UnknownNameError (with the closest valid names) for a bad group/muscle."""
    if character is None:
        character = load_character(exp.model)
    groups = list(character.groups)
    groups_full = {}
    for g in groups:
        try:
            groups_full[g] = list(character.resolve(g, "both"))
        except KeyError:
            groups_full[g] = [m for base in character.groups[g] for m in character.resolve(base, "both")]
    th = exp.thresholds
    configs: list[EpisodeConfig] = []
    seeds_by_motion: dict[str, list[int]] = {}
    hash_cache: dict = {}
    for spec in exp.motions:
        targets = _targets(exp, spec)
        sides = exp.motion_value(spec, "side")
        levels = exp.motion_value(spec, "levels")
        seeds = exp.motion_value(spec, "seeds")
        seeds_by_motion[spec.motion] = list(seeds)
        policy = exp.motion_value(spec, "policy")
        duration = exp.motion_value(spec, "duration_s")
        identity = content_identity(spec.motion, policy, exp.model, character, hash_cache)
        for target in targets:
            for side in sides:
                muscles: list[str] = []
                for kind, name in target.names:
                    for m in resolve_name(character, kind, name, side):
                        if m not in muscles:
                            muscles.append(m)
                for level in levels:
                    for seed in seeds:
                        configs.append(
                            EpisodeConfig(
                                motion=spec.motion,
                                model=exp.model,
                                policy=policy,
                                strength={m: float(level) for m in muscles},
                                target=target.label,
                                side=side,
                                level=float(level),
                                seed=int(seed),
                                duration_s=duration,
                                hold_s=th.hold_s,
                                fall_height_m=th.fall_height_m,
                                success_frames=th.success_frames,
                                ee_tolerance_m=th.ee_tolerance_m,
                                pelvis_tolerance_m=th.pelvis_tolerance_m,
                                keep_passive_force=th.keep_passive_force,
                                options=dict(exp.options),
                                identity=dict(identity),
                            )
                        )
    ids = [c.episode_id() for c in configs]
    dup = {i for i in ids if ids.count(i) > 1}
    if dup:
        raise SweepError(f"the experiment lists the same episode twice ({len(dup)} duplicates)")
    fingerprint = stable_hash({"schema": RESULT_SCHEMA_VERSION, "episodes": sorted(ids), "groups": groups})
    return SweepPlan(
        experiment=exp.model_dump(mode="json"),
        configs=configs,
        groups=groups,
        groups_full=groups_full,
        muscle_names=list(character.muscle_names),
        fingerprint=fingerprint,
        seeds=seeds_by_motion,
    )


# --------------------------------------------------------------------------------------------
# Running one episode (in a worker)


def _resolve_ref(ref: str | Callable) -> Callable:
    if callable(ref):
        return ref
    mod, _, qual = ref.partition(":")
    obj: Any = importlib.import_module(mod)
    for part in qual.split("."):
        obj = getattr(obj, part)
    return obj


def _fn_ref(fn: str | Callable | None) -> str:
    if fn is None:
        return DEFAULT_EPISODE_FN
    if isinstance(fn, str):
        return fn
    mod, qual = getattr(fn, "__module__", None), getattr(fn, "__qualname__", "")
    if not mod or "<locals>" in qual or mod == "__main__":
        raise SweepError(f"episode_fn {fn!r} must be a module-level function (worker processes import it)")
    return f"{mod}:{qual}"


def _is_divergence(exc: BaseException) -> bool:
    return isinstance(exc, (FloatingPointError, OverflowError)) or "diverg" in type(exc).__name__.lower()


def execute_episode(
    fn: str | Callable,
    config: EpisodeConfig | Mapping[str, Any],
    traces: bool = True,
    groups_full: Mapping[str, Sequence[str]] | None = None,
) -> tuple[EpisodeResult, str]:
    """Run one episode, never raising: (result, error text or '').

    An exception becomes a failure 'diverged' (FloatingPointError, *Diverge* types) or
    'error:<Type>'; a result with non-finite measures or traces is marked 'diverged'."""
    if not isinstance(config, EpisodeConfig):
        config = EpisodeConfig.from_dict(config)
    t0 = time.perf_counter()
    cpu0 = time.process_time()
    err = ""
    try:
        result = _resolve_ref(fn)(config, traces=traces)
        if not isinstance(result, EpisodeResult):
            raise TypeError(f"episode function returned {type(result).__name__}, not EpisodeResult")
    except Exception as exc:  # an episode must never stop the sweep
        reason = REASON_DIVERGED if _is_divergence(exc) else f"{REASON_ERROR_PREFIX}{type(exc).__name__}"
        err = "".join(traceback.format_exception(exc))[-4000:]
        result = failure_result(config, reason)
    wall = time.perf_counter() - t0
    result.cpu_time_s = time.process_time() - cpu0
    result.set_identity(config)
    if not math.isfinite(float(result.wall_time_s)):
        result.wall_time_s = wall
    finite = numeric_fields_finite(result) and (result.traces is None or result.traces.is_finite())
    if not err and not finite:
        result.fall_reason = REASON_DIVERGED
        err = "non-finite measures or traces"
    if result.fall_reason == REASON_DIVERGED or err:
        result.survived = result.achieved = result.success = False
    if result.traces is not None and not result.group_activation and groups_full:
        result.group_activation = group_activation_from_traces(result.traces, groups_full)
    return result, err


THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS")


def _limit_threads() -> None:
    # One episode per core: BLAS/torch threads would only fight the other workers.
    for var in THREAD_ENV:
        os.environ.setdefault(var, "1")


@contextlib.contextmanager
def _single_thread_env():
    """The environment a spawned worker starts with: one BLAS/OpenMP/numba thread. It must be
    set before the child starts, since the child imports numpy before any of our code runs."""
    saved = {v: os.environ.get(v) for v in THREAD_ENV}
    try:
        _limit_threads()
        yield
    finally:
        for v, old in saved.items():
            if old is None:
                os.environ.pop(v, None)
            else:
                os.environ[v] = old


def _worker_main(conn, fn_ref: str) -> None:
    """A local worker process: import the episode function, then run configs until told to stop."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when to stop
    with contextlib.suppress(Exception):  # keep the parent's stdout for its own output (--json)
        sys.stdout.flush()
        os.dup2(sys.stderr.fileno(), sys.stdout.fileno())
    _limit_threads()
    try:
        fn = _resolve_ref(fn_ref)
        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(1)
    except BaseException:
        conn.send(("fatal", traceback.format_exc()))
        return
    conn.send(("ready", os.getpid()))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return  # parent gone
        if msg is None:
            return
        cfg, want_traces, groups_full = msg
        out = execute_episode(fn, cfg, want_traces, groups_full)
        try:
            conn.send(("done", out))
        except (BrokenPipeError, OSError):
            return


# --------------------------------------------------------------------------------------------
# Executors: each yields (config, result, error) as episodes finish.


class _Slot:
    def __init__(self, ctx, fn_ref: str):
        self.parent, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, fn_ref), daemon=True)
        with _single_thread_env():
            self.proc.start()
        child.close()
        self.ready = False
        self.config: EpisodeConfig | None = None
        self.started = 0.0

    def stop(self, wait_s: float = 1.0) -> None:
        with contextlib.suppress(Exception):
            if self.proc.is_alive() and self.config is None:
                self.parent.send(None)
                self.proc.join(wait_s)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(wait_s)
        with contextlib.suppress(Exception):
            self.parent.close()


def run_local(
    configs: Sequence[EpisodeConfig],
    fn_ref: str,
    workers: int,
    *,
    traces: bool = True,
    groups_full: Mapping[str, Sequence[str]] | None = None,
    timeout_s: float | None = None,
    on_ready: Callable[[], None] | None = None,
):
    """Run configs in `workers` spawned processes; yields (config, result, error) as they finish.

    A worker that dies (segfault, OOM kill) or exceeds `timeout_s` records its episode as
    'error:WorkerDied' / 'error:Timeout' and is replaced."""
    import multiprocessing as mp
    from multiprocessing.connection import wait

    ctx = mp.get_context("spawn")
    todo = deque(configs)
    n = max(1, min(workers, len(todo)))
    slots = [_Slot(ctx, fn_ref) for _ in range(n)]
    respawns = 0
    announced = False
    try:
        while todo or any(s.config is not None for s in slots):
            for s in slots:
                if s.ready and s.config is None and todo:
                    s.config = todo.popleft()
                    s.started = time.monotonic()
                    s.parent.send((s.config.to_dict(), traces, dict(groups_full or {})))
            ready = wait([s.parent for s in slots] + [s.proc.sentinel for s in slots], timeout=0.5)
            for i, s in enumerate(list(slots)):
                dead = False
                if s.parent in ready:
                    try:
                        kind, payload = s.parent.recv()
                    except (EOFError, OSError):
                        dead = True
                    else:
                        if kind == "fatal":
                            raise SweepError(f"a worker could not import the episode function {fn_ref}:\n{payload}")
                        if kind == "ready":
                            s.ready = True
                            if not announced and all(x.ready for x in slots):
                                announced = True
                                if on_ready:
                                    on_ready()
                        elif kind == "done":
                            cfg, s.config = s.config, None
                            result, err = payload
                            yield cfg, result, err
                if not dead and s.proc.sentinel in ready and not s.parent.poll():
                    dead = True
                timed_out = (
                    timeout_s is not None and s.config is not None and time.monotonic() - s.started > timeout_s
                )
                if dead or timed_out:
                    cfg = s.config
                    s.config = None
                    s.stop(0.1)
                    code = s.proc.exitcode
                    if cfg is not None:
                        reason = "Timeout" if timed_out else "WorkerDied"
                        res = failure_result(cfg, f"{REASON_ERROR_PREFIX}{reason}")
                        res.wall_time_s = time.monotonic() - s.started
                        yield cfg, res, f"worker exit code {code}" if not timed_out else f"over {timeout_s} s"
                    elif not s.ready:
                        raise SweepError(f"a worker died while starting (exit code {code})")
                    respawns += 1
                    if respawns > 10 * n + len(configs):
                        raise SweepError("workers keep dying; giving up")
                    slots[i] = _Slot(ctx, fn_ref)
    finally:
        for s in slots:
            s.config = None if not s.proc.is_alive() else s.config
            s.stop()


def _dask_client(scheduler):
    from distributed import Client

    if isinstance(scheduler, Client):
        return scheduler, False
    address = getattr(scheduler, "scheduler_address", scheduler)  # a LocalCluster/JobQueueCluster
    try:
        return Client(address, timeout="20s"), True
    except OSError as err:
        raise SweepError(f"cannot connect to the Dask scheduler at {address}: {err}") from None


def run_dask(
    configs: Sequence[EpisodeConfig],
    fn_ref: str,
    scheduler,
    *,
    traces: bool = True,
    groups_full: Mapping[str, Sequence[str]] | None = None,
    on_ready: Callable[[], None] | None = None,
):
    """Run configs on a Dask cluster (address 'tcp://HOST:PORT', a Client or a cluster object);
    yields (config, result, error). Workers need `deficit` installed; results come back here."""
    from distributed import as_completed

    client, own = _dask_client(scheduler)
    futures = {}
    try:
        gf = dict(groups_full or {})
        for c in configs:
            fut = client.submit(
                execute_episode, fn_ref, c.to_dict(), traces, gf, key=f"deficit-episode-{c.episode_id()}", pure=False
            )
            futures[fut.key] = (fut, c)
        if on_ready:
            on_ready()
        for fut in as_completed([f for f, _ in futures.values()]):
            cfg = futures[fut.key][1]
            try:
                result, err = fut.result()
            except Exception as exc:  # KilledWorker, lost connection, ...
                result, err = failure_result(cfg, f"{REASON_ERROR_PREFIX}{type(exc).__name__}"), repr(exc)
            fut.release()
            yield cfg, result, err
    finally:
        with contextlib.suppress(Exception):
            client.cancel([f for f, _ in futures.values()])
        if own:
            with contextlib.suppress(Exception):
                client.close()


# --------------------------------------------------------------------------------------------
# Storage


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _git_commit() -> dict[str, Any]:
    root = Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
        ).stdout.strip()
        return {"git_commit": commit or None, "git_dirty": bool(dirty) if commit else None}
    except Exception:
        return {"git_commit": None, "git_dirty": None}


def library_versions() -> dict[str, str | None]:
    from importlib import metadata

    out: dict[str, str | None] = {"python": platform.python_version()}
    for lib in ("numpy", "scipy", "pybullet", "torch", "pandas", "pyarrow", "pydantic", "dask", "distributed", "pyyaml"):
        try:
            out[lib] = metadata.version(lib)
        except metadata.PackageNotFoundError:
            out[lib] = None
    return out


def _first_attr(obj, names: Iterable[str]):
    for n in names:
        v = getattr(obj, n, None)
        if v is not None:
            return v
    return None


def _files_hashes(plan: SweepPlan, character) -> dict[str, dict[str, str]]:
    """sha256 of the model files, the clips and the policies the plan uses (best effort:
    built-in names are resolved through the packages that own them)."""
    pkg = Path(__file__).resolve().parent
    model_files: list[str] = []
    files = _first_attr(character, ("files", "source_files", "model_files"))
    if callable(files):
        files = files()
    if files:
        model_files = [str(f) for f in (files.values() if isinstance(files, Mapping) else files)]
    else:
        with contextlib.suppress(Exception):
            from deficit.skeleton.humanoid import humanoid_urdf_path

            model_files.append(humanoid_urdf_path())
        model_files += sorted(str(p) for p in (pkg / "assets").glob("*.yaml"))
    clips: list[str] = []
    policies: list[str] = []
    for motion in sorted({c.motion for c in plan.configs}):
        clips += _motion_files(motion, pkg, character)
    for motion, policy in sorted({(c.motion, c.policy or "") for c in plan.configs}):
        policies += [policy] if policy else _default_policy_files(motion, pkg, character)

    def hashes(paths):
        out = {}
        for p in dict.fromkeys(paths):
            with contextlib.suppress(OSError):
                out[str(p)] = _sha256(p)
        return out

    return {"model": hashes(model_files), "clips": hashes(clips), "policies": hashes(policies)}


def _motion_files(motion: str, pkg: Path, character=None) -> list[str]:
    if os.path.isfile(motion):
        return [motion]
    with contextlib.suppress(Exception):
        from .control.policy import motion_source

        return [str(motion_source(motion, character)[1])]
    with contextlib.suppress(Exception):
        from .motion.clips import resolve_motion_path

        return [str(resolve_motion_path(motion))]
    return []


def _default_policy_files(motion: str, pkg: Path, character=None) -> list[str]:
    """The checkpoint an episode without --policy loads (none: a policy built in code)."""
    with contextlib.suppress(Exception):
        from .control.policy import builtin_motion, builtin_policy_file, imported_model

        if imported_model(character) is not None:
            return []  # imported models: the tracking policy is built in code from the clip
        p = builtin_policy_file(motion)  # by content: a user file named walk.bvh is no built-in
        files = [str(p)] if p is not None else []
        if builtin_motion(motion) == "walk":  # the walk's trajectory layer reads DeepMimic's TF checkpoint
            from .control.layers.deepmimic import default_checkpoint_path

            prefix = default_checkpoint_path()
            files += sorted(str(f) for f in Path(prefix).parent.glob(Path(prefix).name + ".*"))
        return files
    return []


def preflight(plan: SweepPlan, character=None) -> None:
    """Fail before any episode when something every episode needs is wrong: an unknown option or
    a bad option value, a missing or unreadable clip or policy file, a policy that does not fit
    the character or clip (otherwise every episode would be recorded as an error and the sweep
    would end with a table of failures). Each distinct (motion, policy, options) is loaded once,
    here in the parent process (episodes run in their own processes: nothing loaded here reaches
    them)."""
    from .experiment import ExperimentError, check_options

    for opts in {canonical(c.options) for c in plan.configs}:
        try:
            check_options(json.loads(opts), "options")
        except ExperimentError as e:
            raise SweepError(str(e)) from None
    for motion in sorted({c.motion for c in plan.configs}):
        try:
            from .control.policy import motion_source
        except ImportError:
            return
        try:
            _, path = motion_source(motion, character)
        except (FileNotFoundError, ValueError) as e:
            raise SweepError(str(e)) from None
        if not os.path.isfile(path):
            raise SweepError(f"motion {motion!r}: clip file {path} is missing (is this motion installed?)")
    for policy in sorted({c.policy for c in plan.configs if c.policy}):
        if not os.path.isfile(policy):
            raise SweepError(f"policy file {policy} not found")
    if not plan.configs:
        return
    if character is None:
        character = load_character(plan.configs[0].model)
    from .control.policy import load_policy

    seen = set()
    for c in plan.configs:
        key = (c.motion, c.policy, canonical(c.options))
        if key in seen:
            continue
        seen.add(key)
        try:
            load_policy(c.policy, c.motion, character, dict(c.options), duration_s=c.duration_s)
        except Exception as e:  # noqa: BLE001 (said once here rather than as every episode's error)
            what = f"policy {c.policy}" if c.policy else "its default policy"
            msg = str(e.args[0]) if isinstance(e, KeyError) and e.args else str(e)
            raise SweepError(f"motion {c.motion!r} with {what}: cannot be loaded: {msg or type(e).__name__}") from None


def canonical(obj: Any) -> str:
    from deficit.sim.records import canonical_json

    return canonical_json(obj)


def _read_json(path: Path) -> Any | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def completed_parts(out_dir: str | os.PathLike, ids: Iterable[str] | None = None) -> dict[str, dict]:
    """episode_id -> row, for every complete part file (of `ids`, if given).

    A part file is one flat JSON row (the episodes.parquet columns) plus "_"-prefixed
    bookkeeping keys (_error, _finished, _schema)."""
    parts = Path(out_dir) / PARTS_DIR
    want = set(ids) if ids is not None else None
    out = {}
    if not parts.is_dir():
        return out
    for p in parts.iterdir():
        if p.name.startswith(".") or p.suffix != ".json":
            continue
        eid = p.stem
        if want is not None and eid not in want:
            continue
        rec = _read_json(p)
        if isinstance(rec, dict) and rec.get("episode_id") == eid and "level" in rec:
            out[eid] = rec
    return out


def _consolidated_rows(out: Path) -> dict[str, dict]:
    """episode_id -> row of an existing episodes.parquet (parts are removed once a sweep is
    complete, so the consolidated table also counts as finished episodes)."""
    path = out / "episodes.parquet"
    if not path.is_file():
        return {}
    import pandas as pd

    try:
        df = pd.read_parquet(path)
    except Exception:
        return {}
    errors = _read_json(out / ERRORS) or {}
    rows = {}
    for r in df.to_dict("records"):
        r["_error"] = errors.get(r["episode_id"], "")
        rows[str(r["episode_id"])] = r
    return rows


def finished_rows(out_dir: str | os.PathLike, ids: Iterable[str] | None = None) -> dict[str, dict]:
    out = Path(out_dir)
    rows = _consolidated_rows(out)
    if ids is not None:
        want = set(ids)
        rows = {k: v for k, v in rows.items() if k in want}
    rows.update(completed_parts(out, ids))
    return rows


# --------------------------------------------------------------------------------------------
# Checks of stored episodes (on resume): a row must be the planned episode, hold possible values,
# and its trace must be the file that was written with it.

_NONNEG_MEASURES = ("tracking_error_rad", "ee_deviation_m", "pelvis_deviation_m", "effort", "torque_shortfall",
                    "wall_time_s", "fall_time_s")


def _is_int(v) -> bool:
    import numbers

    return isinstance(v, numbers.Integral) and not isinstance(v, bool) and type(v).__name__ != "bool_"


def _is_bool(v) -> bool:
    return isinstance(v, bool) or type(v).__name__ == "bool_"


def _number(v) -> float | None:
    """v as a float if it is a number (NaN included), else None."""
    import numbers

    if v is None:
        return math.nan  # NaN measures may come back as None (parquet nulls)
    if isinstance(v, bool) or type(v).__name__ == "bool_" or not isinstance(v, numbers.Real):
        return None
    return float(v)


def row_problem(rec: Mapping[str, Any], cfg: EpisodeConfig, trace_path: Path | None,
                traces_expected: bool = True) -> str | None:
    """Why a stored row cannot be the planned episode `cfg` (None: it can).

    Identity: episode_id, target, side, level, seed and the weakened muscles must be the plan's
    (the motion too, unless the plan identifies its clip by content: then the data may have
    moved). Values: integer frame counts with 0 <= survived_frames <= clip_frames, booleans,
    non-negative finite-or-NaN measures, activations in [0, 1]; an error row cannot be a success.
    Trace: when the row records `trace_sha256`, the trace file must exist with that sha256; rows
    written before the hash was recorded need a readable trace unless they have no outcome."""
    eid = cfg.episode_id()
    if rec.get("episode_id") != eid:
        return f"episode_id {rec.get('episode_id')!r} is not {eid}"
    for k in ("target", "side"):
        if str(rec.get(k)) != str(getattr(cfg, k)):
            return f"{k} {rec.get(k)!r} is not the plan's {getattr(cfg, k)!r}"
    if str(rec.get("motion")) != cfg.motion and "motion" not in cfg.identity:
        return f"motion {rec.get('motion')!r} is not the plan's {cfg.motion!r}"
    level = _number(rec.get("level"))
    if level is None or level != float(cfg.level):
        return f"level {rec.get('level')!r} is not the plan's {cfg.level!r}"
    if not _is_int(rec.get("seed")) or int(rec["seed"]) != int(cfg.seed):
        return f"seed {rec.get('seed')!r} is not the plan's {cfg.seed!r}"
    if str(rec.get("muscles")) != MUSCLE_SEPARATOR.join(cfg.muscles):
        return "weakened muscles are not the plan's"
    sf, cf = rec.get("survived_frames"), rec.get("clip_frames")
    if not (_is_int(sf) and _is_int(cf)) or not (0 <= int(cf) and 0 <= int(sf) <= max(int(cf), 0)):
        return f"survived_frames {sf!r} / clip_frames {cf!r}: expected integers with 0 <= survived <= clip"
    for k in ("survived", "achieved", "success"):
        if not _is_bool(rec.get(k)):
            return f"{k} {rec.get(k)!r} is not a boolean"
    reason = rec.get("fall_reason")
    if not isinstance(reason, str):
        return f"fall_reason {reason!r} is not a string"
    if (is_error_reason(reason) or reason == REASON_DIVERGED) and bool(rec.get("success")):
        return f"success with fall_reason {reason!r}"
    for k in _NONNEG_MEASURES + ("sim_time_s",):
        v = _number(rec.get(k))
        if v is None or v < 0 or math.isinf(v) or (k == "sim_time_s" and math.isnan(v)):
            return f"{k} {rec.get(k)!r}: expected a number >= 0" + ("" if k == "sim_time_s" else " or NaN")
    for k, v in rec.items():
        if isinstance(k, str) and k.startswith((ACT_MEAN_PREFIX, ACT_PEAK_PREFIX)):
            x = _number(v)
            if x is None or not (math.isnan(x) or -1e-6 <= x <= 1.0 + 1e-6):
                return f"{k} {v!r}: expected an activation in [0, 1] or NaN"
    if trace_path is None:
        return None
    sha = rec.get("trace_sha256")
    if isinstance(sha, str) and sha:
        if not trace_path.is_file():
            return f"its trace {trace_path.name} is missing"
        try:
            if sha256_file(trace_path) != sha:
                return f"its trace {trace_path.name} is not the file written with it (sha256 differs)"
        except OSError as e:
            return f"its trace {trace_path.name} cannot be read ({e.strerror or e})"
        return None
    if "trace_sha256" in rec and sha == "":
        return None  # written without a trace (traces off, or the episode ended before one)
    # written before trace hashes were recorded: the trace must at least be a whole parquet file
    if trace_path.is_file():
        try:
            import pyarrow.parquet as pq

            pq.read_metadata(trace_path)
        except Exception as e:  # noqa: BLE001
            return f"its trace {trace_path.name} is unreadable ({type(e).__name__})"
    elif traces_expected and not is_error_reason(reason) and reason != REASON_DIVERGED:
        return f"its trace {trace_path.name} is missing"
    return None


def _set_aside(out: Path, eid: str, reason: str, rec: Mapping[str, Any] | None, part: Path | None,
               move_trace: bool = True) -> dict[str, Any]:
    """Set a rejected episode aside in rejected/: its part file is moved there (a consolidated
    row is written there as JSON), with `move_trace` its trace too (not when another stored row of
    the episode is valid: the trace is that row's), and the reason is appended to
    rejected/rejected.json. Nothing is deleted."""
    rej = out / REJECTED_DIR
    rej.mkdir(exist_ok=True)
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%S%fZ")
    files = []
    dest = rej / f"{eid}.{stamp}.json"
    if part is not None and part.is_file():
        os.replace(part, dest)
    else:
        atomic_write_json(dest, dict(rec or {}))
    files.append(dest.name)
    trace = out / TRACES_DIR / f"{eid}.parquet"
    if move_trace and trace.is_file():
        tdest = rej / f"{eid}.{stamp}.parquet"
        os.replace(trace, tdest)
        files.append(tdest.name)
    entry = {"episode_id": eid, "reason": reason, "time": _now(),
             "from": "parts" if part is not None else "episodes.parquet", "files": files}
    index = _read_json(rej / "rejected.json")
    index = index if isinstance(index, list) else []
    index.append(entry)
    atomic_write_json(rej / "rejected.json", index)
    return entry


def verified_rows(out: Path, configs: Sequence[EpisodeConfig], *, traces_expected: bool = True,
                  set_aside: bool = False) -> tuple[dict[str, dict], list[tuple[str, str]]]:
    """(episode_id -> stored row that passes `row_problem`, [(episode_id or file, reason)] of the
    rest). A valid part wins over the consolidated row; an invalid part falls back to a valid
    consolidated row. Part files of episodes not in the plan are rejected too. With `set_aside`
    (the sweep, under its lock) the rejected files are moved to rejected/; without (a reader), they
    are only left out. Rows of planned episodes get the plan's motion string (a clip identified by
    content may have moved since)."""
    by_id = {c.episode_id(): c for c in configs}
    parts = completed_parts(out)
    consolidated = _consolidated_rows(out)
    good: dict[str, dict] = {}
    rejected: list[tuple[str, str]] = []
    parts_dir = out / PARTS_DIR
    unreadable: set[str] = set()
    if parts_dir.is_dir():
        for p in sorted(parts_dir.iterdir()):
            if p.suffix != ".json" or p.name.startswith("."):
                continue
            if p.stem not in parts:
                rec = _read_json(p)
                inner = rec.get("episode_id") if isinstance(rec, dict) else None
                why = (f"its episode_id {inner!r} is not its file name" if inner is not None and inner != p.stem
                       else "the part file is not a readable episode row")
            elif p.stem not in by_id:
                why = "not an episode of this sweep's plan.json"
            else:
                continue
            rejected.append((p.stem, why))
            unreadable.add(p.stem)
            if set_aside:  # a planned episode's trace is judged with its other stored row, below
                _set_aside(out, p.stem, why, None, p, move_trace=p.stem not in by_id)
    pdir = out / PARTS_DIR
    for eid, cfg in by_id.items():
        trace = out / TRACES_DIR / f"{eid}.parquet"
        bad = []
        for rec, part in ((parts.get(eid), pdir / f"{eid}.json"), (consolidated.get(eid), None)):
            if rec is None:
                continue
            why = row_problem(rec, cfg, trace, traces_expected)
            if why is None:
                rec = dict(rec)
                rec["motion"] = cfg.motion
                if "trace_sha256" not in rec:  # stored before trace hashes: record the trace's now
                    rec["trace_sha256"] = sha256_file(trace) if trace.is_file() else ""
                good[eid] = rec
                break
            bad.append((why, rec, part))
        for i, (why, rec, part) in enumerate(bad):
            rejected.append((eid, why))
            if set_aside:  # the trace goes with the last stored row when none is valid (no stale trace left)
                _set_aside(out, eid, why, rec, part, move_trace=eid not in good and i == len(bad) - 1)
        if set_aside and not bad and eid not in good and eid in unreadable and trace.is_file():
            _set_aside(out, eid, "the trace of the unreadable part above", {}, None)
    return good, rejected


def _store(out: Path, result: EpisodeResult, err: str, groups: Sequence[str]) -> dict[str, Any]:
    eid = result.episode_id
    result.trace_sha256 = ""
    if result.traces is not None:
        result.trace_sha256 = write_traces(out / TRACES_DIR / f"{eid}.parquet", result.traces, eid)
    rec = result_to_row(result, groups)
    rec.update({"_schema": RESULT_SCHEMA_VERSION, "_error": err, "_finished": _now(),
                "_cpu_time_s": float(result.cpu_time_s)})
    # The part file is the commit mark: written last, atomically.
    atomic_write_json(out / PARTS_DIR / f"{eid}.json", rec)
    return rec


def _load_plan(out_dir: Path) -> dict[str, Any]:
    plan = _read_json(out_dir / PLAN)
    if not isinstance(plan, dict):
        raise SweepError(f"{out_dir}: no readable {PLAN}; is this a sweep results directory?")
    return plan


def consolidate(out_dir: str | os.PathLike, *, finalize: bool = False):
    """Rebuild episodes.parquet, episodes.csv, tolerance.csv and errors.json from the finished
    episodes, each file atomically.

    Works on a sweep in progress (only finished episodes appear; tolerance.csv says which rows
    are complete). With `finalize` and every planned episode finished, the parts/ files are
    removed afterwards (episodes.parquet then holds them all). Returns (episodes, tolerance)
    DataFrames."""
    out = Path(out_dir)
    plan = _load_plan(out)
    configs = [EpisodeConfig.from_dict(c) for c in plan["configs"]]
    rows, _ = verified_rows(out, configs)  # stored rows that fail the resume checks are left out
    return _write_tables(out, configs, plan["groups"], rows, finalize=finalize)


def _write_tables(out: Path, configs: Sequence[EpisodeConfig], groups: Sequence[str],
                  rows_by_id: Mapping[str, dict], *, finalize: bool = False):
    ids = [c.episode_id() for c in configs]
    rows = [rows_by_id[i] for i in ids if i in rows_by_id]
    df = rows_to_frame(rows, groups)
    # Episodes that failed before loading their clip have clip_frames 0: take their motion's.
    if len(df):
        good = df[df["clip_frames"] > 0].groupby("motion")["clip_frames"].max()
        fill = (df["clip_frames"] == 0) & df["motion"].isin(good.index)
        df.loc[fill, "clip_frames"] = df.loc[fill, "motion"].map(good).astype("int64")
    tol = tolerance_table(df, configs)
    errors = {r["episode_id"]: r.get("_error", "") for r in rows if r.get("_error")}
    atomic_write_json(out / ERRORS, errors)
    atomic_write_parquet(out / "episodes.parquet", df)
    atomic_write_csv(out / "episodes.csv", df)
    atomic_write_csv(out / "tolerance.csv", tol)
    if finalize and len(rows) == len(ids) and not any(is_error_reason(r.get("fall_reason")) for r in rows):
        for i in ids:  # every planned episode has an outcome, all in episodes.parquet now
            (out / PARTS_DIR / f"{i}.json").unlink(missing_ok=True)
    return df, tol


def tolerance_table(df, configs: Sequence[EpisodeConfig]):
    """One row per (motion, target, side) of the plan.

    tolerated_level      lowest level L such that L and every higher planned level have all
                         seeds successful; NaN if the highest level already fails
    first_failing_level  going down from the highest level, the first level at which not all
                         seeds succeed; NaN if none does
    frames_<L>           mean survived frames over the finished seeds at level L
    success_<L>          number of seeds successful at level L
    complete             every planned episode of the row has an outcome; while not, a level
                         with unfinished seeds and no failure stops the walk (unknown yet)
    errors               planned episodes of the row that ended in error:* (no outcome: they
                         count as unfinished, never as failures, and are rerun on resume)

    The rule itself is deficit.sim.records.tolerance_walk (also used by the report and the thesis
    comparison)."""
    import numpy as np
    import pandas as pd

    keys: dict[tuple[str, str, str], dict[str, Any]] = {}
    for c in configs:
        k = (c.motion, c.target, c.side)
        d = keys.setdefault(k, {"muscles": ";".join(c.muscles), "levels": {}})
        d["levels"].setdefault(float(c.level), set()).add(int(c.seed))
    all_levels = sorted({float(c.level) for c in configs}, reverse=True)
    records = []
    errored = df["fall_reason"].map(is_error_reason).astype(bool) if len(df) and "fall_reason" in df else None
    n_errors = {}
    if errored is not None and errored.any():
        n_errors = df[errored].groupby(["motion", "target", "side"], sort=False).size().to_dict()
        df = df[~errored]  # errors are not outcomes: those episodes have not finished
    by_key = {k: g for k, g in df.groupby(["motion", "target", "side"], sort=False)} if len(df) else {}
    for k, d in keys.items():
        g = by_key.get(k)
        levels = sorted(d["levels"], reverse=True)
        seeds = max(len(s) for s in d["levels"].values())
        rec: dict[str, Any] = {
            "motion": k[0],
            "target": k[1],
            "side": k[2],
            "muscles": d["muscles"],
            "seeds": seeds,
            "clip_frames": int(g["clip_frames"].max()) if g is not None and len(g) else 0,
            "tolerated_level": math.nan,
            "first_failing_level": math.nan,
        }
        complete = True
        per_level = {}
        for L in levels:
            gl = g[np.isclose(g["level"], L)] if g is not None else None
            n_done = 0 if gl is None else len(gl)
            n_succ = 0 if gl is None else int(gl["success"].sum())
            per_level[L] = (n_done, n_succ, len(d["levels"][L]))
            if n_done < len(d["levels"][L]):
                complete = False
        # a failure, or unfinished seeds: the walk down stops there
        tolerated, failing = tolerance_walk([(L, n_succ, n_done, n_plan) for L, (n_done, n_succ, n_plan)
                                             in per_level.items()])
        rec["tolerated_level"] = tolerated
        rec["first_failing_level"] = failing
        rec["complete"] = complete
        rec["errors"] = int(n_errors.get(k, 0))
        for L in all_levels:
            lab = level_label(L)
            if L in per_level:
                gl = g[np.isclose(g["level"], L)] if g is not None else None
                rec[f"frames_{lab}"] = float(gl["survived_frames"].mean()) if gl is not None and len(gl) else math.nan
                rec[f"success_{lab}"] = per_level[L][1]
            else:
                rec[f"frames_{lab}"] = math.nan
                rec[f"success_{lab}"] = math.nan
        records.append(rec)
    cols = ["motion", "target", "side", "muscles", "seeds", "clip_frames", "tolerated_level",
            "first_failing_level", "complete", "errors"]
    for L in all_levels:
        cols += [f"frames_{level_label(L)}", f"success_{level_label(L)}"]
    return pd.DataFrame(records, columns=cols)


@contextlib.contextmanager
def _dir_lock(out: Path):
    import fcntl

    out.mkdir(parents=True, exist_ok=True)
    fd = os.open(out / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise SweepError(f"{out}: another sweep is writing to this directory") from None
        yield
    finally:
        os.close(fd)


def _changed_files(manifest: Mapping[str, Any], files: Mapping[str, Mapping[str, str]] | None) -> list[str]:
    """'FILE (sha256 abc -> def)' for the files recorded in the manifest that changed since."""
    out = []
    for kind, now in (files or {}).items():
        before: dict[str, str] = {}  # the first run's files, then those of later runs (data moved since)
        for rec in [manifest] + [r for r in manifest.get("runs") or [] if isinstance(r, dict)]:
            before.update(((rec.get("files") or {}).get(kind)) or {})
        for path, sha in now.items():
            if path in before and before[path] != sha:
                out.append(f"{path} (sha256 {str(before[path])[:12]} -> {sha[:12]})")
    return out


def check_output_dir(out: Path) -> None:
    """Raise SweepError (naming the path) unless `out` can hold a sweep's results: it or its
    nearest existing parent must be a writable directory (probed by creating and removing a
    temporary file: permission bits say nothing when run as root). Creates nothing that stays."""
    import tempfile

    anc = out
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if not anc.is_dir():
        what = "is a file" if anc == out else f"is under {anc}, which is a file"
        raise SweepError(f"--out {out}: {what}, not a directory; nothing was written")
    probe_dirs = [anc] + [anc / d for d in (PARTS_DIR, TRACES_DIR) if anc == out and (anc / d).is_dir()]
    for d in probe_dirs:
        try:
            fd, tmp = tempfile.mkstemp(prefix=".write-probe.", suffix=".tmp", dir=d)
            os.close(fd)
            os.unlink(tmp)
        except OSError as e:
            raise SweepError(f"--out {out}: cannot write in {d} ({e.strerror or e}); nothing was written") from None


def check_dir(out: Path, plan: SweepPlan, files: Mapping[str, Mapping[str, str]] | None = None) -> dict[str, Any] | None:
    """Raise SweepError unless `out` is new, empty, or holds this very sweep (same
    fingerprint); returns its manifest if it has one. Touches nothing. `files` (the current
    sha256 of the model files, clips and policies) lets a refusal say which file changed."""
    manifest_path = out / MANIFEST
    if manifest_path.exists():
        manifest = _read_json(manifest_path)
        if not isinstance(manifest, dict) or "fingerprint" not in manifest:
            raise SweepError(f"{out}: {MANIFEST} is unreadable; refusing to write here")
        if manifest["fingerprint"] != plan.fingerprint:
            changed = _changed_files(manifest, files)
            why = f" (changed since: {', '.join(changed)}; episodes are identified by file content)" if changed else ""
            raise SweepError(
                f"{out} holds the results of a different sweep (fingerprint {manifest['fingerprint'][:12]}, "
                f"this sweep {plan.fingerprint[:12]}){why}; nothing was written. Use another --out."
            )
        return manifest
    if out.exists() and not out.is_dir():
        raise SweepError(f"{out} is a file, not a results directory")
    entries = [p.name for p in out.iterdir() if p.name != LOCK] if out.exists() else []
    if entries:
        raise SweepError(
            f"{out} is not empty and holds no sweep manifest ({', '.join(sorted(entries)[:5])}); "
            "refusing to write there. Use an empty or new --out."
        )
    return None


def _prepare_dir(out: Path, plan: SweepPlan, character, run_info: dict[str, Any],
                 files: Mapping[str, Mapping[str, str]] | None = None) -> dict[str, Any]:
    """Create or check the results directory; returns the manifest (already on disk)."""
    manifest_path = out / MANIFEST
    files = dict(files) if files is not None else _files_hashes(plan, character)
    manifest = check_dir(out, plan, files)
    if manifest is not None:
        warnings = []
        for kind, now in files.items():
            # by content: a clip or policy identified by its sha256 may have moved since
            if sorted(manifest.get("files", {}).get(kind, {}).values()) != sorted(now.values()):
                changed = _changed_files(manifest, {kind: now})
                warnings.append(f"{kind} files changed since the first run of this sweep"
                                + (f": {', '.join(changed)}" if changed else ""))
        run_info["warnings"] = warnings
        if manifest.get("config") != plan.experiment:  # same episodes, data moved: record where it is now
            run_info["previous_config"] = manifest.get("config")
            manifest["config"] = plan.experiment
        if manifest.get("files") != files:
            run_info["files"] = files  # the first run's stay in manifest["files"]
        manifest.setdefault("runs", []).append(run_info)
        manifest["complete"] = False
    else:
        manifest = {
            "kind": "deficit.sweep",
            "schema": RESULT_SCHEMA_VERSION,
            "deficit_version": __version__,
            **_git_commit(),
            "fingerprint": plan.fingerprint,
            "config": plan.experiment,
            "episodes": len(plan.configs),
            "seeds": plan.seeds,
            "levels": sorted({c.level for c in plan.configs}, reverse=True),
            "groups": plan.groups_full,  # group -> muscle names (both sides), in the character's order
            "muscle_names": plan.muscle_names,
            "files": files,
            "libraries": library_versions(),
            "platform": platform.platform(),
            "start_time": run_info["start_time"],
            "end_time": None,
            "complete": False,
            "runs": [run_info],
        }
    atomic_write_json(manifest_path, manifest)
    # Rewritten on every run (same content for the same fingerprint): a run killed between the
    # two writes leaves a directory that the next run completes.
    atomic_write_json(
        out / PLAN,
        {"fingerprint": plan.fingerprint, "groups": plan.groups, "configs": [c.to_dict() for c in plan.configs]},
    )
    return manifest


# --------------------------------------------------------------------------------------------
# The sweep


@dataclass
class SweepSummary:
    out_dir: Path
    fingerprint: str
    total: int
    skipped: int  # already finished before this run
    ran: int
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

    def to_json(self) -> dict[str, Any]:
        return {
            "out_dir": str(self.out_dir),
            "fingerprint": self.fingerprint,
            "complete": self.complete,
            "total": self.total,
            "skipped": self.skipped,
            "ran": self.ran,
            "failed": self.failed,
            "retried": self.retried,
            "errored": self.errored,
            "rejected": [{"episode_id": e, "reason": r} for e, r in self.rejected],
            "interrupted": self.interrupted,
            "warnings": self.warnings,
            "wall_s": round(self.wall_s, 3),
            "run_wall_s": round(self.run_wall_s, 3),
            "sim_time_s": round(self.sim_time_s, 3),
            "tolerance": json.loads(self.tolerance.to_json(orient="records")) if self.tolerance is not None else [],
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
) -> SweepSummary:
    """Run every episode of `experiment` not yet stored in `out_dir`, storing each as it ends.

    workers     local worker processes (spawn); ignored with `scheduler`
    scheduler   Dask scheduler address 'tcp://HOST:PORT', a distributed.Client or a cluster
    episode_fn  'module:function' or a module-level function (config, *, traces) ->
                EpisodeResult; default deficit.sim.episode.run_episode
    progress    called as progress(done, total, row) after each stored episode (row None at start)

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
    fn_ref = _fn_ref(episode_fn)
    if workers < 1:
        raise SweepError(f"--workers must be >= 1, got {workers}")
    run_info = {
        "start_time": _now(),
        "end_time": None,
        **_git_commit(),
        "deficit_version": __version__,
        "workers": workers if scheduler is None else None,
        "scheduler": None if scheduler is None else str(getattr(scheduler, "scheduler_address", scheduler)),
        "episode_fn": fn_ref,
        "status": "running",
    }
    if fn_ref == DEFAULT_EPISODE_FN:
        preflight(plan, character)
    files = _files_hashes(plan, character)
    check_output_dir(out)
    check_dir(out, plan, files)  # before the lock file is created: a refused directory stays untouched
    with _dir_lock(out):
        manifest = _prepare_dir(out, plan, character, run_info, files)
        for d in (out / PARTS_DIR, out / TRACES_DIR):
            d.mkdir(exist_ok=True)
            remove_temp_files(d)
        remove_temp_files(out)
        ids = plan.episode_ids()
        done, rejected = verified_rows(out, plan.configs, traces_expected=traces, set_aside=True)
        retry = {i: r for i, r in done.items() if is_error_reason(r.get("fall_reason"))}
        if retry:
            _record_error_history(out, retry)
        rows = dict(done)  # episode_id -> row: everything stored, kept for consolidation (errors until rerun)
        todo = [c for c, i in zip(plan.configs, ids) if i not in done or i in retry]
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

        last_consolidate = time.monotonic()
        stream = None
        try:
            if todo:
                if scheduler is not None:
                    stream = run_dask(todo, fn_ref, scheduler, traces=traces, groups_full=plan.groups_full,
                                      on_ready=mark_ready)
                else:
                    stream = run_local(todo, fn_ref, workers, traces=traces, groups_full=plan.groups_full,
                                       timeout_s=episode_timeout_s, on_ready=mark_ready)
                for cfg, result, err in stream:
                    rec = _store(out, result, err, plan.groups)
                    rows[result.episode_id] = rec
                    ran += 1
                    n_done += 1
                    sim_time += float(result.sim_time_s or 0.0)
                    reason = result.fall_reason
                    if reason == REASON_DIVERGED or reason.startswith(REASON_ERROR_PREFIX):
                        failed += 1
                        errors.append((result.episode_id, f"{reason}: {err.strip().splitlines()[-1] if err else ''}"))
                    if progress:
                        progress(n_done, total, rec)
                    if time.monotonic() - last_consolidate > consolidate_every_s:
                        _write_tables(out, plan.configs, plan.groups, rows)
                        last_consolidate = time.monotonic()
        except KeyboardInterrupt:
            interrupted = True
            raise
        finally:
            if stream is not None:
                stream.close()  # stops the workers now, not when the traceback is freed
            t_end = time.perf_counter()
            df, tol = _write_tables(out, plan.configs, plan.groups, rows, finalize=True)
            n_errored = sum(1 for i in ids if i in rows and is_error_reason(rows[i].get("fall_reason")))
            complete = all(i in rows for i in ids) and n_errored == 0
            run_info["end_time"] = _now()
            run_info["ran"] = ran
            run_info["errored"] = n_errored
            run_info["status"] = "interrupted" if interrupted else ("complete" if complete else "incomplete")
            manifest["end_time"] = run_info["end_time"]
            manifest["complete"] = complete
            manifest["runs"][-1] = run_info
            atomic_write_json(out / MANIFEST, manifest)
    warnings = list(run_info.get("warnings", []))
    if rejected:
        shown = "; ".join(f"{e}: {r}" for e, r in rejected[:3]) + ("; ..." if len(rejected) > 3 else "")
        warnings.append(f"{len(rejected)} stored episode result(s) failed the resume checks and were set aside in "
                        f"{out / REJECTED_DIR} (see rejected.json there; nothing deleted), then run again: {shown}")
    if n_errored:
        warnings.append(_errored_warning(df, n_errored))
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
        failed=failed,
        interrupted=interrupted,
        wall_s=time.perf_counter() - t_start,
        run_wall_s=t_end - t_ready[0] if ran else 0.0,
        sim_time_s=sim_time,
        episodes=df,
        tolerance=tol,
        errors=errors,
        warnings=warnings + _baseline_warnings(df),
    )


def _errored_warning(df, n_errored: int) -> str:
    from collections import Counter

    reasons = Counter(r for r in df["fall_reason"] if is_error_reason(r))
    why = ", ".join(f"{r} x{n}" for r, n in sorted(reasons.items()))
    return (f"{n_errored} episode(s) ended in an error ({why}): errors are not outcomes, so these episodes count "
            "in no tolerance row (their rows are incomplete, not failed) and the sweep is not complete; rerun the "
            "same command to run them again (tracebacks in errors.json)")


def _record_error_history(out: Path, retry: Mapping[str, Mapping[str, Any]]) -> None:
    """Append the error:* results about to be run again to errors_history.json (kept for good)."""
    hist = _read_json(out / ERRORS_HISTORY)
    hist = hist if isinstance(hist, list) else []
    now = _now()
    for eid, r in retry.items():
        hist.append({"episode_id": eid, "fall_reason": r.get("fall_reason"), "error": r.get("_error", ""),
                     "finished": r.get("_finished"), "retried": now})
    atomic_write_json(out / ERRORS_HISTORY, hist)


def _baseline_warnings(df) -> list[str]:
    """Experiments that fail at 100 % strength (deficit.report.tables.baseline_failures); episodes
    that ended in an error are no outcome and do not count."""
    if df is None or len(df) == 0 or "success" not in df:
        return []
    from .report.tables import baseline_failures

    return baseline_failures(df[~df["fall_reason"].map(is_error_reason).astype(bool)])


def load_episodes(out_dir: str | os.PathLike):
    """episodes.parquet of a results directory as a DataFrame."""
    import pandas as pd

    return pd.read_parquet(Path(out_dir) / "episodes.parquet")
