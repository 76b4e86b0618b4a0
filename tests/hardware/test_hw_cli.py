"""``picar-slam hw check`` and ``calibrate-car`` against the fakes."""

from __future__ import annotations

import math

import pytest

from hardware import pca9685 as reg
from hardware.cli import _drive_straight, run_calibration, run_hw_check
from hardware.config import CarConfig, load_config
from hardware.fakes import FakeCaptureSource, FakeClock, FakePCA9685Bus
from hardware.picar import open_hardware
from hardware.pins import FakePins
from hardware.servo import angle_to_us
from server.cli import main

TICK = 102 / 25e6 * 1e6


def written_ticks(bus: FakePCA9685Bus, channel: int) -> list[int]:
    """OFF counts written to a channel, in order (full-off writes as 0)."""
    out = []
    for t in bus.log:
        if t.kind == "write_i2c_block_data" and t.register == reg.LED0_ON_L + 4 * channel:
            out.append(0 if t.data[3] & reg.FULL_BIT else t.data[2] | t.data[3] << 8)
    return out


def check(bus, pins, clock, **kw) -> tuple[int, list[str]]:
    lines: list[str] = []
    code = run_hw_check(CarConfig(), bus=bus, pins=pins, say=lines.append, sleep=clock.sleep, **kw)
    return code, lines


def test_hw_check_wiggles_every_servo_and_pulses_every_motor(bus, pins, clock) -> None:
    code, lines = check(bus, pins, clock, confirm=lambda q: True)
    assert code == 0, lines
    text = "\n".join(lines)
    assert "prescale 101 (59.84 Hz)" in text
    assert "direction lines BCM 17 and 27" in text
    for name in ("steering servo (channel 0)", "pan servo (channel 1)", "tilt servo (channel 2)"):
        assert name in text
    assert "left motor (channel 4, BCM 17)" in text and "right motor (channel 5, BCM 27)" in text
    steer = written_ticks(bus, 0)
    for angle in (45.0, 135.0):  # both steering limits reached
        assert round(angle_to_us(angle) / TICK) in steer
    assert round(angle_to_us(120.0) / TICK) in written_ticks(bus, 1)  # pan 30 deg left
    for ch, pin in ((4, 17), (5, 27)):
        assert max(written_ticks(bus, ch)) == round(40 * 4095 / 100)
        assert {level for line, level in pins.history if line == pin} == {True, False}
    # it ends stopped and centred
    assert bus.duty(4) == bus.duty(5) == 0.0
    assert bus.pulse_us(0) == pytest.approx(1500.0, abs=TICK / 2)


def test_hw_check_does_not_run_the_motors_unconfirmed(bus, pins, clock) -> None:
    code, lines = check(bus, pins, clock, confirm=lambda q: False)
    assert code == 0
    assert any(line.startswith("skip  motors") for line in lines)
    assert max(written_ticks(bus, 4)) == 0 and max(written_ticks(bus, 5)) == 0


def test_hw_check_reports_a_flat_battery(bus, pins, clock) -> None:
    bus.power_off()
    code, lines = check(bus, pins, clock)
    assert code == 1
    text = "\n".join(lines)
    assert "I2C error 121" in text and "flat battery" in text and "i2cdetect -y 1" in text
    assert "nothing on the HAT answers" in text


def test_hw_check_reports_the_wrong_address(pins, clock) -> None:
    class WithAdc(FakePCA9685Bus):
        def read_byte_data(self, addr: int, register: int) -> int:
            return 0x80 if addr == 0x48 else super().read_byte_data(addr, register)

    bus = WithAdc(address=0x41, clock=clock)
    code, lines = check(bus, pins, clock)
    assert code == 1
    assert any("check i2c.address" in line for line in lines)


def test_hw_check_camera(bus, pins, clock) -> None:
    src = FakeCaptureSource(width=640, height=480)
    src.push()
    code, lines = check(bus, pins, clock, move=False, capture_factory=src.factory)
    assert code == 0 and any(line.startswith("ok    camera 0: 640x480") for line in lines)
    src.unplug()
    code, lines = check(
        FakePCA9685Bus(clock=clock),
        FakePins([17, 27]),
        clock,
        move=False,
        capture_factory=src.factory,
    )
    assert code == 1 and any("does not open" in line for line in lines)


