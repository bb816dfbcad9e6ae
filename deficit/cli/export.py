"""`deficit export`: a stored episode as OpenSim files (issue 14 §5).

    deficit export RESULTS_DIR --episode ID --format sto [-o OUT.sto]   activations (traces/<id>.parquet)
    deficit export RESULTS_DIR --episode ID --format mot [-o OUT.mot]   kinematics as Rajagopal-style
                                                                        coordinates (re-simulated)
No OpenSim needed; the files read with opensim.TimeSeriesTable (tested).
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def export(
    results_dir: Path = typer.Argument(..., help="A sweep's results directory (deficit sweep --out)."),
    episode: str = typer.Option(..., "--episode", "-e", help="Episode id (a unique prefix of >= 4 characters is enough)."),
    fmt: str = typer.Option("sto", "--format", "-f", help="sto: activations; mot: kinematics (OpenSim coordinates)."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="File to write (default ID_activations.sto / "
                                       "ID_kinematics.mot in the current directory)."),
):
    """Write a stored episode for OpenSim: its activations (.sto) or its kinematics (.mot).

    The traces hold activations only: --format mot re-simulates the episode from its stored config
    (episodes are deterministic) and maps the humanoid's joints to Rajagopal 2016 coordinates
    (hip_flexion_r, hip_adduction_r, hip_rotation_r, knee_angle_r, ankle_angle_r, ..., degrees).

    Example: deficit export results/walk --episode 9665b6c0 --format sto -o walk_activations.sto
    """
    from ..osim.export import FORMATS, ExportError, export_episode
    from ._common import fail, say, warn

    if fmt not in FORMATS:
        fail(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    if out is not None and out.suffix.lower() not in (f".{fmt}", ".sto", ".mot"):
        fail(f"--out {out}: expected a .{fmt} file")
    try:
        r = export_episode(results_dir, episode, fmt, out)
    except ExportError as e:
        fail(e)
    for w in r.warnings:
        warn(w)
    say(f"wrote {r.path}: {r.what}, {r.rows} rows x {r.columns} columns")
