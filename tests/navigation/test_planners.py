"""Both planners on seeded random worlds, checked independently of the planners' own geometry.

Collision checks here sample every path densely (every 2 mm) and test the samples against the
discs (centre distance), the polygons (own crossing-number test) and the bounds; the shortest-path
check is a brute-force visibility graph over ALL polygon vertices (Cyrus-Beck clipping per
segment and polygon, Python loops, plain heapq Dijkstra).
"""

from __future__ import annotations

import heapq
import math

import numpy as np
import pytest

from navigation.path import NoPathError, Path
from navigation.planner import VoronoiPlanner, plan
from navigation.voronoi import VoronoiConfig
from navigation.world import Disc, PlanningWorld

STEP = 0.002  # dense check spacing, m


# --- independent checks ----------------------------------------------------------------------
def dense_points(xy: np.ndarray, step: float = STEP) -> np.ndarray:
    pts = [xy[:1]]
    for a, b in zip(xy[:-1], xy[1:], strict=True):
        n = max(1, math.ceil(float(np.linalg.norm(b - a)) / step))
        t = np.arange(1, n + 1)[:, None] / n
        pts.append(a + t * (b - a))
    return np.vstack(pts)


def inside_poly(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Crossing number, written here again on purpose (not navigation.geometry2d)."""
    res = np.zeros(len(pts), dtype=bool)
    n = len(poly)
    for k in range(n):
        (x1, y1), (x2, y2) = poly[k], poly[(k + 1) % n]
        cond = (y1 > pts[:, 1]) != (y2 > pts[:, 1])
        with np.errstate(divide="ignore", invalid="ignore"):
            xs = x1 + (pts[:, 1] - y1) * (x2 - x1) / (y2 - y1)
        res ^= cond & (pts[:, 0] < xs)
    return res


def dist_to_poly_boundary(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    best = np.full(len(pts), np.inf)
    n = len(poly)
    for k in range(n):
        a, b = poly[k], poly[(k + 1) % n]
        ab = b - a
        t = np.clip(((pts - a) @ ab) / (ab @ ab), 0, 1)
        best = np.minimum(best, np.linalg.norm(pts - a - t[:, None] * ab, axis=1))
    return best


def dense_clearance(world: PlanningWorld, xy: np.ndarray) -> float:
    """Smallest signed clearance over dense samples of the polyline."""
    pts = dense_points(xy)
    xmin, ymin, xmax, ymax = world.bounds
    c = np.minimum.reduce([pts[:, 0] - xmin, xmax - pts[:, 0], pts[:, 1] - ymin, ymax - pts[:, 1]])
    for d in world.discs:
        c = np.minimum(c, np.linalg.norm(pts - d.center, axis=1) - d.radius)
    for poly in world.polygons:
        dd = dist_to_poly_boundary(pts, poly)
        c = np.minimum(c, np.where(inside_poly(pts, poly), -dd, dd))
    return float(c.min())


def assert_valid_path(path: Path, world: PlanningWorld, start, goal) -> None:
    assert np.allclose(path.xy[0], start[:2], atol=1e-12)
    assert np.allclose(path.xy[-1], goal[:2], atol=1e-12)
    seg = np.diff(path.xy, axis=0)
    assert path.length_m == pytest.approx(float(np.linalg.norm(seg, axis=1).sum()), abs=1e-9)
    dense = dense_clearance(world, path.xy)
    assert dense >= -1e-9, f"{path.planner} path enters an obstacle by {-dense:.6f} m"
    # The reported clearance is the exact minimum: dense samples never go below it, and come
    # within the sampling step of it.
    assert dense >= path.clearance_m - 1e-9
    assert dense <= path.clearance_m + STEP


# --- random worlds ---------------------------------------------------------------------------
def random_world(rng: np.random.Generator, n: int, size: float, sides: int = 12) -> PlanningWorld:
    centres = rng.uniform(0.3, size - 0.3, (n, 2))
    radii = rng.uniform(0.15, 0.35, n)
    return PlanningWorld(
        (0.0, 0.0, size, size),
        [Disc(c, r) for c, r in zip(centres, radii, strict=True)],
        disc_sides=sides,
    )


def free_point(rng: np.random.Generator, world: PlanningWorld, min_clear: float) -> np.ndarray:
    for _ in range(10000):
        p = rng.uniform(world.bounds[:2], world.bounds[2:])
        if world.point_clearance(p)[0] >= min_clear:
            return p
    raise RuntimeError("no free point")


CASES = [(n, seed) for n in (10, 25, 50, 100) for seed in range(5)]


@pytest.mark.parametrize(("n", "seed"), CASES)
def test_random_worlds_paths_are_free_and_ordered(n: int, seed: int) -> None:
    rng = np.random.default_rng(1000 * n + seed)
    size = 2.0 + math.sqrt(n) * 0.9
    world = random_world(rng, n, size)
    # Start and goal outside the visibility planner's polygons (a ring of polygon_margin).
    start = free_point(rng, world, 1.5 * world.polygon_margin)
    goal = free_point(rng, world, 1.5 * world.polygon_margin)
    paths: dict[str, Path] = {}
    for name in ("voronoi", "visibility"):
        try:
            paths[name] = plan(world, start, goal, name, goal_heading=0.5)
        except NoPathError as e:
            assert e.reason == "unreachable"
            continue
        assert_valid_path(paths[name], world, start, goal)
        assert paths[name].waypoints[-1, 2] == pytest.approx(0.5)
        assert paths[name].planner == name
    if "voronoi" in paths:
        # The Voronoi roadmap only uses room the visibility polygons leave, so the visibility
        # planner finds a path whenever the Voronoi planner does.
        assert "visibility" in paths
    if len(paths) == 2:
        vis, vor = paths["visibility"], paths["voronoi"]
        assert vis.length_m <= vor.length_m + 1e-9
        assert vor.clearance_m >= vis.clearance_m - 1e-9
        # The maximin variant: the widest way of the same graph, so never narrower.
        wide = VoronoiPlanner(VoronoiConfig(objective="maximin")).plan(world, start, goal)
        assert_valid_path(wide, world, start, goal)
        assert wide.clearance_m >= vor.clearance_m - 1e-9
        assert vis.length_m <= wide.length_m + 1e-9


def test_enough_random_worlds_have_paths() -> None:
    """Guard against the random-world test passing vacuously (everything unreachable)."""
    found = 0
    for n, seed in CASES:
        rng = np.random.default_rng(1000 * n + seed)
        size = 2.0 + math.sqrt(n) * 0.9
        world = random_world(rng, n, size)
        start = free_point(rng, world, 1.5 * world.polygon_margin)
        goal = free_point(rng, world, 1.5 * world.polygon_margin)
        try:
            plan(world, start, goal, "voronoi")
            found += 1
        except NoPathError:
            pass
    assert found >= 0.7 * len(CASES)


def test_worlds_with_polygons() -> None:
    rng = np.random.default_rng(7)
    box = np.array([[2.0, 1.0], [2.6, 1.0], [2.6, 3.2], [2.0, 3.2]])
    ell = np.array([[3.5, 2.5], [4.5, 2.5], [4.5, 2.9], [3.9, 2.9], [3.9, 4.0], [3.5, 4.0]])
    for _ in range(6):
        c = rng.uniform(0.4, 4.6, (8, 2))
        discs = [Disc(x, 0.2) for x in c]
        world = PlanningWorld((0.0, 0.0, 5.0, 5.0), discs, [box, ell])
        start = free_point(rng, world, 0.05)
        goal = free_point(rng, world, 0.05)
        for name in ("voronoi", "visibility"):
            try:
                p = plan(world, start, goal, name)
            except NoPathError as e:
                assert e.reason == "unreachable"
                continue
            assert_valid_path(p, world, start, goal)


# --- exhaustive shortest path on small worlds ------------------------------------------------
def clip_interior(a, b, poly, eps=1e-9) -> bool:
    """Cyrus-Beck: does segment a-b pass through the interior of CONVEX CCW ``poly``
    shrunk by ``eps`` (so touching the boundary does not count)?"""
    t0, t1 = 0.0, 1.0
    d = (b[0] - a[0], b[1] - a[1])
    n = len(poly)
    for k in range(n):
        p, q = poly[k], poly[(k + 1) % n]
        ex, ey = q[0] - p[0], q[1] - p[1]
        le = math.hypot(ex, ey)
        nx, ny = ey / le, -ex / le  # outward normal
        # inside: (x - p) . n <= -eps
        num = -eps - ((a[0] - p[0]) * nx + (a[1] - p[1]) * ny)
        den = d[0] * nx + d[1] * ny
        if den == 0.0:
            if num < 0.0:
                return False
            continue
        t = num / den
        if den < 0.0:
            t0 = max(t0, t)
        else:
            t1 = min(t1, t)
        if t0 >= t1:
            return False
    return t1 - t0 > 1e-12


def brute_force_shortest(world: PlanningWorld, start, goal) -> float:
    polys = world.disc_polygons()
    xmin, ymin, xmax, ymax = world.bounds
    nodes = [tuple(start), tuple(goal)]
    for poly in polys:
        for v in poly:
            if xmin <= v[0] <= xmax and ymin <= v[1] <= ymax:
                nodes.append((float(v[0]), float(v[1])))
    n = len(nodes)
    adj: list[list[tuple[int, float]]] = [[] for _ in range(n)]
    for i in range(n):
        for j in range(i + 1, n):
            a, b = nodes[i], nodes[j]
            if any(clip_interior(a, b, poly) for poly in polys):
                continue
            w = math.hypot(b[0] - a[0], b[1] - a[1])
            adj[i].append((j, w))
            adj[j].append((i, w))
    dist = [math.inf] * n
    dist[0] = 0.0
    heap = [(0.0, 0)]
    while heap:
        d, u = heapq.heappop(heap)
        if d > dist[u]:
            continue
        for v, w in adj[u]:
            if d + w < dist[v]:
                dist[v] = d + w
                heapq.heappush(heap, (d + w, v))
    return dist[1]


@pytest.mark.parametrize("seed", range(12))
def test_visibility_matches_brute_force(seed: int) -> None:
    rng = np.random.default_rng(500 + seed)
    sides = (6, 7, 8, 12)[seed % 4]
    world = random_world(rng, int(rng.integers(3, 9)), 3.0, sides=sides)
    polys = world.disc_polygons()

    def outside_polys(p):
        return all(not inside_poly(p[None], q)[0] for q in polys)

    start = free_point(rng, world, 0.0)
    while not outside_polys(start):
        start = free_point(rng, world, 0.0)
    goal = free_point(rng, world, 0.0)
    while not outside_polys(goal):
        goal = free_point(rng, world, 0.0)
    expected = brute_force_shortest(world, start, goal)
    if math.isinf(expected):
        with pytest.raises(NoPathError):
            plan(world, start, goal, "visibility")
        return
    got = plan(world, start, goal, "visibility")
    assert got.length_m == pytest.approx(expected, abs=1e-9)


# --- designed worlds -------------------------------------------------------------------------
def test_voronoi_objectives_on_a_wall_with_a_gap() -> None:
    """A wall of discs with a narrow gap in the middle and open ends. The visibility path and
    the shortest Voronoi path go through the gap (the Voronoi one midway, with all the room the
    gap has); the maximin Voronoi path goes round the end of the wall, where there is more."""
    xs = np.arange(1.0, 5.01, 0.5)
    discs = [Disc(np.array((x, 2.5)), 0.27) for x in xs if abs(x - 3.0) > 0.1]  # gap at x = 3
    world = PlanningWorld((0.0, 0.0, 6.0, 5.0), discs)
    start, goal = np.array([3.0, 0.6]), np.array([1.5, 4.4])  # the straight line is blocked
    vis = plan(world, start, goal, "visibility")
    vor = plan(world, start, goal, "voronoi")
    widest = VoronoiPlanner(VoronoiConfig(objective="maximin")).plan(world, start, goal)
    for p in (vis, vor, widest):
        assert_valid_path(p, world, start, goal)
    gap_clear = (1.0 - 2 * 0.27) / 2.0  # half the gap between the discs at x = 2.5 and 3.5

    def crossing_x(path: Path) -> float:
        """Where the path crosses the wall's line y = 2.5."""
        xy = path.xy
        k = int(np.flatnonzero((xy[:-1, 1] - 2.5) * (xy[1:, 1] - 2.5) <= 0)[0])
        (x1, y1), (x2, y2) = xy[k], xy[k + 1]
        return float(x1 + (2.5 - y1) * (x2 - x1) / (y2 - y1))

    assert 2.5 < crossing_x(vis) < 3.5 and 2.5 < crossing_x(vor) < 3.5  # through the gap
    assert not 0.7 < crossing_x(widest) < 5.3  # round an end of the wall
    assert vis.clearance_m < 0.01  # round a polygon vertex
    assert vor.clearance_m == pytest.approx(gap_clear, abs=0.01)  # midway through it
    assert widest.clearance_m > gap_clear + 0.05  # round the end of the wall
    assert widest.length_m > vor.length_m >= vis.length_m


def test_empty_world_straight_line() -> None:
    world = PlanningWorld((0.0, 0.0, 4.0, 3.0))
    s, g = np.array([0.5, 0.5]), np.array([3.5, 2.5])
    vis = plan(world, s, g, "visibility")
    assert vis.xy.shape == (2, 2)
    assert vis.length_m == pytest.approx(math.hypot(3.0, 2.0))
    vor = plan(world, s, g, "voronoi")
    assert_valid_path(vor, world, s, g)
    assert vor.clearance_m >= vis.clearance_m - 1e-9


def ring_world(center=(3.0, 3.0), ring_radius=1.0, n=14, r=0.3) -> PlanningWorld:
    ang = 2 * np.pi * np.arange(n) / n
    c = np.asarray(center) + ring_radius * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    return PlanningWorld((0.0, 0.0, 6.0, 6.0), [Disc(x, r) for x in c])


@pytest.mark.parametrize("name", ["voronoi", "visibility"])
def test_enclosed_goal_has_no_path(name: str) -> None:
    world = ring_world()
    with pytest.raises(NoPathError) as e:
        plan(world, (0.5, 0.5), (3.0, 3.0), name)
    assert e.value.reason == "unreachable"
    with pytest.raises(NoPathError) as e:
        plan(world, (3.1, 2.9), (5.5, 5.5), name)
    assert e.value.reason == "unreachable"
    # Inside the ring the car can still move.
    p = plan(world, (2.8, 3.0), (3.2, 3.1), name)
    assert_valid_path(p, world, np.array([2.8, 3.0]), np.array([3.2, 3.1]))


@pytest.mark.parametrize("name", ["voronoi", "visibility"])
def test_reason_codes(name: str) -> None:
    world = PlanningWorld(
        (0.0, 0.0, 5.0, 5.0),
        [Disc(np.array((2.5, 2.5)), 0.4)],
        [np.array([[0.5, 3.5], [1.5, 3.5], [1.5, 4.5], [0.5, 4.5]])],
    )
    cases = [
        ((0.5, 0.5), (2.6, 2.4), "goal_in_obstacle"),
        ((2.4, 2.6), (0.5, 0.5), "start_in_obstacle"),
        ((0.5, 0.5), (1.0, 4.0), "goal_in_obstacle"),
        ((0.5, 0.5), (5.2, 1.0), "outside_arena"),
        ((-0.1, 0.5), (4.0, 1.0), "outside_arena"),
    ]
    for s, g, reason in cases:
        with pytest.raises(NoPathError) as e:
            plan(world, s, g, name)
        assert e.value.reason == reason
        assert str(e.value)  # a message saying what to do


def test_bad_requests_are_value_errors() -> None:
    world = PlanningWorld((0.0, 0.0, 5.0, 5.0))
    with pytest.raises(ValueError, match="planner"):
        plan(world, (1, 1), (2, 2), "astar")
    with pytest.raises(ValueError, match="finite"):
        plan(world, (1, float("nan")), (2, 2))
    with pytest.raises(ValueError, match="goal"):
        plan(world, (1, 1), (2, 2, 3, 4))


def test_goal_heading_from_goal_pose_and_headings_along_path() -> None:
    world = PlanningWorld((0.0, 0.0, 5.0, 5.0), [Disc(np.array((2.5, 2.5)), 0.5)])
    p = plan(world, (0.5, 2.5, 0.0), (4.5, 2.5, 3.0), "visibility")
    assert p.waypoints[-1, 2] == pytest.approx(3.0)
    seg = np.diff(p.xy, axis=0)
    first = math.atan2(seg[0, 1], seg[0, 0])
    assert p.waypoints[0, 2] == pytest.approx(first)
    # Inner headings lie between the directions of the two segments around them.
    for k in range(1, len(p.xy) - 1):
        a_in = math.atan2(seg[k - 1, 1], seg[k - 1, 0])
        a_out = math.atan2(seg[k, 1], seg[k, 0])
        h = p.waypoints[k, 2]
        d_in = math.remainder(h - a_in, 2 * math.pi)
        d_out = math.remainder(a_out - h, 2 * math.pi)
        assert d_in * d_out >= -1e-12
        assert abs(d_in - d_out) < 1e-9
    # An explicit goal_heading wins over the goal pose's.
    q = plan(world, (0.5, 2.5), (4.5, 2.5, 3.0), "voronoi", goal_heading=-1.0)
    assert q.waypoints[-1, 2] == pytest.approx(-1.0)


def test_start_equals_goal() -> None:
    world = PlanningWorld((0.0, 0.0, 5.0, 5.0))
    p = plan(world, (1.0, 1.0), (1.0, 1.0, 0.7), "visibility")
    assert p.length_m == 0.0
    assert p.waypoints.shape == (1, 3)
    assert p.waypoints[0, 2] == pytest.approx(0.7)


def test_start_in_the_ring_between_disc_and_polygon() -> None:
    """A car hugging a disc (inside the circumscribing polygon, outside the disc) still plans."""
    world = PlanningWorld((0.0, 0.0, 5.0, 5.0), [Disc(np.array((2.5, 2.5)), 0.5)], disc_sides=8)
    vertex = world.disc_polygons()[0][1]
    start = (np.array([2.5, 2.5]) + 0.5 * (vertex - 2.5) / np.linalg.norm(vertex - 2.5)) * 1.0
    start = np.array([2.5, 2.5]) + (start - 2.5) * 1.01  # just outside the disc
    goal = np.array([0.5, 4.5])
    for name in ("visibility", "voronoi"):
        p = plan(world, start, goal, name)
        assert_valid_path(p, world, start, goal)
