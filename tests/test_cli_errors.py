"""The command line's failures (issue 13): every bad value or output path ends in one line on stderr
naming the flag or path and what was expected, exit code 2, before any work is done and without
touching existing results; user text is printed verbatim (never as rich markup or emoji codes);
expected exceptions that escape a command are one line, unexpected ones keep their traceback.

All inputs are made by the tests; only one short real episode (0.2 s) is simulated."""
from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from deficit.cli import _common as C
from deficit.cli import app
from deficit.report import synthetic as S

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]
IS_ROOT = hasattr(os, "geteuid") and os.geteuid() == 0
needs_permissions = pytest.mark.skipif(IS_ROOT, reason="root ignores file permissions")

# text a file or a user could put in a path or value that rich would rewrite if it were markup
HOSTILE = ["root:x:0:0:root", "[bold]loud[/bold]", "[red]x", "a:thumbs_up:b", "[link=http://e.x]y[/link]",
           "back\\[slash]"]


def invoke(*args, **kw):
    return runner.invoke(app, [str(a) for a in args], **kw)


def error_lines(res) -> list[str]:
    return [ln for ln in res.output.splitlines() if ln.startswith("error:")]


def assert_one_line_error(res, *must_contain):
    assert res.exit_code == 2, (res.exit_code, res.output, res.exception)
    assert not isinstance(res.exception, Exception) or isinstance(res.exception, SystemExit), res.exception
    errs = error_lines(res)
    assert len(errs) == 1, res.output
    for s in must_contain:
        assert s in errs[0], (s, errs[0])
    assert "Traceback" not in res.output
    return errs[0]


