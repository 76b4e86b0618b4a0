"""Benchmark of the QR landmark sensor on renders at known poses (and on the real photos).

Renders (``vision.scenes.facts_scene``, the FACTS.md section 2 setup): 0.10 m codes, 640x480,
fx = fy = 600, planar range 0.3..3 m, yaw +-60 deg, blur sigma 0.4..1.0 px, noise sigma 2..6,
seeded. For each decoder, each frame goes through the sensor's chain: decode, sub-pixel corner
refinement, undistortion, ``solvePnP(IPPE_SQUARE)``, planar range and bearing. Per distance
bucket: read rate (the right payload decoded), corner error (mean over the 4 corners, px, median
over codes; after refinement, and the decoder's own in the text table), range error (% of the
true range, median) and bearing error (deg, median); the text table adds the pose fix from the
tag alone (car position error in cm and yaw error in deg, medians). Any decoded text naming a
landmark other than the one in view counts as a wrong payload.

Timing: ms per 20-frame step of ``LandmarkSensor.process`` (BGR -> grey, decode, refine, PnP,
fusion) per decoder, on one thread (OpenCV and BLAS limited to one), median over steps that
each hold 20 renders of one scene spread over 0.35..2.5 m. ``ms_per_step`` is the thread's CPU
time (the text table adds wall time), so that other work on a shared machine does not count.

Tracking (``tracking`` in the JSON): the CPU ms of one 20-frame step through the sensor as the
loop runs it (tracking codes between full-frame decodes, no budget; the tag families the
world holds, as the service reads them in simulation: QR codes in the default world), on
consecutive frames of the simulated car driving its circle in the default world, steps with
codes in view; beside it ``plain_decode_ms``, ``zxingcpp.read_barcodes(gray)`` with its
default options on one full frame of the same steps (the newest; the median of 3 calls), and
``ratio`` = ms_per_step / plain_decode_ms: what a step costs in plain full-frame decodes.
``untracked_ms_per_step`` is the same steps with every frame decoded in full (tracking off),
``all_families_ms_per_step`` the tracked steps with every family read (QR and AprilTag 36h11,
the sensor's default without a world, e.g. on the car), for comparison. Medians over the
steps.

    .venv/bin/python benchmarks/vision.py                 # table (400 frames)
    .venv/bin/python benchmarks/vision.py --frames 100    # a quick run
    .venv/bin/python benchmarks/vision.py --json          # one JSON object
    .venv/bin/python benchmarks/vision.py --real          # decode rates on ../shared/data/qr_real

The JSON also holds ``families`` (QR and AprilTag 36h11 side by side, 0.3..4 m) and
``never_below_zxing`` (``benchmarks/vision_families.py`` says how they are measured).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vision_families import families_report, never_below_zxing, print_families  # noqa: E402

from hardware.interfaces import Frame  # noqa: E402
from slam.geometry import wrap_angle  # noqa: E402
from vision.camera import CameraModel  # noqa: E402
from vision.decoders import DECODER_NAMES, DEFAULT_DECODER, make_decoder  # noqa: E402
from vision.mounting import CameraMounting  # noqa: E402
from vision.payload import QR_MODULES, parse_payload  # noqa: E402
from vision.pose import PoseError, car_pose_from_tag, range_bearing, solve_tag_pose  # noqa: E402
from vision.refine import refine_corners  # noqa: E402
from vision.scenes import CAMERA_HEIGHT, facts_scene, tag_scene  # noqa: E402
from vision.sensor import LandmarkSensor, SensorConfig  # noqa: E402

BUCKETS = ((0.3, 0.6), (0.6, 1.0), (1.0, 1.5), (1.5, 2.0), (2.0, 3.0))
REAL = ROOT.parent / "shared" / "data" / "qr_real"


@dataclass
class Bucket:
    lo: float
    hi: float
    codes: int = 0
    read: int = 0
    corner: list[float] = field(default_factory=list)
    corner_raw: list[float] = field(default_factory=list)
    range_pct: list[float] = field(default_factory=list)
    bearing_deg: list[float] = field(default_factory=list)
    fix_cm: list[float] = field(default_factory=list)
    fix_deg: list[float] = field(default_factory=list)


def _med(v: list[float]) -> float | None:
    return float(np.median(v)) if v else None


def _bucket_of(r: float) -> int | None:
    for i, (lo, hi) in enumerate(BUCKETS):
        if lo <= r < hi or (i == len(BUCKETS) - 1 and r == hi):
            return i
    return None


def make_frames(
    n: int, seed: int, camera: CameraModel
) -> list[tuple[object, np.ndarray, np.ndarray]]:
    """(scene, grey image, true corners) for ``n`` seeded FACTS.md scenes."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        sc = facts_scene(rng, camera=camera)
        r = sc.render(rng)
        tid = sc.tags[0].tag_id
        if tid not in r.corners:
            continue
        out.append((sc, cv2.cvtColor(r.image, cv2.COLOR_BGR2GRAY), r.corners[tid]))
    return out


