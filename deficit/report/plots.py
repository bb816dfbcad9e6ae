"""Figures of a sweep, drawn with matplotlib's Agg canvas (no display, no pyplot state).

Every figure is written twice into an output folder, as <name>.png (embedded in the HTML page)
and <name>.svg (for papers); `save` returns a `Plot` record naming both.

Strength axes run from 100 % on the left to the weakest level on the right: read left to right
as "strength falls".
"""
from __future__ import annotations

import re
import textwrap
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # never open a window, also when imported before pyplot elsewhere

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib import colormaps  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from .load import Results, split_muscles  # noqa: E402
from .tables import cycle_average, level_percent, phase_wraps  # noqa: E402

STYLE = {
    "font.size": 9, "axes.titlesize": 10, "axes.labelsize": 9, "legend.fontsize": 8,
    "xtick.labelsize": 8, "ytick.labelsize": 8, "axes.grid": True, "grid.alpha": 0.3,
    "axes.spines.top": False, "axes.spines.right": False, "svg.hashsalt": "deficit",
    "svg.fonttype": "none",
}
DPI = 110  # PNG resolution: a 10 in wide figure is 1100 px, the page's content width
MAX_POINTS = 1500  # per plotted line; longer traces are decimated
BASELINE_COLOR = "#222222"
TOLERATED_COLOR = "#1f77b4"
FAILING_COLOR = "#d62728"


@dataclass
class Plot:
    """One figure on disk."""

    name: str
    title: str
    caption: str
    png: Path
    svg: Path
    section: str  # 'overview', 'traces', 'cycles', 'cost'
    motion: str


def slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_")[:120]


def experiment_label(target: str, side: str, width: int = 34) -> str:
    """'a+b+c' on a few lines, with the side when it is not both."""
    label = " + ".join(str(target).split("+"))
    if side and side != "both":
        label += f" ({side})"
    return "\n".join(textwrap.wrap(label, width)) or "?"


def _figure(width_in: float, height_in: float) -> Figure:
    fig = Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _grid(n_panels: int, ncols: int = 2, width_in: float = 10.0, row_in: float = 1.75):
    """A figure of small multiples with fixed margins (constrained layout costs as much as
    drawing for 8 panels) and room for a legend on top. Returns (fig, axes flat, nrows)."""
    ncols = ncols if n_panels > 1 else 1
    nrows = int(np.ceil(n_panels / ncols))
    height_in = 0.95 + row_in * nrows
    fig = Figure(figsize=(width_in, height_in), dpi=DPI)
    FigureCanvasAgg(fig)
    fig.subplots_adjust(left=0.065, right=0.99, bottom=0.5 / height_in,
                        top=1 - 0.6 / height_in, hspace=0.42, wspace=0.14)
    axes = np.atleast_1d(fig.subplots(nrows, ncols, sharex=True, squeeze=False)).ravel()
    return fig, axes, nrows


def save(fig: Figure, out_dir: Path, name: str, title: str, caption: str, section: str,
         motion: str) -> Plot:
    out_dir.mkdir(parents=True, exist_ok=True)
    png, svg = out_dir / f"{name}.png", out_dir / f"{name}.svg"
    # Lay out once, then freeze: constrained layout would otherwise run again for each format.
    engine = fig.get_layout_engine()
    if engine is not None:
        engine.execute(fig)
        fig.set_layout_engine("none")
    fig.savefig(png, format="png", dpi=DPI, metadata={"Software": None})
    fig.savefig(svg, format="svg", metadata={"Date": None, "Creator": None})
    return Plot(name, title, caption, png, svg, section, motion)


def _strength_axis(ax, levels: list[float]) -> None:
    pct = [lv * 100 for lv in levels]
    ax.set_xticks(pct)
    ax.set_xticklabels([level_percent(lv) for lv in levels])
    ax.set_xlim(max(pct) + 5, min(pct) - 5)  # strongest left
    ax.set_xlabel("strength (% of full f0)")


def _colors(n: int) -> list:
    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(n)]


