"""Manoeuvres for goals the polar law cannot reach with an Ackermann car.

A car cannot turn on the spot or slide sideways. When the goal needs that - a pure rotation, a
goal abeam and close, a goal heading far from the line of approach - a driver parks: turns the car
round with a few full-lock arcs, forward and back (:class:`KPointTurn`), then backs away along the
goal's axis (:class:`StraightMove`) and drives in again with the polar law from a pose it can
handle. :func:`predict_polar` simulates the polar law with the shared bicycle model
(``slam.motion.BicycleModel``) to tell beforehand whether it would reach a goal, so the follower
only manoeuvres when it has to.

Every manoeuvre is a small stateful object with ``step(pose, last_speed) -> DriveCommand | None``
returning the *desired* command (the follower ramps the speed) or ``None`` when it is done.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from navigation.command import DriveCommand
from navigation.controller import CarLimits, PolarController, ramp
from slam.geometry import to_local, wrap_angle
from slam.motion import BicycleModel

FreeFn = Callable[[NDArray[np.float64]], NDArray[np.bool_]]
"""Tells which of (N, 2) points are free of obstacles (True = free)."""

_STOPPED = 1e-3


class KPointTurn:
    """Turn the car to ``target_heading`` with alternating full-lock arcs.

    To turn counter-clockwise the car drives forward at full left lock and backward at full
    right lock (both turn it the same way), each arc at most ``max_arc`` rad of heading, stopping
    before every change of direction. ``first`` picks the first arc's direction (+1 forward,
    -1 reverse). Done when the heading is within ``tolerance``.
    """

    def __init__(
        self,
        target_heading: float,
        limits: CarLimits,
        *,
        speed: float = 0.15,
        max_arc: float = math.radians(50.0),
        tolerance: float = math.radians(8.0),
        first: int = 1,
    ) -> None:
        self.target = float(target_heading)
        self.limits = limits
        self.speed = min(speed, limits.max_speed)
        self.max_arc = max_arc
        self.tolerance = tolerance
        self.direction = 1 if first >= 0 else -1
        self.arc_start: float | None = None
        self.braking = False
        self.arcs = 0

    def step(self, pose: ArrayLike, last_speed: float) -> DriveCommand | None:
        theta = float(np.asarray(pose, dtype=float)[2])
        error = float(wrap_angle(self.target - theta))
        sense = 1.0 if error >= 0.0 else -1.0
        steering = sense * self.direction * self.limits.max_steering
        if abs(error) <= self.tolerance:
            if abs(last_speed) <= _STOPPED:
                return None
            return DriveCommand(0.0, steering)  # brake on the arc we were on
        if self.arc_start is None:
            self.arc_start = theta
            self.arcs += 1
        if self.braking:
            if abs(last_speed) > _STOPPED:
                return DriveCommand(0.0, steering)
            self.braking = False
            self.direction = -self.direction
            self.arc_start = theta
            self.arcs += 1
            steering = sense * self.direction * self.limits.max_steering
        turned = abs(float(wrap_angle(theta - self.arc_start)))
        # heading still turned while braking from last_speed at max_accel
        brake_turn = last_speed**2 / (2.0 * self.limits.max_accel) * self.limits.max_curvature
        if turned + brake_turn >= self.max_arc:
            self.braking = True
            return DriveCommand(0.0, steering)
        return DriveCommand(self.direction * self.speed, steering)


class StraightMove:
    """Drive straight (wheels centred) until the car's position along ``axis_heading`` through
    ``origin`` reaches ``target_s`` (m, signed), then stop."""

    def __init__(
        self,
        origin: ArrayLike,
        axis_heading: float,
        target_s: float,
        limits: CarLimits,
        *,
        speed: float = 0.2,
        tolerance: float = 0.02,
    ) -> None:
        self.origin = np.asarray(origin, dtype=float)[:2].copy()
        self.axis = np.array([math.cos(axis_heading), math.sin(axis_heading)])
        self.target_s = float(target_s)
        self.limits = limits
        self.speed = min(speed, limits.max_speed)
        self.tolerance = tolerance
        self._direction = 0.0
        self.flips = 0

    def along(self, pose: ArrayLike) -> float:
        return float((np.asarray(pose, dtype=float)[:2] - self.origin) @ self.axis)

    def step(self, pose: ArrayLike, last_speed: float) -> DriveCommand | None:
        p = np.asarray(pose, dtype=float)
        remaining = self.target_s - self.along(p)
        # which way the car must move, in its own frame
        heading_dot = math.cos(float(p[2])) * self.axis[0] + math.sin(float(p[2])) * self.axis[1]
        direction = 1.0 if remaining * heading_dot >= 0.0 else -1.0
        brake = last_speed**2 / (2.0 * self.limits.max_accel)
        if self._direction and direction != self._direction:
            self.flips += 1  # overshot: with a long control period, stop rather than dither
        self._direction = direction
        if abs(remaining) <= max(self.tolerance, brake) or self.flips >= 2:
            return None if abs(last_speed) <= _STOPPED else DriveCommand(0.0, 0.0)
        v = min(self.speed, math.sqrt(2.0 * self.limits.max_accel * abs(remaining)))
        return DriveCommand(direction * v, 0.0)


@dataclass(frozen=True)
class Prediction:
    """What :func:`predict_polar` found: reached?, simulated time, and the swept rear-axle
    centres (for a collision check)."""

    reached: bool
    time_s: float
    trajectory: NDArray[np.float64]
    collided: bool = False


def within(pose: ArrayLike, goal: ArrayLike, position_tol: float, heading_tol: float) -> bool:
    p = np.asarray(pose, dtype=float)
    g = np.asarray(goal, dtype=float)
    return bool(
        math.hypot(p[0] - g[0], p[1] - g[1]) <= position_tol
        and abs(float(wrap_angle(p[2] - g[2]))) <= heading_tol
    )


def simulate(
    pose: ArrayLike,
    policy: Callable[[NDArray[np.float64], float], DriveCommand | None],
    limits: CarLimits,
    *,
    dt: float,
    horizon_s: float,
    last_speed: float = 0.0,
    done: Callable[[NDArray[np.float64]], bool] | None = None,
    model: BicycleModel | None = None,
) -> tuple[NDArray[np.float64], float, bool, NDArray[np.float64], float]:
    """Run ``policy(pose, last_speed) -> desired command | None (finished)`` on the bicycle model
    with the speed ramp. Returns (final pose, last speed, finished, trajectory (N, 3), time)."""
    model = model or BicycleModel(limits.wheelbase)
    p = np.asarray(pose, dtype=float).copy()
    traj = [p.copy()]
    t = 0.0
    speed = last_speed
    finished = False
    while t < horizon_s:
        if done is not None and done(p):
            finished = True
            break
        cmd = policy(p, speed)
        if cmd is None:
            finished = True
            break
        speed = ramp(speed, cmd.speed, limits.max_accel, dt)
        p = model.step(p, (speed, cmd.steering), dt)[0]
        traj.append(p.copy())
        t += dt
    return p, speed, finished, np.array(traj), t


def predict_polar(
    pose: ArrayLike,
    goal: ArrayLike,
    controller: PolarController,
    *,
    position_tol: float,
    heading_tol: float,
    dt: float = 0.1,
    horizon_s: float = 30.0,
    last_speed: float = 0.0,
    is_free: FreeFn | None = None,
    model: BicycleModel | None = None,
) -> Prediction:
    """Would the polar law (a copy of ``controller``'s settings) bring the car from ``pose`` to
    ``goal`` within the tolerances in ``horizon_s`` without leaving free space?"""
    sim = PolarController(
        controller.gains,
        controller.limits,
        reverse_hysteresis=controller.reverse_hysteresis,
        allow_reverse=controller.allow_reverse,
    )
    g = np.asarray(goal, dtype=float)

    def policy(p: NDArray[np.float64], _speed: float) -> DriveCommand:
        return sim.desired(p, g).command

    def done(p: NDArray[np.float64]) -> bool:
        return within(p, g, position_tol, heading_tol)

    _, _, reached, traj, t = simulate(
        pose,
        policy,
        controller.limits,
        dt=dt,
        horizon_s=horizon_s,
        last_speed=last_speed,
        done=done,
        model=model,
    )
    collided = bool(is_free is not None and not np.all(is_free(traj[:, :2])))
    return Prediction(reached and not collided, t, traj, collided)


def goal_frame(pose: ArrayLike, goal: ArrayLike) -> tuple[float, float, float]:
    """The car's position (along, across) and heading error in the goal's frame."""
    g = np.asarray(goal, dtype=float)
    p = np.asarray(pose, dtype=float)
    local = to_local(g, p[:2])
    return float(local[0]), float(local[1]), float(wrap_angle(p[2] - g[2]))


class PolarApproach:
    """The polar law to ``goal``; done (``None``) once within the tolerances - or, so that it
    never dithers, once it is at the position with the heading still off (the law cannot turn
    a car on the spot) or has changed direction more than ``max_flips`` times. The caller tells
    these apart with :func:`within` and manoeuvres."""

    def __init__(
        self,
        goal: ArrayLike,
        controller: PolarController,
        position_tol: float,
        heading_tol: float,
        *,
        max_flips: int = 4,
    ) -> None:
        self.goal = np.asarray(goal, dtype=float)[:3].copy()
        self.controller = controller
        self.position_tol = position_tol
        self.heading_tol = heading_tol
        self.max_flips = max_flips
        self.flips = 0
        self._direction: int | None = None
        self.gave_up = False

    def step(self, pose: ArrayLike, last_speed: float) -> DriveCommand | None:
        if self.gave_up or within(pose, self.goal, self.position_tol, self.heading_tol):
            return None
        p = np.asarray(pose, dtype=float)
        if math.hypot(p[0] - self.goal[0], p[1] - self.goal[1]) <= self.position_tol:
            self.gave_up = True  # at the spot, heading off: only a manoeuvre can fix that
            return None
        out = self.controller.desired(p, self.goal)
        if self._direction is not None and out.direction != self._direction:
            self.flips += 1
            if self.flips > self.max_flips:
                self.gave_up = True
                return None
        self._direction = out.direction
        return out.command


class Maneuver:
    """A named sequence of phases (objects with ``step(pose, last_speed)``) run in turn."""

    def __init__(self, name: str, phases: list) -> None:  # type: ignore[type-arg]
        self.name = name
        self.phases = phases
        self.index = 0

    @property
    def phase_name(self) -> str:
        if self.index >= len(self.phases):
            return "done"
        return type(self.phases[self.index]).__name__

    def step(self, pose: ArrayLike, last_speed: float) -> DriveCommand | None:
        while self.index < len(self.phases):
            cmd = self.phases[self.index].step(pose, last_speed)
            if cmd is not None:
                return cmd
            self.index += 1
        return None


@dataclass(frozen=True)
class ManeuverSettings:
    """How the follower manoeuvres: speeds (m/s), the staging distance (m) it backs away to
    along the goal's axis before driving in, and the heading error (rad) above which it turns
    the car round first."""

    speed: float = 0.15
    staging_distance: float = 0.6
    turn_threshold: float = math.radians(15.0)
    turn_tolerance: float = math.radians(6.0)
    max_arc: float = math.radians(50.0)


def candidate_maneuvers(
    pose: ArrayLike,
    goal: ArrayLike,
    controller: PolarController,
    settings: ManeuverSettings,
    position_tol: float,
    heading_tol: float,
) -> list[Callable[[], Maneuver]]:
    """Factories of the manoeuvres worth trying from ``pose``, simplest first:
    the polar law alone; turn round, then the polar law; turn round, back away to a staging pose
    on the goal's axis (behind it or in front of it), then drive in."""
    g = np.asarray(goal, dtype=float)[:3].copy()
    limits = controller.limits
    along, _across, heading_error = goal_frame(pose, g)
    local_goal = to_local(np.asarray(pose, dtype=float), g[:2])
    first = 1 if local_goal[0] >= 0.0 else -1
    needs_turn = abs(heading_error) > settings.turn_threshold
    D = settings.staging_distance
    sides = (-1.0, 1.0) if along <= 0.0 else (1.0, -1.0)

    def approach() -> PolarApproach:
        return PolarApproach(g, controller, position_tol, heading_tol)

    def turn() -> KPointTurn:
        return KPointTurn(
            float(g[2]),
            limits,
            speed=settings.speed,
            max_arc=settings.max_arc,
            tolerance=settings.turn_tolerance,
            first=first,
        )

    def stage(side: float) -> StraightMove:
        return StraightMove(g[:2], float(g[2]), side * D, limits, speed=settings.speed)

    out: list[Callable[[], Maneuver]] = [lambda: Maneuver("polar", [approach()])]
    if needs_turn:
        out.append(lambda: Maneuver("turn+polar", [turn(), approach()]))
    for side in sides:
        name = "behind" if side < 0 else "ahead"
        if needs_turn:
            out.append(
                lambda side=side, name=name: Maneuver(
                    f"turn+stage_{name}+polar", [turn(), stage(side), approach()]
                )
            )
        else:
            out.append(
                lambda side=side, name=name: Maneuver(
                    f"stage_{name}+polar", [stage(side), approach()]
                )
            )
    return out


@dataclass(frozen=True)
class ManeuverChoice:
    """The manoeuvre picked (a fresh one to run), its simulated time, and what was tried."""

    maneuver: Maneuver | None
    time_s: float
    tried: tuple[tuple[str, str], ...]  # (name, outcome: "reached" | "collides" | "misses")


def choose_maneuver(
    pose: ArrayLike,
    goal: ArrayLike,
    controller: PolarController,
    settings: ManeuverSettings,
    *,
    position_tol: float,
    heading_tol: float,
    last_speed: float = 0.0,
    dt: float = 0.1,
    horizon_s: float = 40.0,
    is_free: FreeFn | None = None,
    model: BicycleModel | None = None,
) -> ManeuverChoice:
    """Simulate each candidate (with slightly tighter tolerances than asked, as a margin) and
    return the quickest that reaches the goal without leaving free space."""
    model = model or BicycleModel(controller.limits.wheelbase)
    # tighter in simulation than live, so that a small model mismatch still ends within tolerance
    p_tol, h_tol = 0.7 * position_tol, 0.7 * heading_tol
    g = np.asarray(goal, dtype=float)
    best: tuple[float, Callable[[], Maneuver]] | None = None
    tried: list[tuple[str, str]] = []
    for factory in candidate_maneuvers(pose, goal, controller, settings, p_tol, h_tol):
        m = factory()
        # The simulated polar phases need their own direction state.
        _reset_polar(m)
        _, _, finished, traj, t = simulate(
            pose,
            m.step,
            controller.limits,
            dt=dt,
            horizon_s=horizon_s,
            last_speed=last_speed,
            model=model,
        )
        if is_free is not None and not np.all(is_free(traj[:, :2])):
            tried.append((m.name, "collides"))
            continue
        if not (finished and within(traj[-1], g, p_tol, h_tol)):
            tried.append((m.name, "misses"))
            continue
        tried.append((m.name, "reached"))
        if best is None or t < best[0] - 1e-9:
            best = (t, factory)
        if m.name == "polar":
            break  # the plain law works: no need to manoeuvre
    controller.reset()
    if best is None:
        return ManeuverChoice(None, math.inf, tuple(tried))
    return ManeuverChoice(best[1](), best[0], tuple(tried))


def _reset_polar(m: Maneuver) -> None:
    for phase in m.phases:
        if isinstance(phase, PolarApproach):
            phase.controller.reset()
