"""The step's supervisor: a thread outside the step that stops the motors, within a tick, when a
stage of the step (perception, core, actuation, publish) runs past its deadline, or when one of
its watches (the vision worker's heartbeat, the camera's frames, the drive's fault, the CPU)
reports a fault, instead of at the end of a step that may never end.

The decision is a pure function of the time (:meth:`Supervisor.check`, tested with a fake
clock); the thread only calls it every ``tick_s`` and hands what it finds to ``on_fault``. A
stage's miss is reported once (per step); a watch is asked every tick and decides itself what to
report (``on_fault`` ignores a fault while the car is already in one).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

log = logging.getLogger(__name__)

SUPERVISOR_TICK_S = 0.02  # how often the supervisor looks: the stop comes at most this late
# the supervisor's thread asks for this nice value (it needs little CPU, and needs it on time
# when other programs hog the processor); without the right (CAP_SYS_NICE) it keeps its own
SUPERVISOR_NICE = -10
# a stage's deadline is checked with this much grace over the stage's own timeout, if it has one
# (the vision worker's deadline), so that the stage's own handling acts first
STAGE_GRACE_S = 0.1

Watch = Callable[[], "str | None"]


@dataclass(frozen=True)
class _Running:
    stage: str
    step: int
    started: float
    limit_s: float


def stage_fault(stage: str, step: int, took_s: float, limit_s: float) -> str:
    """The dashboard's message for a stage that missed its deadline."""
    return (
        f"supervisor: the {stage} stage of step {step} has run {took_s:.2f} s, past its "
        f"deadline of {limit_s:.2f} s; motors stopped (clear the fault to drive again)"
    )


class Supervisor:
    """Deadlines per stage (``deadlines``: stage name -> seconds) and watches, checked from a
    thread of its own (:meth:`start`) or by hand (:meth:`check`)."""

    def __init__(
        self,
        deadlines: Mapping[str, float],
        on_fault: Callable[[str], None],
        watches: Sequence[Watch] = (),
        clock: Callable[[], float] = time.monotonic,
        tick_s: float = SUPERVISOR_TICK_S,
    ) -> None:
        bad = {k: v for k, v in deadlines.items() if not v > 0}
        if bad:
            raise ValueError(f"stage deadlines must be > 0 s, got {bad}")
        self.deadlines = dict(deadlines)
        self.on_fault = on_fault
        self.watches = list(watches)
        self.clock = clock
        self.tick_s = tick_s
        self._running: _Running | None = None
        self._reported: tuple[str, int] | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.missed = 0  # stage deadlines missed so far

    # -- the step tells it where it is (the step's thread) ---------------------------------------
    def begin(self, stage: str, step: int) -> None:
        """``stage`` of step ``step`` starts now (KeyError for a stage without a deadline)."""
        self._running = _Running(stage, step, self.clock(), self.deadlines[stage])

    def end(self) -> None:
        self._running = None

    @property
    def native_id(self) -> int | None:
        """The supervisor's thread id while it runs (the CPU watch leaves it out: it runs at a
        higher priority, and it is the one that looks)."""
        thread = self._thread
        return None if thread is None else thread.native_id

    @property
    def stage(self) -> str | None:
        """The stage running now, if one is."""
        running = self._running
        return None if running is None else running.stage

    # -- the decision ----------------------------------------------------------------------------
    def check(self) -> list[str]:
        """What is wrong now: a stage past its deadline (once per stage and step), then what
        the watches report. Never raises: a watch that fails is logged and skipped."""
        found: list[str] = []
        running = self._running  # one read: the step's thread replaces it meanwhile
        if running is not None:
            took = self.clock() - running.started
            key = (running.stage, running.step)
            if took > running.limit_s and self._reported != key:
                self._reported = key
                self.missed += 1
                found.append(stage_fault(running.stage, running.step, took, running.limit_s))
        for watch in self.watches:
            try:
                reason = watch()
            except Exception:  # a broken watch must not end the supervision of the others
                log.exception("supervisor: watch %r failed", watch)
                continue
            if reason is not None:
                found.append(reason)
        return found

    # -- the thread ------------------------------------------------------------------------------
    def start(self) -> None:
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="picar-supervisor", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=1.0)

    def _run(self) -> None:
        _raise_priority()
        while not self._stop.wait(self.tick_s):
            for reason in self.check():
                try:
                    self.on_fault(reason)
                except Exception:  # keep watching whatever the handler did
                    log.exception("supervisor: handling %r failed", reason)


def _raise_priority() -> None:
    """This thread at SUPERVISOR_NICE, if allowed (Linux: a thread's nice value is its own)."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), SUPERVISOR_NICE)
    except (OSError, AttributeError) as exc:  # no CAP_SYS_NICE, or no setpriority
        log.info("supervisor: keeps the default priority (%s)", exc)
