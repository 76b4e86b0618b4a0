"""Reduced visibility graph: the shortest path around the (polygonised) inflated obstacles.

Every inflated disc becomes the regular polygon circumscribing it (``world.disc_sides`` sides, so
the polygon contains the disc); extra polygons are used as they are. Nodes are the convex
obstacle vertices that lie in the arena and outside every other obstacle, plus start and goal.
Only bitangent edges are kept: at an obstacle vertex an edge must leave both polygon neighbours
of that vertex on the same side (a shortest path only ever bends around a vertex on such a
supporting line); since all disc polygons share one orientation, such pairs are only formed
between vertices with the same supporting-line cone (a sixth of all pairs for 12 sides). The
candidate edges are tested against the obstacles with array operations: first against the
three obstacles nearest each end (they block most edges), then the survivors against all of
them. A disc test (centre-to-segment distance vs the disc and the circumcircle) settles most
(segment, obstacle) pairs; a segment passing the thin ring between them gets an O(1) exact
test (the chord of its line through the one polygon corner it can cut), or the edge-by-edge
test where its closest point is an end point. Dijkstra (scipy.sparse.csgraph) gives the path.

The arena is convex and every node lies inside it, so every edge between nodes does too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from navigation.geometry2d import (
    TOL,
    cross2,
    point_segment_distance,
    regular_polygons,
    segments_cross,
)
from navigation.path import NoPathError
from navigation.world import PlanningWorld

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class _Obstacles:
    """All obstacle polygons in padded arrays (O obstacles, at most K vertices each)."""

    verts: FloatArray  # (O, K, 2), padded by repeating the last vertex
    count: IntArray  # (O,) vertices per obstacle
    center: FloatArray  # (O, 2) centre of the bounding circle
    outer: FloatArray  # (O,) bounding (circum-)circle radius
    inner: FloatArray  # (O,) radius of a disc inside the polygon around ``center`` (0 if none)
    is_disc: BoolArray  # (O,) a regular polygon around a world disc


def _obstacles(world: PlanningWorld) -> _Obstacles:
    n_disc = len(world.discs)
    sides = world.disc_sides
    extra = list(world.polygons)
    k_max = max([sides] + [p.shape[0] for p in extra])
    O = n_disc + len(extra)
    verts = np.zeros((O, k_max, 2))
    count = np.zeros(O, dtype=np.intp)
    center = np.zeros((O, 2))
    outer = np.zeros(O)
    inner = np.zeros(O)
    if n_disc:
        verts[:n_disc, :sides] = regular_polygons(world.centers, world.radii, sides)
        verts[:n_disc, sides:] = verts[:n_disc, sides - 1 : sides]
        count[:n_disc] = sides
        center[:n_disc] = world.centers
        inner[:n_disc] = world.radii
        outer[:n_disc] = world.radii / math.cos(math.pi / sides)
    for i, p in enumerate(extra, start=n_disc):
        k = p.shape[0]
        verts[i, :k] = p
        verts[i, k:] = p[-1]
        count[i] = k
        center[i] = p.mean(axis=0)
        outer[i] = float(np.hypot(*(p - center[i]).T).max())
    is_disc = np.arange(O) < n_disc
    return _Obstacles(verts, count, center, outer, inner, is_disc)


def _inside_obstacles(points: FloatArray, obs: _Obstacles) -> BoolArray:
    """(N, O) True where a point lies strictly inside an obstacle polygon."""
    N, O = points.shape[0], obs.verts.shape[0]
    inside = np.zeros((N, O), dtype=bool)
    if N == 0 or O == 0:
        return inside
    d = points[:, None, :] - obs.center[None]
    cand = np.hypot(d[..., 0], d[..., 1]) < obs.outer[None] - TOL
    pi, oi = np.nonzero(cand)
    if pi.size:
        inside[pi, oi] = _inside_pairs(points[pi], oi, obs)
    return inside


def _edges_of(oi: IntArray, obs: _Obstacles) -> tuple[FloatArray, FloatArray, BoolArray]:
    """Edges (C, K, 2) start/end of obstacles ``oi`` and the mask of real (unpadded) edges."""
    a = obs.verts[oi]
    b = np.roll(a, -1, axis=1)
    b[np.arange(b.shape[0]), obs.count[oi] - 1] = a[:, 0]
    valid = np.arange(a.shape[1])[None, :] < obs.count[oi][:, None]
    return a, b, valid


def _inside_pairs(points: FloatArray, oi: IntArray, obs: _Obstacles) -> BoolArray:
    """Point i strictly inside obstacle ``oi[i]`` (more than TOL from its boundary)."""
    a, b, valid = _edges_of(oi, obs)
    e = b - a
    p = points[:, None, :]
    le = np.hypot(e[..., 0], e[..., 1])
    side = cross2(e, p - a) / np.where(le > 0.0, le, 1.0)
    # Disc polygons are convex (CCW): inside = left of every edge.
    conv_inside = np.all((side > TOL) | ~valid, axis=1)
    straddle = ((a[..., 1] > p[..., 1]) != (b[..., 1] > p[..., 1])) & valid
    dy = np.where(e[..., 1] != 0.0, e[..., 1], 1.0)
    x_at = a[..., 0] + (p[..., 1] - a[..., 1]) * e[..., 0] / dy
    odd = (np.count_nonzero(straddle & (p[..., 0] < x_at), axis=1) % 2) == 1
    dist_edge = np.where(valid, point_segment_distance(p, a, b), np.inf).min(axis=1)
    inside: NDArray[np.bool_] = np.where(obs.is_disc[oi], conv_inside, odd & (dist_edge > TOL))
    return inside


def _blocked(
    A: FloatArray,
    B: FloatArray,
    obs: _Obstacles,
    disc_only: BoolArray | None = None,
    hint: IntArray | None = None,
) -> BoolArray:
    """(S,) True where segment A-B enters the interior of some obstacle polygon.

    ``disc_only`` (S, O) marks (segment, obstacle) pairs tested against the exact disc instead
    of its polygon (a start or goal inside the thin ring between them). ``hint`` (S, K) lists
    obstacles likely to block each segment (those nearest its end points): they are tested
    first, and only the segments they leave free are tested against every obstacle.
    """
    S, O = A.shape[0], obs.verts.shape[0]
    blocked = np.zeros(S, dtype=bool)
    if S == 0 or O == 0:
        return blocked
    if hint is not None and hint.size:
        si = np.repeat(np.arange(S), hint.shape[1])
        oi = hint.ravel()
        _mark_blocked(A, B, si, oi, obs, disc_only, blocked)
    rest = np.flatnonzero(~blocked)
    if rest.size == 0:
        return blocked
    # Cheap pass over all obstacles: distance from the centre to the segment's LINE. Beyond
    # the bounding radius the obstacle cannot be touched, whatever the segment's extent.
    Ar, Br = A[rest], B[rest]
    abx = (Br[:, 0] - Ar[:, 0])[:, None]
    aby = (Br[:, 1] - Ar[:, 1])[:, None]
    lab = np.hypot(abx, aby)
    lab = np.where(lab > 0.0, lab, 1.0)
    apx = obs.center[None, :, 0] - Ar[:, 0][:, None]
    apy = obs.center[None, :, 1] - Ar[:, 1][:, None]
    near = np.abs(abx * apy - aby * apx) < (obs.outer[None] - TOL) * lab
    ri, oi = np.nonzero(near)
    _mark_blocked(A, B, rest[ri], oi, obs, disc_only, blocked)
    return blocked


def _mark_blocked(
    A: FloatArray,
    B: FloatArray,
    si: IntArray,
    oi: IntArray,
    obs: _Obstacles,
    disc_only: BoolArray | None,
    blocked: BoolArray,
) -> None:
    """Exact test of the (segment si, obstacle oi) pairs; sets ``blocked[si]`` on a hit."""
    if si.size == 0:
        return
    d = point_segment_distance(obs.center[oi], A[si], B[si])
    hit_inner = d < obs.inner[oi] - TOL
    blocked[si[hit_inner]] = True
    ring = (d < obs.outer[oi] - TOL) & ~hit_inner & ~blocked[si]
    if disc_only is not None:
        ring &= ~disc_only[si, oi]
    si, oi = si[ring], oi[ring]
    if si.size == 0:
        return
    generic = ~obs.is_disc[oi]
    reg = np.flatnonzero(~generic)
    if reg.size:
        hit, exact = _ring_hits_regular(A[si[reg]], B[si[reg]], oi[reg], obs)
        blocked[si[reg][hit & exact]] = True
        generic[reg[~exact]] = True
    si, oi = si[generic], oi[generic]
    if si.size == 0:
        return
    a, b, valid = _edges_of(oi, obs)
    sa = A[si][:, None, :]
    sb = B[si][:, None, :]
    cross = (segments_cross(sa, sb, a, b) & valid).any(axis=1)
    # No proper crossing: the segment is wholly inside or wholly outside; test its midpoint.
    mid_in = _inside_pairs(0.5 * (A[si] + B[si]), oi, obs)
    blocked[si[cross | mid_in]] = True


def _ring_hits_regular(
    A: FloatArray, B: FloatArray, oi: IntArray, obs: _Obstacles
) -> tuple[BoolArray, BoolArray]:
    """O(1) test for segments passing a regular polygon at a centre distance in [r, R).

    When the point of the segment closest to the centre lies strictly inside the segment,
    the segment's LINE passes at that same distance, outside the inscribed disc: at most one
    vertex v (the one nearest in angle to the closest point Q) lies beyond the line, and the
    line's chord through the polygon runs between the two edges at v. The segment is blocked
    when its extent along the line overlaps that chord by more than TOL. Returns (hit, exact):
    where the closest point is an end point the answer is not exact and the caller tests the
    polygon's edges instead.
    """
    c = obs.center[oi]
    r = obs.inner[oi]
    R = obs.outer[oi]
    n = obs.count[oi].astype(float)
    step = 2.0 * np.pi / n
    ab = B - A
    L = np.hypot(ab[:, 0], ab[:, 1])
    u = ab / np.where(L > 0.0, L, 1.0)[:, None]
    # Closest point of the LINE to the centre, and its polar angle about the centre.
    tq = ((c - A) * u).sum(axis=1)
    Q = A + tq[:, None] * u
    qc = Q - c
    dq = np.hypot(qc[:, 0], qc[:, 1])
    phi = np.arctan2(qc[:, 1], qc[:, 0])
    k = np.round(phi / step)
    theta_v = k * step  # vertex k lies at angle k * step (see geometry2d.regular_polygons)
    beyond = R * np.cos(theta_v - phi) > dq + TOL
    # Edge normals at v: theta_v -/+ step / 2; where does the line cross those edge lines?
    tau = []
    for sgn in (-1.0, 1.0):
        ang = theta_v + sgn * step / 2.0
        ne = np.stack([np.cos(ang), np.sin(ang)], axis=1)
        un = (u * ne).sum(axis=1)
        off = (qc * ne).sum(axis=1)
        tau.append((r - off) / np.where(np.abs(un) > 1e-300, un, 1e-300))
    lo = np.minimum(tau[0], tau[1])
    hi = np.maximum(tau[0], tau[1])
    # Segment extent along the line, measured from Q.
    sa = -tq
    sb = L - tq
    overlap = np.minimum(sb, hi) - np.maximum(sa, lo)
    exact = (tq > 0.0) & (tq < L) & (dq >= r - TOL)
    return beyond & (overlap > TOL), exact


def _tangent_at(p: FloatArray, prev: FloatArray, nxt: FloatArray, other: FloatArray) -> BoolArray:
    """Line p-other leaves both polygon neighbours of vertex p on the same side (or on it)."""
    d = other - p
    ld = np.hypot(d[..., 0], d[..., 1])
    ld = np.where(ld > 0.0, ld, 1.0)
    s1 = cross2(d, prev - p) / ld
    s2 = cross2(d, nxt - p) / ld
    return ~(((s1 > TOL) & (s2 < -TOL)) | ((s1 < -TOL) & (s2 > TOL)))


def _bitangent_pairs(
    p: FloatArray,
    prev: FloatArray,
    nxt: FloatArray,
    oidx: IntArray,
    vidx: IntArray,
    is_disc: BoolArray,
    sides: int,
) -> tuple[IntArray, IntArray]:
    """Node pairs (i < j by construction, no duplicates) tangent at both ends.

    Disc polygons all share one orientation, so the supporting-line directions at vertex k are
    the same double cone for every disc (edge directions k-1 -> k and k -> k+1); with an even
    number of sides vertex k and k + sides/2 share it. A line direction fixes the cone, so a
    bitangent pair can only join vertices of the same class ``k mod sides/2``: pairs are formed
    inside each class (a sixth of all pairs for 12 sides). Polygon edges are added as such.
    Vertices of extra polygons (and every vertex for odd ``sides``) get the generic test against
    all nodes.
    """
    V = p.shape[0]
    us: list[IntArray] = []
    vs: list[IntArray] = []
    generic = ~is_disc
    if sides % 2 == 0:
        half = sides // 2
        dn = np.flatnonzero(is_disc)
        cls = vidx[dn] % half
        step = 2.0 * np.pi / sides
        for c in range(half):
            g = dn[cls == c]
            if g.size < 2:
                continue
            # Edge directions at vertex c of a CCW regular polygon (vertex k at angle k*step).
            t1 = c * step + np.pi / 2.0 - step / 2.0
            t2 = c * step + np.pi / 2.0 + step / 2.0
            gx, gy = p[g, 0], p[g, 1]
            dx = gx[None, :] - gx[:, None]
            dy = gy[None, :] - gy[:, None]
            ld = np.hypot(dx, dy)
            s1 = (np.cos(t1) * dy - np.sin(t1) * dx) / np.where(ld > 0, ld, 1.0)
            s2 = (np.cos(t2) * dy - np.sin(t2) * dx) / np.where(ld > 0, ld, 1.0)
            # Inside the double cone between the two edge directions: opposite signs.
            ok = ~(((s1 > TOL) & (s2 > TOL)) | ((s1 < -TOL) & (s2 < -TOL)))
            ok &= oidx[g][:, None] != oidx[g][None, :]
            ii, jj = np.nonzero(np.triu(ok, 1))
            us.append(g[ii])
            vs.append(g[jj])
        # Polygon edges between surviving consecutive vertices of the same disc polygon.
        key = oidx[dn] * sides + vidx[dn]
        pos = np.full(int(oidx.max(initial=0) + 1) * sides, -1, dtype=np.intp)
        pos[key] = dn
        nxt_key = oidx[dn] * sides + (vidx[dn] + 1) % sides
        nb = pos[nxt_key]
        has = nb >= 0
        us.append(dn[has])
        vs.append(nb[has])
    else:
        generic = np.ones(V, dtype=bool)
    gen = np.flatnonzero(generic)
    if gen.size:
        # Generic pairs (g, x): x not generic, or x generic with x > g (no duplicates).
        gi = np.repeat(gen, V)
        xj = np.tile(np.arange(V), gen.size)
        keep = (~generic[xj]) | (xj > gi)
        gi, xj = gi[keep], xj[keep]
        ok = _tangent_at(p[gi], prev[gi], nxt[gi], p[xj]) & _tangent_at(
            p[xj], prev[xj], nxt[xj], p[gi]
        )
        us.append(gi[ok])
        vs.append(xj[ok])
    if not us:
        return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
    return np.concatenate(us), np.concatenate(vs)


@dataclass(frozen=True)
class VisibilityGraph:
    """The graph the planner searched (for drawing and tests)."""

    nodes: FloatArray  # (V + 2, 2): obstacle vertices, then start, then goal
    edges: IntArray  # (E, 2)


def visibility_route(
    world: PlanningWorld, start: FloatArray, goal: FloatArray
) -> tuple[FloatArray, VisibilityGraph]:
    """Shortest polyline from ``start`` to ``goal`` around the obstacle polygons.

    Raises ``NoPathError("unreachable", ...)`` when the goal cannot be reached.
    """
    obs = _obstacles(world)
    O = obs.verts.shape[0]
    # Candidate nodes: convex vertices of every obstacle.
    vi_list, oi_list = [], []
    for o in range(O):
        k = int(obs.count[o])
        vi_list.append(np.arange(k))
        oi_list.append(np.full(k, o))
    if O:
        vidx = np.concatenate(vi_list)
        oidx = np.concatenate(oi_list)
        kk = obs.count[oidx]
        p = obs.verts[oidx, vidx]
        prev = obs.verts[oidx, (vidx - 1) % kk]
        nxt = obs.verts[oidx, (vidx + 1) % kk]
        convex = cross2(p - prev, nxt - p) > 0.0
        ok = convex & world.inside_bounds(p, tol=-TOL)
        ok &= ~_inside_obstacles(p, obs).any(axis=1)
        p, prev, nxt, oidx, vidx = p[ok], prev[ok], nxt[ok], oidx[ok], vidx[ok]
    else:
        p = prev = nxt = np.zeros((0, 2))
        oidx = vidx = np.zeros(0, dtype=np.intp)
    V = p.shape[0]
    nodes = np.vstack([p, start[None], goal[None]])

    # Vertex-vertex candidates: bitangent at both ends.
    i, j = _bitangent_pairs(p, prev, nxt, oidx, vidx, obs.is_disc[oidx], world.disc_sides)
    # A start or goal inside the ring between a disc and its polygon sees through that ring
    # (tested against the disc) and may join any vertex of that polygon.
    ring_in = np.zeros((2, O), dtype=bool)
    if O:
        ring_in = _inside_obstacles(nodes[V:], obs) & obs.is_disc[None]
    # Start/goal to every vertex (tangent at the vertex end), and start-goal.
    ends = np.array([V, V + 1])
    ei = np.repeat(ends, V)
    ej = np.tile(np.arange(V), 2)
    tan = _tangent_at(p[ej], prev[ej], nxt[ej], nodes[ei])
    if ring_in.any():
        tan |= ring_in[ei - V, oidx[ej]]
    ei, ej = ei[tan], ej[tan]
    u = np.concatenate([i, ei, [V]])
    v = np.concatenate([j, ej, [V + 1]])
    A, B = nodes[u], nodes[v]
    disc_only = None
    if ring_in.any():
        disc_only = np.zeros((u.size, O), dtype=bool)
        disc_only |= (u == V)[:, None] & ring_in[0][None]
        disc_only |= (u == V + 1)[:, None] & ring_in[1][None]
        disc_only |= (v == V + 1)[:, None] & ring_in[1][None]
    # Obstacles nearest each node (by gap to their bounding circle) block most segments from
    # it: test those first.
    hint = None
    k_hint = min(3, O - 1)
    if k_hint > 0:
        dn = np.hypot(*(nodes[:, None, :] - obs.center[None]).transpose(2, 0, 1)) - obs.outer
        dn[np.arange(V), oidx] = np.inf  # a vertex's own polygon does not block its tangents
        near_obs = np.argpartition(dn, k_hint - 1, axis=1)[:, :k_hint]
        hint = np.concatenate([near_obs[u], near_obs[v]], axis=1)
    free = ~_blocked(A, B, obs, disc_only, hint)
    u, v = u[free], v[free]
    w = np.hypot(*(nodes[u] - nodes[v]).T) + 1e-15
    n = V + 2
    G = coo_matrix((w, (u, v)), shape=(n, n)).tocsr()
    dist, pred = dijkstra(G, directed=False, indices=V, return_predecessors=True)
    graph = VisibilityGraph(nodes=nodes, edges=np.stack([u, v], axis=1))
    if not np.isfinite(dist[V + 1]):
        raise NoPathError(
            "unreachable",
            "the goal cannot be reached: the inflated obstacles close every way to it "
            "(move the goal, or reduce the margins in the obstacle config)",
        )
    route = [V + 1]
    while route[-1] != V:
        route.append(int(pred[route[-1]]))
    return nodes[route[::-1]], graph
