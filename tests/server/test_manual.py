"""Manual drive: the stick's limits, the dead-man rule on a fake clock, the collision guard on a
manual command, the shell driving a command at once and stopping the car between steps, and the
API (token, bad input, fault, the OpenAPI document)."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from navigation.command import DriveCommand
from navigation.guard import GuardAction
from server.config import ConfigError, with_overrides
from server.core import LoopFaultError, ManualDrive, StartRoute, StepInputs
from server.manual import (
    COMMAND_LIFETIME_S,
    DEAD_MAN_STOP,
    SEND_PERIOD_S,
    DeadManTimer,
    ManualCommand,
    ManualLimits,
)
from server.perception import Perceived
from server.service import build_service
from server.state import GoalPose
from tests.server.conftest import no_service, service_config
from tests.server.test_core import make_core, reading, still
from tests.simparts import sim_truth

Harness = Any  # tests/server/conftest.py
FORWARD = DriveCommand(0.2, 0.0)


# -- the rule and the limits ---------------------------------------------------------------------
def test_the_dead_man_lifetime_is_one_constant_within_the_issues_bounds() -> None:
    assert 0.3 <= COMMAND_LIFETIME_S <= 0.5
    assert SEND_PERIOD_S * 3 <= COMMAND_LIFETIME_S  # a held stick survives two lost requests
    c = ManualCommand(FORWARD, 10.0)
    assert c.live(10.0) and c.live(10.0 + COMMAND_LIFETIME_S - 1e-6)
    assert not c.live(10.0 + COMMAND_LIFETIME_S)


def test_a_stick_maps_onto_the_limits_and_is_refused_outside_them() -> None:
    limits = ManualLimits(max_speed=0.2, max_steering=0.5)
    assert limits.command(1.0, -1.0) == DriveCommand(0.2, -0.5)
    assert limits.command(-0.5, 0.25) == DriveCommand(-0.1, 0.125)
    assert limits.command(0.0, 0.0) == DriveCommand(0.0, 0.0)
    for bad in ((1.01, 0.0), (0.0, -2.0), (math.nan, 0.0), (0.0, math.inf)):
        with pytest.raises(ValueError, match=r"within \[-1, 1\]"):
            limits.command(*bad)
    with pytest.raises(ValueError, match="max_speed"):
        ManualLimits(0.0, 0.5)


# -- the core on a fake clock --------------------------------------------------------------------
def _moving(u: DriveCommand, since: float = 0.0) -> StepInputs:
    return StepInputs(Perceived([]), [(since, (u.speed, u.steering))])


def test_a_manual_command_drives_until_it_expires_then_the_car_stops_and_idles() -> None:
    core = make_core()
    core.apply(ManualDrive(FORWARD, 1.0))
    assert core.navigator.mode == "manual" and core.message == "manual drive"
    r = core.step(_moving(FORWARD), 1.0 + COMMAND_LIFETIME_S - 0.01)
    assert r.command == FORWARD and r.state.mode == "manual"
    # on the map, the path is where the command takes the car over its lifetime
    path = r.state.path
    assert path is not None and np.allclose(path[0], r.state.pose)
    assert np.allclose(path[-1], r.state.pose + [FORWARD.speed * COMMAND_LIFETIME_S, 0.0, 0.0])
    r = core.step(_moving(FORWARD), 1.0 + COMMAND_LIFETIME_S)  # no newer command: expired
    assert r.command == DriveCommand(0.0, 0.0) and r.state.mode == "idle"
    assert r.state.message == DEAD_MAN_STOP and "0.4 s" in DEAD_MAN_STOP
    assert r.state.path is None


def test_a_newer_command_replaces_the_old_one_and_lives_from_its_own_time() -> None:
    core = make_core()
    core.apply(ManualDrive(FORWARD, 1.0))
    left = DriveCommand(0.1, 0.3)
    core.apply(ManualDrive(left, 1.3))
    r = core.step(_moving(FORWARD), 1.3 + COMMAND_LIFETIME_S - 0.01)  # the first one is long gone
    assert r.command == left and r.state.mode == "manual"
    assert not core.expire_manual(1.3 + COMMAND_LIFETIME_S - 0.01)
    assert core.expire_manual(1.3 + COMMAND_LIFETIME_S) and core.navigator.mode == "idle"
    assert not core.expire_manual(5.0)  # once: idle already


def test_manual_drive_takes_over_a_route_and_is_refused_in_fault() -> None:
    core = make_core()
    pose, view = core.plan_view()
    goals = (GoalPose(1.0, 0.0),)
    legs = core.navigator.plan_route(pose, goals, "visibility", view)
    core.apply(StartRoute(goals, "visibility", tuple(legs)))
    core.apply(ManualDrive(FORWARD, 0.1))
    route = core.navigator.route
    assert route is not None and route.state == "cancelled"
    assert route.reason == "manual drive took over" and core.navigator.path is None
    core.fault = "drive: I2C error"
    with pytest.raises(LoopFaultError, match="clear the fault"):
        core.apply(ManualDrive(FORWARD, 0.2))


def _stand_ahead(x: float) -> Any:
    """A core with landmark 7 mapped at (x, 0), straight ahead of the car at the origin."""
    core = make_core()
    core.step(still(reading(core, 7, (x, 0.0), 0.0)), 0.0)
    assert list(core.ekf.landmark_ids) == [7]
    return core


def test_the_guard_acts_on_a_manual_command_toward_a_stand() -> None:
    core = _stand_ahead(0.4)
    core.apply(ManualDrive(FORWARD, 0.05))
    r = core.step(_moving(DriveCommand(0.0, 0.0)), 0.1)
    guard = r.state.health["guard"]
    assert guard["action"] != "clear", guard  # full speed would reach the stand's margin
    assert r.command.speed < FORWARD.speed or r.command.steering != 0.0
    assert guard["clearance_m"] is not None and guard["clearance_m"] >= 0.0
    assert "landmark 7's stand" in r.state.message  # the reason is the Drive card's message
    # backing away from it is left alone
    core.apply(ManualDrive(DriveCommand(-0.2, 0.0), 0.15))
    r = core.step(_moving(DriveCommand(0.0, 0.0)), 0.2)
    assert r.command == DriveCommand(-0.2, 0.0) and r.state.health["guard"]["action"] == "clear"


def test_a_command_between_steps_is_guarded_from_the_dead_reckoned_pose() -> None:
    core = _stand_ahead(0.6)
    core.apply(ManualDrive(FORWARD, 1.0))
    # standing at the origin since the last step (t = 0), full speed keeps clear
    still_since = [(0.0, (0.0, 0.0))]
    assert core.manual_verdict(1.0, still_since).action is GuardAction.CLEAR
    # having driven 0.2 m toward it since the last step, the same command does not
    driven = [(0.0, (0.2, 0.0))]
    v = core.manual_verdict(1.0, driven)
    assert v.action is not GuardAction.CLEAR and v.command != FORWARD
    assert core.guard_verdict is v  # published with the next state
    assert core.manual_verdict(1.0 + COMMAND_LIFETIME_S, driven).command.speed == 0.0
    assert core.navigator.mode == "idle"  # expired on the way


# -- the shell: at once, and stopped between steps ----------------------------------------------
def test_the_loop_drives_a_command_at_once_and_the_step_stops_it_once_expired(h: Harness) -> None:
    car = h.svc.car
    v = h.svc.loop.drive(DriveCommand(0.15, 0.1))
    assert v.action is GuardAction.CLEAR
    assert (car.drive.state.speed, car.drive.state.steering) == pytest.approx((0.15, 0.1))
    assert h.get("/api/status").json()["mode"] == "manual"  # republished at once
    state = h.step(dt=0.2)  # within the lifetime: it drives on
    assert state.mode == "manual" and state.command == pytest.approx((0.15, 0.1))
    state = h.step(dt=0.3)  # 0.5 s after the command: expired
    assert state.mode == "idle" and state.command == (0.0, 0.0)
    assert car.drive.state.speed == 0.0 and state.message == DEAD_MAN_STOP


def test_stop_ends_manual_drive_at_once(h: Harness) -> None:
    h.svc.loop.drive(DriveCommand(0.15, 0.0))
    r = h.post("/api/stop", auth=False)
    assert r.status_code == 200
    assert h.svc.car.drive.state.speed == 0.0 and h.get("/api/status").json()["mode"] == "idle"


def test_the_dead_man_timer_fires_once_after_the_last_arm() -> None:
    fired: list[float] = []
    done = threading.Event()

    def expire() -> None:
        fired.append(time.monotonic())
        done.set()

    timer = DeadManTimer(expire, lifetime_s=0.3)
    try:
        t0 = time.monotonic()
        for _ in range(6):  # a held stick: armed every 0.1 s for 0.5 s
            timer.arm()
            last = time.monotonic()
            time.sleep(0.1)
        assert done.wait(5.0)
        assert fired[0] - last >= 0.3 - 1e-3 and fired[0] - t0 >= 0.8 - 1e-3
        time.sleep(0.5)
        assert len(fired) == 1  # once per expiry, not again and again
    finally:
        timer.close()


def test_between_steps_the_dead_man_stops_the_car_on_a_real_time_clock(tmp_path: Path) -> None:
    cfg = with_overrides(service_config(tmp_path), car={"realtime": True})
    svc = build_service(cfg)
    try:
        assert getattr(svc.car.clock, "realtime", False)
        t0 = time.monotonic()
        svc.loop.drive(DriveCommand(0.15, 0.0))
        assert svc.car.drive.state.speed == pytest.approx(0.15)
        while svc.car.drive.state.speed != 0.0 and time.monotonic() < t0 + 5.0:
            time.sleep(0.01)
        # no step ran: the timer stopped the motors, once the lifetime was over
        assert time.monotonic() - t0 >= COMMAND_LIFETIME_S
        assert svc.car.drive.state.speed == 0.0 and svc.loop.navigator.mode == "idle"
        assert svc.loop.message == DEAD_MAN_STOP and svc.loop.core.steps == 0
    finally:
        svc.loop.shutdown()
        svc.car.close()


# -- the API -------------------------------------------------------------------------------------
def test_drive_needs_the_token_and_answers_what_the_motors_got(h: Harness) -> None:
    r = h.post("/api/drive", auth=False, json={"throttle": 1.0, "steering": 0.0})
    assert r.status_code == 401 and "token" in r.json()["detail"]
    assert h.get("/api/status").json()["mode"] == "idle"
    r = h.post("/api/drive", json={"throttle": 1.0, "steering": -1.0})
    assert r.status_code == 200, r.text
    d = r.json()
    limits = h.svc.manual
    assert d["speed"] == pytest.approx(limits.max_speed) and d["guard"] == "clear"
    assert d["steering"] == pytest.approx(-limits.max_steering) and d["reason"] is None
    assert d["lifetime_s"] == COMMAND_LIFETIME_S
    assert h.svc.car.drive.state.speed == pytest.approx(limits.max_speed)
    cfg = h.get("/api/config").json()["manual"]
    assert cfg == {
        "max_speed": limits.max_speed,
        "max_steering": limits.max_steering,
        "lifetime_s": COMMAND_LIFETIME_S,
        "send_period_s": SEND_PERIOD_S,
    }


def test_the_manual_speed_limit_is_configured_and_never_above_the_cars(
    make_harness: Callable[..., Harness],
) -> None:
    h = make_harness()
    assert h.svc.manual.max_speed == pytest.approx(0.2)  # the default
    cfg = with_overrides(h.svc.config, navigation={"manual_max_speed": 0.1})
    assert cfg.navigation.manual_max_speed == 0.1
    with pytest.raises(ConfigError, match="navigation.manual_max_speed: must be > 0"):
        with_overrides(h.svc.config, navigation={"manual_max_speed": 0.0})
    fast = build_service(with_overrides(h.svc.config, navigation={"manual_max_speed": 5.0}))
    try:
        assert fast.manual.max_speed == fast.car.geometry.max_speed < 5.0
    finally:
        fast.car.close()


@pytest.mark.parametrize(
    ("body", "words"),
    [
        ({"throttle": 1.5, "steering": 0.0}, "throttle"),
        ({"throttle": 0.0, "steering": -1.01}, "steering"),
        ({"throttle": "fast", "steering": 0.0}, "throttle: must be a number"),
        ({"throttle": 0.5}, "steering: is required"),
        ({"throttle": 0.5, "steering": 0.0, "speed": 0.1}, "speed: is not a field"),
    ],
)
def test_bad_drive_input_is_a_422_that_says_what_was_wrong(
    h: Harness, body: dict[str, Any], words: str
) -> None:
    r = h.post("/api/drive", json=body)
    assert r.status_code == 422, r.text
    assert words in r.json()["detail"], r.json()["detail"]
    assert h.svc.car.drive.state.speed == 0.0 and h.get("/api/status").json()["mode"] == "idle"


def test_a_car_in_fault_is_not_driven(h: Harness) -> None:
    h.svc.loop._enter_fault("drive: test fault")
    r = h.post("/api/drive", json={"throttle": 1.0, "steering": 0.0})
    assert r.status_code == 409 and "clear the fault" in r.json()["detail"]
    assert h.svc.car.drive.state.speed == 0.0


def test_drive_is_documented_with_its_bounds_and_refusals() -> None:
    from server.api import create_app

    spec = create_app(no_service, with_viser=False, run_loop=False).openapi()
    op = spec["paths"]["/api/drive"]["post"]
    assert {"200", "400", "401", "409", "413", "422"} <= set(op["responses"])
    body = spec["components"]["schemas"]["DriveRequest"]
    assert body["required"] == ["throttle", "steering"]
    for name in ("throttle", "steering"):
        assert (body["properties"][name]["minimum"], body["properties"][name]["maximum"]) == (
            -1.0,
            1.0,
        )
    config = spec["components"]["schemas"]["ConfigOut"]
    assert {"goal_area", "manual"} <= set(config["required"])


def test_the_goal_area_served_is_the_one_the_api_enforces(h: Harness) -> None:
    xmin, ymin, xmax, ymax = h.get("/api/config").json()["goal_area"]
    assert (xmin, ymin, xmax, ymax) == h.svc.navigator.goal_area
    arena = h.get("/api/config").json()["arena"]
    assert xmin > arena[0] and xmax < arena[2]  # the car's body keeps off the walls
    for x, y in ((xmax + 0.02, 0.0), (0.0, ymin - 0.02)):
        r = h.post("/api/plan", json={"goals": [{"x": x, "y": y}]}, auth=False)
        assert r.status_code == 409 and f"x {xmin:.2f} to {xmax:.2f} m" in r.json()["detail"]
    r = h.post("/api/plan", json={"goals": [{"x": xmax - 0.02, "y": 0.0}]}, auth=False)
    assert r.status_code == 200, r.text
    assert np.isclose(r.json()["legs"][0]["waypoints"][-1][0], xmax - 0.02)


def test_driven_by_hand_at_a_stand_the_car_is_stopped_short_of_it(h: Harness) -> None:
    """The simulated car (true poses, the world's stands) held at full throttle straight at
    landmark 8: the guard slows and stops it before its body touches the stand, and says why."""
    from hardware.sim.physics import body_contact

    world, geometry = sim_truth(h.svc.car).world, h.svc.car.geometry
    stand = next(lm for lm in world.landmarks if lm.tag_id == 8)
    x, y, theta = h.true_pose()  # the default world's start: landmark 8 is dead ahead
    assert abs(math.atan2(stand.y - y, stand.x - x) - theta) < math.radians(5.0)
    actions = set()
    for _ in range(60):  # 18 s at full throttle: 3.6 m, were it not stopped
        r = h.post("/api/drive", json={"throttle": 1.0, "steering": 0.0})
        assert r.status_code == 200, r.text
        actions.add(r.json()["guard"])
        h.step(dt=0.3)  # within the command's lifetime: it drives on
        assert body_contact(world, h.true_pose(), geometry.wheelbase, geometry.radius) is None
        assert h.get("/api/status").json()["fault"] is None
    assert math.hypot(stand.x - h.true_pose()[0], stand.y - h.true_pose()[1]) < 0.7  # it got near
    assert "stopped" in actions and r.json()["speed"] == 0.0
    assert "landmark 8's stand" in (r.json()["reason"] or ""), r.json()
