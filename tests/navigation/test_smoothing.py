"""Shortcut smoothing and turning-radius rounding."""

from __future__ import annotations

import math

import numpy as np
import pytest

from navigation.path import Path
from navigation.planner import make_path, plan
from navigation.smoothing import shortcut, smooth_path
from navigation.world import Disc, PlanningWorld


def dense_disc_clearance(world: PlanningWorld, xy: np.ndarray, step: float = 0.002) -> float:
    pts = [xy[:1]]
    for a, b in zip(xy[:-1], xy[1:], strict=True):
        n = max(1, math.ceil(float(np.linalg.norm(b - a)) / step))
        pts.append(a + (np.arange(1, n + 1)[:, None] / n) * (b - a))
    p = np.vstack(pts)
    xmin, ymin, xmax, ymax = world.bounds
    c = np.minimum.reduce([p[:, 0] - xmin, xmax - p[:, 0], p[:, 1] - ymin, ymax - p[:, 1]])
    for d in world.discs:
        c = np.minimum(c, np.linalg.norm(p - d.center, axis=1) - d.radius)
    return float(c.min())


def turning_radii(xy: np.ndarray) -> np.ndarray:
    """Circumradius of every three consecutive points (inf on straight stretches)."""
    a, b, c = xy[:-2], xy[1:-1], xy[2:]
    ab = np.linalg.norm(b - a, axis=1)
    bc = np.linalg.norm(c - b, axis=1)
    ca = np.linalg.norm(a - c, axis=1)
    area2 = np.abs((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
    with np.errstate(divide="ignore"):
        return np.where(area2 > 1e-12, ab * bc * ca / (2 * area2), np.inf)


def cluttered(seed: int) -> PlanningWorld:
    rng = np.random.default_rng(seed)
    c = rng.uniform(0.5, 5.5, (25, 2))
    return PlanningWorld(
        (0.0, 0.0, 6.0, 6.0),
        [Disc(x, r) for x, r in zip(c, rng.uniform(0.15, 0.3, 25), strict=True)],
    )


@pytest.mark.parametrize("seed", range(4))
def test_shortcut_voronoi_path_is_shorter_and_free(seed: int) -> None:
    world = cluttered(seed)
    vor = plan(world, (0.3, 0.3), (5.7, 5.7), "voronoi")
    res = smooth_path(vor, world)
    p = res.path
    assert np.allclose(p.xy[0], vor.xy[0]) and np.allclose(p.xy[-1], vor.xy[-1])
    assert p.length_m <= vor.length_m + 1e-12
    assert len(p.xy) < len(vor.xy) and res.shortcuts > 0
    assert dense_disc_clearance(world, p.xy) >= -1e-9
    assert res.turning_ok  # no radius asked for


@pytest.mark.parametrize("seed", range(3))
def test_shortcut_keeps_the_clearance_floor(seed: int) -> None:
    world = cluttered(seed)
    vor = plan(world, (0.3, 0.3), (5.7, 5.7), "voronoi")
    floor = 0.08
    xy, _ = shortcut(world, vor.xy, min_clearance=floor)
    want = min(floor, vor.clearance_m)
    assert dense_disc_clearance(world, xy) >= want - 1e-9
    assert make_path(world, xy, "x").length_m <= vor.length_m + 1e-12
    assert np.array_equal(xy[[0, -1]], vor.xy[[0, -1]])


def test_right_angle_corner_is_rounded_to_the_radius() -> None:
    world = PlanningWorld((0.0, 0.0, 5.0, 5.0))
    xy = np.array([[0.5, 0.5], [4.0, 0.5], [4.0, 4.5]])
    path = make_path(world, xy, "test", goal_heading=math.pi / 2)
    res = smooth_path(path, world, min_turn_radius=0.6, arc_step=0.02, shortcuts=False)
    assert res.turning_ok and not res.tight_corners
    radii = turning_radii(res.path.xy)
    assert np.all(radii >= 0.6 - 1e-6)
    # The arc is tangent to both legs and shortens the path by 2R - R pi / 2.
    assert res.path.length_m == pytest.approx(3.5 + 4.0 - (2 - math.pi / 2) * 0.6, abs=2e-3)
    assert res.path.waypoints[-1, 2] == pytest.approx(math.pi / 2)


def test_zigzag_too_tight_is_reported() -> None:
    world = PlanningWorld((0.0, 0.0, 5.0, 5.0))
    xy = np.array([[0.5, 0.5], [1.0, 0.5], [1.0, 0.8], [1.5, 0.8], [4.0, 3.0]])
    path = Path(np.column_stack([xy, np.zeros(len(xy))]), 0.0, 0.0, "test")
    res = smooth_path(path, world, min_turn_radius=0.5, shortcuts=False)
    assert not res.turning_ok
    assert "turning radius" in res.message
    assert any("too short" in why for *_, why in res.tight_corners)


def test_reversal_is_reported() -> None:
    world = PlanningWorld((0.0, 0.0, 5.0, 5.0))
    xy = np.array([[1.0, 1.0], [3.0, 1.0], [2.0, 1.0]])
    path = Path(np.column_stack([xy, np.zeros(3)]), 3.0, 0.0, "test")
    res = smooth_path(path, world, min_turn_radius=0.3, shortcuts=False)
    assert not res.turning_ok
    assert res.tight_corners[0][2] == "reversal"


def test_arc_into_obstacle_is_refused() -> None:
    """A path hugging a box around its corner cannot have that corner cut inward."""
    box = np.array([[1.0, 1.0], [3.0, 1.0], [3.0, 3.0], [1.0, 3.0]])
    world = PlanningWorld((0.0, 0.0, 5.0, 5.0), (), [box])
    xy = np.array([[0.5, 3.0], [3.0, 3.0], [3.0, 0.5]])
    path = make_path(world, xy, "test")
    res = smooth_path(path, world, min_turn_radius=0.3, shortcuts=False)
    assert not res.turning_ok
    assert res.tight_corners == ((3.0, 3.0, "the rounding arc would hit an obstacle"),)
    assert np.array_equal(res.path.xy, xy)
    # With room around the corner the same radius is fine.
    free = PlanningWorld((0.0, 0.0, 5.0, 5.0), (), [box - 0.5])
    ok = smooth_path(make_path(free, xy, "test"), free, min_turn_radius=0.3, shortcuts=False)
    assert ok.turning_ok
    assert np.all(turning_radii(ok.path.xy) >= 0.3 - 1e-6)


def test_bad_radius() -> None:
    world = PlanningWorld((0.0, 0.0, 5.0, 5.0))
    path = make_path(world, np.array([[1.0, 1.0], [2.0, 2.0]]), "x")
    with pytest.raises(ValueError, match="min_turn_radius"):
        smooth_path(path, world, min_turn_radius=-1.0)
