"""The landmark sensor's per-step time budget: which of a step's frames to use, measured as it goes.

A step's frames span its period (e.g. 20 frames over 0.5 s). The frames used are spread evenly
over that span, the newest always among them (:func:`spread`), never just the newest N: the
fusion's trend and median want the whole step. :class:`StepBudget` decides how many:

- at the start, as many as the budget holds at the cost per frame measured on earlier steps
  (an exponential average of the time each step took per frame, on the clock the sensor is
  given), at most all of them, at least ``minimum``;
- after each frame, the time spent so far plus the expected cost of the frames still planned
  is checked against the budget; when it would not fit, the rest are thinned (spread again)
  down to what fits, never below ``minimum`` frames in all, and the newest frame is always
  used (the freshest reading, and the one the dashboard shows);
- optional work asks first: work within a frame (a decoder's further pass, a region retry)
  whether the budget is not spent yet (:meth:`StepBudget.has_room`), extra work of about a
  frame's cost (a periodic full decode) whether it fits beside the frames still planned
  (:meth:`StepBudget.has_room_for_more`).

The clock is the caller's (the sensor measures elapsed time in the process that does the work,
so on a busy or slow core a frame costs what it really takes there); tests pass a fake one.
``budget_s`` None means no budget: every frame planned is used.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

COST_SMOOTHING = 0.3  # weight of the newest step in the cost-per-frame average


def spread(n_avail: int, n: int) -> list[int]:
    """``n`` indices of ``range(n_avail)`` spaced evenly, the last (newest) one included."""
    if n >= n_avail:
        return list(range(n_avail))
    if n <= 0:
        return []
    if n == 1:
        return [n_avail - 1]
    return [int(i) for i in np.round(np.linspace(0, n_avail - 1, n)).astype(int)]


class StepBudget:
    """Plans and sheds one step's frames at a time (see the module doc); keeps the measured
    cost per frame from step to step."""

    def __init__(self, budget_s: float | None, minimum: int, clock: Callable[[], float]) -> None:
        if budget_s is not None and not (math.isfinite(budget_s) and budget_s > 0):
            raise ValueError(f"budget must be a number of seconds > 0 or None, got {budget_s!r}")
        if minimum < 1:
            raise ValueError(f"the minimum frames per step must be >= 1, got {minimum}")
        self.budget_s = budget_s
        self.minimum = minimum
        self._clock = clock
        self.cost_per_frame_s: float | None = None  # measured, over earlier steps
        self._t0 = 0.0
        self._used = 0
        self._order: list[int] = []
        self._pos = 0

    # ------------------------------------------------------------------ one step
    def start(self, n_avail: int, cap: int) -> None:
        """A new step with ``n_avail`` candidate frames (oldest first), at most ``cap`` used."""
        self._t0 = self._clock()
        self._used = 0
        self._pos = 0
        n = min(n_avail, cap)
        if self.budget_s is not None and self.cost_per_frame_s:
            fits = math.floor(self.budget_s / self.cost_per_frame_s + 1e-9)
            n = min(n, max(self.minimum, fits))
        self._order = spread(n_avail, n)

    def next_frame(self) -> int | None:
        """Index of the next frame to use, or None when the step is done."""
        if self._pos >= len(self._order):
            return None
        self._pos += 1
        return self._order[self._pos - 1]

    def frame_done(self) -> None:
        """The frame just handed out was used (or refused): shed what no longer fits."""
        self._used += 1
        if self.budget_s is None:
            return
        rest = self._order[self._pos :]
        if not rest:
            return
        spent = self.spent_s()
        per = self.cost_per_frame_s or spent / self._used
        room = max(self.budget_s - spent, 0.0)
        fits = math.floor(room / per + 1e-9) if per > 0 else len(rest)
        keep = max(self.minimum - self._used, fits, 1)  # the newest frame is always used
        if keep < len(rest):
            self._order = self._order[: self._pos] + [rest[i] for i in spread(len(rest), keep)]

    def spent_s(self) -> float:
        return self._clock() - self._t0

    def has_room(self) -> bool:
        """Whether optional work within a frame (a decoder's further pass, a region re-decode)
        may start now: the budget is not spent yet."""
        return self.budget_s is None or self.spent_s() < self.budget_s

    def has_room_for_more(self) -> bool:
        """Whether optional extra work that costs about a frame (a periodic full decode, one
        after a lost track) fits: the frames still planned, the current one included, at the
        cost per frame measured (on earlier steps, else on this one), and one more frame's
        worth end within the budget."""
        if self.budget_s is None:
            return True
        spent = self.spent_s()
        per = self.cost_per_frame_s or (spent / self._used if self._used else 0.0)
        left = len(self._order) - self._used  # (the frame in hand is not done yet)
        return spent + per * (left + 1) <= self.budget_s

    def finish(self) -> float:
        """End the step: fold its cost per frame into the average; the time spent (s)."""
        spent = self.spent_s()
        if self._used:
            per = spent / self._used
            old = self.cost_per_frame_s
            self.cost_per_frame_s = (
                per if old is None else (1.0 - COST_SMOOTHING) * old + COST_SMOOTHING * per
            )
        return spent

    @property
    def planned(self) -> int:
        """Frames this step uses in all (as planned now)."""
        return len(self._order)
