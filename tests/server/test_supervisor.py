"""The supervisor: a stage past its deadline is reported once per step with its name, watches are
asked every check, a broken watch does not end the others; its thread acts within ticks. And the
CPU starvation watch, on a fake schedstat."""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable

import pytest

from server.starvation import (
    HOLD_DEMAND_S,
    HOLD_WINDOW_S,
    LATE_TICK_S,
    RunState,
    StarvationWatch,
    Watched,
    run_state,
)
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
    """Run and wait seconds per (pid, tid), moved by hand."""

    def __init__(self) -> None:
        self.stat: dict[tuple[int, int], tuple[float, float]] = {}

    def __call__(self, pid: int, tid: int) -> tuple[float, float] | None:
        return self.stat.get((pid, tid))

    def start(self, key: tuple[int, int]) -> None:
        self.stat[key] = (3.0, 5.0)

    def want(self, key: tuple[int, int], seconds: float, waiting: float) -> None:
        """``key`` wanted the CPU for ``seconds`` and waited ``waiting`` of that time."""
        run, wait = self.stat[key]
        self.stat[key] = (run + (1 - waiting) * seconds, wait + waiting * seconds)


STEP = ("control step", 10, 11)
KEY = (10, 11)
TICK = 0.02


def _watch(
    clock: FakeClock, stat: FakeSchedstat, threads: list[Watched], held: list[str | None]
) -> StarvationWatch:
    return StarvationWatch(lambda: threads, read=stat, clock=clock, hold=held.append)


def _ticks(
    watch: StarvationWatch,
    clock: FakeClock,
    stat: FakeSchedstat,
    waiting: float | None,
    until: Callable[[], bool],
    limit: int = 200,
) -> tuple[int, list[str]]:
    """Ticks (the thread wanting the CPU all the time at ``waiting``; None: asleep) until
    ``until()``: (ticks taken, faults found)."""
    found: list[str] = []
    ticks = 0
    while not until() and ticks < limit:
        clock.t += TICK
        if waiting is not None:
            stat.want(KEY, TICK, waiting)
        reason = watch()
        if reason is not None:
            found.append(reason)
        ticks += 1
    return ticks, found


def test_a_fed_or_sleeping_thread_is_not_starved() -> None:
    clock, stat = FakeClock(), FakeSchedstat()
    held: list[str | None] = []
    stat.start(KEY)
    watch = _watch(clock, stat, [Watched(*STEP)], held)
    # busy on a core shared three ways (pi-core --share 3): it waits 2/3 of what it wants
    assert _ticks(watch, clock, stat, 2 / 3, lambda: False, 100) == (100, [])
    assert _ticks(watch, clock, stat, None, lambda: False, 100) == (100, []), "asleep"
    assert held == []


def test_a_starved_thread_holds_at_once_and_is_a_fault_after_a_window() -> None:
    clock, stat = FakeClock(), FakeSchedstat()
    held: list[str | None] = []
    stat.start(KEY)
    watch = _watch(clock, stat, [Watched(*STEP)], held)
    _ticks(watch, clock, stat, None, lambda: False, 20)  # asleep a while (between steps)
    ticks, found = _ticks(watch, clock, stat, 0.99, lambda: bool(held))
    assert found == [] and ticks * TICK <= HOLD_DEMAND_S + TICK + 1e-9, "held: 0.1 s of demand"
    assert (held[0] or "").startswith("cpu: the control step waited for a CPU 99 % of the")
    assert "drives on" in (held[0] or "")
    ticks, found = _ticks(watch, clock, stat, 0.99, lambda: False, 50)
    assert len(found) == 1 and found[0].startswith("cpu: the control step waited")
    assert "clear the fault" in found[0] and len(held) == 1, "held once"
    _, again = _ticks(watch, clock, stat, 0.99, lambda: False, 25)
    assert again == [], "once per window"


def test_a_hold_ends_when_the_thread_is_fed_again() -> None:
    clock, stat = FakeClock(), FakeSchedstat()
    held: list[str | None] = []
    stat.start(KEY)
    watch = _watch(clock, stat, [Watched(*STEP)], held)
    _ticks(watch, clock, stat, 0.99, lambda: bool(held))
    assert _ticks(watch, clock, stat, None, lambda: False, 30)[1] == [] and len(held) == 1, (
        "asleep: nothing to judge by, the hold stands"
    )
    _ticks(watch, clock, stat, 0.9, lambda: False, 30)
    assert len(held) == 1, "it runs, but at a tenth of its speed: the hold stands"
    ticks, _ = _ticks(watch, clock, stat, 0.05, lambda: len(held) == 2)
    assert held[1] is None and ticks * TICK <= HOLD_WINDOW_S + TICK + 1e-9


