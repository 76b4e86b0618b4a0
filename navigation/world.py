"""The world the planners see: inflated obstacle discs and polygons inside arena bounds.

The configuration space of the car is approximated by a disc-shaped car: every obstacle is grown
by the car's radius (and the landmarks by a margin that grows with their uncertainty), the arena
walls are moved in by the car's radius, and the car's centre is then planned as a point. A
:class:`PlanningWorld` holds those already-inflated obstacles and answers clearance queries in
numpy, vectorised over points and segments, for the planners, the smoothing pass and the tests.

A world is cheap to build (``world_from_map`` is a few array operations), so the loop rebuilds it
from the newest map every step and checks the current path against it with
:func:`path_is_clear`.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from navigation.geometry2d import (
    TOL,
    as_ccw_polygon,
    offset_polygon,
    point_segment_distance,
    polygon_is_simple,
    polygon_signed_distance,
    regular_polygons,
    segments_polygon_clearance,
)
from navigation.path import Path
from slam.snapshot import MapSnapshot

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

log = logging.getLogger(__name__)

Bounds = tuple[float, float, float, float]


@dataclass(frozen=True, eq=False)
class Disc:
    """An inflated obstacle disc: the car's centre must stay outside it."""

    center: FloatArray
    radius: float

    def __post_init__(self) -> None:
        c = np.asarray(self.center, dtype=float).reshape(-1)
        if c.shape != (2,) or not np.all(np.isfinite(c)):
            raise ValueError(f"Disc center must be 2 finite numbers, got {self.center!r}")
        if not (math.isfinite(self.radius) and self.radius > 0.0):
            raise ValueError(f"Disc radius must be finite and > 0, got {self.radius!r}")
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "radius", float(self.radius))


@dataclass(frozen=True)
class ObstacleConfig:
    """How map landmarks and extra obstacles become planning obstacles.

    A landmark's disc radius is ``stand_radius + car_radius + margin + k_sigma * s`` where ``s``
    is the 1-sigma major semi-axis of its position covariance (sqrt of the largest eigenvalue;
    ``slam.ellipse.covariance_ellipse`` at 95 % is ``s * 2.448``, so ``k_sigma=2.448`` gives
    the 95 % ellipse's major semi-axis).
    Walls move in by ``car_radius``; extra polygons grow by ``car_radius``. ``polygon_sides`` is
    the number of sides of the regular polygons the visibility planner circumscribes around
    each disc (and the resolution of the rounded corners of grown polygons).
    """

    stand_radius: float = 0.10
    car_radius: float = 0.16
    margin: float = 0.03
    k_sigma: float = 2.0
    polygon_sides: int = 12

    def __post_init__(self) -> None:
        for name in ("stand_radius", "car_radius", "margin", "k_sigma"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"ObstacleConfig.{name} must be a finite number >= 0, got {v!r}")
        if self.stand_radius + self.car_radius + self.margin <= 0.0:
            raise ValueError(
                "ObstacleConfig: stand_radius + car_radius + margin must be > 0 "
                "(a landmark must occupy some space)"
            )
        if not (isinstance(self.polygon_sides, int) and 3 <= self.polygon_sides <= 64):
            raise ValueError(
                f"ObstacleConfig.polygon_sides must be an integer in 3..64, "
                f"got {self.polygon_sides!r}"
            )


def _as_bounds(bounds: ArrayLike) -> Bounds:
    b = np.asarray(bounds, dtype=float).reshape(-1)
    if b.shape != (4,) or not np.all(np.isfinite(b)):
        raise ValueError(
            f"bounds must be 4 finite numbers (xmin, ymin, xmax, ymax), got {bounds!r}"
        )
    xmin, ymin, xmax, ymax = (float(v) for v in b)
    if not (xmax > xmin and ymax > ymin):
        raise ValueError(f"bounds must have xmax > xmin and ymax > ymin, got {tuple(b)}")
    return (xmin, ymin, xmax, ymax)


