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
    from . import model as model_cli

    app.add_typer(model_cli.app, name="model")


_mount()


def main() -> None:  # console-script entry point
    app()
