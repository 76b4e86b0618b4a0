"""Following a planned path to a goal pose with an Ackermann car.

:class:`PathFollower` drives along the waypoints of a :class:`navigation.path.Path`:

- ``track``: it steers with the polar law for the point ``lookahead`` metres further along the
  path (with the path's direction there), so it passes intermediate waypoints without stopping
  at each. With a ``clearance`` function (the planning world) it simulates ``guard_horizon``
  seconds of tracking ahead; if that would enter an obstacle (a corner sharper than the turning
  radius, the car off the path) it stops and turns onto the path instead (``align``: a k-point
  turn in place, or after driving to the corner), each option simulated and checked; where none
  fits (the car left beside a stand), after first driving straight back or on a little
  (:data:`BACK_OUT_M`), and where none of those fits either, the same turns allowed
  ``tight_allowance`` into the obstacles' margin (less than the planner's margin: the body
  keeps clear of the stand itself) until the car is out of the margin.
- ``align``: also at the start, when the car faces away from the path.
- ``final`` / ``maneuver``: over the last ``final_approach`` metres it runs the polar law to the
  goal pose itself (the last waypoint with the goal heading) - or, when the simulated law would
  not get there (a pure rotation, a goal abeam, a heading the turning radius cannot reach, an
  obstacle in the way), the quickest simulated manoeuvre that does
  (:func:`navigation.maneuver.choose_maneuver`: drive the path to its end, k-point turns,
  staging poses on the goal's axis).

The goal is reached when the pose is within ``position_tolerance`` and ``heading_tolerance``
(a goal started with ``any_heading``: within ``position_tolerance``, whatever the heading).
Every other end is ``"failed"`` with a reason, and commands a stop: ``stalled`` (commanded to
move, the car did not), ``no_progress`` (recoveries used up), ``no_maneuver`` (nothing simulated
reaches the goal), ``blocked`` (no way to follow the path that keeps clear), ``timeout``,
``bad_pose``, ``not_started``, or the reason given to :meth:`PathFollower.cancel`.

``start`` is cheap (no search; the first ``step`` decides); the server calls ``plan`` and
``start`` for each leg of a route. Simulations run at the control period seen (at least
``prediction_period``), so with the server's 0.5 s loop they hold each command as the car does.
"""

from __future__ import annotations

import copy
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from navigation.command import DriveCommand
from navigation.controller import CarLimits, PolarController, PolarGains, ramp
from navigation.maneuver import (
    ClearanceFn,
    KPointTurn,
    Maneuver,
    ManeuverSettings,
    PathTracker,
    PhasesFactory,
    Polyline,
    StraightMove,
    choose_maneuver,
    keeps_clear,
    simulate,
    within,
)
from navigation.path import Path
from slam.geometry import wrap_angle
from slam.motion import BicycleModel

log = logging.getLogger(__name__)

FollowState = Literal["driving", "reached", "failed"]
# straight moves (m, signed: back first) tried before a turn onto the path where none fits
BACK_OUT_M = (-0.15, -0.3, 0.15, 0.3)
Phase = KPointTurn | StraightMove | PathTracker
# a turn onto the path worth simulating: its name, its phases, where to resume on the path
TurnCandidate = tuple[str, PhasesFactory, tuple[float, int] | None]


