"""Compose a rendered frame: a background, cards drawn on the canvas, the lens, blur and noise.

What a frame is (the renderer's model): cards drawn far to near on a canvas that holds the
background (a fixed cluttered texture cropped at an offset, or plain grey), the lens distortion
(``cv2.remap`` through the canvas's map), Gaussian blur, then Gaussian pixel noise (independent
per colour channel) from a fixed bank at a random start.

A grey frame (``grey=True``: what the sensor reads of a frame no one shows) is composed in one
channel by the same stages: the background's grey (``cv2.cvtColor`` of the colour texture,
cached like it), grey cards, the same lens and blur, and noise of sigma
:data:`GREY_NOISE_SCALE` times the colour sigma: the noise of the grey of a colour frame
(independent channel noise through the BT.601 weights), so the grey frame is, within rounding,
the grey of the colour one (``tests/vision/test_render_grey.py``), composed in a third of
the bytes.

How it is computed:

- Without lens distortion (the canvas is the image) only the pixels near the cards are computed
  per frame. The blur (radius ``r``) is local, so the background's blur is computed once per
  ``blur_sigma`` on the whole texture, and a crop of it is exact except within ``r`` of the
  frame's edge (where the blur reflects at the frame's border): those four bands are redrawn.
  A card changes the pixels of its drawing box ``B``, and after the blur those of ``B`` grown
  by ``r``; they are redrawn from the background and the cards on ``B`` grown by ``2 r``
  (cards that close together are redrawn as one region). Each pixel comes out exactly as a
  whole-frame pass would give it (``tests/vision/test_render_equivalence.py``).
- With lens distortion every stage runs on the whole frame (the background's crop offset changes
  every frame and the remap mixes it in everywhere: no part is the same from frame to frame).
- The noise bank is kept split in two uint8 banks (the positive and negative parts of
  ``round(sigma * n)``) per ``noise_sigma``, so the noise is two saturating uint8 passes. It
  equals adding ``sigma * n`` in floating point and rounding, except at rounding ties (1 grey
  level, a few pixels in a million).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import NDArray

from vision.canvas import Canvas

BG_MARGIN = 64  # the background texture is this much larger than the canvas: the crop's play
PLAIN_GREY = 128  # the background with background=False
NOISE_BANK_FRAMES = 2  # the noise bank holds this many frames' worth of normals
NOISE_CACHE = 4  # split noise banks kept (one per image size and noise sigma, grey's its own)
BLURRED_CACHE = 8  # blurred backgrounds kept (one per size, texture, blur_sigma, colour/grey)
BT601 = (0.114, 0.587, 0.299)  # cv2.COLOR_BGR2GRAY's weights of B, G, R
GREY_NOISE_SCALE = math.sqrt(sum(w * w for w in BT601))  # 0.668: grey noise per channel sigma
_NOISE_SEED = 7
_BACKGROUND_SEED = 20240611

Box = tuple[int, int, int, int]  # pixels [x0, x1) x [y0, y1) as (x0, y0, x1, y1)


@dataclass(frozen=True)
class Card:
    """One card to draw on the canvas: ``texture`` (BGR, or HxW on a grey canvas) warped onto
    ``quad`` (canvas pixels, TL TR BR BL, the texture's continuous outline), or without a
    texture a flat ``grey`` polygon (antialiased)."""

    quad: NDArray[np.float64]
    texture: NDArray[np.uint8] | None = None
    grey: int = 0

    def box(self, width: int, height: int) -> Box | None:
        """The canvas pixels drawing this card may change (None: none of a ``width`` x
        ``height`` canvas)."""
        (lx, ly), (hx, hy) = self.quad.min(axis=0).tolist(), self.quad.max(axis=0).tolist()
        x0 = max(math.floor(lx) - 1, 0)
        y0 = max(math.floor(ly) - 1, 0)
        x1 = min(math.ceil(hx) + 2, width)
        y1 = min(math.ceil(hy) + 2, height)
        return (x0, y0, x1, y1) if x1 > x0 and y1 > y0 else None

    def draw(self, patch: NDArray[np.uint8], ox: int, oy: int, box: Box) -> None:
        """Draw onto ``patch``, whose pixel (0, 0) is canvas pixel (``ox``, ``oy``) and which
        holds ``box`` (this card's :meth:`box`)."""
        if self.texture is None:
            pts = np.round((self.quad - [ox, oy]) * 16).astype(np.int32)
            g = float(self.grey)
            cv2.fillConvexPoly(patch, pts, (g, g, g), cv2.LINE_AA, shift=4)
            return
        x0, y0, x1, y1 = box
        h, w = self.texture.shape[:2]
        H = cv2.getPerspectiveTransform(_outline(w, h), (self.quad - [x0, y0]).astype(np.float32))
        rows, cols = slice(y0 - oy, y1 - oy), slice(x0 - ox, x1 - ox)
        roi = np.ascontiguousarray(patch[rows, cols])
        cv2.warpPerspective(
            self.texture,
            H,
            (x1 - x0, y1 - y0),
            dst=roi,
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_TRANSPARENT,
        )
        patch[rows, cols] = roi


@lru_cache(maxsize=64)
def _outline(width: int, height: int) -> NDArray[np.float32]:
    """The continuous outline (TL TR BR BL) of a ``width`` x ``height`` texture."""
    w, h = width - 0.5, height - 0.5
    out = np.array([[-0.5, -0.5], [w, -0.5], [w, h], [-0.5, h]], np.float32)
    out.setflags(write=False)
    return out


def blur_radius(blur_sigma: float) -> int:
    """The radius of OpenCV's Gaussian kernel for an 8-bit image at ``blur_sigma`` (0: none)."""
    if blur_sigma <= 0:
        return 0
    return (int(round(blur_sigma * 3 * 2 + 1)) | 1) // 2


def draw_offset(rng: np.random.Generator, background: bool) -> tuple[int, int] | None:
    """The background crop's offset (x, y), drawn from ``rng`` (None: a plain background)."""
    if not background:
        return None
    ox, oy = (int(v) for v in rng.integers(0, BG_MARGIN + 1, size=2))
    return ox, oy


def compose(
    canvas: Canvas,
    cards: Sequence[Card],
    offset: tuple[int, int] | None,
    blur_sigma: float,
    noise_sigma: float,
    rng: np.random.Generator,
    grey: bool = False,
) -> NDArray[np.uint8]:
    """The frame (H, W, 3) uint8 of ``cards`` (far to near) on the background at ``offset``
    (None: plain grey), blurred and with noise (its start drawn from ``rng``); ``grey``: the
    frame (H, W) in one channel (the cards' textures grey too), its noise sigma scaled by
    :data:`GREY_NOISE_SCALE`."""
    if canvas.identity:
        img = _compose_regions(canvas, cards, offset, blur_sigma, grey)
    else:
        img = _compose_whole(canvas, cards, offset, blur_sigma, grey)
    if noise_sigma > 0:
        _add_noise(img, rng, noise_sigma * GREY_NOISE_SCALE if grey else noise_sigma)
    return img


# --------------------------------------------------------------------------- the background
@lru_cache(maxsize=8)
def background_texture(height: int, width: int) -> NDArray[np.uint8]:
    """A fixed, cluttered colour texture (seeded), :data:`BG_MARGIN` larger than
    ``height`` x ``width``: smooth blobs, rectangles, lines, fine grain."""
    rng = np.random.default_rng(_BACKGROUND_SEED)
    h, w = height + BG_MARGIN, width + BG_MARGIN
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
def _grey_background(height: int, width: int) -> NDArray[np.uint8]:
    """The grey of :func:`background_texture` (``cv2.COLOR_BGR2GRAY``)."""
    bgr = background_texture(height, width)
    out = np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY), np.uint8)
    out.setflags(write=False)
    return out


