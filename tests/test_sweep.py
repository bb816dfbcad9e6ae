"""Sweeps: expansion, storage, resume after Ctrl-C/SIGKILL, failures, workers, Dask.

Most tests use `fake_episode` (a deterministic, seeded stand-in for deficit.sim.episode.run_episode)
and `FakeCharacter`, passed by dependency injection; worker processes import them from this
module. `test_real_*` run deficit.sim.episode.run_episode and skip while it does not exist.
"""
from __future__ import annotations

import difflib
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from deficit.experiments.config import apply_overrides
from deficit.experiments.errors import SweepError, UnknownNameError
from deficit.experiments.fileio import read_traces
from deficit.experiments.plan import expand
from deficit.experiments.store import consolidate
from deficit.experiments.sweep import run_sweep
from deficit.experiments.tolerance import tolerance_table
from deficit.sim.records import (
    EpisodeConfig,
    EpisodeResult,
    EpisodeTraces,
    episode_columns,
)

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
CLIP_FRAMES = 60


class FakeCharacter:
    """The lead's Character API: muscle_names, groups (base names), resolve(name, side)."""

    groups = {
        "gluteus_medius": ["gluteus_medius_anterior", "gluteus_medius_posterior"],
        "plantar_flexors": ["soleus", "gastrocnemius_medial"],
        "hip_flexors": ["iliopsoas"],
        "trunk": ["erector_spinae"],
    }
    suffix = {"right": "_r", "left": "_l"}

    def __init__(self):
        self.bases = [b for g in self.groups.values() for b in g]
        self.muscle_names = [b + s for b in self.bases for s in ("_r", "_l")]

    def resolve(self, name, side):
        sides = ["right", "left"] if side == "both" else [side]
        if name in self.groups:
            bases = self.groups[name]
        elif name in self.bases:
            bases = [name]
        elif name in self.muscle_names:
            return [name]
        elif name == "all":
            bases = self.bases
        else:
            raise KeyError(f"unknown muscle or group {name!r}; closest: "
                           f"{difflib.get_close_matches(name, list(self.groups) + self.bases)}")
        return [b + self.suffix[s] for b in bases for s in sides]


# level below which each base muscle makes the fake motion fail
_NEED = {"gluteus_medius_anterior": 0.5, "gluteus_medius_posterior": 0.5, "soleus": 0.7, "gastrocnemius_medial": 0.7, "iliopsoas": 0.3, "erector_spinae": 0.1}


def fake_episode(config: EpisodeConfig, *, traces: bool = True) -> EpisodeResult:
    """Deterministic in (config, seed); options steer failures for the tests."""
    opts = config.options
    # FAKE_EPISODE_BREAK="target=crash,other=raise": break those targets below full strength, steered
    # from outside the config (a config change would change the episode ids) so that a rerun "fixes" it
    breaks = dict(b.split("=") for b in os.environ.get("FAKE_EPISODE_BREAK", "").split(",") if "=" in b)
    if config.level < 1.0 and breaks.get(config.target) == "crash":
        os._exit(3)
    if config.level < 1.0 and breaks.get(config.target) == "raise":
        raise RuntimeError("transient trouble")
    time.sleep(float(os.environ.get("FAKE_EPISODE_SLEEP_S", opts.get("sleep_s", 0.0))))
    busy_until = time.perf_counter() + float(os.environ.get("FAKE_EPISODE_BUSY_S", 0.0))
    while time.perf_counter() < busy_until:  # CPU-bound, like a real episode
        pass
    if config.target in opts.get("raise_for", []):
        raise RuntimeError("boom")
    if config.target in opts.get("diverge_for", []):
        raise FloatingPointError("velocity exploded")
    if config.target in opts.get("crash_for", []) and config.level < 1.0:
        os._exit(3)
    if config.target in opts.get("hang_for", []) and config.level < 1.0:
        time.sleep(60)
    rng = np.random.default_rng([config.seed, int(config.level * 1000)])
    need = max([_NEED.get(m.rsplit("_", 1)[0], 0.0) for m in config.strength] + [0.0])
    weakest = min(config.strength.values(), default=1.0)
    # a seed-dependent margin, so that levels near the threshold differ across seeds
    ok = weakest + 0.06 * rng.standard_normal() >= need and config.target not in opts.get("fail_all_for", [])
    frames = CLIP_FRAMES if ok else min(CLIP_FRAMES - 1, int(CLIP_FRAMES * 0.9 * weakest / max(need, 1e-6)))
    ch = FakeCharacter()
    n = 24
    act = rng.random((n, len(ch.muscle_names))).astype(np.float32) * 0.5
    for j, m in enumerate(ch.muscle_names):
        if m in config.strength:
            act[:, j] = np.minimum(1.0, act[:, j] / max(config.strength[m], 0.05))
    effort = math.nan if config.target in opts.get("nan_for", []) else float((act**2).sum() / 30.0)
    res = EpisodeResult.for_config(
        config,
        survived_frames=frames,
        clip_frames=CLIP_FRAMES,
        survived=bool(ok),
        achieved=bool(ok),
        success=bool(ok),
        fall_reason="" if ok else "pelvis_low",
        fall_time_s=math.nan if ok else frames / 30.0,
        tracking_error_rad=float(0.1 + rng.random() * 0.01),
        ee_deviation_m=0.05,
        pelvis_deviation_m=0.02,
        effort=effort,
        torque_shortfall=float(1.0 - weakest) * 0.1,
        sim_time_s=frames / 30.0,
    )
    if traces:
        res.traces = EpisodeTraces(np.arange(n) / 30.0, (np.arange(n) / n) % 1.0, act, ch.muscle_names)
    return res


FAKE = "test_sweep:fake_episode"


def make_exp(**kw):
    kw.setdefault("motions", ["walk"])
    kw.setdefault("groups", ["gluteus_medius", "plantar_flexors"])
    kw.setdefault("levels", [1.0, 0.8, 0.6, 0.4])
    kw.setdefault("seeds", 2)
    options = kw.pop("options", None)
    exp = apply_overrides(None, **kw)
    if options:
        exp = exp.model_copy(update={"options": options})
    return exp


def reference(exp) -> pd.DataFrame:
    """The episodes table of `exp` computed in this process, one episode after another."""
    from deficit.sim.records import result_to_row, rows_to_frame
    from deficit.experiments.executors import execute_episode

    plan = expand(exp, FakeCharacter())
    rows = [result_to_row(execute_episode(fake_episode, c, True, plan.groups_full)[0], plan.groups)
            for c in plan.configs]
    return rows_to_frame(rows, plan.groups)


def numbers(df: pd.DataFrame) -> pd.DataFrame:
    """Everything but wall-clock time and the trace files' hashes (`reference` writes no traces;
    the tests that compare stored sweeps compare the hashes too): what determinism and resume must
    reproduce."""
    return df.drop(columns=["wall_time_s", "trace_sha256"]).reset_index(drop=True)


# --------------------------------------------------------------------------------------------


def test_episode_id_is_stable_and_sensitive():
    a = EpisodeConfig(motion="walk", strength={"x_r": 0.6, "y_r": 0.6}, target="g", level=0.6, seed=1)
    b = EpisodeConfig(motion="walk", strength={"y_r": 0.6, "x_r": 0.6}, target="g", level=0.6, seed=1)
    assert a.episode_id() == b.episode_id()
    assert len(a.episode_id()) == 16
    # pinned: a changed hash would make every stored sweep unresumable
    assert a.episode_id() == "b199ccd3a5004427", a.episode_id()
    assert EpisodeConfig.from_dict(a.to_dict()).episode_id() == a.episode_id()
    for change in ({"seed": 2}, {"level": 0.4}, {"ee_tolerance_m": 0.2}, {"duration_s": 2.0}, {"side": "left"}):
        assert EpisodeConfig(**{**a.to_dict(), **change}).episode_id() != a.episode_id(), change
    with pytest.raises(ValueError, match="outside"):
        EpisodeConfig(level=1.2)


def test_expand_order_targets_sides_together():
    ch = FakeCharacter()
    plan = expand(make_exp(side=["left", "right"]), ch)
    assert len(plan.configs) == 2 * 2 * 4 * 2  # targets x sides x levels x seeds
    c0 = plan.configs[0]
    assert (c0.target, c0.side, c0.level, c0.seed) == ("gluteus_medius", "left", 1.0, 0)
    assert c0.muscles == ["gluteus_medius_anterior_l", "gluteus_medius_posterior_l"]
    assert [c.level for c in plan.configs[:8]] == [1.0, 1.0, 0.8, 0.8, 0.6, 0.6, 0.4, 0.4]
    tog = expand(make_exp(together=True, muscles=["iliopsoas"]), ch)
    assert {c.target for c in tog.configs} == {"gluteus_medius+plantar_flexors+iliopsoas"}
    assert len(tog.configs[0].muscles) == 10
    assert expand(make_exp(), ch).fingerprint != plan.fingerprint
    assert expand(make_exp(side=["left", "right"]), ch).fingerprint == plan.fingerprint


