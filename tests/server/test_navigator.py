"""The navigator's own rules on top of the planners: a start inside a grown obstacle backs out;
a path blocked by the updated map is replanned."""

from __future__ import annotations

import numpy as np

from navigation.command import DriveCommand
from navigation.controller import CarLimits
from navigation.follower import FollowerConfig, PathFollower
from navigation.world import Disc, ObstacleConfig, PlanningWorld
from server.navigator import MapView, Navigator, escape_point, plan_from
from server.state import GoalPose


def test_a_start_inside_a_grown_obstacle_backs_straight_out() -> None:
    world = PlanningWorld((-3.0, -3.0, 3.0, 3.0), [Disc(np.array([0.0, 0.0]), 0.5)])
    out = escape_point(world, np.array([0.1, 0.05]))
    assert out is not None and np.hypot(*out) > 0.5
    assert np.isclose(np.arctan2(out[1], out[0]), np.arctan2(0.05, 0.1))  # straight away
    path = plan_from(world, np.array([0.1, 0.05, 0.0]), np.array([2.0, 0.0]), "visibility", None)
    assert np.allclose(path.xy[0], [0.1, 0.05]) and np.allclose(path.xy[1], out)
    assert np.allclose(path.xy[-1], [2.0, 0.0])
    assert world.path_clearance(path.xy[1:]) >= 0.0


def _navigator() -> Navigator:
    limits = CarLimits()
    return Navigator(
        bounds=(-3.0, -3.0, 3.0, 3.0),
        obstacles=ObstacleConfig(stand_radius=0.1, car_radius=0.15, margin=0.03, k_sigma=2.0),
        follower=PathFollower(limits, FollowerConfig(control_period=0.5)),
        circle=DriveCommand(0.1, 0.2),
    )


def test_a_path_blocked_by_a_new_landmark_is_replanned_around_it() -> None:
    nav = _navigator()
    empty = MapView(np.zeros((0, 2)), np.zeros((0, 2, 2)))
    pose = np.array([-2.0, 0.0, 0.0])
    legs = nav.plan_route(pose, [GoalPose(2.0, 0.0)], "visibility", empty)
    assert len(legs[0].waypoints) == 2  # straight across an empty arena
    nav.start_route([GoalPose(2.0, 0.0)], "visibility", legs[0])
    found = MapView(np.array([[0.0, 0.0]]), np.array([np.eye(2) * 1e-4]))
    cmd = nav.step(pose, 0.0, found)  # a landmark appears on the line
    assert nav.mode == "goal" and nav.path is not None
    assert len(nav.path.waypoints) > 2 and nav.world(found).path_clearance(nav.path.xy) >= 0.0
    assert cmd.speed != 0.0


def test_goal_outside_the_arena_is_refused_with_the_bounds() -> None:
    nav = _navigator()
    empty = MapView(np.zeros((0, 2)), np.zeros((0, 2, 2)))
    # where a goal may lie: the arena less the car's radius (0.15 m) at each wall, the planner's
    assert nav.goal_area == (-2.85, -2.85, 2.85, 2.85) == tuple(nav.world(empty).bounds)
    for x in (5.0, 2.9):  # beyond the wall, and inside it but within the car's radius of it
        try:
            nav.plan_route(np.zeros(3), [GoalPose(x, 0.0)], "voronoi", empty)
        except Exception as exc:  # NoPathError
            assert getattr(exc, "reason", "") == "outside_arena", exc
            assert "x -2.85..2.85, y -2.85..2.85 m" in str(exc) and "pick a goal" in str(exc)
        else:
            raise AssertionError(f"a goal outside the goal area was accepted: x {x}")
    # on the edge of the area is inside it (the form's max is inclusive too)
    legs = nav.plan_route(np.zeros(3), [GoalPose(2.85, 0.0)], "visibility", empty)
    assert np.allclose(legs[0].xy[-1], [2.85, 0.0])


def test_a_circle_is_refused_with_the_reason_when_none_keeps_clear() -> None:
    nav = _navigator()
    ring = MapView(
        np.array([[0.0, 0.55], [0.0, -0.55], [0.55, 0.0], [-0.55, 0.0]]),
        np.tile(np.eye(2) * 1e-4, (4, 1, 1)),
        (1, 2, 3, 4),
    )
    try:
        nav.start_circle(np.zeros(3), np.eye(3) * 1e-6, ring)
    except Exception as exc:  # NoPathError
        assert getattr(exc, "reason", "") == "no_circle" and "open space" in str(exc)
    else:
        raise AssertionError("a circle inside a ring of stands was accepted")
    assert nav.mode == "idle"


def test_the_guard_stops_a_circle_that_a_new_landmark_blocks_and_says_why() -> None:
    nav = _navigator()
    empty = MapView(np.zeros((0, 2)), np.zeros((0, 2, 2)))
    pose = np.array([0.0, 0.0, 0.0])
    chosen = nav.start_circle(pose, np.eye(3) * 1e-6, empty)
    assert chosen == nav.circle  # the configured circle keeps clear of an empty arena
    cmd = nav.step(pose, 0.0, empty)
    clear = nav.guard(pose, np.eye(3) * 1e-6, empty, cmd)
    assert clear.command is cmd and clear.action.value == "clear"
    stand = MapView(np.array([[0.33, 0.0]]), np.array([np.eye(2) * 1e-4]), (8,))
    v = nav.guard(pose, np.eye(3) * 1e-6, stand, nav.step(pose, 0.0, stand))
    assert v.action.value != "clear" and v.reason is not None and "landmark 8's stand" in v.reason


def test_a_path_with_negative_clearance_is_refused_with_what_to_do() -> None:
    from navigation.path import NoPathError
    from navigation.planner import checked, make_path

    world = PlanningWorld((-3.0, -3.0, 3.0, 3.0), [Disc(np.array([0.0, 0.0]), 0.5)])
    through = make_path(world, np.array([[-1.0, 0.3], [1.0, 0.3]]), "visibility")
    assert through.clearance_m < 0.0
    try:
        checked(world, through)
    except NoPathError as exc:
        assert exc.reason == "enters_obstacle" and "try the voronoi planner" in str(exc)
    else:
        raise AssertionError("a path through an obstacle was accepted")
    around = make_path(world, np.array([[-1.0, 0.6], [1.0, 0.6]]), "visibility")
    assert checked(world, around) is around
