"""Run EKF-SLAM over an MRCLAM recording and score it against the ground truth.

One robot at a time (`run_robot`): the filter starts at the robot's ground-truth pose at the
first odometry sample, predicts with the unicycle model on the robot's odometry and corrects
with its landmark readings in time order (readings of other robots and of unknown barcodes were
already skipped and counted by `slam.mrclam`). The score (`RobotResult`):

- landmark RMSE of the final map against the surveyed landmarks, raw and after the best 2D rigid
  alignment (rotation + translation, no scale: Kabsch/Umeyama) of the estimated map onto the true
  one;
- ATE: RMSE of the estimated robot position against the ground truth interpolated at the
  estimate times (every odometry boundary and every reading time inside the ground truth span);
- mean pose NEES (3 dof, heading error wrapped) of the posterior after each reading time;
- readings used (accepted), gated (rejected by the Mahalanobis gate or by the range limits of
  the setting) and skipped (other robots and unknown barcodes), and the run time in seconds.

How the robot is modelled is one small value, `MrclamSetting`; its defaults are the chosen
setting (one for all robots) and its docstring says why each value.

Prediction is done from pre-integrated odometry (`Preintegration`): the odometry samples
between two reading times are integrated, each with the exact unicycle arc, into one SE(2)
increment whose covariance is the first-order propagation of every sample's control noise
(vectorised in numpy). One filter prediction with that increment (`slam.motion.IncrementModel`)
gives the
same mean and, to first order, the same covariance as one `UnicycleModel` prediction per sample
(``MrclamSetting.merge_predictions = False`` does exactly that, for comparison) at a small
fraction of the Python cost.
"""

from __future__ import annotations

import functools
import logging
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam.align import aligned_rmse
from slam.calibration import SCALES, prior
from slam.ekf import DEFAULT_LINEARIZATION, EkfSlam, Linearization
from slam.geometry import to_world, wrap_angle, yaw_to_xyzw
from slam.motion import IncrementModel, UnicycleModel
from slam.mrclam import GroundTruth, MrclamDataset, Odometry, RobotRecording

FloatArray = NDArray[np.float64]

logger = logging.getLogger(__name__)

RESULT_KEYS = (
    "landmark_rmse_m",
    "landmark_rmse_aligned_m",
    "ate_m",
    "nees_mean",
    "readings_used",
    "readings_gated",
    "readings_skipped",
    "seconds",
)


