"""Helpers shared by the subcommands: error reporting, consoles, progress bars (`progress`)."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, TypeVar

import typer
from rich.console import Console

from relpose_cli.errors import RelposeError
from relpose_cli.progress import err_console, progress

__all__ = ["console", "err_console", "fail", "handle_errors", "progress"]

console = Console()

F = TypeVar("F", bound=Callable[..., Any])


def fail(message: str, code: int = 2) -> typer.Exit:
    """Print a one-line error to stderr and return the Exit to raise."""
    err_console.print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)
    return typer.Exit(code)


def handle_errors(func: F) -> F:
    """Turn RelposeError (and plain file-system errors) into one line on stderr and exit 2."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except RelposeError as e:
            raise fail(str(e), e.exit_code) from None
        except (FileNotFoundError, PermissionError, IsADirectoryError) as e:
            raise fail(f"{e.strerror}: {e.filename}") from None
        except KeyboardInterrupt:
            raise fail("interrupted", 130) from None

    return wrapper  # type: ignore[return-value]
