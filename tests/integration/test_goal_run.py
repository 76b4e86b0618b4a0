"""Goals in whole runs at the loop's real period and with its delay: the simulated car (its lag,
noise and collisions) driven through the robot core every 0.5 s, each command reaching the motors
a Pi-class step time after the readings it was computed from, the map formed by a lap of the
circle with the direct range-bearing sensor. The issue's goal (0.5, 0.5) - circled for 50 s
without arriving - and its three-goal route are reached with the true pose within the dashboard's
tolerance, nothing is touched, and the Drive card says how the route ended."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hardware.sim.car import make_sim_car
from hardware.sim.config import SimConfig
from hardware.sim.direct_sensor import DirectSensor
from hardware.sim.world import default_world
from navigation.command import DriveCommand
from navigation.controller import CarLimits
from navigation.follower import PathFollower
from navigation.guard import CarBody
from navigation.world import ObstacleConfig
from server.config import NavigationSection
from server.core import CoreSettings, RobotCore, StartCircle, StartRoute, StepInputs, Stop
from server.navigator import Navigator, follower_config
from server.perception import Perceived
from server.state import GoalPose
from slam.geometry import wrap_angle
from tests.simparts import sim_clock, sim_truth

PERIOD = 0.5
DELAY = 0.2  # s from the readings to the motors: a loaded Pi-class step
MAP_STEPS = 160  # 80 s: two laps of the circle (the map the live benchmark drives on is settled)
TOL_M, TOL_DEG = 0.05, 10.0  # what the dashboard promises, against the true pose


class Run:
    """The core and the simulated car, stepped as the loop steps them."""

    def __init__(self, seed: int) -> None:
        world = default_world()
        self.car = make_sim_car(world, SimConfig(render_frames=False), realtime=False, seed=seed)
        g, nav = self.car.geometry, NavigationSection()
        limits = CarLimits.from_geometry(g)
        navigator = Navigator(
            bounds=world.bounds,
            obstacles=ObstacleConfig(
                stand_radius=world.stand_radius,
                car_radius=g.radius + g.wheelbase / 2,
                margin=nav.margin,
                k_sigma=nav.k_sigma,
            ),
            follower=PathFollower(limits, follower_config(PERIOD, nav.cruise_speed, nav.margin)),
            circle=DriveCommand(nav.circle_speed, nav.circle_steering),
            body=CarBody(g.radius, g.wheelbase / 2, limits.wheelbase, limits.max_steering),
        )
        pose = tuple(float(v) for v in sim_truth(self.car).true_pose())
        self.core = RobotCore(
            navigator, CoreSettings(period_s=PERIOD), g.wheelbase, pose, self.car.clock.now()
        )
        self.sensor = DirectSensor(world, self.car, seed=seed + 1)
        self.controls = [(self.car.clock.now(), (0.0, 0.0))]
        self.message: str | None = None

    def step(self) -> None:
        clock = sim_clock(self.car)
        clock.advance(PERIOD - DELAY)
        now = clock.now()
        perceived = Perceived(self.sensor.observe(now), newest_stamp=now)
        inputs = StepInputs(perceived, self.controls, actuation_delay_s=DELAY)
        result = self.core.step(inputs, now)
        assert result.fault is None, result.fault
        assert sim_truth(self.car).contact is None, sim_truth(self.car).contact
        clock.advance(DELAY)  # the command reaches the motors a step's time later
        cmd = result.command
        applied = self.car.drive.apply(cmd.speed, cmd.steering)
        self.controls = [self.controls[-1], (clock.now(), (applied.speed, applied.steering))]
        self.message = result.state.message

    def drive_route(self, goals: tuple[GoalPose, ...], planner: str, steps: int) -> list[str]:
        """Drive a route to its end; the true pose's errors (m, deg) at each goal reached."""
        core = self.core
        pose, view = core.plan_view()
        core.apply(
            StartRoute(goals, planner, tuple(core.navigator.plan_route(pose, goals, planner, view)))
        )
        errors: list[str] = []
        leg = 0
        for _ in range(steps):
            self.step()
            route = core.navigator.route
            assert route is not None
            if route.leg != leg or route.state == "reached":
                errors.append(self._error(goals[leg]))
                leg = route.leg
            if route.state != "driving":
                break
        assert core.navigator.route is not None
        assert core.navigator.route.state == "reached", core.navigator.route.reason
        return errors

    def _error(self, g: GoalPose) -> str:
        x, y, th = sim_truth(self.car).true_pose()
        d = math.hypot(x - g.x, y - g.y)
        h = 0.0 if g.heading is None else abs(math.degrees(wrap_angle(th - g.heading)))
        est = self.core.ekf.pose
        print(g, "true", d, h, "est-true", np.hypot(*(est[:2] - [x, y])))
        assert d <= TOL_M and h <= TOL_DEG, (g, d, h)
        return f"{d:.3f} m {h:.1f} deg"


@pytest.fixture(scope="module")
def mapped() -> Run:
    run = Run(seed=3)
    run.core.apply(StartCircle())
    for _ in range(MAP_STEPS):
        run.step()
    run.core.apply(Stop("mapped"))
    run.step()
    assert len(run.core.ekf.snapshot().landmark_ids) == 8
    return run


def test_the_issues_goal_is_reached_instead_of_circled(mapped: Run) -> None:
    mapped.drive_route((GoalPose(0.5, 0.5),), "voronoi", 160)
    assert mapped.message == "Goal reached."


@pytest.mark.parametrize("planner", ["voronoi", "visibility"])
def test_the_issues_route_is_reached_and_the_card_says_so(mapped: Run, planner: str) -> None:
    goals = (GoalPose(0.0, 0.5), GoalPose(-0.5, 0.0, math.pi / 2), GoalPose(0.0, -0.5))
    errors = mapped.drive_route(goals, planner, 400)
    assert len(errors) == 3
    assert mapped.message == "All 3 goals reached."
    assert np.all(np.isfinite(sim_truth(mapped.car).true_pose()))
