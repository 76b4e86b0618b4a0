"""Where the camera sits on the car, and the transform from the camera optical frame to base_link.

Frames (REP-103): base_link x forward, y left, z up; camera optical frame z forward, x right,
y down. The camera sits on a pan/tilt head: pan turns about base_link's z (left positive), tilt
about the head's y axis (positive looks up). At pan = tilt = 0 the camera looks along base_link x.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from common.config import Float

# Optical axes expressed in base_link when pan = tilt = 0: columns are optical x, y, z.
R_BASE_OPTICAL0 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _rot_z(a: float) -> NDArray[np.float64]:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_y(a: float) -> NDArray[np.float64]:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


@dataclass(frozen=True)
class CameraMounting:
    """The camera head's pivot in base_link (metres) and the lens offset along the view axis.

    ``x`` forward of the rear-axle centre (the car's reference point), ``y`` left, ``z`` height
    above the ground. ``lens_offset`` is the optical centre's distance in front of the pivot.
    """

    x: Float = 0.10  # Float: a config file's number (strictly: not a string, not a boolean)
    y: Float = 0.0
    z: Float = 0.12
    lens_offset: Float = 0.02

    def rotation(self, pan: float = 0.0, tilt: float = 0.0) -> NDArray[np.float64]:
        """Rotation taking optical-frame vectors to base_link, for pan/tilt in radians."""
        return _rot_z(pan) @ _rot_y(-tilt) @ R_BASE_OPTICAL0

    def transform(
        self, pan: float = 0.0, tilt: float = 0.0
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(R, t)`` with ``p_base = R @ p_optical + t``."""
        R = self.rotation(pan, tilt)
        t = np.array([self.x, self.y, self.z]) + R[:, 2] * self.lens_offset
        return R, t
