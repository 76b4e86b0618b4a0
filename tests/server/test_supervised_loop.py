"""The loop under its supervisor (fast clock, the supervisor's checks run by hand from another
thread, as its thread does): a stage that hangs has the motors stopped from outside it and the
fault names the stage, also while the stage holds the loop's lock; the watches stop the car
between steps; a full disk stops recording and the car, says so, and the car drives on without a
log once the fault is cleared."""

from __future__ import annotations

import asyncio
import errno
import os
import threading
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray

from navigation.command import DriveCommand
from server.config import ServiceConfig, with_overrides
from server.navigator import MapView
from server.recorder import open_file, read_recording
from server.replay import replay
from server.service import Service, build_service
from tests.simparts import sim_clock, sim_drive


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def make(tmp_path: Path, record: bool = False, **kw: Any) -> Service:
    cfg = with_overrides(
        ServiceConfig(),
        car={"kind": "sim", "sensor": "direct", "realtime": False},
        record={"enabled": record, "directory": str(tmp_path / "runs")},
        service={"token": "t" * 24, "token_file": str(tmp_path / "token")},
    )
    return build_service(cfg, **kw)


def run_steps(svc: Service, n: int) -> None:
    for _ in range(n):
        sim_clock(svc.car).advance(svc.config.loop.period_s)
        svc.loop.step_once()


def tick_from_another_thread(svc: Service) -> list[str]:
    """One supervisor tick, on a thread of its own (as the supervisor's thread runs it)."""
    found: list[str] = []

    def tick() -> None:
        for reason in svc.loop.supervisor.check():
            found.append(reason)
            svc.loop.supervisor.on_fault(reason)

    t = threading.Thread(target=tick)
    t.start()
    t.join(5.0)
    assert not t.is_alive(), "the tick never waits on the stage it supervises"
    return found


def test_a_hung_core_stage_is_stopped_from_outside_and_named(tmp_path: Path) -> None:
    svc = make(tmp_path)
    clock = FakeClock()
    svc.loop.supervisor.clock = clock
    svc.loop.start_circle()
    run_steps(svc, 3)
    assert svc.car.drive.state.speed > 0
    in_stage: list[tuple[list[str], float, str | None]] = []  # found, speed, published
    original = svc.loop.navigator.step

    def hangs(pose: NDArray[np.float64], t: float, m: MapView) -> DriveCommand:
        clock.t += 0.51  # the core stage runs past its deadline (one period)
        found = tick_from_another_thread(svc)  # the loop's lock is held by this stage
        in_stage.append((found, svc.car.drive.state.speed, svc.loop.latest.fault))
        return original(pose, t, m)

    svc.loop.navigator.step = hangs  # type: ignore[method-assign]
    sim_clock(svc.car).advance(0.5)
    state = svc.loop.step_once()
    ((found_then, speed_then, published_then),) = in_stage
    (found,) = found_then
    assert "the core stage of step 3" in found and "past its deadline of 0.50 s" in found
    assert speed_then == 0.0, "stopped while the stage still ran"
    assert published_then == found, "shown at once, from the last state"
    assert state.fault == found and state.command == (0.0, 0.0), "the late command is refused"
    assert svc.car.drive.state.speed == 0.0 and state.mode == "idle"
    svc.loop.navigator.step = original  # type: ignore[method-assign]
    svc.loop.clear_fault()
    svc.loop.start_circle()
    run_steps(svc, 2)
    assert svc.loop.fault is None and svc.car.drive.state.speed > 0


def test_a_drive_fault_between_steps_stops_the_car_within_a_tick(tmp_path: Path) -> None:
    svc = make(tmp_path)
    svc.loop.start_circle()
    run_steps(svc, 3)
    sim_drive(svc.car).inject_i2c_error()
    (found,) = tick_from_another_thread(svc)
    assert found.startswith("drive: I2C error 121") and "battery" in found
    assert svc.loop.latest.fault == found and svc.car.drive.state.speed == 0.0
    assert svc.loop.health.drive_faults == 1
    assert tick_from_another_thread(svc) == [found], "the watch still sees it"
    assert svc.loop.health.drive_faults == 1, "counted once: the car was already in the fault"


class FillableDisk:
    def __init__(self) -> None:
        self.full = False

    def opener(self, path: Path, mode: str) -> IO[Any]:
        disk = self
        fh = open_file(path, mode)

        class File:
            def write(self, data: Any) -> int:
                if disk.full:
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                return fh.write(data)

            def flush(self) -> None:
                if disk.full:
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                fh.flush()

            def tell(self) -> int:
                return fh.tell()

            def close(self) -> None:
                fh.close()

        return File()  # type: ignore[return-value]


def test_a_full_disk_stops_recording_and_the_car_and_says_so(tmp_path: Path) -> None:
    disk = FillableDisk()
    svc = make(tmp_path, record=True, opener=disk.opener)
    assert svc.recorder is not None
    log_path = svc.recorder.path
    svc.loop.start_circle()
    run_steps(svc, 4)
    assert svc.car.drive.state.speed > 0
    disk.full = True
    run_steps(svc, 1)
    st = svc.loop.latest
    assert st.fault is not None and st.fault.startswith("recording: the log could not be")
    assert "No space left on device" in st.fault and "clear the fault" in st.fault
    assert svc.car.drive.state.speed == 0.0 and st.mode == "idle"
    assert svc.loop.recorder is None and svc.recorder.failed is not None
    svc.loop.clear_fault()
    svc.loop.start_circle()
    run_steps(svc, 3)
    assert svc.loop.fault is None and svc.car.drive.state.speed > 0, "drives on without a log"
    asyncio.run(svc.stop())  # the broken log's close does not raise
    recorded = read_recording(log_path)
    assert [s.step for s in recorded.steps] == [0, 1, 2, 3], "every step before the full disk"
    assert recorded.cut is not None
    result = replay(log_path)
    assert result.max_pose_diff <= 1e-9
