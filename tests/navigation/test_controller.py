"""The polar move-to-pose law, its gains, the reverse case and the Ackermann mapping."""

from __future__ import annotations

import math

import numpy as np
import pytest

from navigation.command import DriveCommand
from navigation.controller import (
    FORWARD,
    REVERSE,
    CarLimits,
    PolarController,
    PolarGains,
    is_behind,
    polar_errors,
    polar_law,
    ramp,
    select_direction,
    to_ackermann,
)
from slam.geometry import wrap_angle
from slam.motion import BicycleModel

LIMITS = CarLimits(wheelbase=0.14, max_steering=0.6, max_speed=0.3, max_accel=0.6)


# ---------------------------------------------------------------------------- gains
@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"k_rho": 0.0}, "k_rho"),
        ({"k_rho": -1.0}, "k_rho"),
        ({"k_beta": 0.0}, "k_beta"),
        ({"k_beta": 1.5}, "k_beta"),
        ({"k_rho": 3.0, "k_alpha": 3.0}, "k_alpha"),
        ({"k_rho": 3.0, "k_alpha": 2.0}, "k_alpha"),
        ({"k_alpha": math.nan}, "k_alpha"),
        ({"k_rho": math.inf}, "k_rho"),
    ],
)
def test_gains_breaking_a_stability_condition_are_refused_naming_the_gain(kwargs, name):
    with pytest.raises(ValueError, match=name):
        PolarGains(**kwargs)


def test_gains_meeting_the_conditions_are_accepted():
    g = PolarGains(k_rho=3.0, k_alpha=8.0, k_beta=-1.5)  # Corke's example gains
    assert (g.k_rho, g.k_alpha, g.k_beta) == (3.0, 8.0, -1.5)


def test_gains_from_a_config_section_name_the_bad_key():
    assert PolarGains.from_mapping({"k_rho": 2, "k_alpha": 6}).k_rho == 2.0
    with pytest.raises(ValueError, match=r"controller\.gains.*k_gamma"):
        PolarGains.from_mapping({"k_gamma": 1.0}, where="controller.gains")
    with pytest.raises(ValueError, match=r"controller\.gains.*k_beta"):
        PolarGains.from_mapping({"k_beta": 2.0}, where="controller.gains")
    with pytest.raises(ValueError, match="k_rho"):
        PolarGains.from_mapping({"k_rho": "fast"})


def test_default_gains_make_the_angles_converge_faster_than_the_distance():
    # roots of s^2 + (k_alpha - k_rho) s - k_beta k_rho: both faster than k_rho, so the
    # curvature omega / v -> 0 on the final approach (what a turning-radius limit needs)
    g = PolarGains()
    roots = np.roots([1.0, g.k_alpha - g.k_rho, -g.k_beta * g.k_rho])
    assert np.all(roots.real < -g.k_rho)


@pytest.mark.parametrize("field", ["wheelbase", "max_steering", "max_speed", "max_accel"])
def test_car_limits_refuse_non_positive_values(field):
    with pytest.raises(ValueError, match=field):
        CarLimits(**{field: 0.0})


def test_car_limits_turning_radius():
    assert LIMITS.min_turning_radius == pytest.approx(0.14 / math.tan(0.6))


# ---------------------------------------------------------------------------- the law
def test_polar_errors_match_corke_definitions():
    rng = np.random.default_rng(1)
    for _ in range(200):
        pose = rng.uniform([-2, -2, -math.pi], [2, 2, math.pi])
        goal = np.array([0.0, 0.0, 0.0])
        e = polar_errors(pose, goal)
        dx, dy = -pose[0], -pose[1]
        assert e.rho == pytest.approx(math.hypot(dx, dy))
        assert e.alpha == pytest.approx(wrap_angle(math.atan2(dy, dx) - pose[2]))
        # Corke: beta = -theta - alpha for a goal heading of 0
        assert math.cos(e.beta - (-pose[2] - e.alpha)) == pytest.approx(1.0)


