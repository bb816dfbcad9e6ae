"""`deficit validate ...`: deficit checked against OpenSim (issue 14).

    deficit validate gait [--json]      the measured walk through OpenSim (scale, IK, ID; cached):
                                        gait cycle, joint angles and moments per kg, EMG envelopes
    deficit validate muscles [--json]   the Rajagopal model's moment arms and max isometric joint
                                        torques beside the humanoid's (the anatomy oracle)
    deficit validate walk [--json]      deficit's healthy walk beside the measured one: joint
                                        moments per kg and activations vs EMG over the gait cycle
    deficit validate capacity [--json]  OpenSim Static Optimization with reserves per weakened group

Both need OpenSim (`pip install 'deficit[opensim]'`) and the shared reference folder; without
either they end with one line and exit code 2.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

app = typer.Typer(help="Check deficit against OpenSim: the measured walk (gait) and the Rajagopal "
                       "model's muscles (muscles).", no_args_is_help=True)

_REF_HELP = ("The OpenSim reference folder (Rajagopal2016.osim, walk/); default $DEFICIT_OPENSIM_REF "
             "or ../shared/reference/opensim beside the repository.")


def _dump(obj) -> str:
    def safe(x):
        if isinstance(x, dict):
            return {k: safe(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [safe(v) for v in x]
        if isinstance(x, float) and x != x:
            return None
        return x

    return json.dumps(safe(obj), indent=1, default=float)


@app.command("gait")
def gait_cmd(
    as_json: bool = typer.Option(False, "--json", help="Print every number (cycle as 101 points) as JSON."),
    ref: Optional[Path] = typer.Option(None, "--ref", help=_REF_HELP),
    cache: Optional[Path] = typer.Option(None, "--cache", help="Cache folder for OpenSim results "
                                         "(default $DEFICIT_OPENSIM_CACHE or ~/.cache/deficit/opensim)."),
    no_check: bool = typer.Option(False, "--no-check", help="Skip the second (unscaled) pipeline that "
                                  "reproduces DESIGN.md's peak moments."),
):
    """The measured walk through OpenSim: right gait cycle, joint angles and moments per kg, EMG.

    Example: deficit validate gait --json > walk_reference.json
    """
    from deficit.osim import require_opensim
    from deficit.osim.gait import JOINTS, PEAK_MEANING, gait_report

    from ._common import say

    require_opensim()  # one line (exit 2) without it, before any work
    r = gait_report(ref, cache, reproduce=not no_check)
    if as_json:
        typer.echo(_dump(r))
        return
    info = r["source"]["pipeline"]
    say(f"OpenSim {info['opensim']} pipeline ({'cached' if r['source']['cached'] else 'ran'}: "
        + ", ".join(f"{k} {v:g} s" for k, v in info["seconds"].items())
        + f"), marker RMS {100 * (info.get('ik_marker_rms_m') or float('nan')):.1f} cm, mass {r['mass_kg']:.2f} kg; "
        f"results in {r['source']['cache_dir']}")
    for c in r["cycles"]:
        say(f"cycle ({c['side']}): heel strike {c['heel_strike_s']:.3f} s -> {c['next_heel_strike_s']:.3f} s "
            f"({c['duration_s']:.3f} s), toe off {c['toe_off_s']:.3f} s, stance {c['stance_pct']:.1f} %")
    say("joint (right)        angle range deg      moment min / max N·m/kg")
    for j in JOINTS:
        a = r["angles_deg"][j]
        say(f"  {j:<16} {min(a):7.1f} .. {max(a):6.1f}      {r['peaks_nm_per_kg'][j + '_min']:+.3f} / "
            f"{r['peaks_nm_per_kg'][j + '_max']:+.3f}")
    say("peaks: " + ", ".join(f"{PEAK_MEANING[k]} {v:+.2f}" for k, v in r["peaks_nm_per_kg"].items()
                              if k in ("hip_flexion_max", "hip_flexion_min", "hip_adduction_min", "knee_min", "ankle_min")))
    if "design_check" in r:
        d = r["design_check"]
        say(f"DESIGN.md check ({d['what']}): max |diff| {d['max_abs_diff']:.3f} N·m/kg  "
            + ", ".join(f"{k} {v:+.3f}" for k, v in d["measured"].items()))
    say("EMG (on = envelope >= 0.2 of the trial's peak; % of the cycle):")
    for m, e in r["emg"].items():
        on = ", ".join(f"{a:g}-{b:g}" for a, b in e["on_intervals_pct"]) or "never"
        say(f"  {m:<5} {e['name']:<20} peak at {e['peak_pct']:5.1f} %   on {on}")
    say(f"({r['seconds']:.1f} s)")


@app.command("muscles")
def muscles_cmd(
    as_json: bool = typer.Option(False, "--json", help="Print every number as JSON."),
    ref: Optional[Path] = typer.Option(None, "--ref", help=_REF_HELP),
):
    """Moment arms and max isometric joint torque: the Rajagopal model (OpenSim) vs the humanoid.

    Example: deficit validate muscles --json
    """
    from deficit.osim import require_opensim
    from deficit.osim.oracle import compare, format_table

    from ._common import say

    require_opensim()
    r = compare(ref)
    if as_json:
        typer.echo(_dump(r))
        return
    for line in format_table(r):
        say(line)


@app.command("walk")
def walk_cmd(
    as_json: bool = typer.Option(False, "--json", help="Print every number (cycles as 101 points) as JSON."),
    seed: int = typer.Option(0, "--seed", help="Seed of deficit's walk (an integer >= 0)."),
    duration: float = typer.Option(10.0, "--duration", help="Simulated seconds of deficit's walk (cycles after "
                                   "the first second are averaged; > 1.5, at most 600)."),
    ref: Optional[Path] = typer.Option(None, "--ref", help=_REF_HELP),
    cache: Optional[Path] = typer.Option(None, "--cache", help="Cache folder for OpenSim results "
                                         "(default $DEFICIT_OPENSIM_CACHE or ~/.cache/deficit/opensim)."),
):
    """deficit's healthy walk (100 %) beside the measured trial: per joint the RMS difference of the
    gait-cycle moments (N·m/kg) and the share of the cycle within ±0.35 N·m/kg; per EMG channel the
    on/off agreement and overlap and the correlation of our activations with the envelope.

    Example: deficit validate walk --duration 10 --json > walk_vs_measured.json
    """
    from deficit.osim import require_opensim
    from deficit.osim.walk import format_walk, walk_report

    from ._common import fail, finite_number, say

    if seed < 0:
        fail(f"--seed {seed}: expected an integer >= 0")
    finite_number(duration, "--duration", low=1.5, low_open=True, high=600.0, what="duration in s")
    require_opensim()
    r = walk_report(ref, cache, seed=seed, duration_s=duration)
    if as_json:
        typer.echo(_dump(r))
    else:
        for line in format_walk(r):
            say(line)
        say(f"({r['seconds'].get('total', r['seconds'].get('simulation', 0)):.1f} s)")
    if "error" in r:
        raise typer.Exit(1)


@app.command("capacity")
def capacity_cmd(
    as_json: bool = typer.Option(False, "--json", help="Print every number as JSON."),
    ref: Optional[Path] = typer.Option(None, "--ref", help=_REF_HELP),
    cache: Optional[Path] = typer.Option(None, "--cache", help="Cache folder for OpenSim results "
                                         "(default $DEFICIT_OPENSIM_CACHE or ~/.cache/deficit/opensim)."),
    step: int = typer.Option(4, "--step", help="Solve every STEP-th frame of the 100 Hz IK (1: all; 4: the "
                             "default, 25 Hz)."),
):
    """OpenSim's Static Optimization as an external capacity check: per walking group (both sides),
    the first strength level (80, 60, 40, 20 %) at which SO needs reserve moments with an RMS over the
    gait cycle above 5 % of the healthy peak joint moment. Cached per run; cold: a few minutes.

    Example: deficit validate capacity --json > so_capacity.json
    """
    from deficit.osim import require_opensim
    from deficit.osim.capacity import capacity_report, format_capacity

    from ._common import fail, say

    if not 1 <= step <= 20:
        fail(f"--step {step}: expected an integer from 1 to 20")
    require_opensim()

    def progress(row):
        if not as_json:
            g = row["group"] or "healthy"
            cached = " [cached]" if row["cached"] else f", {row['seconds']:.0f} s"
            say(f"  SO {g} {100 * row['level']:.0f} %: reserve RMS {100 * row['max_ratio']:.2f} % of peak "
                f"({row['worst_coordinate']}){cached}")

    r = capacity_report(ref, cache, step=step, progress=progress)
    if as_json:
        typer.echo(_dump(r))
        return
    for line in format_capacity(r):
        say(line)