def test_unknown_names_list_closest():
    ch = FakeCharacter()
    with pytest.raises(UnknownNameError, match="closest: gluteus_medius"):
        expand(make_exp(groups=["gluteus_medus"]), ch)
    with pytest.raises(UnknownNameError, match="groups are: gluteus_medius, hip_flexors"):
        expand(make_exp(groups=["zzz"]), ch)
    with pytest.raises(UnknownNameError, match="use --muscle"):
        expand(make_exp(groups=["soleus"]), ch)
    with pytest.raises(UnknownNameError, match="soleus"):
        expand(make_exp(groups=[], muscles=["solues"]), ch)
    with pytest.raises(SweepError, match="nothing to weaken"):
        expand(make_exp(groups=[]), ch)


def test_failing_baseline_is_warned(tmp_path):
    """A target whose motion fails already at 100 % strength is named in the summary's warnings."""
    s = run_sweep(make_exp(options={"fail_all_for": ["plantar_flexors"]}), tmp_path / "r", episode_fn=FAKE,
                  character=FakeCharacter())
    msgs = [w for w in s.warnings if "fails at 100 % strength" in w]
    assert len(msgs) == 1 and msgs[0].startswith("walk / plantar_flexors / both: fails at 100 % strength in 2 of 2 seeds")
    assert "gluteus_medius" not in " ".join(s.warnings)


def test_sweep_writes_schema_and_tolerance(tmp_path):
    out = tmp_path / "r"
    s = run_sweep(make_exp(), out, episode_fn=FAKE, character=FakeCharacter())
    assert (s.total, s.ran, s.skipped, s.failed) == (16, 16, 0, 0)
    groups = list(FakeCharacter.groups)
    ep = pd.read_parquet(out / "episodes.parquet")
    assert list(ep.columns) == episode_columns(groups)
    assert len(ep) == 16 and ep["episode_id"].is_unique
    csv = pd.read_csv(out / "episodes.csv")
    assert list(csv.columns) == list(ep.columns) and len(csv) == 16
    assert ep["muscles"].iloc[0] == "gluteus_medius_anterior_r;gluteus_medius_anterior_l;" \
        "gluteus_medius_posterior_r;gluteus_medius_posterior_l"
    assert ep["survived"].dtype == bool and ep["seed"].dtype == np.int64
    # activation columns come from the traces: weakened muscles work harder
    gm = ep[ep.target == "gluteus_medius"].set_index("level")["act_mean__gluteus_medius"]
    assert gm.loc[0.4].mean() > gm.loc[1.0].mean()
    # traces: time_s, phase, one float32 column per muscle
    tr_path = out / "traces" / f"{ep.episode_id.iloc[0]}.parquet"
    import pyarrow.parquet as pq

    schema = pq.read_schema(tr_path)
    assert schema.names == ["time_s", "phase"] + FakeCharacter().muscle_names
    assert str(schema.field("soleus_r").type) == "float"
    assert read_traces(tr_path).activations.shape == (24, 12)
    # tolerance: gm fails below 0.5 (seeds straddle nothing at 0.6/0.4), plantar flexors below 0.7
    tol = pd.read_csv(out / "tolerance.csv").set_index("target")
    assert tol.loc["gluteus_medius", "tolerated_level"] == 0.6
    assert tol.loc["gluteus_medius", "first_failing_level"] == 0.4
    assert tol.loc["plantar_flexors", "tolerated_level"] == 0.8
    assert tol.loc["plantar_flexors", "first_failing_level"] == 0.6
    assert tol.loc["plantar_flexors", "success_1.0"] == 2 and tol.loc["plantar_flexors", "frames_1.0"] == 60
    assert bool(tol.loc["plantar_flexors", "complete"])
    man = json.loads((out / "manifest.json").read_text())
    for key in ("deficit_version", "git_commit", "config", "files", "libraries", "seeds", "start_time",
                "end_time", "fingerprint", "groups"):
        assert key in man, key
    assert man["complete"] and man["seeds"] == {"walk": [0, 1]} and man["libraries"]["pybullet"] == "3.2.7"
    assert man["groups"]["hip_flexors"] == ["iliopsoas_r", "iliopsoas_l"] and list(man["groups"]) == groups
    assert not list((out / "parts").glob("*.json")), "a complete sweep folds its parts into episodes.parquet"
    # rerun of a complete sweep runs nothing and changes no number
    s2 = run_sweep(make_exp(), out, episode_fn=FAKE, character=FakeCharacter())
    assert (s2.ran, s2.skipped) == (0, 16)
    pd.testing.assert_frame_equal(pd.read_parquet(out / "episodes.parquet"), ep)


def test_tolerance_definitions():
    cfgs, rows = [], []
    # success per level over 2 seeds: 1.0 ok, 0.8 ok, 0.6 one fails, 0.4 ok again (non-monotone)
    outcome = {1.0: [1, 1], 0.8: [1, 1], 0.6: [1, 0], 0.4: [1, 1]}
    for L, succ in outcome.items():
        for seed, ok in enumerate(succ):
            c = EpisodeConfig(motion="m", strength={"a": L}, target="a", level=L, seed=seed)
            cfgs.append(c)
            rows.append({"motion": "m", "target": "a", "side": "both", "level": L, "seed": seed,
                         "success": bool(ok), "survived_frames": 60 if ok else 30, "clip_frames": 60})
    df = pd.DataFrame(rows)
    t = tolerance_table(df, cfgs).iloc[0]
    assert t.tolerated_level == 0.8 and t.first_failing_level == 0.6 and t.complete
    assert t["frames_0.6"] == 45 and t["success_0.6"] == 1 and t["success_0.4"] == 2
    # highest level fails: nothing tolerated
    t = tolerance_table(df.assign(success=df.level != 1.0), cfgs).iloc[0]
    assert math.isnan(t.tolerated_level) and t.first_failing_level == 1.0
    # all succeed: tolerated is the lowest level, nothing fails
    t = tolerance_table(df.assign(success=True), cfgs).iloc[0]
    assert t.tolerated_level == 0.4 and math.isnan(t.first_failing_level)
    # in progress: 0.6 half done and no failure yet -> walk stops there, no failing level yet
    part = df[~((df.level == 0.6) & (df.seed == 1))].assign(success=True)
    t = tolerance_table(part[part.level >= 0.6], cfgs).iloc[0]
    assert t.tolerated_level == 0.8 and math.isnan(t.first_failing_level) and not t.complete


def test_interrupt_then_resume_runs_only_missing(tmp_path):
    out = tmp_path / "r"
    exp = make_exp()
    seen = []

    def stop_after_5(done, total, row):
        if row is not None:
            seen.append(row["episode_id"])
            if len(seen) == 5:
                raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep(exp, out, episode_fn=FAKE, character=FakeCharacter(), progress=stop_after_5)
    assert len(list((out / "parts").glob("*.json"))) == 5
    partial = pd.read_parquet(out / "episodes.parquet")  # consolidated on the way out
    assert len(partial) == 5
    df, tol = consolidate(out)  # what a report of a sweep in progress calls
    assert len(df) == 5 and not tol["complete"].any()
    assert json.loads((out / "manifest.json").read_text())["runs"][-1]["status"] == "interrupted"
    ran = []
    s = run_sweep(exp, out, episode_fn=FAKE, character=FakeCharacter(),
                  progress=lambda d, t, r: r is not None and ran.append(r["episode_id"]))
    assert (s.skipped, s.ran) == (5, 11)
    assert not set(ran) & set(seen)
    pd.testing.assert_frame_equal(numbers(s.episodes), numbers(reference(exp)))


def test_errors_and_divergence_are_failures_and_sweep_goes_on(tmp_path):
    exp = make_exp(groups=["gluteus_medius", "plantar_flexors", "hip_flexors", "trunk"], levels=[1.0, 0.5], seeds=1,
                   options={"raise_for": ["gluteus_medius"], "nan_for": ["plantar_flexors"],
                            "diverge_for": ["hip_flexors"], "crash_for": ["trunk"]})
    s = run_sweep(exp, tmp_path / "r", episode_fn=FAKE, character=FakeCharacter(), workers=2)
    ep = s.episodes.set_index(["target", "level"])
    assert s.ran == 8
    assert (ep.loc["gluteus_medius", "fall_reason"] == "error:RuntimeError").all()
    assert (ep.loc["plantar_flexors", "fall_reason"] == "diverged").all()
    assert (ep.loc["hip_flexors", "fall_reason"] == "diverged").all()
    assert ep.loc[("trunk", 0.5), "fall_reason"] == "error:WorkerDied"
    assert ep.loc[("trunk", 1.0), "fall_reason"] == "" and ep.loc[("trunk", 1.0), "success"]
    assert not ep.loc[["gluteus_medius", "plantar_flexors", "hip_flexors"], "success"].any()
    assert s.failed == 7
    errors = json.loads((tmp_path / "r" / "errors.json").read_text())
    assert any("boom" in v for v in errors.values())


