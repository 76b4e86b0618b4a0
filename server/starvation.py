"""CPU starvation as the supervisor sees it: a thread of the loop (the step's thread, the vision
worker) that wants to run but waits for a CPU most of that time, because other programs hold the
processor. Linux counts both per thread (``/proc/PID/task/TID/schedstat``: nanoseconds run, and
nanoseconds spent runnable on a run queue); a thread that waited more than ``share`` of the time
it wanted the CPU (run + wait) is starved, well before its stage misses its deadline.

The kernel adds a wait to the count when the waiting thread gets the CPU, so the count comes in
lumps: a thread kept off the CPU for half a second shows that half second at once when it runs
again (and nothing before). A thread seen runnable (state R in ``/proc/PID/task/TID/status``)
at every look for a while, that did not go to sleep meanwhile and hardly ran, is starved now,
without that lump.

The share is of the thread's *demand*, not of the wall time: a thread asleep (between steps,
waiting for the worker) neither runs nor waits, so it dilutes nothing, and a loop whose step
thread hands each frame to its worker and sleeps is seen starved as soon as the one that works
is. Sharing the CPU with other work stays below the share (a busy thread on a core shared with
one other waits half the time it wants, with two others two thirds: ``pi-core --share 3``).

Two answers: a thread starved over its last ``hold_demand_s`` of demand (counted within the
last ``hold_window_s``), a step more than ``late_limit_s`` late to start, or the supervisor
itself asking more than ``tick_limit_s`` after its last look (it was kept waiting: for the
interpreter lock, held by a loop thread that waits for a CPU, or for a CPU), *holds* the car
(the motors stop at once and the car stands until the step is on time and every watched thread
that ran within the last hold window waited less than ``release_share`` of what it wanted
there, then drives on by itself: a busy moment of the machine costs a pause, not a fault);
starved over a whole ``window_s`` (wanting the CPU most of it) it is a *fault* (a person clears
it).
"""

from __future__ import annotations

import os
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

# the window the fault is judged over: a full second, so that a busy moment of the machine (a
# browser drawing the 3D view, a build starting) is not a fault but at most a hold
STARVED_WINDOW_S = 1.0
# a thread that waited for a CPU more than this share of the time it wanted one is starved: it
# ran at a twentieth of its speed at most (a machine loaded 4 times over its cores leaves a busy
# thread waiting 3/4 of the time, and its steps late, which the stages' deadlines see)
STARVED_SHARE = 0.95
# a fault needs the thread to have wanted the CPU this share of the window: it was starved the
# whole time, not a moment of it (a moment is a hold)
FAULT_DEMAND_SHARE = 0.8
# the hold judges a thread by its last HOLD_DEMAND_S of demand within HOLD_WINDOW_S: a thread
# starved from some moment on is held a tenth of a second later (the car then stops within the
# issue's half second of a starvation starting, also when the step was asleep meanwhile). A
# machine loaded so that the loop runs at a twentieth of its speed for that long holds the car
# too (a browser starting beside a test run can): the car would not keep its period either
HOLD_WINDOW_S = 0.25
HOLD_DEMAND_S = 0.1
# the hold ends once every watched thread that ran within the last hold window waited less than
# this share of what it wanted there: it gets a fifth of a CPU at least, and a step (60 ms of CPU
# on a Pi-class core, in a 0.5 s period) fits its period again; a thread that did not run tells
# nothing (asleep, or kept off the CPU with its wait not counted yet)
RELEASE_SHARE = 0.8

# a step this late to start (its deadline passed, its thread not running it yet) holds the car
# too: a starvation that begins while the loop sleeps between steps shows in no thread's count
# until one runs again, but the step that cannot start is seen (10 times the start lateness a
# Pi-class core shows at p99)
LATE_START_S = 0.1

# the supervisor itself this late to look again (its tick is 20 ms) holds the car as well: its
# thread, at a higher priority, was kept waiting for the interpreter lock by a loop thread that
# holds it while it waits for a CPU (or for the CPU itself). That is the starvation seen first
# hand, at once, where the other counts show it only once the starved thread runs again: the
# evidence would come a second wait later
LATE_TICK_S = 0.1

