"""Measure the MRCLAM robots' odometry and camera timing against the Vicon ground truth.

The derivation of the motion and timing values of `slam.evaluate.MrclamSetting`, independent
of any filter (only odometry, readings, surveyed landmarks and ground truth), one row per robot
and the pooled figure:

1. ``lag``: heading error RMS [rad] of odometry windows (2 s and 10 s) for a few drive-lag
   models (dead time + first-order time constant), the odometry conditioned as the filter does
   (`slam.evaluate.condition_controls`).
2. ``camera``: the shift [s] of the Vicon pose that minimises the bearing error of the
   landmark readings (range < 4 m, |yaw rate| > 0.2 rad/s, errors < 0.2 rad, bias removed):
   where in the Vicon clock each image was taken relative to its stamp (negative: before).
3. ``change noise``: a non-negative least-squares fit, over windows of 2..30 s, of the squared
   heading error of the conditioned odometry as ``s * q + sigma_tau^2 * J``, ``q`` the heading
   variance of the setting's continuous yaw noise over the window and ``J`` the sum of the
   squared changes of the reported yaw rate in it.
4. ``dead zone``: heading error RMS of 2, 10 and 30 s windows with a dead zone on the realised
   yaw rate (``MrclamSetting.yaw_rate_dead_zone``: rates under it are not turned).
5. ``increment NEES``: the mean 3-dof NEES of odometry increments (the filter's
   pre-integration, `slam.evaluate.Preintegration`) against the ground truth, for windows of
   3..60 s, with the default setting (3 is honest, below 3 cautious).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/mrclam_odometry.py [DATASET_DIR] [--json]

With ``--json``: one object ``{"lag": [{"delay_s", "tau_s", "window_s", "robots": [..],
"mean"}], "camera_shift_s": {robot: s}, "change_noise": [{"window_s", "continuous_scale",
"sigma_tau_s"}], "dead_zone": [{"dead_zone", "window_s", "robots", "mean"}],
"increment_nees": [{"window_s", "robots", "mean"}]}``.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from numpy.typing import NDArray  # noqa: E402
from scipy.optimize import nnls  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from slam.evaluate import (  # noqa: E402
    Controls,
    MrclamSetting,
    Preintegration,
    condition_controls,
)
from slam.geometry import wrap_angle  # noqa: E402
from slam.mrclam import MrclamDataset, RobotRecording, load_dataset  # noqa: E402

FloatArray = NDArray[np.float64]

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DIR = ROOT.parent / "shared" / "data" / "mrclam" / "MRCLAM_Dataset6"
#: (dead time, time constant) [s] of the lag models compared
LAG_MODELS = ((0.0, 0.0), (0.25, 0.0), (0.05, 0.2), (0.0, 0.25), (0.1, 0.15))
LAG_WINDOWS_S = (2.0, 10.0)
CAMERA_SHIFTS_S = np.round(np.arange(-0.2, 0.201, 0.01), 2)
CHANGE_WINDOWS_S = (2.0, 5.0, 10.0, 30.0)
NEES_WINDOWS_S = (3.0, 10.0, 30.0, 60.0)
DEAD_ZONES = (0.0, 0.005, 0.01, 0.015, 0.02, 0.03)
DEAD_ZONE_WINDOWS_S = (2.0, 10.0, 30.0)
#: increments shorter than this are left out of the NEES (a robot standing still has no
#: lateral variance: its covariance is singular there)
MIN_TRAVEL_M = 0.05
#: readings used for the camera timing: close, while turning, not outliers
CAMERA_MAX_RANGE_M = 4.0
CAMERA_MIN_YAW_RATE = 0.2
CAMERA_MAX_ERROR_RAD = 0.2


@dataclass(frozen=True)
class ErrorRow:
    """One figure per robot under one model: ``label`` (for the table), ``params`` (for JSON)."""

    label: str
    params: dict[str, float]
    robots: list[float]

    @property
    def mean(self) -> float:
        """Mean over the robots."""
        return float(np.mean(self.robots))

    def as_json(self) -> dict[str, object]:
        """The row as a JSON object: the params, ``robots`` and ``mean``."""
        return {**self.params, "robots": self.robots, "mean": self.mean}

    def line(self) -> str:
        """The row as a table line."""
        return (
            f"   {self.label:46s} "
            + " ".join(f"{x:6.4f}" for x in self.robots)
            + (f"  {self.mean:6.4f}")
        )


def heading_rms(ds: MrclamDataset, setting: MrclamSetting, window: float) -> list[float]:
    """Per robot, the heading error RMS [rad] of back-to-back odometry windows."""
    return [
        float(np.sqrt(np.mean(heading_errors(rec, setting, window)[1] ** 2)))
        for _, rec in sorted(ds.robots.items())
    ]


def window_starts(rec: RobotRecording, controls: Controls, window: float) -> FloatArray:
    """Start times of back-to-back windows inside the controls and the ground truth."""
    st = np.arange(controls.t[0] + 2.0, controls.t[-1] - window - 2.0, window)
    gt = rec.groundtruth
    keep: FloatArray = st[gt.covers(st) & gt.covers(st + window)]
    return keep


def heading_errors(
    rec: RobotRecording, setting: MrclamSetting, window: float
) -> tuple[FloatArray, FloatArray, Controls]:
    """(window starts, true minus odometry heading change of each window, the controls)."""
    c = condition_controls(rec.odometry, setting)
    heading = np.concatenate([[0.0], np.cumsum(c.omega * np.diff(c.t))])
    st = window_starts(rec, c, window)
    g = rec.groundtruth.interpolate(np.concatenate([st, st + window])).reshape(2, -1, 3)
    odo = np.interp(st + window, c.t, heading) - np.interp(st, c.t, heading)
    e = np.asarray(wrap_angle(g[1, :, 2] - g[0, :, 2] - odo), dtype=float)
    return st, e, c


def lag_rows(ds: MrclamDataset, base: MrclamSetting) -> list[ErrorRow]:
    """Heading error RMS per lag model and window length."""
    rows = []
    for window in LAG_WINDOWS_S:
        for delay, tau in LAG_MODELS:
            s = base.replace(odometry_delay_s=delay, control_time_constant_s=tau)
            rows.append(
                ErrorRow(
                    f"delay {delay:.2f} s, tau {tau:.2f} s, {window:.0f} s",
                    {"delay_s": delay, "tau_s": tau, "window_s": window},
                    heading_rms(ds, s, window),
                )
            )
    return rows


def camera_shift(rec: RobotRecording, landmarks: dict[int, tuple[float, float]]) -> float:
    """The Vicon time shift [s] that minimises the bearing error of the robot's readings."""
    rd, gt = rec.readings, rec.groundtruth
    known = np.array([s in landmarks for s in rd.subject]) & gt.covers(rd.t)
    t, bearing, rng = rd.t[known], rd.bearing_rad[known], rd.range_m[known]
    lm = np.array([landmarks[s] for s in rd.subject[known]])
    ahead, behind = gt.interpolate(t + 0.25), gt.interpolate(t - 0.25)
    turning = np.abs(wrap_angle(ahead[:, 2] - behind[:, 2])) / 0.5 > CAMERA_MIN_YAW_RATE
    best, best_rms = 0.0, np.inf
    for shift in CAMERA_SHIFTS_S:
        ts = t + shift
        p = gt.interpolate(np.clip(ts, gt.t[0], gt.t[-1]))
        pred = np.arctan2(lm[:, 1] - p[:, 1], lm[:, 0] - p[:, 0]) - p[:, 2]
        e = np.asarray(wrap_angle(bearing - pred), dtype=float)
        m = turning & gt.covers(ts) & (np.abs(e) < CAMERA_MAX_ERROR_RAD)
        m &= rng < CAMERA_MAX_RANGE_M
        rms = float(np.sqrt(np.mean((e[m] - np.median(e[m])) ** 2)))
        if rms < best_rms:
            best, best_rms = float(shift), rms
    return best