def test_hung_episode_times_out_and_sweep_goes_on(tmp_path):
    exp = make_exp(groups=["trunk", "hip_flexors"], levels=[1.0, 0.5], seeds=1, options={"hang_for": ["trunk"]})
    t0 = time.perf_counter()
    s = run_sweep(exp, tmp_path / "r", episode_fn=FAKE, character=FakeCharacter(), workers=1, episode_timeout_s=1.0)
    assert time.perf_counter() - t0 < 30
    ep = s.episodes.set_index(["target", "level"])["fall_reason"]
    assert ep[("trunk", 0.5)] == "error:Timeout"
    assert ep[("trunk", 1.0)] == "" and ep[("hip_flexors", 0.5)] == "" and s.ran == 4


def test_foreign_or_unknown_directory_refused(tmp_path):
    out = tmp_path / "r"
    run_sweep(make_exp(seeds=1), out, episode_fn=FAKE, character=FakeCharacter())
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    with pytest.raises(SweepError, match="different sweep"):
        run_sweep(make_exp(seeds=1, levels=[1.0, 0.5]), out, episode_fn=FAKE, character=FakeCharacter())
    after = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert before == after, "a refused sweep must not touch the directory"
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(SweepError, match="not empty"):
        run_sweep(make_exp(seeds=1), other, episode_fn=FAKE, character=FakeCharacter())
    assert sorted(p.name for p in other.iterdir()) == ["notes.txt"]


def test_missing_clip_is_refused_before_any_episode(tmp_path):
    clip = tmp_path / "mine.bvh"
    clip.write_text("HIERARCHY\n")
    exp = apply_overrides(None, motions=[str(clip)], groups=["trunk"], levels=[1.0])
    clip.unlink()  # gone between validation and the run
    with pytest.raises(SweepError, match="mine.bvh"):
        run_sweep(exp, tmp_path / "r", character=FakeCharacter())  # the real episode function
    assert not (tmp_path / "r").exists()


def test_kept_workers_run_several_sweeps_with_the_same_results(tmp_path):
    """executors.LocalWorkers: the thesis's sweeps share their worker processes (started once); the
    results are those of fresh workers, and a sweep given the pool leaves it running."""
    from deficit.experiments.executors import LocalWorkers

    exp = make_exp(seeds=2)
    fresh = run_sweep(exp, tmp_path / "fresh", episode_fn=FAKE, character=FakeCharacter(), workers=2)
    with LocalWorkers(FAKE) as pool:
        a = run_sweep(make_exp(seeds=1, levels=[1.0, 0.5]), tmp_path / "a", episode_fn=FAKE,
                      character=FakeCharacter(), workers=2, pool=pool)
        pids = [s.proc.pid for s in pool.slots]
        assert a.ran == 4 and len(pids) == 2 and all(s.proc.is_alive() for s in pool.slots)
        b = run_sweep(exp, tmp_path / "b", episode_fn=FAKE, character=FakeCharacter(), workers=2, pool=pool)
        assert [s.proc.pid for s in pool.slots] == pids and pool.started == 2  # the same two processes
    assert not pool.slots  # closed
    pd.testing.assert_frame_equal(numbers(fresh.episodes), numbers(b.episodes))
    assert (fresh.episodes.trace_sha256 == b.episodes.trace_sha256).all()


def test_two_workers_and_dask_give_identical_results(tmp_path):
    distributed = pytest.importorskip("distributed")
    exp = make_exp(seeds=2)
    one = run_sweep(exp, tmp_path / "w1", episode_fn=FAKE, character=FakeCharacter(), workers=1)
    two = run_sweep(exp, tmp_path / "w2", episode_fn=FAKE, character=FakeCharacter(), workers=2)
    pd.testing.assert_frame_equal(numbers(one.episodes), numbers(two.episodes))
    assert (one.episodes.trace_sha256 == two.episodes.trace_sha256).all() and (one.episodes.trace_sha256 != "").all()
    pd.testing.assert_frame_equal(numbers(one.episodes), numbers(reference(exp)))
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None, silence_logs=40) as cluster:
        dk = run_sweep(exp, tmp_path / "dask", episode_fn=fake_episode, character=FakeCharacter(),
                       scheduler=cluster.scheduler_address)
        assert dk.ran == 16
        # the command line's --scheduler, against the same cluster
        from typer.testing import CliRunner
        import typer

        from deficit.cli.sweep import sweep

        app = typer.Typer()
        app.command()(sweep)
        r = CliRunner().invoke(app, ["--motion", "walk", "--group", "gluteus_medius", "--group", "plantar_flexors",
                                     "--levels", "1,0.8,0.6,0.4", "--seeds", "2", "--out", str(tmp_path / "cli"),
                                     "--scheduler", cluster.scheduler_address, "--episode-fn", FAKE,
                                     "--character", "test_sweep:FakeCharacter"])
        assert r.exit_code == 0, r.output
    pd.testing.assert_frame_equal(numbers(one.episodes), numbers(pd.read_parquet(tmp_path / "cli" / "episodes.parquet")))
    pd.testing.assert_frame_equal(numbers(one.episodes), numbers(dk.episodes))
    for eid in one.episodes.episode_id[:3]:
        a = read_traces(tmp_path / "w1" / "traces" / f"{eid}.parquet")
        b = read_traces(tmp_path / "dask" / "traces" / f"{eid}.parquet")
        assert np.array_equal(a.activations, b.activations) and a.muscle_names == b.muscle_names
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "w1" / "tolerance.csv"),
                                  pd.read_csv(tmp_path / "dask" / "tolerance.csv"))


def _cli_cmd(out, *extra):
    return [sys.executable, "-c", "from deficit.cli import main; main()", "sweep", "--motion", "walk", "--group", "gluteus_medius",
            "--group", "plantar_flexors", "--levels", "1,0.8,0.6,0.4,0.2", "--seeds", "3", "--workers", "2",
            "--out", str(out), "--episode-fn", FAKE, "--character", "test_sweep:FakeCharacter", *extra]


def _wait_parts(parts: Path, n: int, proc, timeout_s: float = 60.0) -> None:
    deadline = time.time() + timeout_s
    while time.time() < deadline and proc.poll() is None:
        if parts.is_dir() and len(list(parts.glob("*.json"))) >= n:
            return
        time.sleep(0.02)
    raise AssertionError(f"the sweep did not store {n} episodes in time: {proc.poll()}")


