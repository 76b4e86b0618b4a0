"""Saving and loading a landmark map (JSON with a format name and version).

A file looks like::

    {"format": "picar-slam-map", "version": 1, "frame": "map", "stamp": 12.5,
     "pose": [x, y, theta], "pose_cov": [[...3x3...]],
     "landmarks": [{"id": 7, "family": "qr", "tag_id": 7, "x": 1.2, "y": -0.4,
                    "cov": [[sxx, sxy], [sxy, syy]]}, ...],
     "covariance": null or the full (3 + 2N) x (3 + 2N) matrix, "metadata": {...},
     "odometry": {"parameters": ["speed_scale", ...], "mean": [...], "cov": [[...]]}}

``odometry`` (optional) is the filter's estimate of its odometry calibration
(`slam.calibration`), written when the filter calibrates; a map without it (written before, or by
a filter that does not calibrate) loads unchanged. ``covariance`` is that of pose and landmarks
only (the calibration's correlations with them are not kept: a loaded map starts a new pose).

A landmark's ``id`` is the filter's key; ``family`` and ``tag_id`` say which printed tag it is
(``slam.landmark_ids``: an AprilTag 36h11 with ID 7 has the key 10007). They are written for
every key a family owns and checked against ``id`` when read; a map without them (written
before tag families existed) loads unchanged, its IDs being QR codes' IDs.

``load_map`` checks everything and raises :class:`MapFileError` with a message that says what is
wrong (not JSON, not a picar-slam map, a newer version, a missing or malformed key).
:func:`ekf_from_map` starts a new :class:`~slam.ekf.EkfSlam` on a saved map, so a mapped room can
be reused.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from common.errors import PicarSlamError
from slam.calibration import CalibrationError, OdometryCalibration, prior_for
from slam.ekf import DEFAULT_GATE_CHI2, EkfSlam
from slam.landmark_ids import LandmarkIdError, landmark_key, split_key
from slam.snapshot import MapSnapshot

FloatArray = NDArray[np.float64]

MAP_FORMAT = "picar-slam-map"
MAP_VERSION = 1
# What a map of a room can hold: positions within MAX_POSITION_M of the origin, headings within
# MAX_HEADING_RAD, variances at most MAX_VARIANCE (m^2 or rad^2). A finite 1e308 is no position.
MAX_POSITION_M = 1000.0
MAX_HEADING_RAD = 4.0 * math.pi
MAX_VARIANCE = MAX_POSITION_M**2


class MapFileError(PicarSlamError, ValueError):
    """A map file could not be read: the message names the file and what is wrong with it."""


@dataclass(frozen=True)
class SavedMap:
    """A map read from a file: the snapshot's fields, the optional full covariance, metadata."""

    stamp: float
    pose: FloatArray
    pose_cov: FloatArray
    landmark_ids: tuple[int, ...]
    landmark_means: FloatArray
    landmark_covs: FloatArray
    covariance: FloatArray | None = None
    metadata: dict[str, Any] = field(default_factory=dict)
    odometry: OdometryCalibration | None = None

    def snapshot(self) -> MapSnapshot:
        """The map as a :class:`MapSnapshot`."""
        return MapSnapshot(
            self.stamp,
            self.pose,
            self.pose_cov,
            self.landmark_ids,
            self.landmark_means,
            self.landmark_covs,
            odometry=self.odometry,
        )


