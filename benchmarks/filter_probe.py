"""The filter's honesty on the simulated car, measured against the simulator's truth.

A :class:`FilterProbe` follows the service's filter call by call: it carries every step's
records (``server.records``) out on a shadow copy of the filter (the same numbers: a replay
reproduces the estimates exactly) and, beside it, compares with the truth:

- each reading: its error against the true range and bearing (``z - h(true pose, true
  landmark)``, the sensor's offset as the reading gives it) normalised by its own R (range and
  bearing apart: the sensor's noise model against its real accuracy), the filter's normalised
  innovation squared (``mahalanobis2``, chi-square with 2 dof when consistent) and what became
  of it (new, fused, gated, refused);
- each step's odometry: the step's controls dead-reckoned from the true pose at the step's start
  against the true pose at its end, with the covariance the filter adds for them (the process
  noise, propagated over the step's pieces): NEES per degree of freedom in the directions that
  noise spans (1 when consistent), and the error's mean (a bias);
- the pose after the step: NEES (3 dof) against the true pose;
- the map at each lap mark: each landmark's NEES (2 dof) and its error.

:meth:`FilterProbe.summary` gives them per lap (the laps the core counts) as plain numbers.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from hardware.sim.car import SimTruth
from server.records import FilterRecord, FilterStart, Predict, Update, apply_record
from slam.align import rigid_align_2d
from slam.ekf import EkfSlam
from slam.geometry import wrap_angle
from slam.motion import BicycleModel
from slam.observe import observe

FloatArray = NDArray[np.float64]


@dataclass
class LapFigures:
    """What one lap's steps saw (lists of per-item numbers; summarised in :meth:`as_dict`)."""

    new: int = 0
    fused: int = 0
    gated: int = 0
    refused: int = 0
    range_z: list[float] = field(default_factory=list)  # (z - true) / sqrt(R_rr)
    bearing_z: list[float] = field(default_factory=list)
    range_err: list[tuple[float, float]] = field(default_factory=list)  # (range, z - true)
    nis: list[float] = field(default_factory=list)  # of the corrections (fused or gated)
    odometry_nees: list[float] = field(default_factory=list)  # per dof (1 when consistent)
    odometry_err: list[FloatArray] = field(default_factory=list)  # in the step's start frame
    pose_nees: list[float] = field(default_factory=list)
    landmark_nees: list[float] = field(default_factory=list)  # at the lap's end
    landmark_err: list[float] = field(default_factory=list)
    landmark_err_aligned: list[float] = field(default_factory=list)  # after a rigid alignment
    map_scale: float | None = None  # the map's spread about its centroid / the truth's

    def as_dict(self) -> dict[str, float | int | None]:
        def mean(v: Sequence[float]) -> float | None:
            return float(np.mean(v)) if len(v) else None

        def rms(v: Sequence[float]) -> float | None:
            return float(np.sqrt(np.mean(np.square(v)))) if len(v) else None

        odo = np.array(self.odometry_err) if self.odometry_err else np.zeros((0, 3))
        return {
            "readings_new": self.new,
            "readings_fused": self.fused,
            "readings_gated": self.gated,
            "readings_refused": self.refused,
            "range_z_rms": rms(self.range_z),
            "range_z_mean": mean(self.range_z),
            "bearing_z_rms": rms(self.bearing_z),
            "bearing_z_mean": mean(self.bearing_z),
            "nis_mean": mean(self.nis),
            "odometry_nees_per_dof_mean": mean(self.odometry_nees),
            "odometry_heading_err_mean": float(odo[:, 2].mean()) if len(odo) else None,
            "odometry_heading_err_rms": rms(odo[:, 2].tolist()),
            "odometry_forward_err_mean": float(odo[:, 0].mean()) if len(odo) else None,
            "pose_nees_mean": mean(self.pose_nees),
            "landmark_nees_mean": mean(self.landmark_nees),
            "landmark_err_mean": mean(self.landmark_err),
            "landmark_err_aligned_mean": mean(self.landmark_err_aligned),
            "map_scale": self.map_scale,
        }


def _relative(frame: FloatArray, pose: FloatArray) -> FloatArray:
    """``pose`` in the frame of ``frame`` (x forward, y left, heading difference)."""
    c, s = math.cos(frame[2]), math.sin(frame[2])
    dx, dy = pose[0] - frame[0], pose[1] - frame[1]
    return np.array([c * dx + s * dy, -s * dx + c * dy, wrap_angle(pose[2] - frame[2])])


