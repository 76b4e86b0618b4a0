"""Render camera frames of landmark tags placed in the world, with exact corner ground truth.

A tag is a white card standing upright (its face vertical) that carries a version-1 QR code
(21x21 modules) of side ``size_m`` with a white quiet zone of :data:`QUIET_MODULES` modules around
it, or (``family="apriltag36h11"``) a square marker of ``size_m`` (its black square, 8 x 8 cells)
with a white margin of ``vision.markers.MARGIN_CELLS`` cells. ``facing`` is the yaw (in ``map``)
of the printed face's outward normal.

Method. The undistorted (pinhole) image of a planar card is a homography of its texture, so each
card is warped with ``cv2.warpPerspective`` onto a background in *undistorted* pixel space (the
canvas, :mod:`vision.canvas`: large enough to hold everything the distorted image sees), and the
lens distortion is then applied with ``cv2.remap`` through a map computed once per camera. Cards
are drawn far to near. Card textures come from a mip-map pyramid (1..16 pixels per module,
area-averaged) so that far codes are not aliased. Then Gaussian blur (the lens / focus), then
Gaussian pixel noise (independent per colour channel, drawn from a precomputed bank at an offset
chosen by ``rng``, which is much faster than fresh normals). :mod:`vision.compose` does this
cheaply: the background (distorted, blurred) is reused and only the pixels near the cards are
redrawn, to the same values. ``grey=True`` renders the frame in one channel (HxW), within
rounding the grey (``cv2.COLOR_BGR2GRAY``) of the colour frame, its noise that of the grey of
the colour noise: what a sensor that reads grey needs, composed in a third of the bytes.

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

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam.landmark_ids import TagFamily, landmark_key
from vision.camera import CameraModel
from vision.canvas import Canvas, canvas_of
from vision.compose import Card, compose, draw_offset
from vision.looks import Look, apply_look
from vision.markers import MARGIN_CELLS, marker_cells, marker_spec
from vision.payload import QR_MODULES, encode_payload, qr_modules

QUIET_MODULES = 4  # the quiet zone the QR standard asks for
EDGE_ON_DEG = 80.0  # viewing angle from the card's normal past which the code is not drawn
NEAR_M = 0.02  # cards with a corner closer than this (along the optical axis) are not drawn
WHITE = 225  # grey level of the card's white
BLACK = 30  # grey level of the printed dark modules
CARD_BACK = 190  # grey level of the card's back
MIP_LEVELS = (1, 2, 4, 8, 16)  # texture pixels per module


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
    """A rendered frame: ``image`` (H, W, 3) uint8 BGR, or (H, W) when rendered grey;
    ``corners`` key -> (4, 2) exact distorted pixel corners of each visible code (TL, TR, BR,
    BL); ``visible`` their keys (sorted); ``poses`` key -> (R_optical_tag, t_optical_tag) for
    every visible code; ``drawn`` the keys of every card drawn at all (readable or not, fully in
    view or not). A key is the tag's landmark key (``TagPlacement.key``; a QR code's ID)."""

    image: NDArray[np.uint8]
    corners: dict[int, NDArray[np.float64]]
    visible: tuple[int, ...]
    poses: dict[int, tuple[NDArray[np.float64], NDArray[np.float64]]] = field(default_factory=dict)
    drawn: tuple[int, ...] = ()


# --------------------------------------------------------------------------- cached resources
@lru_cache(maxsize=256)
def card_pyramid(text: str, ecc: str = "Q", grey: bool = False) -> tuple[NDArray[np.uint8], ...]:
    """The card texture (code + quiet zone, BGR; ``grey``: HxW) at 1, 2, 4, 8, 16 pixels per
    module."""
    return _pyramid(qr_modules(text, ecc), QUIET_MODULES, grey)


@lru_cache(maxsize=256)
def marker_card_pyramid(
    family: str, tag_id: int, grey: bool = False
) -> tuple[NDArray[np.uint8], ...]:
    """A square marker's card texture (marker + white margin, BGR; ``grey``: HxW), as
    :func:`card_pyramid`."""
    return _pyramid(marker_cells(family, tag_id), MARGIN_CELLS, grey)


def _card_pyramid_of(tag: TagPlacement, grey: bool = False) -> tuple[NDArray[np.uint8], ...]:
    if tag.is_qr:
        return card_pyramid(tag.payload, grey=grey)
    return marker_card_pyramid(tag.family, tag.tag_id, grey=grey)


def _pyramid(dark: NDArray[np.bool_], margin: int, grey: bool) -> tuple[NDArray[np.uint8], ...]:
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
        out = np.asarray(lvl if grey else cv2.cvtColor(lvl, cv2.COLOR_GRAY2BGR), np.uint8)
        out.setflags(write=False)
        levels.append(out)
    return tuple(levels)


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


_EYE = np.eye(3)
_ORTHO_TOL = 1e-6 + 1e-5 * _EYE  # np.allclose(R.T @ R, I, atol=1e-6)


def _check_pose(
    R_world_optical: ArrayLike, t_world_optical: ArrayLike, blur_sigma: float, noise_sigma: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    R = np.asarray(R_world_optical, dtype=float)
    t = np.asarray(t_world_optical, dtype=float).reshape(-1)
    if (
        R.shape != (3, 3)
        or not bool(np.all(np.abs(R.T @ R - _EYE) <= _ORTHO_TOL))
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
    canvas = canvas_of(camera)
    offset = draw_offset(rng, background)
    P_o = (P - t) @ R
    cards = []
    if np.all(P_o[:, 2] > NEAR_M):
        quad = canvas.place(camera, P_o)
        edges = np.linalg.norm(quad[[1, 2, 3, 0]] - quad, axis=1)
        h, w = tex.shape[:2]
        scale = max(edges[0], edges[2]) / w, max(edges[1], edges[3]) / h
        if max(scale) < 1.0:
            size = (max(2, int(math.ceil(w * max(scale)))), max(2, int(math.ceil(h * max(scale)))))
            tex = np.asarray(cv2.resize(tex, size, interpolation=cv2.INTER_AREA), np.uint8)
        cards.append(Card(quad, tex))
    return compose(canvas, cards, offset, blur_sigma, noise_sigma, rng)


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
    grey: bool = False,
) -> Render:
    """Render what ``camera`` at pose (R, t) (``p_world = R @ p_optical + t``) sees of ``tags``.

    ``blur_sigma`` (px, Gaussian, 0 = none) and ``noise_sigma`` (grey levels per channel, 0 =
    none); ``background=False`` gives a plain mid-grey background. ``rng`` drives the background
    crop and the noise, so the same seed gives the same image. Tag keys must be unique.
    ``look``: optional low contrast, uneven light, glare or a screen's pixels on every readable
    card (``vision.looks``; None, the default, draws plain printed cards). ``grey``: the image
    in one channel (HxW), within rounding the grey of the colour one (see the module doc); the
    truth is the same.
    """
    R, t = _check_pose(R_world_optical, t_world_optical, blur_sigma, noise_sigma)
    scene = _scene(tuple(tags))
    canvas = canvas_of(camera)
    offset = draw_offset(rng, background)
    items = _place(camera, canvas, R, t, scene)
    cards = [_card(item, scene, look, rng, grey) for item in items]
    corners, poses = _truth(camera, canvas, R, t, scene, items)
    image = compose(canvas, cards, offset, blur_sigma, noise_sigma, rng, grey)
    return Render(
        image=image,
        corners=corners,
        visible=tuple(sorted(corners)),
        poses=poses,
        drawn=tuple(sorted(scene.keys[item.index] for item in items)),
    )


class _Mode(enum.Enum):
    """How a card is drawn: its code, a blank card (seen nearly edge-on), its back."""

    CODE = "code"
    BLANK = "blank"
    BACK = "back"


@dataclass(frozen=True)
class _Scene:
    """What rendering a set of tags needs of them that does not change: their keys, and stacked
    for all of them the world corners (N, 4, 3) of the cards and of the codes, the centres and
    the faces' normals (N, 3), the orientations (N, 3, 3) (all read-only); each card's side in
    modules."""

    tags: tuple[TagPlacement, ...]
    keys: tuple[int, ...]
    cards: NDArray[np.float64]
    codes: NDArray[np.float64]
    centres: NDArray[np.float64]
    normals: NDArray[np.float64]
    R_world_tag: NDArray[np.float64]
    side_modules: tuple[int, ...]


@lru_cache(maxsize=64)
def _scene(tags: tuple[TagPlacement, ...]) -> _Scene:
    keys = tuple(tag.key for tag in tags)
    if len(set(keys)) != len(keys):
        raise ValueError(f"tag keys must be unique within one render, got {list(keys)}")
    for tag in tags:
        if not (tag.size_m > 0 and math.isfinite(tag.size_m)):
            raise ValueError(f"tag {tag.tag_id}: size_m must be positive, got {tag.size_m}")
    poses = [tag.pose() for tag in tags]
    stacked = [
        np.array([tag.square_corners(tag.card_side_m) for tag in tags]).reshape(-1, 4, 3),
        np.array([tag.square_corners() for tag in tags]).reshape(-1, 4, 3),
        np.array([t for _, t in poses]).reshape(-1, 3),
        np.array([tag.axes()[2] for tag in tags]).reshape(-1, 3),
        np.array([R for R, _ in poses]).reshape(-1, 3, 3),
    ]
    for a in stacked:
        a.setflags(write=False)
    cards, codes, centres, normals, R_wt = stacked
    sides = tuple(tag.symbol_cells + 2 * tag.margin_cells for tag in tags)
    return _Scene(tags, keys, cards, codes, centres, normals, R_wt, sides)


@dataclass(frozen=True)
class _Placed:
    """A card in view: the tag's index in the scene, its mean depth (m), its canvas quad, how
    it is drawn; the quad's bounding box and float32 copy (for the hiding test)."""

    index: int
    depth: float
    quad: NDArray[np.float64]
    mode: _Mode
    lo: NDArray[np.float64]
    hi: NDArray[np.float64]
    quad32: NDArray[np.float32]