@dataclass(frozen=True)
class MrclamSetting:
    """How the MRCLAM robots and their sensor are modelled: ONE setting for all robots.

    The defaults are the chosen setting. Each value is a physical property measured on
    Dataset 6 against the Vicon ground truth (not a per-robot fit); see the field comments.
    `plain` gives the textbook filter it replaces (odometry taken at face value, constant noise,
    every reading treated as independent).

    Motion (the odometry reports the *commanded* velocity, held between samples):

    - ``odometry_delay_s = 0.05``, ``control_time_constant_s = 0.2``: the drive follows the
      command through a first-order lag of 0.2 s after a 0.05 s dead time (mean lag 0.25 s).
      This minimises the heading error of 2 s odometry windows (0.053 rad RMS with no lag,
      0.035 with it); a pure 0.25 s delay is nearly as good. Fitting a pure delay plus a scale
      instead gives the scales of 0.75..0.85 that made the yaw rate look smaller than reported:
      the misfit of the timing shrinks the fitted scale. The lag is relative to the camera too
      (the images are taken 0.05 s before their stamps, below), so the filter, which only
      relates odometry to readings, needs it; `benchmarks/mrclam_odometry.py` re-measures it.
    - ``yaw_rate_scale = 1.0``: with the lag, the commonest large command (the 0.398 rad/s
      turn) is realised at 0.98..1.0 on every robot; medium commands (0.1..0.3 rad/s) at
      0.87..0.95, which the yaw noise below covers. A scale of 0.95 worsens the raw map
      error, ATE and NEES (0.45 m / 0.39 m / 5.0); 0.8 doubles them.
    - ``speed_scale = 1.04``, ``speed_loss_per_yaw_rate = 1.0`` [s/rad]: driving straight the
      robots cover 1.035 times the reported distance; while turning they are slower, the wheel
      speed saturating (0.95 of it at 0.05 rad/s, 0.77 at 0.25, 0.59 at 0.41):
      ``v = 1.04 v_cmd max(0, 1 - |omega|)``. This halves the along-track error of 2 s windows.
    - ``yaw_rate_dead_zone = 0`` [rad/s]: a dead zone on the realised yaw rate (rates under it
      not turned, larger ones less by it: the small steering corrections of straight driving)
      lowers the heading error of odometry windows, most at 0.01 rad/s (0.036 -> 0.034 rad in
      2 s, 0.099 -> 0.088 in 10 s, 0.208 -> 0.181 in 30 s; one robot worse at 30 s), but the
      filter's maps get worse with it (mean raw map error 0.374 m against 0.330, ATE 0.361
      against 0.374; with the change noise refitted to 0.06 s): kept off.
    - Process noise, as the std of a white velocity noise over 1 s: speed
      ``0.2 |v| + 0.005`` m/s, yaw rate ``0.1 |omega| + 0.5 |v| + 0.005`` rad/s. Driving
      straight the true yaw rate wanders by 0.024 rad/s at 0.065 m/s (0.37 rad/m); turning
      rates are off by up to 13 %. With these, the NEES of odometry increments against ground
      truth is 1.5..2.7 (3 dof, expected 3) for windows from 3 s to 60 s: honest, slightly
      cautious. The floors keep the covariance positive when the robot stands still. (On
      Dataset 6 a well-chosen constant noise, 0.02 m/s and 0.05 rad/s, gives the same figures;
      the speed-dependent form is kept because a robot standing still does not drift.)
    - ``yaw_noise_per_command_change_s = 0.07``: each change of the reported yaw rate adds a
      heading error of std 0.07 s times the change (the turn realised after a change is off by
      a random timing error of the drive's response). Against Vicon, the heading error of
      odometry windows grows with the command changes in them (over 10 s windows the squared
      error correlates 0.36..0.65 with the summed |change| per robot, 0.16..0.33 with the
      amount of turning, -0.2..0.2 with the distance); a least-squares fit of the squared
      error as continuous noise plus this term gives 0.055, 0.064, 0.072 and 0.083 s for
      windows of 2, 5, 10 and 30 s (the errors are correlated, so longer windows ask for
      more); 0.07 s is the 10 s figure. With it the mean
      3-dof NEES of odometry increments is 1.3, 1.3, 1.9, 2.6 for windows of 3, 10, 30, 60 s
      (1.5, 1.6, 2.3, 3.3 without), the robots 1.0..4.2. It lowers the filter's pose NEES on
      every robot (robot 2: 6.1 -> 5.2) and changes the maps little.

    Readings (range and bearing of a barcode; the camera sits at the robot's centre: a fitted
    offset is 1 cm):

    - ``range_noise_floor_m = 0.02``, ``range_noise_per_m = 0.05``: the range error RMS is 0.06 m
      at 1.25 m, 0.12 m at 2.75 m, 0.2 m at 4.25 m (about 4.5 % of range, bigger beyond 5 m).
    - ``bearing_noise_rad = 0.012``: bearing error RMS 0.010..0.014 rad (0.018 under 1.5 m).
    - ``correction_inflation = 5``: successive readings of one landmark share most of their
      error (range error correlation 0.83 after 1 s, 0.44 after 5 s; bearing 0.6 after 1 s,
      0.3 after 30 s: per-robot camera and per-barcode offsets), so they are far from
      independent. A reading belongs to a run of sightings of its landmark that lasts 13 s on
      average (readings-weighted) with a reading every 0.45 s; with that correlation the run
      carries the information of n / 28 independent readings, so a reading of a landmark already
      in the map corrects with its noise std inflated sqrt(28) ~ 5 times. The first reading,
      which initialises the landmark, keeps its own noise. Without this the filter trusts the
      map far too much (NEES 67); 3.5 and 7 give nearly the same figures as 5.
    - ``camera_delay_s = 0``: the images are taken 0.04..0.06 s before their stamps (the
      Vicon time shift that minimises the bearing error of readings under 4 m while turning,
      every robot; `benchmarks/mrclam_odometry.py`), and with 0.05 the filter uses each reading
      at that time. It makes no consistent difference (mean raw map error 0.349 m against 0.330
      on the whole runs, 0.543 / 0.277 against 0.521 / 0.291 on the two halves): kept off.
    - ``gate_chi2 = 13.8155`` (99.9 %, 2 dof): rejects outliers (ranges off by 0.5..1.5 m:
      3 % of the readings at 4.5..5.5 m, 9..22 % beyond); without a gate two robots' maps
      break; the 99 % gate gives the same figures.
    - ``min_range_m = 0``, ``max_range_m = inf``: cutting far readings (5 m or 6 m) loses
      more than it protects; cutting close ones (1.5 m) changes little. Both are kept off.
      Initialising landmarks only from readings under 3..5 m was worse too (long stretches of
      dead reckoning), and so was splitting odometry gaps (up to 1 s) at their middle instead
      of holding the last command through them.

    ``initial_*_std``: the start pose is the ground truth, known to about 1 cm and 0.01 rad.
    ``linearization = FIRST_ESTIMATES`` (`slam.ekf.Linearization`): in every recording the
    map frame's rotation is unobservable after the start, and the textbook EKF gains
    information along it that the data does not hold (see `slam.ekf`); first-estimates
    Jacobians keep the covariance honest there. On Dataset 6 it lowers the mean raw map error
    and NEES (0.377 -> 0.338 m, 3.31 -> 2.57) and raises the mean ATE (0.360 -> 0.379 m).
    The filter figures quoted for the other fields above were measured with the textbook
    linearization unless said otherwise; `benchmarks/mrclam_setting.py` measures each idea with
    the current one. With this setting: mean raw / aligned map error 0.330 / 0.065 m, ATE
    0.374 m, NEES 2.26 (every robot 0.55..5.2). Most of the raw error is the map's rotation
    about the start, which no later reading observes (`benchmarks/mrclam_error_sources.py`):
    robots 4 and 5 are 0.09 and -0.11 rad off at their first landmark reading (9 s and 6.5 s,
    dead reckoning through hard turns: robot 5's two 0.4 rad/s pulses are realised at about
    half; 0.5 and 0.8 std), robot 2 gains 0.46 rad in a 48 s stretch of short turn pulses
    without readings; removing only that rotation leaves 0.17 m mean raw error.
    ``merge_predictions``: one prediction per reading time from pre-integrated odometry (see
    `Preintegration`); False predicts once per odometry sample with `UnicycleModel`
    (the same figures to 3 digits, about 5 times slower).
    ``calibrate_odometry = False``: with True the filter also estimates a speed scale and a
    yaw-rate scale of the conditioned odometry (`slam.calibration`, the library's priors,
    1 +- 0.05 each; ``eval mrclam --calibrate``). It finds what the ground truth says: per robot
    the yaw-rate scale that best fits 10 s windows of Vicon heading is 0.92..0.97 and the
    filter ends at 0.93..0.965 (+- 0.02), speed 0.97..0.99 against 0.96..0.99. But these robots'
    yaw error is not a constant scale (above: the 0.398 rad/s turns are realised at 0.98..1.0,
    medium ones at 0.87..0.95), so the one scale that fits the mean under-turns the large turns,
    which dominate the heading; a fixed 0.94 worsens the maps as the estimated one does (mean
    raw map error 0.446 / 0.437 m against 0.338 m). The states converge slowly, too (half of a
    run to reach 0.95), long after the map's rotation is set. Off, then, until the model has a
    command-dependent yaw-rate realisation; with it the pose NEES of every robot is in 0.65..4.9.
    """

    # --- motion: the odometry is the commanded velocity
    odometry_delay_s: float = 0.05
    control_time_constant_s: float = 0.2
    speed_scale: float = 1.04
    speed_loss_per_yaw_rate: float = 1.0
    yaw_rate_scale: float = 1.0
    yaw_rate_dead_zone: float = 0.0
    # --- process noise: std of a white control noise over 1 s, per |control| plus a floor
    speed_noise_per_speed: float = 0.2
    speed_noise_floor: float = 0.005
    yaw_noise_per_yaw_rate: float = 0.1
    yaw_noise_per_speed: float = 0.5
    yaw_noise_floor: float = 0.005
    yaw_noise_per_command_change_s: float = 0.07
    # --- the camera's range-bearing readings
    range_noise_floor_m: float = 0.02
    range_noise_per_m: float = 0.05
    bearing_noise_rad: float = 0.012
    correction_inflation: float = 5.0
    camera_delay_s: float = 0.0
    gate_chi2: float | None = 13.8155
    min_range_m: float = 0.0
    max_range_m: float = math.inf
    # --- start and mechanics
    initial_position_std_m: float = 0.01
    initial_heading_std_rad: float = 0.01
    merge_predictions: bool = True
    linearization: Linearization = DEFAULT_LINEARIZATION
    calibrate_odometry: bool = False

    @classmethod
    def plain(cls) -> MrclamSetting:
        """The textbook filter: odometry at face value, constant noise, independent readings."""
        return cls(
            odometry_delay_s=0.0,
            control_time_constant_s=0.0,
            speed_scale=1.0,
            speed_loss_per_yaw_rate=0.0,
            yaw_rate_scale=1.0,
            yaw_rate_dead_zone=0.0,
            speed_noise_per_speed=0.0,
            speed_noise_floor=0.02,
            yaw_noise_per_yaw_rate=0.0,
            yaw_noise_per_speed=0.0,
            yaw_noise_floor=0.05,
            yaw_noise_per_command_change_s=0.0,
            range_noise_floor_m=0.15,
            range_noise_per_m=0.0,
            bearing_noise_rad=0.02,
            correction_inflation=1.0,
            camera_delay_s=0.0,
            linearization=Linearization.STANDARD,
        )

    def replace(self, **changes: object) -> MrclamSetting:
        """A copy with some fields changed (unknown names raise TypeError)."""
        values = asdict(self)
        for key in changes:
            if key not in values:
                raise TypeError(f"MrclamSetting has no field {key!r}")
        values.update(changes)
        return MrclamSetting(**values)

    def range_std(self, range_m: FloatArray | float) -> FloatArray | float:
        """Range noise std [m] of a reading at ``range_m``."""
        return self.range_noise_floor_m + self.range_noise_per_m * np.asarray(range_m)


