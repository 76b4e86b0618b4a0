"""The ``picar-slam`` command. Each package contributes its own subcommands through a
``cli.add_commands(subparsers)`` function; this module only collects them and dispatches.

A subcommand sets ``func`` (taking the parsed arguments, returning an exit code) with
``parser.set_defaults(func=...)``.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from collections.abc import Sequence

from server.version import package_version

# One BLAS thread: the filter's small products gain nothing from threads, and on a busy
# Raspberry Pi (or a shared machine) threaded OpenBLAS made one solve 40x slower. Set before
# any subcommand imports numpy; an explicit setting in the environment wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

COMMAND_MODULES = (
    "slam.cli",
    "vision.cli",
    "hardware.cli",
    "navigation.cli",
    "server.commands",
    "server.config_commands",
    "server.refine_command",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="picar-slam",
        description="Landmark EKF-SLAM for the SunFounder PiCar-V.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    parser.add_argument(
        "-q",
        "--quiet",
        action="store_true",
        help="no progress bars (they are drawn on stderr only when it is a terminal)",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {package_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise
            continue
        module.add_commands(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help(sys.stderr)
        return 2
    return int(func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
