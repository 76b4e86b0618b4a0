"""Shared 2D geometry: angle wrapping, SE(2) poses and transforms, quaternions.

This is the one place the project keeps these helpers; every package imports them from here.
Conventions (ROS REP-103): x forward, y left, yaw counter-clockwise, radians.
A pose is an array-like ``(x, y, theta)``.
"""

from __future__ import annotations

import math
from typing import overload

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


@overload
def wrap_angle(angle: float) -> float: ...
@overload
def wrap_angle(angle: ArrayLike) -> FloatArray | float: ...
def wrap_angle(angle: ArrayLike) -> FloatArray | float:
    """Wrap an angle (or array of angles) to the half-open interval (-pi, pi].

    ``wrap_angle(pi)`` is ``pi`` and ``wrap_angle(-pi)`` is ``pi`` too.
    """
    if isinstance(angle, float | int):  # the common scalar case, without numpy's overhead
        return math.pi - (math.pi - float(angle)) % (2.0 * math.pi)
    a = np.asarray(angle, dtype=float)
    w = np.pi - np.mod(np.pi - a, 2.0 * np.pi)
    if w.ndim == 0:
        return float(w)
    return w


def rot2(theta: float) -> FloatArray:
    """2x2 rotation matrix of angle ``theta``."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def compose(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Pose composition ``a (+) b``: ``b`` given in ``a``'s frame, returned in ``a``'s parent."""
    ax, ay, at = np.asarray(a, dtype=float)
    bx, by, bt = np.asarray(b, dtype=float)
    c, s = math.cos(at), math.sin(at)
    return np.array([ax + c * bx - s * by, ay + s * bx + c * by, wrap_angle(at + bt)])


def inverse(a: ArrayLike) -> FloatArray:
    """Inverse pose ``(-) a``, so that ``compose(a, inverse(a))`` is the identity."""
    ax, ay, at = np.asarray(a, dtype=float)
    c, s = math.cos(at), math.sin(at)
    return np.array([-c * ax - s * ay, s * ax - c * ay, wrap_angle(-at)])


def to_world(pose: ArrayLike, points: ArrayLike) -> FloatArray:
    """Points given in the frame of ``pose`` (shape (2,) or (N, 2)) in the parent frame."""
    x, y, t = np.asarray(pose, dtype=float)
    p = np.asarray(points, dtype=np.float64)
    out: FloatArray = p @ rot2(t).T + np.array([x, y])
    return out


def to_local(pose: ArrayLike, points: ArrayLike) -> FloatArray:
    """Points given in the parent frame (shape (2,) or (N, 2)) in the frame of ``pose``."""
    x, y, t = np.asarray(pose, dtype=float)
    p = np.asarray(points, dtype=np.float64)
    out: FloatArray = (p - np.array([x, y])) @ rot2(t)
    return out


def yaw_to_wxyz(yaw: float) -> FloatArray:
    """Quaternion (w, x, y, z) of a rotation by ``yaw`` about +z (viser's order)."""
    return np.array([math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)])


def yaw_to_xyzw(yaw: float) -> FloatArray:
    """Quaternion (x, y, z, w) of a rotation by ``yaw`` about +z (TUM and ROS order)."""
    return np.array([0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)])
