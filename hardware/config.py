"""The car config file (TOML): bus, chip, channels, pins, servo limits and offsets, and the
calibration that turns the kit's user units into physics.

Every value has a default, and the defaults are only defaults: SunFounder does not publish the
PiCar-V's geometry or speed, so ``wheelbase_m``, ``mps_per_unit``, ``dead_band_units``,
``wheel_per_servo`` and the camera mounting are guesses until an owner runs
``picar-slam calibrate-car``. The hardware defaults (address 0x40, 60 Hz, channels 0/1/2/4/5,
BCM 17/27, servo ranges) are the vendor's (FACTS.md section 1).

A file may leave out any key or section. A bad file is refused with a :class:`ConfigError`
naming the key and saying what to do: an unknown key, a wrong type, a value out of range, a
channel or pin used twice, a steering limit beyond what the servo can reach.

Every key with its default and a comment: ``hardware/car.example.toml`` (a test keeps it
equal to :class:`CarConfig`'s defaults).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hardware.interfaces import CarGeometry
from hardware.pca9685 import prescale_for
from vision.mounting import CameraMounting

CONFIG_ENV = "PICAR_SLAM_CAR_CONFIG"


def default_config_path() -> Path:
    """``$PICAR_SLAM_CAR_CONFIG`` or ``~/.config/picar-slam/car.toml``."""
    env = os.environ.get(CONFIG_ENV)
    return Path(env) if env else Path.home() / ".config" / "picar-slam" / "car.toml"


class ConfigError(ValueError):
    """A bad car config; ``key`` is the dotted name of the offending key."""

    def __init__(self, key: str, message: str, source: str = "car config") -> None:
        super().__init__(f"{source}: {key}: {message}")
        self.key = key
        self.problem = message
        self.source = source


@dataclass(frozen=True)
class I2CConfig:
    bus: int = 1
    address: int = 0x40
    software_reset: bool = True
    retries: int = 3
    retry_delay_s: float = 0.02


@dataclass(frozen=True)
class PwmConfig:
    frequency_hz: float = 60.0
    oscillator_hz: float = 25_000_000.0


@dataclass(frozen=True)
class GpioConfig:
    chip: str = "gpiochip0"


@dataclass(frozen=True)
class ServoConfig:
    channel: int
    min_deg: float = 0.0
    max_deg: float = 180.0
    centre_deg: float = 90.0
    offset_deg: float = 0.0
    positive_is_higher: bool = True


@dataclass(frozen=True)
class SteeringConfig(ServoConfig):
    channel: int = 0
    min_deg: float = 45.0
    max_deg: float = 135.0
    positive_is_higher: bool = False
    wheel_per_servo: float = 1.0
    max_angle_rad: float = 0.6


@dataclass(frozen=True)
class PanConfig(ServoConfig):
    channel: int = 1


@dataclass(frozen=True)
class TiltConfig(ServoConfig):
    channel: int = 2


@dataclass(frozen=True)
class MotorsConfig:
    left_channel: int = 4
    right_channel: int = 5
    left_pin: int = 17
    right_pin: int = 27
    left_forward_high: bool = True
    right_forward_high: bool = True


@dataclass(frozen=True)
class SpeedConfig:
    mps_per_unit: float = 0.005
    dead_band_units: float = 10.0
    max_mps: float = 0.3


@dataclass(frozen=True)
class GeometryConfig:
    wheelbase_m: float = 0.14
    radius_m: float = 0.15


@dataclass(frozen=True)
class CameraConfig:
    device: int | str = 0
    width: int = 640
    height: int = 480
    fps: float = 15.0
    buffer_frames: int = 8
    stale_after_s: float = 1.0
    reconnect_delay_s: float = 1.0
    calibration_file: str = ""


@dataclass(frozen=True)
class CarConfig:
    i2c: I2CConfig = field(default_factory=I2CConfig)
    pwm: PwmConfig = field(default_factory=PwmConfig)
    gpio: GpioConfig = field(default_factory=GpioConfig)
    steering: SteeringConfig = field(default_factory=SteeringConfig)
    pan: PanConfig = field(default_factory=PanConfig)
    tilt: TiltConfig = field(default_factory=TiltConfig)
    motors: MotorsConfig = field(default_factory=MotorsConfig)
    speed: SpeedConfig = field(default_factory=SpeedConfig)
    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    camera_mount: CameraMounting = field(default_factory=CameraMounting)
    camera: CameraConfig = field(default_factory=CameraConfig)

    def __post_init__(self) -> None:
        validate(self)

    def geometry_for_estimator(self) -> CarGeometry:
        return CarGeometry(
            wheelbase=self.geometry.wheelbase_m,
            max_steering=self.steering.max_angle_rad,
            max_speed=self.speed.max_mps,
            radius=self.geometry.radius_m,
            camera=self.camera_mount,
        )

    def replace(self, section: str, **values: Any) -> CarConfig:
        """A copy with some keys of one section changed (validated)."""
        current = getattr(self, section)
        return dataclasses.replace(self, **{section: dataclasses.replace(current, **values)})


SECTIONS: dict[str, Any] = {f.name: f.default_factory for f in dataclasses.fields(CarConfig)}


def top_speed_mps(mps_per_unit: float, dead_band_units: float) -> float:
    """The speed at full motor power (100 units) by the linear speed model."""
    return mps_per_unit * (100.0 - dead_band_units)


def steering_reach_rad(st: SteeringConfig, wheel_per_servo: float) -> float:
    """The front-wheel angle at the nearer of the servo's travel limits."""
    return math.radians(
        wheel_per_servo * min(st.centre_deg - st.min_deg, st.max_deg - st.centre_deg)
    )


