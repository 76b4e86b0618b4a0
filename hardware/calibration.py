"""User units <-> physics, and the pure computations behind ``picar-slam calibrate-car``.

Speed: the motors take 0..100 units; above a dead band the car's speed grows linearly,
``v = mps_per_unit * (units - dead_band_units)``; below it the motors stall.

Steering: the front-wheel angle (left positive, radians) is proportional to the servo's
deflection from its centre: ``gamma = wheel_per_servo * (angle - centre)`` in degrees, with the
sign flipped when left is the lower servo angle (``positive_is_higher = false``, the vendor's
wiring). Pan and tilt use the same rule with a ratio of 1.

Calibration measurements:

- a timed straight line at two or more speed settings gives ``v`` per setting; a least-squares
  line ``v = a * units + b`` gives ``mps_per_unit = a`` and ``dead_band_units = -b / a``;
- a full-lock circle: the rear-axle centre of a bicycle-model car turning at front-wheel angle
  ``gamma`` drives a circle of radius ``R = L / tan(gamma)`` (``L`` the wheelbase). The owner
  measures the diameter of the circle the outer rear wheel draws and the rear track, so
  ``R = D / 2 - track / 2`` and ``gamma = atan(L / R)``; ``gamma`` over the servo's deflection
  at full lock gives ``wheel_per_servo``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from hardware.config import ServoConfig, SpeedConfig, SteeringConfig
from hardware.motors import MAX_UNITS


# -- conversions -------------------------------------------------------------------------------
def speed_to_units(speed_mps: float, sp: SpeedConfig) -> float:
    """Signed motor units for a signed speed (0 -> 0; otherwise past the dead band)."""
    if speed_mps == 0.0:
        return 0.0
    units = sp.dead_band_units + abs(speed_mps) / sp.mps_per_unit
    return math.copysign(min(MAX_UNITS, units), speed_mps)


def units_to_speed(units: float, sp: SpeedConfig) -> float:
    """The speed the model predicts for signed motor units (0 inside the dead band)."""
    magnitude = max(0.0, abs(units) - sp.dead_band_units) * sp.mps_per_unit
    return math.copysign(magnitude, units) if magnitude else 0.0


def _sign(s: ServoConfig) -> float:
    return 1.0 if s.positive_is_higher else -1.0


def steering_to_servo_deg(gamma_rad: float, st: SteeringConfig) -> float:
    return st.centre_deg + _sign(st) * math.degrees(gamma_rad) / st.wheel_per_servo


def servo_deg_to_steering(angle_deg: float, st: SteeringConfig) -> float:
    return math.radians(_sign(st) * (angle_deg - st.centre_deg) * st.wheel_per_servo)


def mount_to_servo_deg(angle_rad: float, s: ServoConfig) -> float:
    """Pan (left positive) or tilt (up positive) in radians -> servo degrees."""
    return s.centre_deg + _sign(s) * math.degrees(angle_rad)


def servo_deg_to_mount(angle_deg: float, s: ServoConfig) -> float:
    return math.radians(_sign(s) * (angle_deg - s.centre_deg))


# -- calibration fits --------------------------------------------------------------------------
@dataclass(frozen=True)
class StraightRun:
    """One timed straight line: the motor setting, how far the car went and for how long."""

    units: float
    distance_m: float
    duration_s: float

    @property
    def speed_mps(self) -> float:
        return self.distance_m / self.duration_s


@dataclass(frozen=True)
class SpeedFit:
    mps_per_unit: float
    dead_band_units: float
    rms_residual_mps: float


def fit_speed(runs: Sequence[StraightRun]) -> SpeedFit:
    """Least-squares ``v = a * units + b`` through the runs; needs two different settings."""
    for r in runs:
        if not (r.duration_s > 0 and r.distance_m >= 0 and 0 < r.units <= MAX_UNITS):
            raise ValueError(
                f"bad run {r}: the duration must be positive, the distance >= 0 and the "
                "setting 1..100"
            )
    units = np.array([r.units for r in runs], dtype=float)
    if len(set(units.tolist())) < 2:
        raise ValueError("drive at least two different speed settings (e.g. 40 and 80)")
    v = np.array([r.speed_mps for r in runs])
    A = np.column_stack([units, np.ones_like(units)])
    (a, b), *_ = np.linalg.lstsq(A, v, rcond=None)
    if not a > 0:
        raise ValueError(
            "the car did not go faster at the higher setting: check the distances, and that the "
            "motors turn (battery, motor polarity)"
        )
    residual = v - A @ np.array([a, b])
    return SpeedFit(
        mps_per_unit=float(a),
        dead_band_units=float(max(0.0, -b / a)),
        rms_residual_mps=float(np.sqrt(np.mean(residual**2))),
    )


def turn_radius(outer_diameter_m: float, track_m: float) -> float:
    """Radius of the rear-axle centre's circle from the outer rear wheel's circle diameter."""
    r = outer_diameter_m / 2.0 - track_m / 2.0
    if not (outer_diameter_m > 0 and track_m >= 0 and r > 0):
        raise ValueError(
            f"outer diameter {outer_diameter_m} m with a track of {track_m} m gives no circle: "
            "measure the diameter of the circle the OUTER rear wheel draws"
        )
    return r


def wheel_angle_for_radius(wheelbase_m: float, radius_m: float) -> float:
    """The bicycle model: ``gamma = atan(L / R)``."""
    return math.atan2(wheelbase_m, radius_m)


def radius_for_wheel_angle(wheelbase_m: float, gamma_rad: float) -> float:
    return wheelbase_m / math.tan(gamma_rad)


@dataclass(frozen=True)
class CircleRun:
    """A full-lock circle: the servo's deflection from centre (degrees, > 0) and what was
    measured."""

    deflection_deg: float
    outer_diameter_m: float


@dataclass(frozen=True)
class SteeringFit:
    wheel_per_servo: float
    lock_angles_rad: tuple[float, ...]
    radii_m: tuple[float, ...]

    @property
    def max_angle_rad(self) -> float:
        """The smaller lock angle: a symmetric limit the car reaches both ways."""
        return min(self.lock_angles_rad)


def fit_steering(wheelbase_m: float, track_m: float, circles: Sequence[CircleRun]) -> SteeringFit:
    """Front-wheel angle per servo degree from full-lock circles (left and right)."""
    if not wheelbase_m > 0:
        raise ValueError("measure the wheelbase (rear axle to front axle) first")
    if not circles:
        raise ValueError("drive at least one full-lock circle")
    radii, angles, ratios = [], [], []
    for c in circles:
        if not c.deflection_deg > 0:
            raise ValueError("the servo deflection at full lock must be positive")
        r = turn_radius(c.outer_diameter_m, track_m)
        gamma = wheel_angle_for_radius(wheelbase_m, r)
        radii.append(r)
        angles.append(gamma)
        ratios.append(math.degrees(gamma) / c.deflection_deg)
    return SteeringFit(
        wheel_per_servo=float(np.mean(ratios)),
        lock_angles_rad=tuple(angles),
        radii_m=tuple(radii),
    )