_COS_EDGE_ON = math.cos(math.radians(EDGE_ON_DEG))


def _place(
    camera: CameraModel,
    canvas: Canvas,
    R: NDArray[np.float64],
    t: NDArray[np.float64],
    scene: _Scene,
) -> list[_Placed]:
    """Every card in front of the camera and on the canvas, far to near."""
    if not scene.tags:
        return []
    card_o = (scene.cards - t) @ R  # (N, 4, 3)
    quads = canvas.place(camera, card_o.reshape(-1, 3)).reshape(-1, 4, 2)
    view = t - scene.centres
    cos_view = np.einsum("ij,ij->i", view, scene.normals) / np.maximum(
        np.sqrt(np.einsum("ij,ij->i", view, view)), 1e-12
    )
    lo, hi = quads.min(axis=1), quads.max(axis=1)
    shown = (
        np.all(card_o[..., 2] >= NEAR_M, axis=1)
        & (hi[:, 0] >= 0)
        & (hi[:, 1] >= 0)
        & (lo[:, 0] <= canvas.width)
        & (lo[:, 1] <= canvas.height)
    )
    depth = card_o[..., 2].mean(axis=1).tolist()
    cos_list = cos_view.tolist()
    quads32 = quads.astype(np.float32)
    items = []
    for i in np.flatnonzero(shown).tolist():
        c = cos_list[i]
        mode = _Mode.BACK if c <= 0.0 else _Mode.BLANK if c < _COS_EDGE_ON else _Mode.CODE
        items.append(_Placed(i, depth[i], quads[i], mode, lo[i], hi[i], quads32[i]))
    items.sort(key=lambda item: -item.depth)
    return items