def tree_digest(root: Path) -> dict[str, str]:
    """Every file under root with its content hash (to prove nothing was changed or deleted)."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    return S.write_synthetic_results(tmp_path_factory.mktemp("sweep") / "results", motions=("single_leg_balance",))


# ------------------------------------------------------------------------------------------------
# 1. one failure helper, user text verbatim


def _toy_app(fn):
    toy = typer.Typer()
    toy.command("go")(fn)
    toy.command("noop")(lambda: None)  # keeps 'go' a subcommand
    return toy


@pytest.mark.parametrize("text", HOSTILE)
def test_fail_prints_user_text_verbatim_on_one_line(text):
    def go():
        C.fail(f"{text}: no such file")

    res = runner.invoke(_toy_app(go), ["go"])
    assert res.exit_code == 2
    assert res.stderr == f"error: {text}: no such file\n"
    assert res.stdout == ""


def test_fail_keeps_long_messages_on_one_line():
    long = "x" * 50 + " " + "/very/long/path/" * 20 + "[bold]"

    def go():
        C.fail(long)

    res = runner.invoke(_toy_app(go), ["go"], terminal_width=40)
    assert res.stderr == f"error: {long}\n"


def test_motion_helper_goes_through_the_common_fail(monkeypatch):
    """(sweep's nested helper is exercised through `deficit sweep` below)"""
    from deficit.cli import motion as motion_cli

    seen = []

    def recording_fail(msg, code=2):
        seen.append((msg, code))
        raise typer.Exit(code)

    monkeypatch.setattr(C, "fail", recording_fail)

    def go():
        motion_cli._fail("[bold]m:x:0")

    res = runner.invoke(_toy_app(go), ["go"])
    assert res.exit_code == 2 and seen == [("[bold]m:x:0", 2)]


@pytest.mark.parametrize("text", HOSTILE[:3])
def test_real_commands_show_hostile_names_verbatim(tmp_path, text):
    res = invoke("run", "--motion", tmp_path / f"{text}.bvh", "--duration", "0.2")
    assert_one_line_error(res, f"{text}.bvh")
    res = invoke("report", tmp_path / text)
    assert_one_line_error(res, str(tmp_path / text))
    res = invoke("policy", "info", tmp_path / f"{text}.pt")
    assert_one_line_error(res, f"{text}.pt")
    res = invoke("sweep", "--config", tmp_path / f"{text}.yaml", "--out", tmp_path / "out")
    assert res.exit_code == 2 and f"{text}.yaml" in res.output, res.output


# ------------------------------------------------------------------------------------------------
# 2. numeric flags


BAD_DURATIONS = ["0", "-1", "-0.5", "nan", "inf", "-inf", "1e300", "NaN"]


@pytest.mark.parametrize("value", BAD_DURATIONS)
def test_run_refuses_a_duration_that_is_not_a_positive_finite_number(value):
    t0 = time.perf_counter()
    res = invoke("run", "--motion", "balance", "--duration", value)
    line = assert_one_line_error(res, "--duration", "> 0")
    assert f"{float(value):g}" in line
    assert "success" not in res.output and time.perf_counter() - t0 < 5  # refused, not simulated


@pytest.mark.parametrize("value", ["0.001", "1e-300", "0.03"])
def test_run_refuses_a_duration_shorter_than_one_frame(value):
    """0 frames would be judged a success (nothing to fail)."""
    from deficit.sim.episode import RECORD_HZ

    assert float(value) < 1 / RECORD_HZ
    res = invoke("run", "--motion", "balance", "--duration", value)
    assert_one_line_error(res, "--duration", "one recorded frame")


def test_run_of_exactly_one_frame_is_judged_on_that_frame():
    from deficit.sim.episode import RECORD_HZ

    res = invoke("run", "--motion", "balance", "--duration", repr(1 / RECORD_HZ), "--json")
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["clip_frames"] == 1


@pytest.mark.parametrize("value", ["-1", "-5", str(-2**40)])
def test_run_refuses_a_negative_seed_naming_the_flag(value):
    res = invoke("run", "--motion", "balance", "--duration", "0.2", "--seed", value)
    assert_one_line_error(res, "--seed", value, ">= 0")


@pytest.mark.parametrize("level", ["nan", "inf", "-inf", "-0.1", "1.0001", "7.5"])
def test_run_refuses_strength_levels_outside_0_1(level):
    res = invoke("run", "--motion", "balance", "--duration", "0.2", "--strength", f"gluteus_medius={level}")
    assert_one_line_error(res, "--strength", "outside [0, 1]")


def test_run_accepts_the_boundaries_it_claims(tmp_path):
    """The positive control: a short episode with seed 0 and levels at the ends of [0, 1] runs."""
    res = invoke("run", "--motion", "balance", "--duration", "0.2", "--seed", "0", "--strength",
                 "gluteus_medius=0", "--strength", "hip_flexors=1", "--json")
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert d["clip_frames"] > 0 and 0 < d["survived_frames"] <= d["clip_frames"]
    assert d["strength"] and min(d["strength"].values()) == 0.0


@pytest.mark.parametrize("args, flag", [
    (["--seconds", "0"], "--seconds"), (["--seconds", "nan"], "--seconds"), (["--seconds", "-3"], "--seconds"),
    (["--seconds", "inf"], "--seconds"), (["--seconds", "0.001"], "--seconds"), (["--seeds", "0"], "--seeds"), (["--seeds", "-2"], "--seeds"),
    (["--epochs", "0"], "--epochs"), (["--batch", "0"], "--batch"), (["--seed", "-1"], "--seed"),
])
def test_train_refuses_nonsense_numbers_before_training(tmp_path, args, flag):
    t0 = time.perf_counter()
    res = invoke("train", "--motion", "balance", "--out", tmp_path / "p.pt", *args)
    assert_one_line_error(res, flag, args[1] if args[1] not in ("nan", "inf") else "")
    assert not (tmp_path / "p.pt").exists() and time.perf_counter() - t0 < 5


def test_bench_refuses_zero_seeds():
    res = invoke("bench", "baseline", "--seeds", "0")
    assert_one_line_error(res, "--seeds 0", ">= 1")


@pytest.mark.parametrize("args, flag", [
    (["--fps", "0"], "--fps"), (["--fps", "nan"], "--fps"), (["--fps", "-15"], "--fps"), (["--fps", "31"], "--fps"),
    (["--fps", "inf"], "--fps"), (["--max-seconds", "0"], "--max-seconds"),
    (["--max-seconds", "nan"], "--max-seconds"), (["--max-seconds", "-1"], "--max-seconds"),
    (["--width", "10"], "--width"), (["--height", "-360"], "--height"),
])
def test_render_refuses_nonsense_numbers_before_simulating(results, tmp_path, args, flag):
    res = invoke("render", results, "--episode", "abcd", "-o", tmp_path / "x.gif", *args)
    assert_one_line_error(res, flag)
    assert not (tmp_path / "x.gif").exists()


# ------------------------------------------------------------------------------------------------
# 3. output paths


def test_report_into_an_existing_directory_writes_report_html_there(results, tmp_path):
    before = tree_digest(results)
    out_dir = tmp_path / "reports"
    out_dir.mkdir()
    res = invoke("report", results, "-o", out_dir)
    assert res.exit_code == 0, res.output
    assert (out_dir / "report.html").is_file() and (out_dir / "report_files").is_dir()
    assert str(out_dir / "report.html") in res.stdout
    assert not (tmp_path / "reports_files").exists()  # nothing beside the directory
    assert tree_digest(results) == before
    help_words = " ".join(invoke("report", "--help").output.replace("│", " ").split())
    assert "or an existing directory to write report.html in" in help_words


def test_report_under_a_regular_file_is_refused(results, tmp_path):
    blocker = tmp_path / "somefile"
    blocker.write_text("keep me")
    before = tree_digest(results)
    for out in (blocker / "out.html", blocker / "a" / "b" / "out.html"):
        res = invoke("report", results, "-o", out)
        assert_one_line_error(res, str(out), str(blocker), "not a directory")
    assert blocker.read_text() == "keep me" and sorted(os.listdir(tmp_path)) == ["somefile"]
    assert tree_digest(results) == before


@pytest.mark.parametrize("name", ["episodes.csv", "episodes.parquet", "manifest.json", "tolerance.csv"])
def test_report_never_overwrites_results_with_html(results, name):
    before = tree_digest(results)
    res = invoke("report", results, "-o", results / name)
    assert_one_line_error(res, str(results / name), ".html")
    assert tree_digest(results) == before


def test_report_refuses_when_its_files_folder_name_is_a_file(results, tmp_path):
    (tmp_path / "x_files").write_text("mine")
    res = invoke("report", results, "-o", tmp_path / "x.html")
    assert_one_line_error(res, str(tmp_path / "x_files"), "is a file")
    assert (tmp_path / "x_files").read_text() == "mine" and not (tmp_path / "x.html").exists()


def test_report_write_errors_are_one_line(results, tmp_path, monkeypatch):
    """An error that only the write itself meets (a full disk, root on a read-only mount)."""
    import deficit.report.html as H

    def boom(*a, **k):
        raise PermissionError(13, "Permission denied", str(tmp_path / "x_files" / "fig.png"))

    monkeypatch.setattr(H, "render_report", boom)
    res = invoke("report", results, "-o", tmp_path / "x.html")
    assert_one_line_error(res, str(tmp_path / "x_files" / "fig.png"), "Permission denied")


@needs_permissions
def test_report_read_only_places_are_refused(results, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        res = invoke("report", results, "-o", ro / "r.html")
        assert_one_line_error(res, str(ro / "r.html"), "not writable")
        before = tree_digest(results)
        results.chmod(0o555)
        try:
            res = invoke("report", results)  # the default goes in RESULTS_DIR
            assert_one_line_error(res, str(results / "report.html"), "not writable", "-o")
        finally:
            results.chmod(0o755)
        assert tree_digest(results) == before
    finally:
        ro.chmod(0o755)


def test_read_only_places_are_refused_even_when_run_as_root(results, tmp_path, monkeypatch):
    """The permission check itself, with os.access made to deny writing under `ro` (as it does for
    a non-root user in a chmod 555 directory), so that it is tested when the suite runs as root."""
    ro = tmp_path / "ro"
    ro.mkdir()
    real_access = os.access

    def access(path, mode, *a, **k):
        if mode & os.W_OK and (Path(path) == ro or ro in Path(path).parents or Path(path) == results):
            return False
        return real_access(path, mode, *a, **k)

    monkeypatch.setattr(C.os, "access", access)
    before = tree_digest(results)
    for args, path in [(["report", results, "-o", ro / "r.html"], ro / "r.html"),
                       (["report", results, "-o", ro], ro / "report.html"),
                       (["report", results], results / "report.html"),
                       (["render", results, "--episode", "abcd", "-o", ro / "x.gif"], ro / "x.gif"),
                       (["run", "--motion", "balance", "--duration", "0.2", "--render", ro / "x.gif"], ro / "x.gif"),
                       (["train", "--motion", "balance", "--out", ro / "sub" / "p.pt"], ro / "sub" / "p.pt")]:
        res = invoke(*args)
        assert_one_line_error(res, str(path), "not writable")
    (ro / "old.gif").write_bytes(b"GIF89a")
    res = invoke("render", results, "--episode", "abcd", "-o", ro / "old.gif")
    assert_one_line_error(res, str(ro / "old.gif"), "exists and is not writable")
    assert tree_digest(results) == before and sorted(os.listdir(ro)) == ["old.gif"]


def test_render_output_places_are_refused_before_simulating(results, tmp_path):
    blocker = tmp_path / "f"
    blocker.write_bytes(b"GIF89a")
    cases = [(blocker / "x.gif", "not a directory"), (tmp_path / "x.png", ".gif"), (tmp_path, ".gif")]
    d = tmp_path / "dir.gif"
    d.mkdir()
    cases.append((d, "is a directory"))
    for out, why in cases:
        t0 = time.perf_counter()
        res = invoke("render", results, "--episode", "abcd", "-o", out)
        assert_one_line_error(res, str(out), why)
        assert time.perf_counter() - t0 < 5
    assert blocker.read_bytes() == b"GIF89a"


@needs_permissions
def test_render_into_a_read_only_directory_is_refused(results, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        res = invoke("render", results, "--episode", "abcd", "-o", ro / "x.gif")
        assert_one_line_error(res, str(ro / "x.gif"), "not writable")
    finally:
        ro.chmod(0o755)


@pytest.mark.parametrize("plan", ['{"configs": [{"motion": 5}]}', '{"configs": [{"seed": [1]}]}',
                                  '{"configs": [{"motion": "balance", "strength": "x"}]}'])
def test_render_of_malformed_stored_configs_is_one_line(tmp_path, plan):
    (tmp_path / "plan.json").write_text(plan)
    res = invoke("render", tmp_path, "--episode", "abcd", "-o", tmp_path / "x.gif")
    assert_one_line_error(res, str(tmp_path), "malformed results")
    assert not (tmp_path / "x.gif").exists()


def test_run_render_output_is_checked_before_the_episode(tmp_path):
    blocker = tmp_path / "f"
    blocker.write_text("")
    for out, why in [(blocker / "x.gif", "not a directory"), (tmp_path / "x.mp4", ".gif")]:
        res = invoke("run", "--motion", "balance", "--duration", "0.2", "--render", out)
        assert_one_line_error(res, "--render", str(out), why)
        assert "success" not in res.output


def test_train_output_places_are_refused_before_training(tmp_path):
    blocker = tmp_path / "f"
    blocker.write_text("x")
    for out, why in [(blocker / "p.pt", "not a directory"), (tmp_path, "is a directory")]:
        t0 = time.perf_counter()
        res = invoke("train", "--motion", "balance", "--out", out, "--seconds", "0.5")
        assert_one_line_error(res, "--out", str(out), why)
        assert time.perf_counter() - t0 < 5
    assert blocker.read_text() == "x"


def test_output_file_check_unit(tmp_path):
    """C.output_file accepts what can be written and creates nothing."""
    assert C.output_file(tmp_path / "new" / "deeper" / "a.gif", "-o", suffixes=(".gif",)) == \
        tmp_path / "new" / "deeper" / "a.gif"
    assert C.output_file(tmp_path / "A.GIF", "-o", suffixes=(".gif",)).name == "A.GIF"
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------------------------
# 4. exceptions that escape a command


def _raising_app(exc):
    toy = typer.Typer()

    @toy.command("boom")
    def boom():
        raise exc

    toy.command("noop")(lambda: None)
    return toy


def _expected_cases(tmp_path):
    from deficit.control.policy import PolicyError
    from deficit.model.mass.files import MassFormatError
    from deficit.motion.bvh.data import BVHError
    from deficit.experiments.errors import SweepError, UnknownNameError

    p = str(tmp_path / "[bold]res:x:0")
    return [
        (FileNotFoundError(2, "No such file or directory", p), [p, "No such file"]),
        (PermissionError(13, "Permission denied", p), [p, "Permission denied"]),
        (IsADirectoryError(21, "Is a directory", p), [p, "Is a directory"]),
        (NotADirectoryError(20, "Not a directory", p), [p, "Not a directory"]),
        (OSError(28, "No space left on device", p), [p, "No space"]),
        (UnicodeDecodeError("utf-8", b"\xff", 0, 1, "invalid start byte"), ["utf-8", "invalid start byte"]),
        (BVHError(p, 7, "expected a number, got 'x'"), [f"{p}:7: expected a number"]),
        (PolicyError(f"{p}: not a checkpoint"), [p]),
        (MassFormatError(f"{p}: bad metadata"), [p]),
        (SweepError(f"{p}: seeds must be integers"), [p]),
        (UnknownNameError(f"unknown group 'glute' in {p}"), [f"unknown group 'glute' in {p}"]),
    ]


def test_expected_exceptions_become_one_line_errors(tmp_path, capsys):
    for exc, parts in _expected_cases(tmp_path):
        with pytest.raises(SystemExit) as ei:
            C.run_guarded(_raising_app(exc), ["boom"])
        assert ei.value.code == 2, exc
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("error: ") and "Traceback" not in err, err
        for s in parts:
            assert s in err, (s, err)


@pytest.mark.parametrize("exc", [ZeroDivisionError("float division by zero"), ValueError("SVD did not converge"),
                                 KeyError("x"), IndexError("list index out of range"), RuntimeError("bug")])
def test_unexpected_exceptions_keep_their_traceback(exc):
    """Bugs are not disguised as user errors: the exception propagates (the traceback is shown)."""
    with pytest.raises(type(exc)):
        C.run_guarded(_raising_app(exc), ["boom"])


def _console_script(code: str, *args, timeout=60):
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, cwd=ROOT,
                          timeout=timeout)


_ADD_AND_RUN = """
import deficit.cli as cli
@cli.app.command("boom")
def boom(kind: str, where: str):
    if kind == "missing":
        open(where + "/nope/none.json")  # a real FileNotFoundError from the OS
    raise ZeroDivisionError("a bug")
cli.main()
"""


def test_real_process_prints_one_line_for_expected_and_a_traceback_for_bugs(tmp_path):
    p = _console_script(_ADD_AND_RUN, "boom", "missing", str(tmp_path))
    assert p.returncode == 2, p.stderr
    assert p.stderr == f"error: {tmp_path}/nope/none.json: No such file or directory\n"
    p = _console_script(_ADD_AND_RUN, "boom", "bug", str(tmp_path))
    assert p.returncode == 1 and "ZeroDivisionError" in p.stderr and "a bug" in p.stderr


def test_python_dash_m_deficit_cli_is_the_console_script():
    p = subprocess.run([sys.executable, "-m", "deficit.cli", "run", "--motion", "balance", "--duration", "nan"],
                       capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert p.returncode == 2 and p.stderr.startswith("error: --duration nan"), p.stderr
    assert p.stderr.count("\n") == 1
