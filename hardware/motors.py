"""The two rear gear motors through the TB6612 on the PiCar-V's motor board.

Speed is the vendor's unit, 0..100, written to PCA9685 channels 4 (left, motor A) and 5 (right,
motor B) as ON = 0, OFF = round(speed * 4095 / 100). The direction of each motor is one GPIO
line (BCM 17 for A, 27 for B): the level that drives it forward comes from calibration (the
vendor's ``forward_A`` / ``forward_B``), backward is the other level. Stop is speed 0 (the PWM
channel full-off); the direction lines are left where they are, as in the vendor's code.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

from hardware.pca9685 import MAX_TICKS, PCA9685
from hardware.pins import OutputPins

log = logging.getLogger(__name__)

MAX_UNITS = 100.0


def units_to_ticks(units: float) -> int:
    """Vendor speed 0..100 -> OFF count 0..4095."""
    return round(min(MAX_UNITS, max(0.0, units)) * MAX_TICKS / MAX_UNITS)


@dataclass(frozen=True)
class MotorSpec:
    name: str
    channel: int
    direction_pin: int
    forward_level: bool = True


class Motor:
    def __init__(self, pwm: PCA9685, pins: OutputPins, spec: MotorSpec) -> None:
        self.pwm = pwm
        self.pins = pins
        self.spec = spec
        self.units = 0.0

    def set(self, units: float) -> float:
        """Signed speed in vendor units (-100..100, forward positive); returns what was applied."""
        if not math.isfinite(units):
            raise ValueError(f"{self.spec.name} motor speed must be finite, not {units}")
        units = min(MAX_UNITS, max(-MAX_UNITS, float(units)))
        ticks = units_to_ticks(abs(units))
        if ticks == 0:
            self.stop()
            return 0.0
        level = self.spec.forward_level if units > 0 else not self.spec.forward_level
        if self.units != 0.0 and (self.units > 0) != (units > 0):
            self.pwm.channel_off(self.spec.channel)  # no power while the direction flips
            self.units = 0.0
        self.pins.set(self.spec.direction_pin, level)
        self.pwm.set_ticks(self.spec.channel, ticks)
        self.units = units
        return units

    def stop(self) -> None:
        self.pwm.channel_off(self.spec.channel)
        self.units = 0.0


class RearMotors:
    """Both rear motors driven together (the car has no differential steering)."""

    def __init__(self, pwm: PCA9685, pins: OutputPins, left: MotorSpec, right: MotorSpec) -> None:
        self.left = Motor(pwm, pins, left)
        self.right = Motor(pwm, pins, right)

    def set(self, units: float) -> float:
        self.left.set(units)
        return self.right.set(units)

    def stop(self) -> None:
        """Both PWM channels full-off; tries the second even when the first fails."""
        try:
            self.left.stop()
        finally:
            self.right.stop()

    @property
    def units(self) -> float:
        return self.right.units
