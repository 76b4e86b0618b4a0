"""``picar-slam config``: what the config files may hold.

``picar-slam config schema`` prints the JSON Schema of the service config (``picar.toml``);
``picar-slam config schema car`` that of the car file (``car.toml``), a separate file the car
layer reads; ``picar-slam config schema world`` that of a simulated world file (``[car] world``).
Editors use them to complete and check keys (e.g. taplo or the Even Better TOML extension:
``#:schema ./picar.schema.json`` at the top of the file). ``picar-slam config check [FILE]``
reads a file as ``serve`` would and says what is wrong with it, if anything (``--as car`` or
``--as world`` for the others).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from enum import StrEnum
from pathlib import Path

from common.config import ConfigError


class ConfigFile(StrEnum):
    """The config files there are: the service's, the car's, a simulated world's."""

    SERVICE = "service"
    CAR = "car"
    WORLD = "world"


def _schema(which: ConfigFile) -> dict[str, object]:
    if which is ConfigFile.WORLD:
        from hardware.sim.world import world_file_schema

        return world_file_schema()
    if which is ConfigFile.CAR:
        from hardware.config import car_config_schema

        return car_config_schema()
    from server.config import config_schema

    return config_schema()


def _checker(which: ConfigFile) -> Callable[[Path], object]:
    if which is ConfigFile.WORLD:
        from hardware.sim.world import load_world

        return load_world
    if which is ConfigFile.CAR:
        from hardware.config import load_config as load_car_file

        return load_car_file
    from server.config import load_config

    return load_config


def _default_path(which: ConfigFile) -> Path | None:
    if which is ConfigFile.WORLD:
        return None  # the config names it ([car] world), or the built-in default world
    if which is ConfigFile.CAR:
        from hardware.config import default_config_path

        return default_config_path()
    from server.userfiles import config_path

    return config_path()


def add_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("config", help="the config files: their JSON Schema, or check one")
    actions = p.add_subparsers(dest="config_action", metavar="ACTION", required=True)
    files = [f.value for f in ConfigFile]
    s = actions.add_parser("schema", help="print a config file's JSON Schema")
    s.add_argument(
        "file",
        nargs="?",
        choices=files,
        default=ConfigFile.SERVICE.value,
        help="service: picar.toml (default); car: car.toml; world: a simulated world file",
    )
    s.set_defaults(func=schema_command)
    c = actions.add_parser("check", help="check a config file as serve would read it")
    c.add_argument("path", nargs="?", type=Path, help="the file (default: the one serve finds)")
    c.add_argument(
        "--as",
        dest="file",
        choices=files,
        default=ConfigFile.SERVICE.value,
        help="service: a picar.toml (default); car: a car.toml; world: a world file",
    )
    c.set_defaults(func=check_command)


def schema_command(args: argparse.Namespace) -> int:
    print(json.dumps(_schema(ConfigFile(args.file)), indent=2))
    return 0


def check_command(args: argparse.Namespace) -> int:
    from server.commands import fail

    which = ConfigFile(args.file)
    path: Path | None = args.path or _default_path(which)
    if path is None:
        return fail(f"config check --as {which}: name the file to check")
    try:
        _checker(which)(path)
    except ConfigError as exc:
        return fail(str(exc))
    print(f"{path}: ok")
    return 0
