"""A QR tag's pose from its four corners, range and bearing in base_link, and a pose fix.

Corners are *undistorted* pixel coordinates (``CameraModel.undistort_pixels``) in the symbol
order TL, TR, BR, BL. ``cv2.solvePnP(..., SOLVEPNP_IPPE_SQUARE)`` wants the object points

    TL (-s/2, +s/2, 0), TR (+s/2, +s/2, 0), BR (+s/2, -s/2, 0), BL (-s/2, -s/2, 0)

so the tag frame has x to the right of the printed face (as a viewer sees it), y up and z out of
the printed face, towards the viewer. The solution gives ``p_optical = R_ot @ p_tag + t_ot``;
``t_ot`` is the tag centre in the camera's optical frame (z forward, x right, y down).

Range and bearing (ours)
------------------------
With the mounting ``(R_bo, t_bo) = CameraMounting.transform(pan, tilt)`` the tag centre in
base_link is ``p = R_bo @ t_ot + t_bo``. The *sensor origin* is the optical centre projected to
the ground, ``o = (t_bo.x, t_bo.y)`` (``Observation.sensor_offset``), and

    range   = hypot(p.x - o.x, p.y - o.y)          (planar: the ground-plane distance)
    bearing = atan2(p.y - o.y, p.x - o.x)          (counter-clockwise from base_link x)
    facing  = atan2(n.y, n.x),  n = R_bo @ R_ot[:, 2]   (yaw of the printed face's normal)

The 3D distance ``|t_ot|`` is longer than the planar range whenever the camera and the tag
centre are at different heights: ``range = sqrt(|t_ot|^2 - dz^2)`` with ``dz = p.z - t_bo.z``.

The report's formulas, beside ours
----------------------------------
The report estimates distance from the apparent size (``d = f_x * s / w`` for a tag ``w`` pixels
wide, which is what PnP does properly, with perspective and all four corners) and bearing as
``(c_x - c_c) * d / f_x``, with ``c_x`` the tag centre's pixel column and ``c_c`` the image
centre. That quantity is the tag's *lateral offset in metres* (positive to the right) at depth
``d``, not an angle. The angle is ``atan2(c_c - c_x, f_x)`` on undistorted pixels (positive to the
left, counter-clockwise as REP-103 wants), or, as here, taken from the PnP translation and the
mounting (which also accounts for the lens offset, pan and tilt). For pixel bearings the tag
centre is the intersection of the diagonals (``quad_center``); the mean of the four corners is
off by 0.07..0.16 deg under perspective (FACTS.md). ``pixel_bearing`` and ``report_lateral_offset``
implement both for comparison.

Pose fix
--------
A surveyed tag at map position ``P`` with facing ``phi`` (yaw of its outward normal) has the map
rotation ``R_mt = [x_t, y_t, z_t]`` with ``x_t = (-sin phi, cos phi, 0)``, ``y_t = (0, 0, 1)``,
``z_t = (cos phi, sin phi, 0)``. The camera's pose is ``R_mo = R_mt R_ot^T``,
``t_mo = P - R_mo t_ot`` (``camera_pose_from_tag``). For the car (planar), its yaw is
``theta = phi - facing`` and its position ``P.xy - rot2(theta) @ p.xy`` (``car_pose_from_tag``),
which uses only the yaw of the tag's normal, not its noisier pitch and roll.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from common.errors import PicarSlamError
from slam.geometry import rot2, wrap_angle
from vision.mounting import CameraMounting

FloatArray = NDArray[np.float64]


class PoseError(PicarSlamError, ValueError):
    """The corners do not give a usable tag pose (degenerate, edge-on, behind the camera)."""


def object_points(size_m: float) -> FloatArray:
    """The tag's corners in its own frame, in the order TL, TR, BR, BL (IPPE_SQUARE's order)."""
    h = size_m / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def quad_center(corners: ArrayLike) -> FloatArray:
    """Intersection of the quad's diagonals (TL-BR and TR-BL): the projected tag centre."""
    c = np.asarray(corners, dtype=float).reshape(4, 2)
    p, r = c[0], c[2] - c[0]
    q, s = c[1], c[3] - c[1]
    denom = r[0] * s[1] - r[1] * s[0]
    if abs(denom) < 1e-12:
        return c.mean(axis=0)
    t = ((q[0] - p[0]) * s[1] - (q[1] - p[1]) * s[0]) / denom
    return p + t * r


