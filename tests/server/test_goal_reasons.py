"""The sentences for the dashboard: the developer's wording is caught, every refusal and end is
written for the person and names what is in the way."""

from __future__ import annotations

import math

import numpy as np
import pytest

from navigation.world import Disc, PlanningWorld
from server.goal_reasons import Blocker, Ending, blocker, ended, refusal, wording_problems

WORLD = PlanningWorld(
    (-1.78, -1.28, 1.78, 1.28),
    [Disc(np.array([1.393, -0.746]), 0.45), Disc(np.array([-0.295, 1.28]), 0.45)],
)
IDS = (8, 3)

# what the issue saw the service say (and the planners' own words)
DEVELOPER_SENTENCES = [
    "blocked: the turn onto the path would now enter an obstacle at (0.41, 0.22) and no turn "
    "there keeps clear of the obstacles (replan, or smooth the path for the turning radius)",
    "no path (goal_in_obstacle): goal (0.000, 0.750) lies 0.005 m inside an inflated obstacle",
    "stalled: commanded +0.15 m/s for 3.1 s and the car did not move (blocked, or the motors "
    "are not driving: check the battery)",
    "the goal cannot be reached on the Voronoi roadmap: the inflated obstacles close every way "
    "to it (move the goal, or reduce the margins in the obstacle config)",
    "driving to goal 1 of 3",
]


@pytest.mark.parametrize("text", DEVELOPER_SENTENCES)
def test_the_developers_wording_is_caught(text: str) -> None:
    assert wording_problems(text), text


@pytest.mark.parametrize(
    ("code", "at", "names"),
    [
        ("goal_in_obstacle", (1.2, -0.5), "landmark 8's stand"),
        ("start_in_obstacle", (-0.3, 0.95), "landmark 3's stand"),
        ("enters_obstacle", (1.0, -0.3), "landmark 8's stand"),
        ("outside_arena", (1.9, 0.0), "x -1.78 to 1.78 m"),
        ("unreachable", (0.0, 0.0), "voronoi planner"),
    ],
)
def test_every_refusal_is_a_sentence_for_the_dashboard(
    code: str, at: tuple[float, float], names: str
) -> None:
    text = refusal(code, "Goal 2 of 3", "visibility", WORLD, IDS, np.array(at))
    assert wording_problems(text) == [], text
    assert names in text and ("Goal 2 of 3" in text or "goal 2 of 3" in text), text


def test_a_goal_too_close_says_by_how_much_and_how_far_to_move_it() -> None:
    at = np.array([1.393 - 0.43, -0.746])  # 0.02 m inside landmark 8's disc
    b = blocker(WORLD, IDS, at)
    assert b.name == "landmark 8's stand" and math.isclose(b.gap_m, -0.02, abs_tol=1e-9)
    text = refusal("goal_in_obstacle", "The goal", "voronoi", WORLD, IDS, at)
    assert "(by 0.02 m)" in text and "at least 0.07 m further" in text, text


@pytest.mark.parametrize("code", ["blocked", "stalled", "timeout", "no_maneuver", "no_progress"])
@pytest.mark.parametrize(
    "near", [Blocker("landmark 8's stand", 0.1), Blocker("the arena wall", 2.0)]
)
def test_every_end_is_a_sentence_for_the_dashboard(code: str, near: Blocker) -> None:
    e = Ending("Goal 2 of 3", "voronoi", 0.31, math.radians(40.0), near)
    text = ended(code, e, tries=3)
    assert wording_problems(text) == [], text
    assert text.startswith("Goal 2 of 3 not reached"), text
    if code in ("blocked", "no_maneuver") and near.gap_m < 0.45:
        assert "landmark 8's stand" in text  # what is in the way, by name
    if code == "blocked":
        assert "after 3 new paths" in text and "visibility planner" in text
