"""The tag families side by side, and the QR cascade against plain zxing-cpp (for vision.py).

``families``: the same seeded scenes as ``benchmarks/vision.py`` (``vision.scenes.facts_scene``:
640 x 480, fx = fy = 600, 0.10 m tags, yaw +-60 deg, blur sigma 0.4..1.0 px, noise sigma 2..6),
with the range drawn over 0.3..4 m; each scene is rendered once with a QR code and once, from the
same random state, with an AprilTag 36h11 in its place. Each frame goes through the sensor's
chain for that family (decode or detect, edge refinement, undistortion, IPPE_SQUARE, planar range
and bearing). Per range bucket: read rate (the right ID), range error (% of the true range,
median) and bearing error (deg, median); per family ``ms_per_step``, the thread CPU time of
``LandmarkSensor.process`` for a 20-frame step of one scene (0.35..2.5 m) with only that family
enabled, median over steps.

``never_below_zxing``: on every image of ``../shared/data/qr_real``, the QR codes plain
``zxingcpp.read_barcodes`` (default options) reads that the default decoder does not;
``fewer`` is their count (the goal is 0).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from hardware.interfaces import Frame
from slam.geometry import wrap_angle
from slam.landmark_ids import MAX_TAG_ID, TagFamily
from vision.camera import CameraModel
from vision.decoders import RawDetection, make_decoder, missed_reads, zxing_default_reads
from vision.markers import MarkerDetector, identify
from vision.mounting import CameraMounting
from vision.payload import QR_MODULES
from vision.pose import PoseError, range_bearing, solve_tag_pose
from vision.refine import refine_corners
from vision.scenes import CAMERA_HEIGHT, Scene, facts_scene, tag_scene
from vision.sensor import LandmarkSensor, SensorConfig

FAMILY_BUCKETS = ((0.3, 0.6), (0.6, 1.0), (1.0, 1.5), (1.5, 2.0), (2.0, 3.0), (3.0, 4.0))
FAMILIES = (TagFamily.QR, TagFamily.APRILTAG_36H11)
MOUNT = CameraMounting(x=0.0, y=0.0, z=CAMERA_HEIGHT, lens_offset=0.0)  # the scenes' camera


@dataclass
class FamilyBucket:
    lo: float
    hi: float
    codes: int = 0
    read: int = 0
    range_pct: list[float] = field(default_factory=list)
    bearing_deg: list[float] = field(default_factory=list)

    def as_dict(self) -> dict[str, float | None]:
        def med(v: list[float], nd: int) -> float | None:
            return round(float(np.median(v)), nd) if v else None

        return {
            "lo_m": self.lo,
            "hi_m": self.hi,
            "codes": self.codes,
            "read_rate": round(self.read / self.codes, 4) if self.codes else None,
            "range_err_pct": med(self.range_pct, 4),
            "bearing_err_deg": med(self.bearing_deg, 5),
        }


def _as_family(sc: Scene, family: TagFamily) -> Scene:
    tag = sc.tags[0]
    tag_id = tag.tag_id % (MAX_TAG_ID[family] + 1)
    return replace(sc, tags=(replace(tag, tag_id=tag_id, family=family.value),))


class _Reader:
    """One family's decode step: QR through the default decoder, markers through theirs."""

    def __init__(self, family: TagFamily) -> None:
        self.family = family
        self._qr = make_decoder() if family == TagFamily.QR else None
        self._markers = MarkerDetector((family,))

    def read(self, gray: np.ndarray) -> list[RawDetection]:
        return self._qr.decode(gray) if self._qr is not None else self._markers.detect(gray)


def _score(b: FamilyBucket, sc: Scene, gray: np.ndarray, reader: _Reader, cam: CameraModel) -> int:
    """Reads one frame into its bucket; returns the count of wrong IDs read."""
    tag = sc.tags[0]
    b.codes += 1
    hit, wrong = None, 0
    for det in reader.read(gray):
        ident = identify(det)
        if ident is None:
            continue
        if ident.key == tag.key:
            hit = det
        else:
            wrong += 1
    if hit is None:
        return wrong
    b.read += 1
    bordered = reader.family != TagFamily.QR
    ref = refine_corners(gray, hit.corners, cam, hit.modules or QR_MODULES, bordered=bordered)
    try:
        pose = solve_tag_pose(ref.corners_undistorted, cam.K, tag.size_m)
    except PoseError:
        return wrong
    rb = range_bearing(pose, MOUNT)
    b.range_pct.append(abs(rb.range_m - sc.range_m) / sc.range_m * 100.0)
    b.bearing_deg.append(abs(math.degrees(wrap_angle(rb.bearing_rad - sc.bearing_rad))))
    return wrong


