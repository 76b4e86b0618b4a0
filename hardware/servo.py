"""Hobby servos on the PCA9685: steering (channel 0), camera pan (1) and tilt (2).

Angle to pulse as in the vendor's code: ``us = 600 + 10 * angle`` over 0..180 degrees. Each
servo has limits in degrees (the steering linkage allows 45..135, 90 = straight) and a calibration
offset in degrees, added to the commanded angle after the limits are applied; the resulting
pulse is kept inside the servo's 600..2400 us.

The vendor's calibration file stores offsets as PWM ticks at 60 Hz added after its angle-to-tick
conversion. At 60 Hz the chip runs with prescale 101, so one tick lasts (101 + 1) / 25 MHz =
4.08 us, and a servo moves 0.1 degree per microsecond: one vendor tick = 0.408 degree
(:func:`vendor_ticks_to_degrees`).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

from hardware.pca9685 import PCA9685, prescale_for, tick_us

log = logging.getLogger(__name__)

MIN_PULSE_US = 600.0
MAX_PULSE_US = 2400.0
US_PER_DEGREE = 10.0
SERVO_RANGE_DEG = (0.0, 180.0)
VENDOR_FREQUENCY_HZ = 60.0


def angle_to_us(angle_deg: float) -> float:
    """The vendor's mapping: 0..180 degrees -> 600..2400 us."""
    return MIN_PULSE_US + US_PER_DEGREE * angle_deg


def vendor_tick_us(frequency_hz: float = VENDOR_FREQUENCY_HZ) -> float:
    """Length of one PWM tick, in us, with the prescale the chip uses at ``frequency_hz``."""
    return tick_us(prescale_for(frequency_hz))


def vendor_ticks_to_degrees(ticks: float, frequency_hz: float = VENDOR_FREQUENCY_HZ) -> float:
    """A vendor offset (ticks at 60 Hz) as degrees of servo travel: ticks * 4.08 us / 10 us."""
    return ticks * vendor_tick_us(frequency_hz) / US_PER_DEGREE


def degrees_to_vendor_ticks(degrees: float, frequency_hz: float = VENDOR_FREQUENCY_HZ) -> int:
    return round(degrees * US_PER_DEGREE / vendor_tick_us(frequency_hz))


@dataclass(frozen=True)
class ServoSpec:
    """One servo: channel, travel limits in degrees, neutral angle, calibration offset."""

    name: str
    channel: int
    min_deg: float
    max_deg: float
    centre_deg: float = 90.0
    offset_deg: float = 0.0


class Servo:
    """Writes angles (degrees, clamped to the spec's limits) as pulses to one channel."""

    def __init__(self, pwm: PCA9685, spec: ServoSpec) -> None:
        self.pwm = pwm
        self.spec = spec
        self._angle: float | None = None

    @property
    def angle(self) -> float | None:
        """The angle last written (after clamping), None before the first write."""
        return self._angle

    def clamp(self, angle_deg: float) -> float:
        if not math.isfinite(angle_deg):
            raise ValueError(f"{self.spec.name} servo angle must be finite, not {angle_deg}")
        return min(self.spec.max_deg, max(self.spec.min_deg, float(angle_deg)))

    def pulse_for(self, angle_deg: float) -> float:
        """Pulse in us for an angle: limits, then the offset, then the servo's pulse range."""
        us = angle_to_us(self.clamp(angle_deg) + self.spec.offset_deg)
        return min(MAX_PULSE_US, max(MIN_PULSE_US, us))

    def write(self, angle_deg: float) -> float:
        """Move to ``angle_deg`` (clamped); returns the angle applied."""
        angle = self.clamp(angle_deg)
        if angle != angle_deg:
            log.debug("%s servo: %.1f deg clamped to %.1f", self.spec.name, angle_deg, angle)
        self.pwm.set_pulse_us(self.spec.channel, self.pulse_for(angle))
        self._angle = angle
        return angle

    def centre(self) -> float:
        return self.write(self.spec.centre_deg)

    def release(self) -> None:
        """No pulse (full-off): the servo goes limp."""
        self.pwm.channel_off(self.spec.channel)
        self._angle = None
