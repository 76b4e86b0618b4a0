"""Reader for the UTIAS Multi-Robot Cooperative Localization and Mapping data set (MRCLAM).

A data set directory (e.g. ``MRCLAM_Dataset6``) holds, as whitespace-separated text with ``#``
comment lines (CRLF line ends are fine):

- ``Barcodes.dat``: subject -> barcode. Subjects 1..5 are the robots, 6..20 the landmarks.
- ``Landmark_Groundtruth.dat``: subject, x, y, std x, std y (metres, map frame).
- ``RobotN_Odometry.dat``: time, forward velocity v [m/s], yaw rate omega [rad/s].
- ``RobotN_Measurement.dat``: time, BARCODE (not subject, despite the file header), range [m],
  bearing [rad].
- ``RobotN_Groundtruth.dat``: time, x, y, theta (Vicon).

`load_dataset` turns a measurement file into landmark readings keyed by *subject* number:
readings of barcodes that belong to robots and readings of barcodes not in ``Barcodes.dat``
are skipped, and both are counted (`LandmarkReadings.skipped_robot`,
`LandmarkReadings.skipped_unknown`). Times stay absolute (Unix seconds, as in the files).
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from common.errors import PicarSlamError
from slam.geometry import wrap_angle

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

logger = logging.getLogger(__name__)

ROBOT_SUBJECTS = (1, 2, 3, 4, 5)
"""Subject numbers of the robots in every MRCLAM data set; higher subjects are landmarks."""


class MrclamError(PicarSlamError, ValueError):
    """A data set directory or file is missing or malformed (the message says which and why)."""


@dataclass(frozen=True)
class Odometry:
    """Odometry samples of one robot: ``t`` (N,), ``v`` (N,) [m/s], ``omega`` (N,) [rad/s]."""

    t: FloatArray
    v: FloatArray
    omega: FloatArray


@dataclass(frozen=True)
class GroundTruth:
    """Vicon poses of one robot: ``t`` (K,), ``pose`` (K, 3) as (x, y, theta)."""

    t: FloatArray
    pose: FloatArray

    def interpolate(self, times: FloatArray) -> FloatArray:
        """Poses (M, 3) at ``times`` (linear in x, y; heading interpolated on the circle).

        Times outside the recorded span are clamped to its ends; use `covers` to check.
        """
        times = np.asarray(times, dtype=float)
        x = np.interp(times, self.t, self.pose[:, 0])
        y = np.interp(times, self.t, self.pose[:, 1])
        unwrapped = np.unwrap(self.pose[:, 2])
        theta = np.interp(times, self.t, unwrapped)
        return np.column_stack([x, y, wrap_angle(theta)])

    def covers(self, times: FloatArray) -> NDArray[np.bool_]:
        """Which ``times`` lie inside the recorded span of ground truth."""
        times = np.asarray(times, dtype=float)
        inside: NDArray[np.bool_] = (times >= self.t[0]) & (times <= self.t[-1])
        return inside


@dataclass(frozen=True)
class LandmarkReadings:
    """Range-bearing readings of landmarks by one robot, in time order.

    ``t`` (M,), ``subject`` (M,) landmark subject numbers, ``range_m`` (M,), ``bearing_rad``
    (M,). ``skipped_robot`` readings were of other robots, ``skipped_unknown`` of barcodes not
    in ``Barcodes.dat`` (``unknown_barcodes`` lists them); ``skipped_t`` holds the times of
    all skipped readings.
    """

    t: FloatArray
    subject: IntArray
    range_m: FloatArray
    bearing_rad: FloatArray
    skipped_robot: int
    skipped_unknown: int
    unknown_barcodes: tuple[int, ...]
    skipped_t: FloatArray

    @property
    def skipped(self) -> int:
        """All skipped readings (of robots and of unknown barcodes)."""
        return self.skipped_robot + self.skipped_unknown

    def __len__(self) -> int:
        return int(self.t.shape[0])


@dataclass(frozen=True)
class RobotRecording:
    """Everything recorded by one robot."""

    robot: int
    odometry: Odometry
    readings: LandmarkReadings
    groundtruth: GroundTruth


@dataclass(frozen=True)
class MrclamDataset:
    """One MRCLAM data set: the barcode table, the landmark map and the robots' recordings.

    ``barcode_to_subject`` maps barcode -> subject; ``landmarks`` maps landmark subject ->
    true (x, y) in metres; ``robots`` maps robot number (1..5) -> `RobotRecording`.
    """

    root: Path
    barcode_to_subject: dict[int, int]
    landmarks: dict[int, tuple[float, float]]
    robots: dict[int, RobotRecording]


def _load_table(path: Path, columns: int) -> FloatArray:
    """Numeric table of ``columns`` columns from ``path`` (``#`` comments), shape (n, columns)."""
    if not path.is_file():
        raise MrclamError(
            f"{path}: file not found; point the command at an MRCLAM data set directory "
            f"(e.g. MRCLAM_Dataset6) that holds Barcodes.dat, Landmark_Groundtruth.dat and "
            f"RobotN_Odometry/_Measurement/_Groundtruth.dat"
        )
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # empty file warning: reported below instead
            data = np.loadtxt(path, comments="#", ndmin=2, dtype=float)
    except ValueError as exc:
        raise MrclamError(f"{path}: not a numeric table of {columns} columns ({exc})") from exc
    if data.size == 0:
        raise MrclamError(f"{path}: holds no data rows")
    if data.shape[1] != columns:
        raise MrclamError(f"{path}: expected {columns} columns per row, found {data.shape[1]}")
    if not np.all(np.isfinite(data)):
        bad = int(np.argwhere(~np.all(np.isfinite(data), axis=1))[0, 0])
        raise MrclamError(f"{path}: data row {bad + 1} holds a non-finite value")
    return data


def _time_sorted(data: FloatArray, path: Path) -> FloatArray:
    """Rows of ``data`` sorted by time (column 0), stably; logs when a file was out of order."""
    if np.any(np.diff(data[:, 0]) < 0):
        logger.warning("%s: rows out of time order; sorting them", path)
        data = data[np.argsort(data[:, 0], kind="stable")]
    return data


def load_barcodes(root: Path) -> dict[int, int]:
    """Barcode -> subject from ``Barcodes.dat``."""
    path = Path(root) / "Barcodes.dat"
    data = _load_table(path, 2)
    table: dict[int, int] = {}
    for subject, barcode in data.astype(np.int64):
        if int(barcode) in table:
            raise MrclamError(f"{path}: barcode {int(barcode)} is listed twice")
        table[int(barcode)] = int(subject)
    return table


def load_landmarks(root: Path) -> dict[int, tuple[float, float]]:
    """Landmark subject -> true (x, y) from ``Landmark_Groundtruth.dat``."""
    data = _load_table(Path(root) / "Landmark_Groundtruth.dat", 5)
    return {int(row[0]): (float(row[1]), float(row[2])) for row in data}


def load_robot(
    root: Path, robot: int, barcode_to_subject: dict[int, int], landmark_subjects: Iterable[int]
) -> RobotRecording:
    """The odometry, landmark readings and ground truth of robot ``robot`` (1..5)."""
    root = Path(root)
    odo_path = root / f"Robot{robot}_Odometry.dat"
    odo = _time_sorted(_load_table(odo_path, 3), odo_path)
    gt_path = root / f"Robot{robot}_Groundtruth.dat"
    gt = _time_sorted(_load_table(gt_path, 4), gt_path)
    meas_path = root / f"Robot{robot}_Measurement.dat"
    meas = _time_sorted(_load_table(meas_path, 4), meas_path)
    if np.any(meas[:, 2] < 0):
        raise MrclamError(f"{meas_path}: negative range in data row {int(np.argmin(meas[:, 2]))}")

    barcodes = meas[:, 1].astype(np.int64)
    subjects = np.array([barcode_to_subject.get(int(b), -1) for b in barcodes], dtype=np.int64)
    is_landmark = np.isin(subjects, np.fromiter(landmark_subjects, dtype=np.int64))
    is_robot = np.isin(subjects, np.array(ROBOT_SUBJECTS, dtype=np.int64))
    unknown = ~is_landmark & ~is_robot
    readings = LandmarkReadings(
        t=meas[is_landmark, 0].copy(),
        subject=subjects[is_landmark],
        range_m=meas[is_landmark, 2].copy(),
        bearing_rad=meas[is_landmark, 3].copy(),
        skipped_robot=int(is_robot.sum()),
        skipped_unknown=int(unknown.sum()),
        unknown_barcodes=tuple(sorted({int(b) for b in barcodes[unknown]})),
        skipped_t=meas[~is_landmark, 0].copy(),
    )
    return RobotRecording(
        robot=robot,
        odometry=Odometry(t=odo[:, 0].copy(), v=odo[:, 1].copy(), omega=odo[:, 2].copy()),
        readings=readings,
        groundtruth=GroundTruth(t=gt[:, 0].copy(), pose=gt[:, 1:4].copy()),
    )


def load_dataset(root: str | Path, robots: Iterable[int] = ROBOT_SUBJECTS) -> MrclamDataset:
    """Read an MRCLAM data set directory (the robots given, default all five)."""
    root = Path(root)
    if not root.is_dir():
        raise MrclamError(f"{root}: not a directory; give the MRCLAM_DatasetN directory")
    barcode_to_subject = load_barcodes(root)
    landmarks = load_landmarks(root)
    recordings: dict[int, RobotRecording] = {}
    for robot in robots:
        if robot not in ROBOT_SUBJECTS:
            raise MrclamError(f"robot {robot}: MRCLAM robots are numbered 1..5")
        recordings[robot] = load_robot(root, robot, barcode_to_subject, landmarks)
    return MrclamDataset(
        root=root, barcode_to_subject=barcode_to_subject, landmarks=landmarks, robots=recordings
    )