# -- validation --------------------------------------------------------------------------------
def _require(ok: bool, key: str, message: str, source: str) -> None:
    if not ok:
        raise ConfigError(key, message, source)


def validate(cfg: CarConfig, source: str = "car config") -> None:
    """Range and consistency checks; raises :class:`ConfigError` naming the key."""
    for section in SECTIONS:
        _check_types(section, getattr(cfg, section), source)
    i2c = cfg.i2c
    _require(i2c.bus >= 0, "i2c.bus", f"{i2c.bus} is not a bus number (/dev/i2c-N, N >= 0)", source)
    _require(
        0x03 <= i2c.address <= 0x77,
        "i2c.address",
        f"0x{i2c.address:x} is not a 7-bit I2C device address (0x03..0x77); the PiCar-V's "
        "PCA9685 is at 0x40 (check with i2cdetect -y 1)",
        source,
    )
    _require(0 <= i2c.retries <= 20, "i2c.retries", f"{i2c.retries}: use 0..20", source)
    _require(
        0 <= i2c.retry_delay_s <= 1.0,
        "i2c.retry_delay_s",
        f"{i2c.retry_delay_s}: use 0..1 s",
        source,
    )
    _require(
        1e6 <= cfg.pwm.oscillator_hz <= 50e6,
        "pwm.oscillator_hz",
        f"{cfg.pwm.oscillator_hz}: the PCA9685's oscillator is 25 MHz (external clock at "
        "most 50 MHz)",
        source,
    )
    try:
        prescale_for(cfg.pwm.frequency_hz, cfg.pwm.oscillator_hz)
    except ValueError as exc:
        raise ConfigError("pwm.frequency_hz", str(exc), source) from None
    _require(
        cfg.pwm.frequency_hz <= 400.0,
        "pwm.frequency_hz",
        f"{cfg.pwm.frequency_hz} Hz: servo pulses up to 2.4 ms need a longer period; use "
        "40..400 Hz (the vendor uses 60)",
        source,
    )

    for name in ("steering", "pan", "tilt"):
        s: ServoConfig = getattr(cfg, name)
        _require(
            0.0 <= s.min_deg < s.max_deg <= 180.0,
            f"{name}.min_deg",
            f"limits {s.min_deg}..{s.max_deg} deg: need 0 <= min_deg < max_deg <= 180",
            source,
        )
        _require(
            s.min_deg <= s.centre_deg <= s.max_deg,
            f"{name}.centre_deg",
            f"{s.centre_deg} deg is outside {s.min_deg}..{s.max_deg}",
            source,
        )
        _require(
            abs(s.offset_deg) <= 30.0,
            f"{name}.offset_deg",
            f"{s.offset_deg} deg: a trim beyond 30 deg means the servo horn sits on the "
            "wrong spline; re-seat it and calibrate again",
            source,
        )
    st = cfg.steering
    _require(
        0.1 <= st.wheel_per_servo <= 10.0,
        "steering.wheel_per_servo",
        f"{st.wheel_per_servo}: front-wheel degrees per servo degree, use 0.1..10",
        source,
    )
    reach = steering_reach_rad(st, st.wheel_per_servo)
    _require(
        0.0 < st.max_angle_rad <= reach + 1e-9,
        "steering.max_angle_rad",
        f"{st.max_angle_rad} rad is beyond the servo's range: with min_deg={st.min_deg}, "
        f"max_deg={st.max_deg}, centre_deg={st.centre_deg} and wheel_per_servo="
        f"{st.wheel_per_servo} the wheels reach {reach:.3f} rad; lower max_angle_rad or "
        "widen the servo limits",
        source,
    )

    channels = {
        "steering.channel": st.channel,
        "pan.channel": cfg.pan.channel,
        "tilt.channel": cfg.tilt.channel,
        "motors.left_channel": cfg.motors.left_channel,
        "motors.right_channel": cfg.motors.right_channel,
    }
    _unique(channels, 0, 15, "PCA9685 channel", source)
    pins = {"motors.left_pin": cfg.motors.left_pin, "motors.right_pin": cfg.motors.right_pin}
    _unique(pins, 0, 27, "BCM GPIO number", source)

    sp = cfg.speed
    _require(
        0.0 < sp.mps_per_unit <= 0.1,
        "speed.mps_per_unit",
        f"{sp.mps_per_unit} m/s per unit: use a positive value (about 0.005 on the kit; "
        "calibrate-car measures it)",
        source,
    )
    _require(
        0.0 <= sp.dead_band_units < 100.0,
        "speed.dead_band_units",
        f"{sp.dead_band_units}: use 0..100 units",
        source,
    )
    top = top_speed_mps(sp.mps_per_unit, sp.dead_band_units)
    _require(
        0.0 < sp.max_mps <= top + 1e-9,
        "speed.max_mps",
        f"{sp.max_mps} m/s is beyond the motors' range: at full speed (100 units) the car "
        f"makes {top:.3f} m/s with mps_per_unit={sp.mps_per_unit} and dead_band_units="
        f"{sp.dead_band_units}; lower max_mps",
        source,
    )
    g = cfg.geometry
    _require(
        0.02 <= g.wheelbase_m <= 2.0,
        "geometry.wheelbase_m",
        f"{g.wheelbase_m} m: the axle-to-axle distance, about 0.14 m on the kit",
        source,
    )
    _require(0.02 <= g.radius_m <= 2.0, "geometry.radius_m", f"{g.radius_m} m: use 0.02..2", source)
    m = cfg.camera_mount
    for key in ("x", "y", "z", "lens_offset"):
        _require(
            abs(getattr(m, key)) <= 2.0,
            f"camera_mount.{key}",
            f"{getattr(m, key)} m: the camera sits on the car, within 2 m of base_link",
            source,
        )
    c = cfg.camera
    _require(
        isinstance(c.device, str) or c.device >= 0,
        "camera.device",
        f'{c.device}: a device index (0, 1, ...) or a path such as "/dev/video0"',
        source,
    )
    _require(
        16 <= c.width <= 8192 and 16 <= c.height <= 8192,
        "camera.width",
        f"{c.width}x{c.height}: use a resolution the webcam offers, e.g. 640x480",
        source,
    )
    _require(0.0 < c.fps <= 240.0, "camera.fps", f"{c.fps}: use 1..240", source)
    _require(
        1 <= c.buffer_frames <= 1000,
        "camera.buffer_frames",
        f"{c.buffer_frames}: use 1..1000",
        source,
    )
    _require(c.stale_after_s > 0.0, "camera.stale_after_s", "must be positive", source)
    _require(c.reconnect_delay_s >= 0.0, "camera.reconnect_delay_s", "must be >= 0", source)


