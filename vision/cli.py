"""``picar-slam calibrate`` and ``picar-slam tags``."""

from __future__ import annotations

import argparse
import logging
import math
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

from common.paths import CAMERA_FILE, config_dir
from slam.landmark_ids import DEFAULT_FAMILY, TagFamily

if TYPE_CHECKING:
    import numpy as np
    from numpy.typing import NDArray

log = logging.getLogger(__name__)

BAD_INPUT = 2  # exit codes: a wrong argument, or a failure while working
FAILED = 1


def _fail(message: str, code: int) -> int:
    print(f"picar-slam: error: {message}", file=sys.stderr)
    return code


def _warn(message: str) -> None:
    print(f"picar-slam: warning: {message}", file=sys.stderr)


def default_camera_file() -> Path:
    """Where ``calibrate`` writes and ``serve`` looks: ``$XDG_CONFIG_HOME/picar-slam``."""
    return config_dir() / CAMERA_FILE


def add_commands(sub: argparse._SubParsersAction) -> None:
    cal = sub.add_parser(
        "calibrate",
        help="compute the camera file from chessboard images (or live frames)",
        description=(
            "Chessboard calibration with OpenCV. Show a flat printed chessboard at many angles "
            "and positions, the image corners included (the PiCar-V's wide lens distorts most "
            "there). --board counts INNER corners: a board of 12 x 9 squares is 11x8."
        ),
    )
    src = cal.add_mutually_exclusive_group(required=True)
    src.add_argument("--images", type=Path, help="folder of chessboard photos")
    src.add_argument("--camera", type=int, metavar="INDEX", help="grab frames live from a camera")
    cal.add_argument("--board", default="9x6", help="inner corners, cols x rows (default 9x6)")
    cal.add_argument("--square-mm", type=float, default=25.0, help="square side (default 25)")
    cal.add_argument(
        "--out",
        type=Path,
        default=default_camera_file(),
        help="camera file to write (.json, or .yaml for OpenCV YAML); default: %(default)s, "
        "where `picar-slam serve` finds it",
    )
    cal.add_argument("--min-boards", type=int, default=8, help="refuse below this (default 8)")
    cal.add_argument("--count", type=int, default=20, help="live: boards to capture")
    cal.add_argument("--interval", type=float, default=1.5, help="live: seconds between shots")
    cal.add_argument("--timeout", type=float, default=180.0, help="live: give up after seconds")
    cal.add_argument("--width", type=int, default=640, help="live: frame width (default 640)")
    cal.add_argument("--height", type=int, default=480, help="live: frame height (default 480)")
    cal.add_argument("--save-frames", type=Path, help="live: keep the captured frames here")
    cal.add_argument(
        "--rational",
        action="store_true",
        help="fit the 8-coefficient rational lens model (very wide lenses)",
    )
    cal.set_defaults(func=_calibrate)

    tags = sub.add_parser(
        "tags",
        help="print a sheet of landmark tags (PDF and PNG) at exact size",
        description=(
            "Writes tags.pdf and tags_p<N>.png. Print at 100 % ('actual size'), cut along the "
            "crop marks, keep the white border (the quiet zone), and mount the cards flat and "
            "upright. --size-mm is the side of the code's black square (a QR code's 21 x 21 "
            "modules, an AprilTag's 8 x 8 cells)."
        ),
    )
    tags.add_argument(
        "--ids", type=int, nargs="+", required=True, help="tag IDs (QR 0..9999, AprilTag 0..586)"
    )
    tags.add_argument(
        "--family",
        default=DEFAULT_FAMILY.value,
        choices=[f.value for f in TagFamily],
        help="tag family (default qr); the ID space is per family",
    )
    tags.add_argument("--size-mm", type=float, default=100.0, help="code side (default 100)")
    tags.add_argument("--out", type=Path, default=Path("tags"), help="output folder")
    tags.add_argument("--paper", default="A4", help="A4 (default), A3 or letter")
    tags.add_argument("--dpi", type=int, default=300, help="PNG resolution (default 300)")
    tags.add_argument(
        "--no-size",
        action="store_true",
        help="leave the size out of the QR payload (the registry then gives it; an AprilTag "
        "never carries its size: list it in the registry unless it is the default)",
    )
    tags.set_defaults(func=_tags)


