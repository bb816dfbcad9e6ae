"""`deficit model ...`"""
import typer

app = typer.Typer(help="Inspect and check a character's muscle model.", no_args_is_help=True)
