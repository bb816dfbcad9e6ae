"""Provenance: what a results directory records about how it was made.

The git commit of the code, the sha256 of the files the episodes read (model files, clips,
policies), the library versions and the time. The manifest holds them (`store.prepare_dir`); a
resume compares the file hashes with the first run's (`changed_files`).
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import os
import platform
import subprocess
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Mapping

if TYPE_CHECKING:
    from deficit.experiments.plan import SweepPlan


def utc_now() -> str:
    """UTC time, ISO 8601 to the second (manifest and bookkeeping timestamps)."""
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def git_commit() -> dict[str, Any]:
    root = Path(__file__).resolve().parents[2]
    try:
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
        ).stdout.strip()
        return {"git_commit": commit or None, "git_dirty": bool(dirty) if commit else None}
    except Exception:
        return {"git_commit": None, "git_dirty": None}


def library_versions() -> dict[str, str | None]:
    from importlib import metadata

    out: dict[str, str | None] = {"python": platform.python_version()}
    for lib in ("numpy", "scipy", "pybullet", "torch", "pandas", "pyarrow", "pydantic", "dask", "distributed", "pyyaml"):
        try:
            out[lib] = metadata.version(lib)
        except metadata.PackageNotFoundError:
            out[lib] = None
    return out


def _first_attr(obj, names: Iterable[str]):
    for n in names:
        v = getattr(obj, n, None)
        if v is not None:
            return v
    return None


def files_hashes(plan: SweepPlan, character) -> dict[str, dict[str, str]]:
    """sha256 of the model files, the clips and the policies the plan uses (best effort:
    built-in names are resolved through the packages that own them)."""
    pkg = Path(__file__).resolve().parents[1]  # the deficit package
    model_files: list[str] = []
    files = _first_attr(character, ("files", "source_files", "model_files"))
    if callable(files):
        files = files()
    if files:
        model_files = [str(f) for f in (files.values() if isinstance(files, Mapping) else files)]
    else:
        with contextlib.suppress(Exception):
            from deficit.skeleton.humanoid import humanoid_urdf_path

            model_files.append(humanoid_urdf_path())
        model_files += sorted(str(p) for p in (pkg / "assets").glob("*.yaml"))
    clips: list[str] = []
    policies: list[str] = []
    for motion in sorted({c.motion for c in plan.configs}):
        clips += _motion_files(motion, pkg, character)
    for motion, policy in sorted({(c.motion, c.policy or "") for c in plan.configs}):
        policies += [policy] if policy else default_policy_files(motion, pkg, character)

    def hashes(paths):
        out = {}
        for p in dict.fromkeys(paths):
            with contextlib.suppress(OSError):
                out[str(p)] = sha256_file(p)
        return out

    return {"model": hashes(model_files), "clips": hashes(clips), "policies": hashes(policies)}


def _motion_files(motion: str, pkg: Path, character=None) -> list[str]:
    if os.path.isfile(motion):
        return [motion]
    with contextlib.suppress(Exception):
        from deficit.control.policy import motion_source

        return [str(motion_source(motion, character)[1])]
    with contextlib.suppress(Exception):
        from deficit.motion.clips import resolve_motion_path

        return [str(resolve_motion_path(motion))]
    return []


def default_policy_files(motion: str, pkg: Path, character=None) -> list[str]:
    """The checkpoint an episode without --policy loads (none: a policy built in code)."""
    with contextlib.suppress(Exception):
        from deficit.control.policy import builtin_motion, builtin_policy_file, imported_model

        if imported_model(character) is not None:
            return []  # imported models: the tracking policy is built in code from the clip
        p = builtin_policy_file(motion)  # by content: a user file named walk.bvh is no built-in
        files = [str(p)] if p is not None else []
        if builtin_motion(motion) == "walk":  # the walk's trajectory layer reads DeepMimic's TF checkpoint
            from deficit.control.layers.deepmimic import default_checkpoint_path

            prefix = default_checkpoint_path()
            files += sorted(str(f) for f in Path(prefix).parent.glob(Path(prefix).name + ".*"))
        return files
    return []


def changed_files(manifest: Mapping[str, Any], files: Mapping[str, Mapping[str, str]] | None) -> list[str]:
    """'FILE (sha256 abc -> def)' for the files recorded in the manifest that changed since."""
    out = []
    for kind, now in (files or {}).items():
        before: dict[str, str] = {}  # the first run's files, then those of later runs (data moved since)
        for rec in [manifest] + [r for r in manifest.get("runs") or [] if isinstance(r, dict)]:
            before.update(((rec.get("files") or {}).get(kind)) or {})
        for path, sha in now.items():
            if path in before and before[path] != sha:
                out.append(f"{path} (sha256 {str(before[path])[:12]} -> {sha[:12]})")
    return out
