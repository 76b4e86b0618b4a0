"""The Voronoi roadmap itself: the same diagram as scipy.spatial.Voronoi, and a GVD."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import Voronoi

from navigation.voronoi import VoronoiConfig, build_roadmap, voronoi_ridges
from navigation.world import Disc, PlanningWorld


@pytest.mark.parametrize("seed", range(3))
def test_delaunay_dual_equals_scipy_voronoi(seed: int) -> None:
    rng = np.random.default_rng(seed)
    pts = rng.uniform(0, 8, (600, 2))
    V, rv, rp = voronoi_ridges(pts)
    vor = Voronoi(pts)

    def key(i, j, a, b):
        ends = sorted([tuple(np.round(a, 7)), tuple(np.round(b, 7))])
        return (min(i, j), max(i, j), *ends)

    ours = {key(i, j, V[a], V[b]) for (i, j), (a, b) in zip(rp, rv, strict=True)}
    ref = {
        key(i, j, vor.vertices[a], vor.vertices[b])
        for (i, j), (a, b) in zip(vor.ridge_points, vor.ridge_vertices, strict=True)
        if a >= 0 and b >= 0
    }
    assert ours == ref


def test_roadmap_is_a_generalized_voronoi_diagram() -> None:
    """Every roadmap node is (about) equally far from its two nearest obstacles (walls count),
    and every edge keeps the threshold clearance."""
    rng = np.random.default_rng(4)
    c = rng.uniform(0.8, 5.2, (15, 2))
    discs = [Disc(x, r) for x, r in zip(c, rng.uniform(0.15, 0.3, 15), strict=True)]
    world = PlanningWorld((0.0, 0.0, 6.0, 6.0), discs)
    cfg = VoronoiConfig(spacing=0.05)
    rm = build_roadmap(world, cfg)
    assert rm.edges.shape[0] > 50
    assert np.all(rm.clearance >= max(world.polygon_margin, 1e-6))
    exact = world.segment_clearance(rm.nodes[rm.edges[:, 0]], rm.nodes[rm.edges[:, 1]])
    assert np.allclose(rm.clearance, exact)
    # Clearance of each node to each obstacle (discs, then the four walls as one obstacle).
    d = world.disc_clearances(rm.nodes)
    walls = world.wall_clearance(rm.nodes)[:, None]
    all_d = np.sort(np.concatenate([d, walls], axis=1), axis=1)
    # Sampling 5 cm on radii >= 0.15 m: a sample is at most ~2 mm off the true boundary.
    assert np.all(all_d[:, 1] - all_d[:, 0] < 0.008)
    assert np.median(all_d[:, 1] - all_d[:, 0]) < 0.002


def test_bad_voronoi_config() -> None:
    with pytest.raises(ValueError, match="objective"):
        VoronoiConfig(objective="fastest")
    with pytest.raises(ValueError, match="spacing"):
        VoronoiConfig(spacing=0.0)