# ---------------------------------------------------------------------------------------------
# Controls


@dataclass(frozen=True)
class Controls:
    """Piecewise-constant controls: ``v[k], omega[k]`` hold on ``[t[k], t[k+1])``."""

    t: FloatArray
    v: FloatArray
    omega: FloatArray
    #: |change| of the reported yaw rate at ``t[k]`` (rad/s), for the command-change noise
    #: (None: no such noise)
    omega_change: FloatArray | None = None


def condition_controls(odometry: Odometry, setting: MrclamSetting) -> Controls:
    """The odometry as the controls the filter uses.

    Each sample holds until the next one. The velocity the robot really drives follows the
    reported (commanded) one through a first-order lag of ``control_time_constant_s`` (applied
    exactly for a held input, then held at its mean over each interval) and a dead time of
    ``odometry_delay_s``; then it is scaled by ``speed_scale`` / ``yaw_rate_scale``, and the speed
    drops while turning: ``v *= max(0, 1 - speed_loss_per_yaw_rate * |omega|)``. The yaw rate
    loses ``yaw_rate_dead_zone`` (down to zero, before the scale). ``omega_change`` holds the
    size of each change of the reported yaw rate (for the command-change noise).
    """
    t = odometry.t.astype(float)
    v = odometry.v.astype(float)
    w = odometry.omega.astype(float)
    change = np.abs(np.diff(w, prepend=0.0))  # the robot starts from rest
    tau = setting.control_time_constant_s
    if tau > 0.0 and t.size > 1:
        dt = np.diff(t)
        v, w = _first_order_lag(v, dt, tau), _first_order_lag(w, dt, tau)
    t_end = t[-1] + (np.median(np.diff(t)) if t.size > 1 else 0.01)
    bounds = np.append(t, t_end) + setting.odometry_delay_s
    turning = np.maximum(0.0, 1.0 - setting.speed_loss_per_yaw_rate * np.abs(w))
    turn = np.sign(w) * np.maximum(0.0, np.abs(w) - setting.yaw_rate_dead_zone)
    return Controls(
        t=bounds,
        v=v * setting.speed_scale * turning,
        omega=turn * setting.yaw_rate_scale,
        omega_change=change,
    )


