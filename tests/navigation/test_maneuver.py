"""Manoeuvres: the k-point turn, the straight move, and the choice between them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from navigation.controller import CarLimits, PolarController
from navigation.maneuver import (
    KPointTurn,
    ManeuverSettings,
    StraightMove,
    choose_maneuver,
    predict_polar,
    simulate,
)
from slam.geometry import wrap_angle
from slam.motion import BicycleModel

LIMITS = CarLimits(wheelbase=0.14, max_steering=0.6, max_speed=0.3, max_accel=0.6)
R_MIN = LIMITS.min_turning_radius


def run(policy, start, dt=0.1, horizon=60.0):
    """(final pose, finished, trajectory, commands) on the bicycle model with the ramp."""
    cmds = []

    def recording(p, speed):
        c = policy(p, speed)
        if c is not None:
            cmds.append(c)
        return c

    final, _, finished, traj, _ = simulate(start, recording, LIMITS, dt=dt, horizon_s=horizon)
    return final, finished, traj, cmds


@pytest.mark.parametrize("turn", [math.pi, -math.pi / 2, 2.5, -0.4])
@pytest.mark.parametrize("first", [1, -1])
def test_k_point_turn_turns_the_car_round_in_a_small_footprint(turn, first):
    start = np.array([1.0, 2.0, 0.3])
    target = float(wrap_angle(start[2] + turn))
    k = KPointTurn(target, LIMITS, speed=0.15, tolerance=math.radians(5), first=first)
    final, finished, traj, cmds = run(k.step, start)
    assert finished
    assert abs(wrap_angle(final[2] - target)) <= math.radians(5)
    # it stays near where it began: a few turning radii, not a loop round the room
    assert np.max(np.hypot(*(traj[:, :2] - start[:2]).T)) < 2.0 * R_MIN
    # moving, the wheels are at full lock, and the lock is opposite in reverse
    moving = [c for c in cmds if c.speed != 0.0]
    assert moving
    for c in moving:
        assert abs(c.steering) == pytest.approx(LIMITS.max_steering)
        assert np.sign(c.speed) * np.sign(c.steering) == np.sign(wrap_angle(target - start[2]))
    assert np.sign(moving[0].speed) == first
    # each arc turns at most max_arc (plus a braking step)
    assert k.arcs >= math.ceil(abs(turn) / k.max_arc) - 1


def test_k_point_turn_already_aligned_does_nothing():
    k = KPointTurn(0.0, LIMITS, tolerance=0.1)
    assert k.step([0.0, 0.0, 0.05], 0.0) is None


def test_k_point_turn_stops_before_changing_direction():
    start = np.array([0.0, 0.0, 0.0])
    k = KPointTurn(math.pi, LIMITS, speed=0.15)
    _, _, _, cmds = run(k.step, start)
    speeds = [c.speed for c in cmds]
    for a, b in zip(speeds, speeds[1:]):
        assert a * b >= 0.0  # never straight from forward to reverse: a zero between


@pytest.mark.parametrize("target", [0.6, -0.6, 0.05])
def test_straight_move_reaches_the_station_with_wheels_centred(target):
    start = np.array([0.2, -0.1, 0.5])
    m = StraightMove(start[:2], 0.5, target, LIMITS, speed=0.2)
    final, finished, traj, cmds = run(m.step, start)
    assert finished
    assert m.along(final) == pytest.approx(target, abs=0.025)
    assert all(c.steering == 0.0 for c in cmds)
    assert abs(wrap_angle(final[2] - 0.5)) < 1e-12


def test_straight_move_does_not_dither_with_a_long_control_period():
    start = np.array([0.0, 0.0, 0.0])
    m = StraightMove(start[:2], 0.0, 0.31, LIMITS, speed=0.3, tolerance=0.001)
    final, finished, _, cmds = run(m.step, start, dt=0.5)
    assert finished
    signs = np.sign([c.speed for c in cmds if c.speed])
    assert np.count_nonzero(signs[1:] != signs[:-1]) <= 2


def test_prediction_matches_the_controller_driving_the_model():
    ctrl = PolarController(limits=LIMITS)
    start, goal = np.array([-1.0, 0.4, 0.2]), np.array([0.0, 0.0, 0.0])
    pred = predict_polar(start, goal, ctrl, position_tol=0.05, heading_tol=0.17)
    assert pred.reached
    model = BicycleModel(LIMITS.wheelbase)
    live = PolarController(limits=LIMITS)
    pose = start.copy()
    for p in pred.trajectory[1:]:
        cmd = live.step(pose, goal, 0.1).command
        pose = model.step(pose, (cmd.speed, cmd.steering), 0.1)[0]
        assert np.allclose(pose, p, atol=1e-9)


def test_choice_is_the_plain_law_when_it_works():
    ctrl = PolarController(limits=LIMITS)
    choice = choose_maneuver(
        [-1.0, 0.1, 0.0],
        [0.0, 0.0, 0.0],
        ctrl,
        ManeuverSettings(),
        position_tol=0.05,
        heading_tol=0.17,
    )
    assert choice.maneuver is not None and choice.maneuver.name == "polar"


def test_choice_for_a_pure_rotation_turns_first():
    ctrl = PolarController(limits=LIMITS)
    choice = choose_maneuver(
        [0.0, 0.0, 2.0],
        [0.0, 0.0, 0.0],
        ctrl,
        ManeuverSettings(),
        position_tol=0.05,
        heading_tol=0.17,
    )
    assert choice.maneuver is not None
    assert choice.maneuver.name.startswith("turn")
    assert ("polar", "misses") in choice.tried


def test_choice_respects_free_space_and_says_why_when_nothing_fits():
    ctrl = PolarController(limits=LIMITS)

    def nothing_free(points):  # walls all round, 1 cm away
        return 0.01 - np.hypot(points[:, 0], points[:, 1])

    choice = choose_maneuver(
        [0.0, 0.0, 2.0],
        [0.0, 0.0, 0.0],
        ctrl,
        ManeuverSettings(),
        position_tol=0.05,
        heading_tol=0.17,
        clearance=nothing_free,
    )
    assert choice.maneuver is None
    outcomes = [outcome for _, outcome in choice.tried]
    assert "collides" in outcomes and set(outcomes) <= {"collides", "misses"}

    # a wall just behind the car: the manoeuvre chosen never goes there
    def no_reverse_room(points):
        return points[:, 0] + 0.25

    start, goal = np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.1, math.pi / 2])
    choice = choose_maneuver(
        start,
        goal,
        ctrl,
        ManeuverSettings(),
        position_tol=0.05,
        heading_tol=0.17,
        clearance=no_reverse_room,
    )
    assert choice.maneuver is not None
    _, _, traj, _ = run(choice.maneuver.step, start)
    assert np.all(traj[:, 0] > -0.25)


@pytest.mark.parametrize("period", [0.1, 0.5])
def test_k_point_turn_lands_within_tolerance_at_the_control_period(period):
    # with a 0.5 s period a full-lock arc at 0.15 m/s turns 21 deg a step: the turn slows down
    # so that it neither overshoots its arcs nor the target
    start = np.array([0.0, 0.0, 0.0])
    k = KPointTurn(2.5, LIMITS, speed=0.15, tolerance=math.radians(6), period=period)
    final, finished, traj, cmds = run(k.step, start, dt=period)
    assert finished
    assert abs(wrap_angle(final[2] - 2.5)) <= math.radians(6)
    assert np.max(np.hypot(*(traj[:, :2] - start[:2]).T)) < 2.0 * R_MIN


def test_path_tracker_drives_to_the_end_of_a_polyline_and_stops_there():
    from navigation.maneuver import PathTracker, Polyline

    line = Polyline([[0.0, 0.0], [1.0, 0.0], [1.5, 0.6]])
    tracker = PathTracker(
        line,
        PolarController(limits=LIMITS),
        lookahead=0.15,
        cruise_speed=0.25,
        end_tolerance=0.03,
    )
    start = np.array([0.0, -0.05, 0.1])
    final, finished, traj, cmds = run(tracker.step, start)
    assert finished
    assert math.hypot(final[0] - 1.5, final[1] - 0.6) <= 0.05
    assert all(c.speed > 0.0 for c in cmds)  # forward all the way
    # the car kept near the polyline
    assert line.project(final, 0.0, 0)[0] == pytest.approx(line.length, abs=0.05)
    assert line.end_direction() == pytest.approx(math.atan2(0.6, 0.5))
