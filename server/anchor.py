"""The anchored start: a drive on a new map (no landmark yet: the service's start, a map reset)
begins with the car standing still until it has fused its first readings, so the map is
anchored to the start pose before odometry drift can enter it.

The map frame is the car's pose when the filter starts (``slam.initial_pose``, the origin by
default; on the simulated car the world's start pose, so that its truth is in the same frame)
with a tight prior (``slam.initial_sigma_xy`` / ``initial_sigma_theta``). A landmark first seen
from there is initialised from that tight pose; one first seen after driving takes on the
odometry drift of the way there, and every later correction can only shrink its ellipse toward
the floor that first drift set (the map frame's rotation and translation are unobservable from
relative readings). So when a drive starts (circle, goal or route) on a map with no landmark,
the core holds the car still and drives only once a step has fused at least one reading: a new
landmark initialised or a correction accepted (a reading the filter refused is not fused). Once
the map has landmarks the car's pose is tied to them (and a saved map's come with their own
frame), so later drives start at once: a car parked facing away from every code may drive off.

If nothing is fused within the time limit the drive is cancelled (the car stays where it is)
with :data:`NOTHING_SEEN`, which says what to do. :data:`START_OBSERVE_S` is the default limit
(config ``loop.start_observe_s``; 0 turns the hold off): 5 s is 10 steps of the default 0.5 s
period, time for the vision pipeline to give several whole-frame decodes even on a slow core
where one decode takes more than a period, yet short enough that someone who started the car
facing away from every code learns it at once. The time counts from the first step after the
start (readings of frames taken just before the start are standing-still readings too).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

#: The default time limit of the hold (s), config ``loop.start_observe_s`` (the reason: above).
START_OBSERVE_S = 5.0

NOTHING_SEEN = (
    "no landmark seen in {limit:.1f} s standing still: turn the car toward a code (or put one "
    "in the camera's view), then start again"
)
HOLDING = (
    "observing before driving: the car stands still until it has fused a first landmark "
    "reading ({waited:.1f} of {limit:.1f} s)"
)


class GateState(enum.Enum):
    """What the hold says about a step."""

    HOLD = "hold"  # nothing fused yet: stand still
    GO = "go"  # a reading was fused: drive
    TIMED_OUT = "timed_out"  # nothing fused within the limit: cancel the drive


@dataclass
class StartGate:
    """The hold at the start of one drive: ``limit_s`` and the first step's time."""

    limit_s: float
    opened_at: float | None = None

    def check(self, now: float, fused: int) -> GateState:
        """This step's verdict, given the readings it fused (``fused``) at clock time ``now``."""
        if fused > 0:
            return GateState.GO
        if self.opened_at is None:
            self.opened_at = now
        if now - self.opened_at >= self.limit_s:
            return GateState.TIMED_OUT
        return GateState.HOLD

    def waiting(self, now: float) -> str:
        """The message while holding."""
        waited = 0.0 if self.opened_at is None else now - self.opened_at
        return HOLDING.format(waited=waited, limit=self.limit_s)

    def nothing_seen(self) -> str:
        """The message of a drive cancelled because nothing was fused in time."""
        return NOTHING_SEEN.format(limit=self.limit_s)


def start_gate(limit_s: float) -> StartGate | None:
    """The hold of a drive starting now (None when the hold is turned off: ``limit_s`` 0)."""
    if limit_s < 0.0:
        raise ValueError(f"the start hold's time limit must be >= 0 s (got {limit_s!r})")
    return StartGate(limit_s) if limit_s > 0.0 else None
