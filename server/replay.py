"""Replaying a recorded run offline: the log's filter records, read back as the same types the
core wrote, carried out by the same function the core used (:func:`server.records.apply_record`)
in the same order give the same estimates (the filter is deterministic). That checks a log and
lets a run be re-analysed; `run_plot` gives the figure of the replayed run (``replay --plot``)."""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from server.recorder import read_recording
from server.records import FilterStart, StepRecord, apply_record
from slam.ekf import EkfSlam
from slam.trajectory_plot import RunPlot

log = logging.getLogger(__name__)

StepHook = Callable[[StepRecord, EkfSlam], None]
"""Called after each replayed step with its record and the filter (progress, trajectories)."""


@dataclass(frozen=True)
class ReplayResult:
    steps: int
    landmarks: int
    max_pose_diff: float
    max_landmark_diff: float
    final_pose: np.ndarray
    cut: str | None = None  # the log was cut short there (its complete steps were replayed)
    # the replayed run: step stamps (n,), poses (n, 3), pose covariances (n, 3, 3), the final
    # map (ID -> mean, covariance) and where the landmarks really are, if the log tells
    stamps: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0), repr=False)
    poses: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)), repr=False)
    pose_covs: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3, 3)), repr=False)
    map: dict[int, tuple[NDArray[np.float64], NDArray[np.float64]]] = field(
        default_factory=dict, repr=False
    )
    reference: dict[int, tuple[float, float]] = field(default_factory=dict, repr=False)


def replay_records(
    start: FilterStart,
    initial_pose: np.ndarray,
    steps: list[StepRecord],
    on_step: StepHook | None = None,
) -> tuple[EkfSlam, float, float]:
    """Carry out the steps' records on a new filter; the filter and the largest differences of
    pose and landmarks from the recorded estimates."""
    ekf = start.new(initial_pose)
    max_pose = 0.0
    max_lm = 0.0
    for rec in steps:
        for record in rec.records:
            try:
                ekf, _ = apply_record(ekf, record, start)
            except ValueError as exc:
                raise ValueError(f"step {rec.step}: the filter refused {record.op}: {exc}") from exc
        max_pose = max(max_pose, float(np.max(np.abs(ekf.pose - np.asarray(rec.pose)))))
        for key, xy in rec.landmarks.items():
            est, _ = ekf.landmark(key)
            max_lm = max(max_lm, float(np.max(np.abs(est - np.asarray(xy)))))
        if on_step is not None:
            on_step(rec, ekf)
    return ekf, max_pose, max_lm


def replay(path: str | Path, on_step: Callable[[int, int], None] | None = None) -> ReplayResult:
    """Re-run the filter records of the log at ``path``; compare with the recorded estimates.
    ``on_step(done, total)`` after each step (for a progress bar)."""
    recorded = read_recording(path)
    meta, steps = recorded.meta, recorded.steps
    start = FilterStart.from_meta(meta)
    try:
        pose = np.asarray(meta["initial_pose"], dtype=float).reshape(3)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"the log's /meta lacks a valid initial_pose ({exc})") from exc
    stamps: list[float] = []
    poses: list[NDArray[np.float64]] = []
    covs: list[NDArray[np.float64]] = []

    def keep(rec: StepRecord, ekf: EkfSlam) -> None:
        stamps.append(rec.stamp)
        poses.append(ekf.pose)
        covs.append(ekf.pose_cov)
        if on_step is not None:
            on_step(len(stamps), len(steps))

    ekf, max_pose, max_lm = replay_records(start, pose, steps, keep)
    return ReplayResult(
        len(steps),
        len(ekf.landmark_ids),
        max_pose,
        max_lm,
        ekf.pose,
        recorded.cut,
        stamps=np.asarray(stamps, dtype=np.float64),
        poses=np.asarray(poses, dtype=np.float64).reshape(-1, 3),
        pose_covs=np.asarray(covs, dtype=np.float64).reshape(-1, 3, 3),
        map={int(k): ekf.landmark(k) for k in ekf.landmark_ids},
        reference=true_landmarks(meta),
    )


def true_landmarks(meta: Mapping[str, Any]) -> dict[int, tuple[float, float]]:
    """Where the landmarks of a simulated run really are (its world file, or the default
    world); empty for a run on the car, or when the world file cannot be read any more."""
    if not meta.get("simulated"):
        return {}
    from hardware.sim.world import WorldFileError, default_world, load_world

    config = meta.get("config")
    car = config.get("car") if isinstance(config, Mapping) else None
    path = car.get("world") if isinstance(car, Mapping) else None  # as server/car_factory.py
    try:
        world = load_world(path) if path else default_world()
    except (OSError, WorldFileError) as exc:
        log.warning("the run's world %s cannot be read (%s): no true landmarks", path, exc)
        return {}
    return {lm.key: (float(lm.x), float(lm.y)) for lm in world.landmarks}


def run_plot(result: ReplayResult, title: str) -> RunPlot:
    """The figure's data of a replayed run: no ground truth trajectory is logged, so the error
    charts show the filter's own 1-sigma; the landmarks' truth where the log tells it."""
    return RunPlot(
        title=title,
        times=result.stamps,
        estimate=result.poses,
        pose_covs=result.pose_covs,
        landmarks=result.map,
        reference=result.reference,
        reference_label="true landmarks (the simulated world)",
    )