def accuracy(name: str, frames, camera: CameraModel) -> tuple[list[Bucket], int]:
    dec = make_decoder(name)
    mount = CameraMounting(x=0.0, y=0.0, z=CAMERA_HEIGHT, lens_offset=0.0)  # the scenes' camera
    buckets = [Bucket(lo, hi) for lo, hi in BUCKETS]
    wrong = 0
    for sc, gray, truth in frames:
        tag = sc.tags[0]
        bi = _bucket_of(sc.range_m)
        if bi is None:
            continue
        b = buckets[bi]
        b.codes += 1
        hit = None
        for det in dec.decode(gray):
            p = parse_payload(det.text)
            if det.text == tag.payload:
                hit = det
            elif p is not None:
                wrong += 1  # a landmark payload that is not the one in view
        if hit is None:
            continue
        b.read += 1
        b.corner_raw.append(float(np.linalg.norm(hit.corners - truth, axis=1).mean()))
        ref = refine_corners(gray, hit.corners, camera, modules=hit.modules or QR_MODULES)
        b.corner.append(float(np.linalg.norm(ref.corners - truth, axis=1).mean()))
        try:
            pose = solve_tag_pose(ref.corners_undistorted, camera.K, tag.size_m)
        except PoseError:
            continue
        rb = range_bearing(pose, mount)
        b.range_pct.append(abs(rb.range_m - sc.range_m) / sc.range_m * 100.0)
        b.bearing_deg.append(abs(math.degrees(wrap_angle(rb.bearing_rad - sc.bearing_rad))))
        fix = car_pose_from_tag(rb, (tag.x, tag.y, tag.z), tag.facing)  # truth: car at origin
        b.fix_cm.append(float(math.hypot(fix[0], fix[1]) * 100.0))
        b.fix_deg.append(abs(math.degrees(fix[2])))
    return buckets, wrong


def time_steps(name: str, camera: CameraModel, steps: int, seed: int) -> tuple[float, float]:
    """Median ms of LandmarkSensor.process over ``steps`` 20-frame steps, one scene each:
    (thread CPU time, wall time). The CPU time is the figure: on a machine shared with other
    work, wall time measures the neighbours too."""
    rng = np.random.default_rng(seed + 1000)
    mount = CameraMounting(x=0.0, y=0.0, z=CAMERA_HEIGHT, lens_offset=0.0)
    config = SensorConfig(decoder=name, families=("qr",))  # the QR chain (families: below)
    sensor = LandmarkSensor(camera, mount, config=config)
    ranges = np.linspace(0.35, 2.5, steps)
    batches = []
    for r in ranges:
        sc = tag_scene(
            float(r),
            float(rng.uniform(-1.0, 1.0)),
            rng,
            camera=camera,
            blur_sigma=float(rng.uniform(0.4, 1.0)),
            noise_sigma=float(rng.uniform(2, 6)),
        )
        batches.append([Frame(0.025 * i, sc.render(rng).image) for i in range(20)])
    sensor.process(batches[0])  # warm-up
    cpu, wall = [], []
    for frames in batches:
        c0, t0 = time.thread_time(), time.perf_counter()
        sensor.process(frames)
        cpu.append((time.thread_time() - c0) * 1000.0)
        wall.append((time.perf_counter() - t0) * 1000.0)
    return float(np.median(cpu)), float(np.median(wall))


