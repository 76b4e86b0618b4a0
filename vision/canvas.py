"""The renderer's undistorted drawing space (the canvas) and the lens map from it to the image.

Cards are drawn on a canvas in *undistorted* pixel space; the lens distortion is one
``cv2.remap`` from it to the image through a map computed once per camera (kept in
``camera.cache()``). For a camera without distortion the canvas is the image itself. Canvas
pixels are ``q = scale * u_undistorted + offset``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from vision.camera import CameraModel

log = logging.getLogger(__name__)

MAX_CANVAS_FACTOR = 4.0  # the undistorted canvas has at most this many times the image's pixels
MAP_GRID_PX = 4  # the distortion map is undistorted on a grid this fine and interpolated
_CACHE_KEY = "render_canvas"


@dataclass(frozen=True, eq=False)
class Canvas:
    """Undistorted drawing space: pixels ``q = scale * u_undistorted + offset``."""

    scale: float
    offset: NDArray[np.float64]  # (2,)
    width: int
    height: int
    map1: NDArray[np.int16] | None = None  # remap maps, image pixel -> canvas (None: identity)
    map2: NDArray[np.uint16] | None = None
    map_x: NDArray[np.float32] | None = None  # the same maps in float, for point look-ups
    map_y: NDArray[np.float32] | None = None

    @property
    def identity(self) -> bool:
        """True if the canvas is the image (no lens distortion)."""
        return self.map1 is None

    def place(
        self, camera: CameraModel, points_optical: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """Canvas pixels (N, 2) of optical-frame points (N, 3) in front of ``camera``."""
        return camera.project_undistorted(points_optical) * self.scale + self.offset

    def lookup(self, px: NDArray[np.float64]) -> NDArray[np.float64]:
        """Canvas position of distorted output pixels (N, 2) through the map (bilinear)."""
        if self.map_x is None or self.map_y is None:
            return px.copy()
        h, w = self.map_x.shape
        x = np.clip(px[:, 0], 0, w - 1.001)
        y = np.clip(px[:, 1], 0, h - 1.001)
        x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
        ax, ay = x - x0, y - y0
        out = np.empty((len(px), 2))
        for j, m in enumerate((self.map_x, self.map_y)):
            top = m[y0, x0] * (1 - ax) + m[y0, x0 + 1] * ax
            bot = m[y0 + 1, x0] * (1 - ax) + m[y0 + 1, x0 + 1] * ax
            out[:, j] = top * (1 - ay) + bot * ay
        return out


def canvas_of(camera: CameraModel) -> Canvas:
    """The camera's canvas (built once, then kept in ``camera.cache()``)."""
    cache = camera.cache()
    found = cache.get(_CACHE_KEY)
    if isinstance(found, Canvas):
        return found
    W, H = camera.width, camera.height
    if not camera.has_distortion:
        canvas = Canvas(1.0, np.zeros(2), W, H)
    else:
        canvas = _distorted_canvas(camera)
        log.debug(
            "render canvas %dx%d (scale %.3f) for a %dx%d camera",
            canvas.width,
            canvas.height,
            canvas.scale,
            W,
            H,
        )
    cache[_CACHE_KEY] = canvas
    return canvas


def _distorted_canvas(camera: CameraModel) -> Canvas:
    W, H = camera.width, camera.height
    # Undistort a grid (every MAP_GRID_PX px) and interpolate: the map is smooth.
    step = MAP_GRID_PX
    gx = np.arange(0, W + step, step, dtype=np.float64)
    gy = np.arange(0, H + step, step, dtype=np.float64)
    gx[-1], gy[-1] = max(gx[-1], W - 1), max(gy[-1], H - 1)
    X, Y = np.meshgrid(gx, gy)
    und = camera.undistort_pixels(np.c_[X.ravel(), Y.ravel()]).reshape(len(gy), len(gx), 2)
    valid = np.all(np.isfinite(und), axis=2)
    if not np.any(valid):
        raise ValueError("the camera's distortion model maps no pixel to a ray")
    lo = np.nanmin(und[valid], axis=0) - 2.0
    hi = np.nanmax(und[valid], axis=0) + 2.0
    area = float(np.prod(hi - lo))
    s = min(1.0, math.sqrt(MAX_CANVAS_FACTOR * W * H / area))
    cw, ch = int(math.ceil((hi[0] - lo[0]) * s)) + 1, int(math.ceil((hi[1] - lo[1]) * s)) + 1
    offset = -lo * s
    q = und * s + offset
    q[~valid] = -1000.0
    # Bilinear upsampling of the grid map to every output pixel.
    px = np.arange(W, dtype=np.float64)
    py = np.arange(H, dtype=np.float64)
    fx = np.interp(px, gx, np.arange(len(gx))).astype(np.float32)
    fy = np.interp(py, gy, np.arange(len(gy))).astype(np.float32)
    FX, FY = np.meshgrid(fx, fy)
    mx = np.asarray(cv2.remap(q[..., 0].astype(np.float32), FX, FY, cv2.INTER_LINEAR), np.float32)
    my = np.asarray(cv2.remap(q[..., 1].astype(np.float32), FX, FY, cv2.INTER_LINEAR), np.float32)
    fixed_xy, fixed_frac = cv2.convertMaps(mx, my, cv2.CV_16SC2)
    map1 = np.asarray(fixed_xy, np.int16)
    map2 = np.asarray(fixed_frac, np.uint16)
    return Canvas(s, offset, cw, ch, map1, map2, mx, my)
