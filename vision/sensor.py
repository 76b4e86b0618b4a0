"""The landmark sensor: a control step's camera frames in, fused range-bearing observations out.

Per frame: check the image (uint8, the camera's size), convert to grey, decode every QR code
(``vision.decoders``) and detect every AprilTag 36h11 (``vision.markers``; ``families`` says
which are read), keep ours (``vision.markers.identify``: QR payloads by
``vision.payload.parse_payload``, others are counted as foreign; a tag is known by its landmark
key, ``slam.landmark_ids``: a QR code's ID, 10000 + an AprilTag's ID), refine the four outer
corners (``vision.refine``, on a marker's black border), undistort them, solve the tag's
pose (``vision.pose``) and turn it into planar range, bearing and facing in base_link with the
camera mounting at the given pan and tilt. Per tag over the step: ``vision.fusion``.

Bounded work per step:

- Full-frame decodes only when needed: the first frame of the step, then at least every
  ``track.decode_period_s`` (a code coming into view is found within it) and on a frame where
  a track was lost, both only when they fit beside the frames still planned (the budget's
  ``has_room_for_more``), and every frame while no code is being followed (a far code that
  one frame does not read, the next may). A decode that has started
  finishes its first pass of each family; the QR cascade's further passes and region retries
  (``vision.decoders.ZxingDecoder``) start only while the budget has room. In between, the
  codes found are followed (``vision.track``): their corners predicted and refined on the
  image around them (only that region is converted to grey), the ID known from the track; a
  track in doubt (poor edge fit, corners jumped, a high PnP reprojection error) has just its
  region decoded again, if the budget has room, and is dropped when its code is not there.
  Tracks carry over to the next step when it follows on (its first frame within
  ``track.max_gap_s`` of theirs, pan and tilt unchanged): their image velocity then predicts
  its first tracked frames (which matters when frames are shed and lie far apart).
- The frames used, at most ``frames_per_step``, are spread evenly over the step (the newest
  always among them), and with ``budget_ms`` shed as the step goes when they would not fit
  (``vision.budget``), down to ``fewest_frames``. ``SensorStep`` says what was done: frames
  decoded and tracked, regions re-decoded, CPU and elapsed ms, the budget, ``degraded`` (why
  fewer frames were used than given) and ``at_minimum``. A frame's ``image`` is read only if
  the frame is used (a simulated frame can then be rendered on demand).

Rules worth knowing:

- The tag's side length comes from the registry's entry for its key, else from the payload's
  optional size (QR only), else the registry's default (``LandmarkRegistry.size_of``).
- A tag needs ``config.fusion.min_frames`` consistent frames in the step for an observation;
  when the step holds fewer usable frames than that, all of them are needed instead (so a
  one-frame call can still observe).
- ``Observation.stamp`` is the median stamp of that tag's frames (the reading is for that
  time: a linear trend over the step, the car moving, is taken out before averaging);
  ``sensor_offset`` is the optical centre projected to the ground at the given pan and tilt;
  ``extras`` hold the spread, the rejected-frame count, the 3D range, the viewing angle from
  the tag's normal (``incidence_rad``) and the PnP reprojection error.
- ``SensorStep.foreign_codes`` counts the distinct foreign texts seen in the step.

Nothing from outside makes it raise: bad frames, degenerate or edge-on tags and duplicate IDs
are reported in ``SensorStep.rejected`` (each with a reason) and logged at debug level.
"""

from __future__ import annotations

import functools
import logging
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Annotated, Any, Protocol

import cv2
import numpy as np
from annotated_types import Interval
from numpy.typing import NDArray
from pydantic import BeforeValidator

