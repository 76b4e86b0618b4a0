"""The renderer as it was before issue 9: every stage on the whole frame (a reference).

``vision.render`` now redraws only the pixels near the cards over a reused background
(``vision.compose``); this module keeps the straightforward whole-frame pipeline it replaced
(crop the background, warp each card, remap the whole canvas, blur the whole frame, add noise
from the bank in floating point), for ``tests/vision/test_render_equivalence.py`` and for
``benchmarks/render_speed.py`` (the "before" column). It shares the renderer's textures, canvas
maps and placement rules (unchanged), not its composition.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from vision.camera import CameraModel
from vision.canvas import Canvas, canvas_of
from vision.compose import BG_MARGIN, background_texture, noise_bank
from vision.looks import Look, apply_look
from vision.render import (
    BLACK,
    CARD_BACK,
    EDGE_ON_DEG,
    MIP_LEVELS,
    NEAR_M,
    WHITE,
    Render,
    TagPlacement,
    _card_pyramid_of,
    _check_pose,
    _choose_level,
)


def _warp_texture(
    canvas_img: NDArray[np.uint8], tex: NDArray[np.uint8], quad: NDArray[np.float64]
) -> None:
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


def _start(canvas: Canvas, rng: np.random.Generator, background: bool) -> NDArray[np.uint8]:
    if background:
        bg = background_texture(canvas.height, canvas.width)
        ox, oy = (int(v) for v in rng.integers(0, BG_MARGIN + 1, size=2))
        return bg[oy : oy + canvas.height, ox : ox + canvas.width].copy()
    return np.full((canvas.height, canvas.width, 3), 128, np.uint8)


def _distort(img: NDArray[np.uint8], canvas: Canvas) -> NDArray[np.uint8]:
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


def _blur(img: NDArray[np.uint8], blur_sigma: float) -> NDArray[np.uint8]:
    if blur_sigma > 0:
        img = np.asarray(cv2.GaussianBlur(img, (0, 0), blur_sigma), np.uint8)
    return img


def _noise(
    img: NDArray[np.uint8], rng: np.random.Generator, noise_sigma: float
) -> NDArray[np.uint8]:
    if noise_sigma > 0:
        H, W = img.shape[:2]
        bank = noise_bank(H, W)
        n = H * W * 3
        start = int(rng.integers(0, bank.size - n + 1))
        noise = bank[start : start + n].reshape(H, W, 3)
        img = np.asarray(
            cv2.addWeighted(img, 1.0, noise, float(noise_sigma), 0.0, dtype=cv2.CV_8U), np.uint8
        )
    return img


def render_plane_reference(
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
    R, t = _check_pose(R_world_optical, t_world_optical, blur_sigma, noise_sigma)
    P = np.asarray(corners_world, dtype=float)
    tex = (
        texture
        if texture.ndim == 3
        else np.asarray(cv2.cvtColor(texture, cv2.COLOR_GRAY2BGR), np.uint8)
    )
    canvas = canvas_of(camera)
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
    return _noise(_blur(_distort(img, canvas), blur_sigma), rng, noise_sigma)


def render_frame_reference(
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
    """``vision.render.render_frame`` as it was (the same arguments, the same meaning)."""
    R, t = _check_pose(R_world_optical, t_world_optical, blur_sigma, noise_sigma)
    W, H = camera.width, camera.height
    canvas = canvas_of(camera)
    img = _start(canvas, rng, background)

    items = []
    for tag in tags:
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
                level = len(MIP_LEVELS) - 1 if look.on_screen else level
                tex = apply_look(pyramid[level], look, MIP_LEVELS[level], WHITE, BLACK, rng)
            _warp_texture(img, tex, quad)
        else:
            grey = CARD_BACK if mode == "back" else WHITE
            pts = np.round(quad * 16).astype(np.int32)
            cv2.fillConvexPoly(img, pts, (grey, grey, grey), cv2.LINE_AA, shift=4)

    img = _distort(img, canvas)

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

    img = _noise(_blur(img, blur_sigma), rng, noise_sigma)
    return Render(
        image=img,
        corners=corners,
        visible=tuple(sorted(corners)),
        poses=poses,
        drawn=tuple(sorted(tag.key for _, tag, _, _ in items)),
    )
