"""``picar-slam init``: the service config with every key at its default, commented out.

The file is generated from :class:`server.config.ServiceConfig`'s sections, so it never drifts
from the defaults: uncommenting a line changes nothing until its value is edited. The token
file and the runs folder are shown where ``serve`` puts them (the XDG directories).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from common.paths import CAMERA_FILES, CAR_FILE, TOKEN_FILE, config_dir, runs_dir
from server.config import ServiceConfig

TomlScalar = str | int | float | bool
TomlValue = TomlScalar | tuple[TomlScalar, ...] | list[TomlScalar]

HINTS = {
    "service.host": 'listen address: "0.0.0.0" serves the car\'s Wi-Fi (default loopback)',
    "service.token": "the API's bearer token (default: generated into token_file)",
    "car.kind": '"auto": the real car when its PCA9685 answers, else the simulated one',
    "car.config": f"the car file (default: {CAR_FILE} in this folder, when it exists)",
    "car.camera_file": f"the camera file (default: {' or '.join(CAMERA_FILES)} here)",
    "car.world": "the simulated car's world file (default: the built-in arena)",
    "car.registry": "landmark sizes and surveyed positions (JSON)",
    "navigation.stand_radius": "landmark stand radius in m (default: the world's, or 0.10)",
    "navigation.arena": "[xmin, ymin, xmax, ymax] in m (default: the world's, or 10 x 10 m)",
}
TABLES = {
    "sim": "the simulated car's noise, lag and camera: see hardware/sim/config.py",
    "sensor": "the landmark sensor (decoder, refinement, fusion): see vision/sensor.py",
}


def toml_value(value: TomlValue) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, tuple | list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    return repr(value)


def template() -> str:
    """The commented config text (valid TOML: all of it loads as the defaults)."""
    shown = {
        "service.token_file": str(config_dir() / TOKEN_FILE),
        "record.directory": str(runs_dir()),
    }
    lines = [
        "# picar-slam service config, written by `picar-slam init`; `picar-slam serve` reads",
        f"# it from {config_dir()}. Every key is at its default: uncomment one to change it.",
        "# A wrong key or value is refused with a message naming it: `picar-slam config check`",
        "# checks this file, `picar-slam config schema` prints its JSON Schema.",
    ]
    defaults = ServiceConfig()
    for section in dataclasses.fields(defaults):
        values = getattr(defaults, section.name)
        lines += ["", f"[{section.name}]"]
        if not dataclasses.is_dataclass(values):
            lines.append(f"# {TABLES[section.name]}")
            continue
        for f in dataclasses.fields(values):
            key = f"{section.name}.{f.name}"
            if key in HINTS:
                lines.append(f"# {HINTS[key]}")
            value = shown.get(key, getattr(values, f.name))
            lines.append(f"# {f.name} = " + ("(unset)" if value is None else toml_value(value)))
    return "\n".join(lines) + "\n"


def write_config(path: Path, *, force: bool = False) -> Path:
    """Write :func:`template` to ``path``; an existing file is kept unless ``force``."""
    if path.exists() and not force:
        raise FileExistsError(f"{path} exists already; keep it, or pass --force to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(template(), encoding="utf-8")
    tmp.replace(path)
    return path
