"""The anchored start through the core without threads (server/anchor.py): a drive starts with
the car standing still until a step has fused its first readings, so the first landmarks are
initialised from the tight start pose; with nothing in view the drive is cancelled after the
time limit with what to do, and the car never moved."""

from __future__ import annotations

import math

import numpy as np

from hardware.interfaces import Car
from hardware.sim.car import make_sim_car
from hardware.sim.config import SimConfig
from hardware.sim.direct_sensor import DirectSensor
from hardware.sim.world import default_world
from server.anchor import START_OBSERVE_S
from server.core import CoreSettings, RobotCore, StartCircle
from server.state import LoopState
from tests.integration.test_core_run import PERIOD, HandShell, Sensor, _core
from tests.simparts import sim_truth
from vision.observation import Observation


class CoveredCamera:
    """A sensor whose camera sees nothing (a lens cap, a car facing a blank wall)."""

    def observe(self, t: float) -> list[Observation]:
        return []


def _shell(sensor: Sensor | None = None, hold_s: float = START_OBSERVE_S) -> HandShell:
    world = default_world()
    car: Car = make_sim_car(world, SimConfig(render_frames=False), realtime=False, seed=5)
    core = _core(world, car)
    core.settings = CoreSettings(period_s=PERIOD, start_observe_s=hold_s)
    return HandShell(world, car, core, sensor or DirectSensor(world, car, seed=6))


def _moved(car: Car, start: np.ndarray) -> float:
    return float(np.hypot(*(sim_truth(car).true_pose()[:2] - start[:2])))


def test_the_car_stands_until_its_first_readings_are_fused_then_drives() -> None:
    shell = _shell()
    core, car = shell.core, shell.car
    start = sim_truth(car).true_pose().copy()
    start_cov = core.ekf.pose_cov
    core.apply(StartCircle())
    states: list[LoopState] = []
    while not states or not states[-1].landmarks:
        states.append(shell.step())
        assert len(states) * PERIOD <= START_OBSERVE_S, "no reading was fused in time"
    first = states[-1]
    # the readings were fused standing still: every earlier step held the car (a stop), it has
    # not moved, and the pose is as certain as at the start but for the standing steps' noise
    assert all(s.mode == "circle" and s.command == (0.0, 0.0) for s in states[:-1])
    assert _moved(car, start) < 1e-9
    standing = len(states) * PERIOD * CoreSettings().speed_sigma_min  # along-track sigma, s*m/s
    assert math.sqrt(first.pose_cov[0, 0] + first.pose_cov[1, 1]) <= (
        math.sqrt(start_cov[0, 0] + start_cov[1, 1]) + standing + 1e-9
    )
    # and in that step the hold ends: it drives the circle
    assert first.mode == "circle" and first.command[0] > 0.0
    assert first.message == "driving a circle"
    for _ in range(6):
        shell.step()
    assert _moved(car, start) > 0.1


def test_with_nothing_in_view_the_drive_is_cancelled_with_what_to_do() -> None:
    shell = _shell(CoveredCamera(), hold_s=2.0)
    core, car = shell.core, shell.car
    start = sim_truth(car).true_pose().copy()
    core.apply(StartCircle())
    st = shell.step()
    assert st.mode == "circle" and "observing before driving" in (st.message or "")
    states = [st]
    for _ in range(10):
        states.append(shell.step())
    assert all(s.command == (0.0, 0.0) for s in states)
    assert _moved(car, start) < 1e-9
    cancelled = [k for k, s in enumerate(states) if s.mode == "idle"]
    # 2 s of standing steps from the first one: cancelled at the fifth (t = 0.5 .. 2.5 s)
    assert cancelled and cancelled[0] == 4
    msg = states[cancelled[0]].message or ""
    assert "no landmark seen in 2.0 s" in msg and "turn the car toward a code" in msg


def test_a_hold_of_zero_drives_at_once() -> None:
    shell = _shell(CoveredCamera(), hold_s=0.0)
    shell.core.apply(StartCircle())
    st = shell.step()
    assert st.mode == "circle" and st.command[0] > 0.0


def test_a_core_with_the_default_settings_holds() -> None:
    core: RobotCore = _shell().core
    assert CoreSettings().start_observe_s == START_OBSERVE_S > 0.0
    core.apply(StartCircle())
    assert "observing before driving" in (core.message or "")
