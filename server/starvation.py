"""CPU starvation as the supervisor sees it: a thread of the loop (the step's thread, the vision
worker) that is ready to run but waits for a CPU most of the time, because other programs hold
the processor. Linux counts that wait per thread (``/proc/PID/task/TID/schedstat``, its second
field: nanoseconds spent runnable on a run queue); a thread that waited more than ``share`` of
the last ``window_s`` is starved, well before its stage misses its deadline.

A thread that sleeps (between steps, waiting for the worker) does not wait on a run queue, so
this counts only what the loop wanted to run and could not, and the loop watches only while a
stage of a step runs; sharing the CPU with other work (a build: a busy thread on a shared core
waits about half the time) stays below the share.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

# the window the wait is measured over: a full second, so that a busy moment of the machine (a
# browser drawing the 3D view, a build starting) is not a fault - a shorter starvation shows as a
# late stage, which the stages' deadlines and the frame shedding handle
STARVED_WINDOW_S = 1.0
# a thread that waited for a CPU more than this share of it is starved: it ran at a twentieth of
# its speed at most (a machine loaded 4 times over its cores leaves a busy thread waiting 3/4 of
# the time, and its steps late, which the stages' deadlines see)
STARVED_SHARE = 0.95


@dataclass(frozen=True)
class Watched:
    """A thread to watch: what it is (for the message), its process and thread ids."""

    name: str
    pid: int
    tid: int


def run_queue_wait_s(pid: int, tid: int) -> float | None:
    """Seconds thread ``tid`` of process ``pid`` has waited for a CPU so far (None: gone, or
    no schedstat on this system)."""
    try:
        with open(f"/proc/{pid}/task/{tid}/schedstat", encoding="ascii") as fh:
            return int(fh.read().split()[1]) / 1e9
    except (OSError, IndexError, ValueError):
        return None


@dataclass
class StarvationWatch:
    """A supervisor watch (call it every tick): the first watched thread that waited for a CPU
    more than ``share`` of the last ``window_s`` gives the fault, once per window."""

    threads: Callable[[], list[Watched]]
    window_s: float = STARVED_WINDOW_S
    share: float = STARVED_SHARE
    read: Callable[[int, int], float | None] = run_queue_wait_s
    clock: Callable[[], float] = time.monotonic
    _samples: dict[tuple[int, int], deque[tuple[float, float]]] = field(default_factory=dict)

    def __call__(self) -> str | None:
        now = self.clock()
        watched = self.threads()
        keys = {(w.pid, w.tid) for w in watched}
        for key in [k for k in self._samples if k not in keys]:
            del self._samples[key]  # a thread no longer watched (a replaced worker)
        found: str | None = None
        for w in watched:
            wait = self.read(w.pid, w.tid)
            if wait is None:
                continue
            samples = self._samples.setdefault((w.pid, w.tid), deque())
            samples.append((now, wait))
            while len(samples) > 2 and now - samples[1][0] >= self.window_s:
                samples.popleft()  # the oldest kept is the newest at least a window old
            t0, wait0 = samples[0]
            span = now - t0
            if found is None and span >= self.window_s and (wait - wait0) > self.share * span:
                found = starved_fault(w.name, (wait - wait0) / span, span)
                samples.clear()
        return found


def starved_fault(name: str, share: float, span_s: float) -> str:
    """The dashboard's message (the share is read at tick times a little apart from the kernel's
    count: shown at most 100 %)."""
    return (
        f"cpu: the {name} waited for a CPU {100 * min(share, 1.0):.0f} % of the last "
        f"{span_s:.2f} s "
        "(other programs hold the processor); motors stopped. Stop what loads the CPU, then "
        "clear the fault to drive again"
    )
