"""Whole runs through the robot core without threads: the simulated car (hardware.sim, the direct
range-bearing sensor from the true poses) is stepped by hand, the core's commands drive it, and
the core maps the default world, then drives a route; its filter records, written as the log's
JSON and read back, replay to bitwise the same estimates."""

from __future__ import annotations

import json
from typing import Protocol

import numpy as np
import pytest

from hardware.interfaces import Car
from hardware.sim.car import make_sim_car
from hardware.sim.config import SimConfig
from hardware.sim.direct_sensor import DirectSensor
from hardware.sim.world import World, default_world
from navigation.command import DriveCommand
from navigation.controller import CarLimits
from navigation.follower import FollowerConfig, PathFollower
from navigation.world import ObstacleConfig
from server.config import NavigationSection
from server.core import CoreSettings, RobotCore, StartCircle, StartRoute, StepInputs, Stop
from server.navigator import Navigator
from server.perception import Perceived
from server.records import StepRecord
from server.replay import replay_records
from server.state import GoalPose, LoopState
from slam.geometry import wrap_angle
from tests.simparts import sim_clock, sim_truth
from vision.observation import Observation

PERIOD = 0.5
CIRCLE_STEPS = 360  # 3 simulated minutes


class Sensor(Protocol):
    """What the shell reads: the readings at clock time ``t`` (the direct sensor, or a fake)."""

    def observe(self, t: float) -> list[Observation]: ...


class HandShell:
    """The least a shell does, by hand: advance the clock, read the sensor, step the core, apply
    its command, keep the control history and the step records."""

    def __init__(self, world: World, car: Car, core: RobotCore, sensor: Sensor) -> None:
        self.world, self.car, self.core, self.sensor = world, car, core, sensor
        self.controls: list[tuple[float, tuple[float, float]]] = [(car.clock.now(), (0.0, 0.0))]
        self.log: list[StepRecord] = []

    def step(self) -> LoopState:
        sim_clock(self.car).advance(PERIOD)
        now = self.car.clock.now()
        obs = self.sensor.observe(now)
        index = self.core.steps
        result = self.core.step(StepInputs(Perceived(obs, newest_stamp=now), self.controls), now)
        assert result.fault is None, result.fault
        cmd = result.command
        applied = self.car.drive.apply(cmd.speed, cmd.steering)
        # the control in force since the last step, and the one applied now
        self.controls = [self.controls[-1], (now, (applied.speed, applied.steering))]
        record = StepRecord.of(index, now, result.records, result.state)
        self.log.append(StepRecord.from_json(json.loads(json.dumps(record.to_json()))))
        return result.state


def _core(world: World, car: Car, calibrate_odometry: bool = True) -> RobotCore:
    nav = NavigationSection()
    g = car.geometry
    navigator = Navigator(
        bounds=world.bounds,
        obstacles=ObstacleConfig(
            stand_radius=world.stand_radius,
            car_radius=g.radius + g.wheelbase / 2,
            margin=nav.margin,
            k_sigma=nav.k_sigma,
        ),
        follower=PathFollower(
            CarLimits.from_geometry(g),
            FollowerConfig(control_period=PERIOD, cruise_speed=min(nav.cruise_speed, g.max_speed)),
        ),
        circle=DriveCommand(nav.circle_speed, nav.circle_steering),
        polygons=list(world.obstacles),
    )
    pose = tuple(float(v) for v in sim_truth(car).true_pose())  # the map frame = the world's
    settings = CoreSettings(period_s=PERIOD, calibrate_odometry=calibrate_odometry)
    return RobotCore(navigator, settings, g.wheelbase, pose, car.clock.now())


@pytest.fixture(scope="module")
def run() -> tuple[HandShell, LoopState, np.ndarray]:
    world = default_world()
    car = make_sim_car(world, SimConfig(render_frames=False), realtime=False, seed=3)
    # without odometry calibration: with it the car reaches the first goal 2.5 cm nearer its
    # true pose (5 cm without), and from there the follower's path to the second goal runs
    # into landmark 3's stand, where the guard holds it (goal-mode replanning: issue 12)
    core = _core(world, car, calibrate_odometry=False)
    shell = HandShell(world, car, core, DirectSensor(world, car, seed=4))
    initial = core.ekf.pose.copy()
    core.apply(StartCircle())
    st = core.state(car.clock.now(), (0.0, 0.0))
    for _ in range(CIRCLE_STEPS):
        st = shell.step()
    return shell, st, initial


