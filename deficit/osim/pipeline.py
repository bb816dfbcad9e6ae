"""The shared walking trial through OpenSim: scale, inverse kinematics, inverse dynamics.

Inputs are the shared reference folder (read-only): `Rajagopal2016.osim` and `walk/` (README
there). OpenSim's tools resolve the paths of a setup file relative to that file, so the setup
files are read, their paths made absolute and their outputs pointed into a work folder, and the
modified copies written there; nothing is written next to the shared files.

Steps (what the example pipeline of the trial does, with the subject's own files):
    scale   ScaleTool: the generic model with the pre-scale marker set
            (`markerset_walk_preScale.xml`), scaled by the subject's scale factors
            (`scaleSet_applied_walk.xml`, manual scaling), markers placed on the static trial
            (`static_walk_1.trc`, 0-0.1 s); mass kept at the generic model's (75.337 kg)
    ik      InverseKinematicsTool (`ik_setup_walk.xml`) on `motion_capture_walk.trc`, whole trial
    id      InverseDynamicsTool (`id_setup_walk.xml`) on the IK result with the measured forces
            (`grf_walk.xml`, three plates combined per foot), coordinates low-passed at 6 Hz,
            over the whole IK time range (the setup's 0.45-1.8 s window misses the first right
            heel strike at 0.27 s)

Results are cached by the SHA-256 of every input file plus this module's PIPELINE_VERSION and the
OpenSim version: <cache>/<hash16>/ holds scaled.osim, ik.mot, id.sto, and done.json.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import tempfile
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

from deficit._quiet import quiet_c_stdout

from . import cache_root, reference_dir, require_opensim

PIPELINE_VERSION = "1"
MODEL_FILE = "Rajagopal2016.osim"
WALK_FILES = (
    "scale_setup_walk.xml", "markerset_walk_preScale.xml", "scaleSet_applied_walk.xml", "static_walk_1.trc",
    "ik_setup_walk.xml", "motion_capture_walk.trc", "id_setup_walk.xml", "grf_walk.xml", "grf_walk.mot",
)
STATIC_TIME_S = (0.0, 0.1)
ID_LOWPASS_HZ = 6.0


@dataclass
class PipelineResult:
    dir: Path
    scaled_model: Path
    ik_mot: Path
    id_sto: Path
    info: dict  # done.json: inputs' hash, times per step, mass, marker errors
    cached: bool

    @property
    def mass_kg(self) -> float:
        return float(self.info["mass_kg"])


def input_files(ref: Path) -> list[Path]:
    return [ref / MODEL_FILE] + [ref / "walk" / f for f in WALK_FILES]


def inputs_hash(ref: Path, variant: str = "scaled") -> str:
    h = hashlib.sha256()
    h.update(f"deficit-osim-pipeline {PIPELINE_VERSION} {variant}\n".encode())
    try:
        import opensim

        h.update(f"opensim {opensim.__version__}\n".encode())
    except ImportError:
        pass
    files = input_files(ref) + ([ref / "walk" / "subject_scaled_walk_markerset.xml"] if variant == "unscaled" else [])
    for p in files:
        if not p.is_file():
            raise FileNotFoundError(2, "missing reference file", str(p))
        h.update(p.name.encode() + b"\0")
        h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()[:16]


def _rel(p: Path, work: Path) -> str:
    """`p` relative to the work folder: ScaleTool prefixes the setup file's folder even to absolute
    paths, so every path in a setup copy is written relative to it (the tools resolve it so)."""
    return os.path.relpath(Path(p).resolve(), work.resolve())


def _set(root: ET.Element, path: str, text: str) -> None:
    e = root.find(path)
    if e is None:
        raise ValueError(f"setup file has no <{path}>")
    e.text = text


def _write(tree_root: ET.Element, path: Path) -> Path:
    ET.ElementTree(tree_root).write(path, encoding="UTF-8", xml_declaration=True)
    return path


def scale_setup(ref: Path, work: Path, mass_kg: float) -> Path:
    walk = ref / "walk"
    root = ET.parse(walk / "scale_setup_walk.xml").getroot()
    tool = root.find("ScaleTool")
    _set(tool, "mass", f"{mass_kg:.6f}")
    _set(tool, "GenericModelMaker/model_file", _rel(ref / MODEL_FILE, work))
    _set(tool, "GenericModelMaker/marker_set_file", _rel(walk / "markerset_walk_preScale.xml", work))
    ms = tool.find("ModelScaler")
    _set(ms, "scaling_order", "manualScale")
    scales = ET.parse(walk / "scaleSet_applied_walk.xml").getroot().find("ScaleSet")
    old = ms.find("ScaleSet")
    ms.insert(list(ms).index(old), scales)
    ms.remove(old)
    _set(ms, "marker_file", _rel(walk / "static_walk_1.trc", work))
    _set(ms, "time_range", f" {STATIC_TIME_S[0]} {STATIC_TIME_S[1]}")
    _set(ms, "preserve_mass_distribution", "true")
    _set(ms, "output_model_file", _rel(work / "scaled_only.osim", work))
    _set(ms, "output_scale_file", _rel(work / "scale_factors.xml", work))
    mp = tool.find("MarkerPlacer")
    _set(mp, "marker_file", _rel(walk / "static_walk_1.trc", work))
    _set(mp, "time_range", f" {STATIC_TIME_S[0]} {STATIC_TIME_S[1]}")
    _set(mp, "output_motion_file", _rel(work / "static_pose.mot", work))
    _set(mp, "output_model_file", _rel(work / "scaled.osim", work))
    _set(mp, "output_marker_file", _rel(work / "scaled_markers.xml", work))
    return _write(root, work / "scale_setup.xml")


def ik_setup(ref: Path, work: Path, model: Path, marker_file: Path | None = None) -> Path:
    walk = ref / "walk"
    root = ET.parse(walk / "ik_setup_walk.xml").getroot()
    tool = root.find("InverseKinematicsTool")
    _set(tool, "results_directory", ".")
    _set(tool, "model_file", _rel(model, work))
    _set(tool, "marker_file", _rel(marker_file or walk / "motion_capture_walk.trc", work))
    _set(tool, "output_motion_file", _rel(work / "ik.mot", work))
    _set(tool, "report_errors", "true")
    return _write(root, work / "ik_setup.xml")


def id_setup(ref: Path, work: Path, model: Path, ik_mot: Path, t0: float, t1: float) -> Path:
    walk = ref / "walk"
    loads = ET.parse(walk / "grf_walk.xml").getroot()
    el = loads.find("ExternalLoads")
    _set(el, "datafile", _rel(walk / "grf_walk.mot", work))
    _set(el, "external_loads_model_kinematics_file", _rel(ik_mot, work))
    _write(loads, work / "grf.xml")
    root = ET.parse(walk / "id_setup_walk.xml").getroot()
    tool = root.find("InverseDynamicsTool")
    _set(tool, "results_directory", ".")
    _set(tool, "model_file", _rel(model, work))
    _set(tool, "time_range", f" {t0:.4f} {t1:.4f}")
    _set(tool, "external_loads_file", _rel(work / "grf.xml", work))
    _set(tool, "coordinates_file", _rel(ik_mot, work))
    _set(tool, "lowpass_cutoff_frequency_for_coordinates", f"{ID_LOWPASS_HZ:g}")
    _set(tool, "output_gen_force_file", "id.sto")
    return _write(root, work / "id_setup.xml")


def _marker_rms(work: Path) -> float | None:
    """Mean over frames of the IK's marker RMS error (m), from its _ik_marker_errors.sto."""
    from .motfile import read_mot

    for p in work.glob("*marker_errors*.sto"):
        t = read_mot(p)
        if t.has("marker_error_RMS"):
            return float(t.col("marker_error_RMS").mean())
    return None


