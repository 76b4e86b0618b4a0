"""The navigator's own rules on top of the planners: a start inside a grown obstacle backs out;
a path blocked by the updated map is replanned."""

from __future__ import annotations

import numpy as np

from hardware.sim.world import default_world
from navigation.command import DriveCommand
from navigation.controller import CarLimits
from navigation.follower import FollowerConfig, PathFollower
from navigation.guard import CarBody, GuardAction
from navigation.world import Disc, ObstacleConfig, PlanningWorld
from server.config import NavigationSection
from server.navigator import MapView, Navigator, escape_point, follower_config, plan_from
from server.state import GoalPose
from slam.motion import BicycleModel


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
            assert "x -2.85 to 2.85 m, y -2.85 to 2.85 m" in str(exc) and "Pick a goal" in str(exc)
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


def _drive_until_ended(
    nav: Navigator, pose: np.ndarray, cov: np.ndarray, m: MapView, steps: int
) -> list[str | None]:
    """Step the navigator and its guard with the car held where it is (the guard stops it);
    the notes it showed, step by step."""
    notes = []
    for k in range(steps):
        cmd = nav.step(pose, 0.5 * k, m)
        nav.guard(pose, cov, m, cmd)
        notes.append(nav.note)
        if nav.mode == "idle":
            break
    return notes


def test_a_goal_the_guard_keeps_stopping_gets_new_paths_then_ends_saying_why() -> None:
    from server.goal_reasons import wording_problems
    from server.navigator import GUARD_STOPS_TO_REPLAN, MAX_REPLANS

    nav = _navigator()
    empty = MapView(np.zeros((0, 2)), np.zeros((0, 2, 2)))
    pose = np.array([-2.0, 0.0, np.pi])  # facing the wall, the goal between it and the car
    cov = np.diag([0.25, 0.25, 1e-4])  # 0.5 m sigma: the guard keeps 1 m more from the wall
    goals = [GoalPose(-2.6, 0.0)]
    nav.start_route(goals, "voronoi", nav.plan_route(pose, goals, "voronoi", empty)[0])
    assert nav.route_message() == "Driving to the goal"
    notes = _drive_until_ended(nav, pose, cov, empty, 60)
    assert f"new path 1 of {MAX_REPLANS}: the way was blocked" in notes
    assert f"new path {MAX_REPLANS} of {MAX_REPLANS}: the way was blocked" in notes
    # each new path after the guard's stops, and the end after the last: bounded
    assert len(notes) <= GUARD_STOPS_TO_REPLAN * (MAX_REPLANS + 1) + 1
    assert nav.mode == "idle" and nav.path is None and nav.route is not None
    reason = nav.route.reason or ""
    assert nav.route.state == "failed" and reason.startswith("The goal not reached: the way")
    assert "the arena wall" in reason and wording_problems(reason) == [], reason
    assert nav.route_message() == reason  # the Drive card says how it ended, not "driving"


def test_a_turn_that_does_not_fit_gets_a_new_path_and_other_ends_say_what_to_do() -> None:
    from server.goal_reasons import wording_problems

    nav = _navigator()
    empty = MapView(np.zeros((0, 2)), np.zeros((0, 2, 2)))
    pose = np.array([0.0, 0.0, 0.0])
    goals = [GoalPose(1.0, 0.0), GoalPose(1.0, 1.0, 0.0)]
    nav.start_route(goals, "visibility", nav.plan_route(pose, goals, "visibility", empty)[0])
    first = nav.path
    nav.follower.cancel("blocked: the path ahead turns tighter than the car can")
    cmd = nav.step(pose, 0.0, empty)
    assert nav.mode == "goal" and nav.path is not first and cmd.speed > 0.0  # a new path
    assert nav.route_message() == "Driving to goal 1 of 2 (new path 1 of 3: the way was blocked)"
    nav.follower.cancel("timeout: goal not reached in 60 s (0.30 m and 20 deg off)")
    nav.step(pose, 0.5, empty)  # no new path cures a timeout: the route ends
    assert nav.route is not None and nav.route.state == "failed"
    reason = nav.route.reason or ""
    assert reason.startswith("Goal 1 of 2 not reached in time (1.00 m off)"), reason
    assert wording_problems(reason) == []


