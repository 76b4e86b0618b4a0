"""Manual drive: a normalised stick turned into a drive command within the limits, the dead-man
rule that lets each command live only :data:`COMMAND_LIFETIME_S`, and the timer that stops the
car between the loop's steps when no newer command came.

A stick is ``(throttle, steering)``, each in [-1, 1]: throttle +1 is the manual speed limit
forward (``navigation.manual_max_speed``, never above the car's own top speed), -1 the same
backwards; steering +1 is the car's full steering to the left (REP-103: counter-clockwise),
-1 to the right. Every command then passes the collision guard like any other mode's
(:meth:`server.navigator.Navigator.guard`), which may slow, bend or stop it.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from navigation.command import DriveCommand

log = logging.getLogger(__name__)

COMMAND_LIFETIME_S = 0.4  # the dead-man rule: a manual command drives this long, then stops
SEND_PERIOD_S = 0.1  # how often the dashboard sends a held stick (well inside the lifetime)
STICK_LIMIT = 1.0  # |throttle| and |steering| of a normalised stick
MANUAL_MAX_SPEED = 0.2  # m/s, navigation.manual_max_speed's default
DEAD_MAN_STOP = (
    f"manual drive stopped: no command for {COMMAND_LIFETIME_S:.1f} s "
    "(hold a key or the stick to drive)"
)


@dataclass(frozen=True)
class ManualLimits:
    """The fastest a manual command drives (m/s, either way) and its full steering (rad)."""

    max_speed: float
    max_steering: float

    def __post_init__(self) -> None:
        for name in ("max_speed", "max_steering"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"manual drive: {name} must be a finite number > 0, got {v!r}")

    def command(self, throttle: float, steering: float) -> DriveCommand:
        """The drive command of a stick; ValueError (saying the range) outside [-1, 1]."""
        for name, v in (("throttle", throttle), ("steering", steering)):
            if not (math.isfinite(v) and abs(v) <= STICK_LIMIT):
                raise ValueError(
                    f"{name} must be a number within [-1, 1] (a normalised stick), got {v!r}"
                )
        return DriveCommand(throttle * self.max_speed, steering * self.max_steering)


@dataclass(frozen=True)
class ManualCommand:
    """A manual command and the clock time it came in; it lives ``lifetime_s`` from then."""

    command: DriveCommand
    issued_at: float
    lifetime_s: float = COMMAND_LIFETIME_S

    @property
    def expires_at(self) -> float:
        return self.issued_at + self.lifetime_s

    def live(self, now: float) -> bool:
        return now < self.expires_at


class DeadManTimer:
    """Calls ``expire`` once ``lifetime_s`` (wall clock) after the last :meth:`arm`, on its own
    thread (started at the first arm); a newer arm moves the deadline on. ``expire`` decides for
    itself, on the car's clock, whether the command really expired (on a simulated clock that
    runs faster or slower than the wall, the loop's step catches the expiry instead)."""

    def __init__(self, expire: Callable[[], None], lifetime_s: float = COMMAND_LIFETIME_S):
        self._expire = expire
        self.lifetime_s = lifetime_s
        self._cond = threading.Condition()
        self._deadline: float | None = None
        self._closed = False
        self._thread: threading.Thread | None = None

    def arm(self) -> None:
        with self._cond:
            if self._closed:
                return
            self._deadline = time.monotonic() + self.lifetime_s
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="dead-man", daemon=True)
                self._thread.start()
            self._cond.notify()

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._closed and (
                    self._deadline is None or time.monotonic() < self._deadline
                ):
                    wait = None if self._deadline is None else self._deadline - time.monotonic()
                    self._cond.wait(wait)
                if self._closed:
                    return
                self._deadline = None
            try:  # outside the condition: it takes the loop's locks
                self._expire()
            except Exception:  # the step's own check still stops the car
                log.exception("the dead-man timer's stop failed")