VARIANTS = ("scaled", "unscaled")


def run_pipeline(ref: str | os.PathLike | None = None, cache: str | os.PathLike | None = None,
                 force: bool = False, variant: str = "scaled") -> PipelineResult:
    """Scale, IK and ID of the shared trial (or the cached results of the same inputs).

    variant "scaled" (the default): the pipeline above. "unscaled": how DESIGN.md's reference
    numbers were measured -- the generic model with the subject's placed marker set
    (`subject_scaled_walk_markerset.xml`), no scaling, ID over the setup's own window (0.45-1.8 s).
    """
    if variant not in VARIANTS:
        raise ValueError(f"pipeline variant {variant!r}; expected one of {', '.join(VARIANTS)}")
    ref = reference_dir(ref)
    key = inputs_hash(ref, variant)
    out = cache_root(cache) / key
    done = out / "done.json"
    if done.is_file() and not force:
        info = json.loads(done.read_text())
        if all((out / f).is_file() for f in ("scaled.osim", "ik.mot", "id.sto")):
            return PipelineResult(out, out / "scaled.osim", out / "ik.mot", out / "id.sto", info, cached=True)
    osim = require_opensim()
    info: dict = {"hash": key, "variant": variant, "pipeline_version": PIPELINE_VERSION, "opensim": osim.__version__,
                  "reference": str(ref), "seconds": {}}
    with staged_dir(out, key) as work:
        _run_steps(osim, ref, work, variant, info)
        (work / "done.json").write_text(json.dumps(info, indent=1))
    return PipelineResult(out, out / "scaled.osim", out / "ik.mot", out / "id.sto", info, cached=False)