def tracking(steps: int, seed: int) -> dict[str, float]:
    """CPU ms per 20-frame step with tracking, and plain zxing per frame (see the module doc)."""
    import zxingcpp  # noqa: PLC0415 - the zxing back end's library

    from hardware.sim.car import make_sim_car  # noqa: PLC0415
    from hardware.sim.config import SimConfig  # noqa: PLC0415
    from hardware.sim.world import default_world  # noqa: PLC0415
    from vision.registry import LandmarkInfo, LandmarkRegistry  # noqa: PLC0415
    from vision.track import TrackConfig  # noqa: PLC0415

    world, cfg = default_world(), SimConfig()
    car = make_sim_car(world, cfg, realtime=False, seed=seed)
    registry = LandmarkRegistry.from_infos(
        [LandmarkInfo(lm.tag_id, lm.size_m) for lm in world.landmarks]
    )
    car.mount.set_pan_tilt(0.3, 0.0)
    car.drive.apply(0.15, 0.175)  # the service's circle
    batches, since = [], 0.0
    while len(batches) < steps and car.clock.now() < 600.0:
        car.clock.advance(0.5)
        infos = car.camera.frame_infos_since(since)
        since = car.clock.now()
        if len(infos) == 20 and all(i.render.visible for i in infos):
            batches.append([Frame(i.stamp, i.render.image) for i in infos])
    out: dict[str, float] = {"steps": float(len(batches))}
    world_families = tuple(sorted({lm.family.value for lm in world.landmarks}))
    runs = (
        ("ms_per_step", True, world_families),
        ("untracked_ms_per_step", False, world_families),
        ("all_families_ms_per_step", True, SensorConfig().families),
    )
    for key, track, families in runs:
        sensor = LandmarkSensor(
            car.camera.model,
            cfg.mounting,
            registry,
            SensorConfig(track=TrackConfig(enabled=track), families=families),
        )
        sensor.process(batches[0], 0.3, 0.0)  # warm-up
        cpu, decoded = [], []
        for frames in batches:
            c0 = time.thread_time()
            step = sensor.process(frames, 0.3, 0.0)
            cpu.append((time.thread_time() - c0) * 1000.0)
            decoded.append(step.frames_decoded)
        out[key] = float(np.median(cpu))
        if key == "ms_per_step":
            out["frames_decoded_per_step"] = float(np.median(decoded))
    plain = []
    for frames in batches:
        gray = cv2.cvtColor(frames[-1].image, cv2.COLOR_BGR2GRAY)
        zxingcpp.read_barcodes(gray)  # warm
        calls = []
        for _ in range(3):
            c0 = time.thread_time()
            zxingcpp.read_barcodes(gray)
            calls.append((time.thread_time() - c0) * 1000.0)
        plain.append(float(np.median(calls)))
    out["plain_decode_ms"] = float(np.median(plain))
    out["ratio"] = out["ms_per_step"] / out["plain_decode_ms"]
    return {k: round(v, 3) for k, v in out.items()}


