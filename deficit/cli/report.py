"""`deficit report RESULTS_DIR [-o report.html] [--json]`: thin wrapper of deficit.report.html."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer


def report(
    results_dir: Path = typer.Argument(
        ..., help="A sweep's results directory (complete or still running).",
        file_okay=False, dir_okay=True,
    ),
    output: Optional[Path] = typer.Option(
        None, "-o", "--output",
        help="HTML file to write (default: RESULTS_DIR/report.html); figures (PNG, SVG) and "
             "CSV tables go to <stem>_files/ beside it.",
    ),
    json_output: bool = typer.Option(
        False, "--json", help="Print a JSON summary (paths, figures, tolerance rows) to stdout.",
    ),
) -> None:
    """Build a self-contained HTML report from stored sweep results (never re-simulates).

    Tolerance tables, success heatmaps, survival/effort/torque-shortfall curves, activation traces of the weakened and compensating muscles (cycle-averaged for periodic clips), a compensation ranking, and the run manifest.

    Example:  deficit report results/walk_gmed -o walk_gmed.html
    """
    from ..report.html import render_report

    try:
        out = render_report(results_dir, output)
    except FileNotFoundError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(code=2) from exc
    if json_output:
        typer.echo(json.dumps(out.summary, indent=2))
        return
    s = out.summary
    typer.echo(f"wrote {out.html} ({s['status']} sweep: {s['episodes']} episodes, "
               f"{s['experiments']} experiments, {len(out.figures)} figures in {out.files_dir})")
    for warning in s["warnings"]:
        typer.echo(f"warning: {warning}", err=True)
