"""The service's configuration: a TOML file of sections, each a small frozen dataclass.

Every key has a default, so an empty file (or none) is a working simulated car on loopback.
Unknown keys, wrong types and out-of-range values are refused with a :class:`ConfigError` that
names the key, e.g. ``loop.period_s: must be > 0 (got -1)``.

Example::

    [service]
    host = "0.0.0.0"        # listen on the car's Wi-Fi (default: loopback only)
    port = 8000
    allowed_hosts = ["picar.lan"]   # Host names beyond the car's own names and addresses
    max_body_bytes = 65536  # of a request body (the map upload takes up to 20 MB)

    [record]
    keep_runs = 50          # runs kept in runs/ (the oldest deleted at start)
    keep_mb = 500.0         # megabytes the old runs may take

    [car]
    kind = "sim"            # "auto" (real car if found, else simulated), "sim" or "picar"

    [loop]
    period_s = 0.5
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

from server.retention import KEEP_MB, KEEP_RUNS


class ConfigError(ValueError):
    """A configuration file or value is wrong; the message names the key and what to do."""


MAX_BODY_BYTES = 64 * 1024  # of a request's body (a JSON action); the map upload has its own


@dataclass(frozen=True)
class ServiceSection:
    host: str = "127.0.0.1"
    port: int = 8000
    viser_port: int = 8080
    token: str | None = None
    token_file: str = "~/.config/picar-slam/token"
    auth_read: bool = False
    open_browser: bool = False
    allowed_hosts: tuple[str, ...] = ()  # Host names beyond the car's own (server/http_guard.py)
    max_body_bytes: int = MAX_BODY_BYTES


@dataclass(frozen=True)
class CarSection:
    kind: Literal["auto", "sim", "picar"] = "auto"
    config: str | None = None
    world: str | None = None
    camera_file: str | None = None
    registry: str | None = None
    sensor: Literal["camera", "direct"] = "camera"
    realtime: bool = True
    seed: int = 0


PERCEPTION_SHARE = 0.4  # of the loop's period, the most the step's frames may take to process


@dataclass(frozen=True)
class LoopSection:
    """``perception_share``: the fraction of ``period_s`` the vision pipeline may take per step
    (its budget, measured where it runs; frames are shed to keep within it)."""

    period_s: float = 0.5
    frames_per_step: int = 20
    camera_stale_s: float = 0.3  # no frame this long (s): the motors stop (a dropped camera)
    perception_deadline_s: float | None = None  # the vision worker's answer (s; None: a period)
    stage_deadline_s: float | None = None  # core, actuation, publish stage each (s; None: a period)
    heartbeat_timeout_s: float = 0.3  # a vision worker silent this long (s) is hung or dead
    overrun_streak: int = 5
    start_mode: Literal["idle", "circle"] = "idle"
    perception: Literal["process", "thread"] = "process"
    perception_share: float = PERCEPTION_SHARE

    @property
    def perception_budget_ms(self) -> float:
        return 1e3 * self.perception_share * self.period_s


@dataclass(frozen=True)
class SlamSection:
    gate_chi2: float = 13.8155
    speed_sigma_frac: float = 0.1
    speed_sigma_min: float = 0.01
    steering_sigma: float = 0.05
    initial_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    initial_sigma_xy: float = 0.001
    initial_sigma_theta: float = 0.001


@dataclass(frozen=True)
class NavigationSection:
    planner: Literal["voronoi", "visibility"] = "voronoi"
    circle_speed: float = 0.15
    circle_steering: float = 0.175
    cruise_speed: float = 0.15
    stand_radius: float | None = None
    margin: float = 0.05
    k_sigma: float = 2.0
    arena: tuple[float, float, float, float] | None = None
    guard_horizon_s: float = 0.6  # the guard predicts each command held this long (s), then braking
    guard_k_sigma: float = 2.0  # the car's body grows by this many sigma of its position


@dataclass(frozen=True)
class RecordSection:
    enabled: bool = True
    directory: str = "runs"
    frames: bool = False
    keep_runs: int = KEEP_RUNS  # runs kept in directory, counting the new one (oldest go first)
    keep_mb: float = KEEP_MB  # megabytes the old runs may take


@dataclass(frozen=True)
class ServiceConfig:
    """All sections. ``sim`` is the simulated car's table (``hardware.sim.config.SimConfig``
    fields: noise, lag, camera fps, lens file, ...) and ``sensor`` the landmark sensor's
    (``vision.sensor.SensorConfig``: decoder, refinement, fusion); both are checked by their
    owners' own validation, with the key named."""

    service: ServiceSection = field(default_factory=ServiceSection)
    car: CarSection = field(default_factory=CarSection)
    loop: LoopSection = field(default_factory=LoopSection)
    slam: SlamSection = field(default_factory=SlamSection)
    navigation: NavigationSection = field(default_factory=NavigationSection)
    record: RecordSection = field(default_factory=RecordSection)
    sim: dict[str, Any] = field(default_factory=dict)
    sensor: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _check_ranges(self)


