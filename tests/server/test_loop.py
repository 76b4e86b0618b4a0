"""The control loop's safety: every failure stops the motors and shows a fault until cleared;
a stop is never undone by a step that was computing when it came; the schedule does not drift."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from navigation.command import DriveCommand
from server.config import ServiceConfig, with_overrides
from server.loop import LoopFaultError
from server.navigator import MapView
from server.perception import Perceived
from server.service import Service, build_service
from server.state import LoopState
from tests.simparts import sim_camera, sim_clock, sim_drive


def make(tmp_path: Path, sensor: str = "direct", **loop: object) -> Service:
    cfg = with_overrides(
        ServiceConfig(),
        car={"kind": "sim", "sensor": sensor, "realtime": False},
        record={"enabled": False},
        service={"token": "t" * 24, "token_file": str(tmp_path / "token")},
        loop=dict(loop),
        sim={"camera_fps": 8.0},
    )
    return build_service(cfg)


def run_steps(svc: Service, n: int) -> None:
    for _ in range(n):
        sim_clock(svc.car).advance(svc.config.loop.period_s)
        svc.loop.step_once()


def test_drive_fault_stops_the_car_and_holds_until_cleared(tmp_path: Path) -> None:
    svc = make(tmp_path)
    svc.loop.start_circle()
    run_steps(svc, 4)
    assert svc.car.drive.state.speed > 0
    sim_drive(svc.car).inject_fault("I2C error 121 (simulated)")
    run_steps(svc, 1)
    st = svc.loop.latest
    assert st.fault is not None and "121" in st.fault and st.mode == "idle"
    assert svc.car.drive.state.speed == 0.0 and st.command == (0.0, 0.0)
    with pytest.raises(LoopFaultError, match="clear the fault"):
        svc.loop.start_circle()
    svc.loop.stop("user")  # stop is always accepted, also in fault
    assert svc.loop.latest.fault is not None
    sim_drive(svc.car).clear_fault()
    svc.loop.clear_fault()
    svc.loop.start_circle()
    run_steps(svc, 3)
    assert svc.loop.latest.fault is None and svc.car.drive.state.speed > 0


def test_a_dropped_camera_stops_the_car_with_the_reason(tmp_path: Path) -> None:
    svc = make(tmp_path, sensor="camera", camera_stale_s=1.0)
    svc.loop.start_circle()
    run_steps(svc, 4)
    assert svc.loop.latest.fault is None
    sim_camera(svc.car).drop_frames()
    run_steps(svc, 4)
    st = svc.loop.latest
    assert st.fault is not None and st.fault.startswith("camera: no frame for")
    assert "USB" in st.fault and svc.car.drive.state.speed == 0.0


def test_an_estimator_error_faults_instead_of_crashing(tmp_path: Path) -> None:
    svc = make(tmp_path)
    svc.loop.start_circle()
    run_steps(svc, 2)

    def broken(*_: object, **__: object) -> None:
        raise FloatingPointError("covariance blew up")

    svc.loop.ekf.predict = broken  # type: ignore[method-assign]
    run_steps(svc, 1)
    st = svc.loop.latest
    assert st.fault is not None and "covariance blew up" in st.fault
    assert svc.car.drive.state.speed == 0.0


def test_a_stop_during_a_step_wins_over_its_command(tmp_path: Path) -> None:
    svc = make(tmp_path)
    svc.loop.start_circle()
    run_steps(svc, 2)
    original = svc.loop.navigator.step

    def step_then_stop(pose: NDArray[np.float64], t: float, m: MapView) -> DriveCommand:
        cmd = original(pose, t, m)
        svc.loop.stop("pressed during the step")  # what the API thread does
        return cmd

    svc.loop.navigator.step = step_then_stop  # type: ignore[method-assign]
    sim_clock(svc.car).advance(0.5)
    st = svc.loop.step_once()
    assert st.command == (0.0, 0.0) and svc.car.drive.state.speed == 0.0 and st.mode == "idle"


def test_deadlines_are_absolute_and_overruns_counted(tmp_path: Path) -> None:
    svc = make(tmp_path, period_s=0.1)
    loop = svc.loop
    starts: list[float] = []
    original = loop.step_once

    def timed(lateness_s: float = 0.0, deadline: float | None = None) -> LoopState:
        starts.append(svc.car.clock.now())
        if len(starts) == 5:  # one slow step: 0.35 s of a 0.1 s period
            sim_clock(svc.car).advance(0.35)
        return original(lateness_s, deadline)

    loop.step_once = timed  # type: ignore[method-assign]

    async def go() -> None:
        await loop.run(should_stop=lambda: len(starts) >= 12)

    asyncio.run(go())
    t = np.array(starts) - starts[0]
    k = np.round(t / 0.1)
    assert np.allclose(t, k * 0.1, atol=1e-9), "steps start on the period grid, no drift"
    assert loop.health.overruns == 1
    assert np.diff(k)[4] == 4, "the missed deadlines are skipped, not run late in a burst"
    assert svc.car.drive.state.speed == 0.0  # run() ends with the motors stopped


def test_a_bad_observation_is_refused_and_counted_not_a_fault(tmp_path: Path) -> None:
    from vision.observation import Observation

    svc = make(tmp_path)
    good = Observation(3, 1.0, 0.1, np.diag([1e-4, 1e-4]), stamp=0.5)
    bad = Observation(4, float("nan"), 0.0, np.diag([1e-4, 1e-4]), stamp=0.5)

    def perceive(
        since: float, pan: float, tilt: float, deadline_s: float | None = None
    ) -> Perceived:
        return Perceived([good, bad], newest_stamp=0.5)

    svc.loop.perception.perceive = perceive  # type: ignore[method-assign]
    sim_clock(svc.car).advance(0.5)
    st = svc.loop.step_once()
    assert st.fault is None
    assert [lm.landmark_id for lm in st.landmarks] == [3]
    assert st.health["observations_refused"] == 1 and st.health["observations_new"] == 1


def test_steps_running_long_degrade_first_and_fault_only_at_the_minimum(tmp_path: Path) -> None:
    svc = make(tmp_path, period_s=0.1, overrun_streak=3)
    loop = svc.loop
    at_minimum = [False]
    steps = [0]

    def perceive(
        since: float, pan: float, tilt: float, deadline_s: float | None = None
    ) -> Perceived:
        return Perceived(
            [],
            newest_stamp=svc.car.clock.now(),
            frames_decoded=1,
            frames_tracked=4,
            cpu_ms=60.0,
            budget_ms=40.0,
            degraded="5 of 20 frames used",
            at_minimum=at_minimum[0],
        )

    loop.perception.perceive = perceive  # type: ignore[method-assign]
    original = loop.step_once

    def slow(lateness_s: float = 0.0, deadline: float | None = None) -> LoopState:
        steps[0] += 1
        sim_clock(svc.car).advance(0.15)  # every step ends after the next deadline
        return original(lateness_s, deadline)

    loop.step_once = slow  # type: ignore[method-assign]
    loop.start_circle()
    asyncio.run(loop.run(should_stop=lambda: steps[0] >= 8))
    st = loop.latest
    assert loop.health.overrun_streak >= 7 and st.fault is None and st.mode == "circle"
    assert st.degraded is not None and st.degraded.startswith("steps run long: ")
    assert "perception: 5 of 20 frames used" in st.degraded
    assert st.health["degraded"] == st.degraded
    p = st.health["perception"]
    assert isinstance(p, dict) and (p["frames_decoded"], p["budget_ms"]) == (1, 40.0)

    at_minimum[0] = True  # perception has nothing left to shed: the next long step faults
    asyncio.run(loop.run(should_stop=lambda: steps[0] >= 9))
    st = loop.latest
    assert st.fault is not None and st.fault.startswith("loop: ")
    assert "overruns in a row" in st.fault and "fewest frames" in st.fault
    assert svc.car.drive.state.speed == 0.0 and st.mode == "idle" and st.command == (0.0, 0.0)


def test_a_perception_failure_faults_and_the_step_still_counts(tmp_path: Path) -> None:
    svc = make(tmp_path)
    svc.loop.start_circle()
    run_steps(svc, 2)

    def broken(since: float, pan: float, tilt: float, deadline_s: float | None = None) -> Perceived:
        raise RuntimeError("perception process died")

    svc.loop.perception.perceive = broken  # type: ignore[method-assign]
    run_steps(svc, 1)
    st = svc.loop.latest
    assert st.fault is not None and "perception process died" in st.fault
    assert st.step == 3 and st.health["steps"] == 3 and svc.car.drive.state.speed == 0.0


def test_the_health_chart_has_each_steps_perception_time_and_cpu(tmp_path: Path) -> None:
    """Per step: the perception stage's time as the loop saw it, and the step's CPU - this
    thread's, with the vision pipeline's reported CPU when it ran elsewhere (a child process
    that burns 120 ms while this thread waits)."""
    import time

    svc = make(tmp_path)

    def perceive(
        since: float, pan: float, tilt: float, deadline_s: float | None = None
    ) -> Perceived:
        time.sleep(0.03)  # waiting on the child: time passes, this thread's CPU does not
        return Perceived([], newest_stamp=0.5, cpu_ms=120.0)

    svc.loop.perception.perceive = perceive  # type: ignore[method-assign]
    sim_clock(svc.car).advance(0.5)
    st = svc.loop.step_once()
    chart = st.health["chart"]
    assert isinstance(chart, list)
    (last,) = [c for c in chart if c["i"] == st.step]
    assert last["perception_ms"] >= 30.0
    assert 120.0 <= last["cpu_ms"] < 120.0 + last["step_ms"]


def test_a_replaced_vision_worker_stops_the_car_says_so_and_drives_after_a_clear(
    tmp_path: Path,
) -> None:
    from server.perception import PerceptionFault

    svc = make(tmp_path, start_observe_s=0.0)  # a blind perception: no anchored start's hold
    loop = svc.loop
    answers: list[Perceived | str] = []
    deadlines: list[float | None] = []

    def perceive(
        since: float, pan: float, tilt: float, deadline_s: float | None = None
    ) -> Perceived:
        deadlines.append(deadline_s)
        a = answers.pop(0) if answers else Perceived([], newest_stamp=svc.car.clock.now())
        if isinstance(a, str):
            raise PerceptionFault(a)
        return a

    loop.perception.perceive = perceive  # type: ignore[method-assign]
    loop.start_circle()
    run_steps(svc, 3)
    assert svc.car.drive.state.speed > 0
    hung = "perception: the vision worker did not answer within 0.50 s; a new one is starting"
    starting = "perception: ...; a new vision worker is starting, not ready yet"
    answers += [hung, starting, starting]
    run_steps(svc, 1)
    st = loop.latest
    assert st.fault == hung and st.mode == "idle" and svc.car.drive.state.speed == 0.0
    run_steps(svc, 2)
    assert loop.latest.fault == starting and svc.car.drive.state.speed == 0.0
    back = "perception: a new vision worker is running (pid 1)"
    answers.append(Perceived([], newest_stamp=svc.car.clock.now() + 0.5, notice=back))
    run_steps(svc, 1)
    st = loop.latest
    assert st.fault == f"{back}; clear the fault to drive again", "shown, still latched"
    run_steps(svc, 2)
    assert svc.car.drive.state.speed == 0.0, "it does not drive again on its own"
    loop.clear_fault()
    loop.start_circle()
    run_steps(svc, 2)
    assert loop.latest.fault is None and svc.car.drive.state.speed > 0
    # a simulated clock that is not real time has no wall-clock deadline, only the hung limit
    assert set(deadlines) == {30.0}


def test_the_perception_deadline_is_one_period_in_real_time() -> None:
    from server.core import CoreSettings
    from server.loop import LoopSettings

    s = LoopSettings(core=CoreSettings(period_s=0.25))
    assert s.perception_deadline(real_time=True) == 0.25
    assert LoopSettings(perception_deadline_s=0.1).perception_deadline(real_time=True) == 0.1
