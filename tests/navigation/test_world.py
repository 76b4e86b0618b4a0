"""The planning world: inflation from the map, clearance queries against dense sampling."""

from __future__ import annotations

import math

import numpy as np
import pytest

from navigation.geometry2d import (
    points_in_polygon,
    polygon_area,
    regular_polygon,
    segments_cross,
)
from navigation.path import Path
from navigation.world import (
    Disc,
    ObstacleConfig,
    PlanningWorld,
    inflate_polygon,
    major_semi_axes,
    path_is_clear,
    world_from_map,
    world_from_snapshot,
)
from slam.geometry import rot2


def test_world_from_map_radii_follow_uncertainty() -> None:
    cfg = ObstacleConfig(stand_radius=0.1, car_radius=0.15, margin=0.02, k_sigma=2.0)
    R = rot2(0.7)
    cov_a = R @ np.diag([0.04**2, 0.01**2]) @ R.T  # major semi-axis 0.04 m, rotated
    cov_b = np.zeros((2, 2))
    world = world_from_map(
        np.array([[1.0, 1.0], [2.0, 2.0]]), np.stack([cov_a, cov_b]), cfg, (0.0, 0.0, 4.0, 3.0)
    )
    assert world.discs[0].radius == pytest.approx(0.1 + 0.15 + 0.02 + 2.0 * 0.04)
    assert world.discs[1].radius == pytest.approx(0.27)
    assert world.bounds == pytest.approx((0.15, 0.15, 3.85, 2.85))
    assert world.disc_sides == cfg.polygon_sides


def test_major_semi_axes_against_sampling() -> None:
    rng = np.random.default_rng(3)
    A = rng.normal(size=(5, 2, 2))
    covs = A @ np.transpose(A, (0, 2, 1)) * 0.01
    s = major_semi_axes(covs)
    for c, si in zip(covs, s, strict=True):
        # max over directions u of u^T C u is the largest eigenvalue
        ang = np.linspace(0, np.pi, 20001)
        u = np.stack([np.cos(ang), np.sin(ang)], axis=1)
        assert si**2 == pytest.approx(np.max(np.einsum("ni,ij,nj->n", u, c, u)), rel=1e-6)


def test_semi_axes_agree_with_slam_ellipse() -> None:
    from slam.ellipse import chi2_scale, covariance_ellipse

    rng = np.random.default_rng(8)
    A = rng.normal(size=(6, 2, 2)) * 0.05
    covs = A @ np.transpose(A, (0, 2, 1))
    s = major_semi_axes(covs)
    for c, si in zip(covs, s, strict=True):
        e = covariance_ellipse(np.zeros(2), c, confidence=0.95)
        assert si * chi2_scale(0.95) == pytest.approx(e.semi_major, rel=1e-9)


def test_world_from_map_rejects_bad_input() -> None:
    cfg = ObstacleConfig()
    with pytest.raises(ValueError, match="not finite"):
        world_from_map([[0, 0]], [[[np.nan, 0.0], [0.0, 1.0]]], cfg, (0, 0, 3, 3))
    with pytest.raises(ValueError, match="covariances"):
        world_from_map([[0, 0], [1, 1]], [np.eye(2)], cfg, (0, 0, 3, 3))
    with pytest.raises(ValueError, match="bounds"):
        world_from_map([[0, 0]], [np.eye(2)], cfg, (0, 0, -1, 3))
    with pytest.raises(ValueError, match="too small"):
        world_from_map([[0, 0]], [np.eye(2)], cfg, (0, 0, 0.2, 3))
    with pytest.raises(ValueError, match="car_radius"):
        ObstacleConfig(car_radius=-1.0)
    with pytest.raises(ValueError, match="polygon_sides"):
        ObstacleConfig(polygon_sides=2)
    with pytest.raises(ValueError, match="radius"):
        Disc(np.array((0, 0)), 0.0)
    with pytest.raises(ValueError, match="polygon 0"):
        PlanningWorld((0, 0, 1, 1), (), [np.array([[0, 0], [1, 1]])])