def test_ctrl_c_and_sigkill_subprocess_then_resume_runs_only_the_rest(tmp_path):
    out = tmp_path / "r"
    parts = out / "parts"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(HERE), str(ROOT)]), "FAKE_EPISODE_SLEEP_S": "0.25"}
    popen = dict(env=env, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    # 1. Ctrl-C (SIGINT to the whole process group, as a terminal sends it)
    proc = subprocess.Popen(_cli_cmd(out), **popen)
    _wait_parts(parts, 3, proc)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err.decode()[-2000:]
    assert b"rerun the same command to resume" in err
    after_int = {p.stem for p in parts.glob("*.json")}
    assert len(pd.read_parquet(out / "episodes.parquet")) == len(after_int)  # consolidated on the way out
    # 2. SIGKILL: no clean-up at all
    proc = subprocess.Popen(_cli_cmd(out), **popen)
    _wait_parts(parts, len(after_int) + 4, proc)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(10)
    assert proc.returncode == -signal.SIGKILL
    done_before = {p.stem for p in parts.glob("*.json")}
    assert after_int < done_before and len(done_before) < 30, len(done_before)
    # nothing stored is partial: every part parses; a consolidated table, if any, reads fully
    for p in parts.glob("*.json"):
        json.loads(p.read_text())
    assert len(pd.read_parquet(out / "episodes.parquet")) <= len(done_before)
    time.sleep(0.6)  # orphaned workers finish their episode and exit (they never write)
    # 3. the same command again runs only the rest
    r = subprocess.run(_cli_cmd(out, "--json"), env={**env, "FAKE_EPISODE_SLEEP_S": "0"}, cwd=tmp_path,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout[: r.stdout.rindex("}") + 1])
    assert summary["skipped"] == len(done_before)
    assert summary["ran"] == 30 - len(done_before)
    ep = pd.read_parquet(out / "episodes.parquet")
    assert len(ep) == 30 and ep.episode_id.is_unique
    runs = json.loads((out / "manifest.json").read_text())["runs"]
    assert [x["status"] for x in runs] == ["interrupted", "running", "complete"]  # the killed run never finished
    clean = reference(apply_overrides(None, motions=["walk"], groups=["gluteus_medius", "plantar_flexors"],
                                      levels=[1, 0.8, 0.6, 0.4, 0.2], seeds=3))
    pd.testing.assert_frame_equal(numbers(ep), numbers(clean))


def test_cli_errors_and_json(tmp_path, monkeypatch):
    from typer.testing import CliRunner
    import typer

    from deficit.cli.sweep import sweep

    monkeypatch.chdir(tmp_path)
    app = typer.Typer()
    app.command()(sweep)
    run = CliRunner().invoke
    base = ["--episode-fn", FAKE, "--character", "test_sweep:FakeCharacter"]
    r = run(app, ["--help"])
    assert r.exit_code == 0 and "deficit sweep --motion walk" in r.output
    r = run(app, ["--motion", "walk", "--group", "gluteus_medus", *base])
    assert r.exit_code == 2 and "closest: gluteus_medius" in r.output
    r = run(app, ["--motion", "walk", "--group", "trunk", "--levels", "1,1.5", *base])
    assert r.exit_code == 2 and "1.5 is outside [0, 1]" in r.output
    r = run(app, ["--config", "nope.yaml", *base])
    assert r.exit_code == 2 and "nope.yaml: experiment file not found" in r.output
    r = run(app, ["--motion", "wlak", "--group", "trunk", *base])
    assert r.exit_code == 2 and "Did you mean walk" in r.output
    r = run(app, ["--motion", "walk", "--group", "trunk", "--policy", "missing.pt", *base])
    assert r.exit_code == 2 and "policy file 'missing.pt' not found" in r.output
    r = run(app, ["--motion", "walk", "--group", "trunk", "--levels", "1,0.5", "--out", "o", "--json", *base])
    assert r.exit_code == 0, r.output
    js = json.loads(r.stdout[: r.stdout.index("\n}\n") + 2])
    assert js["total"] == 2 and js["ran"] == 2 and js["tolerance"][0]["target"] == "trunk"
    assert (tmp_path / "o" / "tolerance.csv").is_file()


def test_bench_sweep_reports_throughput(monkeypatch):
    from deficit.bench.throughput import bench_sweep

    # Episodes that wait 0.4 s without using the CPU: two workers overlap them whatever else runs on
    # the 2 shared cores, so the bench must see two workers finish the same episodes faster; the
    # old check (speedup == ratio of the rates) held by construction, even with no parallelism.
    episodes, wait_s = 4, 0.4
    monkeypatch.setenv("FAKE_EPISODE_SLEEP_S", str(wait_s))
    r = bench_sweep("walk", "trunk", episodes=episodes, duration_s=None, episode_fn=FAKE, character=FakeCharacter())
    for n in (1, 2):
        w = r["workers"][n]
        # n workers cannot beat n episodes per wait: 60 n / 0.4 s = 150 n episodes/min
        assert 0 < w["episodes_per_min"] <= 60.0 * n / wait_s, (n, w)
        assert w["startup_s"] >= 0 and w["run_wall_s"] >= episodes / n * wait_s
        # every episode counted once: the fake one simulates CLIP_FRAMES / 30 s = 2 s
        assert w["sim_time_s"] == pytest.approx(episodes * CLIP_FRAMES / 30.0)
        assert 0 < w["steady_episodes_per_min"] <= 60.0 * n / wait_s, (n, w)
    # After each worker's first episode (imports): ideal 2.0, measured 1.99; workers taking turns
    # give 1.0: the parallelism check. Overall, start-up included, measured 1.39 on a busy machine and
    # 1.14 with two other simulations on the 2 cores (the start-ups are CPU-bound, the waits are not):
    # only "not slower" is asserted for it.
    assert r["steady_speedup"] > 1.5, r["workers"]
    assert r["speedup"] > 1.0, r["workers"]


# --------------------------------------------------------------------------------------------
# Results that must not silently go wrong (issue 13)


def _clean_tolerance(exp, tmp_path, name="clean"):
    return run_sweep(exp, tmp_path / name, episode_fn=FAKE, character=FakeCharacter()).tolerance


def test_errored_episodes_are_no_outcome_and_are_retried(tmp_path, monkeypatch):
    """A killed worker (error:WorkerDied) and a raising episode (error:RuntimeError) are not
    failures: their rows are incomplete (no false first failing level), the sweep is not complete,
    and the next run retries them, keeping the old tracebacks; then the tables equal a clean run's."""
    exp = make_exp(groups=["gluteus_medius", "trunk", "hip_flexors"], levels=[1.0, 0.6, 0.2], seeds=2)
    out = tmp_path / "r"
    monkeypatch.setenv("FAKE_EPISODE_BREAK", "trunk=crash,hip_flexors=raise")
    s = run_sweep(exp, out, episode_fn=FAKE, character=FakeCharacter(), workers=2)
    assert s.ran == 18 and s.errored == 8 and not s.complete and s.failed == 8
    tol = s.tolerance.set_index("target")
    # trunk and hip flexors succeed at 100 %; every weaker episode errored: nothing failed
    for t in ("trunk", "hip_flexors"):
        assert tol.loc[t, "tolerated_level"] == 1.0, tol.loc[t]
        assert math.isnan(tol.loc[t, "first_failing_level"]) and not tol.loc[t, "complete"]
        assert tol.loc[t, "errors"] == 4 and tol.loc[t, "success_0.6"] == 0 and math.isnan(tol.loc[t, "frames_0.6"])
    assert bool(tol.loc["gluteus_medius", "complete"]) and tol.loc["gluteus_medius", "errors"] == 0
    csv = pd.read_csv(out / "tolerance.csv").set_index("target")
    assert not csv.loc["trunk", "complete"] and math.isnan(csv.loc["trunk", "first_failing_level"])
    assert any("8 episode(s) ended in an error" in w and "error:WorkerDied x4" in w
               and "error:RuntimeError x4" in w and "rerun" in w for w in s.warnings), s.warnings
    assert not [w for w in s.warnings if "fails at 100 %" in w]
    man = json.loads((out / "manifest.json").read_text())
    assert man["complete"] is False and man["runs"][-1]["status"] == "incomplete"
    assert s.to_json()["complete"] is False and s.to_json()["errored"] == 8
    errors = json.loads((out / "errors.json").read_text())
    assert len(errors) == 8 and sum("transient trouble" in v for v in errors.values()) == 4
    assert len(list((out / "parts").glob("*.json"))) == 18, "an incomplete sweep keeps its parts"
    # the cause is fixed: the rerun retries exactly the errored episodes
    monkeypatch.delenv("FAKE_EPISODE_BREAK")
    again = run_sweep(exp, out, episode_fn=FAKE, character=FakeCharacter(), workers=2)
    assert (again.retried, again.ran, again.skipped, again.errored) == (8, 8, 10, 0) and again.complete
    history = json.loads((out / "errors_history.json").read_text())
    assert len(history) == 8 and {h["fall_reason"] for h in history} == {"error:WorkerDied", "error:RuntimeError"}
    assert sum("transient trouble" in h["error"] for h in history) == 4
    assert json.loads((out / "errors.json").read_text()) == {}
    assert json.loads((out / "manifest.json").read_text())["complete"] is True
    pd.testing.assert_frame_equal(numbers(again.episodes), numbers(reference(exp)))
    pd.testing.assert_frame_equal(again.tolerance, _clean_tolerance(exp, tmp_path))
    # a third run reuses everything
    third = run_sweep(exp, out, episode_fn=FAKE, character=FakeCharacter())
    assert (third.ran, third.retried, third.skipped) == (0, 0, 18), third.rejected


def test_timeout_is_retried_not_a_failure(tmp_path):
    exp = make_exp(groups=["trunk"], levels=[1.0, 0.5], seeds=1, options={"hang_for": ["trunk"]})
    s = run_sweep(exp, tmp_path / "r", episode_fn=FAKE, character=FakeCharacter(), episode_timeout_s=1.0)
    row = s.tolerance.iloc[0]
    assert s.errored == 1 and not s.complete and not row.complete and math.isnan(row.first_failing_level)
    assert row.tolerated_level == 1.0


def test_diverged_stays_an_outcome(tmp_path):
    exp = make_exp(groups=["hip_flexors"], levels=[1.0, 0.5], seeds=1, options={"diverge_for": ["hip_flexors"]})
    s = run_sweep(exp, tmp_path / "r", episode_fn=FAKE, character=FakeCharacter())
    row = s.tolerance.iloc[0]
    assert s.complete and s.errored == 0 and row.complete and row.first_failing_level == 1.0
    again = run_sweep(exp, tmp_path / "r", episode_fn=FAKE, character=FakeCharacter())
    assert (again.ran, again.retried) == (0, 0)


def _corpus_rows(rng, n_levels=4, n_seeds=3):
    """Random per-level outcomes with errors and divergences: (configs, rows)."""
    cfgs, rows = [], []
    levels = [1.0, 0.8, 0.6, 0.4, 0.2][:n_levels]
    for L in levels:
        for seed in range(n_seeds):
            c = EpisodeConfig(motion="m", strength={"a": L}, target="a", level=L, seed=seed)
            cfgs.append(c)
            kind = rng.choice(["ok", "ok", "ok", "fail", "error", "diverged", "missing"])
            if kind == "missing":
                continue
            rows.append({"episode_id": c.episode_id(), "motion": "m", "target": "a", "muscles": "a", "side": "both",
                         "level": L, "seed": seed, "success": kind == "ok",
                         "survived_frames": 60 if kind == "ok" else (0 if kind == "error" else 30),
                         "clip_frames": 60,
                         "fall_reason": {"ok": "", "fail": "pelvis_low", "error": "error:WorkerDied",
                                         "diverged": "diverged"}[kind]})
    return cfgs, rows


def _expected_tolerance(rows, levels, n_seeds):
    """The rule written out plainly: walk down; a level is decided when every seed has an
    outcome (errors have none) or one seed failed."""
    tol, fail = math.nan, math.nan
    for L in levels:
        at = [r for r in rows if r["level"] == L and not r["fall_reason"].startswith("error:")]
        if any(not r["success"] for r in at):
            fail = L
            break
        if len(at) == n_seeds:
            tol = L
            continue
        break
    return tol, fail


def test_one_tolerance_rule_for_sweep_report_and_thesis():
    """tolerance.csv, the report's recomputed table and the thesis comparison agree on a random
    corpus of outcomes with errors (no outcome), divergences (failures) and missing episodes."""
    from deficit.experiments.tolerance import baseline_failures
    from deficit.report.tables import compute_tolerance
    from deficit.experiments.thesis import tolerance as thesis_tolerance

    rng = np.random.default_rng(7)
    n_err = 0
    for _ in range(150):
        cfgs, rows = _corpus_rows(rng)
        levels = sorted({c.level for c in cfgs}, reverse=True)
        want_tol, want_fail = _expected_tolerance(rows, levels, 3)
        df = pd.DataFrame(rows, columns=["episode_id", "motion", "target", "muscles", "side", "level", "seed",
                                         "success", "survived_frames", "clip_frames", "fall_reason"])
        n_err += int(df.fall_reason.str.startswith("error:").sum())
        sw = tolerance_table(df, cfgs).iloc[0]
        complete = len(rows) == len(cfgs) and not df.fall_reason.str.startswith("error:").any()
        assert bool(sw.complete) == complete
        np.testing.assert_equal((sw.tolerated_level, sw.first_failing_level), (want_tol, want_fail))
        if len(df):
            rep = compute_tolerance(df, expected_seeds=3).iloc[0]
            np.testing.assert_equal((rep.tolerated_level, rep.first_failing_level), (want_tol, want_fail))
            assert bool(rep.incomplete) == (not complete)
            if len(rows) == len(cfgs):  # the thesis reads complete sweeps
                th_tol, th_fail, _ = thesis_tolerance(rows)
                np.testing.assert_equal((th_tol, th_fail), (want_tol, want_fail))
            full = df[df.level == 1.0]
            warned = bool(baseline_failures(df))
            assert warned == bool(((~full.success) & ~full.fall_reason.str.startswith("error:")).any())
    assert n_err > 50  # the corpus really holds errors


def _interrupted(tmp_path, exp, n=8):
    out = tmp_path / "r"
    seen = []

    def stop(done, total, row):
        if row is not None:
            seen.append(row["episode_id"])
            if len(seen) == n:
                raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep(exp, out, episode_fn=FAKE, character=FakeCharacter(), progress=stop)
    return out, seen


def test_report_loader_skips_invalid_parts_and_moves_nothing(tmp_path):
    """The report reads a sweep in progress through the sweep's own checks: a part that is not the
    planned episode, holds impossible values, has a trace other than the one written with it, or
    belongs to no episode of plan.json is left out and named on the page; nothing is moved."""
    from deficit.report.html import render_report
    from deficit.report.load import load_results

    exp = make_exp()
    out, done = _interrupted(tmp_path, exp, n=8)
    parts, traces = out / "parts", out / "traces"
    for name in ("episodes.parquet", "episodes.csv", "tolerance.csv"):
        (out / name).unlink()  # as after a SIGKILL before the first consolidation: the parts are the only record
    part = {eid: json.loads((parts / f"{eid}.json").read_text()) for eid in done}
    (parts / f"{done[0]}.json").write_text(json.dumps({**part[done[0]], "level": 0.25}))
    (parts / f"{done[1]}.json").write_text(json.dumps({**part[done[1]], "survived_frames": -999}))
    (traces / f"{done[2]}.parquet").write_bytes((traces / f"{done[3]}.parquet").read_bytes())
    (parts / "feedfacecafebeef.json").write_text(json.dumps({**part[done[4]], "episode_id": "feedfacecafebeef"}))
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}

    res = load_results(out)
    assert set(res.episodes["episode_id"]) == set(done[3:])
    invalid = sorted(w for w in res.warnings if w.startswith("skipped invalid part"))
    assert len(invalid) == 4, res.warnings
    why = {w.split(":")[0].removeprefix("skipped invalid part "): w for w in invalid}
    assert "level 0.25 is not the plan's" in why[f"parts/{done[0]}.json"]
    assert "survived_frames -999" in why[f"parts/{done[1]}.json"]
    assert "sha256 differs" in why[f"parts/{done[2]}.json"]
    assert "not an episode of this sweep's plan.json" in why["parts/feedfacecafebeef.json"]
    page = render_report(out, tmp_path / "page.html").html.read_text(encoding="utf-8")
    assert f"skipped invalid part parts/{done[0]}.json" in page
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before  # the report moves nothing


