"""What the car is doing: idle, driving a circle, following a route of goals or driven by hand
(manual: the command comes from :mod:`server.manual`) - and the collision guard under all of
them (:meth:`Navigator.guard`, :mod:`navigation.guard`).

A circle is picked when it starts, from the car's pose and the map, so that its whole lap keeps
clear (or it is refused with the reason); when the guard has to act on it later (a landmark mapped
since), a new circle is picked from where the car is, and the circle ends when none keeps clear.

A route is planned whole when it is set (so a bad goal is refused at once, with the reason); each
leg is planned again from the car's pose when it starts, and the path is checked against the
latest map every step and replanned when a landmark (or its grown uncertainty) blocks it. A turn
onto the path the guard stops is first chosen again by the follower, keeping the guard's spare
(:meth:`navigation.follower.PathFollower.refuse`). When the way turns out blocked while driving
- the guard stops the car :data:`GUARD_STOPS_TO_REPLAN` steps in a row, or the follower gives up
on a turn, a stall or the final manoeuvre (:data:`RETRY_CODES`) - the leg gets a new path from
the current estimate, at most :data:`MAX_REPLANS` times (the route's planner and the other one
in turn), and then ends. Every refusal and every end says, for the person at the dashboard, what
happened and what to do (:mod:`server.goal_reasons`).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from navigation.command import DriveCommand
from navigation.follower import FollowerConfig, PathFollower, failure_code
from navigation.guard import (
    CarBody,
    GuardAction,
    GuardConfig,
    GuardScene,
    GuardVerdict,
    body_centres,
    guard_command,
    label,
    make_scene,
    pick_circle,
    scene_clearance,
)
from navigation.path import NoPathError, Path
from navigation.planner import make_path, plan
from navigation.world import ObstacleConfig, PlanningWorld, world_from_map
from server.goal_reasons import (
    Blocker,
    Ending,
    blocker,
    circle_ended,
    ended,
    goal_name,
    other_planner,
    refusal,
)
from server.state import GoalPose, Mode, RouteProgress
from slam.geometry import wrap_angle

log = logging.getLogger(__name__)

STOP = DriveCommand(0.0, 0.0)
MAX_REPLANS = 3  # new paths one goal may take when its way is blocked, before it ends
GUARD_STOPS_TO_REPLAN = 2  # steps in a row the guard stops a goal's command: a new path
# a turn onto the path the guard stopped is chosen again this much clearer (m), besides the pose's
# uncertainty: the guard holds a command longer than a step and brakes after it
GUARD_LOOK_AHEAD_SPARE_M = 0.03
# the follower's failures a new path from where the car is may cure
RETRY_CODES = frozenset({"blocked", "stalled", "no_maneuver", "no_progress"})
# where the follower stops: the dashboard promises the goal within 0.05 m and 10 deg of the
# car's true pose, and the estimate itself is a few centimetres and degrees off
ARRIVAL_TOLERANCE_M = 0.03
ARRIVAL_TOLERANCE_RAD = math.radians(6.0)


def follower_config(period_s: float, cruise_speed: float, margin: float) -> FollowerConfig:
    """The service's path follower settings for the loop's period, the cruise speed and the
    planner's ``margin`` (m; a turn out of a tight spot may use most of it, never all)."""
    return FollowerConfig(
        position_tolerance=ARRIVAL_TOLERANCE_M,
        heading_tolerance=ARRIVAL_TOLERANCE_RAD,
        control_period=period_s,
        cruise_speed=cruise_speed,
        tight_allowance=min(FollowerConfig.tight_allowance, 0.8 * margin),
    )


@dataclass(frozen=True)
class MapView:
    """The part of the map the planner needs: landmark centres and covariances."""

    centers: NDArray[np.float64]
    covs: NDArray[np.float64]
    ids: tuple[int, ...] = ()  # the landmarks' ids, for the guard's reasons
    # (N, 2, 2) each landmark's covariance relative to the car (guard.relative_covariances);
    # None: the marginals plus the car's, as if uncorrelated
    relative_covs: NDArray[np.float64] | None = None


def escape_point(world: PlanningWorld, xy: NDArray[np.float64], step: float = 0.02):
    """The nearest free point straight out of the grown discs that contain ``xy``, or None.

    A map update (a landmark's ellipse growing, a new landmark) can leave the car inside an
    obstacle's safety margin; backing straight out of it is the driver's way out.
    """
    p = np.asarray(xy, dtype=float)[:2].copy()
    for _ in range(len(world.discs) + 1):
        inside = [d for d in world.discs if np.hypot(*(p - d.center)) < d.radius]
        if not inside:
            return p if world.point_clearance(p)[0] >= 0.0 else None
        d = inside[0]
        away = p - d.center
        n = float(np.hypot(*away))
        if n < 1e-9:
            return None
        p = d.center + away / n * (d.radius + step)
    return None


