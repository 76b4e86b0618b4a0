"""The car config: defaults, TOML round trip, and bad files refused naming the key."""

from __future__ import annotations

import tomllib

import pytest

from hardware.config import (
    CarConfig,
    ConfigError,
    config_from_dict,
    config_to_dict,
    default_config_path,
    dumps_config,
    load_car_config,
    load_config,
    save_config,
)
from vision.mounting import CameraMounting


def test_defaults_are_the_vendors_hardware() -> None:
    c = CarConfig()
    assert (c.i2c.bus, c.i2c.address, c.pwm.frequency_hz) == (1, 0x40, 60.0)
    assert (c.steering.channel, c.pan.channel, c.tilt.channel) == (0, 1, 2)
    assert (c.motors.left_channel, c.motors.right_channel) == (4, 5)
    assert (c.motors.left_pin, c.motors.right_pin) == (17, 27)
    assert (c.steering.min_deg, c.steering.max_deg, c.steering.centre_deg) == (45.0, 135.0, 90.0)
    assert (c.pan.min_deg, c.pan.max_deg, c.tilt.min_deg, c.tilt.max_deg) == (0, 180, 0, 180)


def test_round_trip_through_toml(tmp_path) -> None:
    c = CarConfig().replace("speed", mps_per_unit=0.0061, dead_band_units=12.5)
    c = c.replace("camera", device="/dev/video2").replace("gpio", chip="gpiochip4")
    path = save_config(c, tmp_path / "sub" / "car.toml", header="test")
    assert load_config(path) == c
    assert tomllib.loads(path.read_text())["i2c"]["address"] == 0x40


def test_partial_file_takes_defaults(tmp_path) -> None:
    path = tmp_path / "car.toml"
    path.write_text("[speed]\nmps_per_unit = 0.004\n[camera]\nfps = 30\n")
    c = load_config(path)
    assert c.speed.mps_per_unit == 0.004 and c.camera.fps == 30.0
    assert isinstance(c.camera.fps, float)
    assert c.steering == CarConfig().steering


def test_geometry_and_mounting_for_the_estimator() -> None:
    c = CarConfig().replace("camera_mount", x=0.08, z=0.15)
    g = c.geometry_for_estimator()
    assert g.wheelbase == c.geometry.wheelbase_m
    assert g.max_steering == c.steering.max_angle_rad and g.max_speed == c.speed.max_mps
    assert g.camera == CameraMounting(x=0.08, y=0.0, z=0.15, lens_offset=0.02)


@pytest.mark.parametrize(
    ("toml", "key", "words"),
    [
        ("[steering]\nmax_angle = 0.5\n", "steering.max_angle", "did you mean 'max_angle_rad'"),
        ("[stearing]\nchannel = 0\n", "stearing", "unknown section [stearing]; did you mean"),
        ("[steering]\nmax_angle_rad = 0.9\n", "steering.max_angle_rad", "beyond the servo"),
        (
            "[steering]\nmin_deg = 70.0\nmax_angle_rad = 0.5\n",
            "steering.max_angle_rad",
            "beyond the servo",
        ),
        ("[pan]\nchannel = 0\n", "pan.channel", "already used by steering.channel"),
        ("[motors]\nright_channel = 2\n", "motors.right_channel", "already used"),
        ("[motors]\nright_pin = 17\n", "motors.right_pin", "already used by motors.left_pin"),
        ("[motors]\nleft_channel = 16\n", "motors.left_channel", "0..15"),
        ('[steering]\nchannel = "zero"\n', "steering.channel", "not an integer"),
        ("[steering]\nchannel = 1.0\n", "steering.channel", "not an integer"),
        ("[motors]\nleft_forward_high = 1\n", "motors.left_forward_high", "true or false"),
        ("[speed]\nmps_per_unit = true\n", "speed.mps_per_unit", "not a number"),
        ("[speed]\nmax_mps = 2.0\n", "speed.max_mps", "beyond the motors"),
        ("[pwm]\nfrequency_hz = 5000.0\n", "pwm.frequency_hz", "prescale"),
        ("[pwm]\nfrequency_hz = 1000.0\n", "pwm.frequency_hz", "servo pulses"),
        ("[i2c]\naddress = 0x90\n", "i2c.address", "7-bit"),
        ("[tilt]\nmin_deg = 100.0\nmax_deg = 90.0\n", "tilt.min_deg", "min_deg < max_deg"),
        ("[steering]\noffset_deg = 45.0\n", "steering.offset_deg", "re-seat"),
        ("[geometry]\nwheelbase_m = 0.0\n", "geometry.wheelbase_m", "axle"),
        ("[camera]\nfps = nan\n", "camera.fps", "not a number"),
        ("speed = 3\n", "speed", "expected a table"),
    ],
)
def test_bad_config_is_refused_naming_the_key(tmp_path, toml: str, key: str, words: str) -> None:
    path = tmp_path / "car.toml"
    path.write_text(toml)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert info.value.key == key
    message = str(info.value)
    assert message.startswith(f"{path}: {key}: ")
    assert words in message


