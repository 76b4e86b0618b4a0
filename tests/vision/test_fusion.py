"""Fusing a tag's per-frame readings: median, MAD outlier rejection, covariance growth, the
frame threshold, and bearings that wrap at +-pi."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vision.fusion import FusionConfig, NoiseModel, circular_median, fuse_readings

F = 600.0
S = 0.10


def test_planted_outlier_is_rejected() -> None:
    rng = np.random.default_rng(0)
    r = 1.0 + rng.normal(0, 0.002, 20)
    b = 0.2 + rng.normal(0, 0.0005, 20)
    r[7] = 1.3  # a misread frame
    b[12] = 0.5
    fused = fuse_readings(r, b, None, F, S)
    assert fused is not None
    assert fused.n_used == 18 and fused.n_rejected == 2
    assert not fused.inliers[7] and not fused.inliers[12]
    assert abs(fused.range_m - 1.0) < 0.003 and abs(fused.bearing_rad - 0.2) < 0.001


def test_covariance_grows_with_range_and_spread() -> None:
    rng = np.random.default_rng(1)
    noise = rng.normal(0, 1, 20)
    near = fuse_readings(0.5 + 0.001 * noise, 0.1 + 0.0001 * noise, None, F, S)
    far = fuse_readings(2.0 + 0.001 * noise, 0.1 + 0.0001 * noise, None, F, S)
    spread = fuse_readings(2.0 + 0.02 * noise, 0.1 + 0.01 * noise, None, F, S)
    assert near is not None and far is not None and spread is not None
    assert far.covariance[0, 0] > near.covariance[0, 0]
    assert spread.covariance[0, 0] > far.covariance[0, 0]
    assert spread.covariance[1, 1] > far.covariance[1, 1]
    # the noise model's range term goes with r^2 (apparent width f s / r measured to sigma_px)
    nm = NoiseModel(range_floor_m=0.0)
    assert nm.range_var(2.0, F, S) == pytest.approx(16 * nm.range_var(1.0, F, S))


def test_too_few_frames_give_nothing() -> None:
    cfg = FusionConfig(min_frames=5)
    assert fuse_readings([1.0] * 4, [0.0] * 4, None, F, S, cfg) is None
    assert fuse_readings([1.0] * 5, [0.0] * 5, None, F, S, cfg) is not None
    # NaN or non-positive readings do not count
    assert fuse_readings([1.0] * 4 + [np.nan, -1.0], [0.0] * 6, None, F, S, cfg) is None
    # outliers do not count either: 4 good + 2 wild frames stay below 5
    assert fuse_readings([1.0] * 4 + [5.0, 9.0], [0.0] * 6, None, F, S, cfg) is None


def test_bearing_wrapping_at_pi() -> None:
    b = np.array([math.pi - 0.001, -math.pi + 0.001, math.pi - 0.002, -math.pi + 0.002, math.pi])
    fused = fuse_readings([1.0] * 5, b, b, F, S)
    assert fused is not None
    assert abs(abs(fused.bearing_rad) - math.pi) < 0.003
    assert fused.n_rejected == 0
    assert abs(abs(circular_median(b)) - math.pi) < 0.003


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="differ"):
        fuse_readings([1.0, 1.0], [0.0], None, F, S)
    with pytest.raises(ValueError, match="min_frames"):
        FusionConfig(min_frames=0)
    with pytest.raises(ValueError, match="corner_sigma_px"):
        NoiseModel(corner_sigma_px=float("nan"))


def test_a_moving_car_is_detrended_not_rejected() -> None:
    """Range falling 0.1 m and bearing turning 10 deg over the step: the trend is taken out,
    the reading is the one at the median stamp, the spread stays that of the noise."""
    rng = np.random.default_rng(4)
    t = np.arange(20) * 0.025
    r = 1.2 - 0.2 * t + rng.normal(0, 0.002, 20)
    b = 0.3 + math.radians(20.0) * t + rng.normal(0, 0.0005, 20)
    r[5] = 1.6  # one misread frame
    fused = fuse_readings(r, b, b, F, S, stamps=t)
    assert fused is not None
    t_mid = float(np.median(t))
    assert fused.stamp == pytest.approx(t_mid)
    assert fused.range_m == pytest.approx(1.2 - 0.2 * t_mid, abs=0.003)
    assert fused.bearing_rad == pytest.approx(0.3 + math.radians(20.0) * t_mid, abs=0.001)
    assert fused.range_rate == pytest.approx(-0.2, abs=0.03)
    assert fused.n_rejected == 1 and not fused.inliers[5]
    assert fused.bearing_spread_rad < math.radians(0.1)
    flat = fuse_readings(r, b, None, F, S, FusionConfig(detrend=False), stamps=t)
    assert flat is not None
    assert flat.bearing_spread_rad > 5 * fused.bearing_spread_rad  # the motion seen as spread
    assert flat.covariance[1, 1] > fused.covariance[1, 1]
