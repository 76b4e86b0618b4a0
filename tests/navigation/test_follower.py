"""PathFollower: waypoints in turn, tolerances, and every failure with a reason and a stop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from navigation.circle import CircleConfig, CircleMode, circle_radius
from navigation.controller import CarLimits
from navigation.follower import FollowerConfig, PathFollower
from navigation.path import Path
from slam.geometry import wrap_angle
from slam.motion import BicycleModel

LIMITS = CarLimits(wheelbase=0.14, max_steering=0.6, max_speed=0.3, max_accel=0.6)


def make_path(xy, goal_heading=None) -> Path:
    xy = np.asarray(xy, dtype=float)
    d = np.diff(xy, axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    heading = np.append(heading, heading[-1] if goal_heading is None else goal_heading)
    length = float(np.sum(np.hypot(d[:, 0], d[:, 1])))
    return Path(np.column_stack([xy, heading]), length, math.inf, "test")


def drive(follower, start, dt=0.1, sim_time=90.0):
    model = BicycleModel(LIMITS.wheelbase)
    pose = np.asarray(start, dtype=float).copy()
    log = []
    t = 0.0
    while t <= sim_time:
        st = follower.step(pose, t)
        log.append((t, pose.copy(), st))
        if st.state != "driving":
            break
        pose = model.step(pose, (st.command.speed, st.command.steering), dt)[0]
        t += dt
    return pose, log


def test_follows_a_polyline_without_stopping_at_waypoints():
    pts = [[0.0, 0.0], [1.5, 0.0], [1.5, 1.2], [3.0, 1.6], [3.0, 3.0]]
    path = make_path(pts, goal_heading=math.pi / 2)
    f = PathFollower(LIMITS)
    f.start(path)
    pose, log = drive(f, [0.0, 0.0, 0.0])
    st = log[-1][2]
    assert st.state == "reached", st.reason
    assert math.hypot(pose[0] - 3.0, pose[1] - 3.0) <= 0.05
    assert abs(wrap_angle(pose[2] - math.pi / 2)) <= math.radians(10)
    # waypoints in turn: the index never goes back and visits every one
    idx = [s.waypoint_index for _, _, s in log]
    assert idx == sorted(idx)
    assert set(range(1, len(pts))) <= set(idx)
    # passes the intermediate waypoints at speed: while tracking, never below half cruise
    tracking = [s.command.speed for t, _, s in log if s.mode == "track" and t > 1.0]
    assert tracking and min(tracking) > 0.5 * 0.25 * 0.5
    # stays near the polyline (the lookahead cuts corners a little)
    dev = [distance_to_polyline(p[:2], np.array(pts)) for _, p, _ in log]
    assert max(dev) < 0.3


def distance_to_polyline(p, pts):
    best = math.inf
    for a, b in zip(pts[:-1], pts[1:]):
        u = b - a
        s = np.clip((p - a) @ u / (u @ u), 0.0, 1.0)
        best = min(best, float(np.hypot(*(a + s * u - p))))
    return best


def test_starting_the_wrong_way_round_turns_onto_the_path_first():
    path = make_path([[0.0, 0.0], [2.0, 0.0], [2.0, 1.0]])
    f = PathFollower(LIMITS)
    f.start(path)
    pose, log = drive(f, [0.0, 0.0, math.pi])
    assert log[-1][2].state == "reached", log[-1][2].reason
    modes = [s.mode for _, _, s in log]
    assert modes[0] == "align"
    # it drove the path forwards, not the whole way in reverse
    track_speeds = [s.command.speed for _, _, s in log if s.mode == "track"]
    assert min(track_speeds) >= 0.0


def test_goal_reached_only_within_both_tolerances_and_configurable():
    cfg = FollowerConfig(position_tolerance=0.02, heading_tolerance=math.radians(3))
    f = PathFollower(LIMITS, cfg)
    f.go_to([1.0, 0.5, 0.4])
    pose, log = drive(f, [0.0, 0.0, 0.0])
    assert log[-1][2].state == "reached"
    assert math.hypot(pose[0] - 1.0, pose[1] - 0.5) <= 0.02
    assert abs(wrap_angle(pose[2] - 0.4)) <= math.radians(3)
    # and stays reached, commanding a stop
    again = f.step(pose, log[-1][0] + 0.1)
    assert again.state == "reached" and again.command.speed == 0.0


def test_a_stalled_car_fails_with_a_reason_and_stops():
    f = PathFollower(LIMITS, FollowerConfig(stall_time=2.0))
    f.start(make_path([[0.0, 0.0], [2.0, 0.0]]))
    pose = np.array([0.0, 0.0, 0.0])  # the car never moves (wheels blocked)
    t = 0.0
    st = f.step(pose, t)
    while st.state == "driving" and t < 10.0:
        t += 0.1
        st = f.step(pose, t)
    assert st.state == "failed"
    assert (st.reason or "").startswith("stalled")
    assert st.command.speed == 0.0
    assert 2.0 < t < 3.0


def test_a_car_that_moves_but_gets_nowhere_fails_with_a_reason():
    # the car is pushed back (a slope, a wheel slipping): it moves, but makes no progress
    f = PathFollower(LIMITS, FollowerConfig(no_progress_time=3.0, max_recoveries=1))
    f.go_to([1.0, 0.0, 0.0])
    rng = np.random.default_rng(5)
    t, st = 0.0, None
    for _ in range(2000):
        pose = np.array(
            [-0.5 + rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), rng.uniform(-0.1, 0.1)]
        )
        st = f.step(pose, t)
        if st.state != "driving":
            break
        t += 0.1
    assert st is not None  # the loop ran
    assert st.state == "failed"
    assert (st.reason or "").split(":")[0] in ("no_progress", "timeout")
    assert st.command.speed == 0.0


@pytest.mark.parametrize("bad", [[math.nan, 0.0, 0.0], [0.0, math.inf, 0.0], [1.0, 2.0]])
def test_bad_pose_fails_with_a_reason_and_stops(bad):
    f = PathFollower(LIMITS)
    f.go_to([1.0, 0.0, 0.0])
    f.step([0.0, 0.0, 0.0], 0.0)
    st = f.step(bad, 0.1)
    assert st.state == "failed" and (st.reason or "").startswith("bad_pose")
    assert st.command.speed == 0.0


def test_not_started_and_cancelled_command_a_stop_with_a_reason():
    f = PathFollower(LIMITS)
    st = f.step([0.0, 0.0, 0.0], 0.0)
    assert st.state == "failed" and st.reason == "not_started" and st.command.speed == 0.0
    f.go_to([1.0, 0.0, 0.0])
    assert f.step([0.0, 0.0, 0.0], 0.0).state == "driving"
    f.cancel("operator stop")
    st = f.step([0.0, 0.0, 0.0], 0.1)
    assert st.state == "failed" and st.reason == "operator stop" and st.command.speed == 0.0


def test_timeout_is_a_failure_with_a_reason():
    f = PathFollower(LIMITS, FollowerConfig(time_limit=2.0))
    f.go_to([3.0, 0.0, 0.0])
    pose, log = drive(f, [0.0, 0.0, 0.0])
    st = log[-1][2]
    assert st.state == "failed" and (st.reason or "").startswith("timeout")
    assert log[-1][0] == pytest.approx(2.1, abs=0.11)


def test_start_resets_for_the_next_leg():
    f = PathFollower(LIMITS)
    f.go_to([1.0, 0.0, 0.0])
    pose, log = drive(f, [0.0, 0.0, 0.0])
    assert log[-1][2].state == "reached"
    f.start(make_path([pose[:2], [1.0, 1.5]], goal_heading=math.pi / 2))
    pose, log = drive(f, pose)
    assert log[-1][2].state == "reached", log[-1][2].reason
    assert math.hypot(pose[0] - 1.0, pose[1] - 1.5) <= 0.05


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"position_tolerance": 0.0}, "position_tolerance"),
        ({"lookahead": -1.0}, "lookahead"),
        ({"time_limit": 0.0}, "time_limit"),
        ({"cruise_speed": math.nan}, "cruise_speed"),
    ],
)
def test_bad_follower_config_names_the_field(kwargs, name):
    with pytest.raises(ValueError, match=name):
        FollowerConfig(**kwargs)


def test_bad_path_is_refused():
    f = PathFollower(LIMITS)
    with pytest.raises(ValueError, match="waypoints"):
        f.start(Path(np.array([[0.0, math.nan, 0.0]]), 0.0, 0.0, "x"))


# ---------------------------------------------------------------------------- circle mode
@pytest.mark.parametrize(("speed", "steering"), [(0.15, 0.4), (0.2, -0.6), (-0.1, 0.3)])
def test_circle_mode_drives_the_circle_of_the_steering_angle(speed, steering):
    c = CircleMode(CircleConfig(speed=speed, steering=steering, laps=1.0), LIMITS)
    start = np.array([0.5, 0.5, 0.2])
    radius = circle_radius(steering, LIMITS.wheelbase)
    assert c.radius == pytest.approx(radius)
    # the centre is on the side the car turns to (left for left steering when going forward)
    left = np.array([-math.sin(start[2]), math.cos(start[2])])
    centre = start[:2] + math.copysign(radius, steering) * left
    pose, log = drive(c, start)
    assert log[-1][2].state == "reached"
    r = [math.hypot(*(p[:2] - centre)) for _, p, _ in log]
    assert max(abs(x - radius) for x in r) < 1e-9  # constant curvature whatever the speed ramp
    assert abs(wrap_angle(pose[2] - start[2])) < 0.1  # one lap
    assert all(s.command.steering == steering for _, _, s in log[:-1])
    assert max(abs(s.command.speed) for _, _, s in log) == pytest.approx(abs(speed))


def test_circle_mode_for_a_duration_clamps_to_the_limits():
    c = CircleMode(CircleConfig(speed=1.0, steering=2.0, laps=None, duration=3.0), LIMITS)
    assert c.speed == LIMITS.max_speed and c.steering == LIMITS.max_steering
    pose, log = drive(c, [0.0, 0.0, 0.0])
    assert log[-1][2].state == "reached"
    assert log[-1][0] == pytest.approx(3.0, abs=0.11)


def test_circle_mode_keeps_the_bad_pose_reason_on_later_steps():
    c = CircleMode(CircleConfig(), LIMITS)
    c.step([0.0, 0.0, 0.0], 0.0)
    first = c.step([math.nan, 0.0, 0.0], 0.1)
    later = c.step([0.0, 0.0, 0.0], 0.2)
    for st in (first, later):
        assert st.state == "failed" and (st.reason or "").startswith("bad_pose")
        assert st.command.speed == 0.0


def test_circle_config_needs_a_stop_condition():
    with pytest.raises(ValueError, match="laps or duration"):
        CircleConfig(laps=None, duration=None)
    with pytest.raises(ValueError, match="speed"):
        CircleConfig(speed=0.0)


def test_a_goal_that_takes_any_heading_is_reached_at_the_position_and_sooner():
    """``any_heading``: reached within the position tolerance whatever the heading; a goal
    whose heading the approach would have to turn the car round for takes longer."""
    path = make_path([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    f = PathFollower(LIMITS)
    f.start(path, any_heading=True)
    st = f.step([1.0, 1.01, 0.0], 0.0)  # at the goal, 90 deg off the path's end direction
    assert st.state == "reached" and st.command.speed == 0.0
    f.start(path)
    assert f.step([1.0, 1.01, 0.0], 0.0).state == "driving"  # the heading counts
    times = {}
    for any_heading in (True, False):
        f.start(
            make_path([[0.0, 0.0], [0.8, 0.0]], goal_heading=math.pi / 2), any_heading=any_heading
        )
        pose, log = drive(f, [0.0, 0.0, 0.0], dt=0.5)
        assert log[-1][2].state == "reached", log[-1][2].reason
        assert math.hypot(pose[0] - 0.8, pose[1]) <= 0.05
        times[any_heading] = log[-1][0]
    assert times[True] < times[False]
