"""Render camera frames of landmark tags placed in the world, with exact corner ground truth.

A tag is a white card standing upright (its face vertical) that carries a version-1 QR code
(21x21 modules) of side ``size_m`` with a white quiet zone of :data:`QUIET_MODULES` modules around
it, or (``family="apriltag36h11"``) a square marker of ``size_m`` (its black square, 8 x 8 cells)
with a white margin of ``vision.markers.MARGIN_CELLS`` cells. ``facing`` is the yaw (in ``map``)
of the printed face's outward normal.

Method. The undistorted (pinhole) image of a planar card is a homography of its texture, so each
card is warped with ``cv2.warpPerspective`` onto a background in *undistorted* pixel space (a
canvas large enough to hold everything the distorted image sees), and the lens distortion is then
applied to the whole canvas with one ``cv2.remap`` through a map computed once per camera (kept
in ``camera.cache()``). Cards are drawn far to near. Card textures come from a mip-map pyramid
(1..16 pixels per module, area-averaged) so that far codes are not aliased. Then Gaussian blur
(the lens / focus), then Gaussian pixel noise (independent per colour channel, drawn from a
precomputed bank at an offset chosen by ``rng``, which is much faster than fresh normals).

Ground truth. ``Render.corners[key]`` (``key`` = the tag's landmark key, ``TagPlacement.key``: a
QR code's ID) are the exact distorted pixel coordinates (OpenCV's convention: pixel centres at
integer coordinates) of the code's outer square, i.e. the outer boundary of the 21x21 modules (a
marker's black square), in the order the symbol is read: TL, TR, BR, BL (top = the side with two
finder patterns; a marker's top as printed). In the tag frame (x right, y up on the printed face,
z out of the face) these are (-s/2, +s/2, 0), (+s/2, +s/2, 0), (+s/2, -s/2, 0), (-s/2, -s/2, 0):
the object points ``cv2.SOLVEPNP_IPPE_SQUARE`` wants. A code is *visible* (reported) when it is
drawn readable, its four corners are inside the image, and no nearer card overlaps it. Not drawn
as a readable code: back faces (a blank card back is drawn), cards seen within :data:`EDGE_ON_DEG`
of edge-on (a blank card is drawn), and cards with any corner behind or within :data:`NEAR_M` of
the camera (not drawn at all).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam.landmark_ids import TagFamily, landmark_key
from vision.camera import CameraModel
from vision.looks import Look, apply_look
from vision.markers import MARGIN_CELLS, marker_cells, marker_spec
from vision.payload import QR_MODULES, encode_payload, qr_modules

log = logging.getLogger(__name__)

QUIET_MODULES = 4  # the quiet zone the QR standard asks for
EDGE_ON_DEG = 80.0  # viewing angle from the card's normal past which the code is not drawn
NEAR_M = 0.02  # cards with a corner closer than this (along the optical axis) are not drawn
WHITE = 225  # grey level of the card's white
BLACK = 30  # grey level of the printed dark modules
CARD_BACK = 190  # grey level of the card's back
MIP_LEVELS = (1, 2, 4, 8, 16)  # texture pixels per module
MAX_CANVAS_FACTOR = 4.0  # the undistorted canvas has at most this many times the image's pixels
_BG_MARGIN = 64


@dataclass(frozen=True)
class TagPlacement:
    """A tag in the ``map`` frame: centre (x, y, z) in metres (z = height of the code's centre),
    ``facing`` = yaw of the printed face's outward normal, ``size_m`` = side of the code's outer
    square (21 modules; a marker's black square). ``text`` overrides a QR payload (e.g. a
    foreign code); by default it is ``encode_payload(tag_id, size_m)``. ``family``: "qr" or a
    square-marker family ("apriltag36h11"), whose ID space is its own."""

    tag_id: int
    x: float
    y: float
    z: float
    facing: float
    size_m: float = 0.10
    text: str | None = None
    family: str = TagFamily.QR.value

    @property
    def payload(self) -> str:
        return self.text if self.text is not None else encode_payload(self.tag_id, self.size_m)

    @property
    def key(self) -> int:
        """The landmark key (``slam.landmark_ids``): what ``Render`` keys its truth by."""
        return landmark_key(self.family, self.tag_id)

    @property
    def is_qr(self) -> bool:
        return self.family == TagFamily.QR

    @property
    def symbol_cells(self) -> int:
        """Modules (cells) across the code's outer square: 21, or the marker's 8."""
        return QR_MODULES if self.is_qr else marker_spec(self.family).cells

    @property
    def margin_cells(self) -> int:
        """The white margin of the card around the code, in modules (cells)."""
        return QUIET_MODULES if self.is_qr else MARGIN_CELLS

    def axes(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """The face's (right, up, normal) unit vectors in ``map``, right/up as a reader sees it."""
        c, s = math.cos(self.facing), math.sin(self.facing)
        return np.array([-s, c, 0.0]), np.array([0.0, 0.0, 1.0]), np.array([c, s, 0.0])

    def pose(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(R_world_tag, t_world_tag)``: tag frame x right, y up, z out of the printed face."""
        right, up, normal = self.axes()
        return np.column_stack([right, up, normal]), np.array([self.x, self.y, self.z])

    def square_corners(self, side: float | None = None) -> NDArray[np.float64]:
        """World corners (4, 3) of a centred square of ``side`` (default: the code), TL TR BR BL."""
        h = (self.size_m if side is None else side) / 2.0
        R, t = self.pose()
        local = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
        return local @ R.T + t

    @property
    def card_side_m(self) -> float:
        n = self.symbol_cells
        return self.size_m * (n + 2 * self.margin_cells) / n


@dataclass(frozen=True)
class Render:
    """A rendered frame: ``image`` (H, W, 3) uint8 BGR; ``corners`` key -> (4, 2) exact
    distorted pixel corners of each visible code (TL, TR, BR, BL); ``visible`` their keys
    (sorted); ``poses`` key -> (R_optical_tag, t_optical_tag) for every visible code; ``drawn``
    the keys of every card drawn at all (readable or not, fully in view or not). A key is the
    tag's landmark key (``TagPlacement.key``; a QR code's ID)."""

    image: NDArray[np.uint8]
    corners: dict[int, NDArray[np.float64]]
    visible: tuple[int, ...]
    poses: dict[int, tuple[NDArray[np.float64], NDArray[np.float64]]] = field(default_factory=dict)
    drawn: tuple[int, ...] = ()


# --------------------------------------------------------------------------- cached resources
@lru_cache(maxsize=256)
def card_pyramid(text: str, ecc: str = "Q") -> tuple[NDArray[np.uint8], ...]:
    """The card texture (code + quiet zone, BGR) at 1, 2, 4, 8, 16 pixels per module."""
    return _pyramid(qr_modules(text, ecc), QUIET_MODULES)


@lru_cache(maxsize=256)
def marker_card_pyramid(family: str, tag_id: int) -> tuple[NDArray[np.uint8], ...]:
    """A square marker's card texture (marker + white margin, BGR), as :func:`card_pyramid`."""
    return _pyramid(marker_cells(family, tag_id), MARGIN_CELLS)


def _card_pyramid_of(tag: TagPlacement) -> tuple[NDArray[np.uint8], ...]:
    if tag.is_qr:
        return card_pyramid(tag.payload)
    return marker_card_pyramid(tag.family, tag.tag_id)


def _pyramid(dark: NDArray[np.bool_], margin: int) -> tuple[NDArray[np.uint8], ...]:
    n = dark.shape[0] + 2 * margin
    card = np.full((n, n), WHITE, np.uint8)
    card[margin:-margin, margin:-margin] = np.where(dark, BLACK, WHITE)
    top = cv2.resize(
        card, None, fx=MIP_LEVELS[-1], fy=MIP_LEVELS[-1], interpolation=cv2.INTER_NEAREST
    )
    levels = []
    for ppm in MIP_LEVELS:
        f = MIP_LEVELS[-1] // ppm
        lvl = top if f == 1 else cv2.resize(top, (n * ppm, n * ppm), interpolation=cv2.INTER_AREA)
        bgr = np.asarray(cv2.cvtColor(lvl, cv2.COLOR_GRAY2BGR), np.uint8)
        bgr.setflags(write=False)
        levels.append(bgr)
    return tuple(levels)


@lru_cache(maxsize=8)
def _background(height: int, width: int) -> NDArray[np.uint8]:
    """A fixed, cluttered colour texture (seeded): smooth blobs, rectangles, lines, fine grain."""
    rng = np.random.default_rng(20240611)
    h, w = height + _BG_MARGIN, width + _BG_MARGIN
    low = rng.uniform(60, 190, size=(max(2, h // 60), max(2, w // 60), 3)).astype(np.float32)
    img = np.asarray(cv2.resize(low, (w, h), interpolation=cv2.INTER_CUBIC), np.float32)
    n_shapes = int(h * w / 6000) + 10
    for _ in range(n_shapes):
        color = tuple(float(c) for c in rng.uniform(20, 235, size=3))
        x0, y0 = int(rng.integers(0, w)), int(rng.integers(0, h))
        if rng.random() < 0.5:
            x1, y1 = x0 + int(rng.integers(4, 80)), y0 + int(rng.integers(4, 80))
            cv2.rectangle(img, (x0, y0), (x1, y1), color, -1 if rng.random() < 0.7 else 2)
        else:
            x1, y1 = int(rng.integers(0, w)), int(rng.integers(0, h))
            cv2.line(img, (x0, y0), (x1, y1), color, int(rng.integers(1, 4)), cv2.LINE_AA)
    img += rng.normal(0.0, 6.0, size=img.shape).astype(np.float32)
    img = np.asarray(cv2.GaussianBlur(img, (0, 0), 0.8), np.float32)
    out = np.clip(img, 0, 255).astype(np.uint8)
    out.setflags(write=False)
    return out


@lru_cache(maxsize=8)
def _noise_bank(height: int, width: int) -> NDArray[np.float32]:
    n = height * width * 3
    bank = np.random.default_rng(7).standard_normal(2 * n, dtype=np.float32)
    bank.setflags(write=False)
    return bank


@dataclass(frozen=True)
class _Canvas:
    """Undistorted drawing space: pixels ``q = scale * u_undistorted + offset``."""

    scale: float
    offset: NDArray[np.float64]  # (2,)
    width: int
    height: int
    map1: NDArray | None  # remap maps from output pixel to canvas pixel (None: identity)
    map2: NDArray | None
    map_x: NDArray[np.float32] | None = None  # the same maps in float, for point look-ups
    map_y: NDArray[np.float32] | None = None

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


def _canvas(camera: CameraModel) -> _Canvas:
    cache = camera.cache()
    found = cache.get("render_canvas")
    if found is not None:
        return found
    if not camera.has_distortion:
        canvas = _Canvas(1.0, np.zeros(2), camera.width, camera.height, None, None)
        cache["render_canvas"] = canvas
        return canvas
    W, H = camera.width, camera.height
    # Undistort a grid (every STEP px) and interpolate: the map is smooth.
    step = 4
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
    map1, map2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)
    canvas = _Canvas(s, offset, cw, ch, map1, map2, mx, my)
    cache["render_canvas"] = canvas
    log.debug("render canvas %dx%d (scale %.3f) for a %dx%d camera", cw, ch, s, W, H)
    return canvas


# --------------------------------------------------------------------------- rendering
def _warp_texture(
    canvas_img: NDArray[np.uint8], tex: NDArray[np.uint8], quad: NDArray[np.float64]
) -> None:
    """Warp ``tex`` (its continuous outline) onto ``quad`` (TL TR BR BL) of ``canvas_img``."""
    ch, cw = canvas_img.shape[:2]
    x0 = max(int(math.floor(quad[:, 0].min())) - 1, 0)
    y0 = max(int(math.floor(quad[:, 1].min())) - 1, 0)
    x1 = min(int(math.ceil(quad[:, 0].max())) + 2, cw)
    y1 = min(int(math.ceil(quad[:, 1].max())) + 2, ch)
    if x1 <= x0 or y1 <= y0:
        return
    h, w = tex.shape[:2]
    src = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]], np.float32)
    dst = (quad - [x0, y0]).astype(np.float32)
    H = cv2.getPerspectiveTransform(src, dst)
    roi = np.ascontiguousarray(canvas_img[y0:y1, x0:x1])
    cv2.warpPerspective(
        tex,
        H,
        (x1 - x0, y1 - y0),
        dst=roi,
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_TRANSPARENT,
    )
    canvas_img[y0:y1, x0:x1] = roi


