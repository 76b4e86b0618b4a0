"""Vectorised 2D primitives for planning: point/segment distances, crossings, polygons.

Everything broadcasts over leading dimensions, so a planner can test thousands of segments
against every obstacle edge in one call. Angle wrapping and SE(2) transforms live in
``slam.geometry``; this module only holds the segment and polygon primitives planning needs.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Distances below this (metres) count as touching, not crossing.
TOL = 1e-9


def cross2(u: FloatArray, v: FloatArray) -> FloatArray:
    """z component of the cross product of 2D vectors (broadcasting over leading axes)."""
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def point_segment_distance(p: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
    """Distance from points ``p`` to segments ``a``-``b`` (all (..., 2), broadcasting)."""
    abx = b[..., 0] - a[..., 0]
    aby = b[..., 1] - a[..., 1]
    apx = p[..., 0] - a[..., 0]
    apy = p[..., 1] - a[..., 1]
    den = abx * abx + aby * aby
    t = (apx * abx + apy * aby) / np.where(den > 0.0, den, 1.0)
    t = np.clip(t, 0.0, 1.0)
    return np.hypot(apx - t * abx, apy - t * aby)


def segments_cross(
    a: FloatArray, b: FloatArray, c: FloatArray, d: FloatArray, tol: float = TOL
) -> BoolArray:
    """True where segment a-b and segment c-d cross properly (each strictly splits the other).

    Side tests use signed distances (metres) with tolerance ``tol``: segments that only touch
    at an end point, or run along each other, do not cross.
    """
    ab = b - a
    cd = d - c
    lab = np.hypot(ab[..., 0], ab[..., 1])
    lcd = np.hypot(cd[..., 0], cd[..., 1])
    lab = np.where(lab > 0.0, lab, 1.0)
    lcd = np.where(lcd > 0.0, lcd, 1.0)
    s_c = cross2(ab, c - a) / lab
    s_d = cross2(ab, d - a) / lab
    s_a = cross2(cd, a - c) / lcd
    s_b = cross2(cd, b - c) / lcd
    return (((s_c > tol) & (s_d < -tol)) | ((s_c < -tol) & (s_d > tol))) & (
        ((s_a > tol) & (s_b < -tol)) | ((s_a < -tol) & (s_b > tol))
    )


def segment_segment_distance(
    a: FloatArray, b: FloatArray, c: FloatArray, d: FloatArray
) -> FloatArray:
    """Distance between segments a-b and c-d (0 where they cross), broadcasting."""
    dist = np.minimum(
        np.minimum(point_segment_distance(a, c, d), point_segment_distance(b, c, d)),
        np.minimum(point_segment_distance(c, a, b), point_segment_distance(d, a, b)),
    )
    return np.where(segments_cross(a, b, c, d, tol=0.0), 0.0, dist)


def polygon_area(poly: ArrayLike) -> float:
    """Signed area (positive when counter-clockwise)."""
    p = np.asarray(poly, dtype=float)
    q = np.roll(p, -1, axis=0)
    return 0.5 * float(np.sum(p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]))


def as_ccw_polygon(poly: ArrayLike, name: str = "polygon") -> FloatArray:
    """Validate a simple polygon (K >= 3 finite vertices, non-zero area); return it CCW."""
    p = np.asarray(poly, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 3:
        raise ValueError(f"{name} must be a (K, 2) array with K >= 3 vertices, got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} has non-finite vertices")
    if np.allclose(p[0], p[-1]):
        p = p[:-1]
        if p.shape[0] < 3:
            raise ValueError(f"{name} needs at least 3 distinct vertices")
    area = polygon_area(p)
    if abs(area) < 1e-12:
        raise ValueError(f"{name} has zero area")
    return p.copy() if area > 0 else p[::-1].copy()


def polygon_edges(poly: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Start and end points of each polygon edge, (K, 2) each."""
    return poly, np.roll(poly, -1, axis=0)


def points_in_polygon(points: FloatArray, poly: FloatArray) -> BoolArray:
    """Crossing-number test for (N, 2) points against one polygon (boundary undefined)."""
    a, b = polygon_edges(poly)
    px = points[:, None, 0]
    py = points[:, None, 1]
    straddle = (a[None, :, 1] > py) != (b[None, :, 1] > py)
    dy = b[None, :, 1] - a[None, :, 1]
    x_at = a[None, :, 0] + (py - a[None, :, 1]) * (b[None, :, 0] - a[None, :, 0]) / np.where(
        dy != 0.0, dy, 1.0
    )
    hits = straddle & (px < x_at)
    odd: NDArray[np.bool_] = (np.count_nonzero(hits, axis=1) % 2) == 1
    return odd