class FilterProbe:
    """Follows one run's filter (see the module docstring); ``ekf`` is the filter as it starts."""

    def __init__(self, ekf: EkfSlam, start: FilterStart, truth: SimTruth, t0: float) -> None:
        self.ekf = ekf.copy()
        self.start = start
        self.truth = truth
        self.t_last = float(t0)
        self.laps: list[LapFigures] = [LapFigures()]
        # a landmark's normalised (range, bearing) errors in consecutive steps
        self.lag1: list[tuple[float, float, float, float]] = []
        self._last_z: dict[int, tuple[int, float, float]] = {}
        self._steps = 0

    def step(self, records: Sequence[FilterRecord], now: float, lap_ended: bool) -> None:
        """Carry out one step's records (the step ended at clock time ``now``)."""
        lap = self.laps[-1]
        t = self.t_last
        pose0 = self.truth.pose_at(t)
        dead = pose0.copy()
        cov = np.zeros((3, 3))
        for rec in records:
            if isinstance(rec, Predict):
                model = BicycleModel(rec.wheelbase)
                dead, F_x, F_u = model.step(dead, np.asarray(rec.u), rec.dt)
                cov = F_x @ cov @ F_x.T + F_u @ np.asarray(rec.U) @ F_u.T
                t += rec.dt
            elif isinstance(rec, Update):
                self._reading(rec, t, lap)
            with contextlib.suppress(ValueError):  # a refused reading: counted in _reading
                self.ekf, _ = apply_record(self.ekf, rec, self.start)
        self.t_last = float(now)
        true_now = self.truth.pose_at(now)
        w, v = np.linalg.eigh(cov)
        keep = w > 1e-9 * max(float(w[-1]), 1e-300)
        if w[-1] > 0.0:  # moving: NEES per dof in the directions the noise spans
            err = _relative(pose0, dead) - _relative(pose0, true_now)
            err[2] = wrap_angle(err[2])
            c, s = math.cos(pose0[2]), math.sin(pose0[2])
            rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
            proj = (rot @ v[:, keep]).T @ err
            lap.odometry_nees.append(float(np.sum(proj**2 / w[keep])) / int(keep.sum()))
            lap.odometry_err.append(err)
        e = self.ekf.pose - true_now
        e[2] = wrap_angle(e[2])
        lap.pose_nees.append(float(e @ np.linalg.solve(self.ekf.pose_cov, e)))
        self._steps += 1
        if lap_ended:
            self._map(lap)
            self.laps.append(LapFigures())

    def _reading(self, rec: Update, t: float, lap: LapFigures) -> None:
        true_lm = self.truth.true_landmarks().get(rec.landmark_id)
        new = not self.ekf.has_landmark(rec.landmark_id)
        try:
            _, correction = apply_record(self.ekf.copy(), rec, self.start)
        except ValueError:
            lap.refused += 1
            return
        if new:
            lap.new += 1
        elif correction is not None:
            lap.nis.append(correction.mahalanobis2)
            if correction.accepted:
                lap.fused += 1
            else:
                lap.gated += 1
        if true_lm is None:
            return
        z_true, _, _ = observe(self.truth.pose_at(t), np.asarray(true_lm[:2]), rec.offset)
        err = np.asarray(rec.z) - z_true
        err[1] = wrap_angle(err[1])
        R = np.asarray(rec.R)
        zr = float(err[0] / math.sqrt(R[0, 0]))
        zb = float(err[1] / math.sqrt(R[1, 1]))
        lap.range_z.append(zr)
        lap.bearing_z.append(zb)
        lap.range_err.append((float(rec.z[0]), float(err[0])))
        last = self._last_z.get(rec.landmark_id)
        if last is not None and last[0] == self._steps - 1:
            self.lag1.append((last[1], zr, last[2], zb))
        self._last_z[rec.landmark_id] = (self._steps, zr, zb)

    def _map(self, lap: LapFigures) -> None:
        truth = self.truth.true_landmarks()
        ids = [i for i in self.ekf.landmark_ids if i in truth]
        est = np.array([self.ekf.landmark(i)[0] for i in ids]).reshape(-1, 2)
        true = np.array([np.asarray(truth[i][:2]) for i in ids]).reshape(-1, 2)
        for lid, m, t in zip(ids, est, true, strict=True):
            e = m - t
            lap.landmark_nees.append(float(e @ np.linalg.solve(self.ekf.landmark(lid)[1], e)))
            lap.landmark_err.append(float(np.hypot(*e)))
        if len(ids) >= 3:
            rot, shift, _ = rigid_align_2d(est, true)
            lap.landmark_err_aligned.extend(np.hypot(*(est @ rot.T + shift - true).T).tolist())
            spread = np.linalg.norm(est - est.mean(axis=0))
            lap.map_scale = float(spread / np.linalg.norm(true - true.mean(axis=0)))

    def summary(self) -> dict[str, object]:
        """Per lap figures, the lag-1 correlation of a landmark's normalised range and bearing
        errors between consecutive steps (0 for independent readings) and the range error's
        bias and spread per range bucket."""
        laps = [lap.as_dict() for lap in self.laps if lap.pose_nees]
        lag = np.array(self.lag1) if self.lag1 else np.zeros((0, 4))
        enough = len(lag) > 2
        corr_r = float(np.corrcoef(lag[:, 0], lag[:, 1])[0, 1]) if enough else None
        corr_b = float(np.corrcoef(lag[:, 2], lag[:, 3])[0, 1]) if enough else None
        every = [e for lap in self.laps for e in lap.range_err]
        buckets = []
        for lo, hi in ((0.0, 0.75), (0.75, 1.25), (1.25, 1.75), (1.75, 9.0)):
            errs = [e for r, e in every if lo <= r < hi]
            if errs:
                buckets.append(
                    {
                        "range_m": [lo, hi],
                        "n": len(errs),
                        "bias_m": float(np.mean(errs)),
                        "std_m": float(np.std(errs)),
                    }
                )
        return {
            "per_lap": laps,
            "range_z_lag1_corr": corr_r,
            "bearing_z_lag1_corr": corr_b,
            "range_buckets": buckets,
        }
