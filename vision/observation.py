"""The value vision hands to SLAM: one landmark's range and bearing in base_link for one step."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class Observation:
    """A fused range-bearing reading of one landmark, in the car's base_link frame.

    ``range_m`` is planar (ground-plane distance from the sensor origin, which is the camera's
    optical centre projected to the ground); ``bearing_rad`` is counter-clockwise from base_link x,
    wrapped to (-pi, pi]; ``covariance`` is the 2x2 covariance of (range, bearing).
    ``sensor_offset`` is that sensor origin's (forward, left) position in base_link, so that the
    estimator uses the same geometry. ``facing_rad`` is the tag's normal direction in base_link
    (yaw of the direction the printed face points to), when known.
    """

    landmark_id: int
    range_m: float
    bearing_rad: float
    covariance: NDArray[np.float64]
    stamp: float
    sensor_offset: tuple[float, float] = (0.0, 0.0)
    n_frames: int = 1
    facing_rad: float | None = None
    tag_size_m: float | None = None
    extras: dict[str, float] = field(default_factory=dict)

    @property
    def z(self) -> NDArray[np.float64]:
        """The reading as the vector (range, bearing)."""
        return np.array([self.range_m, self.bearing_rad])
