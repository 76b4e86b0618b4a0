"""Ready-made test scenes: one tag at a chosen range and yaw in front of a level camera.

The camera's optical centre is at ``(0, 0, CAMERA_HEIGHT)`` in ``map``, looking along +x (the
pose the mounting gives at pan = tilt = 0 with the car at the origin). A tag at planar range ``r``
and bearing ``b`` (counter-clockwise from +x) has its centre at ``(r cos b, r sin b, height)`` and
faces back towards the camera, turned by ``yaw`` about the vertical (0 = head-on).

:func:`facts_scene` draws scenes of the FACTS.md section 2 setup: 640x480, fx = fy = 600, 0.10 m
codes, range 0.3..3 m, yaw within +-60 deg, blur sigma 0.4..1.0 px, noise sigma 2..6.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vision.camera import CameraModel
from vision.mounting import R_BASE_OPTICAL0
from vision.payload import MAX_ID
from vision.render import Render, TagPlacement, render_frame

CAMERA_HEIGHT = 0.12
FACTS_RANGE_M = (0.3, 3.0)
FACTS_YAW_RAD = (-math.radians(60.0), math.radians(60.0))
FACTS_BLUR_PX = (0.4, 1.0)
FACTS_NOISE = (2.0, 6.0)
FACTS_SIZE_M = 0.10


@dataclass(frozen=True)
class Scene:
    """A camera pose, the tags, the image degradations, and the truth of the (first) tag.

    ``range_m`` is planar (ground distance from the optical centre to the tag centre),
    ``bearing_rad`` counter-clockwise from the camera's forward axis, ``yaw_rad`` the tag's turn
    away from facing the camera head-on.
    """

    camera: CameraModel
    R_world_optical: NDArray[np.float64]
    t_world_optical: NDArray[np.float64]
    tags: tuple[TagPlacement, ...]
    blur_sigma: float
    noise_sigma: float
    range_m: float
    bearing_rad: float
    yaw_rad: float

    def render(self, rng: np.random.Generator, background: bool = True) -> Render:
        return render_frame(
            self.camera,
            self.R_world_optical,
            self.t_world_optical,
            self.tags,
            rng,
            blur_sigma=self.blur_sigma,
            noise_sigma=self.noise_sigma,
            background=background,
        )


def _half_fov(camera: CameraModel) -> tuple[float, float]:
    """Half the horizontal and vertical field of view (radians) through the principal point."""
    W, H = camera.width, camera.height
    cx, cy = camera.cx, camera.cy
    edge = np.array([[0.0, cy], [W - 1.0, cy], [cx, 0.0], [cx, H - 1.0]])
    xy = camera.undistort_normalized(edge)
    if not np.all(np.isfinite(xy)):
        # A lens whose model folds inside the image: fall back to the pinhole field of view.
        xy = (edge - [camera.cx, camera.cy]) / [camera.fx, camera.fy]
    hx = min(abs(math.atan(xy[0, 0])), abs(math.atan(xy[1, 0])))
    hy = min(abs(math.atan(xy[2, 1])), abs(math.atan(xy[3, 1])))
    return hx, hy


def tag_scene(
    range_m: float,
    yaw_rad: float,
    rng: np.random.Generator,
    *,
    camera: CameraModel | None = None,
    size_m: float = FACTS_SIZE_M,
    tag_id: int | None = None,
    bearing_rad: float | None = None,
    blur_sigma: float = 0.6,
    noise_sigma: float = 3.0,
    text: str | None = None,
) -> Scene:
    """One tag at planar ``range_m`` turned by ``yaw_rad``; bearing and height drawn with ``rng``
    (inside the field of view, the whole card in the image) unless ``bearing_rad`` is given."""
    if not (range_m > 0 and math.isfinite(range_m)):
        raise ValueError(f"range_m must be positive, got {range_m}")
    cam = camera if camera is not None else CameraModel.default()
    card = size_m * 29.0 / 21.0
    half = math.atan2(card / 2.0, range_m)
    hx, hy = _half_fov(cam)
    margin = math.radians(1.0)
    b_max = max(hx - half - margin, 0.0)
    h_max = max(math.tan(max(hy - half - margin, 0.0)) * range_m, 0.0)
    bearing = float(rng.uniform(-b_max, b_max)) if bearing_rad is None else float(bearing_rad)
    dz = float(rng.uniform(-h_max, h_max)) * 0.8
    if tag_id is None:
        tag_id = int(rng.integers(0, MAX_ID + 1))
    tag = TagPlacement(
        tag_id=tag_id,
        x=range_m * math.cos(bearing),
        y=range_m * math.sin(bearing),
        z=CAMERA_HEIGHT + dz,
        facing=bearing + math.pi + yaw_rad,
        size_m=size_m,
        text=text,
    )
    return Scene(
        camera=cam,
        R_world_optical=R_BASE_OPTICAL0.copy(),
        t_world_optical=np.array([0.0, 0.0, CAMERA_HEIGHT]),
        tags=(tag,),
        blur_sigma=blur_sigma,
        noise_sigma=noise_sigma,
        range_m=range_m,
        bearing_rad=bearing,
        yaw_rad=yaw_rad,
    )


def facts_scene(
    rng: np.random.Generator,
    *,
    camera: CameraModel | None = None,
    range_m: tuple[float, float] = FACTS_RANGE_M,
    size_m: float = FACTS_SIZE_M,
) -> Scene:
    """A random scene of the FACTS.md setup (range uniform in ``range_m``)."""
    return tag_scene(
        float(rng.uniform(*range_m)),
        float(rng.uniform(*FACTS_YAW_RAD)),
        rng,
        camera=camera,
        size_m=size_m,
        blur_sigma=float(rng.uniform(*FACTS_BLUR_PX)),
        noise_sigma=float(rng.uniform(*FACTS_NOISE)),
    )
