"""The running service (real-time clock, the vision worker in its own process) under faults: its
supervisor thread stops the motors between steps, without waiting for the stage in the way, for
a stalled camera and a stopped (SIGSTOP) vision worker; the reason is shown, and once the fault
ends and is cleared the car drives again. The bounds are loose (the machine may be busy): the
figures are benchmarks/faults.py's."""

from __future__ import annotations

import asyncio
import os
import signal
import time
from collections.abc import Callable
from pathlib import Path

from hardware.sim.camera import SimCamera
from server.config import ServiceConfig, with_overrides
from server.perception import CameraPerception
from server.service import Service, build_service

STOP_BOUND_S = 2.0  # was 29-33 s for a stopped worker (issue 11)


async def _until(cond: Callable[[], bool], limit_s: float) -> float | None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < limit_s:
        if cond():
            return time.monotonic() - t0
        await asyncio.sleep(0.005)
    return None


async def _drive(svc: Service, limit_s: float = 90.0) -> bool:
    """Clear and start until the car drives (a new vision worker may still be starting)."""
    t_end = time.monotonic() + limit_s
    while time.monotonic() < t_end:
        if "is starting" not in (svc.loop.fault or ""):
            if svc.loop.fault is not None:
                svc.loop.clear_fault()
            svc.loop.start_circle()
            if await _until(lambda: svc.car.drive.state.speed > 0, 3.0) is not None:
                return True
        await asyncio.sleep(0.1)
    return False


def test_the_supervisor_stops_a_stalled_camera_and_a_stopped_worker(tmp_path: Path) -> None:
    cfg = with_overrides(
        ServiceConfig(),
        car={"kind": "sim", "sensor": "camera", "realtime": True},
        record={"enabled": False},
        service={"token": "t" * 24, "token_file": str(tmp_path / "token")},
        loop={"frames_per_step": 4, "period_s": 0.5},
        sim={"camera_fps": 8.0},
    )

    async def go() -> None:
        svc = build_service(cfg)
        camera, perception = svc.car.camera, svc.loop.perception
        assert isinstance(camera, SimCamera) and isinstance(perception, CameraPerception)
        await svc.start(with_viser=False)
        try:
            assert await _drive(svc)
            camera.stall(1.5)
            stopped = await _until(lambda: svc.car.drive.state.speed == 0.0, STOP_BOUND_S)
            assert stopped is not None, "a stalled camera stops the car"
            await _until(lambda: svc.loop.latest.fault is not None, 1.0)
            assert (svc.loop.latest.fault or "").startswith("camera: no frame for")
            camera.resume()
            await asyncio.sleep(0.5)
            assert await _drive(svc), "drives again once cleared"

            (pid,) = perception.worker_pids
            os.kill(pid, signal.SIGSTOP)
            stopped = await _until(lambda: svc.car.drive.state.speed == 0.0, STOP_BOUND_S)
            assert stopped is not None, "a stopped worker stops the car at once"
            await _until(lambda: svc.loop.latest.fault is not None, 1.0)
            fault = svc.loop.latest.fault or ""
            assert fault.startswith("perception: the vision worker"), fault
            assert await _drive(svc), "a new worker runs and the car drives again once cleared"
            assert perception.worker_pids != [pid] and perception.restarts >= 1  # more if busy
        finally:
            await svc.stop()

    asyncio.run(go())
