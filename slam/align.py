"""Rigid 2D alignment of point sets (Kabsch / Umeyama without scale), for map evaluation."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam.geometry import rot2

FloatArray = NDArray[np.float64]


def rigid_align_2d(source: ArrayLike, target: ArrayLike) -> tuple[FloatArray, FloatArray, float]:
    """The rotation ``R`` (2x2) and translation ``t`` (2,) minimising
    ``sum |R @ source_i + t - target_i|^2``, and the angle of ``R``.

    ``source`` and ``target`` are (N, 2) with N >= 2 corresponding points.
    """
    a = np.asarray(source, dtype=float).reshape(-1, 2)
    b = np.asarray(target, dtype=float).reshape(-1, 2)
    if a.shape != b.shape or a.shape[0] < 2:
        raise ValueError("need two (N, 2) arrays of corresponding points with N >= 2")
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    H = (a - ca).T @ (b - cb)
    angle = math.atan2(H[0, 1] - H[1, 0], H[0, 0] + H[1, 1])
    R = rot2(angle)
    return R, cb - R @ ca, angle


def aligned_rmse(estimate: ArrayLike, truth: ArrayLike) -> float:
    """RMS distance between ``estimate`` and ``truth`` (N, 2) after the best rigid alignment."""
    est = np.asarray(estimate, dtype=float).reshape(-1, 2)
    tru = np.asarray(truth, dtype=float).reshape(-1, 2)
    R, t, _ = rigid_align_2d(est, tru)
    d = est @ R.T + t - tru
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))
