"""Importing SunFounder's calibration file keeps an owner's trims and motor polarity."""

from __future__ import annotations

import pytest

from hardware.config import CarConfig, ConfigError
from hardware.fakes import FakeClock, FakePCA9685Bus, NullCamera
from hardware.picar import make_picar
from hardware.pins import FakePins
from hardware.servo import degrees_to_vendor_ticks, vendor_ticks_to_degrees
from hardware.vendor import apply_vendor_calibration, load_vendor_config, parse_vendor_config

# The file as the vendor's software writes it (remote_control/driver/config), trims changed.
VENDOR_FILE = """# File based database

forward_A = 0

forward_B = 1

turning_offset = -7

pan_offset = 3

tilt_offset = 56

"""

# One tick at 60 Hz (prescale 101) is 102 / 25 MHz = 4.08 us: pulses are exact to half a tick.
HALF_TICK_US = 102 / 25e6 * 1e6 / 2


def vendor_pulse_us(angle: float, offset_ticks: int, tick_us: float) -> float:
    """What the vendor's Servo.write puts on the pin: int(us * 60 * 4096 / 1e6) + offset
    ticks, with the chip at prescale 101 (one tick = tick_us)."""
    ticks = int((600 + 10 * angle) / 1e6 * 60 * 4096) + offset_ticks
    return ticks * tick_us


def test_parse_vendor_file() -> None:
    v = parse_vendor_config(VENDOR_FILE)
    assert (v.turning_offset, v.pan_offset, v.tilt_offset) == (-7, 3, 56)
    assert (v.forward_A, v.forward_B) == (0, 1)


def test_tick_to_degree_conversion() -> None:
    # one tick at 60 Hz = (101 + 1) / 25 MHz = 4.08 us; servos move 10 us per degree
    assert vendor_ticks_to_degrees(1) == pytest.approx(0.408)
    assert vendor_ticks_to_degrees(56) == pytest.approx(22.848)
    assert degrees_to_vendor_ticks(vendor_ticks_to_degrees(-7)) == -7


def test_imported_trims_reproduce_the_vendors_pulses(tmp_path, clock: FakeClock) -> None:
    path = tmp_path / "config"
    path.write_text(VENDOR_FILE)
    cfg = apply_vendor_calibration(CarConfig(), load_vendor_config(path))
    assert cfg.motors.left_forward_high is False and cfg.motors.right_forward_high is True
    bus = FakePCA9685Bus(clock=clock)
    pins = FakePins([17, 27])  # the drive's own pins (make_picar keeps the object it is given)
    car = make_picar(
        cfg,
        bus=bus,
        pins=pins,
        camera=NullCamera(),
        sleep=clock.sleep,
        register_atexit=False,
    )
    try:
        tick = bus.tick_us
        # at rest: steering straight (90), pan and tilt centred (90), with the owner's trims
        for ch, offset in ((0, -7), (1, 3), (2, 56)):
            # the vendor truncates to whole ticks; we round: within one tick of each other
            assert bus.pulse_us(ch) == pytest.approx(vendor_pulse_us(90, offset, tick), abs=tick)
        # the trim is added after the limits: the steering's full lock moves with it
        car.drive.apply(0.0, -10.0)  # clamped to the right limit
        right_deg = 90 + 34.377467707849394  # 0.6 rad of steering, 1:1 linkage
        expected = 600 + 10 * (right_deg + vendor_ticks_to_degrees(-7))
        assert bus.pulse_us(0) == pytest.approx(expected, abs=HALF_TICK_US)
        car.drive.apply(0.1, 0.0)
        assert pins.levels == {17: False, 27: True}  # forward_A = 0, forward_B = 1
    finally:
        car.close()


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("forward_A = 2\n", "forward_A"),
        ("tilt_offset = lots\n", "tilt_offset"),
        ("pan_offset = 90\n", "pan_offset"),  # 36.7 degrees: not a trim
        ("just some words\n", "line 1"),
    ],
)
def test_bad_vendor_file_names_the_key(text: str, key: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_vendor_config(text)
    assert info.value.key == key
    assert key in str(info.value)


def test_missing_vendor_file(tmp_path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_vendor_config(tmp_path / "nope")