@lru_cache(maxsize=4)
def _plain(height: int, width: int, grey: bool) -> NDArray[np.uint8]:
    shape = (height + BG_MARGIN, width + BG_MARGIN) + (() if grey else (3,))
    out = np.full(shape, PLAIN_GREY, np.uint8)
    out.setflags(write=False)
    return out


def _texture(height: int, width: int, textured: bool, grey: bool) -> NDArray[np.uint8]:
    if not textured:
        return _plain(height, width, grey)
    return _grey_background(height, width) if grey else background_texture(height, width)


def _crop(
    tex: NDArray[np.uint8], offset: tuple[int, int] | None, width: int, height: int
) -> NDArray[np.uint8]:
    ox, oy = offset if offset is not None else (0, 0)
    return tex[oy : oy + height, ox : ox + width]


@lru_cache(maxsize=BLURRED_CACHE)
def _blurred_texture(
    height: int, width: int, textured: bool, sigma: float, grey: bool
) -> NDArray[np.uint8]:
    tex = _texture(height, width, textured, grey)
    out = np.asarray(cv2.GaussianBlur(tex, (0, 0), sigma), np.uint8)
    out.setflags(write=False)
    return out


def _blur(img: NDArray[np.uint8], blur_sigma: float) -> NDArray[np.uint8]:
    if blur_sigma <= 0:
        return img
    return np.asarray(cv2.GaussianBlur(img, (0, 0), blur_sigma), np.uint8)


