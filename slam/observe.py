"""Range-bearing observation of a point landmark, its inverse, with analytic Jacobians.

The sensor sits at ``sensor_offset = (forward, left)`` in the robot frame and looks along the
robot's heading: ``range`` is the distance from the sensor to the landmark, ``bearing`` the angle
of the landmark seen from the sensor, counter-clockwise from the robot's x axis, wrapped to
(-pi, pi].
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from common.errors import PicarSlamError
from slam.geometry import wrap_angle

FloatArray = NDArray[np.float64]

#: A landmark closer than this to the sensor has no defined bearing.
MIN_RANGE = 1e-9


class DegenerateObservationError(PicarSlamError, ValueError):
    """The landmark coincides with the sensor, so its bearing is undefined."""


def _sensor(pose: ArrayLike, sensor_offset: ArrayLike) -> tuple[float, ...]:
    x, y, th = (float(a) for a in np.asarray(pose, dtype=float))
    f, left = (float(a) for a in np.asarray(sensor_offset, dtype=float))
    c, s = math.cos(th), math.sin(th)
    sx = x + c * f - s * left
    sy = y + s * f + c * left
    # derivative of the sensor position with respect to theta
    dsx = -s * f - c * left
    dsy = c * f - s * left
    return th, sx, sy, dsx, dsy


def observe(
    pose: ArrayLike, landmark_xy: ArrayLike, sensor_offset: ArrayLike = (0.0, 0.0)
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Predicted reading of a landmark.

    Returns ``(z (2,), H_pose (2,3), H_lm (2,2))`` with ``z = (range, bearing)``. Raises
    :class:`DegenerateObservationError` if the landmark is at the sensor.
    """
    th, sx, sy, dsx, dsy = _sensor(pose, sensor_offset)
    mx, my = (float(a) for a in np.asarray(landmark_xy, dtype=float))
    dx, dy = mx - sx, my - sy
    q = dx * dx + dy * dy
    r = math.sqrt(q)
    if not r > MIN_RANGE:
        raise DegenerateObservationError(
            f"landmark at ({mx:.3f}, {my:.3f}) is at the sensor: its bearing is undefined"
        )
    z = np.array([r, wrap_angle(math.atan2(dy, dx) - th)])
    H_lm = np.array([[dx / r, dy / r], [-dy / q, dx / q]])
    # d(dx, dy)/d(x, y) = -I, d(dx, dy)/d theta = -(dsx, dsy)
    H_pose = np.empty((2, 3))
    H_pose[:, :2] = -H_lm
    H_pose[:, 2] = -(H_lm[:, 0] * dsx + H_lm[:, 1] * dsy)
    H_pose[1, 2] -= 1.0
    return z, H_pose, H_lm


def inverse_observe(
    pose: ArrayLike, z: ArrayLike, sensor_offset: ArrayLike = (0.0, 0.0)
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Landmark position from one reading ``z = (range, bearing)``.

    Returns ``(landmark_xy (2,), G_pose (2,3), G_z (2,2))``.
    """
    th, sx, sy, dsx, dsy = _sensor(pose, sensor_offset)
    r, b = (float(a) for a in np.asarray(z, dtype=float))
    a = th + b
    ca, sa = math.cos(a), math.sin(a)
    lm = np.array([sx + r * ca, sy + r * sa])
    G_z = np.array([[ca, -r * sa], [sa, r * ca]])
    G_pose = np.array([[1.0, 0.0, dsx - r * sa], [0.0, 1.0, dsy + r * ca]])
    return lm, G_pose, G_z


def observe_many(
    pose: ArrayLike, landmarks_xy: ArrayLike, sensor_offsets: ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Vectorised :func:`observe` of K landmarks from one pose.

    ``landmarks_xy`` is (K, 2), ``sensor_offsets`` (K, 2) or (2,). Returns ``z (K, 2)``,
    ``H_pose (K, 2, 3)`` and ``H_lm (K, 2, 2)``.
    """
    x, y, th = (float(a) for a in np.asarray(pose, dtype=float))
    m = np.asarray(landmarks_xy, dtype=float).reshape(-1, 2)
    off = np.broadcast_to(np.asarray(sensor_offsets, dtype=float), m.shape)
    c, s = math.cos(th), math.sin(th)
    f, left = off[:, 0], off[:, 1]
    dx = m[:, 0] - (x + c * f - s * left)
    dy = m[:, 1] - (y + s * f + c * left)
    dsx = -s * f - c * left
    dsy = c * f - s * left
    q = dx * dx + dy * dy
    r = np.sqrt(q)
    if np.any(~(r > MIN_RANGE)):
        raise DegenerateObservationError("a landmark is at the sensor: its bearing is undefined")
    k = m.shape[0]
    z = np.empty((k, 2))
    z[:, 0] = r
    z[:, 1] = wrap_angle(np.arctan2(dy, dx) - th)
    H_lm = np.empty((k, 2, 2))
    H_lm[:, 0, 0] = dx / r
    H_lm[:, 0, 1] = dy / r
    H_lm[:, 1, 0] = -dy / q
    H_lm[:, 1, 1] = dx / q
    H_pose = np.empty((k, 2, 3))
    H_pose[:, :, :2] = -H_lm
    H_pose[:, :, 2] = -(H_lm[:, :, 0] * dsx[:, None] + H_lm[:, :, 1] * dsy[:, None])
    H_pose[:, 1, 2] -= 1.0
    return z, H_pose, H_lm
