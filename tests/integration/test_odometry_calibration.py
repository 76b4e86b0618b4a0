"""The filter's odometry calibration on the simulated car, whose speed scale (+3 %) and steering
offset (0.01 rad) are wrong on purpose (hardware/sim/config.py): driven through the robot core
with the direct range-bearing sensor (no rendering), the estimates end within 3 sigma of the
truth, with sigmas below the priors and shrinking as it drives."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hardware.sim.car import make_sim_car
from hardware.sim.config import SimConfig
from hardware.sim.direct_sensor import DirectSensor
from hardware.sim.world import default_world
from server.core import StartCircle, StartRoute, Stop
from server.state import GoalPose
from slam.calibration import BICYCLE, OdometryParameter, prior
from tests.integration.test_core_run import HandShell, _core

CIRCLE_STEPS = 240  # 2 simulated minutes
ROUTE = (GoalPose(0.0, 0.75), GoalPose(-0.9, -0.4, 0.0), GoalPose(0.8, -0.5))
TRUTH = {
    OdometryParameter.SPEED_SCALE: 1.0 + SimConfig().speed_scale_error,
    OdometryParameter.YAW_RATE_SCALE: 1.0,  # the sim's wheelbase is the filter's
    OdometryParameter.STEERING_OFFSET: SimConfig().steering_offset,
}


def _sigmas(shell: HandShell) -> np.ndarray:
    cal = shell.core.ekf.calibration
    assert cal is not None and cal.parameters == BICYCLE
    return cal.std


def _drive(config: SimConfig, route: bool) -> tuple[HandShell, list[np.ndarray]]:
    """The circle, then (with ``route``) three goals; the calibration sigmas along the way."""
    world = default_world()
    car = make_sim_car(world, config, realtime=False, seed=11)
    core = _core(world, car)
    shell = HandShell(world, car, core, DirectSensor(world, car, seed=12))
    sigmas = [_sigmas(shell)]
    core.apply(StartCircle())
    for step in range(CIRCLE_STEPS):
        shell.step()
        if step % 40 == 39:
            sigmas.append(_sigmas(shell))
    core.apply(Stop("circle done"))
    for goal in ROUTE if route else ():
        pose, view = core.plan_view()
        legs = tuple(core.navigator.plan_route(pose, [goal], "visibility", view))
        core.apply(StartRoute((goal,), "visibility", legs))
        st = shell.step()
        for _ in range(240):
            if st.mode == "idle":
                break
            st = shell.step()
        sigmas.append(_sigmas(shell))
    return shell, sigmas


@pytest.fixture(scope="module")
def circle() -> tuple[HandShell, list[np.ndarray]]:
    """The default simulated car (lag, slew, noise, the wrong speed and steering) on its circle."""
    return _drive(SimConfig(render_frames=False), route=False)


@pytest.fixture(scope="module")
def route() -> tuple[HandShell, list[np.ndarray]]:
    """Circle and route, other steering angles than the circle's (so speed scale, yaw-rate scale
    and offset come apart), on the car whose actuators follow the command at once as the core's
    motion model assumes (no speed lag, no servo slew): the unmodelled lag of the default car
    while a route changes the command every step reads as a yaw-rate scale of 0.94 +- 0.016."""
    cfg = SimConfig(render_frames=False, steering_rate=math.inf, speed_time_constant=0.0)
    assert (cfg.speed_scale_error, cfg.steering_offset) == (0.03, 0.01)  # wrong on purpose
    return _drive(cfg, route=True)


def _within_3_sigma(shell: HandShell, parameters: tuple[OdometryParameter, ...]) -> None:
    cal = shell.core.ekf.calibration
    assert cal is not None
    for p in parameters:
        value, sigma = cal.value(p)
        assert abs(value - TRUTH[p]) <= 3.0 * sigma, (p, value, sigma, TRUTH[p])


def test_on_the_circle_speed_scale_and_steering_offset_converge(circle) -> None:
    """A circle holds one steering angle: it shows the speed scale and the turn per metre,
    whose prior uncertainty is mostly the offset's, so those two are found, the gain barely."""
    shell, sigmas = circle
    _within_3_sigma(shell, BICYCLE)
    s = np.array(sigmas)
    np.testing.assert_array_equal(s[0], prior(BICYCLE).std)
    assert np.all(np.diff(s, axis=0) <= 1e-12), s  # never grow (constant states)
    assert s[-1][0] < 0.4 * s[0][0] and s[-1][2] < 0.4 * s[0][2], s[-1]


def test_on_a_route_all_three_converge_with_shrinking_sigmas(route) -> None:
    shell, sigmas = route
    _within_3_sigma(shell, BICYCLE)
    s = np.array(sigmas)
    assert np.all(np.diff(s, axis=0) <= 1e-12), s
    assert np.all(s[-1] < 0.5 * s[0]), s[-1]
    cal = shell.core.ekf.calibration
    assert cal is not None  # and nearer the truth than the uncalibrated guess is
    speed = cal.value(OdometryParameter.SPEED_SCALE)[0]
    assert abs(speed - TRUTH[OdometryParameter.SPEED_SCALE]) < 0.015
    offset = cal.value(OdometryParameter.STEERING_OFFSET)[0]
    assert abs(offset - TRUTH[OdometryParameter.STEERING_OFFSET]) < 0.005


def test_the_published_state_carries_the_calibration(circle) -> None:
    shell, _ = circle
    st = shell.core.state(shell.car.clock.now(), (0.0, 0.0))
    cal = shell.core.ekf.calibration
    assert st.odometry is not None and cal is not None
    assert set(st.odometry) == {p.value for p in BICYCLE}
    value, sigma = cal.value(OdometryParameter.STEERING_OFFSET)
    assert st.odometry["steering_offset"] == {"value": value, "sigma": sigma}