def _choose_level(quad: NDArray[np.float64], side_modules: int) -> int:
    """Index of the finest mip level whose texels are no smaller than the image's pixels.

    Bilinear sampling of texels at least a pixel wide spreads each edge over about a pixel, as a
    camera's pixel area does; finer texels would be point-sampled (aliased, edges snapped to the
    pixel grid).
    """
    edges = np.linalg.norm(quad[[1, 2, 3, 0]] - quad, axis=1)
    px_per_module = float(edges.max()) / side_modules
    level = 0
    for i, ppm in enumerate(MIP_LEVELS):
        if ppm <= px_per_module:
            level = i
    return level


def _check_pose(
    R_world_optical: ArrayLike, t_world_optical: ArrayLike, blur_sigma: float, noise_sigma: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    R = np.asarray(R_world_optical, dtype=float)
    t = np.asarray(t_world_optical, dtype=float).reshape(-1)
    if (
        R.shape != (3, 3)
        or not np.allclose(R.T @ R, np.eye(3), atol=1e-6)
        or not (np.linalg.det(R) > 0)
    ):
        raise ValueError("R_world_optical must be a 3x3 rotation matrix")
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise ValueError("t_world_optical must be 3 finite numbers")
    if (
        blur_sigma < 0
        or noise_sigma < 0
        or not (math.isfinite(blur_sigma) and math.isfinite(noise_sigma))
    ):
        raise ValueError("blur_sigma and noise_sigma must be finite and >= 0")
    return R, t


def _start(canvas: _Canvas, rng: np.random.Generator, background: bool) -> NDArray[np.uint8]:
    if background:
        bg = _background(canvas.height, canvas.width)
        ox, oy = (int(v) for v in rng.integers(0, _BG_MARGIN + 1, size=2))
        return bg[oy : oy + canvas.height, ox : ox + canvas.width].copy()
    return np.full((canvas.height, canvas.width, 3), 128, np.uint8)


def _distort(img: NDArray[np.uint8], canvas: _Canvas) -> NDArray[np.uint8]:
    if canvas.map1 is None:
        return img
    out = cv2.remap(
        img,
        canvas.map1,
        canvas.map2,
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(0, 0, 0),
    )
    return np.asarray(out, np.uint8)


def _degrade(
    img: NDArray[np.uint8], rng: np.random.Generator, blur_sigma: float, noise_sigma: float
) -> NDArray[np.uint8]:
    if blur_sigma > 0:
        img = np.asarray(cv2.GaussianBlur(img, (0, 0), blur_sigma), np.uint8)
    if noise_sigma > 0:
        H, W = img.shape[:2]
        bank = _noise_bank(H, W)
        n = H * W * 3
        start = int(rng.integers(0, bank.size - n + 1))
        noise = bank[start : start + n].reshape(H, W, 3)
        img = np.asarray(
            cv2.addWeighted(img, 1.0, noise, float(noise_sigma), 0.0, dtype=cv2.CV_8U), np.uint8
        )
    return img


def render_plane(
    camera: CameraModel,
    R_world_optical: ArrayLike,
    t_world_optical: ArrayLike,
    texture: NDArray[np.uint8],
    corners_world: ArrayLike,
    rng: np.random.Generator,
    blur_sigma: float = 0.6,
    noise_sigma: float = 3.0,
    background: bool = True,
) -> NDArray[np.uint8]:
    """Render one planar rectangle (a chessboard, a poster) carrying ``texture``.

    ``corners_world`` (4, 3) are the world positions of the texture's outer corners TL, TR, BR,
    BL (the continuous outline, i.e. pixel (0, 0)'s outer corner is TL). The texture (grey or
    BGR) is area-resampled towards its projected size first, so it is not aliased. Returns the
    BGR image; the caller knows the geometry (project its own 3D points with ``camera``).
    """
    R, t = _check_pose(R_world_optical, t_world_optical, blur_sigma, noise_sigma)
    P = np.asarray(corners_world, dtype=float)
    if P.shape != (4, 3):
        raise ValueError(f"corners_world must be (4, 3), got {P.shape}")
    tex = (
        texture
        if texture.ndim == 3
        else np.asarray(cv2.cvtColor(texture, cv2.COLOR_GRAY2BGR), np.uint8)
    )
    canvas = _canvas(camera)
    img = _start(canvas, rng, background)
    P_o = (P - t) @ R
    if np.all(P_o[:, 2] > NEAR_M):
        quad = canvas.place(camera, P_o)
        edges = np.linalg.norm(quad[[1, 2, 3, 0]] - quad, axis=1)
        h, w = tex.shape[:2]
        scale = max(edges[0], edges[2]) / w, max(edges[1], edges[3]) / h
        if max(scale) < 1.0:
            size = (max(2, int(math.ceil(w * max(scale)))), max(2, int(math.ceil(h * max(scale)))))
            tex = np.asarray(cv2.resize(tex, size, interpolation=cv2.INTER_AREA), np.uint8)
        _warp_texture(img, tex, quad)
    return _degrade(_distort(img, canvas), rng, blur_sigma, noise_sigma)


def render_frame(
    camera: CameraModel,
    R_world_optical: ArrayLike,
    t_world_optical: ArrayLike,
    tags: Sequence[TagPlacement],
    rng: np.random.Generator,
    blur_sigma: float = 0.6,
    noise_sigma: float = 3.0,
    background: bool = True,
    look: Look | None = None,
) -> Render:
    """Render what ``camera`` at pose (R, t) (``p_world = R @ p_optical + t``) sees of ``tags``.

    ``blur_sigma`` (px, Gaussian, 0 = none) and ``noise_sigma`` (grey levels per channel, 0 =
    none); ``background=False`` gives a plain mid-grey background. ``rng`` drives the background
    crop and the noise, so the same seed gives the same image. Tag keys must be unique.
    ``look``: optional low contrast, uneven light, glare or a screen's pixels on every readable
    card (``vision.looks``; None, the default, draws plain printed cards).
    """
    R, t = _check_pose(R_world_optical, t_world_optical, blur_sigma, noise_sigma)
    ids = [tag.key for tag in tags]
    if len(set(ids)) != len(ids):
        raise ValueError(f"tag keys must be unique within one render, got {ids}")

    W, H = camera.width, camera.height
    canvas = _canvas(camera)
    img = _start(canvas, rng, background)

    # Place every card in the optical frame and decide how to draw it.
    items = []
    for tag in tags:
        if not (tag.size_m > 0 and math.isfinite(tag.size_m)):
            raise ValueError(f"tag {tag.tag_id}: size_m must be positive, got {tag.size_m}")
        card_w = tag.square_corners(tag.card_side_m)
        card_o = (card_w - t) @ R
        if np.any(card_o[:, 2] < NEAR_M):
            continue
        _, _, normal = tag.axes()
        view = t - np.array([tag.x, tag.y, tag.z])
        cos_view = float(view @ normal) / max(float(np.linalg.norm(view)), 1e-12)
        quad = canvas.place(camera, card_o)
        if (
            quad[:, 0].max() < 0
            or quad[:, 1].max() < 0
            or quad[:, 0].min() > canvas.width
            or quad[:, 1].min() > canvas.height
        ):
            continue
        if cos_view <= 0.0:
            mode = "back"
        elif cos_view < math.cos(math.radians(EDGE_ON_DEG)):
            mode = "blank"
        else:
            mode = "code"
        depth = float(card_o[:, 2].mean())
        items.append((depth, tag, quad, mode))
    items.sort(key=lambda item: -item[0])

    for _, tag, quad, mode in items:
        if mode == "code":
            pyramid = _card_pyramid_of(tag)
            level = _choose_level(quad, tag.symbol_cells + 2 * tag.margin_cells)
            tex = pyramid[level]
            if look is not None:
                level = len(MIP_LEVELS) - 1 if look.on_screen else level  # unfiltered: moire
                tex = apply_look(pyramid[level], look, MIP_LEVELS[level], WHITE, BLACK, rng)
            _warp_texture(img, tex, quad)
        else:
            grey = CARD_BACK if mode == "back" else WHITE
            pts = np.round(quad * 16).astype(np.int32)
            cv2.fillConvexPoly(img, pts, (grey, grey, grey), cv2.LINE_AA, shift=4)

    img = _distort(img, canvas)

    # Ground truth for the readable codes.
    corners: dict[int, NDArray[np.float64]] = {}
    poses: dict[int, tuple[NDArray[np.float64], NDArray[np.float64]]] = {}
    quads = [(depth, quad) for depth, _, quad, _ in items]
    for depth, tag, _quad, mode in items:
        if mode != "code":
            continue
        code_o = (tag.square_corners() - t) @ R
        px = camera.project(code_o)
        if not np.all(np.isfinite(px)):
            continue
        if np.any(px < -0.5) or np.any(px[:, 0] > W - 0.5) or np.any(px[:, 1] > H - 0.5):
            continue
        code_quad = canvas.place(camera, code_o)
        # Inside the lens model's valid region the distortion map takes the distorted corners
        # back onto the pinhole ones (beyond a fold of the polynomial it does not).
        if not np.allclose(canvas.lookup(px), code_quad, atol=0.5):
            continue
        code_quad = code_quad.astype(np.float32)
        if any(
            d < depth and cv2.intersectConvexConvex(code_quad, q.astype(np.float32))[0] > 0
            for d, q in quads
        ):
            continue
        corners[tag.key] = px
        R_wt, t_wt = tag.pose()
        poses[tag.key] = (R.T @ R_wt, R.T @ (t_wt - t))

    img = _degrade(img, rng, blur_sigma, noise_sigma)
    return Render(
        image=img,
        corners=corners,
        visible=tuple(sorted(corners)),
        poses=poses,
        drawn=tuple(sorted(tag.key for _, tag, _, _ in items)),
    )
