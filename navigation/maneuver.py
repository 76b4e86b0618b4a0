"""Manoeuvres for goals the polar law cannot reach with an Ackermann car, and the phases they
are made of.

A car cannot turn on the spot or slide sideways. When the goal needs that - a pure rotation, a
goal abeam and close, a goal heading far from the line of approach - a driver parks: turns the car
round with a few full-lock arcs, forward and back (:class:`KPointTurn`), then backs away along the
goal's axis (:class:`StraightMove`) and drives in again with the polar law (:class:`PolarApproach`)
from a pose it can handle. :class:`PathTracker` follows a polyline (:class:`Polyline`).

Every phase is a small stateful object with ``step(pose, last_speed) -> DriveCommand | None``
returning the *desired* command (the caller ramps the speed) or ``None`` when it is done; a
:class:`Maneuver` runs phases in turn. :func:`simulate` runs any of them on the shared bicycle
model (``slam.motion.BicycleModel``) with the speed ramp, and :func:`choose_maneuver` simulates
the candidates (:func:`candidate_maneuvers`) and picks the quickest that reaches the goal and keeps
clear of obstacles (:func:`keeps_clear`), so the follower only manoeuvres when it has to.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from navigation.command import DriveCommand
from navigation.controller import CarLimits, PolarController, ramp
from slam.geometry import to_local, wrap_angle
from slam.motion import BicycleModel

ClearanceFn = Callable[[NDArray[np.float64]], NDArray[np.float64]]
"""Signed clearance (m) of (N, 2) points from the (inflated) obstacles and walls: >= 0 is free
(``PlanningWorld.point_clearance`` is one)."""


class Phase(Protocol):
    """One part of a maneuver: a command per control step, None once it is done."""

    def step(self, pose: ArrayLike, last_speed: float) -> DriveCommand | None: ...


PhasesFactory = Callable[[], Sequence[Phase]]
"""Makes the phases of a candidate maneuver afresh (each phase keeps state)."""


def keeps_clear(
    trajectory: ArrayLike, clearance: ClearanceFn | None, allowance: float = 0.0
) -> bool:
    """Does the trajectory ((N, 2+) positions) stay in free space?

    ``allowance`` (m) is how far into the inflated obstacles' margin a simulated trajectory may
    go (path tracking cuts corners by about a centimetre; keep it below the planner's margin).
    A car that starts deeper than that may only move out: no point deeper than its start.
    """
    if clearance is None:
        return True
    c = np.asarray(clearance(np.asarray(trajectory, dtype=float)[:, :2]), dtype=float)
    if c.size == 0:
        return True
    return bool(np.all(c >= min(-allowance, float(c[0])) - 1e-9))


_STOPPED = 1e-3


class KPointTurn:
    """Turn the car to ``target_heading`` with alternating full-lock arcs.

    To turn counter-clockwise the car drives forward at full left lock and backward at full
    right lock (both turn it the same way), each arc at most ``max_arc`` rad of heading, stopping
    before every change of direction. ``first`` picks the first arc's direction (+1 forward,
    -1 reverse). Done when the heading is within ``tolerance``. ``period`` is the control period
    (s): the speed is cut so that one period's turn never overshoots the arc or the target
    (with a 0.5 s loop, full lock at 0.15 m/s turns the car 21 deg a period).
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
        period: float = 0.1,
    ) -> None:
        self.target = float(target_heading)
        self.limits = limits
        self.period = max(float(period), 1e-3)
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
        kappa = self.limits.max_curvature
        brake_turn = last_speed**2 / (2.0 * self.limits.max_accel) * kappa
        left = self.max_arc - turned - brake_turn
        if left <= 0.25 * self.tolerance:
            self.braking = True
            return DriveCommand(0.0, steering)
        # no more turn in one period than is left of the arc or of the heading error
        cap = min(left, abs(error)) / (self.period * kappa)
        v = min(self.speed, max(self.limits.min_speed, cap))
        return DriveCommand(self.direction * v, steering)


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
        period: float = 0.1,
    ) -> None:
        self.period = max(float(period), 1e-3)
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
        v = min(v, max(self.limits.min_speed, abs(remaining) / self.period))  # land, not pass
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
    traj = [p]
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
        p = model.move(p, (speed, cmd.steering), dt)  # a new array: no copy needed
        traj.append(p)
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
    clearance: ClearanceFn | None = None,
    allowance: float = 0.0,
    model: BicycleModel | None = None,
) -> Prediction:
    """Would the polar law (a copy of ``controller``'s settings) bring the car from ``pose`` to
    ``goal`` within the tolerances in ``horizon_s`` without leaving free space?"""
    sim = controller.fresh()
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
    collided = not keeps_clear(traj, clearance, allowance)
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
        period: float = 0.1,
    ) -> None:
        self.period = max(float(period), 1e-3)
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
        # With a long control period, drive at most a quarter of the way per period (the same
        # path, slower): the held command then still follows the law closely.
        rho = math.hypot(p[0] - self.goal[0], p[1] - self.goal[1])
        cap = max(self.controller.limits.min_speed, 0.25 * rho / self.period)
        out = self.controller.desired(p, self.goal, speed_cap=cap)
        if self._direction is not None and out.direction != self._direction:
            self.flips += 1
            if self.flips > self.max_flips:
                self.gave_up = True
                return None
        self._direction = out.direction
        return out.command