def pixel_bearing(corners_undistorted: ArrayLike, K: ArrayLike) -> float:
    """Horizontal angle of the tag centre from the optical axis, left positive (radians).

    ``atan2(c_c - c_x, f_x)`` with ``c_x`` the column of the diagonals' intersection; camera
    frame only (no pan, tilt or lens offset), for comparison with the report.
    """
    Km = np.asarray(K, dtype=float)
    u = quad_center(corners_undistorted)[0]
    return math.atan2(Km[0, 2] - u, Km[0, 0])


def report_lateral_offset(u: float, depth_m: float, K: ArrayLike) -> float:
    """The report's "bearing" ``(c_x - c_c) * d / f_x``: a lateral offset in metres (right +)."""
    Km = np.asarray(K, dtype=float)
    return (u - Km[0, 2]) * depth_m / Km[0, 0]


@dataclass(frozen=True)
class TagPose:
    """The tag in the camera's optical frame: ``p_optical = R @ p_tag + t``."""

    R: FloatArray
    t: FloatArray
    size_m: float
    reprojection_px: float
    incidence_rad: float  # angle between the tag's normal and the line of sight

    @property
    def distance_m(self) -> float:
        """3D distance from the optical centre to the tag centre."""
        return float(np.linalg.norm(self.t))


def _quad_ok(c: FloatArray, min_area_px2: float) -> str | None:
    if c.shape != (4, 2) or not np.all(np.isfinite(c)):
        return "corners must be a finite (4, 2) array"
    cross = []
    for i in range(4):
        a, b, d = c[i], c[(i + 1) % 4], c[(i + 2) % 4]
        e1, e2 = b - a, d - b
        cross.append(e1[0] * e2[1] - e1[1] * e2[0])
    cross_a = np.array(cross)
    if not (np.all(cross_a > 0) or np.all(cross_a < 0)):
        return "the corners do not form a convex quadrilateral"
    x, y = c[:, 0], c[:, 1]
    area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    if area < min_area_px2:
        return f"the quadrilateral's area {area:.1f} px^2 is below {min_area_px2} px^2"
    return None