from common.config import (
    Bool,
    ConfigError,
    Float,
    PositiveFloat,
    PositiveInt,
    Str,
    config_dataclass,
    validate,
)
from common.config_errors import suggest
from slam.landmark_ids import LandmarkIdError, TagFamily
from vision.budget import StepBudget
from vision.camera import CameraModel
from vision.decoders import (
    DECODER_NAMES,
    DEFAULT_DECODER,
    Decoder,
    DecoderError,
    RawDetection,
    as_gray,
    make_decoder,
)
from vision.detection import Detection
from vision.fusion import FusionConfig, fuse_readings
from vision.markers import (
    DEFAULT_FAMILIES,
    Identified,
    MarkerDetector,
    check_families,
    identify,
)
from vision.mounting import CameraMounting
from vision.observation import Observation
from vision.payload import QR_MODULES
from vision.pose import PoseError, car_pose_from_observation, range_bearing, solve_tag_pose
from vision.refine import RefinedCorners, refine_corners
from vision.registry import LandmarkRegistry
from vision.track import (
    Track,
    TrackConfig,
    follow,
    redecode_region,
    region_of,
    renew_track,
)

log = logging.getLogger(__name__)


MIN_FRAMES_PER_STEP = 5  # the budget's floor: the fusion's robust trend fit needs 5 frames


class FrameLike(Protocol):
    """A frame as the sensor reads it (read-only: frozen dataclasses and lazy frames match)."""

    @property
    def stamp(self) -> float: ...
    @property
    def image(self) -> NDArray[np.uint8]: ...


SensorConfigError = ConfigError  # the one config error (common.config), by its old name


def _one_or_many(value: object) -> object:
    """``families = "qr"`` means ``("qr",)``."""
    return (value,) if isinstance(value, str) else value


@config_dataclass
class SensorConfig:
    """Settings of the landmark sensor.

    ``decoder``: "zxing" (default), "pyzbar" or "opencv"; ``decoder_options`` are passed to it.
    ``frames_per_step``: at most this many frames are used per step, spread over its span.
    ``refine``: sub-pixel corner refinement (on by default; off uses the decoder's corners).
    ``max_incidence_deg``: tags seen more edge-on than this are rejected.
    ``max_reprojection_px``: PnP solutions that reproject worse than this are rejected.
    ``fusion``: the robust per-tag averaging and its noise model (``min_frames`` there).
    ``families``: the tag families read ("qr", "apriltag36h11"; ``vision.markers``).
    ``track``: following codes between full-frame decodes (``vision.track.TrackConfig``).
    ``budget_ms``: the time one step's frames may take (None: no budget); frames are shed to
    keep within it, down to ``min_frames_per_step`` (and never below ``fusion.min_frames``):
    the fewest a robust fusion needs (its trend fit wants ``fusion.detrend_min_frames``, 5).

    Types and ranges are checked by the config validator (:mod:`common.config`): a bad value
    raises :class:`~common.config.ConfigError` naming the key.
    """

    decoder: Str = DEFAULT_DECODER
    decoder_options: Mapping[str, Any] = field(default_factory=dict)
    frames_per_step: PositiveInt = 20
    refine: Bool = True
    max_incidence_deg: Annotated[Float, Interval(gt=0, lt=90)] = 80.0
    max_reprojection_px: PositiveFloat = 3.0
    fusion: FusionConfig = field(default_factory=FusionConfig)
    families: Annotated[tuple[Str, ...], BeforeValidator(_one_or_many)] = tuple(
        f.value for f in DEFAULT_FAMILIES
    )
    track: TrackConfig = field(default_factory=TrackConfig)
    budget_ms: PositiveFloat | None = None
    min_frames_per_step: PositiveInt = MIN_FRAMES_PER_STEP

    def __post_init__(self) -> None:
        try:
            fams = check_families(self.families)
        except LandmarkIdError as exc:
            raise ConfigError("families", str(exc)) from None
        object.__setattr__(self, "families", tuple(f.value for f in fams))
        if self.decoder not in DECODER_NAMES:
            raise ConfigError(
                "decoder",
                f"{self.decoder!r} is not one of {', '.join(DECODER_NAMES)}"
                + suggest(self.decoder, DECODER_NAMES),
            )

    @property
    def fewest_frames(self) -> int:
        """The fewest frames per step the budget may shed down to."""
        return max(self.min_frames_per_step, self.fusion.min_frames)

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> SensorConfig:
        """From a config-file section; unknown keys and bad values raise :class:`ConfigError`
        naming the key."""
        return validate(cls, data)