def change_noise_rows(ds: MrclamDataset, base: MrclamSetting) -> list[dict[str, float]]:
    """The fit of item 3 of the module docstring, pooled over the robots, per window length."""
    rows: list[dict[str, float]] = []
    for window in CHANGE_WINDOWS_S:
        features, targets = [], []
        for _, rec in sorted(ds.robots.items()):
            st, e, c = heading_errors(rec, base, window)
            sw = (
                base.yaw_noise_per_yaw_rate * np.abs(c.omega)
                + base.yaw_noise_per_speed * np.abs(c.v)
                + base.yaw_noise_floor
            )
            cq = np.concatenate([[0.0], np.cumsum(sw**2 * np.diff(c.t))])
            od = rec.odometry
            cj = np.cumsum(np.diff(od.omega, prepend=0.0) ** 2)
            tj = od.t + base.odometry_delay_s
            q = np.interp(st + window, c.t, cq) - np.interp(st, c.t, cq)
            j = np.interp(st + window, tj, cj) - np.interp(st, tj, cj)
            features.append(np.column_stack([q, j]))
            targets.append(e**2)
        coef, _ = nnls(np.concatenate(features), np.concatenate(targets))
        rows.append(
            {
                "window_s": window,
                "continuous_scale": float(coef[0]),
                "sigma_tau_s": float(np.sqrt(coef[1])),
            }
        )
    return rows