def _first_order_lag(u: FloatArray, dt: FloatArray, tau: float) -> FloatArray:
    """Mean over each interval of ``y' = (u - y) / tau`` with ``u`` held, starting at rest.

    Returns (n,) values for the n intervals (the last one has the median interval length).
    """
    dts = np.append(dt, np.median(dt))
    a = np.exp(-dts / tau)
    # mean of y over an interval of length h starting at y0 toward u: u + (y0 - u) * m
    x = dts / tau
    # tau / h * (1 - exp(-h / tau)), -> 1 as h -> 0 (repeated time stamps)
    m = np.where(x > 1e-9, -np.expm1(-x) / np.where(x > 1e-9, x, 1.0), 1.0)
    y0 = np.empty_like(u)
    y = 0.0
    # sequential recursion: a plain loop over floats is fast enough (~60k samples, ~20 ms)
    for k in range(u.size):
        y0[k] = y
        y = u[k] + (y - u[k]) * a[k]
    return u + (y0 - u) * m


# ---------------------------------------------------------------------------------------------
# Pre-integration of the unicycle over many held controls


def _unicycle_increments(v: FloatArray, w: FloatArray, dt: FloatArray) -> tuple[FloatArray, ...]:
    """Exact-arc increments (dx, dy, dth) in each step's start frame and their Jacobians.

    Returns ``dx, dy, dth`` (n,) and ``G`` (n, 3, 2) = d(dx, dy, dth) / d(v, omega).
    """
    s = v * dt
    d = w * dt
    h = 0.5 * d
    small = np.abs(h) < 1e-2
    hs = np.where(small, 1.0, h)
    h2 = h * h
    c = np.where(small, 1.0 - h2 / 6.0 + h2 * h2 / 120.0, np.sin(hs) / hs)
    dc_dh = np.where(small, -h / 3.0 + h * h2 / 30.0, (hs * np.cos(hs) - np.sin(hs)) / (hs * hs))
    dc = 0.5 * dc_dh  # dc/dd
    ch, sh = np.cos(h), np.sin(h)
    dx = s * c * ch
    dy = s * c * sh
    # d/ds and d/dd of (dx, dy)
    dxs, dys = c * ch, c * sh
    dxd = s * (dc * ch - 0.5 * c * sh)
    dyd = s * (dc * sh + 0.5 * c * ch)
    G = np.zeros((v.size, 3, 2))
    G[:, 0, 0] = dxs * dt
    G[:, 1, 0] = dys * dt
    G[:, 0, 1] = dxd * dt
    G[:, 1, 1] = dyd * dt
    G[:, 2, 1] = dt
    return dx, dy, d, G


def _shear(p: FloatArray) -> FloatArray:
    """(n, 3, 3) matrices moving a heading perturbation at the origin to lever arms ``p``."""
    S = np.zeros((p.shape[0], 3, 3))
    S[:, 0, 0] = S[:, 1, 1] = S[:, 2, 2] = 1.0
    S[:, 0, 2] = -p[:, 1]
    S[:, 1, 2] = p[:, 0]
    return S


def _command_change_variance(
    controls: Controls, grid: FloatArray, idx: NDArray[np.intp], setting: MrclamSetting
) -> FloatArray:
    """Heading variance [rad^2] added to each grid piece (m - 1,) by the command changes.

    A piece that starts where a control starts gets ``(yaw_noise_per_command_change_s *
    |change of the reported yaw rate|)^2``: the turn realised after a change of command is
    off by the change times a random timing error of the drive's response.
    """
    out = np.zeros(grid.size - 1)
    sigma = setting.yaw_noise_per_command_change_s
    if controls.omega_change is None or sigma == 0.0:
        return out
    valid = (idx >= 0) & (idx < controls.omega_change.size)
    k = np.clip(idx, 0, controls.omega_change.size - 1)
    starts = valid & (grid[:-1] == controls.t[k])
    out[starts] = (sigma * controls.omega_change[k[starts]]) ** 2
    return out