def test_polar_errors_in_the_goal_frame_are_invariant_to_a_rigid_motion():
    rng = np.random.default_rng(2)
    pose = np.array([0.3, -0.4, 1.0])
    goal = np.array([1.0, 0.5, -0.5])
    e0 = polar_errors(pose, goal)
    for _ in range(20):
        a, tx, ty = rng.uniform(-math.pi, math.pi), *rng.uniform(-3, 3, 2)
        c, s = math.cos(a), math.sin(a)

        def move(p, c=c, s=s, a=a, tx=tx, ty=ty):
            return np.array([c * p[0] - s * p[1] + tx, s * p[0] + c * p[1] + ty, p[2] + a])

        e = polar_errors(move(pose), move(goal))
        assert e.rho == pytest.approx(e0.rho)
        assert e.alpha == pytest.approx(e0.alpha)
        assert e.beta == pytest.approx(e0.beta)


def test_the_law_is_v_k_rho_rho_and_omega_k_alpha_alpha_plus_k_beta_beta():
    g = PolarGains(k_rho=2.0, k_alpha=7.0, k_beta=-3.0)
    e = polar_errors([0.0, 0.0, 0.2], [1.0, 0.5, 0.3])
    v, omega = polar_law(e, g, FORWARD)
    assert v == pytest.approx(2.0 * e.rho)
    assert omega == pytest.approx(7.0 * e.alpha - 3.0 * e.beta)


def test_reverse_case_uses_alpha_and_beta_turned_by_pi_and_negative_speed():
    g = PolarGains()
    e = polar_errors([0.0, 0.0, 0.0], [-1.0, 0.2, 0.1])
    assert is_behind(e.alpha)
    v, omega = polar_law(e, g, REVERSE)
    assert v == pytest.approx(-g.k_rho * e.rho)
    a2, b2 = wrap_angle(e.alpha + math.pi), wrap_angle(e.beta + math.pi)
    assert omega == pytest.approx(g.k_alpha * a2 + g.k_beta * b2)
    assert abs(a2) < math.pi / 2


def test_behind_intervals_are_the_reports():
    assert is_behind(math.pi) and is_behind(-math.pi / 2) and is_behind(-3.0)
    assert not is_behind(math.pi / 2) and not is_behind(0.0) and not is_behind(-1.5)


def test_goal_straight_behind_backs_up_without_turning():
    ctrl = PolarController(limits=LIMITS)
    out = ctrl.step([0.0, 0.0, 0.0], [-1.0, 0.0, 0.0], 0.1)
    assert out.direction == REVERSE
    assert out.command.speed < 0.0
    assert out.command.steering == pytest.approx(0.0, abs=1e-12)

    # and driving it: speed never positive, reaches the goal behind
    model = BicycleModel(LIMITS.wheelbase)
    ctrl = PolarController(limits=LIMITS)
    pose = np.array([0.0, 0.0, 0.0])
    speeds = []
    for _ in range(300):
        cmd = ctrl.step(pose, [-1.0, 0.0, 0.0], 0.1).command
        speeds.append(cmd.speed)
        pose = model.step(pose, (cmd.speed, cmd.steering), 0.1)[0]
    assert max(speeds) <= 0.0
    assert min(speeds) == pytest.approx(-LIMITS.max_speed)
    assert math.hypot(pose[0] + 1.0, pose[1]) < 0.01
    assert abs(pose[2]) < 1e-6


def test_goal_behind_and_offset_is_reached_in_reverse_without_circling():
    model = BicycleModel(LIMITS.wheelbase)
    ctrl = PolarController(limits=LIMITS)
    goal = np.array([-1.5, 0.3, 0.0])
    pose = np.array([0.0, 0.0, 0.0])
    turned = 0.0
    for _ in range(400):
        cmd = ctrl.step(pose, goal, 0.1).command
        assert cmd.speed <= 0.0
        new = model.step(pose, (cmd.speed, cmd.steering), 0.1)[0]
        turned += abs(wrap_angle(new[2] - pose[2]))
        pose = new
    assert math.hypot(*(pose[:2] - goal[:2])) < 0.05
    assert abs(wrap_angle(pose[2] - goal[2])) < math.radians(10)
    assert turned < math.pi / 2  # no loop


# ---------------------------------------------------------------------------- direction
def test_direction_hysteresis_keeps_one_direction_for_a_goal_abeam():
    rng = np.random.default_rng(3)
    alphas = math.pi / 2 + rng.uniform(-0.3, 0.3, 500)  # noisy bearing around abeam
    d = None
    seen = []
    for a in alphas:
        d = select_direction(float(a), d, hysteresis=0.35)
        seen.append(d)
    assert len(set(seen)) == 1
    # without hysteresis the same bearings flip the direction again and again
    flips = 0
    d = None
    for a in alphas:
        nd = select_direction(float(a), None, hysteresis=0.0)
        flips += d is not None and nd != d
        d = nd
    assert flips > 100