_POSITIVE = {
    "service.max_body_bytes",
    "record.keep_runs",
    "loop.period_s",
    "loop.frames_per_step",
    "loop.camera_stale_s",
    "loop.heartbeat_timeout_s",
    "loop.overrun_streak",
    "loop.perception_share",
    "slam.gate_chi2",
    "slam.initial_sigma_xy",
    "slam.initial_sigma_theta",
    "slam.steering_sigma",
    "slam.speed_sigma_min",
    "navigation.cruise_speed",
    "navigation.guard_horizon_s",
}
_NON_NEGATIVE = {
    "record.keep_mb",
    "slam.speed_sigma_frac",
    "navigation.margin",
    "navigation.k_sigma",
    "navigation.guard_k_sigma",
}


def _check_ranges(cfg: ServiceConfig) -> None:
    for section in dataclasses.fields(cfg):
        values = getattr(cfg, section.name)
        if not dataclasses.is_dataclass(values):
            continue
        for f in dataclasses.fields(values):
            key = f"{section.name}.{f.name}"
            v = getattr(values, f.name)
            if key in _POSITIVE and not v > 0:
                raise ConfigError(f"{key}: must be > 0 (got {v!r})")
            if key in _NON_NEGATIVE and not v >= 0:
                raise ConfigError(f"{key}: must be >= 0 (got {v!r})")
    for key in ("service.port", "service.viser_port"):
        port = getattr(cfg.service, key.split(".")[1])
        if not 1 <= port <= 65535:
            raise ConfigError(f"{key}: must be a TCP port 1..65535 (got {port})")
    if not cfg.loop.perception_share <= 1.0:
        raise ConfigError(
            f"loop.perception_share: must be at most 1 (got {cfg.loop.perception_share!r})"
        )
    if cfg.service.port == cfg.service.viser_port:
        raise ConfigError("service.viser_port: must differ from service.port")
    for key in ("perception_deadline_s", "stage_deadline_s"):
        limit = getattr(cfg.loop, key)
        if limit is not None and not limit > 0:
            raise ConfigError(
                f"loop.{key}: must be > 0 s, or left out for one period (got {limit!r})"
            )
    stand = cfg.navigation.stand_radius
    if stand is not None and not stand >= 0:
        raise ConfigError(f"navigation.stand_radius: must be >= 0 (got {stand!r})")
    arena = cfg.navigation.arena
    if arena is not None and not (arena[0] < arena[2] and arena[1] < arena[3]):
        raise ConfigError(
            f"navigation.arena: must be [xmin, ymin, xmax, ymax] with min < max (got {arena})"
        )
    if cfg.service.token is not None and len(cfg.service.token) < 16:
        raise ConfigError("service.token: use at least 16 characters (or leave it unset)")


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Check ``value`` against the annotation ``tp``; return it converted where harmless."""
    origin = get_origin(tp)
    if origin in (types.UnionType, typing.Union):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, key)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{key}: wrong type")
    if origin is Literal:
        allowed = get_args(tp)
        if value not in allowed:
            choices = ", ".join(repr(a) for a in allowed)
            raise ConfigError(f"{key}: must be one of {choices} (got {value!r})")
        return value
    if origin is tuple and get_args(tp)[1:] == (Ellipsis,):
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: must be a list (got {value!r})")
        return tuple(_coerce(v, get_args(tp)[0], f"{key}[{i}]") for i, v in enumerate(value))
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, list | tuple) or len(value) != len(args):
            raise ConfigError(f"{key}: must be a list of {len(args)} numbers (got {value!r})")
        return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: must be true or false (got {value!r})")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: must be a whole number (got {value!r})")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key}: must be a number (got {value!r})")
        if not math.isfinite(value):
            raise ConfigError(f"{key}: must be a finite number (got {value!r})")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: must be a string (got {value!r})")
        return value
    raise ConfigError(f"{key}: unsupported setting type {tp!r}")  # pragma: no cover


def _section(cls: type, data: Any, name: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{name}: must be a table ([{name}]), got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for k in data:
        if k not in names:
            known = ", ".join(sorted(names))
            raise ConfigError(f"{name}.{k}: unknown key (known keys: {known})")
    kwargs = {k: _coerce(v, hints[k], f"{name}.{k}") for k, v in data.items()}
    return cls(**kwargs)


def _sim_table(value: Any) -> dict[str, Any]:
    from hardware.sim.config import SimConfig

    try:
        SimConfig.from_mapping(value, where="sim")
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc
    return dict(value)


def _sensor_table(value: Any) -> dict[str, Any]:
    from vision.sensor import SensorConfig

    if isinstance(value, dict) and "frames_per_step" in value:
        raise ConfigError("sensor.frames_per_step: set it as loop.frames_per_step")
    if isinstance(value, dict) and "budget_ms" in value:
        raise ConfigError("sensor.budget_ms: set it as loop.perception_share (of the period)")
    try:
        SensorConfig.from_mapping(value)
    except ValueError as exc:
        raise ConfigError(f"sensor: {exc}") from exc
    return dict(value)


def sensor_settings(config: ServiceConfig, real_time: bool) -> dict[str, Any]:
    """The landmark sensor's settings (``vision.sensor.SensorConfig.from_mapping``): the
    ``[sensor]`` table with the loop's frames per step and, when the loop runs in real time
    (``real_time``: the real car, or the simulated one on a real-time clock), its perception
    budget. A simulation on a fast clock has no deadline to keep: every frame is used, so that
    its results do not depend on how busy the machine is."""
    return {
        **config.sensor,
        "frames_per_step": config.loop.frames_per_step,
        "budget_ms": config.loop.perception_budget_ms if real_time else None,
    }


def config_from_mapping(data: dict[str, Any]) -> ServiceConfig:
    """Build and validate a :class:`ServiceConfig` from parsed TOML."""
    hints = typing.get_type_hints(ServiceConfig)
    sections = {f.name for f in dataclasses.fields(ServiceConfig)}
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        if name not in sections:
            known = ", ".join(sorted(sections))
            raise ConfigError(f"{name}: unknown section (known sections: {known})")
        if name == "sim":
            kwargs[name] = _sim_table(value)
            continue
        if name == "sensor":
            kwargs[name] = _sensor_table(value)
            continue
        kwargs[name] = _section(hints[name], value, name)
    return ServiceConfig(**kwargs)


def load_config(path: str | Path | None) -> ServiceConfig:
    """Read the TOML file at ``path`` (``None``: all defaults)."""
    if path is None:
        return ServiceConfig()
    p = Path(path).expanduser()
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot read config file {p}: {exc.strerror or exc}") from exc
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        raise ConfigError(
            f"{p}: not UTF-8 text (byte 0x{raw[exc.start]:02x} at line {line}); "
            "save the file as UTF-8"
        ) from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from exc
    except RecursionError:
        raise ConfigError(
            f"{p}: nested too deeply to read (arrays or tables inside one another "
            "thousands of levels deep); a config file needs at most a few levels"
        ) from None
    try:
        return config_from_mapping(data)
    except ConfigError as exc:
        raise ConfigError(f"{p}: {exc}") from exc


def with_overrides(cfg: ServiceConfig, **sections: dict[str, Any]) -> ServiceConfig:
    """A copy of ``cfg`` with some keys replaced, validated like a file: ``car={"kind": "sim"}``."""
    data: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        data[f.name] = dataclasses.asdict(v) if dataclasses.is_dataclass(v) else dict(v)
    for name, values in sections.items():
        if name not in data:
            raise ConfigError(f"{name}: unknown section")
        data[name].update(values)
    return config_from_mapping(data)