def _unique(values: dict[str, int], lo: int, hi: int, what: str, source: str) -> None:
    seen: dict[int, str] = {}
    for key, value in values.items():
        _require(lo <= value <= hi, key, f"{value} is not a {what} ({lo}..{hi})", source)
        if value in seen:
            raise ConfigError(
                key,
                f"{what} {value} is already used by {seen[value]}: each "
                "channel and pin drives one thing; give them different numbers",
                source,
            )
        seen[value] = key


_TYPE_NAMES = {int: "an integer", float: "a number", bool: "true or false", str: "a string"}


def _allowed(hint: Any) -> tuple[type, ...]:
    args = typing.get_args(hint)
    return tuple(args) if args else (hint,)


def _type_ok(value: Any, allowed: tuple[type, ...]) -> bool:
    if isinstance(value, bool):
        return bool in allowed
    if isinstance(value, int) and (int in allowed or float in allowed):
        return True
    if isinstance(value, float):
        return float in allowed and math.isfinite(value)
    return isinstance(value, str) and str in allowed


def _check_types(section: str, obj: Any, source: str) -> None:
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        allowed = _allowed(hints[f.name])
        value = getattr(obj, f.name)
        if not _type_ok(value, allowed):
            names = " or ".join(_TYPE_NAMES[t] for t in allowed)
            raise ConfigError(
                f"{section}.{f.name}", f"{value!r} is not {names} (finite); fix the value", source
            )


