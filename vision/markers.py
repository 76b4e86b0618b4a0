"""Square fiducial markers (AprilTag 36h11) beside the QR codes: their cells and their detector.

A marker of these families is a square of ``cells`` x ``cells`` cells: a one-cell black border
around the data bits (AprilTag 36h11: 6 x 6 data bits, 8 x 8 cells in all). Its ``size_m`` is
the side of that black square (the convention of OpenCV and the AprilTag authors), the size the
sensor's PnP uses; the printed card adds a white margin of :data:`MARGIN_CELLS` cells, which
the sub-pixel edge refinement (``vision.refine``) needs outside the black border.

Detection is OpenCV's ``cv2.aruco.ArucoDetector`` with the family's predefined dictionary
(``cv2.aruco.DICT_APRILTAG_36h11``): no new dependency. Its corners come in the marker's own
order TL, TR, BR, BL (as printed, whatever the rotation in the image), which is the order
``cv2.SOLVEPNP_IPPE_SQUARE`` wants; the sensor refines them on the outer black border and
solves the pose exactly as for a QR code.

The detector settings (:data:`DETECTOR_SETTINGS`) were chosen on the benchmark's renders
(``benchmarks/vision.py``, 640 x 480, fx = 600, 10 cm tags, yaw +-60 deg, blur 0.4..1 px, noise
2..6; one core), against OpenCV's defaults:

- one adaptive-threshold window of 5 px with a constant of 10 grey levels instead of windows
  3, 13, 23 with a constant of 7: 1.4 ms a frame instead of 7.5 ms (most of the cost is
  contours of the background's grain, and the larger constant leaves most of that out), at
  about the same read rate (300 renders: 0.92 instead of 0.94 at 2..3 m, 0.76 at 3..4 m);
- 8 px per cell with a quarter of each cell's margin ignored when the bits are read, and up
  to 80 % of the family's correctable bits corrected (instead of 4 px, 13 % and 60 %): far,
  turned tags whose candidate square was found but whose bits were misread now read (90
  renders at 3..4 m: 0.68 of the frames instead of 0.42); 36h11's minimum Hamming distance
  of 11 keeps a wrong ID out of reach (no wrong ID in any benchmark run);
- no corner refinement by OpenCV: the sensor's edge fit (``vision.refine``) does it.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import NDArray

from slam.landmark_ids import (
    MAX_TAG_ID,
    LandmarkIdError,
    TagFamily,
    landmark_key,
    parse_family,
)
from vision.decoders import RawDetection
from vision.payload import parse_payload

log = logging.getLogger(__name__)

MARGIN_CELLS = 2  # white cells printed around the black border (the card's margin)
DEFAULT_FAMILIES = (TagFamily.QR, TagFamily.APRILTAG_36H11)  # what the sensor reads by default


@dataclass(frozen=True)
class MarkerSpec:
    """A square-marker family: OpenCV's dictionary and the side in cells (border included)."""

    family: TagFamily
    dictionary: int
    cells: int

    @property
    def max_id(self) -> int:
        return MAX_TAG_ID[self.family]


MARKER_SPECS: dict[TagFamily, MarkerSpec] = {
    TagFamily.APRILTAG_36H11: MarkerSpec(
        TagFamily.APRILTAG_36H11, cv2.aruco.DICT_APRILTAG_36h11, cells=8
    ),
}

DETECTOR_SETTINGS: dict[str, float | int] = {
    "adaptiveThreshWinSizeMin": 5,
    "adaptiveThreshWinSizeMax": 5,
    "adaptiveThreshWinSizeStep": 10,
    "adaptiveThreshConstant": 10.0,
    "perspectiveRemovePixelPerCell": 8,
    "perspectiveRemoveIgnoredMarginPerCell": 0.25,
    "errorCorrectionRate": 0.8,
    "cornerRefinementMethod": int(cv2.aruco.CORNER_REFINE_NONE),
}


def check_families(names: Iterable[str]) -> tuple[TagFamily, ...]:
    """The families named (deduplicated, in order); LandmarkIdError for an unknown name or
    an empty list."""
    out: list[TagFamily] = []
    for name in names:
        fam = parse_family(name)
        if fam not in out:
            out.append(fam)
    if not out:
        raise LandmarkIdError("no tag family given: name at least one (e.g. 'qr')")
    return tuple(out)