def test_invalid_parts_and_traces_are_set_aside_and_rerun(tmp_path):
    """A malformed-results corpus made here: parts with impossible values or another identity,
    foreign and unreadable parts, deleted, truncated and swapped traces. Each is moved to
    rejected/ with a reason (nothing deleted) and its episode is run again."""
    exp = make_exp()  # 16 episodes
    out, done = _interrupted(tmp_path, exp, n=12)
    parts, traces = out / "parts", out / "traces"
    part = {eid: json.loads((parts / f"{eid}.json").read_text()) for eid in done}

    def rewrite(eid, **change):
        (parts / f"{eid}.json").write_text(json.dumps({**part[eid], **change}))

    rewrite(done[0], level=7.5)
    rewrite(done[1], survived_frames=-999)
    rewrite(done[2], seed=99)
    rewrite(done[3], target="trunk")
    rewrite(done[4], episode_id="0123456789abcdef")
    rewrite(done[5], success="yes")
    (traces / f"{done[6]}.parquet").unlink()
    data = (traces / f"{done[7]}.parquet").read_bytes()
    (traces / f"{done[7]}.parquet").write_bytes(data[: len(data) // 2])
    (traces / f"{done[8]}.parquet").write_bytes((traces / f"{done[9]}.parquet").read_bytes())
    (parts / "feedfacecafebeef.json").write_text(json.dumps({**part[done[10]], "episode_id": "feedfacecafebeef"}))
    (parts / "0000000000000000.json").write_text("{not json")
    kept = set(done[9:])  # untouched ones (done[10]'s own part is fine)
    # as after a SIGKILL before the first consolidation: the parts are the only record
    import shutil

    shutil.copytree(out, tmp_path / "with_table")
    for f in ("episodes.parquet", "episodes.csv", "tolerance.csv"):
        (out / f).unlink()
    ran = []
    s = run_sweep(exp, out, episode_fn=FAKE, character=FakeCharacter(),
                  progress=lambda d, t, r: r is not None and ran.append(r["episode_id"]))
    reasons = dict(s.rejected)
    assert set(reasons) == set(done[:9]) | {"feedfacecafebeef", "0000000000000000"}, reasons
    assert "level 7.5" in reasons[done[0]] and "survived_frames -999" in reasons[done[1]]
    assert "seed 99" in reasons[done[2]] and "target 'trunk'" in reasons[done[3]]
    assert "0123456789abcdef" in reasons[done[4]] and "success 'yes'" in reasons[done[5]]
    assert "missing" in reasons[done[6]] and "sha256" in reasons[done[7]] and "sha256" in reasons[done[8]]
    assert "plan" in reasons["feedfacecafebeef"] and "readable" in reasons["0000000000000000"]
    assert set(ran) == set(exp_ids(exp)) - kept and s.complete and s.ran == 16 - len(kept)
    assert any("set aside" in w and "rejected" in w for w in s.warnings)
    # nothing deleted: every rejected part is in rejected/, with the reasons in rejected.json
    rej = out / "rejected"
    index = json.loads((rej / "rejected.json").read_text())
    assert {e["episode_id"] for e in index} == set(reasons)
    names = {p.name for p in rej.iterdir()}
    for e in index:
        assert e["reason"] in (reasons[e["episode_id"]], "the trace of the unreadable part above")
        assert set(e["files"]) <= names
    assert json.loads(next(rej.glob(f"{done[0]}.*.json")).read_text())["level"] == 7.5
    assert len(next(rej.glob(f"{done[7]}.*.parquet")).read_bytes()) == len(data) // 2  # the truncated trace kept
    assert len(list(rej.glob(f"{done[4]}.*.parquet"))) == 1  # the trace of a part that names another id
    pd.testing.assert_frame_equal(numbers(s.episodes), numbers(reference(exp)))
    # every stored trace is the one its row names
    from deficit.experiments.provenance import sha256_file

    for eid, sha in zip(s.episodes.episode_id, s.episodes.trace_sha256):
        assert sha256_file(traces / f"{eid}.parquet") == sha
    again = run_sweep(exp, out, episode_fn=FAKE, character=FakeCharacter())
    assert again.ran == 0 and again.rejected == []
    # with the consolidated table still there, a bad part falls back to its (valid) row there:
    # no rerun; a bad trace is bad for both, so those episodes run again
    ran.clear()
    t = run_sweep(exp, tmp_path / "with_table", episode_fn=FAKE, character=FakeCharacter(),
                  progress=lambda d, t, r: r is not None and ran.append(r["episode_id"]))
    assert set(dict(t.rejected)) == set(reasons)
    assert set(ran) == set(exp_ids(exp)) - set(done) | set(done[6:9]), ran
    pd.testing.assert_frame_equal(numbers(t.episodes), numbers(reference(exp)))
    for eid, sha in zip(t.episodes.episode_id, t.episodes.trace_sha256):
        assert sha256_file(tmp_path / "with_table" / "traces" / f"{eid}.parquet") == sha


def exp_ids(exp):
    return expand(exp, FakeCharacter()).episode_ids()


def test_complete_sweep_checks_its_consolidated_rows(tmp_path):
    """After a sweep completes (parts folded into episodes.parquet), a deleted trace or an edited
    row is still noticed: the row records its trace's sha256."""
    exp = make_exp(seeds=1)
    out = tmp_path / "r"
    s = run_sweep(exp, out, episode_fn=FAKE, character=FakeCharacter())
    assert s.complete and not list((out / "parts").glob("*.json"))
    ep = pd.read_parquet(out / "episodes.parquet")
    a, b = ep.episode_id.iloc[0], ep.episode_id.iloc[3]
    (out / "traces" / f"{a}.parquet").unlink()
    ep.loc[ep.episode_id == b, "level"] = 0.5
    ep.to_parquet(out / "episodes.parquet")
    again = run_sweep(exp, out, episode_fn=FAKE, character=FakeCharacter())
    assert dict(again.rejected).keys() == {a, b} and again.ran == 2 and again.complete
    pd.testing.assert_frame_equal(numbers(again.episodes), numbers(s.episodes))
    assert (out / "traces" / f"{a}.parquet").is_file()


def test_rows_from_before_trace_hashes_are_still_checked(tmp_path):
    """Results stored before trace_sha256 existed (no such column) resume without reruns when
    their traces are whole, and a missing or truncated trace is still caught."""
    exp = make_exp(seeds=1)
    out = tmp_path / "r"
    run_sweep(exp, out, episode_fn=FAKE, character=FakeCharacter())
    ep = pd.read_parquet(out / "episodes.parquet").drop(columns=["trace_sha256"])
    ep.to_parquet(out / "episodes.parquet")
    a, b = ep.episode_id.iloc[1], ep.episode_id.iloc[2]
    (out / "traces" / f"{a}.parquet").unlink()
    data = (out / "traces" / f"{b}.parquet").read_bytes()
    (out / "traces" / f"{b}.parquet").write_bytes(data[:100])
    s = run_sweep(exp, out, episode_fn=FAKE, character=FakeCharacter())
    assert dict(s.rejected).keys() == {a, b} and s.ran == 2
    assert (s.episodes.trace_sha256.str.len() == 64).all()  # recorded from now on


def test_episode_identity_is_content_not_path(tmp_path):
    """Moving a clip (and a policy) keeps the episode ids, so the sweep resumes; editing the clip
    in place changes them, so its old results are refused, naming the file. Built-in motion names
    keep the ids they always had."""
    data = tmp_path / "data"
    data.mkdir()
    (data / "mine.bvh").write_text("HIERARCHY\nROOT a\n")
    (data / "p.pt").write_bytes(b"weights")

    def exp_at(d):
        return apply_overrides(None, motions=[str(d / "mine.bvh")], groups=["trunk"], levels=[1.0, 0.5], seeds=1,
                               policy=str(d / "p.pt"))

    out = tmp_path / "r"
    first = run_sweep(exp_at(data), out, episode_fn=FAKE, character=FakeCharacter())
    ids = set(first.episodes.episode_id)
    cfg = expand(exp_at(data), FakeCharacter()).configs[0]
    assert set(cfg.identity) == {"motion", "policy"} and cfg.identity["motion"].startswith("sha256:")
    moved = tmp_path / "elsewhere" / "data"
    moved.parent.mkdir()
    data.rename(moved)
    again = run_sweep(exp_at(moved), out, episode_fn=FAKE, character=FakeCharacter())
    assert (again.ran, again.skipped) == (0, 2) and set(again.episodes.episode_id) == ids
    assert set(again.episodes.motion) == {str(moved / "mine.bvh")}  # rows follow the data
    assert not [w for w in again.warnings if "changed" in w]
    man = json.loads((out / "manifest.json").read_text())
    assert man["config"]["motions"][0]["motion"] == str(moved / "mine.bvh")
    (moved / "mine.bvh").write_text("HIERARCHY\nROOT b\n")
    with pytest.raises(SweepError, match=r"different sweep.*mine\.bvh \(sha256"):
        run_sweep(exp_at(moved), out, episode_fn=FAKE, character=FakeCharacter())
    # built-in names: no identity, the historical ids
    c = expand(make_exp(seeds=1), FakeCharacter()).configs[0]
    assert c.identity == {}
    assert c.episode_id() == EpisodeConfig(**{k: v for k, v in c.to_dict().items() if k != "identity"}).episode_id()


def test_missing_clip_path_is_refused_by_expand(tmp_path):
    clip = tmp_path / "gone.bvh"
    clip.write_text("x")
    exp = apply_overrides(None, motions=[str(clip)], groups=["trunk"], levels=[1.0])
    clip.unlink()
    with pytest.raises(SweepError, match="gone.bvh"):
        expand(exp, FakeCharacter())


def test_bad_options_are_refused_before_any_episode(tmp_path):
    """The real episode function: an unknown option or a bad value stops the sweep before the
    first episode (nothing written), naming the option, the value and what was expected."""
    for options, message in [({"coordinatr": "network"}, "coordinatr: unknown option; closest: coordinator"),
                             ({"sim_hz": "fast"}, "sim_hz: 'fast': expected a physics rate in Hz between 60"),
                             ({"fatigue": "yes"}, "fatigue: 'yes': expected true or false"),
                             ({"coordinator_every": 0}, "coordinator_every: 0: expected an integer >= 1"),
                             ({"layer": "wholebody"}, "layer: 'wholebody': expected deepmimic_walk, tracking")]:
        exp = make_exp(groups=["trunk"], levels=[1.0], seeds=1, options=options)  # bypasses file validation
        with pytest.raises(SweepError) as e:
            run_sweep(exp, tmp_path / "r", character=FakeCharacter())
        assert message in str(e.value) and "\n" not in str(e.value), str(e.value)
        assert not (tmp_path / "r").exists()
    with pytest.raises(SweepError, match="--episode-timeout 0"):
        run_sweep(make_exp(), tmp_path / "r", episode_fn=FAKE, character=FakeCharacter(), episode_timeout_s=0)
    with pytest.raises(SweepError, match="--episode-timeout nan"):
        run_sweep(make_exp(), tmp_path / "r", episode_fn=FAKE, character=FakeCharacter(),
                  episode_timeout_s=float("nan"))
    assert not (tmp_path / "r").exists()


def _app():
    import typer

    from deficit.cli.sweep import sweep

    app = typer.Typer()
    app.command()(sweep)
    return app


def test_cli_refuses_bad_inputs_before_any_episode(tmp_path, monkeypatch):
    """exit 2 and one line naming the file/field/value, before any episode, for a corpus of bad
    inputs written here; the real episode function and character (nothing is simulated)."""
    from typer.testing import CliRunner

    monkeypatch.chdir(tmp_path)
    (tmp_path / "garbage.pt").write_bytes(b"\x80\x04not a checkpoint")
    (tmp_path / "garbage.bvh").write_text("HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 zero\n")
    cases = {
        "options.yaml": ("motions: [walk]\ngroups: [gluteus_medius]\noptions: {coordinatr: network}\n",
                         "options.yaml: options: coordinatr: unknown option; closest: coordinator"),
        "hz.yaml": ("motions: [balance]\ngroups: [gluteus_medius]\noptions:\n  sim_hz: fast\n",
                    "hz.yaml: options: sim_hz: 'fast': expected a physics rate"),
        "seeds.yaml": ("motions: [walk]\ngroups: [gluteus_medius]\nseeds: three\n",
                       "seeds.yaml: seeds: 'three': expected a count (an integer >= 1) or a list of seeds"),
        "neg.yaml": ("motions: [walk]\ngroups: [gluteus_medius]\nseeds: [0, -5]\n",
                     "neg.yaml: seeds: seed -5 is not a non-negative integer"),
        "policy.yaml": ("motions: [balance]\ngroups: [gluteus_medius]\npolicy: garbage.pt\n", "garbage.pt"),
        "clip.yaml": ("motions: [garbage.bvh]\ngroups: [gluteus_medius]\n", "garbage.bvh"),
    }
    run = CliRunner().invoke
    for name, (text, message) in cases.items():
        (tmp_path / name).write_text(text)
        r = run(_app(), ["--config", name, "--out", "o"])
        assert r.exit_code == 2, (name, r.output)
        assert message in r.output, (name, r.output)
        lines = [ln for ln in r.output.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("error:"), (name, r.output)
        assert not (tmp_path / "o").exists(), name
    (tmp_path / "latin1.yaml").write_bytes("motions: [walk]\n# Müller\n".encode("latin-1"))
    r = run(_app(), ["--config", "latin1.yaml"])
    assert r.exit_code == 2 and "latin1.yaml: line 2: not UTF-8 text" in r.output, r.output
    for flags, message in [(["--episode-timeout", "0"], "--episode-timeout 0"),
                           (["--episode-timeout", "nan"], "--episode-timeout nan"),
                           (["--duration", "inf"], "--duration: Input should be a finite number"),
                           (["--seeds", "-5"], "--seeds")]:
        r = run(_app(), ["--motion", "balance", "--group", "gluteus_medius", "--out", "o", *flags])
        assert r.exit_code == 2 and message in r.output, (flags, r.output)
        assert not (tmp_path / "o").exists()


def test_cli_out_under_a_file_or_unwritable_and_workers_capped(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    import tempfile

    monkeypatch.chdir(tmp_path)
    base = ["--motion", "walk", "--group", "trunk", "--levels", "1,0.5", "--episode-fn", FAKE,
            "--character", "test_sweep:FakeCharacter"]
    run = CliRunner().invoke
    (tmp_path / "afile").write_text("mine")
    r = run(_app(), [*base, "--out", "afile/sub"])
    assert r.exit_code == 2 and "--out afile/sub: is under afile, which is a file" in r.output, r.output
    assert (tmp_path / "afile").read_text() == "mine"
    r = run(_app(), [*base, "--out", "afile"])
    assert r.exit_code == 2 and "--out afile: is a file" in r.output, r.output
    # a complete sweep in a directory that became read-only (simulated: this may run as root)
    r = run(_app(), [*base, "--out", "done"])
    assert r.exit_code == 0, r.output
    before = {p: p.read_bytes() for p in (tmp_path / "done").rglob("*") if p.is_file()}
    real = tempfile.mkstemp

    def refuse(*a, dir=None, **kw):
        if dir is not None and Path(dir).resolve().is_relative_to((tmp_path / "done").resolve()):
            raise PermissionError(13, "Permission denied", str(dir))
        return real(*a, dir=dir, **kw)

    monkeypatch.setattr(tempfile, "mkstemp", refuse)
    r = run(_app(), [*base, "--out", "done"])
    assert r.exit_code == 2 and "--out done: cannot write in done (Permission denied)" in r.output, r.output
    assert {p: p.read_bytes() for p in (tmp_path / "done").rglob("*") if p.is_file()} == before
    monkeypatch.setattr(tempfile, "mkstemp", real)
    # --workers above the cores: capped, with a warning; same results
    cores = len(os.sched_getaffinity(0))
    r = run(_app(), [*base, "--out", "many", "--workers", str(cores + 3), "--json"])
    assert r.exit_code == 0, r.output
    assert f"--workers {cores + 3}: " in r.output and f"using {cores} workers" in r.output
    assert json.loads((tmp_path / "many" / "manifest.json").read_text())["runs"][-1]["workers"] == cores
    r = run(_app(), ["--help"])
    assert "capped" in r.output


def test_cli_json_says_incomplete_while_errors_remain(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("FAKE_EPISODE_BREAK", "trunk=raise")
    base = ["--motion", "walk", "--group", "trunk", "--levels", "1,0.5", "--out", "o", "--json", "--episode-fn",
            FAKE, "--character", "test_sweep:FakeCharacter"]
    r = CliRunner().invoke(_app(), base)
    assert r.exit_code == 3, r.output  # errored episodes: no outcome, so the sweep did not finish
    js = json.loads(r.stdout[: r.stdout.index("\n}\n") + 2])
    assert js["complete"] is False and js["errored"] == 1 and js["tolerance"][0]["complete"] is False
    assert "INCOMPLETE" in r.output and "1 episode(s) ended in an error" in r.output
    last = r.stderr.strip().splitlines()[-1]
    assert last == "incomplete: 1 episodes errored; rerun the same command to retry them", r.stderr
    monkeypatch.delenv("FAKE_EPISODE_BREAK")
    r = CliRunner().invoke(_app(), base)
    assert r.exit_code == 0, r.output
    js = json.loads(r.stdout[: r.stdout.index("\n}\n") + 2])
    assert js["complete"] is True and js["retried"] == 1 and js["errored"] == 0 and js["ran"] == 1


# --------------------------------------------------------------------------------------------
# Real episodes (deficit.sim.episode.run_episode)


def _real_available():
    try:
        from deficit.sim.episode import run_episode  # noqa: F401
        from deficit.model import load_character  # noqa: F401
    except Exception as e:  # not written yet
        return False, str(e)
    return True, ""


needs_sim = pytest.mark.skipif(not _real_available()[0], reason="deficit.sim.episode.run_episode not available yet")


@needs_sim
def test_real_one_episode_sweep(tmp_path):
    from deficit.model import load_character

    ch = load_character("humanoid")
    exp = apply_overrides(None, motions=["walk"], groups=["gluteus_medius"], levels=[0.6], seeds=1, duration_s=0.5)
    s = run_sweep(exp, tmp_path / "r", workers=1)
    assert (s.ran, s.failed) == (1, 0), s.errors
    row = s.episodes.iloc[0]
    # the stored row is exactly what the episode itself computes (0.5 s of walking at 60%: 15 frames)
    from deficit.sim.episode import run_episode

    direct = run_episode(expand(exp).configs[0], traces=False)
    assert row.clip_frames == 15 and row.survived_frames == direct.survived_frames == 15
    assert row.sim_time_s == pytest.approx(0.5, abs=1 / 240) and row.effort == direct.effort
    assert row.torque_shortfall == direct.torque_shortfall and bool(row.success) == direct.success
    assert row.muscles == ";".join(ch.resolve("gluteus_medius", "both"))
    assert np.isfinite(row["act_mean__gluteus_medius"]) and np.isfinite(row.effort)
    tr = read_traces(tmp_path / "r" / "traces" / f"{row.episode_id}.parquet")
    assert tr.muscle_names == list(ch.muscle_names)
    man = json.loads((tmp_path / "r" / "manifest.json").read_text())
    assert man["files"]["model"] and man["files"]["clips"] and man["files"]["policies"]


@needs_sim
@pytest.mark.slow
def test_real_sweep_determinism_across_workers_and_resume(tmp_path):
    from deficit.model import load_character

    from deficit.motion.clips import available_builtins

    ch = load_character("humanoid")
    motion = "balance" if "balance" in available_builtins() else available_builtins()[0]
    exp = apply_overrides(None, motions=[motion], groups=["gluteus_medius"], levels=[1.0, 0.4], seeds=1,
                          duration_s=2.0)
    a = run_sweep(exp, tmp_path / "a", workers=2)
    assert a.ran == 2 and a.failed == 0, a.errors
    ep = a.episodes
    assert (ep.sim_time_s > 0).all() and (ep.clip_frames > 0).all()
    tr = read_traces(tmp_path / "a" / "traces" / f"{ep.episode_id[0]}.parquet")
    assert tr.muscle_names == list(ch.muscle_names) and tr.activations.shape[0] > 10
    b = run_sweep(exp, tmp_path / "b", workers=1)
    pd.testing.assert_frame_equal(numbers(a.episodes), numbers(b.episodes))
    again = run_sweep(exp, tmp_path / "a", workers=2)
    assert (again.ran, again.skipped) == (0, 2)
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None, silence_logs=40) as cluster:
        dk = run_sweep(exp, tmp_path / "dask", scheduler=cluster)
    pd.testing.assert_frame_equal(numbers(a.episodes), numbers(dk.episodes))
    for eid in a.episodes.episode_id:
        ta = read_traces(tmp_path / "a" / "traces" / f"{eid}.parquet")
        td = read_traces(tmp_path / "dask" / "traces" / f"{eid}.parquet")
        assert np.array_equal(ta.activations, td.activations)


# --- issue 17 §2: success rates, the tolerate-rate rule, non-monotone outcomes ----------------------

# seeds that succeed per level (seed < count): 10 seeds; 60 % succeeds more often than 80 % (non-monotone)
_RATE_PASSES = {1.0: 10, 0.8: 8, 0.6: 9, 0.4: 7, 0.2: 0}


def rate_fake_episode(config: EpisodeConfig, *, traces: bool = True) -> EpisodeResult:
    """Succeeds when seed < _RATE_PASSES[level] (for the gluteus_medius target; others always)."""
    ok = config.target != "gluteus_medius" or config.seed < _RATE_PASSES[round(config.level, 6)]
    frames = CLIP_FRAMES if ok else CLIP_FRAMES // 2
    return EpisodeResult.for_config(
        config, survived_frames=frames, clip_frames=CLIP_FRAMES, survived=ok, achieved=ok, success=ok,
        fall_reason="" if ok else "pelvis_low", fall_time_s=math.nan if ok else frames / 30.0,
        tracking_error_rad=0.1, ee_deviation_m=0.05, pelvis_deviation_m=0.02, effort=1.0, torque_shortfall=0.0,
        sim_time_s=frames / 30.0)


def test_sweep_tolerate_rate_rule_rates_and_non_monotone_warning(tmp_path):
    from deficit.experiments.tolerance import wilson_interval

    exp = make_exp(groups=["gluteus_medius", "trunk"], levels=[1.0, 0.8, 0.6, 0.4, 0.2], seeds=10)
    assert exp.tolerate_rate == 0.8
    s = run_sweep(exp, tmp_path / "r", episode_fn="test_sweep:rate_fake_episode", character=FakeCharacter(),
                  traces=False)
    tol = pd.read_csv(tmp_path / "r" / "tolerance.csv").set_index("target")
    gm = tol.loc["gluteus_medius"]
    # rate >= 0.8: 100 % (10/10), 80 % (8/10), 60 % (9/10) tolerated; 40 % (7/10) fails
    assert gm.rule == "rate>=0.8" and gm.tolerated_level == 0.6 and gm.first_failing_level == 0.4
    assert not gm.monotone and tol.loc["trunk", "monotone"]
    assert gm["rate_0.8"] == 0.8 and gm["rate_0.2"] == 0.0
    np.testing.assert_allclose([gm["rate_lo_0.6"], gm["rate_hi_0.6"]], wilson_interval(9, 10))
    assert sum("non-monotone" in w and "gluteus_medius" in w for w in s.warnings) == 1
    assert not any("non-monotone" in w and "trunk" in w for w in s.warnings)
    # the same directory with the all-seeds rule: nothing runs again, the table is recomputed
    s1 = run_sweep(make_exp(groups=["gluteus_medius", "trunk"], levels=[1.0, 0.8, 0.6, 0.4, 0.2], seeds=10,
                            tolerate_rate=1.0),
                   tmp_path / "r", episode_fn="test_sweep:rate_fake_episode", character=FakeCharacter(), traces=False)
    assert s1.ran == 0
    gm = pd.read_csv(tmp_path / "r" / "tolerance.csv").set_index("target").loc["gluteus_medius"]
    assert gm.rule == "rate>=1" and gm.tolerated_level == 1.0 and gm.first_failing_level == 0.8


def test_cli_tolerate_rate_flag(tmp_path, monkeypatch):
    from typer.testing import CliRunner
    import typer

    from deficit.cli.sweep import sweep

    monkeypatch.chdir(tmp_path)
    app = typer.Typer()
    app.command()(sweep)
    base = ["--motion", "walk", "--group", "trunk", "--levels", "1,0.5", "--episode-fn", FAKE,
            "--character", "test_sweep:FakeCharacter"]
    r = CliRunner().invoke(app, [*base, "--tolerate-rate", "1.5"])
    assert r.exit_code == 2 and "--tolerate-rate" in r.output, r.output
    r = CliRunner().invoke(app, [*base, "--tolerate-rate", "0", "--out", "o"])
    assert r.exit_code == 2 and "--tolerate-rate" in r.output, r.output
    r = CliRunner().invoke(app, [*base, "--tolerate-rate", "0.5", "--out", "o"])
    assert r.exit_code == 0, r.output
    assert "rate >=0.5" in r.output
    assert pd.read_csv(tmp_path / "o" / "tolerance.csv")["rule"].tolist() == ["rate>=0.5"]
    r = CliRunner().invoke(app, [*base, "--refine", "1.5", "--out", "o2"])
    assert r.exit_code == 2 and "--refine" in r.output, r.output
    r = CliRunner().invoke(app, [*base, "--refine", "0.2", "--out", "o2"])  # trunk never fails: nothing to refine
    assert r.exit_code == 0, r.output


# --- issue 17 §2: --refine STEP ------------------------------------------------------------------

_REFINE_THRESHOLD = {"gluteus_medius": 0.53, "plantar_flexors": 0.71, "trunk": 0.0}


def threshold_fake_episode(config: EpisodeConfig, *, traces: bool = True) -> EpisodeResult:
    """Succeeds exactly when level >= the target's threshold (every seed alike)."""
    ok = config.level >= _REFINE_THRESHOLD[config.target]
    frames = CLIP_FRAMES if ok else CLIP_FRAMES // 2
    return EpisodeResult.for_config(
        config, survived_frames=frames, clip_frames=CLIP_FRAMES, survived=ok, achieved=ok, success=ok,
        fall_reason="" if ok else "pelvis_low", fall_time_s=math.nan if ok else frames / 30.0,
        tracking_error_rad=0.1, ee_deviation_m=0.05, pelvis_deviation_m=0.02, effort=1.0, torque_shortfall=0.0,
        sim_time_s=frames / 30.0)


THRESHOLD_FAKE = "test_sweep:threshold_fake_episode"


def _refine_exp(**kw):
    return make_exp(groups=["gluteus_medius", "plantar_flexors", "trunk"], levels=[1.0, 0.8, 0.6, 0.4, 0.2],
                    seeds=2, **kw)


def _check_refined(out, step):
    tol = pd.read_csv(out / "tolerance.csv").set_index("target")
    for target in ("gluteus_medius", "plantar_flexors"):
        hi, lo = tol.loc[target, "tolerated_level"], tol.loc[target, "first_failing_level"]
        assert lo < _REFINE_THRESHOLD[target] <= hi and hi - lo <= step + 1e-9, (target, hi, lo)
    assert tol.loc["trunk", "tolerated_level"] == 0.2 and math.isnan(tol.loc["trunk", "first_failing_level"])
    return tol


def test_refine_bisects_to_the_step_and_resumes(tmp_path):
    step = 0.05
    out = tmp_path / "r"
    s = run_sweep(_refine_exp(refine=step), out, episode_fn=THRESHOLD_FAKE, character=FakeCharacter(), traces=False)
    assert s.complete and s.total > 30 and s.ran == s.total  # 30 grid episodes + the bisection's
    _check_refined(out, step)
    plan = json.loads((out / "plan.json").read_text())
    assert len(plan["configs"]) == s.total
    # gm: 0.6 ok / 0.4 fails -> 0.5 fails -> 0.55 ok: 0.55 - 0.5 <= 0.05, done (2 levels x 2 seeds)
    gm_levels = sorted({c["level"] for c in plan["configs"] if c["target"] == "gluteus_medius"})
    assert gm_levels == [0.2, 0.4, 0.5, 0.55, 0.6, 0.8, 1.0]
    ep = pd.read_parquet(out / "episodes.parquet")
    assert len(ep) == s.total and ep.episode_id.is_unique
    # the same command again: the same sweep (grid fingerprint), nothing to run
    again = run_sweep(_refine_exp(refine=step), out, episode_fn=THRESHOLD_FAKE, character=FakeCharacter(),
                      traces=False)
    assert (again.ran, again.skipped, again.total) == (0, s.total, s.total) and not again.rejected
    # without --refine: the refined episodes stay (planned, not rejected), nothing runs
    plain = run_sweep(_refine_exp(), out, episode_fn=THRESHOLD_FAKE, character=FakeCharacter(), traces=False)
    assert (plain.ran, plain.total) == (0, s.total) and not plain.rejected
    _check_refined(out, step)


def test_refine_after_a_grid_run_and_after_an_interrupt(tmp_path):
    step = 0.05
    out = tmp_path / "r"
    grid = run_sweep(_refine_exp(), out, episode_fn=THRESHOLD_FAKE, character=FakeCharacter(), traces=False)
    assert grid.total == 30
    # refining a finished grid sweep in the same directory is not refused: only the new levels run;
    # interrupted in the middle of the bisection, then resumed
    seen = []

    def stop_after_four(done, total, row):
        if row is not None:
            seen.append(row)
            if len(seen) == 4:
                raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep(_refine_exp(refine=step), out, episode_fn=THRESHOLD_FAKE, character=FakeCharacter(),
                  traces=False, progress=stop_after_four)
    rest = run_sweep(_refine_exp(refine=step), out, episode_fn=THRESHOLD_FAKE, character=FakeCharacter(),
                     traces=False)
    assert rest.complete and not rest.rejected and rest.skipped >= 30 + 4 - 1
    assert rest.ran + rest.skipped == rest.total
    _check_refined(out, step)
    # the same numbers as one uninterrupted refined sweep
    ref = run_sweep(_refine_exp(refine=step), tmp_path / "one", episode_fn=THRESHOLD_FAKE, character=FakeCharacter(),
                    traces=False)
    assert ref.total == rest.total
    pd.testing.assert_frame_equal(numbers(rest.episodes).sort_values("episode_id").reset_index(drop=True),
                                  numbers(ref.episodes).sort_values("episode_id").reset_index(drop=True))
