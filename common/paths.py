"""The XDG base directories the package keeps its files in, defined once for every floor.

``$XDG_CONFIG_HOME/picar-slam/`` (default ``~/.config/picar-slam/``) holds the service config,
the car file, the camera file and the API token; ``$XDG_STATE_HOME/picar-slam/`` (default
``~/.local/state/picar-slam/``) the recorded runs. A relative value of either variable is
ignored, as the XDG Base Directory Specification says.
"""

from __future__ import annotations

import os
from pathlib import Path

APP = "picar-slam"
CONFIG_FILE = "picar.toml"  # the service config (``picar-slam init`` writes it)
CAR_FILE = "car.toml"  # the car's hardware and calibration (``picar-slam calibrate-car``)
CAMERA_FILE = "camera.json"  # the lens model (``picar-slam calibrate``)
CAMERA_FILES = (CAMERA_FILE, "camera.yaml")  # the names ``serve`` looks for, in this order
TOKEN_FILE = "token"
RUNS = "runs"


def _base(variable: str, fallback: str) -> Path:
    """An XDG base directory: the variable when it holds an absolute path, else ``~/fallback``."""
    value = os.environ.get(variable, "")
    return Path(value) if value and Path(value).is_absolute() else Path.home() / fallback


def config_base() -> Path:
    """``$XDG_CONFIG_HOME`` or ``~/.config`` (systemd's user units live under it too)."""
    return _base("XDG_CONFIG_HOME", ".config")


def config_dir() -> Path:
    """``$XDG_CONFIG_HOME/picar-slam``: the config, car, camera and token files."""
    return config_base() / APP


def state_dir() -> Path:
    """``$XDG_STATE_HOME/picar-slam``."""
    return _base("XDG_STATE_HOME", ".local/state") / APP


def runs_dir() -> Path:
    """Where runs are recorded by default."""
    return state_dir() / RUNS
