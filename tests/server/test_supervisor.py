"""The supervisor: a stage past its deadline is reported once per step with its name, watches are
asked every check, a broken watch does not end the others; its thread acts within ticks. And the
CPU starvation watch, on a fake schedstat."""

from __future__ import annotations

import logging
import threading
import time

import pytest

from server.starvation import StarvationWatch, Watched
from server.supervisor import Supervisor

DEADLINES = {"perception": 0.6, "core": 0.5, "actuation": 0.5, "publish": 0.5}


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_a_stage_past_its_deadline_is_reported_once_with_its_name() -> None:
    clock = FakeClock()
    sup = Supervisor(DEADLINES, lambda _: None, clock=clock)
    sup.begin("core", 7)
    clock.t += 0.5
    assert sup.check() == [], "at its deadline, not past it"
    clock.t += 0.01
    (found,) = sup.check()
    assert "the core stage of step 7" in found and "0.51 s" in found and "0.50 s" in found
    clock.t += 1.0
    assert sup.check() == [], "once per stage and step"
    sup.end()
    sup.begin("core", 8)
    clock.t += 0.6
    assert len(sup.check()) == 1 and sup.missed == 2
    sup.begin("publish", 8)  # a new stage starts its own clock
    assert sup.check() == []
    assert sup.stage == "publish"
    sup.end()
    clock.t += 10.0
    assert sup.check() == [] and sup.stage is None


def test_watches_are_asked_every_check_and_a_broken_one_is_skipped(caplog) -> None:
    said: list[str | None] = [None]

    def broken() -> str | None:
        raise RuntimeError("watch bug")

    sup = Supervisor(DEADLINES, lambda _: None, watches=[broken, lambda: said[0]])
    with caplog.at_level(logging.ERROR):
        assert sup.check() == []
    assert "watch bug" in caplog.text
    said[0] = "camera: no frame"
    assert sup.check() == ["camera: no frame"]
    assert sup.check() == ["camera: no frame"], "the watch decides what to say again"


def test_deadlines_must_be_positive() -> None:
    with pytest.raises(ValueError, match="core"):
        Supervisor({"core": 0.0}, lambda _: None)


def test_the_thread_hands_a_fault_over_within_a_few_ticks() -> None:
    got = threading.Event()
    found: list[str] = []
    state: list[str | None] = [None]

    def on_fault(reason: str) -> None:
        found.append(reason)
        got.set()

    sup = Supervisor(DEADLINES, on_fault, watches=[lambda: state[0]], tick_s=0.01)
    sup.start()
    try:
        time.sleep(0.05)
        assert not found
        state[0] = "drive: I2C error 121"
        t = time.monotonic()
        assert got.wait(2.0)
        assert found[0] == "drive: I2C error 121"
        assert time.monotonic() - t < 1.0  # a loose bound: the machine may be busy
    finally:
        sup.close()
    n = len(found)
    time.sleep(0.05)
    assert len(found) == n, "closed: no more checks"


class FakeSchedstat:
    """Wait seconds per (pid, tid) that a test moves by hand."""

    def __init__(self) -> None:
        self.wait: dict[tuple[int, int], float] = {}

    def __call__(self, pid: int, tid: int) -> float | None:
        return self.wait.get((pid, tid))


def _watch(clock: FakeClock, stat: FakeSchedstat, threads: list[Watched]) -> StarvationWatch:
    return StarvationWatch(lambda: threads, window_s=0.3, share=0.9, read=stat, clock=clock)


def test_a_thread_that_waits_for_a_cpu_most_of_the_window_is_starved() -> None:
    clock, stat = FakeClock(), FakeSchedstat()
    step = Watched("control step", 10, 11)
    stat.wait[(10, 11)] = 5.0
    watch = _watch(clock, stat, [step])
    for _ in range(10):  # a busy but fed thread: it waits half the time
        clock.t += 0.05
        stat.wait[(10, 11)] += 0.025
        assert watch() is None
    found = None
    ticks = 0
    while found is None and ticks < 20:  # starved: it waits 97 % of the time
        clock.t += 0.05
        stat.wait[(10, 11)] += 0.0485
        found = watch()
        ticks += 1
    assert found is not None and found.startswith("cpu: the control step waited")
    assert ticks * 0.05 <= 0.3 + 0.05 + 1e-9, "found within a window (and a tick)"
    assert watch() is None, "once per window"


def test_a_gone_or_unwatched_thread_is_forgotten() -> None:
    clock, stat = FakeClock(), FakeSchedstat()
    threads = [Watched("vision worker", 20, 20)]
    watch = _watch(clock, stat, threads)
    assert watch() is None, "no schedstat: nothing to say"
    stat.wait[(20, 20)] = 0.0
    watch()
    threads.clear()  # the worker was replaced
    clock.t += 1.0
    stat.wait[(20, 20)] = 1.0
    assert watch() is None
    threads.append(Watched("vision worker", 20, 20))
    assert watch() is None, "its old samples were dropped: a new window starts"