@dataclass(frozen=True)
class Rejection:
    """Something the sensor could not use, and why (``tag_id`` None for a whole frame)."""

    stamp: float | None
    tag_id: int | None
    reason: str


@dataclass(frozen=True)
class SensorStep:
    """What one control step's frames gave."""

    observations: list[Observation]
    detections: list[Detection]  # the newest usable frame's tags
    frames_used: int
    foreign_codes: int  # distinct foreign (not our payload) texts seen this step
    rejected: list[Rejection] = field(default_factory=list)
    frames_given: int = 0
    newest_stamp: float | None = None
    frames_decoded: int = 0  # frames given a full-frame decode
    frames_tracked: int = 0  # frames where only the known codes were followed
    regions_decoded: int = 0  # small regions re-decoded for tracks in doubt
    cpu_ms: float = 0.0  # CPU time of this thread on the step (frames read lazily included)
    elapsed_ms: float = 0.0  # the time the step took on the budget's clock
    budget_ms: float | None = None
    degraded: str | None = None  # why fewer frames than configured were used, if so
    at_minimum: bool = False  # no more frames were used than the fewest the budget allows


@dataclass
class _Reading:
    stamp: float
    range_m: float
    bearing_rad: float
    facing_rad: float
    range_3d_m: float
    incidence_rad: float
    reprojection_px: float
    size_m: float


class _GrayImage:
    """A frame's grey image, converted from colour only where it is needed: around the tracked
    codes (all that following them reads), or all of it for a full-frame decode."""

    def __init__(self, image: NDArray[np.uint8]) -> None:
        self._image = image
        self._full: NDArray[np.uint8] | None = None
        self.shape: tuple[int, int] = (int(image.shape[0]), int(image.shape[1]))

    def full(self) -> NDArray[np.uint8]:
        if self._full is None:
            self._full = as_gray(self._image)
        return self._full

    def around(self, boxes: Sequence[tuple[int, int, int, int] | None]) -> NDArray[np.uint8]:
        """The grey image, valid inside ``boxes`` (x0, y0, x1, y1) (zero elsewhere)."""
        img = self._image
        if self._full is not None or img.ndim != 3 or img.shape[2] != 3 or None in boxes:
            return self.full()
        out = np.zeros(self.shape, np.uint8)
        for box in boxes:
            assert box is not None  # (excluded above)
            x0, y0, x1, y1 = box
            out[y0:y1, x0:x1] = cv2.cvtColor(img[y0:y1, x0:x1], cv2.COLOR_BGR2GRAY)
        return out


@dataclass(frozen=True)
class _Seen:
    """One of our codes in one frame: its corners, and its reading or why there is none."""

    tag_id: int
    text: str
    ref: RefinedCorners
    reading: _Reading | None
    why: str | None


@dataclass
class _Step:
    """What one step's frames gave so far."""

    transform: tuple[NDArray[np.float64], NDArray[np.float64]]
    budget: StepBudget
    rejected: list[Rejection]
    readings: dict[int, list[_Reading]] = field(default_factory=dict)
    foreign: set[str] = field(default_factory=set)
    tracks: dict[int, Track] = field(default_factory=dict)
    last_decode: float | None = None
    decoded: int = 0
    tracked: int = 0
    regions: int = 0