class Preintegration:
    """Dead reckoning of held controls on a time grid, with increments between grid times.

    ``times`` (m,) are the grid (sorted, unique): every control change plus every time at which
    the filter needs a pose. Over ``[times[j], times[j+1])`` the control is the one holding at
    ``times[j]`` (zero before the first control and after the last). The control noise of each
    piece has covariance ``diag(sv^2, sw^2) * (1 s) / dt`` (a white velocity noise of std ``sv``,
    ``sw`` over 1 s), with ``sv = speed_noise_per_speed |v| + speed_noise_floor`` and
    ``sw = yaw_noise_per_yaw_rate |omega| + yaw_noise_per_speed |v| + yaw_noise_floor``; the
    first piece of each control also carries the heading variance of its command change
    (``(yaw_noise_per_command_change_s * |change|)^2``, see `MrclamSetting`).

    `increment(i, j)` gives the SE(2) motion from grid time i to grid time j in the frame of the
    pose at i, and its covariance; `yaw_scale_jacobian(i, j)` the derivative of its (dx, dy) with
    respect to a scale on every yaw rate in between (for the filter's yaw-rate scale state:
    `slam.motion.IncrementModel`); `poses_from(i, j, pose)` the poses on the grid from i to j
    starting at ``pose``.
    """

    def __init__(self, controls: Controls, times: ArrayLike, setting: MrclamSetting) -> None:
        grid = np.unique(np.concatenate([np.asarray(times, dtype=float), controls.t]))
        self.times = grid
        m = grid.size
        dt = np.diff(grid)
        idx = np.searchsorted(controls.t, grid[:-1], side="right") - 1
        inside = (idx >= 0) & (idx < controls.v.size)
        idx_c = np.clip(idx, 0, controls.v.size - 1)
        v = np.where(inside, controls.v[idx_c], 0.0)
        w = np.where(inside, controls.omega[idx_c], 0.0)
        self.v, self.omega, self.dt = v, w, dt
        dx, dy, dth, G = _unicycle_increments(v, w, dt)
        theta = np.concatenate([[0.0], np.cumsum(dth)])
        c0, s0 = np.cos(theta[:-1]), np.sin(theta[:-1])
        X = np.zeros((m, 2))
        X[1:, 0] = np.cumsum(c0 * dx - s0 * dy)
        X[1:, 1] = np.cumsum(s0 * dx + c0 * dy)
        self.theta, self.X = theta, X
        # control noise per piece
        sv = setting.speed_noise_per_speed * np.abs(v) + setting.speed_noise_floor
        sw = (
            setting.yaw_noise_per_yaw_rate * np.abs(w)
            + setting.yaw_noise_per_speed * np.abs(v)
            + setting.yaw_noise_floor
        )
        safe_dt = np.where(dt > 0, dt, 1.0)
        self.U = np.zeros((m - 1, 2, 2))
        self.U[:, 0, 0] = np.where(dt > 0, sv * sv / safe_dt, 0.0)
        self.U[:, 1, 1] = np.where(dt > 0, sw * sw / safe_dt, 0.0)
        self.U[:, 1, 1] += _command_change_variance(controls, grid, idx, setting) / safe_dt**2
        # N_k = S(-X_{k+1}) blkdiag(R(theta_k), 1) G_k; C_j = sum_{k<j} N_k U_k N_k^T
        RG = np.empty_like(G)
        RG[:, 0, :] = c0[:, None] * G[:, 0, :] - s0[:, None] * G[:, 1, :]
        RG[:, 1, :] = s0[:, None] * G[:, 0, :] + c0[:, None] * G[:, 1, :]
        RG[:, 2, :] = G[:, 2, :]
        N = _shear(-X[1:]) @ RG
        Q = N @ self.U @ N.transpose(0, 2, 1)
        self.C = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(Q, axis=0)])
        # the same propagation for a yaw-rate scale k_w: d(omega_k) / d(k_w) = omega_k
        self.D = np.concatenate([np.zeros((1, 3)), np.cumsum(N[:, :, 1] * w[:, None], axis=0)])

    def index(self, t: float) -> int:
        """Grid index of time ``t`` (which must be a grid time)."""
        j = int(np.searchsorted(self.times, t))
        if j >= self.times.size or self.times[j] != t:
            raise ValueError(f"time {t!r} is not on the pre-integration grid")
        return j

    def increment(self, i: int, j: int) -> tuple[FloatArray, FloatArray]:
        """SE(2) increment (dx, dy, dth) from grid i to j in frame i, and its 3x3 covariance."""
        ta = self.theta[i]
        ca, sa = math.cos(ta), math.sin(ta)
        d = self.X[j] - self.X[i]
        u = np.array([ca * d[0] + sa * d[1], -sa * d[0] + ca * d[1], self.theta[j] - ta])
        S = _shear(self.X[j][None, :])[0]
        cov_world = S @ (self.C[j] - self.C[i]) @ S.T
        T = np.array([[ca, sa, 0.0], [-sa, ca, 0.0], [0.0, 0.0, 1.0]])
        U = T @ cov_world @ T.T
        return u, 0.5 * (U + U.T)

    def yaw_scale_jacobian(self, i: int, j: int) -> FloatArray:
        """d(dx, dy) / d(k_w) of `increment` (i, j) at ``k_w = 1`` (2,), in frame i."""
        ta = self.theta[i]
        ca, sa = math.cos(ta), math.sin(ta)
        d = _shear(self.X[j][None, :])[0] @ (self.D[j] - self.D[i])
        return np.array([ca * d[0] + sa * d[1], -sa * d[0] + ca * d[1]])

    def poses_from(self, i: int, j: int, pose: ArrayLike) -> FloatArray:
        """Poses (j - i + 1, 3) at grid times i..j, moving from ``pose`` at grid time i."""
        x, y, th = (float(a) for a in np.asarray(pose, dtype=float))
        out = np.empty((j - i + 1, 3))
        out[:, :2] = to_world((x, y, th - self.theta[i]), self.X[i : j + 1] - self.X[i])
        out[:, 2] = wrap_angle(th + self.theta[i : j + 1] - self.theta[i])
        return out


