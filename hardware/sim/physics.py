"""The simulated car's true motion: the kinematic bicycle with actuator limits, lag and noise.

The state is integrated lazily on a fixed tick (``SimConfig.physics_dt``) up to the clock's time
whenever something asks (the drive, the camera, the ground truth), so a fast-mode loop pays only
for the ticks it lives through. A command takes effect from the first tick not yet integrated.
Each tick (length ``dt``):

1. the speed follows the command with a first-order lag (``speed_time_constant``), the steering
   slews toward the command at most ``steering_rate * dt``;
2. the true wheel speed and angle are ``v (1 + speed_scale_error + N(0, speed_noise))`` and
   ``gamma + steering_offset + N(0, steering_noise)``;
3. the pose moves along the exact arc of :class:`slam.motion.BicycleModel` (the one motion model
   of the project);
4. with ``collisions`` on, a body disc that touches a stand, an obstacle or the arena edge stops
   the car where it was and sets a drive fault.

The pose history (bounded by ``history_s``) lets the camera render each frame at its own time.
"""

from __future__ import annotations

import bisect
import math
import threading
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from hardware.interfaces import Clock
from hardware.sim.config import SimConfig
from hardware.sim.world import World, point_polygon_distance
from slam.geometry import wrap_angle
from slam.motion import BicycleModel

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Contact:
    """What the car's body touched."""

    what: str
    stamp: float


def body_contact(world: World, pose: FloatArray, wheelbase: float, radius: float) -> str | None:
    """What the body disc (radius ``radius``, centred ``wheelbase / 2`` ahead of the rear axle)
    touches at ``pose``, or ``None``."""
    cx = pose[0] + 0.5 * wheelbase * math.cos(pose[2])
    cy = pose[1] + 0.5 * wheelbase * math.sin(pose[2])
    xmin, ymin, xmax, ymax = world.bounds
    if cx - radius < xmin or cx + radius > xmax or cy - radius < ymin or cy + radius > ymax:
        return f"the arena edge near ({cx:.2f}, {cy:.2f})"
    for lm in world.landmarks:
        if math.hypot(cx - lm.x, cy - lm.y) < radius + world.stand_radius:
            return f"the stand of landmark {lm.tag_id} at ({lm.x:.2f}, {lm.y:.2f})"
    c = np.array([cx, cy])
    for k, poly in enumerate(world.obstacles):
        if point_polygon_distance(c, poly) < radius:
            return f"obstacle {k}"
    return None


