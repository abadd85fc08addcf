"""The `relpose` command: one Typer app, one module per subcommand."""

from __future__ import annotations

import importlib
import logging
import os
import sys
from typing import Annotated

import typer

from relpose_cli import __version__

_app = typer.Typer(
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


@_app.callback()
def _root(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version.")
    ] = False,
) -> None:
    """Recover camera rotations of 3-20 unordered photos of one object."""


SUBCOMMANDS = ("pairwise", "solve", "eval", "export", "train")
_registered: set[str] = set()


def _register(names: tuple[str, ...]) -> typer.Typer:
    """Add the subcommands `names` to the app; each module exposes `command` or a Typer `app`."""
    for name in names:
        if name in _registered:
            continue
        mod = importlib.import_module(f"relpose_cli.cli.{name}_cmd")
        if hasattr(mod, "app"):
            _app.add_typer(mod.app, name=name)
        else:
            _app.command(name, help=mod.command.__doc__)(mod.command)
        _registered.add(name)
    return _app


def _invoked(argv: list[str]) -> tuple[str, ...]:
    """The one subcommand a command line runs, or all of them (for --help and mistakes).

    Importing only that module keeps the other commands' imports out of its start-up time.
    """
    first = next((a for a in argv if not a.startswith("-")), None)
    return (first,) if first in SUBCOMMANDS else SUBCOMMANDS


def __getattr__(name: str) -> typer.Typer:
    """`from relpose_cli.cli.app import app` (tests, CliRunner) gets every subcommand."""
    if name == "app":
        return _register(SUBCOMMANDS)
    raise AttributeError(name)


def _exit_code(exc: SystemExit) -> int:
    """The process exit status of a SystemExit, as the interpreter would compute it."""
    if exc.code is None:
        return 0
    if isinstance(exc.code, int):
        return exc.code
    print(exc.code, file=sys.stderr)
    return 1


def main() -> None:
    """Console-script entry point.

    Commands other than `train` leave through os._exit once their output is flushed: the
    interpreter's teardown of torch's modules costs ~0.4 s a run on this machine (a seventh of a
    5-image solve) and does nothing a finished command needs. Every output is already closed and
    renamed into place by then. `train` exits normally (torchrun and its worker processes), and so
    does a run under a profiler or a coverage tracer.
    """
    names = _invoked(sys.argv[1:])
    try:
        _register(names)()
    except SystemExit as exc:
        code = _exit_code(exc)
    else:
        code = 0
    if names == ("train",) or sys.getprofile() is not None or sys.gettrace() is not None:
        sys.exit(code)  # profilers and coverage write their data at normal exit
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe (`| head`) or stream: nothing left to say
            pass
    os._exit(code)
