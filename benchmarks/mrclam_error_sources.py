"""Where the MRCLAM filter's raw map error comes from, per robot.

Runs EKF-SLAM with the default `MrclamSetting` on each robot of MRCLAM Dataset 6 and prints per
robot: landmark RMSE raw and aligned; the map's rotation about the start position (the
direction no reading can observe: one angle fitted about the start, no translation) and the raw
RMSE left after removing only that rotation; the heading error of the dead-reckoned start at the
robot's first landmark reading and its std there (odometry covariance of the setting); the
longest stretch without a landmark reading and the filter's heading error at its start and
end. With ``--json`` one object ``{"robots": [{"robot", "landmark_rmse_m",
"landmark_rmse_aligned_m", "map_rotation_rad", "rmse_without_rotation_m", "first_reading_s",
"heading_error_at_first_rad", "heading_std_at_first_rad", "longest_gap_s", "gap_start_s",
"heading_error_gap_start_rad", "heading_error_gap_end_rad"}, ...]}``.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/mrclam_error_sources.py [DATASET_DIR]
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from numpy.typing import NDArray  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from slam.evaluate import (  # noqa: E402
    MrclamSetting,
    Preintegration,
    RobotResult,
    condition_controls,
    run_robot,
)
from slam.geometry import rot2, wrap_angle  # noqa: E402
from slam.mrclam import RobotRecording, load_dataset  # noqa: E402

FloatArray = NDArray[np.float64]

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DIR = ROOT.parent / "shared" / "data" / "mrclam" / "MRCLAM_Dataset6"


def rotation_about(center: FloatArray, est: FloatArray, truth: FloatArray) -> float:
    """The angle rotating ``est`` (n, 2) about ``center`` onto ``truth`` in least squares."""
    a, b = est - center, truth - center
    return math.atan2(float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])), float(np.sum(a * b)))


def heading_error_at(res: RobotResult, rec: RobotRecording, t: float) -> float:
    """The filter's heading error [rad] at time ``t`` (its last trajectory pose before)."""
    k = max(0, int(np.searchsorted(res.trajectory_t, t)) - 1)
    true = rec.groundtruth.interpolate(np.array([res.trajectory_t[k]]))[0]
    return float(wrap_angle(res.trajectory[k, 2] - true[2]))


def robot_row(rec: RobotRecording, landmarks: dict[int, tuple[float, float]]) -> dict[str, float]:
    """The figures of the module docstring for one robot."""
    setting = MrclamSetting()
    res = run_robot(rec, landmarks, setting)
    ids = sorted(i for i in res.landmarks if i in landmarks)
    est = np.array([res.landmarks[i] for i in ids])
    tru = np.array([landmarks[i] for i in ids])
    t0 = float(rec.odometry.t[0])
    start = rec.groundtruth.interpolate(np.array([t0]))[0]
    angle = rotation_about(start[:2], est, tru)
    turned = (est - start[:2]) @ rot2(angle).T + start[:2]
    left = float(np.sqrt(np.mean(np.sum((turned - tru) ** 2, axis=1))))
    rd = rec.readings
    t_known = np.sort(rd.t[np.isin(rd.subject, ids)])
    first = float(t_known[0])
    pre = Preintegration(condition_controls(rec.odometry, setting), [t0, first], setting)
    u, U = pre.increment(pre.index(t0), pre.index(first))
    true_first = rec.groundtruth.interpolate(np.array([first]))[0]
    gaps = np.diff(t_known)
    g = int(np.argmax(gaps))
    return {
        "robot": rec.robot,
        "landmark_rmse_m": res.landmark_rmse_m,
        "landmark_rmse_aligned_m": res.landmark_rmse_aligned_m,
        "map_rotation_rad": angle,
        "rmse_without_rotation_m": left,
        "first_reading_s": first - t0,
        "heading_error_at_first_rad": float(wrap_angle(start[2] + u[2] - true_first[2])),
        "heading_std_at_first_rad": math.sqrt(U[2, 2] + setting.initial_heading_std_rad**2),
        "longest_gap_s": float(gaps[g]),
        "gap_start_s": float(t_known[g] - t0),
        "heading_error_gap_start_rad": heading_error_at(res, rec, float(t_known[g]) + 1e-6),
        "heading_error_gap_end_rad": heading_error_at(res, rec, float(t_known[g + 1])),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset_dir", nargs="?", default=str(DEFAULT_DIR))
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    ds = load_dataset(args.dataset_dir)
    rows = [robot_row(rec, ds.landmarks) for _, rec in sorted(ds.robots.items())]
    if args.json:
        print(json.dumps({"robots": rows}))
        return 0
    print(
        "robot  raw m  align  rot rad  raw-rot m | first s  he rad  std rad"
        " | gap s  from s  he start  he end"
    )
    for r in rows:
        print(
            f"{r['robot']:5.0f} {r['landmark_rmse_m']:6.3f} {r['landmark_rmse_aligned_m']:6.3f}"
            f" {r['map_rotation_rad']:+8.3f} {r['rmse_without_rotation_m']:9.3f} |"
            f" {r['first_reading_s']:7.1f} {r['heading_error_at_first_rad']:+7.3f}"
            f" {r['heading_std_at_first_rad']:8.3f} | {r['longest_gap_s']:5.1f}"
            f" {r['gap_start_s']:7.1f} {r['heading_error_gap_start_rad']:+9.3f}"
            f" {r['heading_error_gap_end_rad']:+7.3f}"
        )
    print(
        "rot: the map's rotation about the start position (unobservable); raw-rot: raw RMSE"
        " without it; he: heading error (at the first reading: dead reckoning from the start;"
        " at the longest stretch without readings: the filter's)."
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
