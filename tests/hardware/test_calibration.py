"""Unit conversions and the calibrate-car computations (pure functions)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hardware.calibration import (
    CircleRun,
    StraightRun,
    fit_speed,
    fit_steering,
    mount_to_servo_deg,
    radius_for_wheel_angle,
    servo_deg_to_mount,
    servo_deg_to_steering,
    speed_to_units,
    steering_to_servo_deg,
    turn_radius,
    units_to_speed,
)
from hardware.config import CarConfig


def test_speed_units_round_trip_and_dead_band() -> None:
    sp = CarConfig().speed  # 0.005 m/s per unit above 10 units
    assert speed_to_units(0.0, sp) == 0.0
    assert speed_to_units(0.2, sp) == pytest.approx(50.0)
    assert speed_to_units(-0.2, sp) == pytest.approx(-50.0)
    assert speed_to_units(5.0, sp) == 100.0  # capped
    for v in np.linspace(-0.4, 0.4, 17):
        assert units_to_speed(speed_to_units(v, sp), sp) == pytest.approx(v)
    assert units_to_speed(8.0, sp) == 0.0  # inside the dead band the car stands


def test_steering_sign_left_is_lower_servo_angle() -> None:
    st = CarConfig().steering  # vendor: turn_left writes 45 degrees
    assert steering_to_servo_deg(0.0, st) == 90.0
    assert steering_to_servo_deg(math.radians(20), st) == pytest.approx(70.0)
    st2 = CarConfig().replace("steering", wheel_per_servo=0.8).steering
    assert steering_to_servo_deg(math.radians(20), st2) == pytest.approx(65.0)
    for g in (-0.5, -0.1, 0.0, 0.3):
        assert servo_deg_to_steering(steering_to_servo_deg(g, st2), st2) == pytest.approx(g)


def test_pan_tilt_signs() -> None:
    c = CarConfig()  # vendor: pan turn_left and tilt turn_up increase the angle
    assert mount_to_servo_deg(math.radians(30), c.pan) == pytest.approx(120.0)
    assert mount_to_servo_deg(math.radians(-10), c.tilt) == pytest.approx(80.0)
    assert servo_deg_to_mount(120.0, c.pan) == pytest.approx(math.radians(30))


def test_fit_speed_recovers_slope_and_dead_band() -> None:
    rng = np.random.default_rng(4)
    k, u0 = 0.0062, 13.0
    runs = []
    for u in (30, 45, 60, 80):
        v = k * (u - u0)
        t = 2.0
        runs.append(StraightRun(u, v * t + rng.normal(0, 0.003), t))
    fit = fit_speed(runs)
    assert fit.mps_per_unit == pytest.approx(k, rel=0.03)
    assert fit.dead_band_units == pytest.approx(u0, abs=1.0)
    assert fit.rms_residual_mps < 0.003


def test_fit_speed_needs_two_settings_and_a_rising_speed() -> None:
    with pytest.raises(ValueError, match="two different"):
        fit_speed([StraightRun(40, 1.0, 2.0), StraightRun(40, 1.1, 2.0)])
    with pytest.raises(ValueError, match="did not go faster"):
        fit_speed([StraightRun(40, 1.0, 2.0), StraightRun(80, 0.5, 2.0)])
    with pytest.raises(ValueError, match="duration"):
        fit_speed([StraightRun(40, 1.0, 0.0), StraightRun(80, 0.5, 2.0)])


def test_fit_steering_recovers_the_linkage_ratio() -> None:
    # A car with wheelbase L and linkage ratio 0.75 at 45 degrees of servo deflection each way
    L, track, ratio = 0.145, 0.118, 0.75
    gamma = math.radians(ratio * 45.0)
    R = radius_for_wheel_angle(L, gamma)  # rear-axle centre circle
    outer = 2 * R + track  # the outer rear wheel's circle diameter
    fit = fit_steering(L, track, [CircleRun(45.0, outer), CircleRun(45.0, outer)])
    assert fit.wheel_per_servo == pytest.approx(ratio)
    assert fit.max_angle_rad == pytest.approx(gamma)
    assert fit.radii_m[0] == pytest.approx(R)


def test_asymmetric_circles_take_the_smaller_lock() -> None:
    L, track = 0.14, 0.12
    lefts = radius_for_wheel_angle(L, 0.60)
    rights = radius_for_wheel_angle(L, 0.50)
    fit = fit_steering(
        L, track, [CircleRun(45, 2 * lefts + track), CircleRun(45, 2 * rights + track)]
    )
    assert fit.max_angle_rad == pytest.approx(0.50)
    assert fit.wheel_per_servo == pytest.approx(math.degrees(0.55) / 45)


def test_bad_circle_measurements() -> None:
    with pytest.raises(ValueError, match="OUTER"):
        turn_radius(0.1, 0.12)
    with pytest.raises(ValueError, match="wheelbase"):
        fit_steering(0.0, 0.12, [CircleRun(45, 1.0)])
