"""Why a goal was refused or ended, in sentences for the person at the dashboard.

The planners and the follower give short codes (:class:`navigation.path.NoPathError` ``reason``,
the follower's ``code: details`` reasons) and messages for developers. The navigator turns them
into one sentence naming the goal ("Goal 2 of 3"), what stands in the way (the landmark's stand,
the wall, an obstacle: :func:`blocker`) and what to do. :func:`wording_problems` is the check the
tests and ``benchmarks/goals_live.py`` apply to every such sentence.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from navigation.geometry2d import polygon_signed_distance
from navigation.world import PlanningWorld

# words and marks of the code, not of the dashboard (a reason code, an internal name)
DEVELOPER_WORDS = (
    "inflated",
    "polyline",
    "waypoint",
    "follower",
    "simulated",
    "recover",
    "config",
    "NoPath",
    "smooth the path",
    "roadmap",
    "no path (",
)
CODE_RE = re.compile(r"\b[a-z]+_[a-z_]+\b")  # outside_arena, no_maneuver, ...
LEAD_CODE_RE = re.compile(r"^[a-z_]+: ")  # "stalled: ...", "blocked: ...": a code first
# a sentence that says what to do starts with one of these (or has one after a colon or "or")
ADVICE_WORDS = (
    "pick",
    "try",
    "send",
    "drive",
    "move",
    "check",
    "give",
    "stop",
    "clear",
    "reset",
    "press",
    "start",
    "wait",
)
NEAR_M = 0.45  # an obstacle this close (beyond its safety distance) is the one in the way


def wording_problems(text: str) -> list[str]:
    """What makes ``text`` a sentence for developers: the internal words and reason codes in
    it, and ``"no advice"`` when no word of :data:`ADVICE_WORDS` tells the person what to do."""
    found = [w for w in DEVELOPER_WORDS if w.lower() in text.lower()]
    found += CODE_RE.findall(text) + LEAD_CODE_RE.findall(text)
    words = set(re.findall(r"[a-z]+", text.lower()))
    if not words & set(ADVICE_WORDS):
        found.append("no advice")
    return found


def goal_name(leg: int, legs: int) -> str:
    """``"Goal 2 of 3"`` (``leg`` 0-based), or ``"The goal"`` for a route of one."""
    return f"Goal {leg + 1} of {legs}" if legs > 1 else "The goal"


def other_planner(planner: str) -> str:
    return "visibility" if planner == "voronoi" else "voronoi"


@dataclass(frozen=True)
class Blocker:
    """What is nearest a point: its name, and how far (m) the point is from the edge of the
    distance the car's centre must keep from it (negative: inside it)."""

    name: str
    gap_m: float


def blocker(world: PlanningWorld, ids: Sequence[int], xy: NDArray[np.float64]) -> Blocker:
    """The landmark's stand, extra obstacle or wall nearest ``xy`` in the planning world
    (discs first in the order of ``ids``, then extra obstacles, as ``world_from_map`` builds)."""
    p = np.asarray(xy, dtype=float).reshape(1, 2)
    best = Blocker("the arena wall", float(world.wall_clearance(p)[0]))
    if world.radii.size:
        gaps = world.disc_clearances(p)[0]
        k = int(np.argmin(gaps))
        if gaps[k] < best.gap_m:
            name = f"landmark {ids[k]}'s stand" if k < len(ids) else f"obstacle {k - len(ids) + 1}"
            best = Blocker(name, float(gaps[k]))
    for j, poly in enumerate(world.polygons):
        gap = float(polygon_signed_distance(p, poly)[0])
        if gap < best.gap_m:
            best = Blocker(f"obstacle {j + 1}", gap)
    return best


def refusal(
    code: str,
    goal: str,
    planner: str,
    world: PlanningWorld,
    ids: Sequence[int],
    at: NDArray[np.float64],
) -> str:
    """The sentence for a plan refused with NoPathError ``code``; ``at`` the goal's point (the
    car's for ``start_in_obstacle``)."""
    b = blocker(world, ids, at)
    xmin, ymin, xmax, ymax = world.bounds
    if code == "outside_arena":
        return (
            f"{goal} at ({at[0]:.2f}, {at[1]:.2f}) m is outside the area the car can reach "
            f"(x {xmin:.2f} to {xmax:.2f} m, "
            f"y {ymin:.2f} to {ymax:.2f} m: the arena less half the car's width). "
            "Pick a goal inside it."
        )
    if code == "goal_in_obstacle":
        return (
            f"{goal} is too close to {b.name} (by {-b.gap_m:.2f} m): the car would touch it. "
            f"Pick a goal at least {-b.gap_m + 0.05:.2f} m further from it."
        )
    if code == "start_in_obstacle":
        return (
            f"The car is too close to {b.name} to set off for {goal.lower()}. "
            "Move the car clear of it (drive it back a little), then send the goal again."
        )
    if code == "enters_obstacle":
        return (
            f"{goal} refused: the {planner} planner's way there passes too close to "
            f"{b.name}. Try the {other_planner(planner)} planner, or pick a "
            "goal further from the landmarks."
        )
    return (
        f"{goal} cannot be reached from here: the stands close every way to it. Pick a goal "
        f"in open space, or try the {other_planner(planner)} planner."
    )


@dataclass(frozen=True)
class Ending:
    """Where a goal ended: the goal's name, the planner, how far off (m, rad), and what is
    nearest the car."""

    goal: str
    planner: str
    distance_m: float
    heading_err: float | None
    near: Blocker


def ended(code: str, e: Ending, tries: int) -> str:
    """The sentence for a goal that ended unreached with the follower's failure ``code`` after
    ``tries`` new paths."""
    off = f"{e.distance_m:.2f} m" + (
        "" if e.heading_err is None else f" and {math.degrees(e.heading_err):.0f} deg"
    )
    obstacle = e.near.name if e.near.gap_m < NEAR_M else None
    again = f" (after {tries} new paths)" if tries else ""
    if code == "stalled":
        return (
            f"{e.goal} not reached: the car was told to drive but did not move{again}. It may "
            "be stuck, or its motors have no power: check the car and the battery, then send the "
            "goal again."
        )
    if code == "timeout":
        return (
            f"{e.goal} not reached in time ({off} off){again}. Send it again, or pick a goal in "
            "more open space."
        )
    if code in ("no_maneuver", "no_progress") and obstacle is not None:
        return (
            f"{e.goal} not reached: the car cannot turn into the goal's position and heading "
            f"there without coming too close to {obstacle} ({off} off){again}. Give the goal "
            "without a heading, or pick one further from it."
        )
    if code in ("no_maneuver", "no_progress"):
        return (
            f"{e.goal} not reached: the car could not settle on the goal's position and heading "
            f"({off} off){again}. Send it again, or give it without a heading."
        )
    if code == "bad_pose":
        return (
            f"{e.goal} abandoned: the car's position estimate is not valid. Reset the map, "
            "then send the goal again."
        )
    if obstacle is None:
        return (
            f"{e.goal} not reached: the way is blocked{again}. Pick a goal in more open space, "
            f"or try the {other_planner(e.planner)} planner."
        )
    return (
        f"{e.goal} not reached: the way is blocked by {obstacle}{again}. Pick a goal further "
        f"from it, or try the {other_planner(e.planner)} planner."
    )


def circle_ended(what: str) -> str:
    """The sentence for a circle the guard ended: ``what`` stood in the way of every circle."""
    return (
        f"The circle ended: {what} is in the way, and no circle from here keeps clear of it. "
        "Send a goal in open space (near the middle of the arena), then start the circle again."
    )
