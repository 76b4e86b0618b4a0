"""Laps, and how the map's ellipses shrink lap after lap: the one definition of a lap that the
dashboard's chart (through :class:`server.core.RobotCore`) and ``benchmarks/pi_class.py`` use.

A lap ends at the first sample where the net turn of the car's heading since the first sample
reaches another full turn (2 pi): on the circle that is once round it; a route's turns count
the same way (left and right turns cancel). The heading is unwrapped sample to sample (each
change taken in (-pi, pi], as ``numpy.unwrap`` does), so samples must come at least every half
turn - a step of the loop turns a few degrees. At each lap's end the map's figure is the mean
of the landmarks' 95 % semi-major axes (:func:`mean_semi_major`, the same ellipses the API
publishes). The core counts laps on the estimated heading from the map's start (a map reset or
load starts again); the benchmark on the simulator's true heading.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from slam.ellipse import covariance_ellipses
from slam.geometry import wrap_angle

FULL_TURN = 2.0 * math.pi
CONFIDENCE = 0.95  # of the ellipses charted (the API's and the view's)


def mean_semi_major(covs: NDArray[np.float64]) -> float | None:
    """The mean 95 % semi-major axis (m) of the landmarks' 2x2 covariances (None: none)."""
    c = np.asarray(covs, dtype=float).reshape(-1, 2, 2)
    if not len(c):
        return None
    ellipses = covariance_ellipses(np.zeros((len(c), 2)), c, CONFIDENCE, 3)
    return float(np.mean([e.semi_major for e in ellipses]))


class LapCounter:
    """Counts laps of a sequence of headings (see the module docstring)."""

    def __init__(self) -> None:
        self._last: float | None = None
        self.turn = 0.0  # net turn since the first heading (rad)
        self.completed = 0

    @property
    def laps(self) -> float:
        """Laps driven so far (fractional)."""
        return abs(self.turn) / FULL_TURN

    def add(self, heading: float) -> int | None:
        """Take the next heading; the number of the lap it completes, if it completes one."""
        if self._last is not None:
            self.turn += wrap_angle(heading - self._last)
        self._last = heading
        done = int(abs(self.turn) // FULL_TURN)
        if done > self.completed:
            self.completed = done
            return done
        return None


@dataclass(frozen=True)
class LapMark:
    """The map at the end of lap ``lap``: at step ``step`` (clock time ``stamp``), the mean 95 %
    semi-major axis of its ``landmarks`` ellipses (None while it has none)."""

    lap: int
    step: int
    stamp: float
    semi_major_mean_m: float | None
    landmarks: int


@dataclass(frozen=True)
class LapChart:
    """Laps driven since the map started and the map's figure at the end of each."""

    laps: float = 0.0
    marks: tuple[LapMark, ...] = ()
