"""A small, self-contained simulation for the estimator: a car on a circle among landmarks.

The true car follows the bicycle model with noisy controls; the filter gets the commanded
controls and the control covariance. A range-bearing sensor at an offset sees the landmarks in
its field of view and range, with Gaussian noise of known covariance. Used by ``picar-slam demo``
and by the consistency tests; it does not render images (``hardware.sim`` does that).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from slam.geometry import wrap_angle
from slam.motion import BicycleModel
from slam.observe import observe_many

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class CircleScenario:
    """The report's experiment: drive a circle of ``radius`` among landmarks, one sensor.

    Noise: ``sigma_v`` [m/s] and ``sigma_gamma`` [rad] on the controls (the true car deviates
    from the command by that much), ``sigma_range`` [m] and ``sigma_bearing`` [rad] on readings.
    """

    wheelbase: float = 0.14
    speed: float = 0.3
    radius: float = 1.5
    dt: float = 0.5
    sigma_v: float = 0.02
    sigma_gamma: float = math.radians(1.0)
    sigma_range: float = 0.03
    sigma_bearing: float = math.radians(1.0)
    max_range: float = 3.0
    half_fov: float = math.radians(75.0)
    sensor_offset: tuple[float, float] = (0.1, 0.0)
    initial_pose_std: tuple[float, float, float] = (0.005, 0.005, math.radians(0.5))
    landmarks: FloatArray = field(default_factory=lambda: default_landmarks())

    @property
    def steering(self) -> float:
        """Steering angle [rad] that makes the bicycle drive the circle."""
        return math.atan(self.wheelbase / self.radius)

    @property
    def steps_per_lap(self) -> int:
        """Number of ``dt`` steps in one lap."""
        return int(round(2.0 * math.pi * self.radius / (self.speed * self.dt)))

    @property
    def control_cov(self) -> FloatArray:
        """Control covariance."""
        return np.diag([self.sigma_v**2, self.sigma_gamma**2])

    @property
    def reading_cov(self) -> FloatArray:
        """Reading covariance."""
        return np.diag([self.sigma_range**2, self.sigma_bearing**2])

    @property
    def initial_cov(self) -> FloatArray:
        """Initial pose covariance."""
        return np.diag(np.square(self.initial_pose_std))

    @property
    def start_pose(self) -> FloatArray:
        """Nominal start: on the circle around the origin, heading counter-clockwise."""
        return np.array([0.0, -self.radius, 0.0])


def default_landmarks() -> FloatArray:
    """Twelve landmarks: six inside the circle, six outside, on staggered rings."""
    a_in = np.radians(np.arange(6) * 60.0 + 15.0)
    a_out = np.radians(np.arange(6) * 60.0 + 45.0)
    inner = 0.8 * np.column_stack([np.cos(a_in), np.sin(a_in)])
    outer = 2.4 * np.column_stack([np.cos(a_out), np.sin(a_out)])
    return np.vstack([inner, outer])


@dataclass(frozen=True)
class SimStep:
    """One step: the true pose after the motion, the commanded control, the readings."""

    true_pose: FloatArray
    u: FloatArray
    ids: NDArray[np.int64]
    zs: FloatArray


class CircleSimulation:
    """Steps a :class:`CircleScenario` with its own seeded random generator."""

    def __init__(self, scenario: CircleScenario, rng: np.random.Generator) -> None:
        self.scenario = scenario
        self.rng = rng
        self.model = BicycleModel(scenario.wheelbase)
        std = np.asarray(scenario.initial_pose_std)
        self.pose = scenario.start_pose + rng.normal(0.0, 1.0, 3) * std
        self.pose[2] = wrap_angle(self.pose[2])

    def sense(self) -> tuple[NDArray[np.int64], FloatArray]:
        """Noisy readings of the landmarks in view from the true pose."""
        sc = self.scenario
        z, _, _ = observe_many(self.pose, sc.landmarks, sc.sensor_offset)
        visible = (z[:, 0] <= sc.max_range) & (np.abs(z[:, 1]) <= sc.half_fov)
        ids = np.flatnonzero(visible)
        noise = self.rng.normal(0.0, 1.0, (ids.size, 2)) * [sc.sigma_range, sc.sigma_bearing]
        zs = z[ids] + noise
        zs[:, 1] = wrap_angle(zs[:, 1])
        return ids, zs

    def circle_control(
        self, estimate: FloatArray, gain_r: float = 0.6, gain_h: float = 1.0
    ) -> FloatArray:
        """A steering command that brings the car from ``estimate`` back onto the circle.

        The nominal steering plus corrections for the radial and heading errors (the car is
        steered by what the filter believes, as a real one would be).
        """
        sc = self.scenario
        x, y, th = (float(a) for a in estimate)
        radial = math.hypot(x, y) - sc.radius
        heading = float(wrap_angle(th - (math.atan2(y, x) + 0.5 * math.pi)))
        gamma = sc.steering + gain_r * radial - gain_h * heading
        return np.array([sc.speed, float(np.clip(gamma, -0.6, 0.6))])

    def step(self, u: FloatArray | None = None) -> SimStep:
        """Move the true car one ``dt`` under the command ``u`` (default: the nominal circle)
        plus control noise, then sense."""
        sc = self.scenario
        u = np.array([sc.speed, sc.steering]) if u is None else np.asarray(u, dtype=float)
        u_true = u + self.rng.normal(0.0, 1.0, 2) * [sc.sigma_v, sc.sigma_gamma]
        self.pose = self.model.move(self.pose, u_true, sc.dt)
        ids, zs = self.sense()
        return SimStep(self.pose.copy(), u, ids, zs)
