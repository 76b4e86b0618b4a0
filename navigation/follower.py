"""Following a planned path to a goal pose with an Ackermann car.

:class:`PathFollower` drives along the waypoints of a :class:`navigation.path.Path`: it steers for
a point ``lookahead`` metres further along the path (with the path's heading there) using the
polar law, so it passes intermediate waypoints without stopping at each; over the last
``final_approach`` metres it runs the polar law to the goal pose itself (the last waypoint with
the goal heading). If the simulated polar law (:func:`navigation.maneuver.choose_maneuver`) would
not get there - a pure rotation, a goal abeam, a heading the turning radius cannot reach - it
manoeuvres first (a k-point turn, backing away to a staging pose). The goal is reached when the
pose is within ``position_tolerance`` and ``heading_tolerance`` of it. Every other end is
``"failed"`` with a reason: ``stalled`` (commanded to move, the car did not), ``no_progress``
(recoveries used up), ``no_maneuver`` (nothing simulated reaches the goal), ``timeout``,
``bad_pose``; each of them commands a stop.

``start`` is cheap (no search; the first ``step`` decides); the server calls ``plan`` and
``start`` for each leg of a route.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from navigation.command import DriveCommand
from navigation.controller import CarLimits, PolarController, PolarGains, ramp
from navigation.maneuver import (
    FreeFn,
    KPointTurn,
    Maneuver,
    ManeuverSettings,
    choose_maneuver,
    within,
)
from navigation.path import Path
from slam.geometry import wrap_angle
from slam.motion import BicycleModel

log = logging.getLogger(__name__)

FollowState = Literal["driving", "reached", "failed"]


@dataclass(frozen=True)
class FollowerConfig:
    """Settings of :class:`PathFollower` (metres, seconds, radians, m/s)."""

    position_tolerance: float = 0.05
    heading_tolerance: float = math.radians(10.0)
    lookahead: float = 0.25
    final_approach: float = 0.6
    cruise_speed: float = 0.25
    align_threshold: float = math.radians(80.0)
    stall_time: float = 3.0
    stall_distance: float = 0.02
    no_progress_time: float = 10.0
    max_recoveries: int = 3
    time_limit: float | None = None  # None: 40 s + path length / (cruise_speed / 2)
    control_period: float = 0.1  # nominal dt for the first step and for prediction
    gains: PolarGains = field(default_factory=PolarGains)
    tracking_gains: PolarGains = field(
        default_factory=lambda: PolarGains(k_rho=1.0, k_alpha=3.0, k_beta=-1.0)
    )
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
        )
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(
                    f"follower config: {name} must be a positive number; got {value!r}"
                )
        if self.final_approach < 0 or self.max_recoveries < 0:
            raise ValueError("follower config: final_approach and max_recoveries must be >= 0")
        if self.time_limit is not None and not self.time_limit > 0:
            raise ValueError(f"follower config: time_limit must be > 0; got {self.time_limit!r}")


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

    ``is_free`` (optional) tells which (N, 2) points are free of (inflated) obstacles; the
    manoeuvres the follower simulates are checked against it, so a k-point turn next to an
    obstacle is refused in favour of one that keeps clear. It may be replaced between steps
    when the map changes.
    """

    def __init__(
        self,
        limits: CarLimits | None = None,
        config: FollowerConfig | None = None,
        *,
        is_free: FreeFn | None = None,
    ) -> None:
        self.limits = limits or CarLimits()
        self.config = config or FollowerConfig()
        self.is_free = is_free
        c = self.config
        self._model = BicycleModel(self.limits.wheelbase)
        self._polar = PolarController(c.gains, self.limits, reverse_hysteresis=c.reverse_hysteresis)
        self._tracker = PolarController(c.tracking_gains, self.limits, allow_reverse=False)
        self._path: NDArray[np.float64] | None = None
        self._goal = np.zeros(3)
        self._state: FollowState = "failed"
        self._reason: str | None = "not_started"
        self.last_speed = 0.0
        self.last_steering = 0.0

    # ------------------------------------------------------------------ set up
    def start(self, path: Path, goal_heading: float | None = None) -> None:
        """Follow ``path`` to its last waypoint, ending with ``goal_heading`` (rad; default the
        last waypoint's heading). Cheap: nothing is planned until the next :meth:`step`."""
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
        seg = np.diff(self._path, axis=0)
        self._seg_len = np.hypot(seg[:, 0], seg[:, 1])
        self._seg_dir = np.arctan2(seg[:, 1], seg[:, 0]) if len(seg) else np.zeros(0)
        self._cum = np.concatenate([[0.0], np.cumsum(self._seg_len)])
        self._goal = np.array([wp[-1, 0], wp[-1, 1], wrap_angle(heading)])
        c = self.config
        length = float(self._cum[-1])
        self._time_limit = (
            c.time_limit if c.time_limit is not None else 40.0 + length / (0.5 * c.cruise_speed)
        )
        self._state = "driving"
        self._reason = None
        self._mode = "begin"
        self._s = 0.0
        self._segment = 0
        self._maneuver: Maneuver | None = None
        self._recoveries = 0
        self._t0: float | None = None
        self._last_t: float | None = None
        self._best_cost = math.inf
        self._best_t = 0.0
        self._moved_pose: NDArray[np.float64] | None = None
        self._moved_t = 0.0
        self._commanded_since: float | None = None
        self._polar.reset()
        self._tracker.reset()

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
        self._last_t = t

        if within(p, self._goal, c.position_tolerance, c.heading_tolerance):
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
        if self._mode == "align":
            assert self._maneuver is not None
            cmd = self._maneuver.step(p, self.last_speed)
            if cmd is not None:
                return cmd
            self._mode = "track"
        if self._mode == "track":
            self._advance(p)
            if self._remaining() <= self.config.final_approach:
                self._enter_final(p)
            else:
                return self._track_command(p)
        if self._mode == "final":
            assert self._maneuver is not None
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
        assert self._path is not None
        self._advance(p)
        if len(self._path) < 2 or self._remaining() <= self.config.final_approach:
            self._enter_final(p)
            return
        direction = float(self._seg_dir[self._segment])
        if abs(float(wrap_angle(direction - p[2]))) > self.config.align_threshold:
            m = self.config.maneuver
            turn = KPointTurn(
                direction,
                self.limits,
                speed=m.speed,
                max_arc=m.max_arc,
                tolerance=math.radians(20.0),
            )
            self._maneuver = Maneuver("align", [turn])
            self._mode = "align"
        else:
            self._mode = "track"

    def _enter_final(self, p: NDArray[np.float64]) -> None:
        self._mode = "final"
        self._choose(p)

    def _choose(self, p: NDArray[np.float64]) -> None:
        c = self.config
        choice = choose_maneuver(
            p,
            self._goal,
            self._polar,
            c.maneuver,
            position_tol=c.position_tolerance,
            heading_tol=c.heading_tolerance,
            last_speed=self.last_speed,
            dt=c.control_period,
            is_free=self.is_free,
            model=self._model,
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
        self._polar.reset()
        self._best_cost = math.inf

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
    def _advance(self, p: NDArray[np.float64]) -> None:
        """Move the projection of the car on the path forward (never back)."""
        assert self._path is not None
        if len(self._path) < 2:
            return
        best_s, best_d, best_i = self._s, math.inf, self._segment
        # look at the current segment and the next few ahead
        for i in range(self._segment, min(self._segment + 4, len(self._seg_len))):
            a = self._path[i]
            u = np.array([math.cos(self._seg_dir[i]), math.sin(self._seg_dir[i])])
            along = float(np.clip((p[:2] - a) @ u, 0.0, self._seg_len[i]))
            d = float(np.hypot(*(a + along * u - p[:2])))
            s = float(self._cum[i]) + along
            if d < best_d - 1e-12 and s >= self._s - 1e-9:
                best_s, best_d, best_i = s, d, i
        self._s, self._segment = best_s, best_i

    def _remaining(self) -> float:
        assert self._path is not None
        return float(self._cum[-1]) - self._s

    def _point_at(self, s: float) -> tuple[NDArray[np.float64], float, int]:
        assert self._path is not None
        s = min(max(s, 0.0), float(self._cum[-1]))
        i = int(np.searchsorted(self._cum, s, side="right")) - 1
        i = min(max(i, 0), len(self._seg_len) - 1)
        u = np.array([math.cos(self._seg_dir[i]), math.sin(self._seg_dir[i])])
        return self._path[i] + (s - self._cum[i]) * u, float(self._seg_dir[i]), i

    def _track_command(self, p: NDArray[np.float64]) -> DriveCommand:
        c = self.config
        xy, heading, _ = self._point_at(self._s + c.lookahead)
        out = self._tracker.desired(p, np.array([xy[0], xy[1], heading]))
        steer = out.command.steering
        speed = c.cruise_speed * (1.0 - 0.5 * abs(steer) / self.limits.max_steering)
        return DriveCommand(min(speed, self.limits.max_speed), steer)

    def _waypoint_index(self) -> int:
        assert self._path is not None
        if self._mode in ("final", "begin") or len(self._path) < 2:
            return len(self._path) - 1
        _, _, i = self._point_at(self._s + self.config.lookahead)
        return i + 1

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
        cost = self._distance(p) + self.limits.min_turning_radius * math.radians(
            self._heading_error_deg(p)
        )
        if cost < self._best_cost - 0.01:
            self._best_cost = cost
            self._best_t = t
            return None
        if t - self._best_t > self.config.no_progress_time:
            self._best_t = t
            self._recover(p, f"no progress for {self.config.no_progress_time:.0f} s")
        return None

    # ------------------------------------------------------------------ helpers
    def _distance(self, p: NDArray[np.float64]) -> float:
        return float(math.hypot(p[0] - self._goal[0], p[1] - self._goal[1]))

    def _heading_error_deg(self, p: NDArray[np.float64]) -> float:
        return abs(math.degrees(float(wrap_angle(p[2] - self._goal[2]))))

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
