"""CPU starvation in the running loop (simulated clock; the supervisor's checks run by hand
from another thread, as its thread does; the kernel's run-queue counts faked): a starved loop
thread has the motors stopped within the hold window and the reason shown, the car stands while
it is held (a manual command is refused), drives on by itself once the CPU is free, and a
starvation that lasts a whole window is a fault a person clears."""

from __future__ import annotations

import os
import threading
from pathlib import Path

import pytest

from navigation.command import DriveCommand
from server.loop import LoopFaultError
from server.service import Service
from server.starvation import (
    HOLD_DEMAND_S,
    HOLD_WINDOW_S,
    STARVED_WINDOW_S,
    StarvationWatch,
    Watched,
)
from tests.server.test_supervised_loop import make, run_steps

TICK_S = 0.02  # the supervisor's tick


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class FakeSchedstat:
    """The run and run-queue wait of one thread, grown by hand."""

    def __init__(self) -> None:
        self.run, self.wait = 0.0, 0.0

    def __call__(self, pid: int, tid: int) -> tuple[float, float] | None:
        return self.run, self.wait


class Starver:
    """The loop's own starvation watch, on a fake clock and a fake schedstat."""

    def __init__(self, svc: Service) -> None:
        self.svc = svc
        self.clock, self.stat = FakeClock(), FakeSchedstat()
        (watch,) = [w for w in svc.loop.supervisor.watches if isinstance(w, StarvationWatch)]
        watch.clock, watch.read = self.clock, self.stat
        watch.threads = lambda: [Watched("control step", 1, 2)]

    def tick(self, waiting_share: float) -> list[str]:
        """One supervisor tick (on a thread of its own) after TICK_S at ``waiting_share``."""
        self.clock.t += TICK_S
        self.stat.wait += waiting_share * TICK_S  # it wants the CPU the whole tick
        self.stat.run += (1 - waiting_share) * TICK_S
        found: list[str] = []

        def tick() -> None:
            for reason in self.svc.loop.supervisor.check():
                found.append(reason)
                self.svc.loop.supervisor.on_fault(reason)

        t = threading.Thread(target=tick)
        t.start()
        t.join(5.0)
        assert not t.is_alive()
        return found

    def for_s(self, seconds: float, waiting_share: float) -> list[str]:
        found: list[str] = []
        for _ in range(round(seconds / TICK_S)):
            found += self.tick(waiting_share)
        return found


def driving(tmp_path: Path) -> Service:
    svc = make(tmp_path)
    svc.loop.start_circle()
    for _ in range(40):  # the anchored start first: it stands until a landmark is fused
        run_steps(svc, 1)
        if svc.car.drive.state.speed > 0:
            return svc
    raise AssertionError(f"the car never drove: {svc.loop.latest.message}")


def test_a_starved_loop_holds_the_car_then_drives_on_by_itself(tmp_path: Path) -> None:
    svc = driving(tmp_path)
    cpu = Starver(svc)
    assert cpu.for_s(0.5, 0.5) == [] and svc.car.drive.state.speed > 0, "busy but fed: drives"
    t0 = cpu.clock.t
    while svc.car.drive.state.speed > 0 and cpu.clock.t - t0 < 1.0:
        assert cpu.tick(0.98) == [], "a hold is no fault"
    assert svc.car.drive.state.speed == 0.0
    assert cpu.clock.t - t0 <= HOLD_DEMAND_S + 2 * TICK_S + 1e-9, "stopped after 0.1 s of demand"
    shown = svc.loop.latest.message or ""
    assert shown.startswith("cpu: the control step waited for a CPU") and "drives on" in shown
    assert svc.loop.fault is None and svc.loop.health.cpu_holds == 1

    run_steps(svc, 3)  # the steps go on (late, on a real CPU) but the car stands
    assert svc.car.drive.state.speed == 0.0 and svc.loop.latest.command == (0.0, 0.0)
    assert (svc.loop.latest.message or "").startswith("cpu: the control step")
    with pytest.raises(LoopFaultError, match="cpu: the control step"):
        svc.loop.drive(DriveCommand(0.1, 0.0))

    assert cpu.for_s(HOLD_WINDOW_S + 2 * TICK_S, 0.05) == []
    run_steps(svc, 1)
    assert svc.car.drive.state.speed > 0, "the CPU is free: it drives on by itself"
    assert svc.loop.fault is None and not (svc.loop.latest.message or "").startswith("cpu:")


def test_a_starvation_that_lasts_a_window_is_a_fault(tmp_path: Path) -> None:
    svc = driving(tmp_path)
    cpu = Starver(svc)
    found = cpu.for_s(STARVED_WINDOW_S + 2 * TICK_S, 0.99)
    assert len(found) == 1 and found[0].startswith("cpu: the control step waited")
    assert svc.loop.fault == found[0] and svc.car.drive.state.speed == 0.0
    assert cpu.for_s(HOLD_WINDOW_S + 2 * TICK_S, 0.0) == []  # the CPU free again: still faulted
    run_steps(svc, 2)
    assert svc.loop.fault == found[0] and svc.car.drive.state.speed == 0.0
    svc.loop.clear_fault()
    svc.loop.start_circle()
    run_steps(svc, 2)
    assert svc.car.drive.state.speed > 0, "cleared by a person, it drives again"


def test_every_thread_of_the_service_is_watched_the_supervisor_aside(tmp_path: Path) -> None:
    """A thread holding the interpreter lock while it waits for a CPU keeps the step's thread
    asleep on the lock: every thread of the service is a probe, but the supervisor (it looks)
    and the step's thread (judged in full)."""
    svc = driving(tmp_path)
    (watch,) = [w for w in svc.loop.supervisor.watches if isinstance(w, StarvationWatch)]
    done = threading.Event()
    other = threading.Thread(target=done.wait)  # a thread of the service's, say its API's
    other.start()
    svc.loop.supervisor.start()
    try:
        watched = watch.threads()
        tids = {t.native_id for t in threading.enumerate()}
        sup = svc.loop.supervisor.native_id
    finally:
        svc.loop.supervisor.close()
        done.set()
        other.join()
    probes = {w.tid for w in watched if w.probe and w.pid == os.getpid()}
    (step,) = [w.tid for w in watched if not w.probe and w.name == "control step"]
    assert sup is not None and sup in tids and sup not in probes
    assert step not in probes and step in tids
    assert other.native_id in probes
    assert tids - {sup, step} <= probes, "every other thread of this process"
