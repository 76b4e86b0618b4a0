"""Drawing the sensor's detections on a frame: each tag outlined, its TL corner marked, its ID."""

from __future__ import annotations

from collections.abc import Iterable

import cv2
import numpy as np
from numpy.typing import NDArray

from vision.detection import Detection

OUTLINE_BGR = (0, 220, 0)
TL_BGR = (0, 0, 255)
TEXT_BGR = (255, 255, 0)


def draw_detections(image: NDArray[np.uint8], detections: Iterable[Detection]) -> NDArray[np.uint8]:
    """A BGR copy of ``image`` (grey images are converted) with each detection drawn.

    A detection's ``corners`` are (4, 2) pixels in TL, TR, BR, BL order; detections with
    corners of another shape or not finite are skipped.
    """
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or img.size == 0:
        raise ValueError(
            f"draw_detections needs a non-empty uint8 HxW or HxWx3 image, got "
            f"{img.dtype} {img.shape}"
        )
    out = np.asarray(
        cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img[:, :, :3].copy(), np.uint8
    )
    if out.ndim == 3 and out.shape[2] == 1:
        out = np.asarray(cv2.cvtColor(out, cv2.COLOR_GRAY2BGR), np.uint8)
    scale = max(out.shape[0], out.shape[1]) / 640.0
    thick = max(1, round(2 * scale))
    for det in detections:
        c = np.asarray(det.corners, dtype=float)
        if c.shape != (4, 2) or not np.all(np.isfinite(c)):
            continue
        pts = np.round(c).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(out, [pts], True, OUTLINE_BGR, thick, cv2.LINE_AA)
        cv2.circle(out, (int(pts[0, 0, 0]), int(pts[0, 0, 1])), thick + 2, TL_BGR, -1, cv2.LINE_AA)
        centre = c.mean(axis=0)
        label = str(det.tag_id)
        cv2.putText(
            out,
            label,
            (int(centre[0]) - 6 * len(label), int(centre[1]) + 6),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.6 * scale,
            TEXT_BGR,
            thick,
            cv2.LINE_AA,
        )
    return out
