"""The map as the API sends and takes it: the JSON of :mod:`slam.mapio` (full covariance kept)."""

from __future__ import annotations

import json

from slam.calibration import OdometryCalibration
from slam.ekf import EkfSlam
from slam.mapio import MapFileError, ekf_from_map, map_document, parse_map

__all__ = ["MapFileError", "filter_from_json", "map_json"]


def map_json(ekf: EkfSlam) -> str:
    """The filter's map as the text of a map file (with the full covariance)."""
    doc = map_document(ekf, full_covariance=True, metadata={"source": "picar-slam"})
    return json.dumps(doc, indent=1, allow_nan=False)


def filter_from_json(
    data: bytes | str, gate_chi2: float, calibration: OdometryCalibration | None = None
) -> EkfSlam:
    """A filter from the text of a map file; MapFileError says what is wrong with it.
    ``calibration``: the prior of its odometry calibration (the map's own estimate wins when it
    has one of the same parameters; None: the filter does not calibrate)."""
    saved = parse_map(data, "the uploaded map")
    return ekf_from_map(saved, gate_chi2=gate_chi2, calibration=calibration)
