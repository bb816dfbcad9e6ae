"""Crash-safe files: atomic writes, leftovers of killed writers, the trace file format.

Every file of a results directory is written through `atomic_write_bytes` (temporary file in the
same directory, fsync, `os.replace`), so a reader sees either the old complete file or the new
complete file, never a partial one — also after SIGKILL. Temporary files start with "." and are
never read.

Traces (traces/<episode_id>.parquet): `time_s`, `phase` and one float32 activation column per
muscle (result schema version 1, deficit.sim.records); `write_traces` returns the sha256 stored
with the episode's row.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from deficit.sim.records import RESULT_SCHEMA_VERSION, EpisodeTraces


def _file_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


FILE_MODE = _file_mode()  # what open() would give; mkstemp alone would make files 0600


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write `data` to `path` so that no reader ever sees a partial file.

    The temporary file lives in the same directory (os.replace is atomic only within one file
    system) and starts with "." so directory scans skip it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), FILE_MODE)
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False, allow_nan=True, default=str) + "\n")


def atomic_write_csv(path: str | os.PathLike, df) -> None:
    atomic_write_text(path, df.to_csv(index=False, na_rep="NaN"))


def atomic_write_parquet(path: str | os.PathLike, table_or_df) -> str:
    """Write a parquet file atomically; returns the sha256 of the bytes written."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = table_or_df
    if not isinstance(table, pa.Table):
        table = pa.Table.from_pandas(table_or_df, preserve_index=False)
    buf = io.BytesIO()
    pq.write_table(table, buf)
    data = buf.getvalue()
    atomic_write_bytes(path, data)
    return hashlib.sha256(data).hexdigest()


def remove_temp_files(directory: str | os.PathLike) -> int:
    """Delete temporary files left by a killed writer; returns how many."""
    n = 0
    d = Path(directory)
    if not d.is_dir():
        return 0
    for p in d.iterdir():
        if p.name.startswith(".") and p.name.endswith(".tmp") and p.is_file():
            p.unlink(missing_ok=True)
            n += 1
    return n


def read_json(path: Path) -> Any | None:
    """The JSON in `path`, or None when it is missing or unreadable."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


# --------------------------------------------------------------------------------------------
# Traces


def traces_table(traces: EpisodeTraces, episode_id: str = ""):
    """pyarrow Table: time_s, phase, then one float32 column per muscle."""
    import pyarrow as pa

    arrays = [pa.array(traces.time_s, pa.float64()), pa.array(traces.phase, pa.float64())]
    names = ["time_s", "phase"]
    for j, m in enumerate(traces.muscle_names):
        if m in ("time_s", "phase"):
            raise ValueError(f"traces: muscle named {m!r} clashes with a trace column")
        arrays.append(pa.array(np.ascontiguousarray(traces.activations[:, j]), pa.float32()))
        names.append(m)
    meta = {b"deficit.episode_id": episode_id.encode(), b"deficit.schema": str(RESULT_SCHEMA_VERSION).encode()}
    return pa.Table.from_arrays(arrays, names=names).replace_schema_metadata(meta)


def write_traces(path: str | os.PathLike, traces: EpisodeTraces, episode_id: str = "") -> str:
    """Write the trace file atomically; returns the sha256 of its bytes (stored with the row, so
    that a trace deleted, truncated or replaced later is noticed)."""
    return atomic_write_parquet(path, traces_table(traces, episode_id))


def read_traces(path: str | os.PathLike) -> EpisodeTraces:
    import pyarrow.parquet as pq

    t = pq.read_table(path)
    names = [n for n in t.column_names if n not in ("time_s", "phase")]
    if names:
        act = np.stack([t.column(n).to_numpy() for n in names], axis=1).astype(np.float32)
    else:
        act = np.zeros((t.num_rows, 0), np.float32)
    return EpisodeTraces(
        time_s=t.column("time_s").to_numpy(),
        phase=t.column("phase").to_numpy(),
        activations=act,
        muscle_names=names,
    )