# -- reading and writing -----------------------------------------------------------------------
def config_from_dict(data: dict[str, Any], source: str = "car config") -> CarConfig:
    """Build and validate a config from parsed TOML (missing keys take their defaults)."""
    if not isinstance(data, dict):
        raise ConfigError("(top level)", "expected tables such as [steering]", source)
    sections: dict[str, Any] = {}
    for name, table in data.items():
        if name not in SECTIONS:
            raise ConfigError(
                name, f"unknown section [{name}]; known sections: {', '.join(SECTIONS)}", source
            )
        if not isinstance(table, dict):
            raise ConfigError(name, f"expected a table [{name}], not {table!r}", source)
        cls = SECTIONS[name]
        hints = typing.get_type_hints(cls)
        known = {f.name for f in dataclasses.fields(cls)}
        for key in table:
            if key not in known:
                raise ConfigError(
                    f"{name}.{key}",
                    f"unknown key; [{name}] knows: {', '.join(sorted(known))} (check the spelling)",
                    source,
                )
        # TOML's 1 for a float key is 1.0; every type is checked by validate (_check_types)
        values = {
            k: (float(v) if type(v) is int and _allowed(hints[k]) == (float,) else v)
            for k, v in table.items()
        }
        try:
            sections[name] = cls(**values)
        except ConfigError as exc:
            raise ConfigError(exc.key, exc.problem, source) from None
    try:
        return CarConfig(**sections)
    except ConfigError as exc:
        raise ConfigError(exc.key, exc.problem, source) from None


def load_config(path: str | os.PathLike[str]) -> CarConfig:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(
            "(file)",
            f"{path} does not exist; run `picar-slam calibrate-car` "
            "to write one, or leave --config out to use the defaults",
            str(path),
        ) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("(syntax)", f"not valid TOML: {exc}", str(path)) from None
    return config_from_dict(data, str(path))


def load_car_config(path: str | os.PathLike[str] | None = None) -> CarConfig:
    """The config at ``path``; with no path, the default file when it exists, else defaults."""
    if path:
        return load_config(path)
    default = default_config_path()
    return load_config(default) if default.exists() else CarConfig()


def config_to_dict(cfg: CarConfig) -> dict[str, dict[str, Any]]:
    return {name: dataclasses.asdict(getattr(cfg, name)) for name in SECTIONS}


def _toml_value(key: str, value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return f"0x{value:02x}" if key == "address" else str(value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    raise TypeError(f"cannot write {key} = {value!r} to TOML")


def dumps_config(cfg: CarConfig, header: str = "") -> str:
    """TOML text of the whole config (a small writer for flat tables of scalars)."""
    lines = [f"# {line}".rstrip() for line in header.splitlines()]
    for name, table in config_to_dict(cfg).items():
        if lines:
            lines.append("")
        lines.append(f"[{name}]")
        lines.extend(f"{key} = {_toml_value(key, value)}" for key, value in table.items())
    return "\n".join(lines) + "\n"


def save_config(cfg: CarConfig, path: str | os.PathLike[str], header: str = "") -> Path:
    """Write atomically (temp file + rename), creating the directory."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(dumps_config(cfg, header), encoding="utf-8")
    tmp.replace(path)
    return path
