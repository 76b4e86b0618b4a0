"""Refining a recorded run offline: the batch smoother (:mod:`slam.refine`) over a run's log.

The log's steps are read as the types a replay reads (:func:`server.recorder.read_recording`:
:class:`server.records.StepRecord`) and carried out on a filter by the function the core used
(:func:`server.records.apply_record`), which gives the filter's estimates to start from. The
problem (:class:`slam.refine.SmootherProblem`):

- a pose node at the start, with the filter's start prior (the anchor of the map frame:
  ``FilterStart`` from the log's ``/meta``), and one after every prediction, at the filter's
  estimate there;
- between two nodes, that prediction's control and its covariance as one SE(2) increment
  (:func:`slam.refine.increments_from_controls` with the bicycle model of the recorded
  wheelbase);
- every reading the filter was given (an update: range, bearing, its covariance and the sensor
  offset) at the node of its time; landmarks start at the filter's final map.

A map reset starts the problem again at the reset pose (the map before it is gone from the
filter too); a map loaded from a file after the last reset is refused: its landmarks came with
priors that the log does not hold as readings. A log cut short is refined up to the cut.

Outputs (:func:`write_refined`): the refined map as a map file (:mod:`slam.mapio`'s format:
the last pose and the map with their joint covariance, loadable by ``POST /api/map/load``) and
the refined trajectory in TUM format (one line per node, as ``trajectory.tum`` has one per step).
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from server.recorder import read_recording
from server.records import FilterStart, Load, Predict, Reset, StepRecord, Update, apply_record
from slam.ekf import EkfSlam
from slam.geometry import yaw_to_xyzw
from slam.mapio import map_document
from slam.motion import BicycleModel
from slam.refine import (
    FloatArray,
    SmootherProblem,
    SmootherResult,
    increments_from_controls,
    joint_covariance,
    refine,
)
from slam.snapshot import MapSnapshot

REFINED_MAP = "map_refined.json"
REFINED_TUM = "trajectory_refined.tum"

Progress = Callable[[str], None]


def _quiet(_: str) -> None:
    """No progress shown."""


@dataclass
class _Segment:
    """The nodes, increments and readings since the start (or the last map reset)."""

    first_step: int
    times: list[float]
    poses: list[FloatArray]
    predicts: list[Predict] = field(default_factory=list)
    readings: list[tuple[int, Update]] = field(default_factory=list)  # (node, update)

    @classmethod
    def at(cls, step: int, t: float, pose: FloatArray) -> _Segment:
        return cls(step, [t], [np.array(pose, dtype=float)])

    def predicted(self, record: Predict, t: float, pose: FloatArray) -> None:
        self.predicts.append(record)
        self.times.append(t)
        self.poses.append(np.array(pose, dtype=float))

    def read(self, record: Update) -> None:
        self.readings.append((len(self.poses) - 1, record))


@dataclass(frozen=True)
class RunProblem:
    """A run's smoothing problem, the landmark IDs in its order and the nodes' clock times."""

    problem: SmootherProblem
    landmark_ids: tuple[int, ...]
    node_times: FloatArray
    first_step: int
    steps: int
    cut: str | None = None


def _walk(
    start: FilterStart, initial_pose: FloatArray, steps: list[StepRecord]
) -> tuple[_Segment, EkfSlam]:
    """Carry the steps' records out on a filter: the last segment (from the start or the last
    map reset on) and the filter at the end."""
    if not steps:
        raise ValueError("the log holds no steps: nothing to refine")
    ekf = start.new(initial_pose)
    seg: _Segment | None = None
    loaded_at: int | None = None
    for rec in steps:
        # the step's predictions end at its stamp: they start where the last step ended
        t = rec.stamp - sum(r.dt for r in rec.records if isinstance(r, Predict))
        if seg is None:
            seg = _Segment.at(rec.step, t, ekf.pose)
        for r in rec.records:
            try:
                ekf, _ = apply_record(ekf, r, start)
            except ValueError as exc:
                raise ValueError(f"step {rec.step}: the filter refused {r.op}: {exc}") from exc
            if isinstance(r, Predict):
                t += r.dt
                seg.predicted(r, t, ekf.pose)
            elif isinstance(r, Update):
                seg.read(r)
            elif isinstance(r, Reset):
                seg, loaded_at = _Segment.at(rec.step, t, ekf.pose), None
            elif isinstance(r, Load):
                seg, loaded_at = _Segment.at(rec.step, t, ekf.pose), rec.step
    assert seg is not None
    if loaded_at is not None:
        raise ValueError(
            f"the run loads a saved map at step {loaded_at} (and keeps it to the end): its "
            "landmarks came from another run, not from readings in this log; refine the run "
            "that made the map, or reset the map before driving"
        )
    if not seg.readings:
        raise ValueError(
            f"the run has no landmark readings since step {seg.first_step}: nothing to refine"
        )
    return seg, ekf


def _increments(predicts: list[Predict]) -> tuple[FloatArray, FloatArray]:
    """The predictions as SE(2) increments with covariances (each by its own wheelbase)."""
    n = len(predicts)
    inc, cov = np.zeros((n, 3)), np.zeros((n, 3, 3))
    if not n:
        return inc, cov
    u = np.array([p.u for p in predicts], dtype=float)
    U = np.array([p.U for p in predicts], dtype=float)
    dt = np.array([p.dt for p in predicts], dtype=float)
    wheelbase = np.array([p.wheelbase for p in predicts], dtype=float)
    for wb in np.unique(wheelbase):
        sel = wheelbase == wb
        model = BicycleModel(float(wb))
        inc[sel], cov[sel] = increments_from_controls(model, u[sel], U[sel], dt[sel])
    return inc, cov


def run_problem(path: str | Path, progress: Progress = _quiet) -> RunProblem:
    """The smoothing problem of the run logged at ``path`` (a run directory or its
    ``run.mcap``). ValueError says what is wrong with the log; OSError if it cannot be read."""
    recorded = read_recording(path)
    start = FilterStart.from_meta(recorded.meta)
    try:
        initial = np.asarray(recorded.meta["initial_pose"], dtype=float).reshape(3)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"the log's /meta lacks a valid initial_pose ({exc})") from exc
    if recorded.cut is not None:
        progress(f"the log was cut short ({recorded.cut}); refining its complete steps")
    progress(f"replaying {len(recorded.steps)} steps of the filter")
    seg, ekf = _walk(start, initial, recorded.steps)
    inc, inc_cov = _increments(seg.predicts)
    ids = tuple(sorted({r.landmark_id for _, r in seg.readings}))
    slot = {lid: j for j, lid in enumerate(ids)}
    problem = SmootherProblem(
        poses=np.array(seg.poses),
        increments=inc,
        increment_covs=inc_cov,
        prior_cov=np.diag([start.sigma_xy**2, start.sigma_xy**2, start.sigma_theta**2]),
        obs_node=np.array([n for n, _ in seg.readings], dtype=np.int_),
        obs_landmark=np.array([slot[r.landmark_id] for _, r in seg.readings], dtype=np.int_),
        obs_z=np.array([r.z for _, r in seg.readings], dtype=float),
        obs_cov=np.array([r.R for _, r in seg.readings], dtype=float),
        landmarks=np.array([ekf.landmark(lid)[0] for lid in ids], dtype=float),
        sensor_offset=np.array([r.offset for _, r in seg.readings], dtype=float),
        prior_pose=seg.poses[0],
    )
    return RunProblem(
        problem,
        ids,
        np.array(seg.times),
        seg.first_step,
        len(recorded.steps),
        recorded.cut,
    )


@dataclass(frozen=True)
class RefinedRun:
    """A run's problem and the smoother's solution."""

    run: RunProblem
    result: SmootherResult

    def map_document(self, metadata: dict[str, Any] | None = None) -> dict[str, Any]:
        """The refined map as a map file's document: the last pose and the landmarks, with
        their joint covariance (the correlations survive a load)."""
        m, n_lm = self.run.problem.n_nodes, self.run.problem.n_landmarks
        info = self.result.information
        assert info is not None
        index = np.concatenate([3 * (m - 1) + np.arange(3), 3 * m + np.arange(2 * n_lm)])
        cov = joint_covariance(info, index)
        covs = np.array([cov[3 + 2 * j : 5 + 2 * j, 3 + 2 * j : 5 + 2 * j] for j in range(n_lm)])
        snap = MapSnapshot(
            float(self.run.node_times[-1]),
            self.result.poses[-1],
            cov[:3, :3],
            self.run.landmark_ids,
            self.result.landmarks,
            covs.reshape(-1, 2, 2),
        )
        doc = map_document(snap, metadata={"source": "picar-slam refine", **(metadata or {})})
        doc["covariance"] = cov.tolist()
        return doc

    def tum_lines(self) -> list[str]:
        """The refined trajectory, one TUM line per node (``t x y z qx qy qz qw``)."""
        lines = []
        for t, (x, y, th) in zip(self.run.node_times, self.result.poses, strict=True):
            q = yaw_to_xyzw(float(th))
            lines.append(f"{t:.6f} {x:.6f} {y:.6f} 0 {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}")
        return lines


def refine_recording(path: str | Path, progress: Progress = _quiet) -> RefinedRun:
    """Read the run at ``path``, build its problem and solve it (see the module docstring)."""
    run = run_problem(path, progress)
    pb = run.problem
    progress(
        f"smoothing {pb.n_nodes} poses, {pb.n_landmarks} landmarks, "
        f"{pb.obs_node.size} readings (steps {run.first_step}..{run.steps - 1})"
    )
    result = refine(pb)
    progress(
        f"cost {result.initial_cost:.1f} -> {result.cost:.1f} in {result.iterations} "
        f"iterations, {result.seconds:.2f} s" + ("" if result.success else " (NOT converged)")
    )
    return RefinedRun(run, result)


def _write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (a reader never sees half a file)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_refined(refined: RefinedRun, directory: str | Path, run: str = "") -> tuple[Path, Path]:
    """Write the refined map file and TUM trajectory into ``directory``; their paths."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    r = refined.result
    meta = {
        "run": run,
        "first_step": refined.run.first_step,
        "steps": refined.run.steps,
        "cost": r.cost,
        "initial_cost": r.initial_cost,
        "iterations": r.iterations,
        "converged": r.success,
    }
    map_path, tum_path = out / REFINED_MAP, out / REFINED_TUM
    doc = refined.map_document(meta)
    _write_text(map_path, json.dumps(doc, indent=1, allow_nan=False) + "\n")
    _write_text(tum_path, "\n".join(refined.tum_lines()) + "\n")
    return map_path, tum_path
