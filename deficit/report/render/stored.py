"""Finding a stored episode's full config in a results directory (read only): plan.json holds every
planned EpisodeConfig; without it the config is expanded from manifest.json's experiment or, last,
rebuilt from the episode's row plus that experiment, with a warning if its id does not match.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from deficit.sim.records import EpisodeConfig
from .draw import episode_label
from .gif import RenderError


# --------------------------------------------------------------------------------------------
# Finding an episode's config in a results directory


@dataclass
class StoredEpisode:
    """An episode of a results directory: its full config, its stored row (None if not finished)
    and where the config came from ('plan.json', 'manifest.json' or 'row+manifest')."""

    config: EpisodeConfig
    row: dict | None
    source: str
    warnings: list[str] = field(default_factory=list)

    def resimulate(self, frame_callback=None):
        """Run the episode again (deterministic: same config, same numbers) with `frame_callback`
        (called at every recorded frame); returns (EpisodeResult, warnings), the warnings adding one
        when the re-simulation's survival differs from the stored row (code or model changed)."""
        from deficit.sim.episode import run_episode

        res = run_episode(self.config, traces=False, frame_callback=frame_callback)
        warnings = list(self.warnings)
        if self.row is not None:
            try:
                want = int(self.row["survived_frames"])
            except (KeyError, TypeError, ValueError):
                want = None
            if want is not None and want != res.survived_frames:
                warnings.append(f"episode {self.config.episode_id()}: the re-simulation survived {res.survived_frames} "
                                f"frames, the stored row says {want}; the code or model changed since the sweep")
        return res, warnings


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _stored_rows(root: Path) -> dict[str, dict]:
    from deficit.experiments.layout import finished_rows

    rows = finished_rows(root)
    if not rows and (root / "episodes.csv").is_file():  # a directory copied without parquet
        import pandas as pd

        try:
            rows = {str(r["episode_id"]): r for r in pd.read_csv(root / "episodes.csv").to_dict("records")}
        except Exception:
            rows = {}
    return rows


def _planned_configs(root: Path, warnings: list[str]) -> tuple[dict[str, EpisodeConfig], str]:
    plan = _read_json(root / "plan.json")
    if isinstance(plan, dict) and isinstance(plan.get("configs"), list):
        out = {}
        for d in plan["configs"]:
            try:
                c = EpisodeConfig.from_dict(d)
            except (TypeError, ValueError) as e:
                warnings.append(f"plan.json: skipped a config that does not load ({e})")
                continue
            out[c.episode_id()] = c
        return out, "plan.json"
    manifest = _read_json(root / "manifest.json")
    if isinstance(manifest, dict) and isinstance(manifest.get("config"), dict):
        try:
            from deficit.experiments.config import Experiment
            from deficit.experiments.plan import expand

            plan = expand(Experiment.model_validate(manifest["config"]))
            return {c.episode_id(): c for c in plan.configs}, "manifest.json"
        except Exception as e:  # an experiment this version cannot expand
            warnings.append(f"manifest.json: could not expand its experiment config ({type(e).__name__}: {e})")
    return {}, ""


def _config_from_row(row: dict, manifest: dict | None) -> EpisodeConfig:
    """Best-effort config of a stored row when the planned configs are not available: the row's
    identity (motion, muscles, level, seed, ...) plus the manifest experiment's settings."""
    exp = (manifest or {}).get("config") or {}
    th = exp.get("thresholds") or {}
    motion = str(row["motion"])
    spec = next((m for m in exp.get("motions", []) if isinstance(m, dict) and m.get("motion") == motion), {})

    def val(name, default=None):
        v = spec.get(name)
        return exp.get(name, default) if v is None else v

    muscles = [m for m in str(row.get("muscles") or "").split(";") if m]
    level = float(row["level"])
    return EpisodeConfig(
        motion=motion, model=exp.get("model", "humanoid"), policy=val("policy"),
        strength={m: level for m in muscles}, target=str(row.get("target") or ""),
        side=str(row.get("side") or "both"), level=level, seed=int(row["seed"]),
        duration_s=val("duration_s"), hold_s=th.get("hold_s", 1.0), fall_height_m=th.get("fall_height_m"),
        success_frames=th.get("success_frames"), ee_tolerance_m=th.get("ee_tolerance_m", 0.3),
        pelvis_tolerance_m=th.get("pelvis_tolerance_m", 0.5),
        keep_passive_force=th.get("keep_passive_force", False), options=dict(exp.get("options") or {}),
    )


def _describe(eid: str, c: EpisodeConfig | None, row: dict | None) -> str:
    label = episode_label(c) if c is not None else (
        f"{row.get('motion')} | {row.get('target') or 'full strength'} ({row.get('side')}) "
        f"{100 * float(row.get('level', 1)):.0f}% | seed {row.get('seed')}" if row else "")
    if row is None:
        status = "not run yet"
    else:
        status = "success" if bool(row.get("success")) else f"failed: {row.get('fall_reason') or '?'}"
    return f"  {eid}  {label}  [{status}]"


MAX_LISTED = 40


def resolve_episode(results_dir, episode_id: str) -> StoredEpisode:
    """The full EpisodeConfig of episode `episode_id` (or a unique prefix of it, >= 4 characters)
    of a sweep's results directory. Raises RenderError listing the valid ids when it is unknown."""
    root = Path(results_dir)
    if not root.is_dir():
        raise RenderError(f"{root}: no such results directory")
    warnings: list[str] = []
    configs, source = _planned_configs(root, warnings)
    rows = _stored_rows(root)
    if not configs and not rows:
        raise RenderError(f"{root}: not a sweep results directory (no plan.json, manifest.json or episodes)")
    ids = list(configs) + [i for i in rows if i not in configs]
    eid = str(episode_id).strip()
    if eid not in configs and eid not in rows:
        matches = [i for i in ids if len(eid) >= 4 and i.startswith(eid)]
        if len(matches) == 1:
            eid = matches[0]
        else:
            listed = "\n".join(_describe(i, configs.get(i), rows.get(i)) for i in ids[:MAX_LISTED])
            more = f"\n  ... and {len(ids) - MAX_LISTED} more (see {root / 'episodes.csv'})" if len(ids) > MAX_LISTED else ""
            what = "is ambiguous" if matches else "is not an episode of"
            raise RenderError(f"episode id {episode_id!r} {what} {root}; valid ids ({len(ids)}):\n{listed}{more}")
    row = rows.get(eid)
    if eid in configs:
        return StoredEpisode(configs[eid], row, source, warnings)
    cfg = _config_from_row(row, _read_json(root / "manifest.json"))
    if cfg.episode_id() != eid:
        warnings.append(
            f"episode {eid}: the results directory stores no full config for it (no plan.json entry); the config "
            f"was rebuilt from its row and the manifest's experiment, and its id is {cfg.episode_id()}, not {eid}: "
            "the re-simulation may differ from the stored episode")
    return StoredEpisode(cfg, row, "row+manifest", warnings)
