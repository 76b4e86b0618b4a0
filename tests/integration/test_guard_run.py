"""The collision guard in whole runs: the simulated car (hardware.sim physics with its lag and
noise, collisions on; the direct range-bearing sensor) driven by hand through the robot core.
Started where the issue's car hit landmark 8's stand (a circle after a stop near (1.15, 0.21)),
with the map still empty, the circle mode and the guard keep the true body off every stand and
wall while the map forms."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from hardware.interfaces import Car
from hardware.sim.car import make_sim_car
from hardware.sim.config import SimConfig
from hardware.sim.direct_sensor import DirectSensor
from hardware.sim.world import default_world
from navigation.command import DriveCommand
from navigation.controller import CarLimits
from navigation.follower import FollowerConfig, PathFollower
from navigation.guard import CarBody
from navigation.world import ObstacleConfig
from server.config import NavigationSection
from server.core import CircleRefusedError, CoreSettings, RobotCore, StartCircle, StepInputs
from server.navigator import Navigator
from server.perception import Perceived
from tests.simparts import sim_clock, sim_truth

PERIOD = 0.5
STEPS = 120  # a simulated minute


def _run(heading_deg: float, seed: int) -> tuple[list[str], str | None, Car]:
    start = (1.15, 0.21, math.radians(heading_deg))
    world = dataclasses.replace(default_world(), start=start)
    car = make_sim_car(world, SimConfig(render_frames=False), realtime=False, seed=seed)
    g, nav = car.geometry, NavigationSection()
    limits = CarLimits.from_geometry(g)
    navigator = Navigator(
        bounds=world.bounds,
        obstacles=ObstacleConfig(
            stand_radius=world.stand_radius,
            car_radius=g.radius + g.wheelbase / 2,
            margin=nav.margin,
            k_sigma=nav.k_sigma,
        ),
        follower=PathFollower(limits, FollowerConfig(control_period=PERIOD)),
        circle=DriveCommand(nav.circle_speed, nav.circle_steering),
        body=CarBody(g.radius, g.wheelbase / 2, limits.wheelbase, limits.max_steering),
    )
    pose = tuple(float(v) for v in sim_truth(car).true_pose())
    core = RobotCore(navigator, CoreSettings(period_s=PERIOD), g.wheelbase, pose, car.clock.now())
    sensor = DirectSensor(world, car, seed=seed + 1)
    try:
        core.apply(StartCircle())
    except CircleRefusedError as exc:
        return [str(exc)], None, car
    controls = [(car.clock.now(), (0.0, 0.0))]
    reasons: list[str] = []
    for _ in range(STEPS):
        sim_clock(car).advance(PERIOD)
        now = car.clock.now()
        result = core.step(
            StepInputs(Perceived(sensor.observe(now), newest_stamp=now), controls), now
        )
        guard = result.state.health["guard"]
        assert isinstance(guard, dict)
        if guard["reason"]:
            reasons.append(str(guard["reason"]))
        if result.fault is not None or sim_truth(car).contact is not None:
            return reasons, result.fault or str(sim_truth(car).contact), car
        cmd = result.command
        applied = car.drive.apply(cmd.speed, cmd.steering)
        controls = [controls[-1], (now, (applied.speed, applied.steering))]
    return reasons, None, car


@pytest.mark.parametrize("heading_deg", [120.0, 90.0, 150.0])
def test_a_circle_from_the_issues_stop_never_touches_a_stand(heading_deg: float) -> None:
    reasons, failure, car = _run(heading_deg, seed=5)
    assert failure is None, (failure, reasons[-3:])
    assert sim_truth(car).contact is None
    for r in reasons:  # written for the dashboard: what and where, and what to do on a stop
        assert r.startswith(("slowed: ", "steered away from ", "stopped: ", "a new circle")), r
        assert "stand" in r or "wall" in r, r
    assert np.all(np.isfinite(sim_truth(car).true_pose()))