class Polyline:
    """A path's polyline: arc length, segment directions, projection, points by arc length."""

    def __init__(self, xy: ArrayLike) -> None:
        self.xy = np.asarray(xy, dtype=float).reshape(-1, 2).copy()
        seg = np.diff(self.xy, axis=0)
        self.seg_len = np.hypot(seg[:, 0], seg[:, 1])
        self.seg_dir = np.arctan2(seg[:, 1], seg[:, 0]) if len(seg) else np.zeros(0)
        self.cum = np.concatenate([[0.0], np.cumsum(self.seg_len)])
        self.length = float(self.cum[-1])
        self._unit = [(math.cos(float(h)), math.sin(float(h))) for h in self.seg_dir]

    def end_direction(self, span: float = 0.15) -> float:
        """Direction of arrival at the end: from the point ``span`` metres back along the path
        to the end (robust to a tiny last segment)."""
        if len(self.seg_len) == 0:
            return 0.0
        return self.direction(self.length - span, self.length)

    def direction(self, a_s: float, b_s: float) -> float:
        """Direction from the point at arc length ``a_s`` to the one at ``b_s`` (the path's
        direction at ``b_s`` where they coincide)."""
        a, _, _ = self.point_at(a_s)
        b, heading, _ = self.point_at(b_s)
        d = b - a
        if float(np.hypot(*d)) < 1e-9:
            return heading
        return math.atan2(float(d[1]), float(d[0]))

    def point_at(self, s: float) -> tuple[NDArray[np.float64], float, int]:
        """(point, direction, segment index) at arc length ``s`` (clamped to the path)."""
        if len(self.seg_len) == 0:
            return self.xy[0].copy(), 0.0, 0
        s = min(max(s, 0.0), self.length)
        i = int(np.searchsorted(self.cum, s, side="right")) - 1
        i = min(max(i, 0), len(self.seg_len) - 1)
        u = np.array(self._unit[i])
        return self.xy[i] + (s - self.cum[i]) * u, float(self.seg_dir[i]), i

    def project(
        self, p: ArrayLike, s_min: float, segment: int, window: int = 4
    ) -> tuple[float, int]:
        """Arc length and segment of the point of the path nearest ``p`` among the segments
        ``segment .. segment + window - 1``, never behind ``s_min``."""
        q = np.asarray(p, dtype=float)
        qx, qy = float(q[0]), float(q[1])
        best_s, best_d, best_i = s_min, math.inf, segment
        for i in range(segment, min(segment + window, len(self.seg_len))):
            ax, ay = float(self.xy[i, 0]), float(self.xy[i, 1])
            ux, uy = self._unit[i]
            along = min(max((qx - ax) * ux + (qy - ay) * uy, 0.0), float(self.seg_len[i]))
            d = math.hypot(ax + along * ux - qx, ay + along * uy - qy)
            s = float(self.cum[i]) + along
            if d < best_d - 1e-12 and s >= s_min - 1e-9:
                best_s, best_d, best_i = s, d, i
        return best_s, best_i