def real_rates(decoders: list[str]) -> dict[str, dict[str, tuple[int, int]]]:
    out: dict[str, dict[str, tuple[int, int]]] = {}
    decs = {n: make_decoder(n) for n in decoders}
    for d in sorted(p for p in REAL.iterdir() if p.is_dir()):
        pngs = sorted(d.glob("*.png"))
        if d.name.startswith("multi"):
            expected = set((d / "expected.txt").read_text(encoding="utf-8").splitlines()) - {""}
            for n, dec in decs.items():
                found = {x.text for x in dec.decode(cv2.imread(str(pngs[0]), 0))}
                out.setdefault(d.name, {})[n] = (len(expected & found), len(expected))
            continue
        for n, dec in decs.items():
            ok = 0
            for png in pngs:
                want = png.with_suffix(".txt").read_bytes().decode("utf-8")
                ok += any(x.text == want for x in dec.decode(cv2.imread(str(png), 0)))
            out.setdefault(d.name, {})[n] = (ok, len(pngs))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=400, help="renders for the accuracy table")
    ap.add_argument("--steps", type=int, default=10, help="20-frame steps timed per decoder")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--decoders", default=",".join(DECODER_NAMES))
    ap.add_argument(
        "--distortion",
        default="",
        help="lens distortion k1,k2,p1,p2,k3 for renders and pipeline (e.g. -0.32,0.11,0,0,-0.015)",
    )
    ap.add_argument("--family-frames", type=int, default=400, help="renders per family table")
    ap.add_argument(
        "--tracking-steps", type=int, default=10, help="simulated steps for tracking (0: skip)"
    )
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--real", action="store_true", help="decode rates on the real photos")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    with contextlib.suppress(AttributeError):  # OpenCV's QR chatter on stderr
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    decoders = [d for d in args.decoders.split(",") if d]
    for d in decoders:
        if d not in DECODER_NAMES:
            ap.error(f"unknown decoder {d!r}; use {', '.join(DECODER_NAMES)}")

    if args.real:
        rates = real_rates(decoders)
        if args.json:
            print(
                json.dumps(
                    {
                        s: {n: {"read": a, "total": b} for n, (a, b) in v.items()}
                        for s, v in rates.items()
                    }
                )
            )
            return 0
        print("set".ljust(16) + "".join(n.rjust(12) for n in decoders))
        for s, v in rates.items():
            print(s.ljust(16) + "".join(f"{v[n][0]:>5}/{v[n][1]:<3} ".rjust(12) for n in decoders))
        return 0

    camera = CameraModel.default()
    if args.distortion:
        try:
            dist = [float(v) for v in args.distortion.split(",")]
            camera = CameraModel.from_params(600, 600, 320, 240, 640, 480, dist=dist)
        except ValueError as exc:
            ap.error(f"--distortion: {exc}")
    frames = make_frames(args.frames, args.seed, camera)
    result: dict[str, object] = {"default": DEFAULT_DECODER, "decoders": {}}
    wrong_total = 0
    tables = {}
    for name in decoders:
        buckets, wrong = accuracy(name, frames, camera)
        wrong_total += wrong
        ms, wall = time_steps(name, camera, args.steps, args.seed)
        tables[name] = (buckets, ms, wall)
        result["decoders"][name] = {  # type: ignore[index]
            "ms_per_step": round(ms, 2),
            "buckets": [
                {
                    "lo_m": b.lo,
                    "hi_m": b.hi,
                    "read_rate": round(b.read / b.codes, 4) if b.codes else None,
                    "corner_err_px": _r(_med(b.corner), 4),
                    "range_err_pct": _r(_med(b.range_pct), 4),
                    "bearing_err_deg": _r(_med(b.bearing_deg), 5),
                }
                for b in buckets
            ],
        }
    result["wrong_payloads"] = wrong_total
    result["families"] = families_report(camera, args.family_frames, args.steps, args.seed)
    result["never_below_zxing"] = never_below_zxing(REAL) if REAL.is_dir() else None
    if args.tracking_steps > 0:
        result["tracking"] = tracking(args.tracking_steps, args.seed)
    if args.json:
        print(json.dumps(result))
        return 0
    lens = f", distortion {camera.dist.tolist()}" if camera.has_distortion else ""
    print(
        f"{len(frames)} renders (seed {args.seed}), 0.10 m codes, 640x480, fx=fy=600{lens}; "
        f"default decoder: {DEFAULT_DECODER}"
    )
    head = (
        f"{'decoder':8} {'bucket m':9} {'codes':>5} {'read':>6} {'corner px':>9} "
        f"{'(raw)':>6} {'range %':>8} {'bear deg':>8} {'fix cm':>7} {'fix deg':>7}"
    )
    print(head)
    print("-" * len(head))
    for name, (buckets, ms, wall) in tables.items():
        for b in buckets:
            rate = f"{100 * b.read / b.codes:5.1f}%" if b.codes else "    -"
            print(
                f"{name:8} {b.lo:.1f}-{b.hi:.1f}  {b.codes:>5} {rate:>6} "
                f"{_f(_med(b.corner), 3):>9} {_f(_med(b.corner_raw), 2):>6} "
                f"{_f(_med(b.range_pct), 3):>8} {_f(_med(b.bearing_deg), 4):>8} "
                f"{_f(_med(b.fix_cm), 2):>7} {_f(_med(b.fix_deg), 2):>7}"
            )
        print(
            f"{name:8} ms per 20-frame step (decode+refine+PnP+fusion, 1 thread): "
            f"{ms:.1f} CPU ({wall:.1f} wall)"
        )
        print("-" * len(head))
    print(f"wrong payloads: {wrong_total}")
    print_families(result["families"], result["never_below_zxing"])  # type: ignore[arg-type]
    tr = result.get("tracking")
    if isinstance(tr, dict):
        print(
            f"tracking, {tr['steps']:.0f} steps of the simulated car (20 frames, codes in view): "
            f"{tr['ms_per_step']:.1f} CPU ms per step ({tr['frames_decoded_per_step']:.0f} "
            f"frames decoded in full), {tr['untracked_ms_per_step']:.1f} with every frame "
            f"decoded, {tr['all_families_ms_per_step']:.1f} reading every family; plain zxing "
            f"{tr['plain_decode_ms']:.1f} ms per frame; ratio {tr['ratio']:.2f}"
        )
    return 0


def _r(v: float | None, nd: int) -> float | None:
    return None if v is None else round(v, nd)


def _f(v: float | None, nd: int) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


if __name__ == "__main__":
    raise SystemExit(main())
