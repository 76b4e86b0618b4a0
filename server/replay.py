"""Replaying a recorded run offline: the same filter calls in the same order give the same
estimates (the filter is deterministic), which checks a log and lets a run be re-analysed."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from server.loop import start_filter
from server.mapfile import filter_from_json
from server.recorder import read_log
from slam.ekf import EkfSlam
from slam.motion import BicycleModel


@dataclass(frozen=True)
class ReplayResult:
    steps: int
    landmarks: int
    max_pose_diff: float
    max_landmark_diff: float
    final_pose: np.ndarray


def _initial_filter(meta: dict, pose: list[float] | None = None) -> EkfSlam:
    return start_filter(
        meta["initial_pose"] if pose is None else pose,
        float(meta["initial_sigma_xy"]),
        float(meta["initial_sigma_theta"]),
        float(meta["gate_chi2"]),
    )


def replay(path: str | Path) -> ReplayResult:
    """Re-run the filter calls of the log at ``path``; compare with the recorded estimates."""
    meta, steps = read_log(path)
    ekf = _initial_filter(meta)
    models: dict[float, BicycleModel] = {}
    max_pose = 0.0
    max_lm = 0.0
    for rec in steps:
        for op in rec["ops"]:
            kind = op["op"]
            if kind == "predict":
                wb = float(op["wheelbase"])
                model = models.setdefault(wb, BicycleModel(wb))
                ekf.predict(model, np.asarray(op["u"]), np.asarray(op["U"]), float(op["dt"]))
            elif kind == "update":
                ekf.update(
                    int(op["id"]), np.asarray(op["z"]), np.asarray(op["R"]), tuple(op["offset"])
                )
            elif kind == "reset":
                ekf = _initial_filter(meta, op["pose"])
            elif kind == "load":
                ekf = filter_from_json(op["map"], gate_chi2=float(meta["gate_chi2"]))
            else:
                raise ValueError(f"step {rec['step']}: unknown filter call {kind!r} in the log")
        max_pose = max(max_pose, float(np.max(np.abs(ekf.pose - np.asarray(rec["pose"])))))
        for key, xy in rec["landmarks"].items():
            est, _ = ekf.landmark(int(key))
            max_lm = max(max_lm, float(np.max(np.abs(est - np.asarray(xy)))))
    return ReplayResult(len(steps), len(ekf.landmark_ids), max_pose, max_lm, ekf.pose)