def marker_spec(family: str | TagFamily) -> MarkerSpec:
    """The square-marker spec of ``family``; LandmarkIdError for QR or an unknown name."""
    fam = parse_family(family)
    if fam not in MARKER_SPECS:
        raise LandmarkIdError(f"{fam.value} is not a square-marker family")
    return MARKER_SPECS[fam]


@lru_cache(maxsize=64)
def _dictionary(dict_id: int) -> cv2.aruco.Dictionary:
    return cv2.aruco.getPredefinedDictionary(dict_id)


@lru_cache(maxsize=1024)
def marker_cells(family: str | TagFamily, tag_id: int) -> NDArray[np.bool_]:
    """The ``cells x cells`` matrix (True = dark, row 0 = the top as printed) of a marker,
    border included, from OpenCV's ``generateImageMarker``. Read-only, cached."""
    spec = marker_spec(family)
    landmark_key(spec.family, tag_id)  # checks the ID's range
    img = cv2.aruco.generateImageMarker(
        _dictionary(spec.dictionary), tag_id, spec.cells, borderBits=1
    )
    dark = np.asarray(img) < 128
    if dark.shape != (spec.cells, spec.cells) or not (
        dark[0].all() and dark[-1].all() and dark[:, 0].all() and dark[:, -1].all()
    ):
        raise LandmarkIdError(f"OpenCV made an unexpected {spec.family.value} marker image")
    dark.setflags(write=False)
    return dark


def _parameters() -> cv2.aruco.DetectorParameters:
    params = cv2.aruco.DetectorParameters()
    for name, value in DETECTOR_SETTINGS.items():
        setattr(params, name, value)
    return params


class MarkerDetector:
    """Detects the square-marker families among ``families`` (QR is left to the QR decoder).

    ``detect(gray)`` returns :class:`~vision.decoders.RawDetection` with ``family``, ``tag_id``
    and ``modules`` (the cells) set and the text ``"<family>:<id>"``.
    """

    def __init__(self, families: Iterable[str] = DEFAULT_FAMILIES) -> None:
        fams = check_families(families)
        self.specs = tuple(MARKER_SPECS[f] for f in fams if f in MARKER_SPECS)
        params = _parameters()
        self._detectors = [
            (spec, cv2.aruco.ArucoDetector(_dictionary(spec.dictionary), params))
            for spec in self.specs
        ]

    def detect(self, gray: NDArray[np.uint8]) -> list[RawDetection]:
        out: list[RawDetection] = []
        for spec, det in self._detectors:
            try:
                corners, ids, _ = det.detectMarkers(gray)
            except cv2.error as exc:  # degenerate input: nothing read rather than a crash
                log.debug("%s detector failed: %s", spec.family.value, exc)
                continue
            if ids is None:
                continue
            for quad, tag_id in zip(corners, ids.ravel().tolist(), strict=True):
                c = np.asarray(quad, dtype=np.float64).reshape(4, 2)
                if not (np.all(np.isfinite(c)) and 0 <= tag_id <= spec.max_id):
                    continue
                out.append(
                    RawDetection(
                        text=f"{spec.family.value}:{tag_id}",
                        corners=c,
                        decoder=spec.family.value,
                        modules=spec.cells,
                        family=spec.family.value,
                        tag_id=int(tag_id),
                    )
                )
        return out


@dataclass(frozen=True)
class Identified:
    """Which landmark a detection is: the filter's ``key``, the family, the ID in it, and the
    side length the payload states (QR payloads may; markers never do)."""

    key: int
    family: TagFamily
    tag_id: int
    payload_size_m: float | None = None


def identify(det: RawDetection) -> Identified | None:
    """The landmark a detection names, or None for a foreign QR code (not our payload)."""
    if det.family == TagFamily.QR:
        payload = parse_payload(det.text)
        if payload is None:
            return None
        return Identified(payload.tag_id, TagFamily.QR, payload.tag_id, payload.size_m)
    if det.tag_id is None:
        return None
    fam = parse_family(det.family)
    return Identified(landmark_key(fam, det.tag_id), fam, det.tag_id)