# ---------------------------------------------------------------------------------------------
# Metrics


def landmark_errors(
    estimated: dict[int, FloatArray], truth: dict[int, tuple[float, float]]
) -> tuple[float, float]:
    """(raw RMSE, RMSE after rigid alignment) of the landmarks in both maps [m].

    The alignment is the best 2D rotation + translation (no scale) of the estimated map onto
    the true one (`slam.align`); with a single landmark both figures are its error.
    """
    ids = sorted(i for i in estimated if i in truth)
    if not ids:
        return math.nan, math.nan
    est = np.array([estimated[i] for i in ids], dtype=float)
    tru = np.array([truth[i] for i in ids], dtype=float)
    raw = float(np.sqrt(np.mean(np.sum((est - tru) ** 2, axis=1))))
    if len(ids) < 2:
        return raw, raw
    return raw, aligned_rmse(est, tru)


def position_ate(times: FloatArray, positions: FloatArray, truth: GroundTruth) -> float:
    """RMSE [m] of ``positions`` (n, 2) against the ground truth interpolated at ``times``."""
    inside = truth.covers(times)
    if not np.any(inside):
        return math.nan
    true = truth.interpolate(times[inside])[:, :2]
    return float(np.sqrt(np.mean(np.sum((positions[inside] - true) ** 2, axis=1))))


def pose_nees(poses: FloatArray, covs: FloatArray, truth_poses: FloatArray) -> FloatArray:
    """NEES e^T P^-1 e per pose (3 dof, heading error wrapped); (n,) values."""
    e = np.asarray(poses, dtype=float) - np.asarray(truth_poses, dtype=float)
    e[:, 2] = wrap_angle(e[:, 2])
    sol = np.linalg.solve(np.asarray(covs, dtype=float), e[:, :, None])[:, :, 0]
    nees: FloatArray = np.einsum("ij,ij->i", e, sol)
    return nees


# ---------------------------------------------------------------------------------------------
# Running a robot


@dataclass
class RobotResult:
    """The score of one robot (keys of `as_dict` as the ``eval --json`` output) and its run."""

    robot: int
    landmark_rmse_m: float
    landmark_rmse_aligned_m: float
    ate_m: float
    nees_mean: float
    readings_used: int
    readings_gated: int
    readings_skipped: int
    seconds: float
    trajectory_t: FloatArray = field(repr=False)
    trajectory: FloatArray = field(repr=False)
    landmarks: dict[int, FloatArray] = field(repr=False)
    nees: FloatArray = field(repr=False)
    refined: RobotResult | None = field(default=None, repr=False)
    #: the filter's odometry calibration at the end, ``{name: {"value", "sigma"}}`` (or None)
    odometry: dict[str, dict[str, float]] | None = None
    landmark_covs: dict[int, FloatArray] = field(default_factory=dict, repr=False)  # 2x2 each

    def as_dict(self) -> dict[str, float | int]:
        """The figures as a plain dict: ``robot`` and `RESULT_KEYS`."""
        out: dict[str, float | int] = {"robot": self.robot}
        for key in RESULT_KEYS:
            out[key] = getattr(self, key)
        return out


def _new_filter(pose: FloatArray, cov: FloatArray, setting: MrclamSetting) -> EkfSlam:
    return EkfSlam(
        pose,
        cov,
        gate_chi2=setting.gate_chi2,
        linearization=setting.linearization,
        calibration=prior(SCALES) if setting.calibrate_odometry else None,
    )


