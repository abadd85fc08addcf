"""The `relpose` command: one Typer app, one module per subcommand."""

from __future__ import annotations

import importlib
from typing import Annotated

import typer

from relpose_cli import __version__

app = typer.Typer(
    name="relpose",
    help="Camera rotations for a sparse, unordered set of photos of one object (RelPose).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_show_locals=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"relpose {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version.")
    ] = False,
) -> None:
    """Recover camera rotations of 3-20 unordered photos of one object."""


# Each subcommand module exposes either `command` (a function) or `app` (a Typer group).
for _name in ("pairwise", "solve", "eval", "export", "train"):
    _mod = importlib.import_module(f"relpose_cli.cli.{_name}_cmd")
    if hasattr(_mod, "app"):
        app.add_typer(_mod.app, name=_name)
    else:
        app.command(_name, help=_mod.command.__doc__)(_mod.command)


def main() -> None:
    """Console-script entry point."""
    app()
