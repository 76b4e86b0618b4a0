"""Smoothing: shortcut a planned path where the shortcut is free, then round its corners.

1. Shortcuts (greedy, farthest first): from each kept waypoint jump to the farthest later
   waypoint whose straight segment keeps ``min(min_clearance, clearance of the part it
   replaces)``; so a shortcut never brings the path closer to an obstacle than the floor asked
   for, or than the original already came there.
2. Turning radius: an Ackermann car follows a corner of deflection ``theta`` on an arc of
   radius ``R`` that starts ``R tan(theta / 2)`` before the corner and ends as far after it.
   A corner is drivable when those tangent lengths fit on its two segments (shared with the
   neighbouring corners). With ``fillet=True`` every drivable corner whose arc stays clear is
   replaced by the arc (sampled every ``arc_step`` metres). Corners that cannot be rounded are
   listed in the result with the reason (segments too short for the radius, a reversal, or
   an arc that would hit an obstacle): the follower must manoeuvre there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from navigation.path import Path
from navigation.planner import make_path
from navigation.world import PlanningWorld

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class SmoothResult:
    """The smoothed path and what could not be made drivable.

    ``turning_ok`` is True when every corner of ``path`` is rounded to at least the minimum
    turning radius (or no radius was asked for). ``tight_corners`` holds, for each corner that
    is still sharp, its position (x, y) and the reason; ``message`` sums it up.
    """

    path: Path
    turning_ok: bool
    message: str
    tight_corners: tuple[tuple[float, float, str], ...] = ()
    shortcuts: int = 0


def shortcut(
    world: PlanningWorld, xy: FloatArray, min_clearance: float = 0.0
) -> tuple[FloatArray, int]:
    """Greedy shortcutting of a polyline (M, 2); returns the new polyline and the number of
    waypoints removed."""
    p = np.asarray(xy, dtype=float).reshape(-1, 2)
    m = p.shape[0]
    if m <= 2:
        return p.copy(), 0
    seg_c = world.segment_clearance(p[:-1], p[1:])
    keep = [0]
    i = 0
    while i < m - 1:
        js = np.arange(i + 2, m)
        best = i + 1
        if js.size:
            # Floor for jumping i -> j: the smaller of the asked floor and the clearance of the
            # replaced stretch i .. j (what the original path already allowed there).
            replaced = np.minimum.accumulate(seg_c[i:])[js - i - 1]
            floor = np.minimum(min_clearance, replaced)
            c = world.segment_clearance(np.repeat(p[i][None], js.size, axis=0), p[js])
            ok = (c >= floor - 1e-12) & (c > -1e-9)
            if ok.any():
                best = int(js[np.flatnonzero(ok)[-1]])
        keep.append(best)
        i = best
    return p[keep], m - len(keep)


def _corner_geometry(p: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    seg = np.diff(p, axis=0)
    lengths = np.hypot(seg[:, 0], seg[:, 1])
    unit = seg / lengths[:, None]
    cosang = np.clip((unit[:-1] * unit[1:]).sum(axis=1), -1.0, 1.0)
    theta = np.arccos(cosang)  # deflection at inner vertices 1..M-2
    return lengths, unit, theta


def smooth_path(
    path: Path,
    world: PlanningWorld,
    min_turn_radius: float | None = None,
    *,
    min_clearance: float = 0.0,
    fillet: bool = True,
    shortcuts: bool = True,
    arc_step: float = 0.05,
    goal_heading: float | None = None,
) -> SmoothResult:
    """Shortcut ``path`` in ``world`` and round its corners to ``min_turn_radius`` (m).

    ``goal_heading`` defaults to the heading of the path's last waypoint; ``shortcuts=False``
    only rounds the corners.
    """
    if min_turn_radius is not None and not (
        math.isfinite(min_turn_radius) and min_turn_radius > 0.0
    ):
        raise ValueError(f"min_turn_radius must be a number > 0, got {min_turn_radius!r}")
    if not (math.isfinite(arc_step) and arc_step > 0.0):
        raise ValueError(f"arc_step must be > 0, got {arc_step!r}")
    gh = float(path.waypoints[-1, 2]) if goal_heading is None else goal_heading
    if shortcuts:
        p, removed = shortcut(world, path.xy, min_clearance)
    else:
        p, removed = path.xy.copy(), 0
    name = f"{path.planner}+smoothed"
    if min_turn_radius is None or p.shape[0] <= 2:
        return SmoothResult(make_path(world, p, name, gh), True, "no corners to round", (), removed)

    R = min_turn_radius
    lengths, unit, theta = _corner_geometry(p)
    with np.errstate(over="ignore"):
        t = R * np.tan(theta / 2.0)  # tangent length per inner vertex
    t = np.where(theta >= math.pi - 1e-9, np.inf, t)
    t_full = np.concatenate([[0.0], t, [0.0]])
    seg_need = t_full[:-1] + t_full[1:]
    seg_ok = seg_need <= lengths + 1e-12
    corner_ok = seg_ok[:-1] & seg_ok[1:]  # both segments of the corner have room
    tight: list[tuple[float, float, str]] = []
    out: list[FloatArray] = [p[:1]]
    floor_total = min(min_clearance, world.path_clearance(p))
    for k in range(1, p.shape[0] - 1):
        v = p[k]
        th = float(theta[k - 1])
        if th < 1e-9:
            out.append(v[None])
            continue
        if not corner_ok[k - 1]:
            why = (
                "reversal"
                if th >= math.pi - 1e-9
                else f"segments too short for radius {R:.2f} m "
                f"(deflection {math.degrees(th):.0f} deg)"
            )
            tight.append((float(v[0]), float(v[1]), why))
            out.append(v[None])
            continue
        if not fillet:
            out.append(v[None])
            continue
        u_in, u_out = unit[k - 1], unit[k]
        tk = float(t[k - 1])
        a = v - tk * u_in
        b = v + tk * u_out
        # Arc centre: R along the inward normal of the incoming segment, turning side.
        turn = math.copysign(1.0, u_in[0] * u_out[1] - u_in[1] * u_out[0])
        n_in = turn * np.array([-u_in[1], u_in[0]])
        c = a + R * n_in
        a0 = math.atan2(a[1] - c[1], a[0] - c[0])
        n = max(2, int(math.ceil(R * th / arc_step)) + 1)
        ang = a0 + turn * np.linspace(0.0, th, n)
        arc = c + R * np.stack([np.cos(ang), np.sin(ang)], axis=1)
        arc[0], arc[-1] = a, b
        if world.path_clearance(np.vstack([out[-1][-1:], arc])) >= floor_total - 1e-9:
            out.append(arc)
        else:
            tight.append((float(v[0]), float(v[1]), "the rounding arc would hit an obstacle"))
            out.append(v[None])
    out.append(p[-1:])
    xy = np.vstack(out)
    new = make_path(world, xy, name, gh)
    if tight:
        msg = (
            f"{len(tight)} corner(s) tighter than the {R:.2f} m turning radius: "
            + "; ".join(f"({x:.2f}, {y:.2f}) {why}" for x, y, why in tight)
            + " - the car must manoeuvre (back and forth) there"
        )
    else:
        msg = f"every corner rounded to radius {R:.2f} m"
    return SmoothResult(new, not tight, msg, tuple(tight), removed)
