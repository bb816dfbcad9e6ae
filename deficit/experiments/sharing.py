"""Episodes that simulate the same thing are simulated once.

A sweep's episodes are named by what is weakened (target, side, level), but at 100 % every target
of a seed is the same simulation: nothing is weakened (`EpisodeConfig.physics_id` leaves the labels
and the full-strength entries out). `make reproduce-thesis` sweeps eleven experiments on three
clips, so of its 600 grid episodes 110 are at 100 % and only 30 differ (3 clips x 10 seeds): the
healthy episodes, the longest of every sweep (they survive to the end), were a quarter of the
episode time of its 3-seed run (142 of 547 s, 36 episodes of which 9 differ).

`EpisodeSharing` splits a batch into the episodes to simulate (one per physics_id) and the twins
that wait for them; a twin's result is its representative's with the twin's identity fields
(`EpisodeResult.set_identity`): the same outcome, measures and traces, bit for bit, since an episode
is deterministic in its config (tests/test_sharing.py checks it on real episodes). With a cache
directory (the thesis passes one to all its sweeps), finished results are also kept there by
physics_id and the hash of the files the sweep reads (model, clips, policies), and reused by any
later sweep: the healthy ones only (nothing weakened), which are what other experiments of a clip
share, with the capacity criterion's healthy recordings (`memo`). Only the simulation's own episode function is shared: another (a test's fake) may
read the labels. Episodes that end in error:* are neither shared with a later batch nor cached
(their twins get the same error and are retried with them).
"""
from __future__ import annotations

import copy
import pickle
from pathlib import Path
from typing import Any, Callable, Sequence

from deficit.experiments.fileio import atomic_write_bytes, remove_temp_files
from deficit.experiments.tolerance import is_error_reason
from deficit.sim.records import EpisodeConfig, EpisodeResult, stable_hash

CACHE_VERSION = 1


def _healthy(config: EpisodeConfig) -> bool:
    """Nothing weakened: the episodes other sweeps of the clip share (what the cache keeps)."""
    return all(v == 1.0 for v in config.strength.values())


class EpisodeSharing:
    """One simulation per physics_id within a sweep, and (with `cache_dir`) across sweeps.

    enabled   False: every episode is simulated (a non-default episode function)
    files     the sweep's `provenance.files_hashes`: part of the cache key, so an edited muscle
              file, clip or policy is never served a result of the old one
    """

    def __init__(self, *, enabled: bool = True, cache_dir: str | Path | None = None, files: dict | None = None):
        self.enabled = enabled
        self.cache_dir = Path(cache_dir) if (cache_dir is not None and enabled) else None
        self._files = stable_hash({"version": CACHE_VERSION, "files": files or {}})[:16]
        self._waiting: dict[str, list[EpisodeConfig]] = {}
        self.shared = 0  # episodes whose result came from another's simulation
        if self.cache_dir is not None:
            self.cache_dir.mkdir(parents=True, exist_ok=True)
            remove_temp_files(self.cache_dir)

    def _path(self, pid: str) -> Path:
        return self.cache_dir / f"{pid}-{self._files}.pkl"

    def split(self, batch: Sequence[EpisodeConfig]) -> tuple[list[EpisodeConfig], list[tuple]]:
        """(configs to simulate, [(config, result, err)] ready now from the cache). The other configs
        of the batch wait for their representative (`finished`)."""
        if not self.enabled:
            return list(batch), []
        run: list[EpisodeConfig] = []
        ready: list[tuple] = []
        groups: dict[str, list[EpisodeConfig]] = {}
        for c in batch:
            groups.setdefault(c.physics_id(), []).append(c)
        for pid, cs in groups.items():
            hit = self._load(pid)
            if hit is not None:
                ready += [self._twin(hit, c) for c in cs]
                self.shared += len(cs)
                continue
            run.append(cs[0])
            if len(cs) > 1:
                self._waiting[pid] = cs[1:]
        return run, ready

    def finished(self, config: EpisodeConfig, result: EpisodeResult, err: str) -> list[tuple]:
        """The twins of a simulated episode, with its result; caches the result when it has an outcome."""
        if not self.enabled:
            return []
        pid = config.physics_id()
        twins = self._waiting.pop(pid, [])
        if self.cache_dir is not None and not is_error_reason(result.fall_reason) and _healthy(config):
            atomic_write_bytes(self._path(pid), pickle.dumps((result, err), protocol=pickle.HIGHEST_PROTOCOL))
        self.shared += len(twins)
        return [self._twin((result, err), c) for c in twins]

    def _load(self, pid: str) -> tuple[EpisodeResult, str] | None:
        hit = self._read(self._path(pid)) if self.cache_dir is not None else None
        return hit if isinstance(hit, tuple) and len(hit) == 2 and isinstance(hit[0], EpisodeResult) else None

    @staticmethod
    def _read(path: Path):
        if not path.is_file():
            return None
        try:
            return pickle.loads(path.read_bytes())
        except Exception:  # noqa: BLE001 (an unreadable entry is computed again and rewritten)
            return None

    def memo(self, kind: str, fn: Callable[[EpisodeConfig], Any]) -> Callable[[EpisodeConfig], Any]:
        """`fn` (EpisodeConfig -> a deterministic recording of it, e.g. the capacity criterion's healthy
        motion) kept in the cache by `kind` and physics_id: every experiment of a clip re-simulated the
        same healthy episode for its capacity jobs. Without a cache directory: `fn` itself."""
        if self.cache_dir is None:
            return fn

        def cached(config: EpisodeConfig):
            path = self.cache_dir / f"{kind}-{config.physics_id()}-{self._files}.pkl"
            hit = self._read(path)
            if hit is not None:
                return hit
            out = fn(config)
            atomic_write_bytes(path, pickle.dumps(out, protocol=pickle.HIGHEST_PROTOCOL))
            return out

        return cached

    @staticmethod
    def _twin(hit: tuple[EpisodeResult, str], config: EpisodeConfig) -> tuple:
        result, err = hit
        r = copy.deepcopy(result)
        r.set_identity(config)
        return config, r, err

