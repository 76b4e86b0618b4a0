"""Fusing one tag's per-frame readings over a control step into one observation.

Per tag, over the step's frames (default 20):

0. with frame stamps, a robust linear trend in time (Theil-Sen: the median of pairwise
   slopes) is taken out of range, bearing and facing, so that a car moving during the step
   does not look like noise; the reading is then the one at the median stamp;
1. the median range and (circular) median bearing;
2. frames whose range or bearing lies more than ``outlier_k`` robust standard deviations
   (1.4826 * MAD, with a floor so that near-identical frames do not reject everything) from the
   median are rejected;
3. the median of the remaining frames is the reading;
4. its covariance is diag(var_r, var_b) with

       var_r = floor_r^2 + (k_px * sigma_px * r^2 / (f * s))^2 + spread_r^2
       var_b = floor_b^2 + (sigma_px / f)^2 + spread_b^2

   where ``sigma_px`` is the corner noise in pixels, ``f`` the focal length, ``s`` the tag side:
   an apparent width ``w = f s / r`` measured to ``sigma_px`` gives ``dr = r^2 sigma_px / (f s)``,
   so the range noise grows with the square of the range. ``spread`` is the robust spread of
   the frames kept (not divided by the frame count: frames of one step share most errors).
   The floors cover calibration and mounting errors that frame averaging cannot remove.

Fewer than ``min_frames`` frames kept: no observation for that tag this step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from common.config import Bool, NonNegativeFloat, PositiveFloat, PositiveInt, config_dataclass
from slam.geometry import wrap_angle

MAD_TO_SIGMA = 1.4826


@config_dataclass
class NoiseModel:
    """Measurement noise of one fused reading (see the module docstring for the formulas); the
    config's ``[sensor.fusion.noise]``, checked by :mod:`common.config`."""

    range_floor_m: NonNegativeFloat = 0.01
    bearing_floor_rad: NonNegativeFloat = math.radians(0.5)
    corner_sigma_px: NonNegativeFloat = 0.5
    range_gain: NonNegativeFloat = 2.0  # k_px: the four corners and the solve, beyond one pixel

    def range_var(self, range_m: float, focal_px: float, size_m: float) -> float:
        pix = self.range_gain * self.corner_sigma_px * range_m**2 / (focal_px * size_m)
        return self.range_floor_m**2 + pix**2

    def bearing_var(self, focal_px: float) -> float:
        return self.bearing_floor_rad**2 + (self.corner_sigma_px / focal_px) ** 2


@config_dataclass
class FusionConfig:
    """How per-frame readings of one tag are combined: the config's ``[sensor.fusion]``,
    checked by :mod:`common.config` (a bad key raises its ConfigError, naming the key)."""

    min_frames: PositiveInt = 3
    outlier_k: PositiveFloat = 3.5
    range_spread_floor_frac: NonNegativeFloat = 0.003  # MAD floor, as a fraction of the range
    bearing_spread_floor_rad: NonNegativeFloat = math.radians(0.05)
    detrend: Bool = True  # take a robust linear trend in time out first (car moving)
    detrend_min_frames: PositiveInt = 5
    noise: NoiseModel = field(default_factory=NoiseModel)


@dataclass(frozen=True)
class FusedReading:
    """One tag's reading for the step, with what went into it."""

    range_m: float
    bearing_rad: float
    facing_rad: float | None
    covariance: NDArray[np.float64]
    n_used: int
    n_rejected: int
    range_spread_m: float
    bearing_spread_rad: float
    inliers: NDArray[np.bool_]
    stamp: float = float("nan")  # the time the reading is for (median stamp), NaN without stamps
    range_rate: float = 0.0  # the trend taken out (m/s, rad/s); 0 without stamps
    bearing_rate: float = 0.0


def circular_median(angles: ArrayLike) -> float:
    """Median of angles, taken about their circular mean so that wrapping at +-pi is harmless."""
    a = np.asarray(angles, dtype=float)
    ref = math.atan2(float(np.sin(a).sum()), float(np.cos(a).sum()))
    d = np.asarray(wrap_angle(a - ref), dtype=float)
    return float(wrap_angle(ref + float(np.median(d))))


def _theil_sen_slope(t: NDArray[np.float64], x: NDArray[np.float64]) -> float:
    """Median of the pairwise slopes (robust to a few outliers)."""
    i, j = np.triu_indices(t.size, 1)
    dt = t[j] - t[i]
    keep = np.abs(dt) > 1e-9
    if not np.any(keep):
        return 0.0
    return float(np.median((x[j] - x[i])[keep] / dt[keep]))


