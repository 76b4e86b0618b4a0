"""The value the controller hands to the drive."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class DriveCommand:
    """A speed (m/s, signed, forward positive) and a front-wheel angle (rad, left positive)."""

    speed: float
    steering: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speed) and math.isfinite(self.steering)):
            raise ValueError(
                f"DriveCommand needs finite speed and steering; got speed={self.speed!r}, "
                f"steering={self.steering!r}"
            )

    @classmethod
    def stop(cls, steering: float = 0.0) -> DriveCommand:
        """Zero speed (the steering may be kept where it is, to avoid needless servo motion)."""
        return cls(0.0, steering)