def test_a_gone_or_unwatched_thread_is_forgotten() -> None:
    clock, stat = FakeClock(), FakeSchedstat()
    held: list[str | None] = []
    threads = [Watched("vision worker", *KEY)]
    watch = _watch(clock, stat, threads, held)
    assert watch() is None, "no schedstat: nothing to say"
    stat.start(KEY)
    watch()
    threads.clear()  # the worker was replaced
    clock.t += 1.0
    stat.want(KEY, 1.0, 1.0)
    assert watch() is None
    threads.append(Watched("vision worker", *KEY))
    assert watch() is None and held == [], "its old samples were dropped: a new window starts"


def test_a_hold_ends_for_a_thread_that_wants_little_and_gets_it() -> None:
    clock, stat = FakeClock(), FakeSchedstat()
    held: list[str | None] = []
    stat.start(KEY)
    watch = _watch(clock, stat, [Watched(*STEP)], held)
    _ticks(watch, clock, stat, 0.99, lambda: bool(held))
    periods = 0
    while len(held) == 1 and periods < 4:  # a quick step: 20 ms of CPU, hardly waited, per 0.5 s
        _ticks(watch, clock, stat, 0.1, lambda: False, 1)
        _ticks(watch, clock, stat, None, lambda: False, 24)
        periods += 1
    assert held[1:] == [None] and periods <= 2, "released within a period or two"


def test_a_step_late_to_start_holds_until_it_runs_on_time() -> None:
    clock, stat = FakeClock(), FakeSchedstat()
    held: list[str | None] = []
    late = [0.0]
    stat.start(KEY)
    watch = StarvationWatch(
        lambda: [Watched(*STEP)], read=stat, clock=clock, hold=held.append, late_s=lambda: late[0]
    )
    late[0] = 0.08  # late, but within the limit: a busy moment
    _ticks(watch, clock, stat, None, lambda: False, 5)
    assert held == []
    late[0] = 0.12  # the thread asleep (its wait not counted yet), the step not started
    _ticks(watch, clock, stat, None, lambda: False, 1)
    assert len(held) == 1 and (held[0] or "").startswith("cpu: the control step is 0.12 s late")
    _ticks(watch, clock, stat, 0.05, lambda: False, 5)
    assert len(held) == 1, "still late: the hold stands though the thread is fed"
    late[0] = 0.0  # the step started
    _ticks(watch, clock, stat, 0.05, lambda: len(held) == 2, 20)
    assert held[1:] == [None]


def _tick_watch(clock: FakeClock, stat: FakeSchedstat, held: list[str | None]) -> StarvationWatch:
    return StarvationWatch(
        lambda: [Watched(*STEP)],
        read=stat,
        clock=clock,
        hold=held.append,
        tick_limit_s=LATE_TICK_S,
    )


def test_the_supervisor_kept_waiting_holds_at_once_before_any_thread_shows_it() -> None:
    """The supervisor's own late look is the first evidence: the starved thread holding the
    interpreter lock has not run since, so its wait is not counted yet."""
    clock, stat = FakeClock(), FakeSchedstat()
    held: list[str | None] = []
    stat.start(KEY)
    watch = _tick_watch(clock, stat, held)
    _ticks(watch, clock, stat, 0.05, lambda: False, 10)
    clock.t += 0.09  # a late look within the limit: a busy moment
    watch()
    assert held == []
    clock.t += 0.23  # kept waiting; the step thread's schedstat shows nothing new yet
    watch()
    assert len(held) == 1 and (held[0] or "").startswith(
        "cpu: the supervisor was kept waiting 0.23 s"
    )
    _ticks(watch, clock, stat, 0.05, lambda: len(held) == 2, 20)
    assert held[1:] == [None], "released once the looks are on time and the thread is fed"


def test_a_restarted_supervisor_is_not_held_for_the_time_it_did_not_run() -> None:
    clock, stat = FakeClock(), FakeSchedstat()
    held: list[str | None] = []
    stat.start(KEY)
    watch = _tick_watch(clock, stat, held)
    _ticks(watch, clock, stat, 0.05, lambda: False, 5)
    clock.t += 30.0
    watch.restart()
    _ticks(watch, clock, stat, 0.05, lambda: False, 5)
    assert held == []


def test_without_a_tick_limit_the_spacing_of_calls_is_not_judged() -> None:
    clock, stat = FakeClock(), FakeSchedstat()
    held: list[str | None] = []
    stat.start(KEY)
    watch = _watch(clock, stat, [Watched(*STEP)], held)
    clock.t += 5.0
    stat.want(KEY, 0.01, 0.0)
    watch()
    assert held == []


