"""Where the service keeps its files (the XDG base directories) and which ones ``serve`` uses.

``$XDG_CONFIG_HOME/picar-slam/`` (default ``~/.config/picar-slam/``) holds the service config
(``picar.toml``, written by ``picar-slam init``), the car file (``car.toml``), the camera file
(``camera.json`` or ``camera.yaml``) and the API token; runs are recorded under
``$XDG_STATE_HOME/picar-slam/runs`` (default ``~/.local/state/picar-slam/runs``). A file named
on the command line or in the config always wins over the one found here. The directories
themselves are :mod:`common.paths`' (the car and camera layers use them too).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from common.paths import (
    CAMERA_FILES,
    CAR_FILE,
    CONFIG_FILE,
    TOKEN_FILE,
    config_base,
    config_dir,
    runs_dir,
)
from server.config import RecordSection, ServiceConfig, ServiceSection, load_config, with_overrides

__all__ = [  # the directories and names are common.paths', re-exported for the server's modules
    "CAMERA_FILES",
    "CAR_FILE",
    "Discovered",
    "config_base",
    "config_dir",
    "config_path",
    "discover",
    "found_camera_file",
    "found_car_file",
]


def config_path() -> Path:
    """Where ``init`` writes the service config and ``serve`` looks for it."""
    return config_dir() / CONFIG_FILE


def found_car_file() -> Path | None:
    """``car.toml`` here, else the car layer's own default (``$PICAR_SLAM_CAR_CONFIG``, else
    the same ``car.toml``: where ``calibrate-car`` writes), when either exists."""
    from hardware.config import default_config_path

    return next((p for p in (config_dir() / CAR_FILE, default_config_path()) if p.is_file()), None)


def found_camera_file() -> Path | None:
    return next((p for p in (config_dir() / n for n in CAMERA_FILES) if p.is_file()), None)


@dataclass(frozen=True)
class Discovered:
    """The config ``serve`` runs with and, for each file, the path used (None: defaults)."""

    config: ServiceConfig
    config_file: Path | None
    car_file: Path | None
    camera_file: Path | None

    def report(self) -> list[str]:
        """One line per file, saying which was used (or that defaults were)."""
        cfg = self.config

        def shown(path: Path | None, missing: str) -> str:
            return str(path) if path is not None else missing

        return [
            f"config:      {shown(self.config_file, f'none ({config_path()} absent): defaults')}",
            f"car file:    {shown(self.car_file, 'none: default geometry and calibration')}",
            f"camera file: {shown(self.camera_file, 'none: the default lens model')}",
            f"runs:        {cfg.record.directory if cfg.record.enabled else 'not recorded'}",
        ]


def discover(explicit: Path | None) -> Discovered:
    """The config at ``explicit`` (or the one in :func:`config_dir`, or defaults), with the car
    file, camera file, token file and runs folder filled in from the XDG directories where the
    config leaves them at their defaults."""
    config_file = explicit
    if explicit is None and (default := config_path()).is_file():
        config_file = default
    cfg = load_config(config_file)
    car: dict[str, str] = {}
    if cfg.car.config is None and (car_file := found_car_file()) is not None:
        car["config"] = str(car_file)
    if cfg.car.camera_file is None and (camera := found_camera_file()) is not None:
        car["camera_file"] = str(camera)
    service = {}
    if cfg.service.token_file == ServiceSection().token_file:
        service["token_file"] = str(config_dir() / TOKEN_FILE)
    record = {}
    if cfg.record.directory == RecordSection().directory:
        record["directory"] = str(runs_dir())
    cfg = with_overrides(cfg, car=car, service=service, record=record)
    return Discovered(
        config=cfg,
        config_file=config_file,
        car_file=_path(cfg.car.config),
        camera_file=_path(cfg.car.camera_file),
    )


def _path(value: str | None) -> Path | None:
    return None if value is None else Path(value).expanduser()
