"""The car config file (TOML): bus, chip, channels, pins, servo limits and offsets, and the
calibration that turns the kit's user units into physics.

Every value has a default, and the defaults are only defaults: SunFounder does not publish the
PiCar-V's geometry or speed, so ``wheelbase_m``, ``mps_per_unit``, ``dead_band_units``,
``wheel_per_servo`` and the camera mounting are guesses until an owner runs
``picar-slam calibrate-car``. The hardware defaults (address 0x40, 60 Hz, channels 0/1/2/4/5,
BCM 17/27, servo ranges) are the vendor's (FACTS.md section 1).

A file may leave out any key or section. A bad file is refused with a :class:`ConfigError`
naming the key and saying what to do: an unknown key (with a "did you mean"), a wrong type, a
value out of range, a channel or pin used twice, a steering limit beyond what the servo can
reach. Types and unknown keys are checked by the one config validator (:mod:`common.config`),
the ranges and the checks across keys by :func:`validate`.

Every key with its default and a comment: ``hardware/car.example.toml`` (a test keeps it
equal to :class:`CarConfig`'s defaults).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import field
from pathlib import Path
from typing import Any

from common.config import (
    Bool,
    ConfigError,
    Float,
    Int,
    Str,
    config_dataclass,
    json_schema,
)
from common.config import validate as validate_table
from common.paths import CAR_FILE, config_dir
from common.tomlfile import read_toml
from hardware.interfaces import CarGeometry
from hardware.pca9685 import prescale_for
from vision.mounting import CameraMounting

CONFIG_ENV = "PICAR_SLAM_CAR_CONFIG"
SOURCE = "car config"  # what a message names when the config was not read from a file


def default_config_path() -> Path:
    """``$PICAR_SLAM_CAR_CONFIG``, else ``car.toml`` in ``$XDG_CONFIG_HOME/picar-slam``
    (``~/.config/picar-slam``), where ``serve`` looks for it."""
    env = os.environ.get(CONFIG_ENV)
    return Path(env) if env else config_dir() / CAR_FILE


@config_dataclass
class I2CConfig:
    bus: Int = 1
    address: Int = 0x40
    software_reset: Bool = True
    retries: Int = 3
    retry_delay_s: Float = 0.02


@config_dataclass
class PwmConfig:
    frequency_hz: Float = 60.0
    oscillator_hz: Float = 25_000_000.0


@config_dataclass
class GpioConfig:
    chip: Str = "gpiochip0"


@config_dataclass
class ServoConfig:
    channel: Int
    min_deg: Float = 0.0
    max_deg: Float = 180.0
    centre_deg: Float = 90.0
    offset_deg: Float = 0.0
    positive_is_higher: Bool = True


@config_dataclass
class SteeringConfig(ServoConfig):
    channel: Int = 0
    min_deg: Float = 45.0
    max_deg: Float = 135.0
    positive_is_higher: Bool = False
    wheel_per_servo: Float = 1.0
    max_angle_rad: Float = 0.6


@config_dataclass
class PanConfig(ServoConfig):
    channel: Int = 1


@config_dataclass
class TiltConfig(ServoConfig):
    channel: Int = 2


@config_dataclass
class MotorsConfig:
    left_channel: Int = 4
    right_channel: Int = 5
    left_pin: Int = 17
    right_pin: Int = 27
    left_forward_high: Bool = True
    right_forward_high: Bool = True


@config_dataclass
class SpeedConfig:
    mps_per_unit: Float = 0.005
    dead_band_units: Float = 10.0
    max_mps: Float = 0.3


@config_dataclass
class GeometryConfig:
    wheelbase_m: Float = 0.14
    radius_m: Float = 0.15


@config_dataclass
class CameraConfig:
    device: Int | Str = 0
    width: Int = 640
    height: Int = 480
    fps: Float = 15.0
    buffer_frames: Int = 8
    stale_after_s: Float = 1.0
    reconnect_delay_s: Float = 1.0
    calibration_file: Str = ""


@config_dataclass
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
def _require(ok: bool, key: str, message: str, source: str | None) -> None:
    if not ok:
        raise ConfigError(key, message, source)


def validate(cfg: CarConfig, source: str | None = None) -> None:
    """Range and consistency checks; raises :class:`ConfigError` naming the key (the types
    were checked as the sections were built)."""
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


def _unique(values: dict[str, int], lo: int, hi: int, what: str, source: str | None) -> None:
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


# -- reading and writing -----------------------------------------------------------------------
def config_from_dict(data: dict[str, Any], source: str = SOURCE) -> CarConfig:
    """Build and validate a config from parsed TOML (missing keys take their defaults)."""
    return validate_table(CarConfig, data, source=source)


def load_config(path: str | os.PathLike[str]) -> CarConfig:
    path = Path(path)
    hint = "run `picar-slam calibrate-car` to write one, or leave --config out for the defaults"
    return config_from_dict(read_toml(path, missing_hint=hint), str(path))


def car_config_schema() -> dict[str, object]:
    """The JSON Schema of the car file (``car.toml``)."""
    return json_schema(
        CarConfig,
        "picar-slam car file (car.toml)",
        "The PiCar-V's bus, channels, pins, servo limits and calibration; every key is "
        "optional (its default applies); unknown keys are refused.",
    )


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