def test_hw_check_command_line(capsys) -> None:
    assert main(["hw", "check", "--fake", "--yes", "--no-camera"]) == 0
    out = capsys.readouterr().out
    assert "simulated PCA9685" in out and "all checks passed" in out


# -- calibrate-car -----------------------------------------------------------------------------
K, DEAD_BAND, WHEELBASE, TRACK, RATIO = 0.006, 12.0, 0.145, 0.118, 0.8


def scripted(answers: list[str]):
    prompts: list[str] = []

    def ask(prompt: str) -> str:
        prompts.append(prompt)
        return answers.pop(0)

    return ask, prompts


def circle_diameter() -> float:
    gamma = math.radians(RATIO * 45.0)
    return 2 * WHEELBASE / math.tan(gamma) + TRACK


def test_calibration_walkthrough_drives_and_fits(clock: FakeClock) -> None:
    bus = FakePCA9685Bus(clock=clock)
    hw = open_hardware(CarConfig(), bus=bus, pins=FakePins([17, 27]), sleep=clock.sleep)
    d40, d70 = (K * (u - DEAD_BAND) * 2.0 for u in (40, 70))
    D = circle_diameter()
    answers = [
        "",
        f"{d40}",  # Enter, then the distance of the 40-unit run
        "",
        f"{d70}",
        f"{WHEELBASE}",
        f"{TRACK}",
        "",
        "",
        f"{D}",  # left circle: start, stop, diameter
        "",
        "",
        f"{D}",  # right circle
        "0.09",
        "",
        "0.13",
        "",  # camera mount x, y (default), z, lens (default)
    ]
    ask, prompts = scripted(answers)
    lines: list[str] = []
    cfg = run_calibration(
        CarConfig(),
        hw=hw,
        ask=ask,
        say=lines.append,
        units=(40, 70),
        seconds=2.0,
        sleep=clock.sleep,
    )
    hw.close()
    assert not answers
    assert cfg.speed.mps_per_unit == pytest.approx(K)
    assert cfg.speed.dead_band_units == pytest.approx(DEAD_BAND)
    assert cfg.steering.wheel_per_servo == pytest.approx(RATIO)
    assert cfg.steering.max_angle_rad == pytest.approx(0.95 * math.radians(RATIO * 45.0))
    assert cfg.geometry.wheelbase_m == WHEELBASE
    assert (cfg.camera_mount.x, cfg.camera_mount.y, cfg.camera_mount.z) == (0.09, 0.0, 0.13)
    # the straight runs drove at 40 and 70 units, the circles at full lock, and each ended stopped
    assert round(40 * 4095 / 100) in written_ticks(bus, 4)
    assert round(70 * 4095 / 100) in written_ticks(bus, 4)
    steer = written_ticks(bus, 0)
    assert round(angle_to_us(45.0) / TICK) in steer and round(angle_to_us(135.0) / TICK) in steer
    assert bus.duty(4) == bus.duty(5) == 0.0


def test_calibrate_command_without_driving_writes_the_config(tmp_path, monkeypatch) -> None:
    out = tmp_path / "car.toml"
    vendor = tmp_path / "config"
    vendor.write_text("turning_offset = 5\nforward_A = 0\nforward_B = 0\n")
    answers = [
        "2.0",
        f"{K * (40 - DEAD_BAND) * 2.0}",
        "2.0",
        f"{K * (70 - DEAD_BAND) * 2.0}",
        "",
        f"{TRACK}",  # wheelbase: keep the default 0.14
        f"{circle_diameter()}",
        f"{circle_diameter()}",
        "",
        "",
        "",
        "",
    ]
    monkeypatch.setattr("builtins.input", lambda prompt="": answers.pop(0))
    code = main(["calibrate-car", "--no-drive", "--out", str(out), "--vendor-config", str(vendor)])
    assert code == 0 and not answers
    cfg = load_config(out)
    assert cfg.speed.mps_per_unit == pytest.approx(K)
    assert cfg.motors.left_forward_high is False
    assert cfg.steering.offset_deg == pytest.approx(5 * 0.408)
    assert cfg.geometry.wheelbase_m == 0.14


