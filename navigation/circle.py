"""Circle mode: the report's experiment, a constant speed and steering angle.

The car drives a circle of radius ``L / tan(steering)`` (rear-axle centre) until it has turned
``laps`` full turns or ``duration`` seconds have passed, whichever is given first; then it stops
and reports ``"reached"``. It uses the same :class:`~navigation.follower.FollowStatus` as the
path follower, so the loop runs either the same way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from navigation.command import DriveCommand
from navigation.controller import CarLimits, ramp
from navigation.follower import FollowState, FollowStatus
from slam.geometry import wrap_angle


@dataclass(frozen=True)
class CircleConfig:
    """Speed (m/s, signed), steering (rad, left positive), and when to stop: after ``laps``
    full turns of heading and/or ``duration`` seconds (at least one must be given)."""

    speed: float = 0.15
    steering: float = 0.4
    laps: float | None = 1.0
    duration: float | None = None

    def __post_init__(self) -> None:
        for name in ("speed", "steering"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"circle: {name} must be finite; got {getattr(self, name)!r}")
        if self.speed == 0.0:
            raise ValueError("circle: speed must not be 0")
        if self.laps is None and self.duration is None:
            raise ValueError("circle: give laps or duration (or both)")
        if self.laps is not None and not self.laps > 0:
            raise ValueError(f"circle: laps must be > 0; got {self.laps!r}")
        if self.duration is not None and not self.duration > 0:
            raise ValueError(f"circle: duration must be > 0; got {self.duration!r}")


def circle_radius(steering: float, wheelbase: float) -> float:
    """Radius (m) of the rear-axle centre's circle at a steering angle (inf when straight)."""
    t = math.tan(abs(steering))
    return math.inf if t == 0.0 else wheelbase / t


class CircleMode:
    """Drive the circle of ``config``; the speed and steering are clamped to ``limits``."""

    def __init__(self, config: CircleConfig, limits: CarLimits | None = None) -> None:
        self.limits = limits or CarLimits()
        self.config = config
        lim = self.limits
        self.speed = max(-lim.max_speed, min(lim.max_speed, config.speed))
        self.steering = max(-lim.max_steering, min(lim.max_steering, config.steering))
        self.radius = circle_radius(self.steering, lim.wheelbase)
        self._t0: float | None = None
        self._last_t: float | None = None
        self._last_theta: float | None = None
        self.turned = 0.0  # accumulated heading change (rad)
        self.last_speed = 0.0
        self._state: FollowState = "driving"
        self._reason: str | None = None

    def step(self, pose: ArrayLike, t: float) -> FollowStatus:
        if self._state != "driving":
            return FollowStatus(
                DriveCommand.stop(self.steering), self._state, self._reason, 0, "circle"
            )
        p = np.asarray(pose, dtype=float).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)) or not math.isfinite(t):
            self._state = "failed"
            self._reason = f"bad_pose: pose {pose!r} at t={t!r} is not a finite (3,)"
            return FollowStatus(
                DriveCommand.stop(self.steering), "failed", self._reason, 0, "circle"
            )
        if self._t0 is None:
            self._t0 = t
            self._last_theta = float(p[2])
        assert self._last_theta is not None
        self.turned += abs(float(wrap_angle(p[2] - self._last_theta)))
        self._last_theta = float(p[2])
        c = self.config
        done = (c.laps is not None and self.turned >= 2.0 * math.pi * c.laps) or (
            c.duration is not None and t - self._t0 >= c.duration
        )
        if done:
            self._state = "reached"
            self.last_speed = 0.0
            return FollowStatus(DriveCommand.stop(self.steering), "reached", None, 0, "circle")
        dt = 0.1 if self._last_t is None else min(max(t - self._last_t, 0.0), 1.0)
        self._last_t = t
        self.last_speed = ramp(self.last_speed, self.speed, self.limits.max_accel, dt)
        return FollowStatus(
            DriveCommand(self.last_speed, self.steering), "driving", None, 0, "circle"
        )