def map_document(
    source: EkfSlam | MapSnapshot,
    *,
    full_covariance: bool = False,
    metadata: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The map of an :class:`EkfSlam` or a :class:`MapSnapshot` as a JSON-ready document.

    With ``full_covariance`` (only for an EkfSlam) the whole P is stored too, so that the
    correlations between landmarks survive the round trip.
    """
    if isinstance(source, EkfSlam):
        snap = source.snapshot()
        full = source.cov if full_covariance else None
    elif isinstance(source, MapSnapshot):
        if full_covariance:
            raise ValueError("a MapSnapshot has no full covariance: pass the EkfSlam")
        snap, full = source, None
    else:
        raise TypeError(f"save_map needs an EkfSlam or a MapSnapshot, got {type(source).__name__}")
    doc: dict[str, Any] = {
        "format": MAP_FORMAT,
        "version": MAP_VERSION,
        "frame": "map",
        "stamp": snap.stamp,
        "pose": snap.pose.tolist(),
        "pose_cov": snap.pose_cov.tolist(),
        "landmarks": [
            {
                "id": lid,
                **_family_fields(lid),
                "x": float(snap.landmark_means[i, 0]),
                "y": float(snap.landmark_means[i, 1]),
                "cov": snap.landmark_covs[i].tolist(),
            }
            for i, lid in enumerate(snap.landmark_ids)
        ],
        "covariance": None if full is None else full.tolist(),
        "metadata": dict(metadata or {}),
    }
    if snap.odometry is not None:
        doc["odometry"] = snap.odometry.document()
    return doc


def _family_fields(key: int) -> dict[str, Any]:
    """``family`` and ``tag_id`` of a landmark key (none for a key no tag family owns)."""
    try:
        name = split_key(int(key))
    except LandmarkIdError:
        return {}
    return {"family": name.family.value, "tag_id": name.tag_id}


def _check_family(lm: dict[str, Any], lid: int, key: str, where: str) -> None:
    """A landmark's ``family`` and ``tag_id``, when given, must name its ``id``."""
    if "family" not in lm and "tag_id" not in lm:
        return  # a map from before tag families: the id is all there is
    try:
        expected = landmark_key(lm.get("family"), lm.get("tag_id"))  # type: ignore[arg-type]
    except LandmarkIdError as exc:
        raise MapFileError(f"{where}: '{key}' family/tag_id: {exc}") from None
    if expected != lid:
        raise MapFileError(
            f"{where}: '{key}' is {lm.get('family')} tag {lm.get('tag_id')}, whose key is "
            f"{expected}, but its id is {lid}"
        )


def save_map(
    path: str | os.PathLike[str],
    source: EkfSlam | MapSnapshot,
    *,
    full_covariance: bool = False,
    metadata: dict[str, Any] | None = None,
) -> None:
    """Write :func:`map_document` of ``source`` to ``path`` (atomically)."""
    doc = map_document(source, full_covariance=full_covariance, metadata=metadata)
    target = Path(path)
    text = json.dumps(doc, indent=1, allow_nan=False)
    fd, tmp = tempfile.mkstemp(dir=target.parent or Path("."), prefix=target.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text + "\n")
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _matrix(value: Any, shape: tuple[int, ...], key: str, where: str) -> FloatArray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise MapFileError(f"{where}: '{key}' must be numbers of shape {shape}") from None
    if arr.shape != shape:
        raise MapFileError(f"{where}: '{key}' must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise MapFileError(f"{where}: '{key}' holds a non-finite number")
    if len(shape) == 2 and shape[0] == shape[1]:
        if not np.allclose(arr, arr.T, rtol=1e-9, atol=1e-12):
            raise MapFileError(f"{where}: '{key}' must be a symmetric matrix")
        w = np.linalg.eigvalsh(0.5 * (arr + arr.T))
        if w.size and w.min() < -1e-9 * max(1.0, float(np.abs(w).max())):
            raise MapFileError(f"{where}: '{key}' is not positive semi-definite")
    return arr


def _within(arr: FloatArray, bound: float, key: str, what: str, where: str) -> None:
    """Refuse values of ``arr`` beyond ``bound`` in magnitude (finite but implausible)."""
    worst = float(np.max(np.abs(arr), initial=0.0))
    if worst > bound:
        raise MapFileError(
            f"{where}: '{key}' must be {what} within {bound:g} (got {worst:.6g}): "
            "not a map of a room"
        )


def _covariance(value: Any, n: int, key: str, where: str) -> FloatArray:
    """A finite, symmetric, PSD n x n covariance with plausible variances."""
    arr = _matrix(value, (n, n), key, where)
    _within(np.diag(arr), MAX_VARIANCE, key, "variances", where)
    return arr


def load_map(path: str | os.PathLike[str]) -> SavedMap:
    """Read and check a map file; :class:`MapFileError` says what is wrong with a bad one."""
    where = f"map file {os.fspath(path)}"
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise MapFileError(f"{where}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise MapFileError(f"{where}: cannot be read ({exc})") from None
    return parse_map(text, where)


def parse_map(text: str | bytes, where: str = "map") -> SavedMap:
    """Check the text of a map file (``where`` names it in errors)."""
    try:
        doc = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        detail = (
            f"line {exc.lineno}, column {exc.colno}: {exc.msg}"
            if isinstance(exc, json.JSONDecodeError)
            else str(exc)
        )
        raise MapFileError(
            f"{where}: not valid JSON ({detail}); the file is corrupt or not a map"
        ) from None
    return map_from_document(doc, where)


def map_from_document(doc: Any, where: str = "map") -> SavedMap:
    """Check a parsed map document (see :func:`map_document`)."""
    if not isinstance(doc, dict) or doc.get("format") != MAP_FORMAT:
        found = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise MapFileError(
            f"{where}: not a picar-slam map (format is {found!r}, expected {MAP_FORMAT!r})"
        )
    version = doc.get("version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise MapFileError(f"{where}: 'version' must be an integer, got {version!r}")
    if version != MAP_VERSION:
        newer = " (written by a newer picar-slam: upgrade)" if version > MAP_VERSION else ""
        raise MapFileError(
            f"{where}: map format version {version}, this program reads version {MAP_VERSION}"
            + newer
        )
    for key in ("pose", "pose_cov", "landmarks"):
        if key not in doc:
            raise MapFileError(f"{where}: missing key '{key}'")
    stamp = doc.get("stamp", 0.0)
    if not isinstance(stamp, int | float) or isinstance(stamp, bool) or not math.isfinite(stamp):
        raise MapFileError(f"{where}: 'stamp' must be a finite number")
    pose = _matrix(doc["pose"], (3,), "pose", where)
    _within(pose[:2], MAX_POSITION_M, "pose", "x and y (metres)", where)
    _within(pose[2:], MAX_HEADING_RAD, "pose", "theta (radians)", where)
    pose_cov = _covariance(doc["pose_cov"], 3, "pose_cov", where)
    lms = doc["landmarks"]
    if not isinstance(lms, list):
        raise MapFileError(f"{where}: 'landmarks' must be a list")
    ids: list[int] = []
    means = np.zeros((len(lms), 2))
    covs = np.zeros((len(lms), 2, 2))
    for i, lm in enumerate(lms):
        key = f"landmarks[{i}]"
        if not isinstance(lm, dict):
            raise MapFileError(f"{where}: '{key}' must be an object with id, x, y, cov")
        for k in ("id", "x", "y", "cov"):
            if k not in lm:
                raise MapFileError(f"{where}: '{key}' has no '{k}'")
        lid = lm["id"]
        if not isinstance(lid, int) or isinstance(lid, bool):
            raise MapFileError(f"{where}: '{key}.id' must be an integer, got {lid!r}")
        if lid in ids:
            raise MapFileError(f"{where}: landmark id {lid} appears twice")
        _check_family(lm, lid, key, where)
        ids.append(lid)
        means[i] = _matrix([lm["x"], lm["y"]], (2,), f"{key}.x/y", where)
        _within(means[i], MAX_POSITION_M, f"{key}.x/y", "metres", where)
        covs[i] = _covariance(lm["cov"], 2, f"{key}.cov", where)
    full = doc.get("covariance")
    if full is not None:
        n = 3 + 2 * len(ids)
        full = _covariance(full, n, "covariance", where)
    metadata = doc.get("metadata") or {}
    if not isinstance(metadata, dict):
        raise MapFileError(f"{where}: 'metadata' must be an object")
    odometry = _odometry(doc.get("odometry"), where)
    return SavedMap(
        stamp=float(stamp),
        pose=pose,
        pose_cov=pose_cov,
        landmark_ids=tuple(ids),
        landmark_means=means,
        landmark_covs=covs,
        covariance=full,
        metadata=metadata,
        odometry=odometry,
    )


def _odometry(value: Any, where: str) -> OdometryCalibration | None:
    """The optional ``odometry`` calibration of a map document."""
    if value is None:
        return None
    if not isinstance(value, dict):
        raise MapFileError(f"{where}: 'odometry' must be an object with parameters, mean, cov")
    try:
        cal = OdometryCalibration.from_document(value)
    except CalibrationError as exc:
        raise MapFileError(f"{where}: 'odometry': {exc}") from None
    _within(np.diag(cal.cov), MAX_VARIANCE, "odometry", "variances", where)
    return cal


def ekf_from_map(
    saved: SavedMap | MapSnapshot,
    pose: ArrayLike | None = None,
    pose_cov: ArrayLike | None = None,
    gate_chi2: float | None = DEFAULT_GATE_CHI2,
    calibration: OdometryCalibration | None = None,
) -> EkfSlam:
    """A new filter whose map is ``saved`` and whose pose is ``pose`` (default: the saved one).

    The landmark covariances (and, when the file has the full covariance, the correlations
    between landmarks) are kept; the new pose starts uncorrelated with the map.
    ``calibration``: the prior of the new filter's odometry calibration (None: it calibrates
    nothing); when the map holds an estimate of the same parameters, that estimate is the prior
    instead, so the car's calibration carries over with its map.
    """
    p = saved.pose if pose is None else pose
    C = saved.pose_cov if pose_cov is None else pose_cov
    full = saved.covariance if isinstance(saved, SavedMap) else None
    return EkfSlam.from_landmarks(
        p,
        C,
        saved.landmark_ids,
        saved.landmark_means,
        saved.landmark_covs,
        gate_chi2=gate_chi2,
        covariance=full,
        calibration=None
        if calibration is None
        else prior_for(calibration.parameters, saved.odometry),
    )