def test_a_goal_near_a_stand_is_refused_naming_it_and_what_to_do() -> None:
    from navigation.path import NoPathError
    from server.goal_reasons import wording_problems

    nav = _navigator()
    stand = MapView(np.array([[0.0, 0.8]]), np.array([np.eye(2) * 1e-4]), (3,))
    goals = [GoalPose(1.0, 0.0), GoalPose(0.0, 0.75)]
    try:
        nav.plan_route(np.zeros(3), goals, "visibility", stand)
    except NoPathError as exc:
        text = str(exc)
        assert exc.reason == "goal_in_obstacle"
        assert text.startswith("Goal 2 of 2 is too close to landmark 3's stand"), text
        assert "Pick a goal at least" in text and wording_problems(text) == []
    else:
        raise AssertionError("a goal on a stand was accepted")


def test_a_circle_the_map_closes_in_on_ends_with_a_sentence_for_the_dashboard() -> None:
    from server.goal_reasons import wording_problems

    nav = _navigator()
    empty = MapView(np.zeros((0, 2)), np.zeros((0, 2, 2)))
    pose, cov = np.zeros(3), np.eye(3) * 1e-6
    nav.start_circle(pose, cov, empty)
    ring = MapView(
        np.array([[0.27, 0.0], [0.0, 0.55], [0.0, -0.55], [-0.55, 0.0]]),
        np.tile(np.eye(2) * 1e-4, (4, 1, 1)),
        (1, 2, 3, 4),
    )
    v = nav.guard(pose, cov, ring, nav.step(pose, 0.0, ring))
    assert v.action.value == "stopped" and nav.mode == "idle"
    text = nav.circle_end or ""
    assert text.startswith("The circle ended: landmark 1's stand is in the way"), text
    assert wording_problems(text) == []


def test_a_goal_without_a_heading_is_reached_at_its_position_whatever_the_heading() -> None:
    """The dashboard's goal without a heading asks for a position: the car there, facing
    across the path's end direction, has reached it (no manoeuvre for a heading nobody asked
    for); the same goal with the path's heading asked for is not reached yet."""
    empty = MapView(np.zeros((0, 2)), np.zeros((0, 2, 2)))
    start = np.array([-1.0, 0.0, 0.0])
    at_goal = np.array([0.01, 0.005, 1.2])  # within 0.03 m, 69 deg off the path's direction
    for heading, reached in ((None, True), (0.0, False)):
        nav = _navigator()
        goals = [GoalPose(0.0, 0.0, heading)]
        nav.start_route(goals, "visibility", nav.plan_route(start, goals, "visibility", empty)[0])
        cmd = nav.step(at_goal, 0.0, empty)
        assert nav.route is not None
        assert (nav.route.state == "reached") is reached, (heading, nav.route)
        assert (cmd.speed == 0.0) is reached


def test_a_turn_the_guard_stops_at_a_wall_is_chosen_again_not_replanned() -> None:
    """The live miss of goal (0.44, -0.28): the car left facing the arena wall turns onto the
    path forward first - clear of the planner's disc, but the guard (the body grown by the
    pose's uncertainty, a longer look ahead) stops it. The follower chooses the turn again
    with the guard's spare (backing off the wall first) instead of the leg taking new paths
    that choose the same turn; the goal is reached, the guard stopping the car once."""
    world, cfg = default_world(), NavigationSection()
    limits = CarLimits(wheelbase=0.14, max_steering=0.6, max_speed=0.3)
    nav = Navigator(
        bounds=world.bounds,
        obstacles=ObstacleConfig(world.stand_radius, 0.15 + 0.07, cfg.margin, cfg.k_sigma),
        follower=PathFollower(limits, follower_config(0.5, cfg.cruise_speed, cfg.margin)),
        circle=DriveCommand(cfg.circle_speed, cfg.circle_steering),
        body=CarBody(0.15, 0.07, limits.wheelbase, limits.max_steering),
    )
    centres = np.array([lm.xy for lm in world.landmarks])
    m = MapView(centres, np.tile(np.eye(2) * 1e-5, (len(centres), 1, 1)))
    pose_cov = np.diag([0.02**2, 0.02**2, 0.02**2])
    pose, model = np.array([-0.34, -1.14, np.radians(-86.0)]), BicycleModel(limits.wheelbase)
    goals = [GoalPose(0.44, -0.28)]
    nav.start_route(goals, "voronoi", nav.plan_route(pose, goals, "voronoi", m)[0])
    stops, notes = 0, set()
    for k in range(120):
        verdict = nav.guard(pose, pose_cov, m, nav.step(pose, 0.5 * k, m))
        stops += verdict.action is GuardAction.STOPPED
        notes.add(nav.note)
        pose = model.move(pose, (verdict.command.speed, verdict.command.steering), 0.5)
        assert nav.route is not None
        if nav.route.state != "driving":
            break
    route = nav.route
    assert route is not None and route.state == "reached", route
    assert stops == 1 and not any(n and "new path" in n for n in notes), (stops, notes)
