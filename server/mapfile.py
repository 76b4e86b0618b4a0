"""The map as the API sends and takes it: the JSON of :mod:`slam.mapio` (full covariance kept)."""

from __future__ import annotations

import tempfile
from pathlib import Path

from slam.ekf import EkfSlam
from slam.mapio import MapFileError, ekf_from_map, load_map, save_map

__all__ = ["MapFileError", "filter_from_json", "map_json"]


def map_json(ekf: EkfSlam) -> str:
    """The filter's map as the text of a map file (with the full covariance)."""
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "map.json"
        save_map(path, ekf, full_covariance=True, metadata={"source": "picar-slam API"})
        return path.read_text(encoding="utf-8")


def filter_from_json(data: bytes | str, gate_chi2: float) -> EkfSlam:
    """A filter from the text of a map file; MapFileError says what is wrong with it."""
    raw = data.encode() if isinstance(data, str) else data
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "uploaded-map.json"
        path.write_bytes(raw)
        saved = load_map(path)
    return ekf_from_map(saved, gate_chi2=gate_chi2)
