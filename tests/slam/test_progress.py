"""Progress bars: drawn on a terminal, nothing with --quiet or when the stream is not one (a
pipe, a log file), and the global ``-q`` reaches every command."""

from __future__ import annotations

import argparse
import io

from rich.console import Console

from server.cli import build_parser
from slam.progress import is_quiet, progress_bars


def _draw(quiet: bool, terminal: bool) -> str:
    out = io.StringIO()
    console = Console(file=out, force_terminal=terminal, width=80)
    with progress_bars(quiet, console) as bars:
        task = bars.add_task("robot 3", total=4)
        for _ in range(4):
            bars.advance(task)
    return out.getvalue()


def test_a_bar_on_a_terminal_and_none_otherwise() -> None:
    drawn = _draw(quiet=False, terminal=True)
    assert "robot 3" in drawn and "4/4" in drawn
    assert _draw(quiet=True, terminal=True) == ""
    assert _draw(quiet=False, terminal=False) == ""


def test_quiet_is_global_and_absent_means_not_quiet() -> None:
    args = build_parser().parse_args(["-q", "replay", "somewhere"])
    assert is_quiet(args)
    assert not is_quiet(build_parser().parse_args(["replay", "somewhere"]))
    assert not is_quiet(argparse.Namespace(log="x"))  # a command's parser used on its own