def test_bad_answers_are_asked_again() -> None:
    d40, d70 = (K * (u - DEAD_BAND) * 2.0 for u in (40, 70))
    D = circle_diameter()
    answers = [
        "2",
        "fast",
        "-1",
        f"{d40}",  # not a number, negative distance, then a good one
        "0",
        "2",
        f"{d70}",  # a zero duration is refused
        "",
        f"{TRACK}",
        f"{D}",
        f"{D}",
        "",
        "",
        "-0.05",
        "",
        "",  # z must be positive: asked again, then the default
    ]
    ask, prompts = scripted(answers)
    lines: list[str] = []
    cfg = run_calibration(CarConfig(), hw=None, ask=ask, say=lines.append, units=(40, 70))
    assert not answers
    assert lines.count("  'fast' is not a number; try again") == 1
    assert lines.count("  zero or more, please") == 1
    assert lines.count("  a positive number, please") == 2
    assert cfg.speed.mps_per_unit == pytest.approx(K)
    assert cfg.camera_mount.z == CarConfig().camera_mount.z


def test_battery_dying_during_the_check_is_reported_and_stops(bus, pins, clock) -> None:
    calls = []

    def sleep(dt: float) -> None:
        clock.sleep(dt)
        calls.append(dt)
        if len(calls) == 4:  # during the steering wiggle
            bus.power_off()

    lines: list[str] = []
    code = run_hw_check(
        CarConfig(), bus=bus, pins=pins, say=lines.append, sleep=sleep, confirm=lambda q: True
    )
    assert code == 1
    fail = [line for line in lines if line.startswith("FAIL")]
    assert len(fail) == 1 and "I2C error 121" in fail[0] and "flat battery" in fail[0]
    assert not any("motor" in line for line in lines)  # it stopped at the failure


def test_an_i2c_glitch_at_the_end_of_a_straight_run_does_not_drive_it_again(clock) -> None:
    bus = FakePCA9685Bus(clock=clock)
    hw = open_hardware(CarConfig(), bus=bus, pins=FakePins([17, 27]), sleep=clock.sleep)
    runs = []

    def sleep(dt: float) -> None:
        clock.sleep(dt)
        if dt == 2.0:  # the timed run
            runs.append(dt)
            if len(runs) == 1:
                bus.fail_next(1)  # the stop that ends it hits one Errno 121 (then retried)

    try:
        _drive_straight(hw, 40.0, 2.0, sleep)
        assert bus.duty(4) == bus.duty(5) == 0.0
    finally:
        hw.close()
    assert runs == [2.0]  # the retry repeated the stop, not the whole timed run


def test_battery_dying_right_after_init_is_reported_not_raised(bus, clock) -> None:
    class DyingAfterInit(FakePins):
        def set(self, line: int, value: bool) -> None:
            super().set(line, value)
            if len(self.history) == 2:  # open_hardware's last step: the direction lines
                bus.power_off()

    lines: list[str] = []
    code = run_hw_check(
        CarConfig(),
        bus=bus,
        pins=DyingAfterInit([17, 27]),
        say=lines.append,
        sleep=clock.sleep,
        move=False,
    )
    assert code == 1
    fail = [line for line in lines if line.startswith("FAIL")]
    assert len(fail) == 1 and "I2C error 121" in fail[0] and "flat battery" in fail[0]


def test_an_i2c_glitch_mid_pulse_does_not_run_the_motor_pulse_again(bus, pins, clock) -> None:
    glitches: list[float] = []

    def sleep(dt: float) -> None:
        clock.sleep(dt)
        if bus.duty(4) > 0 and not glitches:  # the left motor's first pulse is running
            glitches.append(dt)
            bus.fail_next(1)  # the stop that ends it hits one Errno 121 (then retried)

    code = run_hw_check(
        CarConfig(), bus=bus, pins=pins, say=lambda s: None, sleep=sleep, confirm=lambda q: True
    )
    assert code == 0 and glitches
    pulse = round(40 * 4095 / 100)
    assert written_ticks(bus, 4).count(pulse) == 2  # forward, backward: no second pulse
    assert bus.duty(4) == bus.duty(5) == 0.0