@dataclass(frozen=True)
class FollowerConfig:
    """Settings of :class:`PathFollower` (metres, seconds, radians, m/s)."""

    position_tolerance: float = 0.05
    heading_tolerance: float = math.radians(10.0)
    lookahead: float = 0.15
    final_approach: float = 0.6
    cruise_speed: float = 0.25
    align_threshold: float = math.radians(30.0)
    align_tolerance: float = math.radians(12.0)
    stall_time: float = 3.0
    stall_distance: float = 0.02
    no_progress_time: float = 10.0
    max_recoveries: int = 3
    time_limit: float | None = None  # None: 40 s + path length / (cruise_speed / 2)
    control_period: float = 0.1  # expected time between steps (the first step uses it)
    # time step of the simulations that choose a manoeuvre: at least the control period seen
    # (the car holds each command for a whole period, and the simulation must do the same)
    prediction_period: float = 0.2
    prediction_horizon: float = 30.0  # simulated seconds a manoeuvre may take
    gains: PolarGains = field(default_factory=PolarGains)
    tracking_gains: PolarGains = field(default_factory=PolarGains)
    clearance_allowance: float = 0.015
    # how far into the margin a turn onto the path may go where no turn keeps the allowance above
    # (the car left in a tight spot): below the planner's margin, so the body keeps clear
    tight_allowance: float = 0.04
    guard_horizon: float = 2.0  # s of path tracking simulated ahead to check it keeps clear
    max_corner_turns: int = 8
    reverse_hysteresis: float = 0.35
    maneuver: ManeuverSettings = field(default_factory=ManeuverSettings)

    def __post_init__(self) -> None:
        positive = (
            "position_tolerance",
            "heading_tolerance",
            "lookahead",
            "cruise_speed",
            "stall_time",
            "stall_distance",
            "no_progress_time",
            "control_period",
            "prediction_period",
            "prediction_horizon",
        )
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(
                    f"follower config: {name} must be a positive number; got {value!r}"
                )
        for name in ("clearance_allowance", "tight_allowance"):
            value = getattr(self, name)
            if not 0.0 <= value < 0.1:
                raise ValueError(f"follower config: {name} must be in [0, 0.1) m; got {value!r}")
        if self.final_approach < 0 or self.max_recoveries < 0:
            raise ValueError("follower config: final_approach and max_recoveries must be >= 0")
        if self.time_limit is not None and not self.time_limit > 0:
            raise ValueError(f"follower config: time_limit must be > 0; got {self.time_limit!r}")


def failure_code(reason: str | None) -> str:
    """The code a failed status's reason starts with: ``"stalled"`` for ``"stalled: ..."``
    (see the module doc for the codes; a reason given to :meth:`PathFollower.cancel` is its own
    code)."""
    return (reason or "").split(":", 1)[0].strip()


@dataclass(frozen=True)
class FollowStatus:
    """What :meth:`PathFollower.step` decided: the command to apply, the state, why it failed
    (``None`` unless failed), the index of the waypoint being driven to, and the mode
    (``track``, ``align``, ``final``, ``maneuver``, ``idle``) for display."""

    command: DriveCommand
    state: FollowState
    reason: str | None
    waypoint_index: int
    mode: str = "track"


