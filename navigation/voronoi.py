"""Voronoi roadmap: paths along the generalized Voronoi diagram, as far from obstacles as it gets.

The boundaries of the inflated obstacles (each disc, each polygon) and the arena walls are
sampled; the Voronoi diagram of the samples (``voronoi_ridges``: the same diagram as
``scipy.spatial.Voronoi``, read off the dual Delaunay triangulation in arrays), keeping only
ridges between samples of DIFFERENT obstacles, approximates the generalized Voronoi diagram
(the points equally far from two obstacles). Ridges are kept when they lie in the arena and
their exact clearance (the world's segment query, not the sample distances) reaches
``min_clearance``: by default the reach of the visibility planner's circumscribing polygons
beyond the discs, so a passage the polygons close is taken by neither planner.

Start and goal join the roadmap by segments to their ``k_connect`` nearest nodes, each keeping
at least ``min(min_clearance, clearance of the end point)`` (so joining never brings the path
closer to an obstacle than the roadmap or the end point itself already is; if no node can be
joined that way, the freest segments are used), and to each other when the straight segment
keeps that much too.

``objective="shortest"`` (default) takes the shortest path on that graph (Dijkstra): every
edge runs midway between obstacles. ``objective="maximin"`` takes the path with the LARGEST
BOTTLENECK clearance (read off a maximum spanning tree) and the shortest among those: the
widest way, at the price of detours.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, dijkstra, minimum_spanning_tree
from scipy.spatial import Delaunay, QhullError

from navigation.geometry2d import TOL
from navigation.path import NoPathError
from navigation.world import PlanningWorld

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]


@dataclass(frozen=True)
class VoronoiConfig:
    """Sampling and connection settings of the Voronoi roadmap."""

    spacing: float = 0.15  # boundary sample spacing, m
    min_samples_per_disc: int = 10
    k_connect: int = 8
    min_clearance: float | None = None  # None: the world's polygon margin
    objective: str = "shortest"  # or "maximin"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.spacing) and self.spacing > 0.0):
            raise ValueError(f"VoronoiConfig.spacing must be > 0, got {self.spacing!r}")
        if self.min_samples_per_disc < 3:
            raise ValueError("VoronoiConfig.min_samples_per_disc must be >= 3")
        if self.k_connect < 1:
            raise ValueError("VoronoiConfig.k_connect must be >= 1")
        if self.min_clearance is not None and not (
            math.isfinite(self.min_clearance) and self.min_clearance >= 0.0
        ):
            raise ValueError("VoronoiConfig.min_clearance must be None or a number >= 0")
        if self.objective not in ("shortest", "maximin"):
            raise ValueError(
                f"VoronoiConfig.objective must be 'shortest' or 'maximin', got {self.objective!r}"
            )


@dataclass(frozen=True)
class Roadmap:
    """The roadmap graph (without start and goal): nodes, edges, per-edge clearance."""

    nodes: FloatArray  # (N, 2)
    edges: IntArray  # (E, 2)
    clearance: FloatArray  # (E,)


def _boundary_samples(world: PlanningWorld, cfg: VoronoiConfig) -> tuple[FloatArray, IntArray]:
    pts: list[FloatArray] = []
    labels: list[IntArray] = []
    for i, d in enumerate(world.discs):
        n = max(cfg.min_samples_per_disc, int(math.ceil(2.0 * math.pi * d.radius / cfg.spacing)))
        ang = 2.0 * np.pi * (np.arange(n) + 0.5) / n
        pts.append(d.center + d.radius * np.stack([np.cos(ang), np.sin(ang)], axis=1))
        labels.append(np.full(n, i))
    n_disc = len(world.discs)
    for j, poly in enumerate(world.polygons):
        q = np.roll(poly, -1, axis=0)
        for a, b in zip(poly, q, strict=True):
            m = max(1, int(math.ceil(float(np.hypot(*(b - a))) / cfg.spacing)))
            t = np.arange(m)[:, None] / m
            pts.append(a + t * (b - a))
            labels.append(np.full(m, n_disc + j))
    # Obstacle samples inside another obstacle or beyond the walls are not on the free boundary.
    if pts:
        P = np.concatenate(pts)
        L = np.concatenate(labels)
        keep = (world.obstacle_clearance(P) >= -1e-7) & world.inside_bounds(P)
        P, L = P[keep], L[keep]
    else:
        P, L = np.zeros((0, 2)), np.zeros(0, dtype=np.intp)
    xmin, ymin, xmax, ymax = world.bounds
    wall_id = n_disc + len(world.polygons)
    corners = np.array([[xmin, ymin], [xmax, ymin], [xmax, ymax], [xmin, ymax]])
    walls = []
    for k in range(4):
        a, b = corners[k], corners[(k + 1) % 4]
        m = max(2, int(math.ceil(float(np.hypot(*(b - a))) / cfg.spacing)))
        t = np.arange(m)[:, None] / m
        walls.append(a + t * (b - a))
    W = np.concatenate(walls)
    W = W[world.obstacle_clearance(W) >= -1e-7]
    return np.concatenate([P, W]), np.concatenate([L, np.full(W.shape[0], wall_id)])


def voronoi_ridges(points: FloatArray) -> tuple[FloatArray, IntArray, IntArray]:
    """Finite Voronoi ridges of ``points``: (vertices (T, 2), ridge_vertices (R, 2),
    ridge_points (R, 2)), the same diagram as ``scipy.spatial.Voronoi``.

    Computed as the dual of ``scipy.spatial.Delaunay`` (one qhull run, as Voronoi makes):
    Voronoi vertices are the triangles' circumcentres and each interior Delaunay edge gives
    the ridge between its two triangles' centres. Done in arrays, without Voronoi's
    Python-side ridge lists (about twice as fast at 1000 points).
    """
    tri = Delaunay(points)
    simp = tri.simplices
    P = points[simp]  # (T, 3, 2)
    b = P[:, 1] - P[:, 0]
    c = P[:, 2] - P[:, 0]
    d = 2.0 * (b[:, 0] * c[:, 1] - b[:, 1] * c[:, 0])
    b2 = (b**2).sum(axis=1)
    c2 = (c**2).sum(axis=1)
    safe = np.where(np.abs(d) > 0.0, d, 1.0)
    ux = (c[:, 1] * b2 - b[:, 1] * c2) / safe
    uy = (b[:, 0] * c2 - c[:, 0] * b2) / safe
    centres: FloatArray = P[:, 0] + np.stack([ux, uy], axis=1)
    nb = tri.neighbors
    t, k = np.nonzero(nb > np.arange(simp.shape[0])[:, None])
    n = nb[t, k]
    ok = (np.abs(d[t]) > 0.0) & (np.abs(d[n]) > 0.0)
    t, k, n = t[ok], k[ok], n[ok]
    ridge_points: IntArray = np.stack([simp[t, (k + 1) % 3], simp[t, (k + 2) % 3]], axis=1)
    ridge_vertices: IntArray = np.stack([t, n], axis=1)
    return centres, ridge_vertices, ridge_points


def roadmap_threshold(world: PlanningWorld, cfg: VoronoiConfig) -> float:
    """Smallest clearance a roadmap edge must keep."""
    thr = world.polygon_margin if cfg.min_clearance is None else cfg.min_clearance
    return max(thr, 1e-6)


def build_roadmap(world: PlanningWorld, cfg: VoronoiConfig | None = None) -> Roadmap:
    """Generalized Voronoi roadmap of ``world`` (edges with clearance >= the threshold)."""
    cfg = cfg or VoronoiConfig()
    pts, labels = _boundary_samples(world, cfg)
    try:
        V, rv, rp = voronoi_ridges(pts)
    except (QhullError, ValueError) as exc:  # degenerate sample sets
        raise NoPathError("unreachable", f"could not build the Voronoi roadmap: {exc}") from exc
    rv = rv[labels[rp[:, 0]] != labels[rp[:, 1]]]
    inside = world.inside_bounds(V, tol=-TOL)
    rv = rv[inside[rv[:, 0]] & inside[rv[:, 1]]]
    thr = roadmap_threshold(world, cfg)
    clr = world.segment_clearance(V[rv[:, 0]], V[rv[:, 1]])
    good = clr >= thr
    rv, clr = rv[good], clr[good]
    used, inv = np.unique(rv.ravel(), return_inverse=True)
    return Roadmap(nodes=V[used], edges=inv.reshape(-1, 2), clearance=clr)


def _connect(
    world: PlanningWorld, roadmap: Roadmap, p: FloatArray, k: int, floor: float
) -> tuple[IntArray, FloatArray]:
    """Up to ``k`` nearest roadmap nodes joined to ``p`` by a segment keeping ``floor``, and
    their clearance; if there is none, the ``k`` freest free segments."""
    n = roadmap.nodes.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.intp), np.zeros(0)
    d = np.hypot(*(roadmap.nodes - p).T)
    order = np.argsort(d)
    found: list[IntArray] = []
    clear: list[FloatArray] = []
    spare_i: list[IntArray] = []
    spare_c: list[FloatArray] = []
    got = 0
    lo = 0
    batch = 4 * k
    while lo < n and got < k:
        idx = order[lo : lo + batch]
        c = world.segment_clearance(np.repeat(p[None], idx.size, axis=0), roadmap.nodes[idx])
        good = c >= floor - 1e-12
        take = idx[good][: k - got]
        found.append(take)
        clear.append(c[good][: k - got])
        got += take.size
        spare = (c > TOL) & ~good
        spare_i.append(idx[spare])
        spare_c.append(c[spare])
        lo += batch
        batch *= 4
    if got:
        return np.concatenate(found), np.concatenate(clear)
    si = np.concatenate(spare_i)
    sc = np.concatenate(spare_c)
    best = np.argsort(-sc)[:k]
    return si[best], sc[best]


def voronoi_route(
    world: PlanningWorld,
    start: FloatArray,
    goal: FloatArray,
    cfg: VoronoiConfig | None = None,
    roadmap: Roadmap | None = None,
) -> tuple[FloatArray, Roadmap]:
    """Polyline from ``start`` to ``goal`` on the roadmap (see the module doc).

    Raises ``NoPathError("unreachable", ...)`` when no roadmap path joins them.
    """
    cfg = cfg or VoronoiConfig()
    rm = roadmap if roadmap is not None else build_roadmap(world, cfg)
    thr = roadmap_threshold(world, cfg)
    cs, cg = world.point_clearance(np.stack([start, goal]))
    n = rm.nodes.shape[0]
    s, g = n, n + 1
    si, sc = _connect(world, rm, start, cfg.k_connect, min(thr, float(cs)))
    gi, gc = _connect(world, rm, goal, cfg.k_connect, min(thr, float(cg)))
    u = [rm.edges[:, 0], np.full(si.size, s), np.full(gi.size, g)]
    v = [rm.edges[:, 1], si, gi]
    c = [rm.clearance, sc, gc]
    direct = world.segment_clearance(start, goal)[0]
    if direct > TOL and direct >= min(thr, float(cs), float(cg)) - 1e-12:
        u.append(np.array([s]))
        v.append(np.array([g]))
        c.append(np.array([direct]))
    U = np.concatenate(u)
    W = np.concatenate(v)
    C = np.concatenate(c)
    nodes = np.vstack([rm.nodes, start[None], goal[None]])
    N = n + 2
    unreachable = NoPathError(
        "unreachable",
        "the goal cannot be reached on the Voronoi roadmap: the inflated obstacles close "
        "every way to it (move the goal, or reduce the margins in the obstacle config)",
    )
    if U.size == 0:
        raise unreachable
    if cfg.objective == "maximin":
        keep = _bottleneck(U, W, C, s, g, N, unreachable) - 1e-12 <= C
        U, W = U[keep], W[keep]
    L = np.hypot(*(nodes[U] - nodes[W]).T) + 1e-15
    G = coo_matrix((L, (U, W)), shape=(N, N)).tocsr()
    dist, pred = dijkstra(G, directed=False, indices=s, return_predecessors=True)
    if not np.isfinite(dist[g]):
        raise unreachable
    route = [g]
    while route[-1] != s:
        route.append(int(pred[route[-1]]))
    return nodes[route[::-1]], rm


def _bottleneck(
    U: IntArray, W: IntArray, C: FloatArray, s: int, g: int, N: int, unreachable: Exception
) -> float:
    """Largest bottleneck clearance of any s-g path: the s-g path in a maximum spanning tree."""
    top = float(C.max()) + 1.0
    T = minimum_spanning_tree(coo_matrix((top - C, (U, W)), shape=(N, N)).tocsr())
    _, pred = breadth_first_order(T, s, directed=False, return_predecessors=True)
    if pred[g] < 0:
        raise unreachable
    chain = [g]
    while chain[-1] != s:
        chain.append(int(pred[chain[-1]]))
    a = np.array(chain[1:])
    b = np.array(chain[:-1])
    Tc = T.tocoo()
    keys = np.minimum(Tc.row, Tc.col).astype(np.int64) * N + np.maximum(Tc.row, Tc.col)
    order = np.argsort(keys)
    want = np.minimum(a, b).astype(np.int64) * N + np.maximum(a, b)
    pos = order[np.searchsorted(keys, want, sorter=order)]
    return float((top - Tc.data[pos]).min())