class PathTracker:
    """Follow a polyline: steer with the polar law for the point ``lookahead`` metres further
    along the path (with the path's direction there), at ``cruise_speed`` (less in tight
    turns). ``reverse`` backs along the path. With ``end_tolerance`` set the phase drives to the
    path's end, slowing down, and is done within that distance of it (or once past it);
    without, it never ends by itself."""

    def __init__(
        self,
        line: Polyline,
        controller: PolarController,
        *,
        lookahead: float,
        cruise_speed: float,
        s: float = 0.0,
        segment: int = 0,
        reverse: bool = False,
        end_tolerance: float | None = None,
    ) -> None:
        self.line = line
        self.controller = controller
        self.lookahead = lookahead
        self.cruise_speed = cruise_speed
        self.s = s
        self.segment = segment
        self.reverse = reverse
        self.end_tolerance = end_tolerance

    def clone(self, *, end_tolerance: float | None = None) -> PathTracker:
        """A copy at the same place on the path, with its own controller state."""
        return PathTracker(
            self.line,
            self.controller.fresh(),
            lookahead=self.lookahead,
            cruise_speed=self.cruise_speed,
            s=self.s,
            segment=self.segment,
            reverse=self.reverse,
            end_tolerance=end_tolerance,
        )

    @property
    def remaining(self) -> float:
        return self.line.length - self.s

    def advance(self, pose: ArrayLike) -> None:
        if len(self.line.seg_len):
            self.s, self.segment = self.line.project(pose, self.s, self.segment)

    def carrot_index(self) -> int:
        """Index of the waypoint at the end of the segment the carrot is on."""
        return self.line.point_at(self.s + self.lookahead)[2] + 1

    def step(self, pose: ArrayLike, last_speed: float) -> DriveCommand | None:
        p = np.asarray(pose, dtype=float)
        self.advance(p)
        limits = self.controller.limits
        end = self.line.xy[-1]
        d_end = float(np.hypot(*(p[:2] - end)))
        if self.end_tolerance is not None:
            last = self.line.end_direction() if len(self.line.seg_dir) else p[2]
            past = (p[0] - end[0]) * math.cos(last) + (p[1] - end[1]) * math.sin(last) >= 0.0
            if d_end <= self.end_tolerance or past or len(self.line.seg_len) == 0:
                return None
        xy, heading, _ = self.line.point_at(self.s + self.lookahead)
        if self.reverse:  # backing along the path: the car faces the other way
            heading = float(wrap_angle(heading + math.pi))
        out = self.controller.desired(p, np.array([xy[0], xy[1], heading]))
        steer = out.command.steering
        speed = self.cruise_speed * (1.0 - 0.5 * abs(steer) / limits.max_steering)
        speed = min(speed, limits.max_speed)
        if self.end_tolerance is not None:
            speed = min(speed, 0.03 + d_end)
        return DriveCommand(speed if out.direction > 0 else -speed, steer)


class Maneuver:
    """A named sequence of phases (objects with ``step(pose, last_speed)``) run in turn."""

    def __init__(self, name: str, phases: Sequence[Phase]) -> None:
        self.name = name
        self.phases = list(phases)
        self.index = 0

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


def _label(first: int, arc: float) -> str:
    return f"{'fwd' if first > 0 else 'rev'}{round(math.degrees(arc))}"