MARKERS = "osD^vPX*<>"


def _styles(n: int) -> list[tuple]:
    """(colour, marker, x offset in % strength) per line: identical curves stay visible side by side."""
    spread = min(1.2, 6.0 / max(n, 1))
    return [(c, MARKERS[i % len(MARKERS)], (i - (n - 1) / 2) * spread)
            for i, c in enumerate(_colors(n))]


# ---------------------------------------------------------------- overview per motion

def success_heatmap(summary: pd.DataFrame, motion: str, levels: list[float], out_dir: Path) -> Plot:
    """Success fraction, experiments (rows) x levels (columns), cells annotated k/n."""
    s = summary[summary["motion"] == motion]
    exps = list(dict.fromkeys(zip(s["target"], s["side"])))
    grid = np.full((len(exps), len(levels)), np.nan)
    notes = [["—"] * len(levels) for _ in exps]
    for i, (target, side) in enumerate(exps):
        for j, level in enumerate(levels):
            at = s[(s["target"] == target) & (s["side"] == side) & np.isclose(s["level"], level)]
            if len(at):
                grid[i, j] = at["success_frac"].iloc[0]
                notes[i][j] = f"{int(at['n_success'].iloc[0])}/{int(at['n'].iloc[0])}"
    labels = [experiment_label(t, sd) for t, sd in exps]
    lines = sum(label.count("\n") + 1 for label in labels)
    with matplotlib.rc_context(STYLE | {"axes.grid": False}):
        fig = _figure(7.5, 1.1 + 0.32 * max(lines, len(exps)))
        ax = fig.add_subplot()
        cmap = colormaps["RdYlGn"].with_extremes(bad="#dddddd")
        im = ax.imshow(np.ma.masked_invalid(grid), cmap=cmap, vmin=0, vmax=1, aspect="auto")
        ax.set_xticks(range(len(levels)), [level_percent(lv) for lv in levels])
        ax.set_yticks(range(len(exps)), labels)
        ax.set_xlabel("strength (% of full f0)")
        for i in range(len(exps)):
            for j in range(len(levels)):
                value = grid[i, j]
                dark = not np.isnan(value) and (value < 0.2 or value > 0.85)
                ax.text(j, i, notes[i][j], ha="center", va="center", fontsize=8,
                        color="white" if dark else "black")
        ax.set_title(f"{motion}: fraction of seeds that succeeded")
        fig.colorbar(im, ax=ax, label="success fraction", shrink=0.9)
    return save(fig, out_dir, f"{slug(motion)}__success_heatmap", f"{motion}: success heatmap",
                "Success fraction per weakened set and strength level; cells give seeds that "
                "succeeded / episodes run (grey: not run yet).", "overview", motion)


def _band_plot(ax, s: pd.DataFrame, column: str, levels: list[float], ylabel: str,
               exps: list[tuple[str, str]]) -> None:
    for (color, marker, dx), (target, side) in zip(_styles(len(exps)), exps):
        e = s[(s["target"] == target) & (s["side"] == side)].sort_values("level", ascending=False)
        x = e["level"].to_numpy() * 100 + dx
        ax.plot(x, e[f"{column}_mean"], marker=marker, ls="-", color=color, ms=4.5, lw=1.5,
                label=experiment_label(target, side, 40))
        lo, hi = e.get(f"{column}_min"), e.get(f"{column}_max")
        if lo is not None and hi is not None:
            ax.fill_between(x, lo, hi, color=color, alpha=0.15, lw=0)
    _strength_axis(ax, levels)
    ax.set_ylabel(ylabel)