@pytest.mark.parametrize(
    "poly",
    [
        np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.6], [0.0, 0.6]]),  # box
        np.array([[0.0, 0.0], [1.2, 0.0], [1.2, 0.4], [0.4, 0.4], [0.4, 1.2], [0.0, 1.2]]),  # L
        np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])[::-1],  # clockwise input
    ],
)
def test_inflated_polygon_contains_minkowski_sum_and_is_tight(poly: np.ndarray) -> None:
    r, sides = 0.15, 12
    grown = inflate_polygon(poly, r, sides)
    assert polygon_area(grown) > 0  # CCW
    # Points at distance < r from the polygon (around every boundary point) are inside.
    rng = np.random.default_rng(0)
    q = np.vstack([poly, poly[:1]])
    t = rng.uniform(0, 1, 4000)
    k = rng.integers(0, len(poly), 4000)
    base = q[k] + t[:, None] * (q[k + 1] - q[k])
    ang = rng.uniform(0, 2 * np.pi, 4000)
    rad = r * np.sqrt(rng.uniform(0, 1, 4000)) * 0.999
    pts = base + rad[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    assert points_in_polygon(pts, grown).all()
    # And the outline never reaches farther than r / cos(pi / sides) from the polygon.
    from navigation.geometry2d import polygon_signed_distance

    d = polygon_signed_distance(grown, poly if polygon_area(poly) > 0 else poly[::-1])
    assert d.max() <= r / math.cos(math.pi / sides) + 1e-12
    assert d.min() >= r - 1e-12


def test_narrow_notch_falls_back_to_hull() -> None:
    u = np.array([[0, 0], [1, 0], [1, 1], [0.55, 1], [0.55, 0.2], [0.45, 0.2], [0.45, 1], [0, 1]])
    grown = inflate_polygon(u, 0.2, 12)
    # The 0.1 m notch is closed: its middle is inside the grown outline.
    assert points_in_polygon(np.array([[0.5, 0.9]]), grown)[0]


def test_segment_clearance_matches_dense_sampling() -> None:
    rng = np.random.default_rng(11)
    world = PlanningWorld(
        (0.0, 0.0, 6.0, 5.0),
        [Disc(c, r) for c, r in zip(rng.uniform(1, 5, (6, 2)), rng.uniform(0.2, 0.5, 6))],
        [np.array([[3.0, 3.5], [4.0, 3.6], [3.4, 4.4]])],
    )
    A = rng.uniform(0, 6, (60, 2))
    B = rng.uniform(0, 6, (60, 2))
    A[:, 1] *= 5 / 6
    B[:, 1] *= 5 / 6
    got = world.segment_clearance(A, B)
    for a, b, g in zip(A, B, got, strict=True):
        t = np.linspace(0, 1, 4001)[:, None]
        c = world.point_clearance(a + t * (b - a))
        if c.min() >= 0:
            step = np.linalg.norm(b - a) / 4000
            assert c.min() == pytest.approx(g, abs=float(step))
            assert g <= c.min() + 1e-12
        else:
            assert g < 0  # an entering segment reports a negative clearance


def test_point_clearance_values() -> None:
    world = PlanningWorld(
        (0.0, 0.0, 4.0, 4.0),
        [Disc(np.array((2.0, 2.0)), 0.5)],
        [np.array([[3, 0.5], [3.5, 0.5], [3.5, 1]])],
    )
    c = world.point_clearance(np.array([[2.0, 3.0], [2.0, 2.0], [0.1, 2.0], [5.0, 2.0]]))
    assert c == pytest.approx([0.5, -0.5, 0.1, -1.0])


def test_path_is_clear_against_the_latest_world() -> None:
    cfg = ObstacleConfig()
    bounds = (0.0, 0.0, 5.0, 5.0)
    xy = np.array([[0.5, 2.5], [4.5, 2.5]])
    path = Path(np.column_stack([xy, np.zeros(2)]), 4.0, 0.0, "test")
    w1 = world_from_map(np.array([[2.5, 4.0]]), np.eye(2)[None] * 1e-4, cfg, bounds)
    assert path_is_clear(path, w1)
    # The landmark's estimate moves, or grows uncertain, onto the path: no longer clear.
    w2 = world_from_map(np.array([[2.5, 2.8]]), np.eye(2)[None] * 1e-4, cfg, bounds)
    assert not path_is_clear(path, w2)
    sure = world_from_map(np.array([[2.5, 3.0]]), np.eye(2)[None] * 1e-4, cfg, bounds)
    unsure = world_from_map(np.array([[2.5, 3.0]]), np.eye(2)[None] * 0.15**2, cfg, bounds)
    assert path_is_clear(path, sure) and not path_is_clear(path, unsure)


def test_regular_polygon_circumscribes_disc() -> None:
    for sides in (3, 6, 8, 12, 16):
        poly = regular_polygon((1.0, -2.0), 0.3, sides)
        a, b = poly, np.roll(poly, -1, axis=0)
        mid = 0.5 * (a + b)
        assert np.linalg.norm(mid - [1.0, -2.0], axis=1) == pytest.approx(np.full(sides, 0.3))
        assert polygon_area(poly) > 0


def test_segments_cross_ignores_touching() -> None:
    a = np.array([0.0, 0.0])
    b = np.array([1.0, 0.0])
    assert segments_cross(a, b, np.array([0.5, -1.0]), np.array([0.5, 1.0]))
    assert not segments_cross(a, b, np.array([1.0, 0.0]), np.array([2.0, 1.0]))  # shared end
    assert not segments_cross(a, b, np.array([0.5, 0.0]), np.array([0.5, 1.0]))  # T touch
    assert not segments_cross(a, b, np.array([0.2, 0.0]), np.array([0.8, 0.0]))  # collinear


def test_world_from_snapshot_and_empty_map() -> None:
    from slam.snapshot import MapSnapshot

    means = np.array([[1.0, 2.0], [3.0, 1.0]])
    covs = np.stack([np.diag([0.01, 0.0004]), np.eye(2) * 1e-4])
    snap = MapSnapshot(0.0, np.zeros(3), np.eye(3), (7, 9), means, covs)
    cfg = ObstacleConfig()
    a = world_from_snapshot(snap, cfg, (0, 0, 4, 3))
    b = world_from_map(means, covs, cfg, (0, 0, 4, 3))
    assert np.array_equal(a.centers, b.centers) and np.array_equal(a.radii, b.radii)
    assert a.radii[0] == pytest.approx(0.29 + 2.0 * 0.1)
    empty = world_from_map(np.zeros((0, 2)), np.zeros((0, 2, 2)), cfg, (0, 0, 3, 3))
    assert empty.discs == () and empty.polygon_margin == 0.0
