"""The vision worker under a deadline: a hung (SIGSTOP) or killed worker is noticed within the
step's deadline, killed and replaced without the step waiting for the new one; the first result
of the new worker says so. And the worker dies with its parent (kill -9 of the service)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

import server.perception as perception_module
from hardware.interfaces import Car
from hardware.sim.car import make_sim_car
from hardware.sim.config import SimConfig
from hardware.sim.world import default_world
from server.perception import (
    HEARTBEAT_S,
    HEARTBEAT_THREAD,
    HEARTBEAT_TIMEOUT_S,
    CameraPerception,
    Perceived,
    PerceptionFault,
    SensorSetup,
    heartbeat_tid,
)
from tests.simparts import sim_camera, sim_clock
from vision.registry import LandmarkInfo, LandmarkRegistry
from vision.sensor import SensorConfig

REPO = Path(__file__).resolve().parents[2]
DEADLINE_S = 0.5


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (exited, not yet reaped by a parent) is gone for our purpose
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


Setup = tuple[Car, CameraPerception]  # the simulated car, its camera's perception


@pytest.fixture
def perception() -> Iterator[Setup]:
    world = default_world()
    car = make_sim_car(world, SimConfig(), realtime=False, seed=3)
    registry = LandmarkRegistry.from_infos(
        [LandmarkInfo(lm.tag_id, lm.size_m) for lm in world.landmarks]
    )
    setup = SensorSetup(sim_camera(car).model, SimConfig().mounting, registry, SensorConfig())
    p = CameraPerception(car.camera, setup, 4, in_process=False)
    yield car, p
    p.close()


def _step(car: Car, p: CameraPerception) -> Perceived:
    since = car.clock.now()
    sim_clock(car).advance(0.5)
    return p.perceive(since, car.mount.pan, car.mount.tilt, DEADLINE_S)


def _until_back(car: Car, p: CameraPerception, limit_s: float = 90.0) -> tuple[Perceived, int]:
    """Steps until the new worker answers; each refused step returns at once."""
    t_end = time.monotonic() + limit_s
    refused = 0
    while time.monotonic() < t_end:
        t = time.monotonic()
        try:
            return _step(car, p), refused
        except PerceptionFault as exc:
            assert "starting" in str(exc)
            assert time.monotonic() - t < 0.2, "a step does not wait for the new worker"
            refused += 1
            time.sleep(0.1)
    raise AssertionError("the new vision worker never answered")


@pytest.mark.parametrize("fault", ["hung", "killed"])
def test_a_hung_or_dead_worker_is_replaced_within_the_deadline(
    perception: Setup, fault: str
) -> None:
    car, p = perception
    first = _step(car, p)
    assert first.frames_used > 0 and first.notice is None
    (old,) = p.worker_pids
    os.kill(old, signal.SIGSTOP if fault == "hung" else signal.SIGKILL)
    if fault == "killed":
        time.sleep(0.2)  # the pool notices the dead process
    t = time.monotonic()
    with pytest.raises(PerceptionFault) as info:
        _step(car, p)
    took = time.monotonic() - t
    assert took < DEADLINE_S + 0.5, f"the step waited {took:.2f} s"
    if fault == "hung":
        assert took >= DEADLINE_S - 0.05
        assert "did not answer within 0.50 s" in str(info.value)
    else:
        assert "died" in str(info.value)
    assert str(info.value).startswith("perception: ") and "new one is starting" in str(info.value)
    assert not _alive(old), "the old worker was killed"
    back, _ = _until_back(car, p)
    (new,) = p.worker_pids
    assert new != old and p.restarts == 1
    assert back.notice is not None and f"pid {new}" in back.notice
    assert back.frames_used > 0
    assert _step(car, p).notice is None, "said once"


def test_the_service_finds_the_workers_heartbeat_thread_by_its_name(perception: Setup) -> None:
    """The CPU watch judges the heartbeat (it wakes every 50 ms at the loop's priority) to see a
    starvation that begins between steps: it must find that thread in the worker."""
    car, p = perception
    _step(car, p)
    (pid,) = p.worker_pids
    tid = heartbeat_tid(pid)
    assert tid is not None and tid != pid, "a thread of its own, not the worker's main thread"
    with open(f"/proc/{pid}/task/{tid}/comm", encoding="ascii") as fh:
        assert fh.read().strip() == HEARTBEAT_THREAD


@pytest.mark.parametrize(("fault", "what"), [("hung", "is stopped"), ("killed", "died")])
def test_the_heartbeat_finds_a_hung_or_dead_worker_between_steps(
    perception: Setup, fault: str, what: str
) -> None:
    car, p = perception
    _step(car, p)
    assert p.watch() is None, "a live worker beats"
    (old,) = p.worker_pids
    os.kill(old, signal.SIGSTOP if fault == "hung" else signal.SIGKILL)
    t = time.monotonic()
    found = None
    while found is None and time.monotonic() - t < 5.0:
        found = p.watch()
        time.sleep(0.01)
    took = time.monotonic() - t
    assert found is not None, "the watch never saw it"
    assert took >= HEARTBEAT_TIMEOUT_S - HEARTBEAT_S - 0.01, "not before the heartbeat is late"
    assert found.startswith("perception: the vision worker ") and what in found
    assert "new one is starting" in found
    assert p.watch() is None, "said once per worker"
    t_end = time.monotonic() + 2.0
    while _alive(old) and time.monotonic() < t_end:
        time.sleep(0.02)
    assert not _alive(old), "the watch killed it"
    t = time.monotonic()
    with pytest.raises(PerceptionFault) as info:
        _step(car, p)
    assert time.monotonic() - t < DEADLINE_S, "the step does not wait a deadline for it"
    assert str(info.value) == found, "the step says what the watch found"
    back, _ = _until_back(car, p)
    assert back.frames_used > 0 and p.restarts == 1 and p.worker_pids != [old]
    assert p.watch() is None, "the new worker beats"


PARENT = textwrap.dedent(
    """
    import sys, time
    from hardware.sim.car import make_sim_car
    from hardware.sim.config import SimConfig
    from hardware.sim.world import default_world
    from server.perception import CameraPerception, SensorSetup
    from vision.registry import LandmarkInfo, LandmarkRegistry
    from vision.sensor import SensorConfig

    world = default_world()
    car = make_sim_car(world, SimConfig(), realtime=False, seed=3)
    infos = [LandmarkInfo(lm.tag_id, lm.size_m) for lm in world.landmarks]
    reg = LandmarkRegistry.from_infos(infos)
    setup = SensorSetup(car.camera.model, SimConfig().mounting, reg, SensorConfig())
    p = CameraPerception(car.camera, setup, 4, in_process=False)
    print(p.worker_pids[0], flush=True)
    time.sleep(600)
    """
)


def _children(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True)
    return [int(x) for x in out.stdout.split()]


def test_the_worker_and_the_resource_tracker_die_with_a_killed_parent() -> None:
    proc = subprocess.Popen(
        [sys.executable, "-c", PARENT], cwd=REPO, stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None
        worker = int(proc.stdout.readline())
        children = _children(proc.pid)
        assert worker in children and len(children) >= 2, "the worker and the tracker"
        assert all(_alive(c) for c in children)
        proc.kill()  # kill -9 of the service
        proc.wait()
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end and any(_alive(c) for c in children):
            time.sleep(0.05)
        left = [c for c in children if _alive(c)]
        assert not left, f"processes left behind: {left}"
    finally:
        proc.kill()


@pytest.mark.parametrize(("beat_state", "hung"), [("R", False), ("S", True)])
def test_a_silent_heartbeat_waiting_for_a_cpu_is_starved_not_hung(
    perception: Setup, monkeypatch: pytest.MonkeyPatch, beat_state: str, hung: bool
) -> None:
    """The worker asleep and its heartbeat late: a beat thread runnable (waiting for a CPU) is
    starvation, which the CPU watch holds for; the worker is not killed as hung."""
    car, p = perception
    _step(car, p)
    (pid,) = p.worker_pids
    beat = heartbeat_tid(pid)
    assert beat is not None
    states = {(pid, None): "S", (pid, beat): beat_state}
    monkeypatch.setattr(perception_module, "_process_state", lambda q, t=None: states[(q, t)])
    monkeypatch.setattr(p, "heartbeat_timeout_s", -1.0)  # the beat is late, however recent
    found = p.watch()
    assert (found is not None and "hangs" in found) if hung else found is None
    t_end = time.monotonic() + 2.0
    while hung and _alive(pid) and time.monotonic() < t_end:
        time.sleep(0.02)
    assert _alive(pid) is not hung, "killed only when hung"