def test_direction_switches_once_past_the_band():
    assert select_direction(math.pi / 2 + 0.4, FORWARD, 0.35) == REVERSE
    assert select_direction(math.pi / 2 + 0.3, FORWARD, 0.35) == FORWARD
    assert select_direction(math.pi / 2 - 0.4, REVERSE, 0.35) == FORWARD
    assert select_direction(-math.pi / 2 - 0.3, REVERSE, 0.35) == REVERSE


def test_no_hysteresis_band_of_half_pi_or_more():
    with pytest.raises(ValueError, match="reverse_hysteresis"):
        PolarController(reverse_hysteresis=math.pi / 2)


# ---------------------------------------------------------------------------- Ackermann
def test_steering_is_atan_of_omega_l_over_v():
    rng = np.random.default_rng(4)
    for _ in range(200):
        v = rng.uniform(0.01, 0.3) * rng.choice([-1.0, 1.0])
        omega = rng.uniform(-1.0, 1.0)
        expected = math.atan(omega * 0.14 / v)
        expected = max(-0.6, min(0.6, expected))
        assert to_ackermann(v, omega, 0.14, 0.6) == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize("v", [0.0, 1e-300, -1e-300, 1e-12, -1e-12, -0.0])
@pytest.mark.parametrize("omega", [0.0, 1e-9, -2.0, 5.0])
def test_near_zero_speed_gives_finite_clamped_steering(v, omega):
    s = to_ackermann(v, omega, 0.14, 0.6)
    assert math.isfinite(s)
    assert -0.6 <= s <= 0.6
    if omega != 0.0 and abs(v) < 1e-9:
        # a yaw rate at (almost) no speed: full lock towards the turn (for the direction)
        sign = -1.0 if (v < 0.0) else 1.0
        assert s == pytest.approx(math.copysign(0.6, omega * sign))


def test_controller_at_the_goal_position_gives_a_finite_command():
    ctrl = PolarController(limits=LIMITS)
    for heading in (0.0, 1.0, math.pi, -2.0):
        out = ctrl.step([1.0, 1.0, heading], [1.0, 1.0, 0.0], 0.1)
        assert math.isfinite(out.command.speed) and math.isfinite(out.command.steering)
        assert out.command.speed == 0.0


def test_speed_is_clamped_and_ramped():
    ctrl = PolarController(limits=LIMITS)
    speeds = [ctrl.step([0.0, 0.0, 0.0], [5.0, 0.0, 0.0], 0.1).command.speed for _ in range(20)]
    assert speeds[0] == pytest.approx(LIMITS.max_accel * 0.1)
    assert np.all(np.diff(speeds) <= LIMITS.max_accel * 0.1 + 1e-12)
    assert max(speeds) == pytest.approx(LIMITS.max_speed)
    # the speed cap keeps the path shape: same steering, lower speed
    a = PolarController(limits=LIMITS).desired([0, 0, 0.3], [1.0, 0.4, 0.0])
    b = PolarController(limits=LIMITS).desired([0, 0, 0.3], [1.0, 0.4, 0.0], speed_cap=0.1)
    assert b.command.steering == a.command.steering
    assert b.command.speed == pytest.approx(0.1)


def test_ramp_limits_the_change():
    assert ramp(0.0, 1.0, 0.5, 0.1) == pytest.approx(0.05)
    assert ramp(0.2, -1.0, 0.5, 0.1) == pytest.approx(0.15)
    assert ramp(0.2, 0.21, 0.5, 0.1) == pytest.approx(0.21)


def test_min_speed_lifts_small_speeds_over_the_dead_band():
    lim = CarLimits(min_speed=0.08)
    ctrl = PolarController(limits=lim)
    out = ctrl.desired([0.0, 0.0, 0.0], [0.03, 0.0, 0.0])
    assert out.command.speed == pytest.approx(0.08)


def test_drive_command_refuses_non_finite_values():
    with pytest.raises(ValueError, match="finite"):
        DriveCommand(math.nan, 0.0)
    assert DriveCommand.stop(0.2) == DriveCommand(0.0, 0.2)
