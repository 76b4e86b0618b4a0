"""Shutdown stops the motors first whatever else fails: a full disk on the log's close still
ends with the motors stopped and the car closed, and the failure is raised, not swallowed."""

from __future__ import annotations

import asyncio
import errno
from pathlib import Path

import pytest

from server.config import ServiceConfig, with_overrides
from server.service import build_service
from tests.simparts import sim_clock


def test_a_full_disk_on_the_logs_close_still_stops_and_closes_the_car(tmp_path: Path) -> None:
    cfg = with_overrides(
        ServiceConfig(),
        car={"kind": "sim", "sensor": "direct", "realtime": False},
        record={"enabled": True, "directory": str(tmp_path / "runs")},
        service={"token": "t" * 24, "token_file": str(tmp_path / "token")},
    )
    svc = build_service(cfg)
    assert svc.recorder is not None
    svc.loop.start_circle()
    for _ in range(3):
        sim_clock(svc.car).advance(0.5)
        svc.loop.step_once()
    assert svc.car.drive.state.speed > 0
    order: list[str] = []
    recorder_close = svc.recorder.close

    def full_disk() -> None:
        order.append("recorder")
        recorder_close()
        raise OSError(errno.ENOSPC, "No space left on device")

    car_close, drive_stop = svc.car.close, svc.car.drive.stop

    def close() -> None:
        order.append("car.close")
        car_close()

    def stop() -> None:
        order.append("drive.stop")
        drive_stop()

    svc.recorder.close = full_disk  # type: ignore[method-assign]
    svc.car.close = close  # type: ignore[method-assign]
    svc.car.drive.stop = stop  # type: ignore[method-assign]
    with pytest.raises(OSError, match="No space left"):
        asyncio.run(svc.stop())
    assert order[0] == "drive.stop", "the motors first"
    assert order.index("recorder") < order.index("car.close"), "the car is closed all the same"
    assert svc.car.drive.state.speed == 0.0
