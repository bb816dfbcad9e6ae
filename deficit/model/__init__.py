"""Characters: a skeleton plus a muscle set, with name <-> index maps and named groups.

    >>> ch = load_character("humanoid")
    >>> ch.resolve("gluteus_medius", "right")
    ['gluteus_medius_anterior_r', 'gluteus_medius_middle_r', 'gluteus_medius_posterior_r']
"""
from __future__ import annotations

import difflib
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path

import numpy as np

from deficit.skeleton.humanoid import DEFAULT_SIM_HZ, STANDING_PELVIS_M, HumanoidSpec, humanoid_spec, load_humanoid
from deficit.muscles.muscleset import MuscleSetFile, load_muscle_file

BUILTIN_CHARACTERS = ("humanoid",)
DEFAULT_BASE_POS = (0.0, STANDING_PELVIS_M, 0.0)  # the humanoid's (DeepMimic's) initial base position


def asset_path(name: str) -> Path:
    """Path of a packaged asset (deficit/assets/NAME)."""
    return Path(str(resources.files("deficit") / "assets" / name))


@dataclass
class Character:
    name: str
    spec: HumanoidSpec
    muscles: MuscleSetFile
    source: object = None  # the importer's model (deficit.model.mass.importer.MassModel for mass:PATH), or None
    base_pos: tuple = DEFAULT_BASE_POS  # base position at the rest pose, feet on the ground
    primary_axes: dict | None = None  # group -> (dof, sign, action) for `model check`; None: the humanoid's
    sim_hz: float = DEFAULT_SIM_HZ  # physics rate its episodes run at (MASS models: metadata.txt's sim_hz)

    def load(self, p, base_pos=None, base_quat=(0, 0, 0, 1)) -> int:
        """Load this character into a connected PyBullet client, every motor disabled; returns its body id."""
        if self.source is None:
            return load_humanoid(p, base_pos if base_pos is not None else self.base_pos, base_quat)
        from .mass.urdf import load_urdf_character

        return load_urdf_character(p, self.source, base_pos, base_quat)

    @property
    def model_files(self) -> list[str]:
        """The files that define this character (hashed into sweep manifests)."""
        if self.source is None:
            from deficit.skeleton.humanoid import humanoid_urdf_path

            return [humanoid_urdf_path()] + sorted(str(p) for p in asset_path("").glob("*.yaml"))
        m = self.source
        meta = [str(m.metadata_path)] if m.metadata_path is not None else []
        return [str(m.skeleton_path), str(m.muscle_path), str(m.urdf_path)] + meta

    @property
    def muscle_names(self) -> list[str]:
        return [m.name for m in self.muscles.muscles]

    @property
    def groups(self) -> dict[str, list[str]]:
        """group -> base muscle names (without side suffix)."""
        return self.muscles.group_members

    @property
    def base_names(self) -> list[str]:
        seen: list[str] = []
        for m in self.muscles.muscles:
            if m.base_name not in seen:
                seen.append(m.base_name)
        return seen

    def group_muscles(self, group: str, side: str = "both") -> list[str]:
        return self.resolve(group, side)

    def resolve(self, name: str, side: str = "both") -> list[str]:
        """Muscle names (with side suffix) for a group, a base muscle name, a full muscle name or 'all'.

        Raises KeyError naming the closest valid names.
        """
        if side not in ("left", "right", "both"):
            raise ValueError(f"side must be left, right or both, got {side!r}")
        sides = ("right", "left") if side == "both" else (side,)
        ms = self.muscles.muscles
        if name == "all":
            return [m.name for m in ms if m.side in sides]
        if name in self.groups:
            bases = set(self.groups[name])
            return [m.name for m in ms if m.base_name in bases and m.side in sides]
        if name in self.base_names:
            return [m.name for m in ms if m.base_name == name and m.side in sides]
        if name in self.muscle_names:
            return [name]
        valid = ["all"] + list(self.groups) + self.base_names + self.muscle_names
        close = difflib.get_close_matches(name, valid, n=5, cutoff=0.5)
        raise KeyError(f"unknown muscle or group {name!r}; closest valid names: {', '.join(close) or '(none)'}"
                       f" (`deficit model info` lists them all)")

    def strength_vector(self, strength: dict[str, float]) -> np.ndarray:
        """(M,) strength scales from {muscle name: scale}; unspecified muscles stay at 1."""
        s = np.ones(len(self.muscle_names))
        idx = {n: i for i, n in enumerate(self.muscle_names)}
        for n, v in strength.items():
            if n not in idx:
                raise KeyError(f"unknown muscle {n!r}")
            if not 0.0 <= float(v) <= 1.0:
                raise ValueError(f"strength of {n} must be in [0, 1], got {v}")
            s[idx[n]] = float(v)
        return s

    def muscle_layer(self, **kw):
        from ..muscles import MuscleLayer

        return MuscleLayer(self.spec, self.muscles, **kw)


@lru_cache(maxsize=8)
def _load(name: str, muscle_file: str | None) -> Character:
    if name == "humanoid":
        spec = humanoid_spec()
        path = muscle_file or str(asset_path("humanoid_muscles.yaml"))
        return Character(name=name, spec=spec, muscles=load_muscle_file(path, spec))
    if name.startswith("mass:"):
        from .mass.importer import mass_character

        if muscle_file is not None:
            raise ValueError(f"model {name!r}: give the muscle XML in the model spec (mass:human.xml,muscles.xml)")
        return mass_character(name[len("mass:"):])
    close = difflib.get_close_matches(name, BUILTIN_CHARACTERS, n=3)
    raise KeyError(f"unknown model {name!r}; valid: {', '.join(BUILTIN_CHARACTERS)} or mass:PATH"
                   + (f" (did you mean {close[0]}?)" if close else ""))


def load_character(name: str = "humanoid", muscle_file: str | None = None) -> Character:
    return _load(name, muscle_file)
