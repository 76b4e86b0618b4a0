"""The value a planner returns, and the error it raises when there is no path."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from common.errors import PicarSlamError


@dataclass(frozen=True)
class Path:
    """A planned path in the map frame.

    ``waypoints`` is (M, 3): x, y and the heading to hold there (along the path; the last one is
    the goal heading when a goal heading was given). ``length_m`` is the polyline length and
    ``clearance_m`` the smallest distance from the polyline to any obstacle (already inflated
    obstacles count from their inflated boundary).
    """

    waypoints: NDArray[np.float64]
    length_m: float
    clearance_m: float
    planner: str

    @property
    def xy(self) -> NDArray[np.float64]:
        return self.waypoints[:, :2]


class NoPathError(PicarSlamError):
    """No path exists; ``reason`` is a short code and the message says what to do."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = (
            reason  # "goal_in_obstacle" | "start_in_obstacle" | "outside_arena" | "unreachable"
            # | "enters_obstacle" (navigation.planner) | "no_circle" (navigation.guard)
        )