# --------------------------------------------------------------------------- whole frame
def _compose_whole(
    canvas: Canvas,
    cards: Sequence[Card],
    offset: tuple[int, int] | None,
    blur_sigma: float,
    grey: bool,
) -> NDArray[np.uint8]:
    """Every stage on the whole canvas and frame (the lens's path)."""
    W, H = canvas.width, canvas.height
    img = _crop(_texture(H, W, offset is not None, grey), offset, W, H).copy()
    for card, box in _boxed(cards, W, H):
        card.draw(img, 0, 0, box)
    if canvas.map1 is not None and canvas.map2 is not None:
        img = np.asarray(
            cv2.remap(
                img,
                canvas.map1,
                canvas.map2,
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=(0, 0, 0),
            ),
            np.uint8,
        )
    return _blur(img, blur_sigma)


# --------------------------------------------------------------------------- regions
def _compose_regions(
    canvas: Canvas,
    cards: Sequence[Card],
    offset: tuple[int, int] | None,
    blur_sigma: float,
    grey: bool,
) -> NDArray[np.uint8]:
    """The pinhole path: the blurred background, and the pixels near the cards and the frame's
    edge redrawn."""
    W, H = canvas.width, canvas.height
    textured = offset is not None
    source = _crop(_texture(H, W, textured, grey), offset, W, H)
    r = blur_radius(blur_sigma)
    if r > 0:
        base = _crop(_blurred_texture(H, W, textured, blur_sigma, grey), offset, W, H)
    else:
        base = source
    img = base.copy()
    if r > 0:
        _redraw_edges(img, source, blur_sigma, r)
    boxed = _boxed(cards, W, H)
    drawn = [card for card, _ in boxed]
    boxes = [box for _, box in boxed]
    for members in _regions(boxes, 2 * r):
        group = [boxes[i] for i in members]
        write = _grow(_union(group), r, W, H)
        _redraw(img, source, [drawn[i] for i in members], group, write, blur_sigma)
    return img


def _boxed(cards: Sequence[Card], W: int, H: int) -> list[tuple[Card, Box]]:
    """The cards that reach into the frame, with their boxes."""
    out: list[tuple[Card, Box]] = []
    for card in cards:
        box = card.box(W, H)
        if box is not None:
            out.append((card, box))
    return out


def _redraw_edges(
    img: NDArray[np.uint8], source: NDArray[np.uint8], blur_sigma: float, r: int
) -> None:
    """The pixels within the blur's radius ``r`` of the frame's edge, where the blur reflects at
    the border: the top and bottom bands (``2 r`` rows each, stacked) in one blur, the left and
    right ones (transposed, stacked) in another; the rows or columns of a band that meet the
    stack's seam are not kept (``r``: :func:`blur_radius` of ``blur_sigma``)."""
    H, W = img.shape[:2]
    if min(H, W) < 4 * r:  # a tiny frame: redraw it whole
        _redraw(img, source, [], [], (0, 0, W, H), blur_sigma)
        return
    rows = _blur(np.concatenate([source[: 2 * r], source[H - 2 * r :]]), blur_sigma)
    img[:r] = rows[:r]
    img[H - r :] = rows[3 * r :]
    cols = np.concatenate([source[:, : 2 * r], source[:, W - 2 * r :]], axis=1)
    cols = _blur(np.ascontiguousarray(cols.swapaxes(0, 1)), blur_sigma).swapaxes(0, 1)
    img[:, :r] = cols[:, :r]
    img[:, W - r :] = cols[:, 3 * r :]