def survival_curves(summary: pd.DataFrame, motion: str, levels: list[float], out_dir: Path) -> Plot:
    """Fraction of the clip survived and success fraction against strength, one line per set."""
    s = summary[summary["motion"] == motion]
    exps = list(dict.fromkeys(zip(s["target"], s["side"])))
    with matplotlib.rc_context(STYLE):
        fig = _figure(10, 3.6 + 0.18 * len(exps))
        ax1, ax2 = fig.subplots(1, 2)
        _band_plot(ax1, s, "survival", levels, "fraction of clip survived", exps)
        ax1.set_ylim(-0.03, 1.05)
        ax1.set_title("survival (mean over seeds, band: min–max)")
        for (color, marker, dx), (target, side) in zip(_styles(len(exps)), exps):
            e = s[(s["target"] == target) & (s["side"] == side)].sort_values("level", ascending=False)
            ax2.plot(e["level"] * 100 + dx, e["success_frac"], marker=marker, ls="-", color=color,
                     ms=4.5, lw=1.5)
            if "success_lo" in e and "success_hi" in e:  # 95 % Wilson interval of the rate
                ax2.errorbar(e["level"] * 100 + dx, e["success_frac"],
                             yerr=[(e["success_frac"] - e["success_lo"]).clip(lower=0),
                                   (e["success_hi"] - e["success_frac"]).clip(lower=0)],
                             fmt="none", ecolor=color, elinewidth=1.0, capsize=2.5, alpha=0.8)
        _strength_axis(ax2, levels)
        ax2.set_ylim(-0.03, 1.05)
        ax2.set_ylabel("fraction of seeds that succeeded")
        ax2.set_title("success (bars: 95 % Wilson interval)")
        fig.legend(*ax1.get_legend_handles_labels(), loc="outside lower center",
                   ncols=min(3, len(exps)), frameon=False)
    return save(fig, out_dir, f"{slug(motion)}__survival", f"{motion}: survival vs strength",
                "Left: survived frames / clip frames (line: mean over seeds, band: range). "
                "Right: fraction of seeds that survived and achieved the motion to the end, with its 95 % "
                "Wilson score interval over the seeds.",
                "overview", motion)


def cost_curves(summary: pd.DataFrame, motion: str, levels: list[float], out_dir: Path) -> Plot | None:
    """Effort per simulated second and torque shortfall against strength."""
    s = summary[summary["motion"] == motion]
    has_effort = s["effort_rate_mean"].notna().any()
    has_short = s["shortfall_mean"].notna().any()
    if not (has_effort or has_short):
        return None
    exps = list(dict.fromkeys(zip(s["target"], s["side"])))
    with matplotlib.rc_context(STYLE):
        fig = _figure(10, 3.6 + 0.18 * len(exps))
        ax1, ax2 = fig.subplots(1, 2)
        _band_plot(ax1, s, "effort_rate", levels, "effort rate  Σa²  per simulated s", exps)
        ax1.set_title("effort (sum of squared activations)")
        _band_plot(ax2, s, "shortfall", levels, "torque shortfall", exps)
        ax2.set_title("torque shortfall (desired − realized)")
        fig.legend(*ax1.get_legend_handles_labels(), loc="outside lower center",
                   ncols=min(3, len(exps)), frameon=False)
    return save(fig, out_dir, f"{slug(motion)}__effort_shortfall",
                f"{motion}: effort and torque shortfall vs strength",
                "Effort is Σ a² dt over all muscles divided by the simulated time, so a short, failed "
                "episode is not counted as cheap; torque shortfall as recorded by the sweep "
                "(how far realized joint torques fell short of desired). Mean over seeds, band: range.",
                "cost", motion)


