"""The `deficit` command line: thin typer wrappers around plain functions."""
from __future__ import annotations

import typer

app = typer.Typer(
    name="deficit",
    help="Muscle-deficiency experiments on a muscle-actuated simulated human in PyBullet.",
    no_args_is_help=True,
    add_completion=False,
)


def _mount() -> None:
    from . import bench as bench_cli
    from . import model as model_cli
    from . import policy as policy_cli
    from . import run as run_cli
    from . import train as train_cli

    app.add_typer(model_cli.app, name="model")
    app.command("run")(run_cli.run)
    app.command("train")(train_cli.train)
    app.add_typer(policy_cli.policy_app, name="policy")
    app.add_typer(bench_cli.bench_app, name="bench")
    from . import export as export_cli  # OpenSim files of a stored episode (issue 14); no OpenSim needed
    app.command("export")(export_cli.export)
    try:  # sub-apps of other modules (motion, sweep, report), mounted when present
        from . import motion as motion_cli

        app.add_typer(motion_cli.app, name="motion")
    except ImportError:
        pass
    try:
        from . import sweep as sweep_cli

        app.command("sweep")(sweep_cli.sweep)
    except ImportError:
        pass
    try:
        from . import render as render_cli

        app.command("render")(render_cli.render)
    except ImportError:
        pass
    try:  # OpenSim checks (issue 14); opensim itself is imported only when a command runs
        from . import validate as validate_cli

        app.add_typer(validate_cli.app, name="validate")
    except ImportError:
        pass
    try:
        from . import report as report_cli

        app.command("report")(report_cli.report)
    except ImportError:
        pass


_mount()


def main(args: list[str] | None = None) -> None:
    """The console-script entry point: a user's error (a missing or unwritable file, a malformed
    clip, config or checkpoint: see _common.is_expected_error) ends with one line on stderr and exit
    code 2; any other exception is a bug and keeps its traceback."""
    from ._common import run_guarded

    run_guarded(app, args)