def _state_watch(
    clock: FakeClock,
    stat: FakeSchedstat,
    held: list[str | None],
    threads: list[Watched],
    runnable: Callable[[int, int], RunState | None],
) -> StarvationWatch:
    """A watch that also reads each thread's state (``runnable``, faked: runnable now, sleeps
    so far)."""
    return StarvationWatch(
        lambda: threads, read=stat, clock=clock, hold=held.append, runnable=runnable
    )


def test_a_thread_runnable_at_every_look_that_hardly_runs_holds_before_its_wait_is_counted() -> (
    None
):
    """The kernel counts a wait only when the thread runs again; seen runnable (state R) at
    every look while its run time stands still, it is starved now."""
    clock, stat = FakeClock(), FakeSchedstat()
    held: list[str | None] = []
    runnable = [True]
    stat.start(KEY)
    watch = _state_watch(clock, stat, held, [Watched(*STEP)], lambda p, t: (runnable[0], 7))
    _ticks(watch, clock, stat, 0.05, lambda: False, 10)  # runnable and running: fed
    assert held == []
    ticks, _ = _ticks(watch, clock, stat, None, lambda: bool(held), 20)  # runnable, not running
    assert len(held) == 1 and (held[0] or "").startswith("cpu: the control step waited for a CPU")
    assert ticks * TICK <= HOLD_DEMAND_S + 2 * TICK, "held a tenth of a second after the onset"


def test_a_thread_asleep_between_looks_is_not_judged_by_its_state() -> None:
    clock, stat = FakeClock(), FakeSchedstat()
    held: list[str | None] = []
    seen = iter([(True, 1), (False, 2)] * 100)  # runnable at every other look: asleep between
    stat.start(KEY)
    watch = _state_watch(clock, stat, held, [Watched(*STEP)], lambda pid, tid: next(seen))
    _ticks(watch, clock, stat, None, lambda: False, 50)
    assert held == []


def test_a_probe_starved_between_steps_holds_and_does_not_hold_up_the_release() -> None:
    """A heartbeat wants little CPU (its share tells nothing), but runnable at every look
    without running it shows a starvation while the loop's threads sleep."""
    clock, stat = FakeClock(), FakeSchedstat()
    held: list[str | None] = []
    beat = (10, 12)
    runnable = {beat: False}
    stat.start(KEY)
    stat.start(beat)
    threads = [Watched(*STEP), Watched("vision worker", *beat, probe=True)]
    watch = _state_watch(clock, stat, held, threads, lambda p, t: (runnable.get((p, t), False), 3))
    _ticks(watch, clock, stat, None, lambda: False, 10)  # all asleep
    runnable[beat] = True  # the beat's timer fired; it gets no CPU
    ticks, _ = _ticks(watch, clock, stat, None, lambda: bool(held), 20)
    assert len(held) == 1 and (held[0] or "").startswith("cpu: the vision worker waited")
    assert ticks * TICK <= HOLD_DEMAND_S + 2 * TICK
    runnable[beat] = False  # it ran: a tiny demand, mostly waited, as a sleeper's wake-up is
    stat.stat[beat] = (stat.stat[beat][0] + 0.0001, stat.stat[beat][1] + 0.12)
    _ticks(watch, clock, stat, 0.05, lambda: len(held) == 2, 30)
    assert held[1:] == [None], "released on the step thread's share, not the probe's"


def test_a_thread_that_sleeps_and_wakes_in_step_with_the_looks_is_not_starved() -> None:
    """A thread woken at each of the supervisor's ticks (a poll of the same period) is
    runnable at every look and runs a little each period, but it goes to sleep in between:
    measured live (a 20 ms poll in the service's event loop held the car again and again)."""
    clock, stat = FakeClock(), FakeSchedstat()
    held: list[str | None] = []
    sleeps = [0]

    def state(pid: int, tid: int) -> RunState:
        sleeps[0] += 1  # it slept since the last look
        return True, sleeps[0]

    stat.start(KEY)
    watch = _state_watch(clock, stat, held, [Watched("service thread", *KEY, probe=True)], state)
    for _ in range(50):
        clock.t += TICK
        stat.want(KEY, 0.0002, 0.0)  # 0.2 ms of work a period, then asleep
        watch()
    assert held == []


def test_run_state_reads_this_threads_state_and_its_sleeps() -> None:
    pid = os.getpid()
    me = run_state(pid, threading.get_native_id())
    assert me is not None and me[0], "this thread is running as it reads"
    done = threading.Event()
    other = threading.Thread(target=done.wait)
    other.start()
    try:
        time.sleep(0.05)
        assert other.native_id is not None
        first = run_state(pid, other.native_id)
        assert first is not None and not first[0], "asleep on the event"
    finally:
        done.set()
        other.join()
    assert run_state(pid, 2**22 + 7) is None, "no such thread"