def _card(
    item: _Placed, scene: _Scene, look: Look | None, rng: np.random.Generator, grey: bool
) -> Card:
    """What to draw for ``item`` (a look draws from ``rng``: call in drawing order); ``grey``:
    its texture in one channel (a look, which may tint, is applied in colour and converted)."""
    if item.mode is not _Mode.CODE:
        return Card(item.quad, grey=CARD_BACK if item.mode is _Mode.BACK else WHITE)
    tag = scene.tags[item.index]
    level = _choose_level(item.quad, scene.side_modules[item.index])
    if look is None:
        return Card(item.quad, _card_pyramid_of(tag, grey)[level])
    level = len(MIP_LEVELS) - 1 if look.on_screen else level  # unfiltered: moire
    tex = apply_look(
        _card_pyramid_of(tag, False)[level], look, MIP_LEVELS[level], WHITE, BLACK, rng
    )
    if grey:
        tex = np.asarray(cv2.cvtColor(tex, cv2.COLOR_BGR2GRAY), np.uint8)
    return Card(item.quad, tex)


_Poses = dict[int, tuple[NDArray[np.float64], NDArray[np.float64]]]


def _truth(
    camera: CameraModel,
    canvas: Canvas,
    R: NDArray[np.float64],
    t: NDArray[np.float64],
    scene: _Scene,
    items: Sequence[_Placed],
) -> tuple[dict[int, NDArray[np.float64]], _Poses]:
    """Corners and poses of the readable codes: drawn as codes, all four corners in the image
    and no nearer card over them."""
    codes = [item for item in items if item.mode is _Mode.CODE]
    if not codes:
        return {}, {}
    W, H = camera.width, camera.height
    code_o = (scene.codes[[item.index for item in codes]] - t) @ R
    px = camera.project(code_o.reshape(-1, 3)).reshape(-1, 4, 2)
    # (NaN, behind the camera, compares False)
    inside = np.all((px >= -0.5) & (px <= [W - 0.5, H - 0.5]), axis=(1, 2))
    if not np.any(inside):
        return {}, {}
    code_quad = canvas.place(camera, code_o.reshape(-1, 3)).reshape(-1, 4, 2)
    # Inside the lens model's valid region the distortion map takes the distorted corners back
    # onto the pinhole ones (beyond a fold of the polynomial it does not): np.allclose's test.
    back = canvas.lookup(px[inside].reshape(-1, 2)).reshape(-1, 4, 2)
    near = np.abs(back - code_quad[inside]) <= 0.5 + 1e-5 * np.abs(code_quad[inside])
    inside[inside] = np.all(near, axis=(1, 2))
    corners: dict[int, NDArray[np.float64]] = {}
    poses: _Poses = {}
    for j in np.flatnonzero(inside).tolist():
        item = codes[j]
        if _hidden(code_quad[j], item.depth, items):
            continue
        key, i = scene.keys[item.index], item.index
        corners[key] = px[j]
        poses[key] = (R.T @ scene.R_world_tag[i], R.T @ (scene.centres[i] - t))
    return corners, poses


def _hidden(code_quad: NDArray[np.float64], depth: float, items: Sequence[_Placed]) -> bool:
    """True if a card nearer than ``depth`` overlaps ``code_quad`` (canvas pixels)."""
    lo, hi = code_quad.min(axis=0), code_quad.max(axis=0)
    quad32 = code_quad.astype(np.float32)
    for other in items:
        if other.depth >= depth:
            continue
        if np.any(other.hi < lo) or np.any(other.lo > hi):
            continue  # the boxes are apart: no overlap
        if cv2.intersectConvexConvex(quad32, other.quad32)[0] > 0:
            return True
    return False
