"""OffThread: the loop's thread hands a state over in constant time, the wrapped publisher sees
the newest state (older waiting ones superseded, none lost at the end), a failing publisher
does not end the worker, and close ends it."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np
import pytest

from server.offthread import OffThread
from server.state import LoopState


def state(step: int) -> LoopState:
    """A small state (OffThread only passes references on: each is told apart by identity)."""
    return LoopState(
        step=step,
        stamp=0.5 * step,
        mode="idle",
        fault=None,
        simulated=True,
        pose=np.zeros(3),
        pose_cov=np.eye(3),
        landmarks=(),
        trail=np.zeros((1, 3)),
        path=None,
        route=None,
        command=(0.0, 0.0),
        health={},
    )


STATES = [state(i) for i in range(50)]


@dataclass
class Slow:
    """A publisher that blocks on each state until released."""

    gate: threading.Event = field(default_factory=threading.Event)
    seen: list[object] = field(default_factory=list)
    threads: set[str] = field(default_factory=set)

    def publish(self, state: object) -> None:
        self.threads.add(threading.current_thread().name)
        self.gate.wait(5.0)
        self.seen.append(state)


def test_publish_returns_at_once_and_the_newest_state_wins() -> None:
    target = Slow()
    worker = OffThread("test-publisher", [target])
    try:
        t = time.perf_counter()
        for s in STATES:
            worker.publish(s)
        handover = time.perf_counter() - t
        assert handover < 0.05, handover  # 50 hand-overs while the target is blocked
        target.gate.set()
        assert worker.flush(5.0)
        assert target.seen[-1] is STATES[-1]  # the last one is always published
        assert len(target.seen) <= 2  # the one in progress, then the newest: the rest skipped
        assert target.threads == {"test-publisher"}
    finally:
        worker.close()


def test_a_failing_publisher_keeps_the_worker_alive(caplog: pytest.LogCaptureFixture) -> None:
    seen: list[object] = []

    class Flaky:
        def publish(self, state: object) -> None:
            seen.append(state)
            if state is STATES[0]:
                raise RuntimeError("viewer gone")

    worker = OffThread("flaky", [Flaky()])
    try:
        worker.publish(STATES[0])
        assert worker.flush(5.0)
        worker.publish(STATES[1])
        assert worker.flush(5.0)
        assert seen == STATES[:2]
        assert "viewer gone" in caplog.text
    finally:
        worker.close()


def test_close_ends_the_thread() -> None:
    worker = OffThread("closing", [Slow(gate=threading.Event())])
    worker.close()
    assert not any(t.name == "closing" for t in threading.enumerate())
    assert worker.flush(0.1)  # nothing left to wait for once closed


def test_publishers_run_in_the_order_they_were_added() -> None:
    order: list[tuple[str, object]] = []

    @dataclass
    class Named:
        name: str

        def publish(self, state: object) -> None:
            order.append((self.name, state))

    worker = OffThread("ordered", [Named("api")])
    try:
        worker.add(Named("view"))
        worker.publish(STATES[0])
        assert worker.flush(5.0)
        assert order == [("api", STATES[0]), ("view", STATES[0])]
    finally:
        worker.close()