def polygon_signed_distance(points: FloatArray, poly: FloatArray) -> FloatArray:
    """Signed distance from (N, 2) points to a polygon: negative inside, positive outside."""
    a, b = polygon_edges(poly)
    d = point_segment_distance(points[:, None, :], a[None], b[None]).min(axis=1)
    signed: FloatArray = np.where(points_in_polygon(points, poly), -d, d)
    return signed


def segments_polygon_clearance(a: FloatArray, b: FloatArray, poly: FloatArray) -> FloatArray:
    """Clearance of segments a-b (S, 2) from a polygon.

    The distance between the segment and the polygon when it stays outside; negative when it
    enters the interior (its magnitude is then a lower bound of the penetration depth).
    """
    pa, pb = polygon_edges(poly)
    A = a[:, None, :]
    B = b[:, None, :]
    dist = segment_segment_distance(A, B, pa[None], pb[None]).min(axis=1)
    crossing = segments_cross(A, B, pa[None], pb[None]).any(axis=1)
    mid = 0.5 * (a + b)
    sd = polygon_signed_distance(np.concatenate([a, b, mid]), poly).reshape(3, -1)
    depth = np.max(-sd, axis=0)
    inside = crossing | (depth > TOL)
    clearance: FloatArray = np.where(inside, -np.maximum(depth, TOL * 10.0), dist)
    return clearance


def offset_polygon(poly: FloatArray, radius: float, sides: int) -> FloatArray:
    """Grow a CCW polygon by ``radius`` (Minkowski sum with a disc), conservatively.

    Edges move out by ``radius``; each convex corner becomes a chain of segments circumscribing
    the rounding arc (pieces of at most ``2 pi / sides``), so the result contains the exact
    Minkowski sum; reflex corners become the intersection of their offset edges (exact).
    Valid while the offset does not fold over itself (the caller checks with
    :func:`polygon_is_simple`).
    """
    if radius <= 0.0:
        return poly.copy()
    k = poly.shape[0]
    out: list[FloatArray] = []
    for i in range(k):
        v = poly[i]
        e_in = v - poly[i - 1]
        e_out = poly[(i + 1) % k] - v
        n_in = np.array([e_in[1], -e_in[0]]) / np.hypot(*e_in)
        n_out = np.array([e_out[1], -e_out[0]]) / np.hypot(*e_out)
        turn = float(cross2(e_in, e_out))
        a1 = np.arctan2(n_in[1], n_in[0])
        phi = float(np.arctan2(cross2(n_in, n_out), np.dot(n_in, n_out)))
        if turn > 0.0 and phi > 1e-12:
            m = max(1, int(np.ceil(phi / (2.0 * np.pi / sides) - 1e-9)))
            delta = phi / m
            ang = a1 + (np.arange(m) + 0.5) * delta
            rr = radius / np.cos(delta / 2.0)
            out.extend(v + rr * np.stack([np.cos(ang), np.sin(ang)], axis=1))
        else:
            s = n_in + n_out
            den = 1.0 + float(np.dot(n_in, n_out))
            out.append(v + radius * s / den if den > 1e-9 else v + radius * n_in)
    return np.asarray(out)


def polygon_is_simple(poly: FloatArray) -> bool:
    """True if no two non-adjacent edges of the polygon cross or touch."""
    k = poly.shape[0]
    a, b = polygon_edges(poly)
    i, j = np.triu_indices(k, k=2)
    keep = ~((i == 0) & (j == k - 1))
    i, j = i[keep], j[keep]
    if i.size == 0:
        return True
    d = segment_segment_distance(a[i], b[i], a[j], b[j])
    return bool(np.all(d > TOL)) and polygon_area(poly) > 0.0


def regular_polygons(centers: ArrayLike, radii: ArrayLike, sides: int) -> FloatArray:
    """(N, sides, 2): for each disc (centre, radius) the CCW regular polygon CIRCUMSCRIBING it.

    Vertex k lies at angle ``2 pi k / sides`` and distance ``radius / cos(pi / sides)`` from
    the centre (the visibility planner relies on that placement).
    """
    c = np.asarray(centers, dtype=float).reshape(-1, 2)
    rr = np.asarray(radii, dtype=float).reshape(-1) / np.cos(np.pi / sides)
    ang = 2.0 * np.pi * np.arange(sides) / sides
    unit = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    polygons: FloatArray = c[:, None, :] + rr[:, None, None] * unit[None]
    return polygons


def regular_polygon(center: ArrayLike, radius: float, sides: int) -> FloatArray:
    """The CCW regular polygon circumscribing one disc (see :func:`regular_polygons`)."""
    polygon: FloatArray = regular_polygons(center, [radius], sides)[0]
    return polygon