@contextlib.contextmanager
def staged_dir(out: Path, prefix: str):
    """A fresh folder beside `out`, the current directory during the block (relative paths then mean
    the same to every OpenSim tool: setup folder = cwd), with OpenSim's C++ output appended to its
    opensim.log; when the block ends without error the folder atomically becomes `out` (a cache
    entry is never half written), else it is removed."""
    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{prefix}.", dir=out.parent))
    cwd = os.getcwd()
    try:
        os.chdir(work)
        with quiet_c_stdout(work / "opensim.log"):
            yield work
        os.chdir(cwd)
        if out.exists():
            shutil.rmtree(out)
        os.replace(work, out)
    finally:
        os.chdir(cwd)
        if work.exists():
            shutil.rmtree(work, ignore_errors=True)


def _run_steps(osim, ref: Path, work: Path, variant: str, info: dict) -> None:
    from .motfile import read_mot

    generic = osim.Model(str(ref / MODEL_FILE))
    mass = float(generic.getTotalMass(generic.initSystem()))
    scaled = work / "scaled.osim"
    t = time.perf_counter()
    if variant == "scaled":
        osim.ScaleTool(str(scale_setup(ref, work, mass))).run()
        if not scaled.is_file():
            raise RuntimeError(f"OpenSim's ScaleTool wrote no {scaled}")
    else:  # the generic model carrying the subject's placed markers (file name kept for the cache layout)
        generic.updateMarkerSet(osim.MarkerSet(str(ref / "walk" / "subject_scaled_walk_markerset.xml")))
        generic.initSystem()
        generic.printToXML(str(scaled))
    info["seconds"]["scale"] = round(time.perf_counter() - t, 2)
    m = osim.Model(str(scaled))
    info["mass_kg"] = float(m.getTotalMass(m.initSystem()))
    t = time.perf_counter()
    osim.InverseKinematicsTool(str(ik_setup(ref, work, scaled))).run()
    info["seconds"]["ik"] = round(time.perf_counter() - t, 2)
    ik = read_mot(work / "ik.mot")
    info["ik_frames"] = int(len(ik.time))
    info["ik_marker_rms_m"] = _marker_rms(work)
    if variant == "scaled":
        t0, t1 = float(ik.time[0]), float(ik.time[-1])
    else:
        tr = ET.parse(ref / "walk" / "id_setup_walk.xml").getroot().find("InverseDynamicsTool/time_range").text
        t0, t1 = (float(v) for v in tr.split())
    info["id_time_range_s"] = [t0, t1]
    t = time.perf_counter()
    osim.InverseDynamicsTool(str(id_setup(ref, work, scaled, work / "ik.mot", t0, t1))).run()
    info["seconds"]["id"] = round(time.perf_counter() - t, 2)
    if not (work / "id.sto").is_file():
        raise RuntimeError("OpenSim's InverseDynamicsTool wrote no id.sto")
