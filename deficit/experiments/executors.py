"""Executors: where episodes run. Each yields (config, result, error text) as episodes finish.

    run_local(configs, fn_ref, workers)      spawned worker processes on this machine
    run_dask(configs, fn_ref, scheduler)     a Dask cluster (address, Client or cluster object)

An episode function is 'module:function' (config, *, traces) -> EpisodeResult, default
DEFAULT_EPISODE_FN; `execute_episode` runs one and never raises (an exception becomes a failure
'diverged' or 'error:<Type>'). Workers return results: only the sweep's own process writes files.
A new executor is one more generator with this signature.
"""
from __future__ import annotations

import contextlib
import importlib
import math
import os
import signal
import sys
import time
import traceback
from collections import deque
from typing import Any, Callable, Mapping, Sequence

from deficit.experiments.errors import SweepError
from deficit.sim.records import (
    REASON_DIVERGED,
    REASON_ERROR_PREFIX,
    EpisodeConfig,
    EpisodeResult,
    failure_result,
    group_activation_from_traces,
    numeric_fields_finite,
)

DEFAULT_EPISODE_FN = "deficit.sim.episode:run_episode"


def resolve_ref(ref: str | Callable) -> Callable:
    if callable(ref):
        return ref
    mod, _, qual = ref.partition(":")
    obj: Any = importlib.import_module(mod)
    for part in qual.split("."):
        obj = getattr(obj, part)
    return obj


def episode_fn_ref(fn: str | Callable | None) -> str:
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
        result = resolve_ref(fn)(config, traces=traces)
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
def single_thread_env():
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
        fn = resolve_ref(fn_ref)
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


class _Slot:
    def __init__(self, ctx, fn_ref: str):
        self.parent, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, fn_ref), daemon=True)
        with single_thread_env():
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


class LocalWorkers:
    """Worker processes kept for several batches (`run_local(..., pool=...)`): a sweep's grid and its
    refinement rounds, or every sweep of `make reproduce-thesis`, start their workers once (each start
    is an interpreter, the imports and the compiled kernels: ~2 s of CPU) and keep their per-process
    caches (resampled clips). A worker only ever runs one episode at a time, so what it ran before
    changes nothing in an episode (tests/test_sweep.py compares with fresh workers). Close it (or use
    it as a context manager) to stop them."""

    def __init__(self, fn_ref: str):
        import multiprocessing as mp

        self.fn_ref = fn_ref
        self.ctx = mp.get_context("spawn")
        self.slots: list[_Slot] = []
        self.started = 0  # worker processes started in all (respawns included)

    def take(self, n: int) -> list["_Slot"]:
        """The first n workers, started if there are fewer."""
        while len(self.slots) < n:
            self.slots.append(self.new_slot())
        return self.slots[:n]

    def new_slot(self) -> "_Slot":
        self.started += 1
        return _Slot(self.ctx, self.fn_ref)

    def replace(self, old: "_Slot", new: "_Slot") -> None:
        self.slots = [new if s is old else s for s in self.slots]

    def discard(self, slot: "_Slot") -> None:
        slot.stop()
        self.slots = [s for s in self.slots if s is not slot]

    def close(self) -> None:
        for s in self.slots:
            s.stop()
        self.slots = []

    def __enter__(self) -> "LocalWorkers":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def run_local(
    configs: Sequence[EpisodeConfig],
    fn_ref: str,
    workers: int,
    *,
    traces: bool = True,
    groups_full: Mapping[str, Sequence[str]] | None = None,
    timeout_s: float | None = None,
    on_ready: Callable[[], None] | None = None,
    pool: LocalWorkers | None = None,
):
    """Run configs in `workers` spawned processes; yields (config, result, error) as they finish.

    A worker that dies (segfault, OOM kill) or exceeds `timeout_s` records its episode as
    'error:WorkerDied' / 'error:Timeout' and is replaced. With `pool` (for `fn_ref`), its workers are
    used and stay running afterwards, except those stopped in the middle of an episode (an interrupt)."""
    from multiprocessing.connection import wait

    if pool is not None and pool.fn_ref != fn_ref:
        raise ValueError(f"run_local: the pool runs {pool.fn_ref}, not {fn_ref}")
    own = pool is None
    if own:
        pool = LocalWorkers(fn_ref)
    todo = deque(configs)
    n = max(1, min(workers, len(todo)))
    slots = pool.take(n)
    respawns = 0
    announced = False
    try:
        while todo or any(s.config is not None for s in slots):
            if not announced and all(x.ready for x in slots):  # workers kept from an earlier batch
                announced = True
                if on_ready:
                    on_ready()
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
                    slots[i] = pool.new_slot()
                    pool.replace(s, slots[i])
    finally:
        for s in slots:
            s.config = None if not s.proc.is_alive() else s.config
            if own or s.config is not None or not s.proc.is_alive():
                pool.discard(s)  # (a worker stopped in the middle of an episode is not reused)
        if own:
            pool.close()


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
