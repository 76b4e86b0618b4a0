"""The simulated clock: real time for the dashboard, or as fast as possible for tests.

In fast mode the clock holds a simulated time that only :meth:`SimClock.sleep_until` (or
:meth:`SimClock.advance`) moves: ``sleep_until(t)`` jumps to ``t`` at once and yields to the
event loop, so a loop of 0.5 s steps runs as fast as its work allows. Everything simulated
(physics, frames) is computed lazily up to ``now()`` when something asks, so fast mode costs only
the work the loop really does.
"""

from __future__ import annotations

import asyncio
import math
import time


class SimClock:
    """Implements :class:`hardware.interfaces.Clock`.

    ``realtime=True``: ``now()`` is the seconds since construction (monotonic) times ``rate``,
    plus ``start``; ``sleep_until`` waits for that time. ``realtime=False``: simulated time starts
    at ``start`` and moves only when the loop sleeps.
    """

    def __init__(self, realtime: bool = True, *, start: float = 0.0, rate: float = 1.0) -> None:
        if not (math.isfinite(start)):
            raise ValueError(f"SimClock start must be finite, got {start}")
        if not (rate > 0.0 and math.isfinite(rate)):
            raise ValueError(f"SimClock rate must be a positive number, got {rate}")
        self.realtime = realtime
        self.rate = rate
        self._start = start
        self._t = start
        self._wall0 = time.monotonic()

    def now(self) -> float:
        if self.realtime:
            return self._start + (time.monotonic() - self._wall0) * self.rate
        return self._t

    async def sleep_until(self, t: float) -> None:
        """Wait until clock time ``t`` (returns at once, after yielding, if ``t`` has passed)."""
        if not math.isfinite(t):
            raise ValueError(f"sleep_until needs a finite time, got {t}")
        if self.realtime:
            delay = (t - self.now()) / self.rate
            await asyncio.sleep(max(0.0, delay))
            return
        if t > self._t:
            self._t = t
        await asyncio.sleep(0)

    def advance(self, dt: float) -> float:
        """Fast mode only: move simulated time forward by ``dt`` (s) without a loop; new time."""
        if self.realtime:
            raise RuntimeError("advance() is for a fast-mode SimClock (realtime=False)")
        if not (dt >= 0.0 and math.isfinite(dt)):
            raise ValueError(f"advance needs a finite dt >= 0, got {dt}")
        self._t += dt
        return self._t
