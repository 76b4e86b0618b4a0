"""Every servo's pulse at its limits and centre; the motors' direction pins and duty cycles."""

from __future__ import annotations

import pytest

from hardware.fakes import FakeClock, FakePCA9685Bus
from hardware.motors import Motor, MotorSpec, RearMotors, units_to_ticks
from hardware.pca9685 import PCA9685
from hardware.pins import FakePins
from hardware.servo import Servo, ServoSpec, angle_to_us

STEERING = ServoSpec("steering", 0, 45.0, 135.0)
PAN = ServoSpec("pan", 1, 0.0, 180.0)
TILT = ServoSpec("tilt", 2, 0.0, 180.0)

# One tick at 60 Hz (prescale 101) is 102 / 25 MHz = 4.08 us: pulses are exact to half a tick.
HALF_TICK_US = 102 / 25e6 * 1e6 / 2


@pytest.fixture
def pwm(bus: FakePCA9685Bus, clock: FakeClock) -> PCA9685:
    chip = PCA9685(bus, 0x40, frequency_hz=60.0, sleep=clock.sleep)
    chip.init()
    return chip


@pytest.mark.parametrize(
    ("spec", "angle", "expected_us"),
    [
        (STEERING, 45.0, 1050.0),
        (STEERING, 90.0, 1500.0),
        (STEERING, 135.0, 1950.0),
        (PAN, 0.0, 600.0),
        (PAN, 90.0, 1500.0),
        (PAN, 180.0, 2400.0),
        (TILT, 0.0, 600.0),
        (TILT, 90.0, 1500.0),
        (TILT, 180.0, 2400.0),
    ],
)
def test_servo_pulse_at_limits_and_centre(pwm, bus, spec, angle, expected_us) -> None:
    assert angle_to_us(angle) == expected_us  # us = 600 + 10 * angle (FACTS.md)
    Servo(pwm, spec).write(angle)
    assert bus.pulse_us(spec.channel) == pytest.approx(expected_us, abs=HALF_TICK_US)
    others = [ch for ch in range(16) if ch != spec.channel]
    assert all(bus.pulse_us(ch) == 0.0 for ch in others)


@pytest.mark.parametrize(
    ("command", "applied", "us"), [(10.0, 45.0, 1050.0), (170.0, 135.0, 1950.0)]
)
def test_steering_limits_are_enforced_in_degrees(pwm, bus, command, applied, us) -> None:
    servo = Servo(pwm, STEERING)
    assert servo.write(command) == applied
    assert servo.angle == applied
    assert bus.pulse_us(0) == pytest.approx(us, abs=HALF_TICK_US)


def test_offset_in_degrees_shifts_the_pulse_and_stays_in_the_servo_range(pwm, bus) -> None:
    trimmed = Servo(pwm, ServoSpec("steering", 0, 45.0, 135.0, offset_deg=-4.5))
    trimmed.centre()
    assert bus.pulse_us(0) == pytest.approx(1455.0, abs=HALF_TICK_US)
    pan = Servo(pwm, ServoSpec("pan", 1, 0.0, 180.0, offset_deg=10.0))
    pan.write(180.0)  # 2500 us would exceed the servo: held at 2400
    assert bus.pulse_us(1) == pytest.approx(2400.0, abs=HALF_TICK_US)


def test_servo_rejects_nan(pwm) -> None:
    with pytest.raises(ValueError, match="finite"):
        Servo(pwm, PAN).write(float("nan"))


@pytest.mark.parametrize("units", [0, 1, 25, 50, 99, 100])
def test_motor_duty_is_speed_times_4095_over_100(units: int) -> None:
    assert units_to_ticks(units) == round(units * 4095 / 100)


@pytest.mark.parametrize("forward_high", [True, False])
def test_motor_direction_pins_and_duty(pwm, bus, pins: FakePins, forward_high: bool) -> None:
    motors = RearMotors(
        pwm,
        pins,
        MotorSpec("left", 4, 17, forward_high),
        MotorSpec("right", 5, 27, forward_high),
    )
    period = 4096 * bus.tick_us
    motors.set(60.0)
    assert pins.levels == {17: forward_high, 27: forward_high}
    for ch in (4, 5):
        assert bus.counts(ch)[:2] == (0, round(60 * 4095 / 100))  # ON = 0, OFF = ticks
        assert bus.duty(ch) == pytest.approx(0.6, abs=1 / 4096)
    assert bus.pulse_us(4) == pytest.approx(0.6 * period, abs=bus.tick_us)
    motors.set(-30.0)
    assert pins.levels == {17: not forward_high, 27: not forward_high}
    assert bus.duty(4) == pytest.approx(0.3, abs=1 / 4096)
    motors.stop()
    assert bus.duty(4) == bus.duty(5) == 0.0
    assert pins.levels == {17: not forward_high, 27: not forward_high}  # stop leaves the pins


def test_motor_power_is_cut_before_the_direction_flips(pwm, bus, pins: FakePins) -> None:
    motor = Motor(pwm, pins, MotorSpec("left", 4, 17, True))
    motor.set(50.0)
    bus.log.clear()
    seen = []
    original = pins.set

    def spy(line: int, value: bool) -> None:
        seen.append(bus.duty(4))  # duty at the moment the pin changes
        original(line, value)

    pins.set = spy  # type: ignore[method-assign]
    motor.set(-50.0)
    assert seen == [0.0]
    assert bus.duty(4) == pytest.approx(0.5, abs=1 / 4096)


def test_motor_speed_is_clamped_and_checked(pwm, bus, pins: FakePins) -> None:
    motor = Motor(pwm, pins, MotorSpec("left", 4, 17, True))
    assert motor.set(250.0) == 100.0
    assert bus.counts(4)[1] == 4095
    with pytest.raises(ValueError, match="finite"):
        motor.set(float("inf"))
