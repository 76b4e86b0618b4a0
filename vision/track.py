"""Following QR codes already found from frame to frame, without decoding the whole frame.

A :class:`Track` is one code the decoder read: its text and ID (known from then on), its symbol
size in modules and its last sub-pixel corners with their velocity in the image. In the next
frame :func:`follow` predicts the corners (constant velocity), refines them on the image there
(``vision.refine.refine_corners``: the outer-edge fit, which reads only a band around the
predicted edges) and checks the result. The track is *in doubt* when

- the edge fit failed or is poor (``line_rms_px`` above ``max_line_rms_px``, or fewer than
  ``min_points_frac`` of the edge points the track had: part of the code is covered),
- a corner landed more than ``max_jump_modules`` modules from its prediction (the code moved
  unlike the track, or the fit locked onto something else; once the track's velocity is known,
  before that the refinement's own limit of a module and a half applies).

The sensor then re-decodes the small region around the prediction (:func:`redecode_region`, the
decoder's whole cascade on that region only) and drops the track when its text is not there.

What is tracked is only ever confirmed by the image: a full-frame decode starts and renews
tracks, the edges must be where the symbol's outer square is, and the sensor's PnP check
(reprojection error) applies to tracked corners as to decoded ones.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated

import numpy as np
from annotated_types import Interval
from numpy.typing import NDArray

from common.config import Bool, Float, NonNegativeFloat, PositiveFloat, config_dataclass
from slam.landmark_ids import TagFamily
from vision.camera import CameraModel
from vision.decoders import DecoderError, RawDetection
from vision.refine import RefinedCorners, refine_corners

FloatArray = NDArray[np.float64]


@config_dataclass
class TrackConfig:
    """How codes are followed between full-frame decodes (see the module doc).

    ``enabled``: off decodes every frame in full (the pipeline before tracking).
    ``decode_period_s``: a full-frame decode at least this often within a step (new codes
    coming into view are found within it); the first frame of a step is always decoded, and
    every frame while there is nothing to follow.
    ``max_gap_s``: tracks whose last frame is older than this are dropped (decode instead).
    ``region_margin``: the re-decoded region extends this fraction of the code's size beyond it.

    The config's ``[sensor.track]``, checked by :mod:`common.config` (a bad key raises its
    ConfigError, naming the key).
    """

    enabled: Bool = True
    decode_period_s: PositiveFloat = 0.25
    max_gap_s: PositiveFloat = 0.2
    max_line_rms_px: PositiveFloat = 0.5
    min_points_frac: Annotated[Float, Interval(ge=0, le=1)] = 0.6
    max_jump_modules: PositiveFloat = 1.0
    region_margin: NonNegativeFloat = 0.6


@dataclass
class Track:
    """One code being followed: what was read once, and where it was last seen."""

    tag_id: int
    text: str
    modules: int
    size_m: float  # the tag's side (registry or payload)
    corners: FloatArray  # (4, 2) distorted pixels, TL TR BR BL of the symbol
    stamp: float
    n_points: int  # edge points of the fit that started or renewed the track
    velocity: FloatArray | None = None  # (4, 2) px/s, once seen in two frames
    inliers: NDArray[np.bool_] | None = None  # the edge points of the last fit (refine's prior)
    family: str = TagFamily.QR.value  # the tag family (``RawDetection.family``)

    @property
    def bordered(self) -> bool:
        """A square marker with a black border (refined on it), not a QR code."""
        return self.family != TagFamily.QR.value

    def predict(self, stamp: float) -> FloatArray:
        """Corners expected at ``stamp`` (constant image velocity; standing still until the
        velocity is known)."""
        if self.velocity is None:
            return self.corners.copy()
        return self.corners + self.velocity * (stamp - self.stamp)

    def module_px(self) -> float:
        c = self.corners
        side = np.hypot(*(c[[1, 2, 3, 0]] - c).T)
        return float(side.mean()) / self.modules

    def moved_to(self, ref: RefinedCorners, stamp: float) -> None:
        """The code was found at ``ref.corners`` at ``stamp``: update position and velocity
        (a velocity only from refined corners, not from a decoder's integer ones)."""
        dt = stamp - self.stamp
        if ref.refined and dt > 1e-6:
            self.velocity = (ref.corners - self.corners) / dt
        self.corners = ref.corners.copy()
        self.stamp = stamp
        self.inliers = ref.inliers if ref.refined else None


def renew_track(
    old: Track | None,
    tag_id: int,
    det: RawDetection,
    ref: RefinedCorners,
    modules: int,
    size_m: float,
    stamp: float,
    max_gap_s: float,
) -> Track:
    """The track of a code a decode read at ``stamp`` (``ref``: its refined corners): ``old``,
    the same code's track, moved there (its velocity renewed from the move), or a new one."""
    n_points = ref.n_points if ref.refined else 0
    if old is not None and old.text == det.text and 0.0 <= stamp - old.stamp <= max_gap_s:
        old.moved_to(ref, stamp)
        old.modules, old.size_m, old.n_points = modules, size_m, n_points
        return old
    track = Track(tag_id, det.text, modules, size_m, ref.corners.copy(), stamp, n_points)
    track.family = det.family
    track.inliers = ref.inliers
    return track


@dataclass(frozen=True)
class Followed:
    """What :func:`follow` found: refined corners, or why the track is in doubt."""

    ref: RefinedCorners
    doubt: str | None


def follow(
    gray: NDArray[np.uint8], track: Track, stamp: float, camera: CameraModel, config: TrackConfig
) -> Followed:
    """Refine ``track``'s predicted corners on ``gray`` (the frame at ``stamp``) and check them."""
    predicted = track.predict(stamp)
    ref = refine_corners(
        gray, predicted, camera, track.modules, prior=track.inliers, bordered=track.bordered
    )
    if not ref.refined:
        return Followed(ref, "edge fit failed")
    if ref.line_rms_px > config.max_line_rms_px:
        return Followed(ref, f"edge fit poor ({ref.line_rms_px:.2f} px rms)")
    if track.n_points and ref.n_points < config.min_points_frac * track.n_points:
        return Followed(ref, f"edges partly gone ({ref.n_points} of {track.n_points} points)")
    jump = float(np.hypot(*(ref.corners - predicted).T).max())
    # (without a velocity yet, the refinement's own limit on how far corners move applies)
    if track.velocity is not None and jump > config.max_jump_modules * track.module_px():
        return Followed(ref, f"corners jumped {jump:.1f} px from the prediction")
    return Followed(ref, None)


def region_of(
    corners: FloatArray, shape: tuple[int, int], margin: float
) -> tuple[int, int, int, int] | None:
    """``(x0, y0, x1, y1)`` of the image region around a quad, with ``margin`` of its size
    beyond it on each side; None when less than 21 px of it is in the image."""
    h, w = shape
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    pad = margin * float((hi - lo).max()) + 4.0
    x0, y0 = int(max(math.floor(lo[0] - pad), 0)), int(max(math.floor(lo[1] - pad), 0))
    x1, y1 = int(min(math.ceil(hi[0] + pad) + 1, w)), int(min(math.ceil(hi[1] + pad) + 1, h))
    if x1 - x0 < 21 or y1 - y0 < 21:
        return None
    return x0, y0, x1, y1


def redecode_region(
    gray: NDArray[np.uint8],
    decode: Callable[[NDArray[np.uint8]], list[RawDetection]],
    track: Track,
    stamp: float,
    margin: float,
) -> RawDetection | None:
    """Decode only the region around ``track``'s predicted corners with ``decode`` (the QR
    decoder's, or the marker detector's for a marker); the detection of the track's own text
    there (corners in frame pixels), or None."""
    region = region_of(track.predict(stamp), gray.shape[:2], margin)
    if region is None:
        return None
    x0, y0, x1, y1 = region
    try:
        found = decode(np.ascontiguousarray(gray[y0:y1, x0:x1]))
    except DecoderError:
        return None
    offset = np.array([x0, y0], dtype=np.float64)
    for det in found:
        if det.text == track.text:
            return dataclasses.replace(det, corners=det.corners + offset)
    return None
