"""The Rich progress bar every long job shows, on stderr so that stdout stays clean for pipelines.

Below the CLI on purpose: library code (the render cache, training) drives it too.
"""

from __future__ import annotations

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

err_console = Console(stderr=True)


def progress(quiet: bool = False) -> Progress:
    """A Rich progress bar on stderr (stdout stays clean for pipelines); disabled when quiet."""
    return Progress(
        TextColumn("[progress.description]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=err_console,
        disable=quiet,
        transient=False,
    )