class SimPhysics:
    """The true state of the simulated car. A lock guards it, so a dashboard thread may read the
    truth while the loop drives."""

    def __init__(
        self, world: World, config: SimConfig, clock: Clock, rng: np.random.Generator
    ) -> None:
        self.world = world
        self.config = config
        self.clock = clock
        self.model = BicycleModel(config.wheelbase)
        self._rng = rng
        self.lock = threading.RLock()
        self._t0 = clock.now()
        self._n = 0  # ticks integrated; the state is at t0 + n * dt
        self.pose = np.array(world.start, dtype=float)
        self.speed = 0.0  # lagged actuator speed (before scale error and noise)
        self.steering = 0.0  # servo angle (before offset and noise)
        self.true_speed = 0.0  # last tick's true speed of the rear-axle centre
        self.true_steering = 0.0
        self.command = (0.0, 0.0)
        self.fault: str | None = None
        self.contact: Contact | None = None
        self._fault_at: float | None = None
        self._fault_msg = ""
        self.distance = 0.0
        self._times: list[float] = [self._t0]
        self._poses: list[FloatArray] = [self.pose.copy()]
        self._max_hist = max(2, int(math.ceil(config.history_s / config.physics_dt)) + 1)
        if config.collisions:
            hit = body_contact(world, self.pose, config.wheelbase, config.car_radius)
            if hit is not None:
                raise ValueError(
                    f"the world's start pose {tuple(world.start)} puts the car's body on {hit}: "
                    "move 'start' in the world file"
                )

    # ------------------------------------------------------------------ time
    @property
    def time(self) -> float:
        """The time the state has been integrated to."""
        return self._t0 + self._n * self.config.physics_dt

    def advance(self) -> None:
        """Integrate up to the clock's current time."""
        self.advance_to(self.clock.now())

    def advance_to(self, t: float) -> None:
        """Integrate ticks until the state time is at or just past ``t``."""
        dt = self.config.physics_dt
        n_target = math.ceil((t - self._t0) / dt - 1e-9)
        with self.lock:
            while self._n < n_target:
                self._tick(dt)

    def _tick(self, dt: float) -> None:
        cfg = self.config
        t_start = self.time
        if self._fault_at is not None and t_start >= self._fault_at - 1e-12:
            self._set_fault(self._fault_msg)
            self._fault_at = None
        v_cmd, g_cmd = self.command
        if cfg.speed_time_constant > 0.0:
            self.speed += (v_cmd - self.speed) * (1.0 - math.exp(-dt / cfg.speed_time_constant))
        else:
            self.speed = v_cmd
        if math.isinf(cfg.steering_rate):
            self.steering = g_cmd
        else:
            lim = cfg.steering_rate * dt
            self.steering += min(max(g_cmd - self.steering, -lim), lim)
        scale = 1.0 + cfg.speed_scale_error
        if cfg.speed_noise > 0.0:
            scale += cfg.speed_noise * self._rng.standard_normal()
        gamma = self.steering + cfg.steering_offset
        if cfg.steering_noise > 0.0:
            gamma += cfg.steering_noise * self._rng.standard_normal()
        gamma = min(max(gamma, -1.5), 1.5)
        v = self.speed * scale
        self.true_speed, self.true_steering = v, gamma
        new_pose = self.pose
        if v != 0.0:
            new_pose, _, _ = self.model.step(self.pose, (v, gamma), dt)
        self._n += 1
        if cfg.collisions and v != 0.0:
            hit = body_contact(self.world, new_pose, cfg.wheelbase, cfg.car_radius)
            if hit is not None:
                self.contact = Contact(hit, self.time)
                self.speed = 0.0
                self.true_speed = 0.0
                self._set_fault(
                    f"collision at t={self.time:.2f} s: the car's body hit {hit}; the motors "
                    "are stopped (simulation)"
                )
                new_pose = self.pose
        self.distance += float(np.hypot(*(new_pose[:2] - self.pose[:2])))
        self.pose = np.array(new_pose, dtype=float)
        self._times.append(self.time)
        self._poses.append(self.pose.copy())
        if len(self._times) > 2 * self._max_hist:
            del self._times[: -self._max_hist]
            del self._poses[: -self._max_hist]

    # ------------------------------------------------------------------ commands and faults
    def set_command(self, speed: float, steering: float) -> None:
        self.command = (float(speed), float(steering))

    def _set_fault(self, message: str) -> None:
        self.fault = message
        self.command = (0.0, 0.0)

    def fail(self, message: str) -> None:
        """The drive fails now: motors stop, the fault is reported."""
        self._fault_at = None
        self._set_fault(message)

    def schedule_fault(self, message: str, at: float) -> None:
        """The drive fails at the first tick at or after clock time ``at``."""
        self._fault_msg = message
        self._fault_at = at

    def clear_fault(self) -> None:
        self.fault = None
        self.contact = None
        self._fault_at = None

    # ------------------------------------------------------------------ queries
    def pose_now(self) -> FloatArray:
        self.advance()
        return self.pose_at(self.clock.now())

    def pose_at(self, t: float) -> FloatArray:
        """The true pose at clock time ``t`` (interpolated between ticks).

        ``t`` may not lie ahead of the clock; times older than the kept history give the oldest
        pose kept.
        """
        if t > self.clock.now() + 1e-9:
            raise ValueError(f"pose_at({t:.3f}) asks for the future (now {self.clock.now():.3f})")
        with self.lock:
            self.advance_to(t)
            return self._interpolate(t)

    def _interpolate(self, t: float) -> FloatArray:
        times = self._times
        if t <= times[0]:
            return self._poses[0].copy()
        i = bisect.bisect_left(times, t)
        if i >= len(times):
            return self._poses[-1].copy()
        t1 = times[i]
        if t1 == t:
            return self._poses[i].copy()
        t0 = times[i - 1]
        a = (t - t0) / (t1 - t0)
        p0, p1 = self._poses[i - 1], self._poses[i]
        x = p0[0] + a * (p1[0] - p0[0])
        y = p0[1] + a * (p1[1] - p0[1])
        th = wrap_angle(p0[2] + a * wrap_angle(p1[2] - p0[2]))
        return np.array([x, y, th])

    def history(self) -> tuple[FloatArray, FloatArray]:
        """(times (N,), poses (N,3)) of the kept ticks, oldest first (up to the state time)."""
        with self.lock:
            return np.array(self._times), np.array(self._poses)