@dataclass(frozen=True, eq=False)
class PlanningWorld:
    """Already-inflated obstacles in the map frame.

    ``bounds`` (xmin, ymin, xmax, ymax) is the region the car's centre may occupy (walls already
    moved in); ``discs`` and ``polygons`` (CCW (K, 2) arrays) are already grown by the car's
    need. ``disc_sides``: sides of the regular polygon circumscribing each disc for the
    visibility planner.

    Clearance is the signed distance to the nearest obstacle boundary or wall: positive in free
    space, zero on a boundary, negative inside an obstacle or outside the bounds.
    """

    bounds: Bounds
    discs: Sequence[Disc] = ()
    polygons: Sequence[FloatArray] = ()
    disc_sides: int = 12
    centers: FloatArray = field(init=False, repr=False, compare=False)
    radii: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "bounds", _as_bounds(self.bounds))
        discs = tuple(d if isinstance(d, Disc) else Disc(*d) for d in self.discs)
        object.__setattr__(self, "discs", discs)
        polys = tuple(as_ccw_polygon(p, f"polygon {i}") for i, p in enumerate(self.polygons))
        object.__setattr__(self, "polygons", polys)
        if not (isinstance(self.disc_sides, int) and 3 <= self.disc_sides <= 64):
            raise ValueError(f"disc_sides must be an integer in 3..64, got {self.disc_sides!r}")
        centers = np.array([d.center for d in discs], dtype=float).reshape(-1, 2)
        radii = np.array([d.radius for d in discs], dtype=float)
        object.__setattr__(self, "centers", centers)
        object.__setattr__(self, "radii", radii)

    # --- shape helpers -------------------------------------------------------------------
    @property
    def polygon_margin(self) -> float:
        """How far the circumscribing polygons of the discs reach beyond the discs (max)."""
        if self.radii.size == 0:
            return 0.0
        return float(self.radii.max() * (1.0 / math.cos(math.pi / self.disc_sides) - 1.0))

    def disc_polygons(self) -> list[FloatArray]:
        """Each disc as the CCW regular polygon circumscribing it (``disc_sides`` sides)."""
        return list(regular_polygons(self.centers, self.radii, self.disc_sides))

    def inside_bounds(self, points: ArrayLike, tol: float = TOL) -> BoolArray:
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        xmin, ymin, xmax, ymax = self.bounds
        return (
            (p[:, 0] >= xmin - tol)
            & (p[:, 0] <= xmax + tol)
            & (p[:, 1] >= ymin - tol)
            & (p[:, 1] <= ymax + tol)
        )

    # --- clearance queries ---------------------------------------------------------------
    def wall_clearance(self, points: ArrayLike) -> FloatArray:
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        xmin, ymin, xmax, ymax = self.bounds
        return np.minimum(
            np.minimum(p[:, 0] - xmin, xmax - p[:, 0]), np.minimum(p[:, 1] - ymin, ymax - p[:, 1])
        )

    def disc_clearances(self, points: ArrayLike) -> FloatArray:
        """(N, D) signed distance of each point to each disc."""
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        d = p[:, None, :] - self.centers[None, :, :]
        return np.hypot(d[..., 0], d[..., 1]) - self.radii[None, :]

    def obstacle_clearance(self, points: ArrayLike) -> FloatArray:
        """(N,) signed distance to the nearest disc or polygon (walls not counted)."""
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        c = np.full(p.shape[0], np.inf)
        if self.radii.size:
            c = np.minimum(c, self.disc_clearances(p).min(axis=1))
        for poly in self.polygons:
            c = np.minimum(c, polygon_signed_distance(p, poly))
        return c

    def point_clearance(self, points: ArrayLike) -> FloatArray:
        """(N,) signed clearance of points: nearest obstacle or wall."""
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        return np.minimum(self.wall_clearance(p), self.obstacle_clearance(p))

    def segment_clearance(self, a: ArrayLike, b: ArrayLike) -> FloatArray:
        """(S,) smallest signed clearance along each segment a-b (exact for discs and walls)."""
        A = np.asarray(a, dtype=float).reshape(-1, 2)
        B = np.asarray(b, dtype=float).reshape(-1, 2)
        # Distance to a wall is linear along a segment, so its minimum is at an end point.
        c = np.minimum(self.wall_clearance(A), self.wall_clearance(B))
        if self.radii.size and A.shape[0]:
            c = np.minimum(c, self._segment_disc_clearance(A, B, c))
        for poly in self.polygons:
            c = np.minimum(c, segments_polygon_clearance(A, B, poly))
        return c

    def _segment_disc_clearance(self, A: FloatArray, B: FloatArray, cap: FloatArray) -> FloatArray:
        """Exact min over discs of the segment clearance where it is below ``cap`` (else >= cap).

        The distance from a centre to the midpoint, minus half the segment's length, bounds the
        distance to the segment from below; only discs whose bound beats the best clearance
        known so far (at the midpoint, or ``cap``) get the exact segment distance.
        """
        mid = 0.5 * (A + B)
        half = 0.5 * np.hypot(B[:, 0] - A[:, 0], B[:, 1] - A[:, 1])
        dx = self.centers[None, :, 0] - mid[:, 0][:, None]
        dy = self.centers[None, :, 1] - mid[:, 1][:, None]
        gap = np.sqrt(dx * dx + dy * dy) - self.radii[None, :]  # clearance of the midpoint
        ub = np.minimum(cap, gap.min(axis=1))
        si, di = np.nonzero(gap - half[:, None] < ub[:, None])
        out = np.full(A.shape[0], np.inf)
        if si.size == 0:
            return out
        d = point_segment_distance(self.centers[di], A[si], B[si]) - self.radii[di]
        rows, starts = np.unique(si, return_index=True)
        out[rows] = np.minimum.reduceat(d, starts)
        return out

    def path_clearance(self, xy: ArrayLike) -> float:
        """Smallest clearance along a polyline (M, 2)."""
        p = np.asarray(xy, dtype=float).reshape(-1, 2)
        if p.shape[0] == 1:
            return float(self.point_clearance(p)[0])
        return float(self.segment_clearance(p[:-1], p[1:]).min())


