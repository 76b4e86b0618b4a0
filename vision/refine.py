"""Sub-pixel refinement of a QR code's four outer corners by fitting its four outer edges.

Why not ``cv2.cornerSubPix``: a QR code's outer corners are corners of finder patterns (TL, TR,
BL) or a virtual corner where two module rows meet (BR, often light), so a saddle-point or
gradient-orthogonality refinement on a small window locks onto the wrong structure. The outer
*edges*, though, are long straight dark-to-light steps into the quiet zone, so:

1. Map the rough quad (decoder corners, undistorted) to module coordinates by a homography.
2. Along each of the four edges, at ``samples_per_module`` points per module, sample the image
   along the outward normal (bilinear, at ``step_px`` spacing, in undistorted geometry mapped
   back through the lens model) and find the outermost crossing of the mid level between the
   code's dark (finder-pattern centres) and light (quiet zone) levels: a sub-pixel edge point.
   The levels are scaled by the quiet zone just outside each sample, for uneven lighting.
3. Fit a line to each edge's points, robustly: first on the stretches where the outer module row
   is dark for certain (the finder patterns: 7 modules at each end of the top and left edges,
   the first 7 of the right and bottom edges; a module in from their ends), then using the
   points within a fraction of a module of that line whose neighbours one module away along the
   edge are on it too (an outer module that is light puts its crossing one module inside, and
   next to one, blur along the edge pulls the crossing inwards by up to 0.3 px).
4. Intersect adjacent lines: the four corners, undistorted; then distort them again.

A square marker (AprilTag 36h11, ``bordered=True``) has a black border one cell wide all round,
so all of every edge is a sure stretch and the dark level is read on the border cells.

Everything geometric is done in *undistorted* pixel coordinates (``CameraModel.undistort_pixels``)
since the edges are straight lines only there. Corners come in and go out in the symbol order
TL, TR, BR, BL. When the fit is not trustworthy (too few edge points, a corner moving more than
a module and a half), the rough corners are returned with ``refined=False``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
Float32Array = NDArray[np.float32]  # image samples and the levels they are compared with

QR_MODULES = 21
# (start corner index, end corner index) of each edge, and the finder-pattern stretches of the
# edge (in module units from the start corner) where the outer module row is dark for certain.
_EDGES = ((0, 1), (1, 2), (2, 3), (3, 0))
# np.roll(x, -1) along the corner axis, as plain indexing (np.roll is slow on
# arrays this small, and this runs for every code in every frame)
_NEXT = np.array([1, 2, 3, 0])


def _sure_ranges(n: int, bordered: bool) -> tuple[tuple[tuple[float, float], ...], ...]:
    if bordered:  # a marker's black border: the whole of every edge
        return (((0.0, float(n)),),) * 4
    return (
        ((0.0, 7.0), (n - 7.0, float(n))),  # top: TL and TR finders
        ((0.0, 7.0),),  # right, from TR: the TR finder
        ((n - 7.0, float(n)),),  # bottom, from BR: the BL finder at its end
        ((0.0, 7.0), (n - 7.0, float(n))),  # left, from BL: BL and TL finders
    )


@dataclass(frozen=True)
class RefinedCorners:
    """Refined corners (TL, TR, BR, BL): image (distorted) pixels and undistorted pixels."""

    corners: FloatArray
    corners_undistorted: FloatArray
    refined: bool
    line_rms_px: float = float("nan")
    n_points: int = 0
    inliers: NDArray[np.bool_] | None = None  # (4, S) edge points the lines were fitted to


_DISTORTED_KEY = "refine.has_distortion"  # the camera's cache entry (a camera is immutable)


def _has_distortion(camera: Any) -> bool:
    """``camera.has_distortion``, kept in the camera's own cache (it is asked once per code per
    frame, and computing it costs more than some of the refinement's steps)."""
    cache = getattr(camera, "cache", None)
    if cache is None:
        return bool(camera.has_distortion)
    store: dict[str, Any] = cache()
    known = store.get(_DISTORTED_KEY)
    if known is None:
        known = store[_DISTORTED_KEY] = bool(camera.has_distortion)
    return bool(known)