def fuse_readings(
    ranges: ArrayLike,
    bearings: ArrayLike,
    facings: ArrayLike | None,
    focal_px: float,
    size_m: float,
    config: FusionConfig | None = None,
    min_frames: int | None = None,
    stamps: ArrayLike | None = None,
) -> FusedReading | None:
    """Robust average of one tag's per-frame (range, bearing[, facing]); None if too few frames.

    ``min_frames`` overrides ``config.min_frames`` (the sensor lowers it for short steps).
    With ``stamps`` (and ``config.detrend``), a robust linear trend in time (Theil-Sen) is
    taken out first, so that a car moving during the step neither inflates the spread nor
    has its frames rejected; the reading is then the one at the median stamp.
    """
    cfg = config or FusionConfig()
    need = cfg.min_frames if min_frames is None else min_frames
    r = np.asarray(ranges, dtype=float).reshape(-1)
    b = np.asarray(bearings, dtype=float).reshape(-1)
    if r.shape != b.shape:
        raise ValueError(f"ranges {r.shape} and bearings {b.shape} differ in length")
    f = None if facings is None else np.asarray(facings, dtype=float).reshape(-1)
    if f is not None and f.shape != r.shape:
        raise ValueError(f"facings {f.shape} and ranges {r.shape} differ in length")
    t = None if stamps is None else np.asarray(stamps, dtype=float).reshape(-1)
    if t is not None and t.shape != r.shape:
        raise ValueError(f"stamps {t.shape} and ranges {r.shape} differ in length")
    finite = np.isfinite(r) & np.isfinite(b) & (r > 0)
    if t is not None:
        finite &= np.isfinite(t)
    if not np.any(finite) or int(finite.sum()) < need:
        return None

    # bearings (and facings) unwrapped about their circular median: continuous numbers
    b_c = circular_median(b[finite])
    bu = b_c + np.asarray(wrap_angle(b - b_c), dtype=float)
    fu = None
    if f is not None and np.all(np.isfinite(f[finite])):
        f_c = circular_median(f[finite])
        fu = f_c + np.asarray(wrap_angle(f - f_c), dtype=float)

    t_ref = float(np.median(t[finite])) if t is not None else float("nan")
    dt = np.zeros_like(r) if t is None else np.where(finite, t - t_ref, 0.0)
    slope_r = slope_b = slope_f = 0.0
    if (
        t is not None
        and cfg.detrend
        and int(finite.sum()) >= cfg.detrend_min_frames
        and float(np.ptp(t[finite])) > 0
    ):
        slope_r = _theil_sen_slope(t[finite], r[finite])
        slope_b = _theil_sen_slope(t[finite], bu[finite])
        if fu is not None:
            slope_f = _theil_sen_slope(t[finite], fu[finite])
    r0 = r - slope_r * dt
    b0 = bu - slope_b * dt

    r_med = float(np.median(r0[finite]))
    b_med = float(np.median(b0[finite]))
    r_mad = float(np.median(np.abs(r0[finite] - r_med)))
    b_mad = float(np.median(np.abs(b0[finite] - b_med)))
    r_sig = max(MAD_TO_SIGMA * r_mad, cfg.range_spread_floor_frac * r_med)
    b_sig = max(MAD_TO_SIGMA * b_mad, cfg.bearing_spread_floor_rad)
    with np.errstate(invalid="ignore"):
        inl = (
            finite
            & (np.abs(r0 - r_med) <= cfg.outlier_k * r_sig)
            & (np.abs(b0 - b_med) <= cfg.outlier_k * b_sig)
        )
    n = int(inl.sum())
    if n < need:
        return None

    r_out = float(np.median(r0[inl]))
    b_med2 = float(np.median(b0[inl]))
    b_out = float(wrap_angle(b_med2))
    f_out = None
    if fu is not None:
        f_out = float(wrap_angle(float(np.median((fu - slope_f * dt)[inl]))))
    r_spread = MAD_TO_SIGMA * float(np.median(np.abs(r0[inl] - r_out))) if n > 1 else 0.0
    b_spread = MAD_TO_SIGMA * float(np.median(np.abs(b0[inl] - b_med2))) if n > 1 else 0.0
    noise = cfg.noise
    var_r = noise.range_var(r_out, focal_px, size_m) + r_spread**2
    var_b = noise.bearing_var(focal_px) + b_spread**2
    return FusedReading(
        range_m=r_out,
        bearing_rad=b_out,
        facing_rad=f_out,
        covariance=np.diag([var_r, var_b]),
        n_used=n,
        n_rejected=int(finite.sum()) - n,
        range_spread_m=r_spread,
        bearing_spread_rad=b_spread,
        inliers=inl,
        stamp=t_ref,
        range_rate=slope_r,
        bearing_rate=slope_b,
    )