class PathFollower:
    """Drive a path to its goal pose; one :meth:`step` per control period.

    ``clearance`` (optional) gives the signed clearance (m) of (N, 2) points from the inflated
    obstacles and walls, e.g. ``world.point_clearance`` of the newest
    :class:`~navigation.world.PlanningWorld`; every manoeuvre the follower simulates must keep
    clear of them (see :func:`~navigation.maneuver.keeps_clear`), so a k-point turn next to an
    obstacle is refused in favour of one that fits. Assign a new one when the map changes.
    """

    def __init__(
        self,
        limits: CarLimits | None = None,
        config: FollowerConfig | None = None,
        *,
        clearance: ClearanceFn | None = None,
    ) -> None:
        self.limits = limits or CarLimits()
        self.config = config or FollowerConfig()
        self.clearance = clearance
        c = self.config
        self._model = BicycleModel(self.limits.wheelbase)
        self._polar = PolarController(c.gains, self.limits, reverse_hysteresis=c.reverse_hysteresis)
        self._tracker: PathTracker | None = None
        self._path: NDArray[np.float64] | None = None
        self._goal = np.zeros(3)
        self._heading_tol = self.config.heading_tolerance
        self._state: FollowState = "failed"
        self._reason: str | None = "not_started"
        self.last_speed = 0.0
        self.last_steering = 0.0

    # ------------------------------------------------------------------ set up
    def start(
        self, path: Path, goal_heading: float | None = None, *, any_heading: bool = False
    ) -> None:
        """Follow ``path`` to its last waypoint, ending with ``goal_heading`` (rad; default the
        last waypoint's heading). ``any_heading``: a goal that asks for a position only - it is
        reached at the position whatever the heading (the approach still aims along the path's
        end, the natural way in). Cheap: nothing is planned until the next :meth:`step`."""
        wp = np.asarray(path.waypoints, dtype=float)
        if wp.ndim != 2 or wp.shape[0] < 1 or wp.shape[1] < 2 or not np.all(np.isfinite(wp)):
            raise ValueError(f"path waypoints must be a finite (M, 3) array; got shape {wp.shape}")
        if wp.shape[1] == 2:
            wp = np.column_stack([wp, np.zeros(len(wp))])
        # drop repeated points so every segment has a direction
        keep = np.ones(len(wp), dtype=bool)
        keep[1:] = np.hypot(*(np.diff(wp[:, :2], axis=0).T)) > 1e-9
        wp = wp[keep]
        heading = float(wp[-1, 2]) if goal_heading is None else float(goal_heading)
        if not math.isfinite(heading):
            raise ValueError(f"goal_heading must be finite; got {goal_heading!r}")
        self._path = wp[:, :2].copy()
        self._line = Polyline(self._path)
        self._goal = np.array([wp[-1, 0], wp[-1, 1], wrap_angle(heading)])
        c = self.config
        self._heading_tol = math.pi if any_heading else c.heading_tolerance
        length = self._line.length
        self._time_limit = (
            c.time_limit if c.time_limit is not None else 40.0 + length / (0.5 * c.cruise_speed)
        )
        self._state = "driving"
        self._reason = None
        self._mode = "begin"
        self._maneuver: Maneuver | None = None
        self._recoveries = 0
        self._corner_turns = 0
        self._resume: tuple[float, int] | None = None
        self._maneuver_ok_until: float | None = None
        self._guard_ok_until: float | None = None
        self._spare = 0.0  # clearance turns and manoeuvres keep beyond the margin (refuse())
        self._allowance = c.clearance_allowance  # into the margin, for the turn being driven
        self._period = c.control_period
        self._t0: float | None = None
        self._last_t: float | None = None
        self._best_cost = math.inf
        self._best_t = 0.0
        self._moved_pose: NDArray[np.float64] | None = None
        self._moved_t = 0.0
        self._commanded_since: float | None = None
        self._polar.reset()
        self._tracker = PathTracker(
            self._line,
            PolarController(c.tracking_gains, self.limits, allow_reverse=False),
            lookahead=c.lookahead,
            cruise_speed=c.cruise_speed,
        )

    def go_to(self, goal: ArrayLike) -> None:
        """Drive to the pose ``goal`` (x, y, theta) directly (no planned path)."""
        g = np.asarray(goal, dtype=float)
        self.start(Path(g[None, :3], 0.0, math.inf, "direct"), float(g[2]))

    def cancel(self, reason: str = "cancelled") -> None:
        """End the goal now; the next step commands a stop."""
        self._finish("failed", reason)

    @property
    def goal(self) -> NDArray[np.float64]:
        return self._goal.copy()

    @property
    def state(self) -> FollowState:
        return self._state

    @property
    def phase(self) -> str:
        """What the follower is doing, for the log: its mode, with the manoeuvre's name when
        it runs one (``track``, ``align:turn_fwd50``, ``final:arrive+polar``...)."""
        mode = self._mode_name()
        m = self._maneuver
        if m is None or mode not in ("align", "final", "maneuver"):
            return mode
        return f"{mode}:{m.name}"

    # ------------------------------------------------------------------ the step
    def step(self, pose: ArrayLike, t: float) -> FollowStatus:
        """The command for the car at ``pose`` (map frame) at clock time ``t`` (s)."""
        if self._path is None or self._state != "driving":
            return self._status_stopped(self._mode_name())
        p = np.asarray(pose, dtype=float).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)) or not math.isfinite(t):
            self._finish("failed", f"bad_pose: pose {pose!r} at t={t!r} is not a finite (3,)")
            return self._status_stopped("idle")
        c = self.config
        if self._t0 is None:
            self._t0 = t
            self._best_t = t
            self._moved_t = t
            self._moved_pose = p.copy()
            if self.config.time_limit is None:  # a direct goal has no path length: use distance
                self._time_limit += self._distance(p) / (0.5 * c.cruise_speed)
        dt = c.control_period if self._last_t is None else min(max(t - self._last_t, 0.0), 1.0)
        if dt > 1e-3:
            self._period = dt
        self._last_t = t

        if within(p, self._goal, c.position_tolerance, self._heading_tol):
            self._finish("reached", None)
            return self._status_stopped("final")
        if t - self._t0 > self._time_limit:
            self._finish(
                "failed",
                f"timeout: goal not reached in {self._time_limit:.0f} s "
                f"({self._distance(p):.2f} m and {self._heading_error_deg(p):.0f} deg off)",
            )
            return self._status_stopped(self._mode_name())
        failure = self._check_stall(p, t)
        if failure is None:
            failure = self._check_progress(p, t)
        if failure is not None:
            self._finish("failed", failure)
            return self._status_stopped(self._mode_name())

        desired = self._desired(p)
        if self._state != "driving":  # a decision inside _desired ended the goal
            return self._status_stopped(self._mode_name())
        speed = ramp(self.last_speed, desired.speed, self.limits.max_accel, dt)
        self.last_speed = speed
        self.last_steering = desired.steering
        if abs(desired.speed) > 0.02:
            if self._commanded_since is None:
                self._commanded_since = t
        else:
            self._commanded_since = None
        return FollowStatus(
            DriveCommand(speed, desired.steering),
            "driving",
            None,
            self._waypoint_index(),
            self._mode_name(),
        )

    # ------------------------------------------------------------------ modes
    def _desired(self, p: NDArray[np.float64]) -> DriveCommand:
        if self._mode == "begin":
            self._begin(p)
        if self._allowance > self._base_allowance() and self._out_of_margin(p):
            self._allowance = self._base_allowance()  # out of the tight spot
        if self._mode == "align" and not self._maneuver_keeps_clear(p):
            # the car has drifted from the simulated turn (model error): choose again from here
            self._turn_onto_path(p, "the turn onto the path would now enter an obstacle")
            if self._state != "driving":
                return DriveCommand(0.0, self.last_steering)
            if self._mode == "track" and not self._track_is_safe(p):
                self._finish("failed", "blocked: no way onto the path keeps clear")
                return DriveCommand(0.0, self.last_steering)
        if self._mode == "align":
            assert self._maneuver is not None and self._tracker is not None
            cmd = self._maneuver.step(p, self.last_speed)
            if cmd is not None:
                return cmd
            if self._resume is not None:  # turned at a corner: carry on from there
                self._tracker.s, self._tracker.segment = self._resume
                self._resume = None
            self._guard_ok_until = None
            self._mode = "track"
        if self._mode == "track":
            assert self._tracker is not None
            self._tracker.advance(p)
            if self._tracker.remaining <= self.config.final_approach:
                self._enter_final(p)
            elif self._track_is_safe(p):
                cmd = self._tracker.step(p, self.last_speed)
                assert cmd is not None  # a tracker without end tolerance never ends
                return cmd
            else:
                # following the path from here would enter an obstacle (a corner sharper than
                # the turning radius, or the car off the path): stop and turn onto it
                self._turn_onto_path(p, "the path ahead turns tighter than the car can")
                if self._mode == "align" and self._maneuver is not None:
                    cmd = self._maneuver.step(p, self.last_speed)
                    if cmd is not None:
                        return cmd
        if (
            self._mode == "final"
            and self._state == "driving"
            and self._maneuver is not None
            and not self._maneuver_keeps_clear(p)
        ):
            self._recover(p, "the manoeuvre would now enter an obstacle")
        if self._mode == "final" and self._state == "driving" and self._maneuver is not None:
            cmd = self._maneuver.step(p, self.last_speed)
            if cmd is not None:
                return cmd
            # the manoeuvre ended outside tolerance (else step() saw "reached"): decide again
            self._recover(p, "the manoeuvre ended off the goal")
            if self._state == "driving" and self._maneuver is not None:
                cmd = self._maneuver.step(p, self.last_speed)
                if cmd is not None:
                    return cmd
        return DriveCommand(0.0, self.last_steering)

    def _begin(self, p: NDArray[np.float64]) -> None:
        assert self._path is not None and self._tracker is not None
        self._tracker.advance(p)
        if len(self._path) < 2 or self._tracker.remaining <= self.config.final_approach:
            self._enter_final(p)
            return
        direction = self._path_direction_ahead()
        error = abs(float(wrap_angle(direction - p[2])))
        self._mode = "track"
        if error > self.config.align_threshold or not self._track_is_safe(p):
            self._turn_onto_path(p, "cannot turn onto the path here", start=True)

    def _out_of_margin(self, p: NDArray[np.float64]) -> bool:
        return self.clearance is None or float(self.clearance(p[None, :2])[0]) >= 0.0

    def _path_direction_ahead(self) -> float:
        """Direction from the car's place on the path to the point a lookahead further on."""
        assert self._tracker is not None
        s = self._tracker.s
        return self._line.direction(s, s + max(self.config.lookahead, 0.15))

    def _track_is_safe(self, p: NDArray[np.float64]) -> bool:
        """Would tracking the path from here for ``guard_horizon`` s keep clear?"""
        if self.clearance is None or self._tracker is None:
            return True
        t = self._last_t if self._last_t is not None else 0.0
        if self._guard_ok_until is not None and t < self._guard_ok_until:
            return True
        ok = self._tracking_keeps_clear(p, self.last_speed)
        # a clear look ahead of guard_horizon s holds for a while: look again in a quarter of it
        self._guard_ok_until = t + 0.25 * self.config.guard_horizon if ok else None
        return ok

    def _maneuver_checked(self) -> None:
        """A manoeuvre was just chosen by simulation from here: no need to check it again yet."""
        t = self._last_t if self._last_t is not None else 0.0
        self._maneuver_ok_until = t + 0.25 * self.config.guard_horizon

    def _maneuver_keeps_clear(self, p: NDArray[np.float64]) -> bool:
        """Does the rest of the running manoeuvre, simulated from the pose now, keep clear?
        (Checked every quarter of ``guard_horizon``: the car may drift from the simulation it
        was chosen by.)"""
        if self.clearance is None or self._maneuver is None:
            return True
        t = self._last_t if self._last_t is not None else 0.0
        if self._maneuver_ok_until is not None and t < self._maneuver_ok_until:
            return True
        sim = copy.deepcopy(self._maneuver)
        _, _, _, traj, _ = simulate(
            p,
            sim.step,
            self.limits,
            dt=self._prediction_dt(),
            horizon_s=self.config.prediction_horizon,
            last_speed=self.last_speed,
            model=self._model,
        )
        ok = keeps_clear(traj, self.clearance, self._allowance)
        self._maneuver_ok_until = t + 0.25 * self.config.guard_horizon if ok else None
        return ok

    def _tracking_keeps_clear(
        self,
        p: NDArray[np.float64],
        last_speed: float,
        at: tuple[float, int] | None = None,
    ) -> bool:
        """Would tracking from ``p`` (on the path at ``at`` = (s, segment), default where the
        tracker is) keep clear for ``guard_horizon`` s?"""
        assert self._tracker is not None
        sim = self._tracker.clone()
        if at is not None:
            sim.s, sim.segment = at
        _, _, _, traj, _ = simulate(
            p,
            sim.step,
            self.limits,
            dt=self._prediction_dt(),
            horizon_s=self.config.guard_horizon,
            last_speed=last_speed,
            model=self._model,
        )
        # a spare asked for by refuse() is for the turns and manoeuvres: never for the path itself
        return keeps_clear(
            traj, self.clearance, max(self._allowance, self.config.clearance_allowance)
        )

    def _base_allowance(self) -> float:
        """How far into the margin a turn or manoeuvre may go (less any spare refuse() set)."""
        return self.config.clearance_allowance - self._spare

    def refuse(self, pose: ArrayLike, spare: float) -> bool:
        """The collision guard stopped the command: its model of the body and the pose's
        uncertainty put the running turn onto the path too close. Choose it again from
        ``pose``, keeping ``spare`` m clear beyond the margin (for the rest of the leg). False
        when the car was not turning onto the path, or no other turn fits (then the status is
        failed with the reason, as any turn that does not fit). Not for the final manoeuvre:
        next to the goal the spare leaves none that fits (measured live: three new paths in two
        seconds, then the goal ended), and a new path does better there."""
        if self._path is None or self._state != "driving" or self._mode != "align":
            return False
        p = np.asarray(pose, dtype=float).reshape(-1)
        self._spare = max(self._spare, float(spare))
        self._turn_onto_path(p, "the collision guard stopped the turn onto the path")
        return self._state == "driving"

    def _turn_onto_path(self, p: NDArray[np.float64], why: str, *, start: bool = False) -> None:
        """Stop and turn onto the path (in place, or at the corner ahead), checked by
        simulation; else fail (or, at the start with the path behind, follow it in reverse)."""
        assert self._tracker is not None
        self._corner_turns += 1
        if self._corner_turns > self.config.max_corner_turns:
            self._finish(
                "failed",
                f"blocked: {why} (after {self.config.max_corner_turns} turns onto the path)",
            )
            return
        choice = self._choose_turn(p)
        if choice is not None:
            self._maneuver, self._resume = choice
            self._maneuver_checked()
            self._mode = "align"
            return
        direction = self._path_direction_ahead()
        error = abs(float(wrap_angle(direction - p[2])))
        if start and error > math.pi / 2:
            # no room to turn round here: drive the path in reverse instead
            log.info("no room to turn onto the path: following it in reverse")
            self._tracker.reverse = True
            self._tracker.controller.allow_reverse = True
            if self._track_is_safe(p):
                return
            self._tracker.reverse = False
            self._tracker.controller.allow_reverse = False
        if self.clearance is None:
            return  # nothing to check against: track as well as the car can
        x, y = float(p[0]), float(p[1])
        self._finish(
            "failed",
            f"blocked: {why} at ({x:.2f}, {y:.2f}) and no turn there keeps clear of the "
            "obstacles (replan, or smooth the path for the turning radius)",
        )

    def _turn_candidates(
        self,
    ) -> list[TurnCandidate]:
        """(name, phases factory, where to resume on the path) of the turns onto the path worth
        simulating: in place onto the direction of the path a little ahead, or after driving on
        to one of the next corners, onto the direction after it."""
        assert self._tracker is not None
        line, s0 = self._line, self._tracker.s
        m = self.config.maneuver
        period = self._prediction_dt()

        def turn(h: float, first: int, arc: float) -> KPointTurn:
            return KPointTurn(
                h,
                self.limits,
                speed=m.speed,
                max_arc=arc,
                tolerance=self.config.align_tolerance,
                first=first,
                period=period,
            )

        direction = line.direction

        out: list[TurnCandidate] = []
        # mypy cannot type a lambda with default arguments (python/mypy#15459): the ignores
        headings: list[float] = []
        for span in (0.15, 0.3, 0.5):
            h = direction(s0, s0 + span)
            if all(abs(float(wrap_angle(h - k))) > math.radians(5.0) for k in headings):
                headings.append(h)
        variants = [(f, arc) for f in (1, -1) for arc in (m.max_arc, 0.5 * m.max_arc)]
        for h in headings:
            for f, arc in variants:
                out.append(("turn", lambda h=h, f=f, arc=arc: [turn(h, f, arc)], None))  # type: ignore[misc]
        # corners ahead within reach of the guard: drive to the corner, then turn there
        reach = self.config.cruise_speed * self.config.guard_horizon + self.config.lookahead
        corners = 0
        for j in range(self._tracker.segment + 1, len(line.xy) - 1):
            sj = float(line.cum[j])
            if sj <= s0 + 0.05:
                continue
            if sj > s0 + reach or corners >= 2:
                break
            h_in, h_out = direction(sj - 0.15, sj), direction(sj, sj + 0.15)
            if abs(float(wrap_angle(h_out - h_in))) < math.radians(20.0):
                continue
            corners += 1
            here, _, _ = line.point_at(s0)
            to_corner = Polyline(np.vstack([here, line.xy[self._tracker.segment + 1 : j + 1]]))
            tracker = self._tracker

            def drive_to(
                to_corner: Polyline = to_corner, tracker: PathTracker = tracker
            ) -> PathTracker:
                t = PathTracker(
                    to_corner,
                    PolarController(tracker.controller.gains, self.limits, allow_reverse=False),
                    lookahead=tracker.lookahead,
                    cruise_speed=min(tracker.cruise_speed, m.speed),
                    end_tolerance=0.03,
                )
                return t

            for f, arc in variants:
                out.append(
                    (
                        "corner",
                        lambda d=drive_to, h=h_out, f=f, arc=arc: [d(), turn(h, f, arc)],  # type: ignore[misc]
                        (sj, j),
                    )
                )
        return out

    def _back_out_candidates(self, p: NDArray[np.float64]) -> list[TurnCandidate]:
        """Turns onto the path after first driving straight back (or on) a little: the way out
        of a spot too tight to turn in (the car left beside a stand)."""
        assert self._tracker is not None
        m = self.config.maneuver
        period = self._prediction_dt()
        s0 = self._tracker.s
        h = self._line.direction(s0, s0 + 0.3)
        out: list[TurnCandidate] = []
        for d in BACK_OUT_M:
            for f in (1, -1):

                def make(d: float = d, f: int = f) -> list[Phase]:
                    move = StraightMove(
                        p, float(p[2]), d, self.limits, speed=m.speed, period=period
                    )
                    turn = KPointTurn(
                        h,
                        self.limits,
                        speed=m.speed,
                        max_arc=0.5 * m.max_arc,
                        tolerance=self.config.align_tolerance,
                        first=f,
                        period=period,
                    )
                    return [move, turn]

                out.append(("back out", make, None))
        return out

    def _choose_turn(
        self, p: NDArray[np.float64]
    ) -> tuple[Maneuver, tuple[float, int] | None] | None:
        """The quickest turn onto the path that keeps clear, and after which tracking the path
        keeps clear too (both simulated); only when none does, the turns after backing out; and
        when none of those either, all of them again with ``tight_allowance``."""
        c = self.config
        self._allowance = self._base_allowance()
        turns, outs = self._turn_candidates(), self._back_out_candidates(p)
        choice = self._quickest_turn(p, turns) or self._quickest_turn(p, outs)
        if choice is None and c.tight_allowance > c.clearance_allowance:
            self._allowance = c.tight_allowance - self._spare
            choice = self._quickest_turn(p, turns + outs)
            if choice is None:
                self._allowance = self._base_allowance()
            else:
                log.info(
                    "a tight spot: turning onto the path %.3f m into the margin", self._allowance
                )
        return choice

    def _quickest_turn(
        self,
        p: NDArray[np.float64],
        candidates: list[TurnCandidate],
    ) -> tuple[Maneuver, tuple[float, int] | None] | None:
        best: tuple[float, Maneuver, tuple[float, int] | None] | None = None
        dt = self._prediction_dt()
        for name, make, resume in candidates:
            m = Maneuver(name, make())
            end, speed, finished, traj, t = simulate(
                p,
                m.step,
                self.limits,
                dt=dt,
                horizon_s=self.config.prediction_horizon,
                last_speed=self.last_speed,
                model=self._model,
            )
            if not finished or (best is not None and t >= best[0]):
                continue
            if not keeps_clear(traj, self.clearance, self._allowance):
                continue
            if self.clearance is not None and not self._tracking_keeps_clear(end, speed, resume):
                continue
            best = (t, Maneuver(name, make()), resume)
        return None if best is None else (best[1], best[2])

    def _enter_final(self, p: NDArray[np.float64]) -> None:
        self._mode = "final"
        self._choose(p)

    def _choose(self, p: NDArray[np.float64]) -> None:
        c = self.config
        if self._heading_tol >= math.pi:  # any heading: come in straight from where the car is
            self._goal[2] = self._straight_in(p)
        choice = choose_maneuver(
            p,
            self._goal,
            self._polar,
            c.maneuver,
            position_tol=c.position_tolerance,
            heading_tol=self._heading_tol,
            last_speed=self.last_speed,
            dt=self._prediction_dt(),
            horizon_s=c.prediction_horizon,
            clearance=self.clearance,
            allowance=self._base_allowance(),
            model=self._model,
            arrive=self._arrive_factory(),
        )
        if choice.maneuver is None:
            tried = ", ".join(f"{name}: {outcome}" for name, outcome in choice.tried)
            self._finish(
                "failed",
                f"no_maneuver: no simulated manoeuvre reaches the goal ({tried})",
            )
            return
        log.debug("final approach by %s (%.1f s simulated)", choice.maneuver.name, choice.time_s)
        self._maneuver = choice.maneuver
        self._maneuver_checked()
        self._polar.reset()
        self._best_cost = math.inf

    def _straight_in(self, p: NDArray[np.float64]) -> float:
        """The heading a goal that takes any heading is approached with from ``p``: along the
        line from the car to it, forwards - or backwards when the goal is behind the car."""
        dx, dy = float(self._goal[0] - p[0]), float(self._goal[1] - p[1])
        if math.hypot(dx, dy) < 1e-6:
            return float(p[2])
        bearing = math.atan2(dy, dx)
        if abs(float(wrap_angle(bearing - p[2]))) > math.pi / 2:
            bearing += math.pi
        return float(wrap_angle(bearing))

    def _recover(self, p: NDArray[np.float64], why: str) -> None:
        self._recoveries += 1
        if self._recoveries > self.config.max_recoveries:
            self._finish(
                "failed",
                f"no_progress: {why} after {self.config.max_recoveries} recoveries "
                f"({self._distance(p):.2f} m and {self._heading_error_deg(p):.0f} deg off)",
            )
            return
        log.info("recovery %d: %s", self._recoveries, why)
        self._choose(p)

    # ------------------------------------------------------------------ path tracking
    def _arrive_factory(self) -> Callable[[], PathTracker] | None:
        """Makes trackers that drive the rest of the path to its end (None off a path)."""
        tracker = self._tracker
        if self._path is None or len(self._path) < 2 or tracker is None:
            return None
        snapshot = tracker.clone()
        tol = self.config.position_tolerance

        def make() -> PathTracker:
            return snapshot.clone(end_tolerance=tol)

        return make

    def _waypoint_index(self) -> int:
        assert self._path is not None
        if self._mode in ("final", "begin") or len(self._path) < 2 or self._tracker is None:
            return len(self._path) - 1
        return self._tracker.carrot_index()

    # ------------------------------------------------------------------ monitors
    def _check_stall(self, p: NDArray[np.float64], t: float) -> str | None:
        c = self.config
        assert self._moved_pose is not None
        moved = math.hypot(*(p[:2] - self._moved_pose[:2])) > c.stall_distance or abs(
            float(wrap_angle(p[2] - self._moved_pose[2]))
        ) > math.radians(3.0)
        if moved:
            self._moved_pose = p.copy()
            self._moved_t = t
            return None
        if self._commanded_since is None:
            return None
        since = max(self._moved_t, self._commanded_since)
        if t - since > c.stall_time:
            return (
                f"stalled: commanded {self.last_speed:+.2f} m/s for {t - since:.1f} s and the "
                f"car did not move (blocked, or the motors are not driving: check the battery)"
            )
        return None

    def _check_progress(self, p: NDArray[np.float64], t: float) -> str | None:
        if self._mode != "final":
            self._best_t = t
            return None
        cost = self._distance(p) + self.limits.min_turning_radius * self._heading_error(p)
        if cost < self._best_cost - 0.01:
            self._best_cost = cost
            self._best_t = t
            return None
        if t - self._best_t > self.config.no_progress_time:
            self._best_t = t
            self._recover(p, f"no progress for {self.config.no_progress_time:.0f} s")
        return None

    # ------------------------------------------------------------------ helpers
    def _prediction_dt(self) -> float:
        return max(self.config.prediction_period, self._period)

    def _distance(self, p: NDArray[np.float64]) -> float:
        return float(math.hypot(p[0] - self._goal[0], p[1] - self._goal[1]))

    def _heading_error(self, p: NDArray[np.float64]) -> float:
        """The heading error that counts (0 for a goal that takes any heading)."""
        if self._heading_tol >= math.pi:
            return 0.0
        return abs(float(wrap_angle(p[2] - self._goal[2])))

    def _heading_error_deg(self, p: NDArray[np.float64]) -> float:
        return math.degrees(self._heading_error(p))

    def _mode_name(self) -> str:
        if self._path is None:
            return "idle"
        if self._mode == "final" and self._maneuver is not None and self._maneuver.name != "polar":
            return "maneuver"
        return {"begin": "track"}.get(self._mode, self._mode)

    def _finish(self, state: FollowState, reason: str | None) -> None:
        if self._state == "driving" and state == "failed":
            log.warning("goal failed: %s", reason)
        self._state = state
        self._reason = reason

    def _status_stopped(self, mode: str) -> FollowStatus:
        self.last_speed = 0.0
        index = 0 if self._path is None else len(self._path) - 1
        return FollowStatus(
            DriveCommand.stop(self.last_steering), self._state, self._reason, index, mode
        )