class _Lens:
    """Undistort / distort pixel coordinates with a CameraModel (or identity without one)."""

    def __init__(self, camera: Any | None) -> None:
        self.camera = camera if camera is not None and _has_distortion(camera) else None

    def undistort(self, px: FloatArray) -> FloatArray:
        if self.camera is None:
            return np.asarray(px, dtype=float)
        return np.asarray(self.camera.undistort_pixels(px), dtype=np.float64)

    def distort(self, px: FloatArray) -> FloatArray:
        """The inverse of ``undistort``: undistorted pixels -> rays (skew included) -> the
        camera's own ``project``."""
        if self.camera is None:
            return np.asarray(px, dtype=float)
        cam = self.camera
        p = px.reshape(-1, 2)
        yn = (p[:, 1] - cam.cy) / cam.fy
        xn = (p[:, 0] - cam.cx - cam.K[0, 1] * yn) / cam.fx
        rays = np.stack([xn, yn, np.ones_like(xn)], axis=1)
        return np.asarray(cam.project(rays), dtype=np.float64).reshape(px.shape)


@lru_cache(maxsize=16)
def _square(n: int) -> NDArray[np.float32]:
    return np.array([[0, 0], [n, 0], [n, n], [0, n]], dtype=np.float32)


def _homography(quad: FloatArray, n: int) -> FloatArray:
    return np.asarray(cv2.getPerspectiveTransform(_square(n), quad.astype(np.float32)), np.float64)


def _apply_h(H: FloatArray, uv: FloatArray) -> FloatArray:
    p = uv @ H[:, :2].T + H[:, 2]
    return p[..., :2] / p[..., 2:3]


