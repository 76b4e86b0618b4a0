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

import cv2
import numpy as np
from numpy.typing import NDArray

from slam.landmark_ids import MAX_TAG_ID, TagFamily
from vision.camera import CameraModel
from vision.looks import Look
from vision.mounting import R_BASE_OPTICAL0
from vision.render import Render, TagPlacement, render_frame, render_plane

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

    def render(
        self, rng: np.random.Generator, background: bool = True, look: Look | None = None
    ) -> Render:
        return render_frame(
            self.camera,
            self.R_world_optical,
            self.t_world_optical,
            self.tags,
            rng,
            blur_sigma=self.blur_sigma,
            noise_sigma=self.noise_sigma,
            background=background,
            look=look,
        )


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
    family: str = TagFamily.QR.value,
) -> Scene:
    """One tag at planar ``range_m`` turned by ``yaw_rad``; bearing and height drawn with ``rng``
    (inside the field of view, the whole card in the image) unless ``bearing_rad`` is given.
    ``family``: "qr" (an ID drawn from 0..9999 unless given) or a square-marker family."""
    if not (range_m > 0 and math.isfinite(range_m)):
        raise ValueError(f"range_m must be positive, got {range_m}")
    cam = camera if camera is not None else CameraModel.default()
    probe = TagPlacement(0, 0.0, 0.0, 0.0, 0.0, size_m, family=family)
    card = probe.card_side_m
    half = math.atan2(card / 2.0, range_m)
    hx, hy = cam.half_fov()
    margin = math.radians(1.0)
    b_max = max(hx - half - margin, 0.0)
    h_max = max(math.tan(max(hy - half - margin, 0.0)) * range_m, 0.0)
    bearing = float(rng.uniform(-b_max, b_max)) if bearing_rad is None else float(bearing_rad)
    dz = float(rng.uniform(-h_max, h_max)) * 0.8
    if tag_id is None:
        tag_id = int(rng.integers(0, MAX_TAG_ID[TagFamily(family)] + 1))
    tag = TagPlacement(
        tag_id=tag_id,
        x=range_m * math.cos(bearing),
        y=range_m * math.sin(bearing),
        z=CAMERA_HEIGHT + dz,
        facing=bearing + math.pi + yaw_rad,
        size_m=size_m,
        text=text,
        family=family,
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


# --------------------------------------------------------------------------- chessboards
def chessboard_texture(
    pattern: tuple[int, int], px_per_square: int = 40, margin_squares: int = 1
) -> NDArray[np.uint8]:
    """A grey chessboard with ``pattern`` = (cols, rows) *inner* corners and a white margin."""
    cols = pattern[0] + 1 + 2 * margin_squares
    rows = pattern[1] + 1 + 2 * margin_squares
    cells = np.full((rows, cols), 235, np.uint8)
    for j in range(margin_squares, rows - margin_squares):
        for i in range(margin_squares, cols - margin_squares):
            if (i + j) % 2 == 0:
                cells[j, i] = 25
    return np.asarray(
        cv2.resize(
            cells, (cols * px_per_square, rows * px_per_square), interpolation=cv2.INTER_NEAREST
        ),
        np.uint8,
    )


def _rot_xyz(ax: float, ay: float, az: float) -> NDArray[np.float64]:
    rx = cv2.Rodrigues(np.array([ax, 0.0, 0.0]))[0]
    ry = cv2.Rodrigues(np.array([0.0, ay, 0.0]))[0]
    rz = cv2.Rodrigues(np.array([0.0, 0.0, az]))[0]
    return rx @ ry @ rz


def chessboard_views(
    camera: CameraModel,
    rng: np.random.Generator,
    n: int,
    pattern: tuple[int, int] = (11, 8),
    square_m: float = 0.022,
    *,
    distance_m: tuple[float, float] = (0.30, 0.45),
    blur_sigma: float = 0.7,
    noise_sigma: float = 2.0,
) -> list[tuple[str, NDArray[np.uint8]]]:
    """``n`` rendered calibration shots ``(name, image)`` of a chessboard through ``camera``.

    The board centres are spread over a 4x3 grid of the image, ``distance_m`` away, each board
    turned partly towards the camera and tilted at random by up to +-0.5 rad (and rolled up to
    +-0.3 rad), as a careful user would hold it.
    """
    px = 40
    tex = chessboard_texture(pattern, px)
    h, w = tex.shape
    Wm, Hm = w / px * square_m, h / px * square_m
    targets = [(u, v) for v in (0.25, 0.5, 0.75) for u in (0.2, 0.4, 0.6, 0.8)]
    out = []
    for k in range(n):
        u, v = targets[k % len(targets)]
        u = (u + rng.uniform(-0.03, 0.03)) * camera.width
        v = (v + rng.uniform(-0.03, 0.03)) * camera.height
        ray = np.r_[camera.undistort_normalized([[u, v]])[0], 1.0]
        centre = ray * rng.uniform(*distance_m)
        R = _rot_xyz(
            -0.7 * math.atan(ray[1]) + rng.uniform(-0.5, 0.5),
            0.7 * math.atan(ray[0]) + rng.uniform(-0.5, 0.5),
            rng.uniform(-0.3, 0.3),
        )
        ex, ey = R[:, 0], R[:, 1]
        tl = centre - ex * Wm / 2 - ey * Hm / 2
        corners = np.array([tl, tl + ex * Wm, tl + ex * Wm + ey * Hm, tl + ey * Hm])
        img = render_plane(
            camera,
            np.eye(3),
            np.zeros(3),
            tex,
            corners,
            rng,
            blur_sigma=blur_sigma,
            noise_sigma=noise_sigma,
        )
        out.append((f"view{k:02d}", img))
    return out


def wide_lens() -> CameraModel:
    """A PiCar-V-like webcam at 640x480: about 125 deg diagonal field of view, strong barrel
    distortion (k1 = -0.28), slightly off-centre principal point."""
    return CameraModel.from_params(
        330.0, 331.5, 322.0, 236.0, 640, 480, dist=(-0.28, 0.07, 0.0006, -0.0004, -0.006)
    )
