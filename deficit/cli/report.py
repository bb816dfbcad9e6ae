"""`deficit report RESULTS_DIR [-o report.html] [--json] [--gait] [--compare OTHER]`: thin wrapper of
deficit.report.html (--gait: deficit.report.gait's section, the healthy walk beside OpenSim's measured one;
--compare: deficit.report.across's section, the same experiment on another model)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from . import _common as C
from ._common import fail

HTML_SUFFIXES = (".html", ".htm")


def report_path(results_dir: Path, output: Optional[Path]) -> Path:
    """Where the report goes: -o FILE.html as given; -o DIR (an existing directory) -> DIR/report.html;
    no -o -> RESULTS_DIR/report.html. Fails (exit 2) naming the path when it cannot be written there,
    before anything is read or written."""
    if output is None:
        dest = results_dir / "report.html"
        if results_dir.is_dir():
            C.output_file(dest, "", suffixes=HTML_SUFFIXES, what="report file",
                          hint="the default place; give -o to write the report elsewhere")
    else:
        dest = output / "report.html" if output.is_dir() else output
        C.output_file(dest, "-o", suffixes=HTML_SUFFIXES, what="file")
    files_dir = dest.parent / f"{dest.stem}_files"
    if files_dir.exists() and not files_dir.is_dir():
        fail(f"{files_dir}: is a file; the report's figures and tables go in a directory of that name "
             f"(move the file, or choose another name than {dest.name})")
    return dest


def report(
    results_dir: Path = typer.Argument(
        ..., help="A sweep's results directory (complete or still running); only read, unless the report "
                  "goes in it (the default).",
        file_okay=False, dir_okay=True,
    ),
    output: Optional[Path] = typer.Option(
        None, "-o", "--output",
        help="HTML file to write (.html), or an existing directory to write report.html in (default: "
             "RESULTS_DIR/report.html); figures (PNG, SVG) and CSV tables go to <stem>_files/ beside it. "
             "Missing parent directories are created.",
    ),
    json_output: bool = typer.Option(
        False, "--json", help="Print a JSON summary (paths, figures, tolerance rows) to stdout.",
    ),
    gait: bool = typer.Option(
        False, "--gait", help="Add the section 'Healthy walk vs a measured walk (OpenSim)': the results' 100 % "
                              "walk episode re-simulated (else the built-in walk, 10 s, seed 0) beside the measured "
                              "trial (moments, activations vs EMG, `deficit validate walk`'s numbers, in --json under "
                              "'gait'). The measured side needs OpenSim and the shared reference; without them deficit's "
                              "moments are drawn alone and the section says 'reference unavailable'.",
    ),
    ref: Optional[Path] = typer.Option(None, "--ref", help="With --gait: the OpenSim reference folder (default "
                                       "$DEFICIT_OPENSIM_REF or ../shared/reference/opensim)."),
    cache: Optional[Path] = typer.Option(None, "--cache", help="With --gait: the OpenSim cache folder (default "
                                         "$DEFICIT_OPENSIM_CACHE or ~/.cache/deficit/opensim)."),
    compare: Optional[Path] = typer.Option(
        None, "--compare", file_okay=False, dir_okay=True,
        help="The results directory of the same experiment (same motion, weakened sets, sides, levels) on another "
             "model (e.g. a sweep with --model mass:PATH): adds the section 'Across models' (both models' thresholds, "
             "agree/differ within one step, each group's capacity ratio = its isometric capacity / the clip's demand, "
             "and the ratio of the two), across_models.csv, and --json key 'across_models'."),
) -> None:
    """Build a self-contained HTML report from stored sweep results (never re-simulates).

    Tolerance tables, success heatmaps, survival/effort/torque-shortfall curves, activation traces of the weakened and compensating muscles (cycle-averaged for periodic clips), a compensation ranking, and the run manifest.

    Example:  deficit report results/walk_gmed -o walk_gmed.html
    """
    from ..report.html import render_report

    dest = report_path(results_dir, output)
    extra, section = None, None
    if gait:
        from ..osim.walk_section import gait_section

        if not results_dir.is_dir():
            fail(f"{results_dir}: no such results directory")
        section = gait_section(results_dir, dest, ref=ref, cache=cache)
        extra = [section.as_extra()]
    from ..experiments.across_models import SameExperimentError

    if compare is not None and not compare.is_dir():
        fail(f"--compare {compare}: no such results directory")
    try:
        out = render_report(results_dir, dest, extra_sections=extra, compare=compare)
    except SameExperimentError as exc:
        fail(f"--compare {compare}: {exc}")
    except FileNotFoundError as exc:
        fail(C.os_error_message(exc) if exc.filename else str(exc).strip('"'))
    except OSError as exc:
        fail(C.os_error_message(exc))
    if section is not None:
        out.summary["gait"] = _finite(section.data) if section.data is not None else {"unavailable": section.note}
    if json_output:
        typer.echo(json.dumps(out.summary, indent=2))
        return
    s = out.summary
    C.say(f"wrote {out.html} ({s['status']} sweep: {s['episodes']} episodes, "
          f"{s['experiments']} experiments, {len(out.figures)} figures in {out.files_dir})")
    for warning in s["warnings"]:
        C.warn(warning)
    if section is not None:
        C.say(f"gait section: {section.note}")


def _finite(x):
    """NaN -> None (JSON null), as `deficit validate --json` writes them."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    if isinstance(x, float) and x != x:
        return None
    return x