def dead_zone_rows(ds: MrclamDataset, base: MrclamSetting) -> list[ErrorRow]:
    """Heading error RMS per yaw-rate dead zone and window length."""
    rows = []
    for zone in DEAD_ZONES:
        s = base.replace(yaw_rate_dead_zone=zone)
        for window in DEAD_ZONE_WINDOWS_S:
            rows.append(
                ErrorRow(
                    f"dead zone {zone:.3f} rad/s, {window:.0f} s",
                    {"dead_zone": zone, "window_s": window},
                    heading_rms(ds, s, window),
                )
            )
    return rows


def increment_nees(rec: RobotRecording, setting: MrclamSetting, window: float) -> float:
    """Mean 3-dof NEES of the pre-integrated odometry increments of ``window`` seconds."""
    c = condition_controls(rec.odometry, setting)
    st = window_starts(rec, c, window)
    pre = Preintegration(c, np.concatenate([st, st + window]), setting)
    gt = rec.groundtruth
    a, b = gt.interpolate(st), gt.interpolate(st + window)
    nees = []
    for k, t in enumerate(st):
        u, U = pre.increment(pre.index(float(t)), pre.index(float(t + window)))
        if np.hypot(u[0], u[1]) < MIN_TRAVEL_M:  # standing still: no lateral variance
            continue
        ca, sa = np.cos(a[k, 2]), np.sin(a[k, 2])
        d = b[k, :2] - a[k, :2]
        true = np.array([ca * d[0] + sa * d[1], -sa * d[0] + ca * d[1], b[k, 2] - a[k, 2]])
        e = true - u
        e[2] = wrap_angle(float(e[2]))
        nees.append(float(e @ np.linalg.solve(U, e)))
    return float(np.mean(nees))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset_dir", nargs="?", default=str(DEFAULT_DIR))
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    ds = load_dataset(args.dataset_dir)
    base = MrclamSetting()
    lag = lag_rows(ds, base)
    camera = {r: camera_shift(rec, ds.landmarks) for r, rec in sorted(ds.robots.items())}
    change = change_noise_rows(ds, base)
    zones = dead_zone_rows(ds, base)
    nees = [
        ErrorRow(
            f"{window:.0f} s windows",
            {"window_s": window},
            [increment_nees(rec, base, window) for _, rec in sorted(ds.robots.items())],
        )
        for window in NEES_WINDOWS_S
    ]
    if args.json:
        out = {
            "lag": [row.as_json() for row in lag],
            "camera_shift_s": camera,
            "change_noise": change,
            "dead_zone": [row.as_json() for row in zones],
            "increment_nees": [row.as_json() for row in nees],
        }
        print(json.dumps(out))
        return 0
    robots = " ".join(f"{'r' + str(r):>6}" for r in sorted(ds.robots))
    print(f"1. heading error RMS [rad] of odometry windows   {robots}   mean")
    print("\n".join(row.line() for row in lag))
    shifts = ", ".join(f"r{r} {s:+.2f}" for r, s in camera.items())
    print(f"2. camera: image taken at stamp + [s]: {shifts}")
    print("3. heading error^2 = s * q(continuous noise) + sigma_tau^2 * sum(change^2):")
    for c in change:
        print(
            f"   {c['window_s']:4.0f} s windows: s {c['continuous_scale']:.3f},"
            f" sigma_tau {c['sigma_tau_s']:.3f} s"
        )
    print(f"4. heading error RMS [rad] with a yaw-rate dead zone {robots}   mean")
    print("\n".join(row.line() for row in zones))
    print(f"5. mean 3-dof NEES of odometry increments (default setting) {robots}   mean")
    print("\n".join(row.line() for row in nees))
    return 0


if __name__ == "__main__":
    sys.exit(main())