def test_bad_values_built_in_code_are_refused_too() -> None:
    with pytest.raises(ConfigError) as info:
        CarConfig().replace("steering", max_angle_rad=1.0)
    assert info.value.key == "steering.max_angle_rad"


def test_unreadable_files(tmp_path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[steering\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_default_path_from_the_environment(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("PICAR_SLAM_CAR_CONFIG", str(tmp_path / "none.toml"))
    assert load_car_config(None) == CarConfig()  # no file: the defaults
    (tmp_path / "none.toml").write_text("[geometry]\nwheelbase_m = 0.15\n")
    assert load_car_config(None).geometry.wheelbase_m == 0.15


def test_dumps_is_valid_toml_and_complete() -> None:
    data = tomllib.loads(dumps_config(CarConfig(), header="a\nb"))
    assert config_from_dict(data) == CarConfig()


def test_the_example_file_lists_every_key_with_its_default() -> None:
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "hardware" / "car.example.toml"
    data = tomllib.loads(path.read_text())
    expected = {name: set(table) for name, table in config_to_dict(CarConfig()).items()}
    assert {name: set(table) for name, table in data.items()} == expected
    assert load_config(path) == CarConfig()


def test_the_default_car_file_is_in_the_xdg_config_dir(tmp_path, monkeypatch) -> None:
    monkeypatch.delenv("PICAR_SLAM_CAR_CONFIG", raising=False)
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "cfg"))
    assert default_config_path() == tmp_path / "cfg" / "picar-slam" / "car.toml"
    monkeypatch.setenv("XDG_CONFIG_HOME", "relative/ignored")  # as the specification says
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert default_config_path() == tmp_path / "home" / ".config" / "picar-slam" / "car.toml"
    monkeypatch.setenv("PICAR_SLAM_CAR_CONFIG", str(tmp_path / "mine.toml"))
    assert default_config_path() == tmp_path / "mine.toml"


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        (b"[speed]\n# caf\xe9\n", r"not UTF-8 text \(byte 0xe9 at line 2\)"),
        (b"[speed]\nx = " + b"[" * 3000 + b"]" * 3000 + b"\n", "nested too deeply"),
        (b"[speed]\nmps_per_unit = 0.005\nmps_per_unit = 0.006\n", "not valid TOML"),
    ],
    ids=["latin-1", "arrays-3000-deep", "key-twice"],
)
def test_an_unreadable_car_file_is_one_line_naming_it(tmp_path, content, expected) -> None:
    path = tmp_path / "car.toml"
    path.write_bytes(content)
    with pytest.raises(ConfigError, match=expected) as info:
        load_config(path)
    message = str(info.value)
    assert message.startswith(f"{path}: ") and "\n" not in message and len(message) < 300