def _moments(x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Per-point moments ``(1, x, y, x^2, y^2, x y)`` of (E, S) points about each row's mean
    (so that the sums in ``_fit_lines`` lose no precision), and those means."""
    n = x.shape[1]
    xr, yr = x.sum(axis=1) / n, y.sum(axis=1) / n
    m = np.empty((6, *x.shape))
    m[0] = 1.0
    u, v = np.subtract(x, xr[:, None], out=m[1]), np.subtract(y, yr[:, None], out=m[2])
    np.multiply(u, u, out=m[3])
    np.multiply(v, v, out=m[4])
    np.multiply(u, v, out=m[5])
    return m, xr, yr


def _fit_lines(
    moments: FloatArray, xr: FloatArray, yr: FloatArray, w: NDArray[np.bool_]
) -> FloatArray:
    """Total-least-squares lines ``a x + b y = c`` (unit (a, b)), one per row of (E, S) points
    (given by ``_moments``) with the points where ``w`` is True (at least one a row): the
    (3, E) rows a, b, c. (In plain floats: for four lines numpy's per-call cost dominates.)"""
    lines = []
    sums = (moments * w).sum(axis=2).tolist()
    for sw, sx, sy, sxx, syy, sxy, x0, y0 in zip(*sums, xr.tolist(), yr.tolist(), strict=True):
        mx, my = sx / sw, sy / sw
        cxx, cyy, cxy = sxx - sx * mx, syy - sy * my, sxy - sx * my
        theta = 0.5 * math.atan2(2.0 * cxy, cxx - cyy)  # direction of the largest spread
        a, b = -math.sin(theta), math.cos(theta)
        lines.append((a, b, a * (mx + x0) + b * (my + y0)))
    return np.array(lines).T


def _intersections(lines: FloatArray) -> FloatArray | None:
    """Corner k where line k - 1 meets line k ((3, 4) rows a, b, c): (4, 2), or None when two
    neighbouring lines are (nearly) parallel."""
    a, b, c = lines.tolist()
    out = []
    for k in range(4):
        p = k - 1  # (index -1: the last line)
        det = a[p] * b[k] - b[p] * a[k]
        if abs(det) < 1e-9:
            return None
        out.append(((c[p] * b[k] - b[p] * c[k]) / det, (a[p] * c[k] - c[p] * a[k]) / det))
    return np.array(out)


@dataclass(frozen=True)
class _Layout:
    """Module-space sample positions for a symbol of ``n`` modules (cached per n)."""

    s: FloatArray  # (S,) positions along an edge, modules from its start corner
    uv: FloatArray  # (4S, 2) edge sample points, module coordinates
    edge: NDArray[np.intp]  # (4S,) edge index of each sample
    sure: NDArray[np.bool_]  # (4, S) this and the neighbouring outer modules are finder modules
    centres: FloatArray  # (K, 2) where the dark level is read (finder or border cell centres)
    rows: NDArray[np.intp]  # (4S,) 0, 1, ... (the profiles' row index)
    pad: NDArray[np.bool_]  # (4, samples_per_module) False: beyond an edge's ends
    points: FloatArray  # (4S + K, 2) uv, then centres (mapped by one homography product)


@lru_cache(maxsize=8)
def _layout(n: int, samples_per_module: int, bordered: bool = False) -> _Layout:
    s = (np.arange(samples_per_module * n) + 0.5) / samples_per_module
    s = s[(s > 0.5) & (s < n - 0.5)]
    corners = np.array([[0, 0], [n, 0], [n, n], [0, n]], dtype=float)
    uv, edge, sure = [], [], []
    for e, (a, b) in enumerate(_EDGES):
        uv.append(corners[a] + (s[:, None] / n) * (corners[b] - corners[a]))
        edge.append(np.full(s.size, e))
        m = np.zeros(s.size, dtype=bool)
        for lo, hi in _sure_ranges(n, bordered)[e]:
            m |= (s >= lo + 1.0) & (s <= hi - 1.0)  # one module in from the stretch's ends
        sure.append(m)
    if bordered:  # the corner cells and the middle of each side of the black border
        lo, mid, hi = 0.5, n / 2.0, n - 0.5
        centres = np.array(
            [[lo, lo], [hi, lo], [hi, hi], [lo, hi], [mid, lo], [hi, mid], [mid, hi], [lo, mid]]
        )
    else:
        centres = np.array([[3.5, 3.5], [n - 3.5, 3.5], [3.5, n - 3.5]])
    return _Layout(
        s=s,
        uv=np.concatenate(uv),
        edge=np.concatenate(edge),
        sure=np.stack(sure),
        centres=centres,
        rows=np.arange(4 * s.size),
        pad=np.zeros((4, samples_per_module), dtype=bool),
        points=np.concatenate([*uv, centres]),
    )


@dataclass(frozen=True)
class _Probes:
    """Where one code's image is sampled: the edge profiles and the level points."""

    base: FloatArray  # (4S, 2) undistorted edge sample points
    normal: FloatArray  # (4S, 2) their outward unit normals
    t: FloatArray  # (T,) outward distances along a profile, undistorted px
    profiles: FloatArray  # (4S, T, 2) image (distorted) pixels of the profiles' samples
    extra: FloatArray  # (K + 4S, 2) image pixels: dark-level centres, then the quiet zone


def _probes(
    H: FloatArray,
    lay: _Layout,
    d: FloatArray,
    side: FloatArray,
    module_px: float,
    lens: _Lens,
    step_px: float,
    rough_u: FloatArray,
) -> _Probes:
    """The sample points of the profiles across the edges, through the lens (if any)."""
    half = 0.8 * module_px + 1.5
    t = np.arange(-half, half + 1e-9, step_px)  # outward distance, undistorted px
    # TL, TR, BR, BL run clockwise on screen (y down): the outward normal is (dy, -dx) then.
    # (the sign of the diagonals' cross product is the sign of the quad's signed area)
    (x0, y0), (x1, y1), (x2, y2), (x3, y3) = rough_u.tolist()
    orient = 1.0 if (x2 - x0) * (y3 - y1) - (y2 - y0) * (x3 - x1) > 0 else -1.0
    normals = d[:, ::-1] * np.array([orient, -orient]) / side[:, None]
    mapped = _apply_h(H, lay.points)
    base, centres = mapped[: lay.uv.shape[0]], mapped[lay.uv.shape[0] :]  # (4S, 2), (K, 2)
    normal = normals[lay.edge]
    # Dark level: finder-pattern centres; light level: the quiet zone just past the window.
    quiet = base + (0.4 * module_px + half) * normal
    extra_u = np.concatenate([centres, quiet])
    if lens.camera is None:
        profiles = base[:, None, :] + t[None, :, None] * normal[:, None, :]
        return _Probes(base, normal, t, profiles, extra_u)
    # Through the lens, each short profile is a quadratic through its distorted ends and
    # middle (the error of that over a few pixels is far below 0.01 px): 3 points a profile
    # go through the lens model instead of all T.
    m = base.shape[0]
    d_all = lens.distort(
        np.concatenate([base - half * normal, base, base + half * normal, extra_u])
    )
    pm, p0, pp = d_all[:m, None, :], d_all[m : 2 * m, None, :], d_all[2 * m : 3 * m, None, :]
    u = (t / half)[None, :, None]
    profiles = p0 + u * ((pp - pm) / 2.0) + (u * u) * ((pp - 2.0 * p0 + pm) / 2.0)
    return _Probes(base, normal, t, profiles, d_all[3 * m :])


_FAR_PX = 1e6  # probes this far out miss any image (and their bounds fit OpenCV's int)


def _sample(gray: NDArray[np.uint8], pr: _Probes) -> tuple[Float32Array, Float32Array] | None:
    """The image (bilinear) along the profiles (4S, T) and at the extra points (K + 4S,); -1
    outside the image. None when the probes are not finite or miss the image."""
    pts = np.concatenate([pr.profiles.reshape(-1, 2), pr.extra])
    if not np.abs(pts).max() < _FAR_PX:  # (also when not finite)
        return None
    # sample from a float copy of just the region the probes cover
    bx, by, bw, bh = cv2.boundingRect(pts.astype(np.float32))  # floor(min) .. floor(max)
    h_img, w_img = gray.shape
    x0, y0 = max(bx - 1, 0), max(by - 1, 0)
    x1, y1 = min(bx + bw + 2, w_img), min(by + bh + 2, h_img)
    if not (x1 > x0 + 1 and y1 > y0 + 1):
        return None
    img = gray[y0:y1, x0:x1].astype(np.float32)
    off = np.array([x0, y0], dtype=np.float64)
    maps = ((pr.profiles - off).astype(np.float32), (pr.extra - off).astype(np.float32)[:, None])
    prof, ev = (
        np.asarray(
            cv2.remap(img, m, None, cv2.INTER_LINEAR, None, cv2.BORDER_CONSTANT, -1.0), np.float32
        )
        for m in maps
    )
    return prof, ev.ravel()


def _thresholds(ev: Float32Array, lay: _Layout, spm: int) -> Float32Array | None:
    """The mid level per profile (4S,) from the dark and light samples; None when there is no
    usable contrast."""
    k = lay.centres.shape[0]
    dark_v = ev[:k]
    quiet_v = ev[k:]
    light_v = np.sort(quiet_v[quiet_v >= 0])
    if (dark_v < 0).any() or light_v.size < 4:
        return None
    # the second darkest: the median of a QR code's 3 finder centres; of a marker's 8 border
    # cells (grey at a few px per cell, blur mixes in the white beside them) one near the darkest
    dark = float(np.sort(dark_v)[1])
    light = float(light_v[light_v.size // 2])
    if light - dark < 20.0:
        return None
    # The mid level per profile, for uneven light: the quiet zone just outside this sample
    # gives the local gain, and the dark level is taken to scale with it (light * reflectance).
    # (averaged over a module along each edge, so that pixel noise does not enter)
    S = lay.s.size
    ok_q = quiet_v >= 0
    sums = np.zeros((8, S))
    sums[:4] = np.where(ok_q, quiet_v, 0.0).reshape(4, S)
    sums[4:] = ok_q.reshape(4, S)
    win = cv2.boxFilter(sums, -1, (2 * spm + 1, 1), normalize=False, borderType=cv2.BORDER_CONSTANT)
    qsum, qcnt = win[:4], win[4:]
    q = np.where(qcnt > 0.5, qsum / np.maximum(qcnt, 1.0), light).reshape(-1)
    return (0.5 * (1.0 + dark / light) * q).astype(np.float32)[:, None]


def _edge_points(
    prof: Float32Array, thr: Float32Array, pr: _Probes, lay: _Layout, step_px: float
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """The outermost mid-level crossing along each profile: x, y (4, S) and whether found."""
    # Outermost dark sample along each profile; the crossing lies between it and the next one.
    T = prof.shape[1]
    last = T - 1 - np.argmax((prof < thr)[:, ::-1], axis=1)  # T - 1: none, or none after it
    has = (last < T - 1) & (prof.min(axis=1) >= 0)
    j = np.minimum(last, T - 2)
    i0, i1 = prof[lay.rows, j], prof[lay.rows, j + 1]
    frac = np.minimum(np.maximum((thr[:, 0] - i0) / np.maximum(i1 - i0, 1e-6), 0.0), 1.0)
    t_edge = pr.t[j] + frac * step_px
    e = pr.base + t_edge[:, None] * pr.normal
    S = lay.s.size
    return e[:, 0].reshape(4, S), e[:, 1].reshape(4, S), has.reshape(4, S)


def _robust_lines(
    ex: FloatArray,
    ey: FloatArray,
    ok: NDArray[np.bool_],
    lay: _Layout,
    module_px: float,
    spm: int,
    prior: NDArray[np.bool_] | None,
) -> tuple[FloatArray, NDArray[np.bool_]] | None:
    """Robust line per edge (all four at once): seed on the finder stretches, then take in the
    points on the line (a light outer module puts its crossing a module inside) whose
    neighbours a module away along the edge are on it too (so their outer modules are dark
    and blur along the edge does not move the crossing; beyond an edge's ends: quiet zone).
    The lines ((3, 4): a, b, c) and the points they were fitted to; None when too few."""
    tol = max(0.4 * module_px, 0.5)
    pad = lay.pad
    if prior is not None and prior.shape == ok.shape:
        use, start = ok & prior, 3  # the previous fit's points: one tightening pass
    else:
        use, start = ok & lay.sure, 0
    moments, xr, yr = _moments(ex, ey)
    for it in range(start, 4):
        n_use = use.sum(axis=1)
        if n_use.min() < 3:
            return None
        la, lb, lc = _fit_lines(moments, xr, yr, use)[:, :, None]
        res = np.abs(la * ex + lb * ey - lc)
        if it >= 2:  # then tighten to the spread of the points in use (per edge)
            ranked = np.sort(np.where(use, res, np.inf), axis=1)  # np.nanmedian is slow
            spread = ranked[_EDGE_ROWS, (n_use - 1) // 2] * 1.4826
            tol_e = np.minimum(np.maximum(4.0 * spread, 0.3), tol)[:, None]
        else:
            tol_e = tol
        on = np.concatenate([pad, ok & (res < tol_e), pad], axis=1)
        use = on[:, spm:-spm] & on[:, : -2 * spm] & on[:, 2 * spm :]
    if use.sum(axis=1).min() < 3:
        return None
    return _fit_lines(moments, xr, yr, use), use


_EDGE_ROWS = np.arange(4)


def refine_corners(
    gray: NDArray[np.uint8],
    corners: ArrayLike,
    camera: Any | None = None,
    modules: int = QR_MODULES,
    samples_per_module: int = 2,
    step_px: float = 0.5,
    bordered: bool = False,
    prior: NDArray[np.bool_] | None = None,
) -> RefinedCorners:
    """Refine a QR code's outer corners (TL, TR, BR, BL, distorted pixels) to sub-pixel accuracy.

    ``camera`` (a ``vision.camera.CameraModel``) supplies the lens model; without one the image
    is taken as undistorted. ``modules`` is the symbol's side in modules (21 for version 1).
    ``bordered``: a square marker with a black border all round (``modules`` = its cells, 8 for
    AprilTag 36h11) instead of a QR code.
    ``prior``: the edge points an earlier fit of the same code used (``RefinedCorners.inliers``,
    e.g. in the previous frame of a track); the robust fit then starts from them and runs only
    its two tightening passes instead of all four.
    """
    lens = _Lens(camera)
    rough = np.asarray(corners, dtype=np.float64).reshape(4, 2)
    rough_u = lens.undistort(rough)
    fallback = RefinedCorners(rough.copy(), rough_u, refined=False)
    if gray.ndim != 2 or not np.isfinite(rough_u).all():
        return fallback
    n = modules
    lay = _layout(n, samples_per_module, bordered)
    d = rough_u[_NEXT] - rough_u  # edge vectors TL->TR, TR->BR, BR->BL, BL->TL
    side = np.hypot(d[:, 0], d[:, 1])
    if side.min() < 1e-6:
        return fallback
    module_px = float(side.sum()) / 4.0 / n
    if not module_px > 0.5:
        return fallback
    probes = _probes(_homography(rough_u, n), lay, d, side, module_px, lens, step_px, rough_u)
    sampled = _sample(gray, probes)
    if sampled is None:
        return fallback
    prof, ev = sampled
    thr = _thresholds(ev, lay, samples_per_module)
    if thr is None:
        return fallback
    ex, ey, ok = _edge_points(prof, thr, probes, lay, step_px)
    lines = _robust_lines(ex, ey, ok, lay, module_px, samples_per_module, prior)
    if lines is None:
        return fallback
    abc, use = lines
    la, lb, lc = abc[:, :, None]
    res = la * ex + lb * ey - lc
    count = int(use.sum())
    rss = float((res[use] ** 2).sum())
    out_u = _intersections(abc)  # corner k is where edge (k-1) meets edge k
    if out_u is None or not np.isfinite(out_u).all():
        return fallback
    move = out_u - rough_u
    if float((move * move).sum(axis=1).max()) > (1.5 * module_px + 1.0) ** 2:
        return fallback
    return RefinedCorners(
        corners=lens.distort(out_u),
        corners_undistorted=out_u,
        refined=True,
        line_rms_px=math.sqrt(rss / max(count, 1)),
        n_points=count,
        inliers=use,
    )
