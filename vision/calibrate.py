"""Chessboard camera calibration with OpenCV: from images to a :class:`CameraModel`.

The board is given by its number of *inner* corners (columns x rows, e.g. 9x6 for a board of
10x7 squares) and its square size. Corners are found with ``cv2.findChessboardCornersSB``
(sub-pixel accurate by itself, robust to strong lens distortion). ``cv2.calibrateCamera`` fits K
and the five coefficients (k1, k2, p1, p2, k3) of OpenCV's standard model, which covers the
PiCar-V's wide (about 120 deg) webcam lens. A view far worse than the others is dropped and the
fit repeated.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from common.errors import PicarSlamError
from vision.camera import CameraModel

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm")
DEFAULT_MIN_BOARDS = 8
OUTLIER_FACTOR = 5.0  # a view whose RMS is this many times the median is dropped ...
OUTLIER_MIN_PX = 1.0  # ... if it is also above this
COVERAGE_GRID = (8, 6)


class CalibrationError(PicarSlamError, RuntimeError):
    """Calibration cannot proceed (too few boards, mixed image sizes, no images...)."""


@dataclass(frozen=True)
class BoardView:
    """One image in which the board was found: its name and the (N, 2) corner pixels."""

    name: str
    corners: NDArray[np.float64]


@dataclass(frozen=True)
class CalibrationResult:
    """The fitted camera, the overall RMS reprojection error (px), each used image's RMS error,
    the names of the images not used (no board found, or dropped as an outlier: those are also
    in ``outliers``), and the board poses (rvec, tvec) and detected corners of the used images."""

    camera: CameraModel
    rms_px: float
    per_image_px: dict[str, float]
    rejected: tuple[str, ...]
    pattern: tuple[int, int]
    square_m: float
    rvecs: tuple[NDArray[np.float64], ...] = ()
    tvecs: tuple[NDArray[np.float64], ...] = ()
    corners: dict[str, NDArray[np.float64]] = field(default_factory=dict)
    coverage: float = 0.0  # share of an 8x6 grid of image cells that holds a board corner
    corners_covered: int = 0  # how many of the four image-corner cells do (0..4)
    outliers: tuple[str, ...] = ()

    @property
    def n_used(self) -> int:
        return len(self.per_image_px)


def parse_pattern(text: str) -> tuple[int, int]:
    """``"9x6"`` -> (9, 6): inner corners per row x per column, each at least 2."""
    parts = text.lower().replace("*", "x").split("x")
    try:
        cols, rows = (int(p) for p in parts)
    except ValueError:
        raise ValueError(f"board must look like 9x6 (inner corners), got {text!r}") from None
    if cols < 2 or rows < 2:
        raise ValueError(f"board needs at least 2x2 inner corners, got {text!r}")
    return cols, rows


def board_points(pattern: tuple[int, int], square_m: float) -> NDArray[np.float32]:
    """The inner corners in the board's plane (z = 0), row by row, as OpenCV orders them."""
    cols, rows = pattern
    grid = np.zeros((rows * cols, 3), np.float32)
    grid[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square_m
    return grid


def find_board(image: NDArray[np.uint8], pattern: tuple[int, int]) -> NDArray[np.float64] | None:
    """The (cols*rows, 2) inner-corner pixels of the board in ``image``, or ``None``.

    ``cv2.findChessboardCornersSB`` only: its corners are sub-pixel accurate without
    ``cornerSubPix``, and unlike the classic ``findChessboardCorners`` it does not report a
    smaller pattern inside a larger board (which would silently spoil the calibration).
    """
    if image is None or image.ndim not in (2, 3) or image.size == 0:
        return None
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if gray.dtype != np.uint8:
        return None
    n = pattern[0] * pattern[1]
    flags = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
    found, corners = cv2.findChessboardCornersSB(gray, pattern, flags=flags)
    if not found or corners is None or len(corners) != n:
        return None
    return corners.reshape(-1, 2).astype(np.float64)


def calibrate(
    images: Iterable[tuple[str, NDArray[np.uint8]]],
    pattern: tuple[int, int],
    square_m: float,
    *,
    min_boards: int = DEFAULT_MIN_BOARDS,
    fix_aspect: bool = False,
    rational: bool = False,
) -> CalibrationResult:
    """Find the board in each ``(name, image)`` and fit the camera.

    ``rational=True`` fits OpenCV's rational model (8 coefficients, k4..k6 too) for lenses the
    standard five do not follow; it needs more, well spread views.

    Raises :class:`CalibrationError` if fewer than ``min_boards`` boards were found, or when the
    images do not all have the same size.
    """
    if not (square_m > 0 and math.isfinite(square_m)):
        raise ValueError(f"square size must be positive, got {square_m}")
    size: tuple[int, int] | None = None
    views: list[BoardView] = []
    rejected: list[str] = []
    n_images = 0
    for name, image in images:
        n_images += 1
        if image is None or image.ndim not in (2, 3) or image.size == 0:
            rejected.append(name)
            log.warning("%s: not an image", name)
            continue
        h, w = image.shape[:2]
        if size is None:
            size = (w, h)
        elif size != (w, h):
            raise CalibrationError(
                f"{name}: image size {w}x{h} differs from the first image's {size[0]}x{size[1]};"
                " calibrate images of one camera at one resolution"
            )
        corners = find_board(image, pattern)
        if corners is None:
            rejected.append(name)
            log.info("%s: no %dx%d board found", name, *pattern)
        else:
            views.append(BoardView(name, corners))
    if n_images == 0 or size is None:
        raise CalibrationError("no images to calibrate from")
    needed = max(min_boards, 1)  # OpenCV's fit asserts on no boards at all
    if len(views) < needed:
        raise CalibrationError(
            f"the {pattern[0]}x{pattern[1]} board was found in only {len(views)} of {n_images} "
            f"images; at least {needed} are needed. Check the board size (inner corners, "
            "e.g. 9x6 for 10x7 squares), light and focus, and show the board at several angles "
            "and across the whole image, corners included."
        )
    result = fit_boards(views, pattern, square_m, size, tuple(rejected), fix_aspect, rational)
    # A view far worse than the rest (a misdetected or bent board) is dropped and the fit redone.
    errs = np.array(list(result.per_image_px.values()))
    limit = max(OUTLIER_MIN_PX, OUTLIER_FACTOR * float(np.median(errs)))
    bad = [v.name for v in views if result.per_image_px[v.name] > limit]
    if bad and len(views) - len(bad) >= min_boards:
        log.warning(
            "dropping %d outlier view(s) above %.2f px: %s", len(bad), limit, ", ".join(bad)
        )
        kept = [v for v in views if v.name not in bad]
        result = fit_boards(
            kept, pattern, square_m, size, tuple(rejected) + tuple(bad), fix_aspect, rational
        )
        result = replace(result, outliers=tuple(bad))
    return result


def fit_boards(
    views: list[BoardView],
    pattern: tuple[int, int],
    square_m: float,
    size: tuple[int, int],
    rejected: tuple[str, ...],
    fix_aspect: bool,
    rational: bool = False,
) -> CalibrationResult:
    """Fit the camera to boards already found (``calibrate`` finds them first)."""
    obj = board_points(pattern, square_m)
    object_points = [obj] * len(views)
    image_points = [v.corners.astype(np.float32).reshape(-1, 1, 2) for v in views]
    w, h = size
    # A wide-lens first guess: half the image width as focal length, principal point centred.
    K0 = np.array([[w / 2.0, 0.0, (w - 1) / 2.0], [0.0, w / 2.0, (h - 1) / 2.0], [0, 0, 1.0]])
    flags = cv2.CALIB_USE_INTRINSIC_GUESS
    if fix_aspect:
        flags |= cv2.CALIB_FIX_ASPECT_RATIO
    if rational:
        flags |= cv2.CALIB_RATIONAL_MODEL
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(
        object_points,
        image_points,
        size,
        K0,
        np.zeros(8 if rational else 5),
        flags=flags,
        criteria=criteria,
    )
    per_image: dict[str, float] = {}
    for view, rvec, tvec in zip(views, rvecs, tvecs, strict=True):
        proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
        err = proj.reshape(-1, 2) - view.corners
        per_image[view.name] = float(np.sqrt(np.mean(np.sum(err**2, axis=1))))
    camera = CameraModel(
        K=np.asarray(K, np.float64),
        dist=np.asarray(dist, np.float64).ravel()[: 8 if rational else 5],
        width=w,
        height=h,
    )
    all_px = np.vstack([v.corners for v in views])
    cells = np.zeros((COVERAGE_GRID[1], COVERAGE_GRID[0]), bool)
    cx = np.clip((all_px[:, 0] / w * COVERAGE_GRID[0]).astype(int), 0, COVERAGE_GRID[0] - 1)
    cy = np.clip((all_px[:, 1] / h * COVERAGE_GRID[1]).astype(int), 0, COVERAGE_GRID[1] - 1)
    cells[cy, cx] = True
    log.info(
        "calibrated from %d boards: RMS %.3f px, fx %.1f fy %.1f",
        len(views),
        rms,
        camera.fx,
        camera.fy,
    )
    return CalibrationResult(
        camera=camera,
        rms_px=float(rms),
        per_image_px=per_image,
        rejected=rejected,
        pattern=pattern,
        square_m=square_m,
        rvecs=tuple(np.asarray(r, np.float64).ravel() for r in rvecs),
        tvecs=tuple(np.asarray(t, np.float64).ravel() for t in tvecs),
        corners={v.name: v.corners for v in views},
        coverage=float(cells.mean()),
        corners_covered=int(cells[0, 0])
        + int(cells[0, -1])
        + int(cells[-1, 0])
        + int(cells[-1, -1]),
    )


def image_files(folder: str | Path) -> list[Path]:
    """The image files in ``folder``, sorted by name (CalibrationError if none or no folder)."""
    path = Path(folder)
    if not path.is_dir():
        raise CalibrationError(f"{path} is not a folder of images")
    files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise CalibrationError(f"{path} holds no image files ({', '.join(IMAGE_SUFFIXES)})")
    return files


def images_in(folder: str | Path) -> Iterator[tuple[str, NDArray[np.uint8]]]:
    """``(file name, image)`` for each readable image file in ``folder`` (sorted by name)."""
    for f in image_files(folder):
        image = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if image is None:
            log.warning("%s: cannot be read as an image, skipped", f.name)
            yield f.name, np.zeros((0, 0), np.uint8)
            continue
        yield f.name, np.asarray(image, np.uint8)


def grab_frames(
    index: int,
    count: int,
    pattern: tuple[int, int],
    *,
    interval_s: float = 1.0,
    timeout_s: float = 120.0,
    width: int | None = None,
    height: int | None = None,
    save_dir: str | Path | None = None,
    capture: Callable[[int], Any] = cv2.VideoCapture,
    max_failed_reads: int = 50,
) -> Iterator[tuple[str, NDArray[np.uint8]]]:
    """Frames with the board in view from camera ``index`` (``cv2.VideoCapture``), at least
    ``interval_s`` apart, until ``count`` were taken or ``timeout_s`` passed. Move the board
    between shots. Optionally saves each kept frame as PNG in ``save_dir``. ``capture`` makes
    the capture object (anything with isOpened/read/set/release; a fake in tests)."""
    cap = capture(index)
    if not cap.isOpened():
        raise CalibrationError(
            f"camera {index} cannot be opened (is it plugged in, is /dev/video{index} there, "
            "and is no other program using it?)"
        )
    if width:
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
    if height:
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
    out = Path(save_dir) if save_dir else None
    if out:
        out.mkdir(parents=True, exist_ok=True)
    try:
        taken = 0
        last = -math.inf
        start = time.monotonic()
        failures = 0
        while taken < count and time.monotonic() - start < timeout_s:
            ok, frame = cap.read()
            if not ok or frame is None:
                failures += 1
                if failures > max_failed_reads:
                    raise CalibrationError(f"camera {index} stopped delivering frames")
                time.sleep(0.05)
                continue
            failures = 0
            now = time.monotonic()
            if now - last < interval_s:
                continue
            if find_board(frame, pattern) is None:
                continue
            last = now
            taken += 1
            name = f"live_{taken:03d}.png"
            if out:
                cv2.imwrite(str(out / name), frame)
            log.info("board %d/%d captured", taken, count)
            yield name, frame
    finally:
        cap.release()
