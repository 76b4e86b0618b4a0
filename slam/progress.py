"""Progress bars for the commands that run longer than a few seconds (``eval mrclam``,
``replay``, ``calibrate --images``, ``drive-sim --random``): rich's bars on stderr, one line per
task, off when stderr is not a terminal (a pipe, a log file, CI) or with ``picar-slam --quiet``.
Here in slam/, the lowest package, so every package's commands can use it."""

from __future__ import annotations

import argparse

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)


def progress_bars(quiet: bool = False, console: Console | None = None) -> Progress:
    """A `rich.progress.Progress` on stderr (use it as a context manager; ``add_task`` one bar
    per task, then ``advance`` or ``update`` it). It draws nothing when ``quiet`` or when its
    console is not a terminal."""
    console = console or Console(stderr=True)
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        disable=quiet or not console.is_terminal,
    )


def is_quiet(args: argparse.Namespace) -> bool:
    """``picar-slam --quiet`` (absent when a command's parser is used on its own: not quiet)."""
    return bool(getattr(args, "quiet", False))