def solve_tag_pose(
    corners_undistorted: ArrayLike,
    K: ArrayLike,
    size_m: float,
    max_incidence_rad: float = math.radians(80.0),
    min_area_px2: float = 16.0,
) -> TagPose:
    """Tag pose by ``cv2.solvePnP(SOLVEPNP_IPPE_SQUARE)`` from undistorted TL, TR, BR, BL pixels.

    Raises PoseError for a degenerate quad, a solution behind the camera, or a tag seen more
    edge-on than ``max_incidence_rad`` (its pose is then unreliable).
    """
    c = np.asarray(corners_undistorted, dtype=np.float64).reshape(-1, 2)
    if not size_m > 0:
        raise PoseError(f"tag size must be positive, got {size_m}")
    reason = _quad_ok(c, min_area_px2)
    if reason:
        raise PoseError(reason)
    obj = object_points(size_m)
    Km = np.asarray(K, dtype=np.float64)
    try:
        ok, rvec, tvec = cv2.solvePnP(obj, c, Km, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    except cv2.error as exc:
        raise PoseError(f"solvePnP failed: {exc}") from exc
    if not ok:
        raise PoseError("solvePnP found no solution")
    R = np.asarray(cv2.Rodrigues(rvec)[0], dtype=np.float64)
    t = np.asarray(tvec, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(t)) or t[2] <= 0:
        raise PoseError("the tag pose is behind the camera")
    proj, _ = cv2.projectPoints(obj, rvec, tvec, Km, None)
    reproj = float(np.sqrt(np.mean(np.sum((proj.reshape(4, 2) - c) ** 2, axis=1))))
    normal = R[:, 2]
    cos_inc = float(np.dot(normal, -t) / np.linalg.norm(t))
    incidence = math.acos(max(-1.0, min(1.0, cos_inc)))
    if incidence > max_incidence_rad:
        raise PoseError(
            f"tag seen edge-on ({math.degrees(incidence):.0f} deg from face-on, limit "
            f"{math.degrees(max_incidence_rad):.0f} deg)"
        )
    return TagPose(R=R, t=t, size_m=size_m, reprojection_px=reproj, incidence_rad=incidence)


@dataclass(frozen=True)
class RangeBearing:
    """The tag relative to the car: planar range and bearing from the sensor origin."""

    range_m: float
    bearing_rad: float
    facing_rad: float
    range_3d_m: float
    sensor_offset: tuple[float, float]
    tag_base: FloatArray  # tag centre in base_link (3,)


def range_bearing(
    pose: TagPose,
    mounting: CameraMounting,
    pan: float = 0.0,
    tilt: float = 0.0,
    transform: tuple[FloatArray, FloatArray] | None = None,
) -> RangeBearing:
    """Planar range, bearing and facing of the tag in base_link (formulas in the module doc).

    ``transform`` is ``mounting.transform(pan, tilt)`` when the caller already has it.
    """
    R_bo, t_bo = transform if transform is not None else mounting.transform(pan, tilt)
    p = R_bo @ pose.t + t_bo
    dx, dy = p[0] - t_bo[0], p[1] - t_bo[1]
    n = R_bo @ pose.R[:, 2]
    return RangeBearing(
        range_m=float(math.hypot(dx, dy)),
        bearing_rad=float(math.atan2(dy, dx)),
        facing_rad=float(math.atan2(n[1], n[0])),
        range_3d_m=pose.distance_m,
        sensor_offset=(float(t_bo[0]), float(t_bo[1])),
        tag_base=p,
    )


def tag_rotation_in_map(facing_rad: float) -> FloatArray:
    """Rotation of an upright tag's frame in the map, for a printed face facing ``facing_rad``."""
    c, s = math.cos(facing_rad), math.sin(facing_rad)
    return np.array([[-s, 0.0, c], [c, 0.0, s], [0.0, 1.0, 0.0]])


def camera_pose_from_tag(
    pose: TagPose, tag_position: ArrayLike, tag_facing_rad: float
) -> tuple[FloatArray, FloatArray]:
    """The camera's pose in the map, ``(R_map_optical, t_map_optical)``, from one surveyed tag."""
    R_mt = tag_rotation_in_map(tag_facing_rad)
    R_mo = R_mt @ pose.R.T
    t_mo = np.asarray(tag_position, dtype=float).reshape(3) - R_mo @ pose.t
    return R_mo, t_mo


def car_pose_from_tag(
    rb: RangeBearing, tag_position: ArrayLike, tag_facing_rad: float
) -> FloatArray:
    """The car's planar pose ``(x, y, theta)`` in the map from one surveyed tag's reading."""
    theta = float(wrap_angle(tag_facing_rad - rb.facing_rad))
    P = np.asarray(tag_position, dtype=float).reshape(-1)[:2]
    xy = P - rot2(theta) @ rb.tag_base[:2]
    return np.array([xy[0], xy[1], theta])


def car_pose_from_observation(
    range_m: float,
    bearing_rad: float,
    facing_rad: float,
    sensor_offset: tuple[float, float],
    tag_position: ArrayLike,
    tag_facing_rad: float,
) -> FloatArray:
    """``car_pose_from_tag`` from a fused reading (``vision.observation.Observation`` fields):
    the tag's base_link position is the sensor origin plus range along the bearing."""
    ox, oy = sensor_offset
    tag_base = np.array(
        [ox + range_m * math.cos(bearing_rad), oy + range_m * math.sin(bearing_rad), 0.0]
    )
    rb = RangeBearing(range_m, bearing_rad, facing_rad, range_m, (ox, oy), tag_base)
    return car_pose_from_tag(rb, tag_position, tag_facing_rad)