class LandmarkSensor:
    """Frames of one control step -> fused observations of our landmarks (see module doc).

    ``clock`` is what the budget is measured on (default: elapsed time, ``time.perf_counter``,
    which on a busy or slow core is what the step really takes there); ``cpu_clock`` gives the
    reported CPU time (default ``time.thread_time``). Tests pass fake clocks.
    """

    def __init__(
        self,
        camera: CameraModel,
        mounting: CameraMounting,
        registry: LandmarkRegistry | None = None,
        config: SensorConfig | None = None,
        decoder: Decoder | None = None,
        clock: Callable[[], float] = time.perf_counter,
        cpu_clock: Callable[[], float] = time.thread_time,
    ) -> None:
        self.camera = camera
        self.mounting = mounting
        self.registry = registry if registry is not None else LandmarkRegistry()
        self.config = config if config is not None else SensorConfig()
        self.decoder = (
            decoder
            if decoder is not None
            else make_decoder(self.config.decoder, **dict(self.config.decoder_options))
        )
        self.markers = MarkerDetector(self.config.families)
        self._read_qr = TagFamily.QR.value in self.config.families
        budget_s = None if self.config.budget_ms is None else self.config.budget_ms / 1e3
        self._budget = StepBudget(budget_s, self.config.fewest_frames, clock)
        self._cpu_clock = cpu_clock
        # the tracks at the end of the last step, and the pan and tilt they were seen at
        self._carried: tuple[dict[int, Track], tuple[float, float]] = ({}, (0.0, 0.0))

    # ------------------------------------------------------------------ checks
    def check_image(self, image: Any) -> str | None:
        """Why ``image`` cannot be used (None when it can)."""
        if not isinstance(image, np.ndarray):
            return f"frame image is {type(image).__name__}, not a numpy array"
        if image.size == 0:
            return "frame image is empty"
        if image.dtype != np.uint8:
            return f"frame image has dtype {image.dtype}, expected uint8"
        shape_ok = image.ndim == 2 or (image.ndim == 3 and image.shape[2] in (1, 3))
        if not shape_ok:
            return f"frame image has shape {image.shape}, expected HxW or HxWx3"
        if image.shape[0] != self.camera.height or image.shape[1] != self.camera.width:
            return (
                f"frame image is {image.shape[1]}x{image.shape[0]}, but the camera model is "
                f"{self.camera.width}x{self.camera.height} (calibrate at this resolution)"
            )
        return None

    # ------------------------------------------------------------------ one tag in one frame
    def _locate(self, gray: NDArray[np.uint8], det: RawDetection, modules: int) -> RefinedCorners:
        """The decoder's corners, refined (or as they are, undistorted, with refine off); a
        marker's on its black border."""
        if self.config.refine:
            bordered = det.family != TagFamily.QR.value
            return refine_corners(gray, det.corners, self.camera, modules, bordered=bordered)
        return RefinedCorners(det.corners, self.camera.undistort_pixels(det.corners), False)

    def _reading(
        self, size: float, ref: RefinedCorners, stamp: float, step: _Step
    ) -> tuple[_Reading | None, str | None]:
        """PnP on the corners -> a reading, or why not (edge-on, reprojecting badly)."""
        max_inc = math.radians(self.config.max_incidence_deg)
        try:
            pose = solve_tag_pose(ref.corners_undistorted, self.camera.K, size, max_inc)
        except PoseError as exc:
            return None, f"no pose: {exc}"
        if pose.reprojection_px > self.config.max_reprojection_px:
            return None, (
                f"pose reprojects {pose.reprojection_px:.1f} px off "
                f"(limit {self.config.max_reprojection_px} px)"
            )
        rb = range_bearing(pose, self.mounting, transform=step.transform)
        return (
            _Reading(
                stamp=stamp,
                range_m=rb.range_m,
                bearing_rad=rb.bearing_rad,
                facing_rad=rb.facing_rad,
                range_3d_m=rb.range_3d_m,
                incidence_rad=pose.incidence_rad,
                reprojection_px=pose.reprojection_px,
                size_m=size,
            ),
            None,
        )

    # ------------------------------------------------------------------ one frame
    def _decode_qr(self, gray: NDArray[np.uint8], step: _Step) -> list[RawDetection]:
        """The QR decoder on ``gray``; a cascade's later passes and retries only within the
        step's budget (the first pass always runs)."""
        return self.decoder.decode(gray, room=step.budget.has_room)

    def _decode_frame(self, gray: NDArray[np.uint8], stamp: float, step: _Step) -> list[_Seen]:
        """Full-frame decode: every code of ours read, refined; their tracks started or renewed.
        Each family's first pass runs; the QR cascade's further passes only within the budget."""
        try:
            raw = (self._decode_qr(gray, step) if self._read_qr else []) + self.markers.detect(gray)
        except DecoderError as exc:
            step.rejected.append(Rejection(stamp, None, f"frame not decodable: {exc}"))
            return []
        ours: dict[int, list[tuple[RawDetection, Identified]]] = {}
        for det in raw:
            ident = identify(det)
            if ident is None:
                step.foreign.add(det.text)
                continue
            ours.setdefault(ident.key, []).append((det, ident))
        seen: list[_Seen] = []
        for tag_id, items in ours.items():
            if len(items) > 1:
                step.rejected.append(
                    Rejection(stamp, tag_id, f"tag {tag_id} seen {len(items)} times in one frame")
                )
                step.tracks.pop(tag_id, None)
                continue
            det, ident = items[0]
            modules = det.modules or QR_MODULES
            ref = self._locate(gray, det, modules)
            size = self.registry.size_of(tag_id, ident.payload_size_m)
            reading, why = self._reading(size, ref, stamp, step)
            seen.append(_Seen(tag_id, det.text, ref, reading, why))
            step.tracks[tag_id] = renew_track(
                step.tracks.get(tag_id),
                tag_id,
                det,
                ref,
                modules,
                size,
                stamp,
                self.config.track.max_gap_s,
            )
        for tag_id in [t for t in step.tracks if t not in ours]:
            followed = self._follow(gray, step.tracks[tag_id], stamp, step)
            if followed is None:
                del step.tracks[tag_id]  # lost; this frame was decoded already
            else:
                seen.append(followed)
        return seen

    def _follow(
        self, gray: NDArray[np.uint8], track: Track, stamp: float, step: _Step
    ) -> _Seen | None:
        """The track's code in this frame by edge refinement, re-decoding its region when in
        doubt (within the budget); None when it is lost."""
        cfg = self.config.track
        fol = follow(gray, track, stamp, self.camera, cfg)
        ref, doubt = fol.ref, fol.doubt
        reading, why = None, None
        if doubt is None:
            reading, doubt = self._reading(track.size_m, ref, stamp, step)
        if doubt is not None:
            if not step.budget.has_room():
                return None
            if track.bordered:
                det = redecode_region(gray, self.markers.detect, track, stamp, cfg.region_margin)
            else:
                qr = functools.partial(self._decode_qr, step=step)
                det = redecode_region(gray, qr, track, stamp, cfg.region_margin)
            step.regions += 1
            if det is None:
                return None
            ref = self._locate(gray, det, det.modules or track.modules)
            if ref.refined:
                track.n_points = ref.n_points
            reading, why = self._reading(track.size_m, ref, stamp, step)
        track.moved_to(ref, stamp)
        return _Seen(track.tag_id, track.text, ref, reading, why)

    def _track_frame(
        self, gray: NDArray[np.uint8], stamp: float, step: _Step
    ) -> tuple[list[_Seen], bool]:
        """Follow every track: what was found, and whether a track was lost (dropped)."""
        seen, lost = [], False
        for track in list(step.tracks.values()):
            found = self._follow(gray, track, stamp, step)
            if found is None:
                del step.tracks[track.tag_id]
                lost = True
            else:
                seen.append(found)
        return seen, lost

    def _frame(self, stamp: float, image: Any, step: _Step) -> list[Detection] | None:
        """One frame: decoded in full when due, else its codes followed; None if unusable."""
        why = self.check_image(image)
        if why:
            step.rejected.append(Rejection(stamp, None, why))
            return None
        source = _GrayImage(image)
        cfg = self.config.track
        for tag_id in [t for t, tr in step.tracks.items() if stamp - tr.stamp > cfg.max_gap_s]:
            del step.tracks[tag_id]
        seen: list[_Seen] | None = None
        periodic = (  # (optional: only when it fits beside the frames still planned)
            step.last_decode is None or stamp - step.last_decode >= cfg.decode_period_s - 1e-9
        ) and step.budget.has_room_for_more()
        due = (
            not cfg.enabled
            or not step.tracks  # nothing to follow: look for codes (a far one may read now)
            or step.last_decode is None
            or periodic
        )
        if not due:
            boxes = [
                region_of(t.predict(stamp), source.shape, cfg.region_margin)
                for t in step.tracks.values()
            ]
            seen, lost = self._track_frame(source.around(boxes), stamp, step)
            if lost and step.budget.has_room_for_more():
                seen = None  # a code may have moved or a new one covered it: decode in full
        if seen is None:
            try:
                gray = source.full()
            except DecoderError as exc:
                step.rejected.append(Rejection(stamp, None, f"frame not decodable: {exc}"))
                return None
            seen = self._decode_frame(gray, stamp, step)
            step.last_decode = stamp
            step.decoded += 1
        else:
            step.tracked += 1
        detections = []
        for s in seen:
            detections.append(Detection(s.tag_id, s.ref.corners, stamp, s.ref.refined, s.text))
            if s.reading is None:
                step.rejected.append(Rejection(stamp, s.tag_id, str(s.why)))
            else:
                step.readings.setdefault(s.tag_id, []).append(s.reading)
        return detections

    # ------------------------------------------------------------------ one step
    def process(
        self, frames: Sequence[FrameLike], pan: float = 0.0, tilt: float = 0.0
    ) -> SensorStep:
        """Fuse up to ``frames_per_step`` of the frames, spread over the step, into
        observations (see the module doc). Only the frames used have their ``image`` read."""
        rejected: list[Rejection] = []
        if not (math.isfinite(pan) and math.isfinite(tilt)):
            rejected.append(Rejection(None, None, f"pan/tilt not finite ({pan}, {tilt})"))
            return SensorStep([], [], 0, 0, rejected, len(frames))
        timed: list[tuple[float, FrameLike]] = []
        for fr in frames:
            stamp = getattr(fr, "stamp", None)
            if not isinstance(stamp, int | float) or not math.isfinite(stamp):
                rejected.append(Rejection(None, None, f"frame stamp {stamp!r} is not a number"))
                continue
            timed.append((float(stamp), fr))
        timed.sort(key=lambda p: p[0])
        cpu0 = self._cpu_clock()
        step = _Step(self.mounting.transform(pan, tilt), self._budget, rejected)
        if timed:
            step.tracks = self._tracks_from_last_step(timed[0][0], (pan, tilt))
        wanted = min(len(timed), self.config.frames_per_step)
        newest, used_stamps = self._frames(timed, step)
        spent_s = step.budget.finish()
        self._carried = (step.tracks, (pan, tilt))
        observations = self._fuse(step, len(used_stamps))
        for r in rejected:
            log.debug("rejected (stamp %s, tag %s): %s", r.stamp, r.tag_id, r.reason)
        budget_ms = None if self._budget.budget_s is None else 1e3 * self._budget.budget_s
        degraded = None
        if step.budget.planned < wanted:
            degraded = (
                f"perception budget: {step.budget.planned} of {wanted} frames used "
                f"({1e3 * spent_s:.0f} ms, budget {budget_ms:.0f} ms)"
            )
        return SensorStep(
            observations=observations,
            detections=newest,
            frames_used=len(used_stamps),
            foreign_codes=len(step.foreign),
            rejected=rejected,
            frames_given=len(frames),
            newest_stamp=used_stamps[-1] if used_stamps else None,
            frames_decoded=step.decoded,
            frames_tracked=step.tracked,
            regions_decoded=step.regions,
            cpu_ms=1e3 * (self._cpu_clock() - cpu0),
            elapsed_ms=1e3 * spent_s,
            budget_ms=budget_ms,
            degraded=degraded,
            at_minimum=len(used_stamps) <= self._budget.minimum,
        )

    def _tracks_from_last_step(
        self, first_stamp: float, pan_tilt: tuple[float, float]
    ) -> dict[int, Track]:
        """The last step's tracks, if this step follows on from it (its first frame within
        ``track.max_gap_s`` after theirs, the camera not turned): their velocity then predicts
        this step's first tracked frames (the first frame is decoded in full all the same)."""
        tracks, seen_at = self._carried
        if seen_at != pan_tilt:
            return {}
        gap = self.config.track.max_gap_s
        return {k: t for k, t in tracks.items() if 0.0 < first_stamp - t.stamp <= gap}

    def _frames(
        self, timed: list[tuple[float, FrameLike]], step: _Step
    ) -> tuple[list[Detection], list[float]]:
        """The frames the budget hands out, in time order: the newest one's detections and
        the stamps of the frames used."""
        step.budget.start(len(timed), self.config.frames_per_step)
        newest: list[Detection] = []
        used_stamps: list[float] = []
        while (i := step.budget.next_frame()) is not None:
            stamp, fr = timed[i]
            dets = self._frame(stamp, getattr(fr, "image", None), step)
            step.budget.frame_done()
            if dets is not None:
                newest = dets
                used_stamps.append(stamp)
        return newest, used_stamps

    def _fuse(self, step: _Step, n_used: int) -> list[Observation]:
        need = min(self.config.fusion.min_frames, max(n_used, 1))
        focal = float(self.camera.K[0, 0])
        observations: list[Observation] = []
        for tag_id in sorted(step.readings):
            rs = step.readings[tag_id]
            fused = fuse_readings(
                [r.range_m for r in rs],
                [r.bearing_rad for r in rs],
                [r.facing_rad for r in rs],
                focal_px=focal,
                size_m=rs[0].size_m,
                config=self.config.fusion,
                min_frames=need,
                stamps=[r.stamp for r in rs],
            )
            if fused is None:
                step.rejected.append(
                    Rejection(
                        rs[-1].stamp,
                        tag_id,
                        f"tag {tag_id}: too few consistent frames ({len(rs)} read, {need} needed)",
                    )
                )
                continue
            used = [r for r, ok in zip(rs, fused.inliers, strict=True) if ok]
            observations.append(
                Observation(
                    landmark_id=tag_id,
                    range_m=fused.range_m,
                    bearing_rad=fused.bearing_rad,
                    covariance=fused.covariance,
                    stamp=fused.stamp,
                    sensor_offset=(float(step.transform[1][0]), float(step.transform[1][1])),
                    n_frames=fused.n_used,
                    facing_rad=fused.facing_rad,
                    tag_size_m=rs[0].size_m,
                    extras={
                        "n_rejected": float(fused.n_rejected),
                        "range_rate_mps": fused.range_rate,
                        "bearing_rate_radps": fused.bearing_rate,
                        "range_spread_m": fused.range_spread_m,
                        "bearing_spread_rad": fused.bearing_spread_rad,
                        "range_3d_m": float(np.median([r.range_3d_m for r in used])),
                        "incidence_rad": float(np.median([r.incidence_rad for r in used])),
                        "reprojection_px": float(np.median([r.reprojection_px for r in used])),
                    },
                )
            )
        return observations


def pose_fixes(
    observations: Sequence[Observation], registry: LandmarkRegistry
) -> dict[int, NDArray[np.float64]]:
    """The car's pose ``(x, y, theta)`` in the map from each observed *surveyed* tag alone.

    Uses the fused range, bearing and facing (``vision.pose.car_pose_from_tag``); tags without a
    surveyed position and facing, or observations without a facing, are skipped.
    """
    out: dict[int, NDArray[np.float64]] = {}
    for obs in observations:
        info = registry.get(obs.landmark_id)
        if info is None or not info.surveyed or obs.facing_rad is None:
            continue
        assert info.position is not None and info.facing_rad is not None
        out[obs.landmark_id] = car_pose_from_observation(
            obs.range_m,
            obs.bearing_rad,
            obs.facing_rad,
            obs.sensor_offset,
            info.position,
            info.facing_rad,
        )
    return out