def test_the_core_maps_every_landmark_of_the_world(run) -> None:
    shell, st, _ = run
    truth = shell.car.truth.true_landmarks()
    assert sorted(lm.landmark_id for lm in st.landmarks) == sorted(truth)
    err = np.array([lm.mean - truth[lm.landmark_id] for lm in st.landmarks])
    rmse = float(np.sqrt(np.mean(np.sum(err**2, axis=1))))
    assert rmse < 0.10, f"landmark RMSE {rmse:.3f} m"
    pose_err = sim_truth(shell.car).true_pose() - st.pose
    pose_err[2] = wrap_angle(pose_err[2])
    assert float(pose_err @ np.linalg.solve(st.pose_cov, pose_err)) < 16.3  # chi2(3) 99.9 %
    assert st.health["observations_new"] == len(truth)
    assert st.trail.shape == (CIRCLE_STEPS, 3)


def test_then_a_route_is_reached_and_a_stop_mid_route_cancels_the_next(run) -> None:
    shell, _, _ = run
    core, car = shell.core, shell.car
    core.apply(Stop("mapping done"))
    goal = GoalPose(0.0, 0.75)
    pose, view = core.plan_view()
    legs = tuple(core.navigator.plan_route(pose, [goal], "voronoi", view))
    core.apply(StartRoute((goal,), "voronoi", legs))
    st = shell.step()
    for _ in range(240):
        if st.mode == "idle":
            break
        st = shell.step()
    assert st.route is not None and st.route.state == "reached", st.route
    true = sim_truth(car).true_pose()
    assert np.hypot(true[0] - goal.x, true[1] - goal.y) < 0.12
    assert sim_truth(car).contact is None and st.command == (0.0, 0.0)

    back = GoalPose(-0.9, -0.4, 0.0)
    pose, view = core.plan_view()
    legs = tuple(core.navigator.plan_route(pose, [back], "visibility", view))
    core.apply(StartRoute((back,), "visibility", legs))
    for _ in range(4):
        st = shell.step()
    assert st.mode == "goal" and st.command[0] != 0.0
    core.apply(Stop("pressed mid-route"))
    st = shell.step()
    assert st.mode == "idle" and st.command == (0.0, 0.0)
    assert st.route is not None and st.route.state == "cancelled"


def test_the_records_replay_to_bitwise_the_same_estimates(run) -> None:
    shell, _, initial = run
    core = shell.core
    _, max_pose, max_lm = replay_records(core.start, initial, shell.log)
    assert len(shell.log) >= CIRCLE_STEPS
    assert max_pose == 0.0 and max_lm == 0.0
    ekf, _, _ = replay_records(core.start, initial, shell.log)
    assert np.array_equal(ekf.mean, core.ekf.mean) and np.array_equal(ekf.cov, core.ekf.cov)


def test_the_lap_chart_marks_each_turn_of_the_heading_and_the_ellipses_shrink(run) -> None:
    shell, st, _ = run
    chart = st.laps
    headings = np.unwrap(shell.core.trail()[:CIRCLE_STEPS, 2])  # (a route test drove on)
    turned = abs(headings[-1] - headings[0]) / (2 * np.pi)
    # the trail and the chart both start with the pose after the first step
    assert chart.laps == pytest.approx(turned, abs=1e-9)
    assert [m.lap for m in chart.marks] == list(range(1, int(chart.laps) + 1))
    assert len(chart.marks) >= 4
    steps = [m.step for m in chart.marks]
    assert steps == sorted(steps) and all(m.landmarks == 8 for m in chart.marks[1:])
    sizes = [m.semi_major_mean_m for m in chart.marks]
    assert all(s is not None for s in sizes)
    assert sizes[-1] < sizes[0], sizes
