"""The measured walk as a reference: gait cycles, joint angles and moments per kg, EMG envelopes.

Everything here reads files (the pipeline's ik.mot / id.sto, the trial's grf_walk.mot and
emg_walk_raw.anc) and needs numpy/scipy only; `gait_report` runs the OpenSim pipeline first
(cached) and so needs OpenSim on a cold cache.

Conventions (OpenSim's, Rajagopal 2016 model): angles in degrees, hip flexion, adduction and
internal rotation positive, knee flexion positive, ankle dorsiflexion positive; ID moments are the
generalized forces along those coordinates (a negative knee moment is an extensor moment, a
negative ankle moment a plantarflexor moment, a negative hip adduction moment an abductor moment),
divided by the model's mass.

Gait cycle: right heel strike to the next right heel strike, heel strike = the right foot's
vertical ground force rising through GRF_THRESHOLD_N (toe off = falling through it). The cycle is
resampled to 101 points (0, 1, ..., 100 % of the cycle).

EMG (the ten channels of the trial, 2000 Hz): mean removed, band-pass 20-450 Hz (4th-order
Butterworth, zero phase), full-wave rectified, low-pass 6 Hz (4th order, zero phase); normalized to
each channel's peak over the whole trial; "on" where the normalized envelope is at least
EMG_ON_FRACTION. The file does not name a side; the channels are analysed over the right cycle.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .motfile import MotFormatError, MotTable, read_mot

GRF_THRESHOLD_N = 20.0
CYCLE_POINTS = 101
EMG_BAND_HZ = (20.0, 450.0)
EMG_LOWPASS_HZ = 6.0
EMG_ON_FRACTION = 0.2
EMG_MUSCLES = ("SOL", "GAS", "TA", "MH", "BF", "VL", "VM", "RF", "GMAX", "GMED")
EMG_NAMES = {
    "SOL": "soleus", "GAS": "gastrocnemius", "TA": "tibialis anterior", "MH": "medial hamstrings",
    "BF": "biceps femoris", "VL": "vastus lateralis", "VM": "vastus medialis", "RF": "rectus femoris",
    "GMAX": "gluteus maximus", "GMED": "gluteus medius",
}
# deficit name -> OpenSim coordinate (right side)
JOINTS = {
    "hip_flexion": "hip_flexion_r", "hip_adduction": "hip_adduction_r", "hip_rotation": "hip_rotation_r",
    "knee": "knee_angle_r", "ankle": "ankle_angle_r",
}
# DESIGN.md / the reference README: right side, N·m/kg, unscaled Rajagopal model, ID 0.45-1.8 s at 6 Hz
DESIGN_PEAKS_NM_PER_KG = {
    "hip_flexion_max": 0.88, "hip_flexion_min": -0.63, "hip_adduction_min": -0.80,
    "hip_rotation_max": 0.17, "hip_rotation_min": -0.17, "knee_min": -0.83, "knee_max": 0.39,
    "ankle_min": -1.68,
}
PEAK_MEANING = {
    "hip_flexion_max": "hip flexor moment", "hip_flexion_min": "hip extensor moment",
    "hip_adduction_min": "hip abductor demand", "hip_adduction_max": "hip adductor moment",
    "hip_rotation_max": "hip internal rotator moment", "hip_rotation_min": "hip external rotator moment",
    "knee_min": "knee extensor moment", "knee_max": "knee flexor moment",
    "ankle_min": "plantarflexor demand", "ankle_max": "dorsiflexor moment",
}


@dataclass
class Cycle:
    side: str
    heel_strike_s: float
    next_heel_strike_s: float
    toe_off_s: float | None

    @property
    def duration_s(self) -> float:
        return self.next_heel_strike_s - self.heel_strike_s

    def as_dict(self) -> dict:
        stance = None if self.toe_off_s is None else 100.0 * (self.toe_off_s - self.heel_strike_s) / self.duration_s
        return {"side": self.side, "heel_strike_s": round(self.heel_strike_s, 4),
                "next_heel_strike_s": round(self.next_heel_strike_s, 4),
                "toe_off_s": None if self.toe_off_s is None else round(self.toe_off_s, 4),
                "duration_s": round(self.duration_s, 4), "stance_pct": None if stance is None else round(stance, 2)}


def _crossings(t: np.ndarray, f: np.ndarray, thr: float) -> tuple[np.ndarray, np.ndarray]:
    """Times where f rises / falls through thr (linear interpolation between samples)."""
    on = f >= thr
    d = np.diff(on.astype(int))

    def at(i):
        i = np.asarray(i)
        u = (thr - f[i]) / np.where(f[i + 1] != f[i], f[i + 1] - f[i], 1.0)
        return t[i] + u * (t[i + 1] - t[i])

    return at(np.flatnonzero(d == 1)), at(np.flatnonzero(d == -1))


def detect_cycles(grf: MotTable, side: str = "r", threshold_n: float = GRF_THRESHOLD_N,
                  within_s: tuple[float, float] | None = None) -> list[Cycle]:
    """Heel strike to heel strike of one foot from the vertical ground force `ground_force_<side>_vy`,
    keeping the cycles that lie within `within_s` (the kinematics' time range)."""
    col = f"ground_force_{side}_vy"
    if not grf.has(col):
        raise MotFormatError(f"{grf.path}: no column {col!r} (vertical ground force of the {side} foot)")
    hs, to = _crossings(grf.time, grf.col(col), threshold_n)
    out = []
    for a, b in zip(hs[:-1], hs[1:]):
        if within_s is not None and (a < within_s[0] or b > within_s[1]):
            continue
        tos = to[(to > a) & (to < b)]
        out.append(Cycle({"r": "right", "l": "left"}.get(side, side), float(a), float(b),
                         float(tos[0]) if len(tos) else None))
    return out


def over_cycle(t: np.ndarray, y: np.ndarray, cyc: Cycle, n: int = CYCLE_POINTS) -> np.ndarray:
    """y(t) at n evenly spaced points from heel strike to the next heel strike."""
    tt = np.linspace(cyc.heel_strike_s, cyc.next_heel_strike_s, n)
    return np.interp(tt, t, y)


# ----------------------------------------------------------------------------------------------
# EMG


def read_anc(path: str | os.PathLike) -> tuple[np.ndarray, dict[str, np.ndarray], float]:
    """A Motion Analysis .anc analog file -> (time s, {channel: raw values}, rate Hz)."""
    path = os.fspath(path)
    with open(path, encoding="utf-8", errors="replace") as fh:
        lines = fh.read().splitlines()
    names = rate = None
    start = None
    for i, line in enumerate(lines):
        cells = line.split("\t")
        if cells and cells[0].strip() == "Name":
            names = [c.strip() for c in cells[1:] if c.strip()]
        elif cells and cells[0].strip() == "Rate" and names:
            rate = float(cells[1])
        elif names and rate and cells and cells[0].strip() and cells[0].strip()[0].isdigit() or (
                names and rate and cells[0].strip().startswith("-")):
            start = i
            break
    if names is None or rate is None or start is None:
        raise MotFormatError(f"{path}: not an .anc analog file (no Name/Rate header or no data)")
    rows = [ln.split() for ln in lines[start:] if ln.strip()]
    data = np.asarray([[float(v) for v in r[:len(names) + 1]] for r in rows if len(r) >= len(names) + 1])
    return data[:, 0], {n: data[:, k + 1] for k, n in enumerate(names)}, rate


def emg_envelope(raw: np.ndarray, rate_hz: float, band_hz=EMG_BAND_HZ, lowpass_hz=EMG_LOWPASS_HZ) -> np.ndarray:
    """Band-pass, rectify, low-pass (zero-phase Butterworth, 4th order each); same units as raw."""
    from scipy.signal import butter, sosfiltfilt

    x = np.asarray(raw, dtype=float) - float(np.mean(raw))
    hi = min(band_hz[1], 0.45 * rate_hz)
    x = sosfiltfilt(butter(4, [band_hz[0], hi], btype="band", fs=rate_hz, output="sos"), x)
    x = np.abs(x)
    return sosfiltfilt(butter(4, lowpass_hz, btype="low", fs=rate_hz, output="sos"), x)


def on_intervals(on: np.ndarray, pct: np.ndarray) -> list[list[float]]:
    out, k = [], 0
    while k < len(on):
        if on[k]:
            j = k
            while j + 1 < len(on) and on[j + 1]:
                j += 1
            out.append([float(pct[k]), float(pct[j])])
            k = j + 1
        else:
            k += 1
    return out


def emg_over_cycle(anc: Path, cyc: Cycle, n: int = CYCLE_POINTS) -> dict:
    t, ch, rate = read_anc(anc)
    pct = np.linspace(0.0, 100.0, n)
    out = {}
    for m in EMG_MUSCLES:
        if m not in ch:
            continue
        env = emg_envelope(ch[m], rate)
        edge = int(0.05 * rate)  # filter transients at the file's ends do not set the peak
        peak = float(env[edge:-edge].max()) if len(env) > 4 * edge else float(env.max())
        e = over_cycle(t, env / peak, cyc, n)
        on = e >= EMG_ON_FRACTION
        out[m] = {"name": EMG_NAMES[m], "envelope": [round(float(v), 4) for v in e],
                  "on": [bool(v) for v in on], "on_intervals_pct": on_intervals(on, pct),
                  "peak_pct": float(pct[int(np.argmax(e))]), "mean": round(float(e.mean()), 4)}
    return out


# ----------------------------------------------------------------------------------------------
# the report


def peaks(moments: dict[str, np.ndarray]) -> dict[str, float]:
    out = {}
    for j, v in moments.items():
        out[f"{j}_max"] = float(np.max(v))
        out[f"{j}_min"] = float(np.min(v))
    return out


def kinetics_over_cycles(ik: MotTable, idt: MotTable, mass_kg: float, cycles: list[Cycle]) -> dict:
    """Mean over the cycles of the right-side angles (deg) and moments (N·m/kg), 101 points each."""
    deg = 1.0 if ik.in_degrees in (None, True) else 180.0 / np.pi
    ang = {j: np.mean([over_cycle(ik.time, ik.col(c) * deg, cy) for cy in cycles], axis=0) for j, c in JOINTS.items()}
    mom = {j: np.mean([over_cycle(idt.time, idt.col(f"{c}_moment") / mass_kg, cy) for cy in cycles], axis=0)
           for j, c in JOINTS.items()}
    return {"angles_deg": ang, "moments_nm_per_kg": mom}


def window_peaks(idt: MotTable, mass_kg: float, t0: float | None = None, t1: float | None = None) -> dict:
    k = np.ones(len(idt.time), bool)
    if t0 is not None:
        k &= idt.time >= t0 - 1e-9
    if t1 is not None:
        k &= idt.time <= t1 + 1e-9
    return peaks({j: idt.col(f"{c}_moment")[k] / mass_kg for j, c in JOINTS.items()})


def _r(x, nd=4):
    if isinstance(x, dict):
        return {k: _r(v, nd) for k, v in x.items()}
    if isinstance(x, np.ndarray):
        return [round(float(v), nd) for v in x]
    if isinstance(x, float):
        return round(x, nd)
    return x


def gait_report(ref=None, cache=None, reproduce: bool = True) -> dict:
    """Run (or read from the cache) the OpenSim pipeline and build the gait report as a JSON-able dict."""
    import time

    from . import reference_dir
    from .pipeline import run_pipeline

    t_start = time.perf_counter()
    ref = reference_dir(ref)
    walk = ref / "walk"
    res = run_pipeline(ref, cache)
    ik, idt = read_mot(res.ik_mot), read_mot(res.id_sto)
    grf = read_mot(walk / "grf_walk.mot")
    span = (float(idt.time[0]), float(idt.time[-1]))
    cycles = detect_cycles(grf, "r", within_s=span)
    if not cycles:
        raise MotFormatError(f"{walk / 'grf_walk.mot'}: no complete right gait cycle within {span[0]:.2f}-{span[1]:.2f} s")
    kin = kinetics_over_cycles(ik, idt, res.mass_kg, cycles)
    pk = peaks(kin["moments_nm_per_kg"])
    report = {
        "source": {"reference": str(ref), "model": "Rajagopal2016.osim (scaled to the subject)",
                   "trial": "walk/motion_capture_walk.trc, grf_walk.mot, emg_walk_raw.anc",
                   "pipeline": res.info, "cache_dir": str(res.dir), "cached": res.cached},
        "conventions": {
            "side": "right", "angles": "deg; hip flexion/adduction/internal rotation, knee flexion, ankle "
                                      "dorsiflexion positive (OpenSim coordinates of the model)",
            "moments": "N·m/kg along the same coordinates (ID generalized forces / model mass)",
            "cycle": f"right heel strike to right heel strike, vertical GRF threshold {GRF_THRESHOLD_N:g} N, "
                     f"{CYCLE_POINTS} points",
            "emg": f"band-pass {EMG_BAND_HZ[0]:g}-{EMG_BAND_HZ[1]:g} Hz, rectified, low-pass {EMG_LOWPASS_HZ:g} Hz; "
                   f"normalized to the trial's peak; on at >= {EMG_ON_FRACTION:g}",
        },
        "mass_kg": res.mass_kg,
        "cycles": [c.as_dict() for c in cycles],
        "cycle_pct": list(range(CYCLE_POINTS)),
        "angles_deg": _r(kin["angles_deg"], 3),
        "moments_nm_per_kg": _r(kin["moments_nm_per_kg"], 4),
        "peaks_nm_per_kg": _r(pk, 4),
        "emg": emg_over_cycle(walk / "emg_walk_raw.anc", cycles[0]),
    }
    if reproduce:
        un = run_pipeline(ref, cache, variant="unscaled")
        t0, t1 = un.info["id_time_range_s"]
        got = window_peaks(read_mot(un.id_sto), un.mass_kg, t0, t1)
        report["design_check"] = {
            "what": "DESIGN.md's numbers: unscaled model with the subject's marker set, ID over "
                    f"{t0:g}-{t1:g} s at 6 Hz (peaks over that window)",
            "design": DESIGN_PEAKS_NM_PER_KG,
            "measured": {k: round(got[k], 4) for k in DESIGN_PEAKS_NM_PER_KG},
            "max_abs_diff": round(max(abs(got[k] - v) for k, v in DESIGN_PEAKS_NM_PER_KG.items()), 4),
            "marker_rms_m": un.info.get("ik_marker_rms_m"),
        }
    report["seconds"] = round(time.perf_counter() - t_start, 2)
    return report