def fatigue_curves(fatigue: pd.DataFrame, motion: str, levels: list[float], out_dir: Path) -> Plot | None:
    """Time to failure against strength, one line per weakened set (deficit.experiments.fatigue's
    table): mean over seeds, bars min–max; levels where every seed reached the cap are open
    triangles pointing up at the cap (censored: the time is longer), partly censored ones open."""
    f = fatigue[fatigue["motion"] == motion] if len(fatigue) else fatigue
    if not len(f):
        return None
    exps = list(dict.fromkeys(zip(f["target"], f["side"])))
    with matplotlib.rc_context(STYLE):
        fig = _figure(7.5, 3.8 + 0.18 * len(exps))
        ax = fig.subplots()
        for (color, marker, dx), (target, side) in zip(_styles(len(exps)), exps):
            e = f[(f["target"] == target) & (f["side"] == side)].sort_values("level", ascending=False)
            x = e["level"].to_numpy(dtype=float) * 100 + dx
            y = e["ttf_mean_s"].to_numpy(dtype=float)
            ax.plot(x, y, ls="-", color=color, lw=1.5, label=experiment_label(target, side, 40))
            ax.errorbar(x, y, yerr=[y - e["ttf_min_s"].to_numpy(dtype=float), e["ttf_max_s"].to_numpy(dtype=float) - y],
                        fmt="none", ecolor=color, elinewidth=1.0, capsize=2.5, alpha=0.8)
            cens = e["censored"].to_numpy(dtype=int)
            seeds = e["seeds"].to_numpy(dtype=int)
            full, part, none = cens == seeds, (cens > 0) & (cens < seeds), cens == 0
            ax.plot(x[none], y[none], ls="none", marker=marker, color=color, ms=5)
            ax.plot(x[part], y[part], ls="none", marker=marker, mfc="white", mec=color, ms=6)
            ax.plot(x[full], y[full], ls="none", marker="^", mfc="white", mec=color, ms=8)
            if "ref_seeds" in e and (e["ref_seeds"] > 0).any():  # the no-fatigue reference: dashed, same colour
                ry = e["ref_ttf_mean_s"].to_numpy(dtype=float)
                ax.plot(x, ry, ls="--", color=color, lw=1.2, marker=marker, mfc="white", mec=color, ms=4,
                        label=experiment_label(target, side, 30) + ", no fatigue")
                rfull = (e["ref_censored"].to_numpy(dtype=int) == e["ref_seeds"].to_numpy(dtype=int)) & (
                    e["ref_seeds"].to_numpy(dtype=int) > 0)
                ax.plot(x[rfull], ry[rfull], ls="none", marker="^", mfc="white", mec=color, ms=8, alpha=0.6)
        cap = float(f["cap_s"].max())
        ax.axhline(cap, color="0.5", ls=":", lw=1.0)
        _strength_axis(ax, levels)
        ax.text(ax.get_xlim()[0], cap, " cap", va="bottom", ha="left", fontsize=8, color="0.4")
        ax.set_ylim(0, cap * 1.08)
        ax.set_ylabel("time to failure, s")
        ax.set_title("fatigue to failure (3CC-r): time to the first failure")
        fig.legend(*ax.get_legend_handles_labels(), loc="outside lower center", ncols=min(3, len(exps)),
                   frameon=False)
    return save(fig, out_dir, f"{slug(motion)}__fatigue", f"{motion}: time to failure vs strength",
                "Each level run with 3CC-r fatigue until its first failure (a fall or the tracking lost) or the cap "
                "(dotted). Line: mean over seeds, bars: range; filled markers: every seed failed; open markers: some "
                "seeds reached the cap (their time counts as the cap, so the mean is a lower bound); open triangles "
                "at the cap: censored, no seed failed within it. Dashed: the same episodes with fatigue off (the "
                "no-fatigue reference, same seeds, stop rule and cap), when the sweep ran them.",
                "fatigue", motion)


# ---------------------------------------------------------------- activation traces

def _decimate(t: np.ndarray, *ys: np.ndarray):
    step = max(1, int(np.ceil(len(t) / MAX_POINTS)))
    return (t[::step], *[y[::step] for y in ys])


def choose_levels(tol_row: pd.Series | None, levels: list[float]) -> list[tuple[float, str, str]]:
    """(level, role, colour): the baseline, the lowest tolerated and the first failing level."""
    chosen = [(max(levels), "baseline", BASELINE_COLOR)]
    tolerated = None if tol_row is None else tol_row.get("tolerated_level")
    failing = None if tol_row is None else tol_row.get("first_failing_level")
    if tolerated is not None and not pd.isna(tolerated) and tolerated < max(levels) - 1e-9:
        chosen.append((float(tolerated), "lowest tolerated", TOLERATED_COLOR))
    if failing is not None and not pd.isna(failing):
        chosen.append((float(failing), "first failing", FAILING_COLOR))
    if len(chosen) == 1 and len(levels) > 1:
        chosen.append((min(levels), "weakest", FAILING_COLOR))
    return chosen