def _use_reading(
    ekf: EkfSlam,
    landmark_id: int,
    range_m: float,
    bearing_rad: float,
    R: FloatArray,
    inflation: float,
) -> bool:
    """Add (first reading) or correct with one reading; False if gated or refused.

    A landmark's first reading initialises it with the reading's own noise ``R``; later
    readings correct with ``R * inflation`` (see `MrclamSetting.correction_inflation`).
    """
    z = np.array([range_m, bearing_rad])
    try:
        if ekf.has_landmark(landmark_id):
            return bool(ekf.correct(landmark_id, z, R * inflation).accepted)
        ekf.add_landmark(landmark_id, z, R)
        return True
    except ValueError as exc:  # a degenerate reading (e.g. zero range): refused, counted
        logger.warning("reading of landmark %d refused: %s", landmark_id, exc)
        return False


def run_robot(
    recording: RobotRecording,
    landmarks: dict[int, tuple[float, float]],
    setting: MrclamSetting | None = None,
    window: tuple[float, float] | None = None,
    slam: bool = True,
    refine: bool = False,
    on_step: Callable[[int, int], None] | None = None,
) -> RobotResult:
    """Run the filter (or, with ``slam=False``, dead reckoning) over one robot's recording.

    ``window`` = (start, end) in seconds after the robot's first odometry sample limits the run
    to part of the recording (the start pose is then the ground truth at the window's start).
    ``refine``: also smooth the filter's run (`slam.evaluate_refine`), scored in ``refined``.
    ``on_step(done, total)`` is called after each reading time (for a progress bar).
    """
    setting = setting or MrclamSetting()
    started = time.perf_counter()
    controls = condition_controls(recording.odometry, setting)
    rd = recording.readings
    t0 = float(recording.odometry.t[0])
    t_start, t_end = t0, float(max(controls.t[-1], rd.t[-1] if len(rd) else t0))
    if window is not None:
        t_start, t_end = t0 + window[0], min(t_end, t0 + window[1])
    taken = rd.t - setting.camera_delay_s  # when each image was taken
    keep = (taken > t_start) & (taken <= t_end)
    r_t, r_id = taken[keep], rd.subject[keep]
    r_range, r_bearing = rd.range_m[keep], rd.bearing_rad[keep]
    in_range = (r_range >= setting.min_range_m) & (r_range <= setting.max_range_m)
    stamps = np.unique(r_t)
    pre = Preintegration(controls, np.concatenate([[t_start, t_end], stamps]), setting)
    i_start, i_end = pre.index(t_start), pre.index(t_end)
    start_pose = recording.groundtruth.interpolate(np.array([t_start]))[0]
    start_cov = np.diag(
        [setting.initial_position_std_m**2] * 2 + [setting.initial_heading_std_rad**2]
    )

    traj_t: list[FloatArray] = []
    traj: list[FloatArray] = []
    post_t: list[float] = []
    post_pose: list[FloatArray] = []
    post_cov: list[FloatArray] = []
    used = gated = 0
    estimated: dict[int, FloatArray] = {}
    odometry: dict[str, dict[str, float]] | None = None
    estimated_covs: dict[int, FloatArray] = {}

    if not slam:
        poses = pre.poses_from(i_start, i_end, start_pose)
        traj_t.append(pre.times[i_start : i_end + 1])
        traj.append(poses)
    else:
        ekf = _new_filter(start_pose, start_cov, setting)
        unicycle = None if setting.merge_predictions else UnicycleModel()
        R_of = _reading_covariance(setting)
        inflation = setting.correction_inflation**2
        i_prev = i_start
        k = 0
        n_read = r_t.size

        def advance(i_next: int) -> None:
            """Predict from grid index i_prev to i_next, recording the poses in between."""
            traj_t.append(pre.times[i_prev:i_next])
            traj.append(pre.poses_from(i_prev, i_next, ekf.pose)[:-1])
            if unicycle is None:
                u, U = pre.increment(i_prev, i_next)
                model = IncrementModel(pre.yaw_scale_jacobian(i_prev, i_next))
                ekf.predict(model, u, U, float(pre.times[i_next] - pre.times[i_prev]))
                return
            for j in range(i_prev, i_next):
                if pre.dt[j] > 0:
                    ekf.predict(unicycle, (pre.v[j], pre.omega[j]), pre.U[j], float(pre.dt[j]))

        for done, stamp in enumerate(stamps, start=1):
            i_next = pre.index(float(stamp))
            if i_next > i_prev:
                advance(i_next)
                i_prev = i_next
            while k < n_read and r_t[k] == stamp:
                if in_range[k] and _use_reading(
                    ekf, int(r_id[k]), r_range[k], r_bearing[k], R_of(r_range[k]), inflation
                ):
                    used += 1
                else:
                    gated += 1
                k += 1
            post_t.append(float(stamp))
            post_pose.append(ekf.pose)
            post_cov.append(ekf.pose_cov)
            if on_step is not None:
                on_step(done, stamps.size)
        if i_end > i_prev:
            advance(i_end)
        traj_t.append(np.array([pre.times[i_end]]))
        traj.append(ekf.pose[None, :])
        for lm_id in ekf.landmark_ids:
            estimated[int(lm_id)], estimated_covs[int(lm_id)] = ekf.landmark(lm_id)
        calibration = ekf.calibration
        odometry = None if calibration is None else calibration.as_dict()

    times = np.concatenate(traj_t)
    poses = np.concatenate(traj)
    ate = position_ate(times, poses[:, :2], recording.groundtruth)
    if post_t:
        pt = np.asarray(post_t)
        inside = recording.groundtruth.covers(pt)
        nees = pose_nees(
            np.asarray(post_pose)[inside],
            np.asarray(post_cov)[inside],
            recording.groundtruth.interpolate(pt[inside]),
        )
    else:
        nees = np.zeros(0)
    raw, aligned = landmark_errors(estimated, landmarks)
    skipped = int(np.count_nonzero((rd.skipped_t > t_start) & (rd.skipped_t <= t_end)))
    refined = None
    if refine and slam and post_t:
        from slam.evaluate_refine import FilterRun, refine_run  # it imports this module

        run = FilterRun(
            robot=recording.robot,
            pre=pre,
            node_index=np.array([i_start] + [pre.index(t) for t in post_t]),
            node_poses=np.concatenate([start_pose[None, :], np.asarray(post_pose)]),
            start_cov=start_cov,
            end_index=i_end,
            reading_t=r_t[in_range],
            reading_subject=r_id[in_range],
            reading_z=np.column_stack([r_range[in_range], r_bearing[in_range]]),
            reading_cov=np.array([R_of(r) for r in r_range[in_range]]).reshape(-1, 2, 2),
            landmarks=estimated,
            readings_skipped=skipped,
        )
        refined = refine_run(run, setting, recording.groundtruth, landmarks)
    return RobotResult(
        robot=recording.robot,
        landmark_rmse_m=raw,
        landmark_rmse_aligned_m=aligned,
        ate_m=ate,
        nees_mean=float(np.mean(nees)) if nees.size else math.nan,
        readings_used=used,
        readings_gated=gated,
        readings_skipped=skipped,
        seconds=time.perf_counter() - started - (refined.seconds if refined else 0.0),
        trajectory_t=times,
        trajectory=poses,
        landmarks=estimated,
        nees=nees,
        refined=refined,
        odometry=odometry,
        landmark_covs=estimated_covs,
    )


