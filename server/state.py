"""The immutable value the loop publishes after every step; the API and the view only read it."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from server.laps import LapChart

Mode = Literal["idle", "circle", "goal", "manual"]


@dataclass(frozen=True)
class GoalPose:
    """A goal in the map frame; ``heading`` None means "any heading"."""

    x: float
    y: float
    heading: float | None = None


@dataclass(frozen=True)
class RouteProgress:
    """Where the car is along a route of goals."""

    goals: tuple[GoalPose, ...]
    leg: int
    planner: str
    state: Literal["driving", "reached", "failed", "cancelled"]
    reason: str | None = None
    distance_remaining_m: float | None = None


@dataclass(frozen=True)
class LandmarkEstimate:
    landmark_id: int
    mean: NDArray[np.float64]
    cov: NDArray[np.float64]


@dataclass(frozen=True)
class Truth:
    """Simulator ground truth (never given to the estimator)."""

    pose: NDArray[np.float64]
    landmarks: dict[int, NDArray[np.float64]]


@dataclass(frozen=True)
class LoopState:
    """Everything a reader needs about the car after step ``step`` (clock time ``stamp``)."""

    step: int
    stamp: float
    mode: Mode
    fault: str | None
    simulated: bool
    pose: NDArray[np.float64]
    pose_cov: NDArray[np.float64]
    landmarks: tuple[LandmarkEstimate, ...]
    trail: NDArray[np.float64]
    path: NDArray[np.float64] | None
    route: RouteProgress | None
    command: tuple[float, float]
    health: dict[str, object]
    truth: Truth | None = None
    surveyed: dict[int, NDArray[np.float64]] = field(default_factory=dict)
    message: str | None = None
    degraded: str | None = None  # why the loop runs below its configured work, if it does
    # the filter's odometry calibration, {name: {"value", "sigma"}} (slam.calibration), or None
    odometry: dict[str, dict[str, float]] | None = None
    laps: LapChart = field(default_factory=LapChart)  # laps since the map started (server.laps)

    @property
    def reference_landmarks(self) -> dict[int, NDArray[np.float64]]:
        """Where each landmark really is, where known: the simulator's truth, and the surveyed
        positions (which win: they are what the user measured)."""
        refs: dict[int, NDArray[np.float64]] = {}
        if self.truth is not None:
            refs.update(self.truth.landmarks)
        refs.update(self.surveyed)
        return refs