def candidate_maneuvers(
    pose: ArrayLike,
    goal: ArrayLike,
    controller: PolarController,
    settings: ManeuverSettings,
    position_tol: float,
    heading_tol: float,
    arrive: Callable[[], PathTracker] | None = None,
    period: float = 0.1,
) -> list[Callable[[], Maneuver]]:
    """Factories of the manoeuvres worth trying from ``pose``, simplest first.

    Each is the polar law to the goal at the end, after one of: nothing (``polar``); a k-point
    turn to the goal heading (``turn_fwd50``: forward first, 50 deg arcs; reverse first; short
    arcs for tight places); a turn and a straight move to a staging pose ``staging_distance``
    behind or ahead of the goal on its axis (``stage_behind`` / ``stage_ahead``). With
    ``arrive`` (a factory of a :class:`PathTracker` that drives the rest of the planned path)
    the same list again, prefixed by driving the path to its end (``arrive+...``): the safe
    choice next to obstacles, where a shortcut of the polar law would cut a corner.
    """
    g = np.asarray(goal, dtype=float)[:3].copy()
    limits = controller.limits
    D = settings.staging_distance
    short_arc = 0.5 * settings.max_arc

    def approach() -> PolarApproach:
        return PolarApproach(g, controller, position_tol, heading_tol, period=period)

    def turn(first: int, arc: float) -> KPointTurn:
        return KPointTurn(
            float(g[2]),
            limits,
            speed=settings.speed,
            max_arc=arc,
            tolerance=settings.turn_tolerance,
            first=first,
            period=period,
        )

    def stage(side: float) -> StraightMove:
        return StraightMove(
            g[:2], float(g[2]), side * D, limits, speed=settings.speed, period=period
        )

    def middles(at: NDArray[np.float64]) -> list[tuple[str, PhasesFactory]]:
        along, _across, heading_error = goal_frame(at, g)
        local_goal = to_local(at, g[:2])
        first = 1 if local_goal[0] >= 0.0 else -1
        sides = (-1.0, 1.0) if along <= 0.0 else (1.0, -1.0)
        out: list[tuple[str, PhasesFactory]] = [("", list)]
        # the lambdas' default arguments bind the loop variables; mypy cannot infer the type of
        # a lambda with default arguments (python/mypy#15459): hence the ignores here and below
        needs_turn = abs(heading_error) > settings.turn_threshold
        if needs_turn:
            for f, arc in (
                (first, settings.max_arc),
                (-first, settings.max_arc),
                (first, short_arc),
            ):
                out.append((f"turn_{_label(f, arc)}+", lambda f=f, arc=arc: [turn(f, arc)]))  # type: ignore[misc]
        for side in sides:
            name = f"stage_{'behind' if side < 0 else 'ahead'}+"
            if needs_turn:

                def turn_stage(side: float = side) -> list[Phase]:
                    return [turn(first, settings.max_arc), stage(side)]

                out.append(("turn+" + name, turn_stage))
            else:
                out.append((name, lambda side=side: [stage(side)]))  # type: ignore[misc]
        return out

    p = np.asarray(pose, dtype=float)[:3].copy()
    result: list[Callable[[], Maneuver]] = []
    for name, make in middles(p):
        result.append(lambda name=name, make=make: Maneuver(name + "polar", [*make(), approach()]))  # type: ignore[misc]
    if arrive is not None:
        line = arrive().line
        end_heading = line.end_direction() if len(line.seg_dir) else float(p[2])
        at_end = np.array([line.xy[-1, 0], line.xy[-1, 1], end_heading])
        for name, make in middles(at_end):
            result.append(
                lambda name=name, make=make: Maneuver(  # type: ignore[misc]
                    "arrive+" + name + "polar", [arrive(), *make(), approach()]
                )
            )
    return result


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
    clearance: ClearanceFn | None = None,
    allowance: float = 0.0,
    model: BicycleModel | None = None,
    arrive: Callable[[], PathTracker] | None = None,
) -> ManeuverChoice:
    """Simulate each candidate (with slightly tighter tolerances than asked, as a margin) and
    return the quickest that reaches the goal without leaving free space."""
    model = model or BicycleModel(controller.limits.wheelbase)
    # tighter in simulation than live, so that a small model mismatch still ends within tolerance
    # (a goal that takes any heading, heading_tol = pi, keeps it)
    p_tol = 0.85 * position_tol
    h_tol = heading_tol if heading_tol >= math.pi else 0.85 * heading_tol
    g = np.asarray(goal, dtype=float)
    best: tuple[float, Callable[[], Maneuver]] | None = None
    tried: list[tuple[str, str]] = []
    candidates = candidate_maneuvers(
        pose, goal, controller, settings, p_tol, h_tol, arrive=arrive, period=dt
    )
    for factory in candidates:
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
        if not keeps_clear(traj, clearance, allowance):
            tried.append((m.name, "collides"))
            continue
        if not (finished and within(traj[-1], g, p_tol, h_tol)):
            tried.append((m.name, "misses"))
            continue
        tried.append((m.name, "reached"))
        if best is None or t < best[0] - 1e-9:
            best = (t, factory)
        if m.name in ("polar", "arrive+polar"):
            break  # the plain law (after the path) works: no need to manoeuvre
    controller.reset()
    if best is None:
        return ManeuverChoice(None, math.inf, tuple(tried))
    return ManeuverChoice(best[1](), best[0], tuple(tried))


def _reset_polar(m: Maneuver) -> None:
    for phase in m.phases:
        if isinstance(phase, PolarApproach):
            phase.controller.reset()
