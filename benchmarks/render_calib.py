"""Renderer speed and calibration accuracy (vision-a's figures for issue 3).

Render: ms (wall and CPU) per 640x480 frame with 5 tags in view (blur 0.6, noise 3,
background), median over frames, OpenCV on one thread, for the FACTS.md pinhole camera and for
a wide (~125 deg) lens with strong barrel distortion (the remap path).

Calibration: chessboards (11x8 inner corners, 22 mm) rendered through that wide lens and
calibrated with ``vision.calibrate``; the focal error and the error of the undistorted corners
against the true lens, for several seeds.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/render_calib.py [--frames 200] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np

# the project root first, so that benchmarks/vision.py does not shadow the vision package
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vision.calibrate import calibrate  # noqa: E402
from vision.camera import CameraModel  # noqa: E402
from vision.mounting import R_BASE_OPTICAL0  # noqa: E402
from vision.render import TagPlacement, render_frame  # noqa: E402
from vision.scenes import chessboard_views, wide_lens  # noqa: E402


def _five_tags(camera: CameraModel) -> list[TagPlacement]:
    """Five 0.10 m tags spread over the view, none hiding another: the same pixel sizes in both
    cameras (ranges scaled by fx / 600), bearings spread wider for the wider lens."""
    k = camera.fx / 600.0
    spread = 1.0 if not camera.has_distortion else 1.9
    spots = [
        (0.8, 0.0, 0.0),
        (1.2, 18.4, 0.4),
        (1.0, -19.3, -0.3),
        (2.0, -7.1, 0.1),
        (1.6, 9.9, 0.2),
    ]
    tags = []
    for i, (r, bearing_deg, yaw) in enumerate(spots):
        b = math.radians(bearing_deg * spread)
        rr = r * k / math.cos(math.radians(bearing_deg))
        tags.append(
            TagPlacement(
                i + 1, rr * math.cos(b), rr * math.sin(b), 0.12 + 0.02 * i, math.pi + b + yaw, 0.1
            )
        )
    return tags


def render_speed(camera: CameraModel, frames: int) -> dict[str, float]:
    tags = _five_tags(camera)
    t = np.array([0.0, 0.0, 0.12])
    rng = np.random.default_rng(0)
    first = time.perf_counter()
    r = render_frame(camera, R_BASE_OPTICAL0, t, tags, rng)  # builds the caches
    first_ms = (time.perf_counter() - first) * 1e3
    times = []
    cpu = []
    for i in range(frames):
        # move the camera a little each frame, as the simulator does
        ti = t + np.array([0.0004 * (i % 25), 0.0003 * (i % 30), 0.0])
        t0, c0 = time.perf_counter(), time.process_time()
        r = render_frame(camera, R_BASE_OPTICAL0, ti, tags, rng)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {
        "ms_per_frame": round(statistics.median(times) * 1e3, 3),
        "cpu_ms_per_frame": round(statistics.median(cpu) * 1e3, 3),
        "ms_p90": round(float(np.percentile(times, 90)) * 1e3, 3),
        "first_frame_ms": round(first_ms, 1),
        "visible_codes": len(r.visible),
    }


def calibration(seed: int, views: int) -> dict[str, float]:
    true = wide_lens()
    shots = chessboard_views(true, np.random.default_rng(seed), views)
    t0 = time.perf_counter()
    res = calibrate(shots, (11, 8), 0.022)
    dt = time.perf_counter() - t0
    cam = res.camera
    px = np.vstack(list(res.corners.values()))
    err = np.linalg.norm(cam.undistort_pixels(px) - true.undistort_pixels(px), axis=1)
    inner = np.linalg.norm(px - [true.cx, true.cy], axis=1) < 200
    return {
        "seed": seed,
        "boards_used": res.n_used,
        "rms_px": round(res.rms_px, 4),
        "fx_err_pct": round(100 * (cam.fx / true.fx - 1), 3),
        "fy_err_pct": round(100 * (cam.fy / true.fy - 1), 3),
        "undist_rms_px": round(float(np.sqrt(np.mean(err**2))), 3),
        "undist_median_px": round(float(np.median(err)), 3),
        "undist_p95_px": round(float(np.percentile(err, 95)), 3),
        "undist_max_px": round(float(err.max()), 3),
        "undist_max_within_200px_px": round(float(err[inner].max()), 3),
        "seconds": round(dt, 1),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--seeds", type=int, nargs="+", default=[42, 1, 2, 3])
    ap.add_argument("--views", type=int, default=28)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--cv-threads", type=int, default=1)
    args = ap.parse_args()
    cv2.setNumThreads(args.cv_threads)

    render = {
        "pinhole": render_speed(CameraModel.default(), args.frames),
        "wide_lens": render_speed(wide_lens(), args.frames),
    }
    calib = [calibration(s, args.views) for s in args.seeds]
    out = {"render": render, "calibration": calib}
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"render, 640x480, 5 tags, OpenCV threads {args.cv_threads}, {args.frames} frames")
    print(
        f"{'camera':<10} {'median ms':>10} {'cpu ms':>8} {'p90 ms':>8} {'first ms':>9} "
        f"{'visible':>8}"
    )
    for name, r in render.items():
        print(
            f"{name:<10} {r['ms_per_frame']:>10.2f} {r['cpu_ms_per_frame']:>8.2f} "
            f"{r['ms_p90']:>8.2f} "
            f"{r['first_frame_ms']:>9.1f} {r['visible_codes']:>8}"
        )
    print(f"\ncalibration through the wide lens, {args.views} rendered boards per seed")
    keys = [
        "seed",
        "boards_used",
        "rms_px",
        "fx_err_pct",
        "fy_err_pct",
        "undist_rms_px",
        "undist_median_px",
        "undist_p95_px",
        "undist_max_px",
        "undist_max_within_200px_px",
        "seconds",
    ]
    short = [
        "seed",
        "used",
        "rms",
        "fx %",
        "fy %",
        "und rms",
        "und med",
        "und p95",
        "und max",
        "max r<200",
        "s",
    ]
    print(" ".join(f"{k:>9}" for k in short))
    for row in calib:
        print(" ".join(f"{row[k]:>9}" for k in keys))
    return 0


if __name__ == "__main__":
    sys.exit(main())
