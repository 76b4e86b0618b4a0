"""The service's configuration: a TOML file of sections, each a small frozen dataclass.

Every key has a default, so an empty file (or none) is a working simulated car on loopback.
Unknown keys, wrong types and out-of-range values are refused with a :class:`ConfigError` that
names the file and the key, e.g. ``picar.toml: loop.period_s: must be > 0 (got -1)``, through
the one validator every config file uses (:mod:`common.config`). A key is one line in its
section below: its type (with its range) and its default. ``picar-slam config schema`` prints
the file's JSON Schema.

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
from dataclasses import field
from pathlib import Path
from typing import Annotated, Any, Literal

from annotated_types import Interval

from common.config import (
    Bool,
    ConfigError,
    Float,
    Int,
    NonNegativeFloat,
    PositiveFloat,
    PositiveInt,
    Str,
    TableOf,
    config_dataclass,
    json_schema,
    validate,
)
from common.tomlfile import read_toml
from navigation.planner import PlannerName
from server.anchor import START_OBSERVE_S
from server.manual import MANUAL_MAX_SPEED
from server.records import CALIBRATE_ODOMETRY
from server.retention import KEEP_MB, KEEP_RUNS

MAX_BODY_BYTES = 64 * 1024  # of a request's body (a JSON action); the map upload has its own
MIN_TOKEN_CHARS = 16
Port = Annotated[Int, Interval(ge=1, le=65535)]


@config_dataclass
class ServiceSection:
    host: Str = "127.0.0.1"
    port: Port = 8000
    viser_port: Port = 8080
    token: Str | None = None
    token_file: Str = "~/.config/picar-slam/token"
    auth_read: Bool = False
    open_browser: Bool = False
    allowed_hosts: tuple[Str, ...] = ()  # Host names beyond the car's own (server/http_guard.py)
    max_body_bytes: PositiveInt = MAX_BODY_BYTES

    def __post_init__(self) -> None:
        if self.port == self.viser_port:
            raise ConfigError("viser_port", f"must differ from service.port (both {self.port})")
        if self.token is not None and len(self.token) < MIN_TOKEN_CHARS:
            raise ConfigError(
                "token", f"use at least {MIN_TOKEN_CHARS} characters (or leave it unset)"
            )


@config_dataclass
class CarSection:
    kind: Literal["auto", "sim", "picar"] = "auto"
    config: Str | None = None
    world: Str | None = None
    camera_file: Str | None = None
    registry: Str | None = None
    sensor: Literal["camera", "direct"] = "camera"
    realtime: Bool = True
    seed: Int = 0


PERCEPTION_SHARE = 0.4  # of the loop's period, the most the step's frames may take to process


@config_dataclass
class LoopSection:
    """``perception_share``: the fraction of ``period_s`` the vision pipeline may take per step
    (its budget, measured where it runs; frames are shed to keep within it)."""

    period_s: PositiveFloat = 0.5
    frames_per_step: PositiveInt = 20
    camera_stale_s: PositiveFloat = (
        0.3  # no frame this long (s): the motors stop (a dropped camera)
    )
    perception_deadline_s: PositiveFloat | None = (
        None  # the vision worker's answer (s; None: a period)
    )
    stage_deadline_s: PositiveFloat | None = (
        None  # core, actuation, publish each (s; None: a period)
    )
    heartbeat_timeout_s: PositiveFloat = 0.3  # a vision worker silent this long (s) is hung or dead
    overrun_streak: PositiveInt = 5
    start_mode: Literal["idle", "circle"] = "idle"
    perception: Literal["process", "thread"] = "process"
    perception_share: Annotated[Float, Interval(gt=0, le=1)] = PERCEPTION_SHARE
    # a new map's first drive waits, the car standing still, until its first readings are
    # fused, at most this long (s; 0: no hold) - the anchored start, server/anchor.py
    start_observe_s: NonNegativeFloat = START_OBSERVE_S

    @property
    def perception_budget_ms(self) -> float:
        return 1e3 * self.perception_share * self.period_s


@config_dataclass
class SlamSection:
    gate_chi2: PositiveFloat = 13.8155
    speed_sigma_frac: NonNegativeFloat = 0.1
    speed_sigma_min: PositiveFloat = 0.01
    steering_sigma: PositiveFloat = 0.05
    initial_pose: tuple[Float, Float, Float] = (0.0, 0.0, 0.0)
    initial_sigma_xy: PositiveFloat = 0.001
    initial_sigma_theta: PositiveFloat = 0.001
    calibrate_odometry: Bool = CALIBRATE_ODOMETRY  # speed/yaw-rate scale, steering offset


@config_dataclass
class NavigationSection:
    planner: PlannerName = "voronoi"
    circle_speed: Float = 0.15
    circle_steering: Float = 0.175
    cruise_speed: PositiveFloat = 0.15
    stand_radius: NonNegativeFloat | None = None
    margin: NonNegativeFloat = 0.05
    k_sigma: NonNegativeFloat = 2.0
    arena: tuple[Float, Float, Float, Float] | None = None
    guard_horizon_s: PositiveFloat = 0.6  # the guard predicts each command held this long (s)
    guard_k_sigma: NonNegativeFloat = 2.0  # the car's body grows by this many sigma of its position
    manual_max_speed: PositiveFloat = MANUAL_MAX_SPEED  # m/s, manual drive's full stick

    def __post_init__(self) -> None:
        a = self.arena
        if a is not None and not (a[0] < a[2] and a[1] < a[3]):
            raise ConfigError("arena", f"must be [xmin, ymin, xmax, ymax] with min < max (got {a})")


@config_dataclass
class RecordSection:
    enabled: Bool = True
    directory: Str = "runs"
    frames: Bool = False
    keep_runs: PositiveInt = KEEP_RUNS  # runs kept in directory, counting the new one
    keep_mb: NonNegativeFloat = KEEP_MB  # megabytes the old runs may take


# [sensor] keys the loop sets from its own (frames per step, the period's share)
SENSOR_KEYS_ELSEWHERE = {
    "frames_per_step": "set it as loop.frames_per_step",
    "budget_ms": "set it as loop.perception_share (of the period)",
}


def _sim_config() -> type:
    from hardware.sim.config import SimConfig

    return SimConfig


def _sensor_config() -> type:
    from vision.sensor import SensorConfig  # imports OpenCV: only when a config is checked

    return SensorConfig


SimTable = Annotated[dict[str, Any], TableOf(_sim_config, "sim")]
SensorTable = Annotated[dict[str, Any], TableOf(_sensor_config, "sensor", SENSOR_KEYS_ELSEWHERE)]


@config_dataclass
class ServiceConfig:
    """All sections. ``sim`` is the simulated car's table (``hardware.sim.config.SimConfig``
    fields: noise, lag, camera fps, lens file, ...) and ``sensor`` the landmark sensor's
    (``vision.sensor.SensorConfig``: decoder, refinement, fusion); both are checked as those
    classes and kept as the tables given (their owners build them when the car starts)."""

    service: ServiceSection = field(default_factory=ServiceSection)
    car: CarSection = field(default_factory=CarSection)
    loop: LoopSection = field(default_factory=LoopSection)
    slam: SlamSection = field(default_factory=SlamSection)
    navigation: NavigationSection = field(default_factory=NavigationSection)
    record: RecordSection = field(default_factory=RecordSection)
    sim: SimTable = field(default_factory=dict)
    sensor: SensorTable = field(default_factory=dict)


#: The fusion noise model (``vision.fusion.NoiseModel``) of the simulated camera, whose frames
#: are rendered through the very lens and mounting the sensor reads them with. No floors: they
#: stand for calibration and mounting errors that averaging frames cannot remove, and there are
#: none. The corner noise and the range gain measured on such renders (``benchmarks/vision.py``,
#: one frame each, 0.3..2 m): refined corners err by 0.06..0.13 px (median; the real camera's
#: default is 0.5 px), and the range by about 0.6 times what that corner error predicts through
#: the tag's apparent width (``r^2 / (f s)`` per pixel: 0.122 % = 1.5 mm at 1.25 m against
#: 0.096 px x 26 mm/px = 2.5 mm; the default gain is 2). Measured in the default world
#: (benchmarks/map_laps.py's probe): the fused readings err by 0.5 mm in range and 0.02 deg in
#: bearing, against the real camera model's 10 mm and 0.5 deg floors alone. A ``[sensor]
#: fusion.noise`` table given in the config wins, key by key.
SIMULATED_CAMERA_NOISE: dict[str, float] = {
    "range_floor_m": 0.0,
    "bearing_floor_rad": 0.0,
    "corner_sigma_px": 0.1,
    "range_gain": 0.6,
}


def sensor_settings(
    config: ServiceConfig, real_time: bool, simulated_camera: bool = False
) -> dict[str, Any]:
    """The landmark sensor's settings (``vision.sensor.SensorConfig.from_mapping``): the
    ``[sensor]`` table with the loop's frames per step and, when the loop runs in real time
    (``real_time``: the real car, or the simulated one on a real-time clock), its perception
    budget. A simulation on a fast clock has no deadline to keep: every frame is used, so that
    its results do not depend on how busy the machine is. ``simulated_camera``: the noise
    model is :data:`SIMULATED_CAMERA_NOISE` where the table does not set it."""
    table = dict(config.sensor)
    if simulated_camera:
        fusion = dict(table.get("fusion") or {})
        fusion["noise"] = {**SIMULATED_CAMERA_NOISE, **dict(fusion.get("noise") or {})}
        table["fusion"] = fusion
    return {
        **table,
        "frames_per_step": config.loop.frames_per_step,
        "budget_ms": config.loop.perception_budget_ms if real_time else None,
    }


def config_from_mapping(data: dict[str, Any], source: str | None = None) -> ServiceConfig:
    """Build and validate a :class:`ServiceConfig` from parsed TOML (``source``: the file)."""
    return validate(ServiceConfig, data, source=source)


def load_config(path: str | Path | None) -> ServiceConfig:
    """Read the TOML file at ``path`` (``None``: all defaults)."""
    if path is None:
        return ServiceConfig()
    p = Path(path).expanduser()
    return config_from_mapping(read_toml(p), source=str(p))


def with_overrides(cfg: ServiceConfig, **sections: dict[str, Any]) -> ServiceConfig:
    """A copy of ``cfg`` with some keys replaced, validated like a file: ``car={"kind": "sim"}``."""
    data: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        table = dataclasses.is_dataclass(v) and not isinstance(v, type)
        data[f.name] = dataclasses.asdict(v) if table else dict(v)
    for name, values in sections.items():
        if name not in data:
            raise ConfigError(name, f"unknown section (known sections: {', '.join(data)})")
        data[name].update(values)
    return config_from_mapping(data)


def config_schema() -> dict[str, object]:
    """The JSON Schema of the service config file (``picar.toml``)."""
    return json_schema(
        ServiceConfig,
        "picar-slam service config (picar.toml)",
        "Every key is optional (its default applies); unknown keys are refused.",
    )