def plan_from(
    world: PlanningWorld,
    start: NDArray[np.float64],
    goal: NDArray[np.float64],
    planner: str,
    heading: float | None,
) -> Path:
    """:func:`navigation.planner.plan`, but a start inside a grown obstacle first backs out."""
    try:
        return plan(world, start, goal, planner=planner, goal_heading=heading)
    except NoPathError as exc:
        if exc.reason != "start_in_obstacle":
            raise
        out = escape_point(world, start)
        if out is None:
            raise
        rest = plan(world, out, goal, planner=planner, goal_heading=heading)
        xy = np.vstack([np.asarray(start, dtype=float)[:2], rest.xy])
        # the back-out starts inside the margin by construction: the clearance is the path's
        # from where it is clear (the guard lets the car move out, never deeper)
        return replace(make_path(world, xy, rest.planner, heading), clearance_m=rest.clearance_m)


class Navigator:
    """Turns the mode and route into a drive command each step, and guards every command.

    ``circle`` is the configured circle (the one preferred when it keeps clear); ``body`` the
    car's body for the guard (default: a disc of ``obstacles.car_radius`` on the rear axle, the
    planner's own model of the car), ``guard_config`` the guard's horizon and margins.
    """

    def __init__(
        self,
        bounds: tuple[float, float, float, float],
        obstacles: ObstacleConfig,
        follower: PathFollower,
        circle: DriveCommand,
        polygons: Sequence[NDArray[np.float64]] = (),
        default_planner: str = "voronoi",
        body: CarBody | None = None,
        guard_config: GuardConfig | None = None,
    ) -> None:
        self.bounds = bounds
        self.obstacles = obstacles
        self.polygons = list(polygons)
        self.follower = follower
        self.circle = circle
        self.circle_command = circle  # the circle being driven (picked when it starts)
        self.default_planner = default_planner
        lim = follower.limits
        self.body = body or CarBody(obstacles.car_radius, 0.0, lim.wheelbase, lim.max_steering)
        self.guard_config = guard_config or GuardConfig()
        self.mode: Mode = "idle"
        self.route: RouteProgress | None = None
        self.path: Path | None = None
        self.note: str | None = None  # what the route is doing, when more than driving on
        self.circle_end: str | None = None  # why the guard ended the last circle
        self._waypoint = 0
        self._replans = 0  # new paths the current goal took
        self._guard_stops = 0  # steps in a row the guard stopped the goal's command
        self._replan_due: str | None = None  # the guard's reason, when a new path is due
        self._blocked_by: str | None = None  # what the guard last stopped the goal's car for
        self._phase = ""  # what the follower did at the last step (logged when it changes)

    # -- planning -----------------------------------------------------------------------------
    def world(self, m: MapView) -> PlanningWorld:
        return world_from_map(m.centers, m.covs, self.obstacles, self.bounds, self.polygons)

    def scene(self, m: MapView, pose_cov: NDArray[np.float64] | None) -> GuardScene:
        """What the guard keeps the car's body clear of: the stands, obstacles and walls."""
        rel = m.relative_covs
        if rel is None:
            car = np.zeros((2, 2)) if pose_cov is None else np.asarray(pose_cov)[:2, :2]
            rel = np.asarray(m.covs, dtype=float) + car[None]
        return make_scene(
            self.body,
            self.bounds,
            self.obstacles.stand_radius,
            m.centers,
            rel,
            m.ids,
            pose_cov,
            self.polygons,
            self.guard_config.k_sigma,
        )

    @property
    def goal_area(self) -> tuple[float, float, float, float]:
        """Where a goal may lie (xmin, ymin, xmax, ymax): the arena less the car's radius at each
        wall - the planner's own bounds (:func:`navigation.world.world_from_map`); what
        :meth:`check_goal` enforces and ``/api/config`` serves to the dashboard's form."""
        empty = MapView(np.zeros((0, 2)), np.zeros((0, 2, 2)))
        xmin, ymin, xmax, ymax = (float(b) for b in self.world(empty).bounds)
        return xmin, ymin, xmax, ymax

    def check_goal(self, goal: GoalPose) -> None:
        """Refuse a goal outside :attr:`goal_area` (before planning); the sentence the user
        reads is :func:`server.goal_reasons.refusal`'s for the code ``outside_arena``."""
        xmin, ymin, xmax, ymax = self.goal_area
        if not (xmin <= goal.x <= xmax and ymin <= goal.y <= ymax):
            raise NoPathError("outside_arena", f"goal ({goal.x:.2f}, {goal.y:.2f}) m")

    def plan_route(
        self, pose: NDArray[np.float64], goals: Sequence[GoalPose], planner: str, m: MapView
    ) -> list[Path]:
        """Plan every leg of a route from ``pose``; raises NoPathError naming the leg."""
        world = self.world(m)
        legs: list[Path] = []
        start = np.asarray(pose, dtype=float)
        for i, g in enumerate(goals):
            goal_xy = np.array([g.x, g.y])
            try:
                self.check_goal(g)
                p = plan_from(world, start, goal_xy, planner, g.heading)
            except NoPathError as exc:
                at = start[:2] if exc.reason == "start_in_obstacle" else goal_xy
                why = refusal(exc.reason, goal_name(i, len(goals)), planner, world, m.ids, at)
                log.info("goal %d refused (%s): %s", i + 1, exc.reason, exc)
                raise NoPathError(exc.reason, why) from exc
            legs.append(p)
            heading = g.heading if g.heading is not None else float(p.waypoints[-1, 2])
            start = np.array([g.x, g.y, heading])
        return legs

    # -- modes ----------------------------------------------------------------------------------
    def set_idle(self, reason: str | None = None) -> None:
        if self.route is not None and self.route.state == "driving":
            self.route = replace(self.route, state="cancelled", reason=reason)
        self.mode = "idle"
        self.path = None
        self.note = None

    def start_circle(
        self, pose: NDArray[np.float64], pose_cov: NDArray[np.float64] | None, m: MapView
    ) -> DriveCommand:
        """Pick the circle from ``pose`` and drive it; NoPathError (mode unchanged) when no
        circle keeps clear of the map."""
        chosen = pick_circle(
            pose, self.circle, self.scene(m, pose_cov), self.body, self.obstacles.margin
        )
        self.set_idle()
        self.mode = "circle"
        self.circle_command = chosen
        return chosen

    def start_manual(self) -> None:
        """Manual drive (:mod:`server.manual`): a route being driven is cancelled."""
        if self.mode != "manual":
            self.set_idle("manual drive took over")
            self.mode = "manual"

    def start_route(self, goals: Sequence[GoalPose], planner: str, first_leg: Path) -> None:
        self.route = RouteProgress(tuple(goals), 0, planner, "driving")
        self.mode = "goal"
        self._replans = 0
        self._blocked_by = None
        self._begin_leg(first_leg)

    def route_message(self) -> str | None:
        """The route's line for the dashboard: where it drives to, or how it ended."""
        r = self.route
        if r is None:
            return None
        n = len(r.goals)
        if r.state == "driving":
            to = f"goal {r.leg + 1} of {n}" if n > 1 else "the goal"
            return f"Driving to {to}" + (f" ({self.note})" if self.note else "")
        if r.state == "reached":
            return "Goal reached." if n == 1 else f"All {n} goals reached."
        return r.reason

    def _remaining_clear(self, world: PlanningWorld, pose: NDArray[np.float64]) -> bool:
        """Is the path still ahead - from the car through the waypoint it drives to - clear?

        When the car itself is inside a grown margin (the map changed under it), only the
        waypoints ahead are checked: it is driving out of it.
        """
        assert self.path is not None
        ahead = self.path.waypoints[max(1, self._waypoint) :, :2]
        car = np.asarray(pose, dtype=float)[None, :2]
        if world.point_clearance(car)[0] >= 0.0:
            ahead = np.vstack([car, ahead])
        return world.path_clearance(ahead) >= 0.0

    def _begin_leg(self, path: Path) -> None:
        assert self.route is not None
        self.path = path
        self._waypoint = 0
        self._guard_stops = 0
        self._replan_due = None
        g = self.route.goals[self.route.leg]
        self.follower.start(path, g.heading, any_heading=g.heading is None)
        self._phase = ""

    def _replan_leg(self, pose: NDArray[np.float64], m: MapView) -> None:
        assert self.route is not None
        g = self.route.goals[self.route.leg]
        p = plan_from(self.world(m), pose, np.array([g.x, g.y]), self.route.planner, g.heading)
        self._begin_leg(p)

    def _fail(self, reason: str) -> None:
        assert self.route is not None
        log.warning("route failed: %s", reason)
        self.route = replace(self.route, state="failed", reason=reason)
        self.mode = "idle"
        self.path = None
        self.note = None

    def _ending(
        self, code: str, pose: NDArray[np.float64], world: PlanningWorld, m: MapView
    ) -> str:
        """The sentence for the current goal ending unreached with the follower's ``code``."""
        assert self.route is not None
        r = self.route
        g = r.goals[r.leg]
        err = None
        if g.heading is not None:
            err = abs(wrap_angle(float(pose[2]) - g.heading))
        near = blocker(world, m.ids, np.asarray(pose, dtype=float)[:2])
        if code == "blocked" and self._blocked_by is not None:  # the guard named it
            near = Blocker(self._blocked_by, 0.0)
        e = Ending(
            goal_name(r.leg, len(r.goals)),
            r.planner,
            float(math.hypot(g.x - pose[0], g.y - pose[1])),
            err,
            near,
        )
        return ended(code, e, self._replans)

    def _try_replan(
        self, pose: NDArray[np.float64], m: MapView, world: PlanningWorld, code: str, why: str
    ) -> bool:
        """A new path for the current goal from ``pose`` (the route's planner and the other in
        turn); when the tries are used up or neither plans, the route ends (False)."""
        assert self.route is not None
        r = self.route
        if self._replans >= MAX_REPLANS:
            self._fail(self._ending(code, pose, world, m))
            return False
        self._replans += 1
        other = other_planner(r.planner)
        order = (r.planner, other) if self._replans % 2 == 1 else (other, r.planner)
        g = r.goals[r.leg]
        for planner in order:
            try:
                p = plan_from(world, pose, np.array([g.x, g.y]), planner, g.heading)
            except NoPathError as exc:
                log.info("new path by %s refused: %s", planner, exc)
                continue
            log.info("goal %d: new path %d by %s (%s)", r.leg + 1, self._replans, planner, why)
            self._begin_leg(p)
            self.note = f"new path {self._replans} of {MAX_REPLANS}: the way was blocked"
            return True
        self._fail(self._ending(code, pose, world, m))
        return False

    # -- the step -----------------------------------------------------------------------------
    def step(self, pose: NDArray[np.float64], t: float, m: MapView) -> DriveCommand:
        """The command for this step (and the mode/route bookkeeping)."""
        if self.mode == "circle":
            return self.circle_command
        if self.mode != "goal" or self.route is None or self.path is None:
            return STOP
        world = self.world(m)
        self.follower.clearance = world.point_clearance
        if self._replan_due is not None:  # the guard keeps stopping the car: a new path
            why, self._replan_due = self._replan_due, None
            if not self._try_replan(pose, m, world, "blocked", why):
                return STOP
        elif not self._remaining_clear(world, pose):
            try:
                self._replan_leg(pose, m)
                log.info("path blocked by the updated map: replanned leg %d", self.route.leg + 1)
            except NoPathError as exc:
                log.info("no new path round the updated map: %s", exc)
                self._fail_plan(exc, pose, world, m)
                return STOP
        status = self.follower.step(pose, t)
        if status.state == "failed":
            code = failure_code(status.reason)
            log.info("goal %d: %s", self.route.leg + 1, status.reason)
            if code not in RETRY_CODES:
                self._fail(self._ending(code, pose, world, m))
                return STOP
            if not self._try_replan(pose, m, world, code, status.reason or code):
                return STOP
            status = self.follower.step(pose, t)
            if status.state == "failed":  # the new path fails at once: another next step
                return STOP
        self._waypoint = status.waypoint_index
        self._log_phase()
        assert self.path is not None
        remaining = float(math.hypot(*(self.path.waypoints[-1, :2] - pose[:2])))
        self.route = replace(self.route, distance_remaining_m=remaining)
        if status.state == "reached":
            return self._next_leg(pose, t, m, world)
        return status.command

    def _log_phase(self) -> None:
        """Log each change of what the follower does (where a goal's time goes)."""
        phase = self.follower.phase
        if phase != self._phase and self.route is not None:
            log.info("goal %d: %s", self.route.leg + 1, phase)
            self._phase = phase

    def _next_leg(
        self, pose: NDArray[np.float64], t: float, m: MapView, world: PlanningWorld
    ) -> DriveCommand:
        """The current goal is reached: the route ends, or the next leg starts from here."""
        assert self.route is not None
        self.note = None
        if self.route.leg + 1 >= len(self.route.goals):
            self.route = replace(self.route, state="reached", distance_remaining_m=0.0)
            self.mode = "idle"
            self.path = None
            return STOP
        self.route = replace(self.route, leg=self.route.leg + 1)
        self._replans = 0
        self._blocked_by = None
        try:
            self._replan_leg(pose, m)
        except NoPathError as exc:
            self._fail_plan(exc, pose, world, m)
            return STOP
        return self.follower.step(pose, t).command

    def _fail_plan(
        self, exc: NoPathError, pose: NDArray[np.float64], world: PlanningWorld, m: MapView
    ) -> None:
        """End the route because the current goal cannot be planned from ``pose`` any more."""
        assert self.route is not None
        r = self.route
        g = r.goals[r.leg]
        at = pose[:2] if exc.reason == "start_in_obstacle" else np.array([g.x, g.y])
        name = goal_name(r.leg, len(r.goals))
        self._fail(refusal(exc.reason, name, r.planner, world, m.ids, at))

    # -- the guard ----------------------------------------------------------------------------
    def guard(
        self,
        pose: NDArray[np.float64],
        pose_cov: NDArray[np.float64] | None,
        m: MapView,
        command: DriveCommand,
    ) -> GuardVerdict:
        """The guard's verdict on this step's command (see :mod:`navigation.guard`). A circle
        the guard must act on is picked again from here; when none keeps clear and the guard
        stops the car, the circle ends (idle)."""
        scene = self.scene(m, pose_cov)
        verdict = guard_command(pose, command, scene, self.body, self.guard_config)
        if self.mode == "goal":
            self._guarded_goal(pose, command, verdict, self._spare(pose_cov), scene)
        if self.mode != "circle" or verdict.action is GuardAction.CLEAR:
            return verdict
        try:
            again = pick_circle(pose, self.circle, scene, self.body, self.obstacles.margin)
        except NoPathError:
            again = None
        if again is not None:
            retry = guard_command(pose, again, scene, self.body, self.guard_config)
            if retry.action is GuardAction.CLEAR:
                log.info("circle: picked a new circle (steering %.3f rad)", again.steering)
                self.circle_command = again
                why = f"a new circle, clear of the map ({verdict.reason})"
                return replace(retry, action=GuardAction.BENT, reason=why)
        if verdict.action is GuardAction.STOPPED:
            log.warning("circle ended by the guard: %s", verdict.reason)
            self.set_idle()
            self.circle_end = circle_ended(self._nearest(pose, scene))
        return verdict

    def _nearest(self, pose: NDArray[np.float64], scene: GuardScene) -> str:
        """What is nearest the car's body in the guard's scene (the stand, wall or obstacle)."""
        body = body_centres(np.asarray(pose, dtype=float)[None, :3], self.body.offset)
        return label(scene, int(scene_clearance(scene, body)[1][0]))

    def _spare(self, pose_cov: NDArray[np.float64] | None) -> float:
        """The clearance (m) a turn onto the path the guard stopped is chosen again with: the
        guard's growth of the body by the pose's uncertainty, and its longer look ahead."""
        sigma = 0.0
        if pose_cov is not None:
            sigma = math.sqrt(max(float(np.linalg.eigvalsh(np.asarray(pose_cov)[:2, :2])[-1]), 0))
        return self.guard_config.k_sigma * sigma + GUARD_LOOK_AHEAD_SPARE_M

    def _guarded_goal(
        self,
        pose: NDArray[np.float64],
        command: DriveCommand,
        verdict: GuardVerdict,
        spare: float,
        scene: GuardScene,
    ) -> None:
        """The follower learns the speed the guard let through (its ramps and simulations start
        from it). A stop makes the follower choose its turn onto the path again keeping
        ``spare`` m more clear (the guard's model of the body is stricter than the planner's
        disc); a stop held :data:`GUARD_STOPS_TO_REPLAN` steps asks for a new path."""
        if verdict.command.speed != command.speed:
            self.follower.last_speed = verdict.command.speed
        if verdict.action is not GuardAction.STOPPED:
            self._guard_stops = 0
            return
        self._blocked_by = self._nearest(pose, scene)
        self._guard_stops += 1
        if self._guard_stops == 1 and self.follower.refuse(pose, spare):
            log.info(
                "the guard stopped the car: %s (chosen again, %.3f m spare)",
                self.follower.phase,
                spare,
            )
        if self._guard_stops >= GUARD_STOPS_TO_REPLAN:
            self._guard_stops = 0
            self._replan_due = verdict.reason or "the guard stopped the car"