def _grow(box: Box, r: int, width: int, height: int) -> Box:
    x0, y0, x1, y1 = box
    return max(x0 - r, 0), max(y0 - r, 0), min(x1 + r, width), min(y1 + r, height)


def _union(boxes: Sequence[Box]) -> Box:
    return (
        min(b[0] for b in boxes),
        min(b[1] for b in boxes),
        max(b[2] for b in boxes),
        max(b[3] for b in boxes),
    )


def _near(a: Box, b: Box, gap: int) -> bool:
    """True if ``a`` grown by ``gap`` shares a pixel with ``b``."""
    return a[0] - gap < b[2] and b[0] < a[2] + gap and a[1] - gap < b[3] and b[1] < a[3] + gap


def _regions(boxes: Sequence[Box], gap: int) -> list[list[int]]:
    """Cards (indices, far to near within each) redrawn together: regions whose boxes come
    within ``gap`` of each other are one (a region's redraw reads that far around its box)."""
    regions = [([i], box) for i, box in enumerate(boxes)]
    merged = True
    while merged:
        merged = False
        pairs = ((a, b) for a in range(len(regions)) for b in range(a + 1, len(regions)))
        for a, b in pairs:
            if _near(regions[a][1], regions[b][1], gap):
                members = sorted(regions[a][0] + regions[b][0])
                regions[a] = (members, _union([regions[a][1], regions[b][1]]))
                del regions[b]
                merged = True
                break
    return [members for members, _ in regions]


def _redraw(
    img: NDArray[np.uint8],
    source: NDArray[np.uint8],
    cards: Sequence[Card],
    boxes: Sequence[Box],
    write: Box,
    blur_sigma: float,
) -> None:
    """Recompute the pixels of ``write`` from the background ``source`` and ``cards`` (far to
    near, with their ``boxes``), as the whole-frame blur would give them."""
    H, W = img.shape[:2]
    x0, y0, x1, y1 = _grow(write, blur_radius(blur_sigma), W, H)  # what the blur reads
    if x1 <= x0 or y1 <= y0:
        return
    patch = np.ascontiguousarray(source[y0:y1, x0:x1])
    for card, box in zip(cards, boxes):
        card.draw(patch, x0, y0, box)
    out = _blur(patch, blur_sigma)
    wx0, wy0, wx1, wy1 = write
    img[wy0:wy1, wx0:wx1] = out[wy0 - y0 : wy1 - y0, wx0 - x0 : wx1 - x0]


# --------------------------------------------------------------------------- noise
@lru_cache(maxsize=8)
def noise_bank(height: int, width: int) -> NDArray[np.float32]:
    """Standard normals for :data:`NOISE_BANK_FRAMES` colour frames of ``height`` x ``width``
    (x 3; a grey frame takes a third of a colour frame's)."""
    n = height * width * 3
    bank = np.random.default_rng(_NOISE_SEED).standard_normal(NOISE_BANK_FRAMES * n, np.float32)
    bank.setflags(write=False)
    return bank


@lru_cache(maxsize=NOISE_CACHE)
def _split_noise(
    height: int, width: int, sigma: float
) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    """``round(sigma * bank)`` as its positive and negative parts (uint8, saturated)."""
    bank = noise_bank(height, width)
    up = np.asarray(cv2.multiply(bank, sigma, dtype=cv2.CV_8U), np.uint8).reshape(-1)
    down = np.asarray(cv2.multiply(bank, -sigma, dtype=cv2.CV_8U), np.uint8).reshape(-1)
    up.setflags(write=False)
    down.setflags(write=False)
    return up, down


def _add_noise(img: NDArray[np.uint8], rng: np.random.Generator, sigma: float) -> None:
    """Add the noise to ``img`` (colour or grey) in place, its start in the bank drawn from
    ``rng``."""
    H, W = img.shape[:2]
    n = img.size
    up, down = _split_noise(H, W, float(sigma))
    start = int(rng.integers(0, up.size - n + 1))
    cv2.add(img, up[start : start + n].reshape(img.shape), dst=img)
    cv2.subtract(img, down[start : start + n].reshape(img.shape), dst=img)