# the hold's handler: the reason when a hold starts, None when it ends
Hold = Callable[[str | None], None]
# a thread's schedstat: (seconds run, seconds waited for a CPU) so far
Schedstat = tuple[float, float]
# a thread's state: (runnable now, times it went to sleep so far)
RunState = tuple[bool, int]


@dataclass(frozen=True)
class Watched:
    """A thread to watch: what it is (for the message), its process and thread ids. A
    ``probe`` wants little CPU but often (a heartbeat, at the loop's priority): its demand is
    too small to judge by its share, so only being runnable without running holds for it (and
    it does not hold up a release); it shows a starvation that begins while the loop sleeps."""

    name: str
    pid: int
    tid: int
    probe: bool = False


def run_and_wait_s(pid: int, tid: int) -> Schedstat | None:
    """(seconds run, seconds waited for a CPU) by thread ``tid`` of process ``pid`` so far
    (None: gone, or no schedstat on this system)."""
    raw = _read_proc(f"/proc/{pid}/task/{tid}/schedstat")
    if raw is None:
        return None
    fields = raw.split()
    try:
        return int(fields[0]) / 1e9, int(fields[1]) / 1e9
    except (IndexError, ValueError):
        return None


def _read_proc(path: str) -> bytes | None:
    """A small /proc file's bytes (None: gone or unreadable). Unbuffered, without a text layer:
    the supervisor reads a few of these every tick."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None
    try:
        return os.read(fd, 8192)
    except OSError:
        return None
    finally:
        os.close(fd)


def run_state(pid: int, tid: int) -> RunState | None:
    """Whether thread ``tid`` of process ``pid`` is running or waiting for a CPU now (state R),
    and how often it has gone to sleep so far (its voluntary context switches), from
    ``/proc/PID/task/TID/status`` (None: gone, or no such file on this system)."""
    raw = _read_proc(f"/proc/{pid}/task/{tid}/status")
    if raw is None:
        return None
    state = raw.partition(b"\nState:")[2].split(maxsplit=1)
    switches = raw.partition(b"\nvoluntary_ctxt_switches:")[2].split(maxsplit=1)
    try:
        return state[0] == b"R", int(switches[0])
    except (IndexError, ValueError):
        return None


@dataclass(frozen=True)
class _Demand:
    """What a thread wanted of the CPU over a span: seconds run, seconds wanted (run + wait),
    the share of it waited."""

    span_s: float
    ran_s: float
    wanted_s: float
    share: float


def _demand_since(
    samples: deque[tuple[float, float, float]], now: float, run: float, wait: float, span_s: float
) -> _Demand | None:
    """The demand since the newest sample at least ``span_s`` old (None: none is)."""
    for t, run0, wait0 in reversed(samples):
        if now - t >= span_s:
            return _demand(now - t, run - run0, wait - wait0)
    return None


def _last_demand(
    samples: deque[tuple[float, float, float]],
    now: float,
    run: float,
    wait: float,
    wanted_s: float,
    within_s: float,
) -> _Demand | None:
    """The demand since the newest sample after which the thread wanted at least ``wanted_s``
    of the CPU, looking back ``within_s`` at most (None: it wanted less in that time)."""
    for t, run0, wait0 in reversed(samples):
        if now - t > within_s:
            return None
        if (run - run0) + (wait - wait0) >= wanted_s:
            return _demand(now - t, run - run0, wait - wait0)
    return None


def _demand(span_s: float, ran_s: float, waited_s: float) -> _Demand:
    wanted = ran_s + waited_s
    return _Demand(span_s, ran_s, wanted, waited_s / wanted if wanted > 0 else 0.0)


@dataclass
class StarvationWatch:
    """A supervisor watch (call it every tick): the first watched thread starved over the last
    ``window_s`` gives the fault, once per window. With ``hold``, a thread starved over the last
    ``hold_window_s`` starts a hold (``hold(reason)``), which ends (``hold(None)``) once the
    watched threads are fed again (see the module's docstring)."""

    threads: Callable[[], list[Watched]]
    window_s: float = STARVED_WINDOW_S
    share: float = STARVED_SHARE
    read: Callable[[int, int], Schedstat | None] = run_and_wait_s
    clock: Callable[[], float] = time.monotonic
    hold: Hold | None = None
    hold_window_s: float = HOLD_WINDOW_S
    hold_demand_s: float = HOLD_DEMAND_S
    release_share: float = RELEASE_SHARE
    # how late the next step is to start (s; 0 while none is due): a late one holds too
    late_s: Callable[[], float] | None = None
    late_limit_s: float = LATE_START_S
    # the longest gap between two calls (the supervisor's ticks) that is not a hold (None: the
    # calls' spacing is not judged, e.g. a watch asked by hand)
    tick_limit_s: float | None = None
    # a thread's state now (None: not known; see run_state): a thread seen runnable at every
    # look over ``hold_demand_s`` that never went to sleep meanwhile and ran less than
    # ``1 - share`` of it is starved now, before the kernel counts its wait (which it does only
    # once the thread runs again). A thread that sleeps and wakes in step with the looks is
    # runnable at every look too, but it goes to sleep in between: not starved
    runnable: Callable[[int, int], RunState | None] | None = None
    _last_call: float | None = None
    # per thread, while every look saw it runnable and awake: (time, run seconds) of those looks,
    # and its count of sleeps then
    _runnable_since: dict[tuple[int, int], tuple[deque[tuple[float, float]], int]] = field(
        default_factory=dict
    )
    _samples: dict[tuple[int, int], deque[tuple[float, float, float]]] = field(default_factory=dict)
    _holding: bool = False

    def __call__(self) -> str | None:
        now = self.clock()
        gap = 0.0 if self._last_call is None else now - self._last_call
        self._last_call = now
        watched = self.threads()
        keys = {(w.pid, w.tid) for w in watched}
        for key in [k for k in self._samples if k not in keys]:
            del self._samples[key]  # a thread no longer watched (a replaced worker)
        for key in [k for k in self._runnable_since if k not in keys]:
            del self._runnable_since[key]
        found: str | None = None
        recent: list[tuple[str, _Demand | None, _Demand | None]] = []  # (name, onset, lately)
        for w in watched:
            if w.probe:  # most probes sleep most of the time: their state is read first
                recent.append((w.name, self._probe(w, now), None))
                continue
            stat = self.read(w.pid, w.tid)
            if stat is None:
                continue
            run, wait = stat
            samples = self._samples.setdefault((w.pid, w.tid), deque())
            samples.append((now, run, wait))
            while len(samples) > 2 and now - samples[1][0] >= self.window_s:
                samples.popleft()  # the oldest kept is the newest at least a window old
            within = self.hold_window_s
            onset = self._kept_waiting((w.pid, w.tid), now, run)
            recent.append(
                (
                    w.name,
                    onset or _last_demand(samples, now, run, wait, self.hold_demand_s, within),
                    _demand_since(samples, now, run, wait, within),
                )
            )
            long = _demand_since(samples, now, run, wait, self.window_s)
            if (
                found is None
                and long is not None
                and self._starved(long, FAULT_DEMAND_SHARE * self.window_s)
            ):
                found = starved_fault(w.name, long)
                samples.clear()
        self._decide_hold(recent, gap)
        return found

    def _probe(self, w: Watched, now: float) -> _Demand | None:
        """A probe's demand if it is starved now (see :meth:`_kept_waiting`)."""
        key = (w.pid, w.tid)
        state = self.runnable(*key) if self.runnable is not None else None
        if state is None or not state[0]:
            self._runnable_since.pop(key, None)
            return None
        stat = self.read(*key)
        return None if stat is None else self._kept_waiting(key, now, stat[0], state)

    def _kept_waiting(
        self, key: tuple[int, int], now: float, run: float, state: RunState | None = None
    ) -> _Demand | None:
        """The demand over the last ``hold_demand_s`` (at least) of a thread runnable at every
        look there and never asleep between, if it was starved (its wait taken as the time it
        did not run: the kernel has not counted it yet); None otherwise. ``state``: its state,
        if read already."""
        if state is None and self.runnable is not None:
            state = self.runnable(*key)
        if state is None or not state[0]:
            self._runnable_since.pop(key, None)
            return None
        kept = self._runnable_since.get(key)
        if kept is None or kept[1] != state[1]:  # it slept since: a new stretch awake
            kept = (deque(), state[1])
            self._runnable_since[key] = kept
        looks = kept[0]
        looks.append((now, run))
        while len(looks) > 2 and now - looks[1][0] >= self.hold_demand_s:
            looks.popleft()  # the oldest kept is the newest at least hold_demand_s old
        since, run0 = looks[0]
        span = now - since
        if span < self.hold_demand_s:
            return None
        ran = max(run - run0, 0.0)
        demand = _demand(span, ran, max(span - ran, 0.0))
        return demand if demand.share > self.share else None

    def restart(self) -> None:
        """The calls begin again (the supervisor starts): the time since the last is no gap."""
        self._last_call = None

    def _starved(self, demand: _Demand, at_least_s: float) -> bool:
        return demand.wanted_s >= at_least_s and demand.share > self.share

    def _decide_hold(
        self, recent: list[tuple[str, _Demand | None, _Demand | None]], gap_s: float
    ) -> None:
        """Start a hold on a thread starved over its last ``hold_demand_s`` of demand, a step
        late to start or a late call (``gap_s`` since the last); end it once every thread that
        wanted the CPU lately got it and nothing is late (nothing to judge by: the hold
        stands)."""
        if self.hold is None:
            return
        late = self.late_s() if self.late_s is not None else 0.0
        tick_late = self.tick_limit_s is not None and gap_s > self.tick_limit_s
        if not self._holding:
            starved = [(n, d) for n, d, _ in recent if d is not None and d.share > self.share]
            if starved:
                self._holding = True
                self.hold(held_message(*starved[0]))
            elif late > self.late_limit_s:
                self._holding = True
                self.hold(late_message(late))
            elif tick_late:
                self._holding = True
                self.hold(kept_waiting_message(gap_s))
            return
        judged = [d for _, _, d in recent if d is not None and d.ran_s > 0]
        if (
            not tick_late
            and late <= self.late_limit_s
            and judged
            and all(d.share < self.release_share for d in judged)
        ):
            self._holding = False
            self.hold(None)


def _share(name: str, demand: _Demand) -> str:
    # the share is read at tick times a little apart from the kernel's count: at most 100 %
    return f"cpu: the {name} waited for a CPU {100 * min(demand.share, 1.0):.0f} % of the"


def starved_fault(name: str, demand: _Demand) -> str:
    """The dashboard's message for a starvation that lasted."""
    return (
        f"{_share(name, demand)} {demand.wanted_s:.2f} s it wanted to run in the last "
        f"{demand.span_s:.2f} s (other programs hold the processor); motors stopped. Stop what "
        "loads the CPU, then clear the fault to drive again"
    )


def held_message(name: str, demand: _Demand) -> str:
    """The dashboard's message while the car is held for a starved thread."""
    return (
        f"{_share(name, demand)} {demand.wanted_s:.2f} s it last wanted to run (other programs "
        "hold the processor); motors stopped, the car stands until the CPU is free again and "
        "then drives on"
    )


def late_message(late_s: float) -> str:
    """The dashboard's message while the car is held for a step that could not start."""
    return (
        f"cpu: the control step is {late_s:.2f} s late to start (other programs hold the "
        "processor, or the service is held up); motors stopped, the car stands until the CPU "
        "is free again and then drives on"
    )


def kept_waiting_message(gap_s: float) -> str:
    """The dashboard's message while the car is held for a supervisor kept waiting."""
    return (
        f"cpu: the supervisor was kept waiting {gap_s:.2f} s to look at the car (other programs "
        "hold the processor); motors stopped, the car stands until the CPU is free again and "
        "then drives on"
    )