def _reading_covariance(setting: MrclamSetting) -> Callable[[float], FloatArray]:
    """Function range -> 2x2 reading covariance of the setting."""
    sb2 = setting.bearing_noise_rad**2

    def cov(range_m: float) -> FloatArray:
        sr = float(setting.range_std(range_m))
        return np.array([[sr * sr, 0.0], [0.0, sb2]])

    return cov


def evaluate_dataset(
    dataset: MrclamDataset,
    robots: Iterable[int] | None = None,
    setting: MrclamSetting | None = None,
    window: tuple[float, float] | None = None,
    slam: bool = True,
    refine: bool = False,
    on_step: Callable[[int, int, int], None] | None = None,
) -> list[RobotResult]:
    """`run_robot` for each robot of ``dataset`` (default all it holds), in robot order;
    ``on_step(robot, done, total)`` after each reading time."""
    chosen = sorted(dataset.robots) if robots is None else list(robots)
    return [
        run_robot(
            dataset.robots[r],
            dataset.landmarks,
            setting,
            window=window,
            slam=slam,
            refine=refine,
            on_step=None if on_step is None else functools.partial(on_step, r),
        )
        for r in chosen
    ]


def mean_result(results: Sequence[RobotResult]) -> dict[str, float]:
    """Mean over robots of each figure in `RESULT_KEYS`."""
    return {key: float(np.mean([getattr(r, key) for r in results])) for key in RESULT_KEYS}


# ---------------------------------------------------------------------------------------------
# TUM trajectories


def write_tum(stream: TextIO, times: ArrayLike, poses: ArrayLike) -> None:
    """Write poses (n, 3) as TUM lines ``timestamp tx ty tz qx qy qz qw`` (z = 0)."""
    t = np.asarray(times, dtype=float)
    p = np.asarray(poses, dtype=float)
    for ti, (x, y, th) in zip(t, p, strict=True):
        qx, qy, qz, qw = yaw_to_xyzw(float(th))
        stream.write(f"{ti:.6f} {x:.6f} {y:.6f} 0.000000 {qx:.9f} {qy:.9f} {qz:.9f} {qw:.9f}\n")


def write_tum_pair(
    directory: str | Path, result: RobotResult, truth: GroundTruth
) -> tuple[Path, Path]:
    """Write ``robotN_estimate.tum`` and ``robotN_groundtruth.tum`` into ``directory``.

    The ground truth is interpolated at the estimate's times inside its span, so both files
    hold the same timestamps (evo associates them exactly).
    """
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    inside = truth.covers(result.trajectory_t)
    times = result.trajectory_t[inside]
    est_path = out / f"robot{result.robot}_estimate.tum"
    gt_path = out / f"robot{result.robot}_groundtruth.tum"
    with est_path.open("w", encoding="ascii") as f:
        write_tum(f, times, result.trajectory[inside])
    with gt_path.open("w", encoding="ascii") as f:
        write_tum(f, times, truth.interpolate(times))
    return est_path, gt_path