def _step_ms(family: TagFamily, cam: CameraModel, steps: int, seed: int) -> float:
    rng = np.random.default_rng(seed + 1000)
    sensor = LandmarkSensor(cam, MOUNT, config=SensorConfig(families=(family.value,)))
    batches = []
    for r in np.linspace(0.35, 2.5, steps):
        sc = tag_scene(
            float(r),
            float(rng.uniform(-1.0, 1.0)),
            rng,
            camera=cam,
            blur_sigma=float(rng.uniform(0.4, 1.0)),
            noise_sigma=float(rng.uniform(2, 6)),
            family=family.value,
        )
        batches.append([Frame(0.025 * i, sc.render(rng).image) for i in range(20)])
    sensor.process(batches[0])  # warm-up
    cpu = []
    for frames in batches:
        c0 = time.thread_time()
        sensor.process(frames)
        cpu.append((time.thread_time() - c0) * 1000.0)
    return float(np.median(cpu))


def families_report(cam: CameraModel, n: int, steps: int, seed: int) -> dict[str, object]:
    """The ``families`` JSON value (see the module doc), plus ``wrong_ids`` per family."""
    readers = {f: _Reader(f) for f in FAMILIES}
    buckets = {f: [FamilyBucket(lo, hi) for lo, hi in FAMILY_BUCKETS] for f in FAMILIES}
    wrong = dict.fromkeys(FAMILIES, 0)
    rng = np.random.default_rng(seed + 77)
    for _ in range(n):
        sc = facts_scene(rng, camera=cam, range_m=(FAMILY_BUCKETS[0][0], FAMILY_BUCKETS[-1][1]))
        state = rng.bit_generator.state
        bi = next(i for i, (lo, hi) in enumerate(FAMILY_BUCKETS) if lo <= sc.range_m <= hi)
        for fam in FAMILIES:
            rng.bit_generator.state = state  # the same background crop and noise for both
            scf = _as_family(sc, fam)
            render = scf.render(rng)
            if scf.tags[0].key not in render.corners:
                continue  # the card is not wholly in view (never for these scenes)
            gray = np.asarray(cv2.cvtColor(render.image, cv2.COLOR_BGR2GRAY), np.uint8)
            wrong[fam] += _score(buckets[fam][bi], scf, gray, readers[fam], cam)
    return {
        fam.value: {
            "ms_per_step": round(_step_ms(fam, cam, steps, seed), 2),
            "wrong_ids": wrong[fam],
            "buckets": [b.as_dict() for b in buckets[fam]],
        }
        for fam in FAMILIES
    }


def never_below_zxing(real_dir: Path) -> dict[str, int]:
    """``{images, fewer}``: the real photos, and the QR codes plain read_barcodes read on them
    that the default decoder missed."""
    dec = make_decoder()
    images = fewer = 0
    for png in sorted(real_dir.glob("*/*.png")):
        img = cv2.imread(str(png), cv2.IMREAD_GRAYSCALE)
        if img is None:
            continue
        gray = np.asarray(img, np.uint8)
        images += 1
        fewer += len(missed_reads(zxing_default_reads(gray), dec.decode(gray)))
    return {"images": images, "fewer": fewer}


def print_families(families: dict[str, dict], nbz: dict[str, int] | None) -> None:
    """The two reports as text tables."""
    print(f"\n{'family':14} {'bucket m':9} {'codes':>5} {'read':>6} {'range %':>8} {'bear deg':>8}")
    for fam, rep in families.items():
        for b in rep["buckets"]:
            rate = "-" if b["read_rate"] is None else f"{100 * b['read_rate']:5.1f}%"
            rng_e = "-" if b["range_err_pct"] is None else f"{b['range_err_pct']:.3f}"
            bear = "-" if b["bearing_err_deg"] is None else f"{b['bearing_err_deg']:.4f}"
            print(
                f"{fam:14} {b['lo_m']:.1f}-{b['hi_m']:.1f}  {b['codes']:>5} {rate:>6} "
                f"{rng_e:>8} {bear:>8}"
            )
        print(
            f"{fam:14} ms per 20-frame step (this family only, 1 thread, CPU): "
            f"{rep['ms_per_step']:.1f}; wrong IDs: {rep['wrong_ids']}"
        )
    if nbz is None:
        print("never below zxing: the real photos are missing (../shared/data/qr_real)")
    else:
        print(
            f"never below zxing: {nbz['fewer']} QR codes read by plain read_barcodes and missed "
            f"by the default decoder, on {nbz['images']} real photos"
        )