def activation_traces(results: Results, motion: str, target: str, side: str,
                      tol_row: pd.Series | None, compensators: list[str], out_dir: Path,
                      max_weakened: int = 4) -> list[Plot]:
    """Time traces (one seed) and, for periodic clips, cycle averages (all seeds) of the weakened
    muscles and the top compensators, at the baseline, lowest tolerated and first failing level."""
    ep = results.episodes
    exp = ep[(ep["motion"] == motion) & (ep["target"] == target) & (ep["side"] == side)]
    if exp.empty:
        return []
    levels = sorted(ep[ep["motion"] == motion]["level"].unique(), reverse=True)
    chosen = choose_levels(tol_row, levels)
    weakened_all = split_muscles(exp.iloc[0]["muscles"])
    base_level = chosen[0][0]

    def episodes_at(level: float, seed: int | None = None) -> pd.DataFrame:
        pool = exp if level < base_level - 1e-9 else ep[(ep["motion"] == motion)]
        at = pool[np.isclose(pool["level"], level)]
        if level >= base_level - 1e-9:
            same = at[(at["target"] == target) & (at["side"] == side)]
            at = same if len(same) else at.drop_duplicates("seed")
        return at if seed is None else at[at["seed"] == seed]

    # Choose the muscles from the baseline: the most active weakened ones, plus compensators.
    wanted = list(dict.fromkeys(weakened_all + compensators))
    seeds = sorted(exp["seed"].unique())
    # Show a seed that really failed at the failing level, if one did.
    weakest = chosen[-1][0]
    failed_there = set(exp[np.isclose(exp["level"], weakest) & ~exp["success"]]["seed"])
    seeds.sort(key=lambda s: (s not in failed_there, s))
    seed, traces = None, {}
    for s in seeds:
        got = {}
        for level, _, _ in chosen:
            row = episodes_at(level, s)
            if row.empty:
                break
            tr = results.load_trace(row.iloc[0]["episode_id"], columns=wanted)
            if tr is None or tr.empty:
                break
            got[level] = (row.iloc[0], tr)
        if len(got) == len(chosen):
            seed, traces = s, got
            break
    if seed is None:
        return []
    base_trace = traces[base_level][1]
    present = [m for m in weakened_all if m in base_trace.columns]
    present.sort(key=lambda m: -float(base_trace[m].mean()))
    # Of a set of several groups, show the most active muscle of each group first.
    groups = results.groups()
    members = [set(groups.get(g, ())) for g in str(target).split("+")]
    firsts = [next((m for m in present if m in g), None) for g in members] if len(members) > 1 else []
    ordered = list(dict.fromkeys([m for m in firsts if m] + present))
    weakened = ordered[:max_weakened]
    comp = [m for m in compensators if m in base_trace.columns and m not in weakened_all]
    muscles = weakened + comp
    if not muscles:
        return []
    roles = {m: "weakened" for m in weakened} | {m: "compensating" for m in comp}

    label = experiment_label(target, side, 80).replace("\n", " ")
    name = f"{slug(motion)}__{slug(target)}__{slug(side)}"
    ncols = 2 if len(muscles) > 1 else 1
    plots = []

    with matplotlib.rc_context(STYLE):
        fig, axes, nrows = _grid(len(muscles), ncols)
        for ax, m in zip(axes, muscles):
            for level, role, color in chosen:
                row, tr = traces[level]
                if m not in tr.columns:
                    continue
                t, y = _decimate(tr["time_s"].to_numpy(), tr[m].to_numpy())
                fell = not bool(row["success"])
                text = f"{level_percent(level)} {role}"
                if fell and not pd.isna(row.get("fall_time_s")):
                    text += f" (fell at {row['fall_time_s']:.1f} s)"
                elif fell:
                    text += " (not achieved)"
                ax.plot(t, y, color=color, lw=1.1 if role == "baseline" else 1.3,
                        alpha=0.85, label=text)
                if fell and len(t):
                    ax.plot(t[-1], y[-1], "x", color=color, ms=7, mew=2)
            ax.set_title(f"{m}  —  {roles[m]}", color=FAILING_COLOR if roles[m] == "weakened" else "black",
                         loc="left")
            ax.set_ylabel("activation")
            ax.set_ylim(bottom=0)
        for ax in axes[len(muscles):]:
            ax.set_visible(False)
        for ax in axes[max(0, len(muscles) - ncols):len(muscles)]:
            ax.set_xlabel("time (s)")
            ax.xaxis.set_tick_params(labelbottom=True)
        handles, labels = axes[0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, 1.0),
                   ncols=len(chosen), frameon=False)
    plots.append(save(
        fig, out_dir, f"{name}__traces", f"{motion}, weakened {label}: activation traces (seed {seed})",
        f"Activation of the weakened muscles (red titles, the most active at full strength) and of "
        f"the muscles whose mean activation rose most (black titles), seed {seed}. × marks a fall.",
        "traces", motion))

    # Cycle averages when the clip is periodic (the baseline went through at least 2 cycles).
    if phase_wraps(base_trace["phase"].to_numpy()) < 2:
        return plots
    cmap = colormaps["plasma"]
    exp_levels = sorted(set(exp["level"]) | {base_level}, reverse=True)
    curves: dict[float, pd.DataFrame] = {}
    for level in exp_levels:
        frames = []
        for _, row in episodes_at(level).iterrows():
            tr = results.load_trace(row["episode_id"], columns=muscles)
            if tr is not None and not tr.empty and "phase" in tr.columns:
                frames.append(tr)
        if frames:
            cols = [m for m in muscles if all(m in f.columns for f in frames)]
            curves[level] = cycle_average(pd.concat(frames, ignore_index=True), cols)
    with matplotlib.rc_context(STYLE):
        fig, axes, nrows = _grid(len(muscles), ncols)
        n_weak = max(1, len(exp_levels) - 1)
        for ax, m in zip(axes, muscles):
            for i, level in enumerate(exp_levels):
                cyc = curves.get(level)
                if cyc is None or m not in cyc.columns:
                    continue
                if level >= base_level - 1e-9:
                    color, lw, text = BASELINE_COLOR, 1.8, f"{level_percent(level)} baseline"
                    ax.fill_between(cyc["cycle_pct"], cyc[m] - cyc[f"{m}__std"],
                                    cyc[m] + cyc[f"{m}__std"], color=color, alpha=0.12, lw=0)
                else:
                    color, lw, text = cmap(0.15 + 0.7 * (i - 1) / max(1, n_weak - 1)), 1.3, level_percent(level)
                ax.plot(cyc["cycle_pct"], cyc[m], color=color, lw=lw, label=text)
            ax.set_title(f"{m}  —  {roles[m]}", color=FAILING_COLOR if roles[m] == "weakened" else "black",
                         loc="left")
            ax.set_ylabel("activation")
            ax.set_xlim(0, 100)
            ax.set_ylim(bottom=0)
        for ax in axes[len(muscles):]:
            ax.set_visible(False)
        for ax in axes[max(0, len(muscles) - ncols):len(muscles)]:
            ax.set_xlabel("cycle of the clip (%)")  # by content (phase wraps), never by the clip's name
            ax.xaxis.set_tick_params(labelbottom=True)
        handles, labels = axes[0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, 1.0),
                   ncols=len(exp_levels), frameon=False)
    plots.append(save(
        fig, out_dir, f"{name}__cycles", f"{motion}, weakened {label}: activation over the cycle",
        "Activation averaged over all cycles and seeds by clip phase (0–100 % of the cycle; "
        "band: ±1 s.d. at full strength), one line per strength level.",
        "cycles", motion))
    return plots