def path_is_clear(path: Path, world: PlanningWorld, min_clearance: float = 0.0) -> bool:
    """Does ``path`` still keep ``min_clearance`` in ``world`` (the newest map)?

    Cheap (one vectorised segment query), meant to run every control step.
    """
    return world.path_clearance(path.xy) >= min_clearance - TOL


def major_semi_axes(covs: ArrayLike) -> FloatArray:
    """1-sigma major semi-axis (sqrt of the largest eigenvalue) of each (N, 2, 2) covariance."""
    C = np.asarray(covs, dtype=float).reshape(-1, 2, 2)
    if not np.all(np.isfinite(C)):
        bad = np.flatnonzero(~np.all(np.isfinite(C), axis=(1, 2)))
        raise ValueError(f"landmark covariances {bad.tolist()} are not finite")
    sym = 0.5 * (C + np.transpose(C, (0, 2, 1)))
    lam = np.linalg.eigvalsh(sym)[:, -1]
    return np.sqrt(np.maximum(lam, 0.0))


def inflate_polygon(
    poly: ArrayLike, radius: float, sides: int, name: str = "polygon"
) -> FloatArray:
    """Grow a polygon by ``radius`` (conservatively, see ``geometry2d.offset_polygon``).

    If the offset folds over itself (a notch narrower than the car), the convex hull is grown
    instead: still conservative, and the notch is closed as the car could not enter it anyway.
    """
    p = as_ccw_polygon(poly, name)
    grown = offset_polygon(p, radius, sides)
    if polygon_is_simple(grown):
        return grown
    from scipy.spatial import ConvexHull

    log.warning("%s: inflated outline folds over itself; using its grown convex hull", name)
    hull = p[ConvexHull(p).vertices]
    return offset_polygon(as_ccw_polygon(hull, name), radius, sides)


def world_from_map(
    centers: ArrayLike,
    covs: ArrayLike,
    config: ObstacleConfig,
    bounds: ArrayLike,
    polygons: Sequence[ArrayLike] = (),
) -> PlanningWorld:
    """Build the planning world from the map's landmark means (N, 2) and covariances (N, 2, 2).

    Each landmark becomes a disc of radius ``stand + car + margin + k_sigma * major semi-axis``;
    the arena ``bounds`` (xmin, ymin, xmax, ymax) shrink by the car radius; each extra polygon
    grows by the car radius.
    """
    C = np.asarray(centers, dtype=float).reshape(-1, 2)
    if not np.all(np.isfinite(C)):
        raise ValueError("landmark centres must be finite")
    S = major_semi_axes(covs)
    if S.shape[0] != C.shape[0]:
        raise ValueError(f"got {C.shape[0]} landmark centres but {S.shape[0]} covariances")
    xmin, ymin, xmax, ymax = _as_bounds(bounds)
    r = config.car_radius
    if xmax - xmin <= 2.0 * r or ymax - ymin <= 2.0 * r:
        raise ValueError(f"arena {xmin, ymin, xmax, ymax} is too small for a car of radius {r} m")
    base = config.stand_radius + config.car_radius + config.margin
    discs = [Disc(c, base + config.k_sigma * s) for c, s in zip(C, S, strict=True)]
    grown = [
        inflate_polygon(p, r, config.polygon_sides, f"polygon {i}") for i, p in enumerate(polygons)
    ]
    return PlanningWorld(
        bounds=(xmin + r, ymin + r, xmax - r, ymax - r),
        discs=discs,
        polygons=grown,
        disc_sides=config.polygon_sides,
    )


def world_from_snapshot(
    snapshot: MapSnapshot,
    config: ObstacleConfig,
    bounds: ArrayLike,
    polygons: Sequence[ArrayLike] = (),
) -> PlanningWorld:
    """``world_from_map`` on a ``slam.snapshot.MapSnapshot`` (its landmark means and covs)."""
    return world_from_map(
        snapshot.landmark_means,
        snapshot.landmark_covs,
        config,
        bounds,
        polygons,
    )