def _calibrate(args: argparse.Namespace) -> int:
    from slam.progress import is_quiet, progress_bars
    from vision.calibrate import (
        CalibrationError,
        calibrate,
        grab_frames,
        image_files,
        images_in,
        parse_pattern,
    )

    try:
        pattern = parse_pattern(args.board)
    except ValueError as exc:
        return _fail(str(exc), BAD_INPUT)
    if not (math.isfinite(args.square_mm) and args.square_mm > 0):
        square = f"{args.square_mm:g} mm"
        return _fail(f"--square-mm must be a positive length in mm (got {square})", BAD_INPUT)
    try:
        source: Iterable[tuple[str, NDArray[np.uint8]]]
        if args.images is not None:
            source = images_in(args.images)
            n_images = len(image_files(args.images))
        else:
            source = grab_frames(
                args.camera,
                args.count,
                pattern,
                interval_s=args.interval,
                timeout_s=args.timeout,
                width=args.width,
                height=args.height,
                save_dir=args.save_frames,
            )
            print(
                f"hold the {args.board} board in front of camera {args.camera}; "
                f"{args.count} shots, {args.interval:g} s apart - move it between shots"
            )
        with progress_bars(is_quiet(args) or args.images is None) as bars:
            if args.images is not None:  # a bar over the photos (live frames count themselves)
                source = bars.track(source, total=n_images, description="chessboard photos")
            result = calibrate(
                source,
                pattern,
                args.square_mm / 1000.0,
                min_boards=args.min_boards,
                rational=args.rational,
            )
    except CalibrationError as exc:
        return _fail(f"calibration refused: {exc}", FAILED)
    cam = result.camera
    print(f"{'image':<32} {'RMS px':>8}")
    for name, err in result.per_image_px.items():
        flag = "  <- high: check this image" if err > 3 * max(result.rms_px, 0.1) else ""
        print(f"{name:<32} {err:8.3f}{flag}")
    for name in result.rejected:
        print(f"{name:<32} {'outlier' if name in result.outliers else 'no board':>8}")
    print(f"boards used: {result.n_used}, rejected: {len(result.rejected)}")
    print(f"RMS reprojection error: {result.rms_px:.3f} px")
    print(
        f"fx {cam.fx:.2f}  fy {cam.fy:.2f}  cx {cam.cx:.2f}  cy {cam.cy:.2f}  "
        f"({cam.width}x{cam.height})"
    )
    names = ["k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"][: len(cam.dist)]
    print(f"distortion {' '.join(names)}: " + " ".join(f"{d:.5f}" for d in cam.dist))
    print(
        f"image coverage: {100 * result.coverage:.0f} % of an 8x6 grid, "
        f"{result.corners_covered} of 4 image corners"
    )
    if result.coverage < 0.6 or result.corners_covered < 4:
        _warn(
            "the boards did not reach all of the image; the wide lens distorts most "
            "near the edges and corners - add shots with the board there"
        )
    if result.rms_px > 1.0:
        _warn("RMS above 1 px - blurred or bent board, or a wrong --board size?")
    try:
        if args.out == default_camera_file():  # the config folder may not be there yet
            args.out.parent.mkdir(parents=True, exist_ok=True)
        cam.save(
            args.out,
            extra={
                "rms_px": round(result.rms_px, 4),
                "n_images": result.n_used,
                "board": args.board,
                "square_mm": args.square_mm,
            },
        )
    except OSError as exc:
        return _fail(f"cannot write the camera file {args.out} ({exc.strerror or exc})", FAILED)
    print(f"camera file written: {args.out}")
    return 0


def _tags(args: argparse.Namespace) -> int:
    from vision.payload import MAX_SIZE_MM
    from vision.tags import write_sheet

    size_mm = args.size_mm
    if not (math.isfinite(size_mm) and size_mm > 0):
        return _fail(f"--size-mm must be a positive length in mm (got {size_mm:g} mm)", BAD_INPUT)
    if not 1 <= round(size_mm) <= MAX_SIZE_MM:
        return _fail(f"--size-mm must be 1..{MAX_SIZE_MM} mm (got {size_mm:g} mm)", BAD_INPUT)
    try:
        files = write_sheet(
            args.out,
            args.ids,
            args.size_mm / 1000.0,
            args.paper,
            args.dpi,
            include_size=not args.no_size,
            family=args.family,
        )
    except ValueError as exc:
        return _fail(str(exc), BAD_INPUT)
    except OSError as exc:
        return _fail(f"cannot write the sheet into {args.out} ({exc.strerror or exc})", FAILED)
    for page, tags in enumerate(files.layout.pages, start=1):
        for tag in tags:
            what = f"payload {tag.payload}" if tag.payload else tag.family.value
            print(f"page {page}: ID {tag.tag_id:<5} {what}")
    print(
        f"written: {files.pdf} and {len(files.pngs)} PNG page(s) at {args.dpi} dpi in "
        f"{args.out} - print at 100 % (actual size) and check the code measures "
        f"{args.size_mm:g} mm"
    )
    return 0
