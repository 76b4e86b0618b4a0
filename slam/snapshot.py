"""The map value the server and navigation read each step: pose, landmarks, their covariances."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam.calibration import OdometryCalibration
from slam.ellipse import Ellipse, covariance_ellipse

FloatArray = NDArray[np.float64]


def _frozen(a: ArrayLike, shape: tuple[int, ...], name: str) -> FloatArray:
    arr = np.array(a, dtype=float)  # always a private copy
    if arr.size == 0 and len(shape) > 1 and shape[0] == 0:
        arr = arr.reshape(shape)
    if arr.shape != shape:
        raise ValueError(f"MapSnapshot.{name} must have shape {shape}, got {arr.shape}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class MapSnapshot:
    """An immutable copy of the estimate at one time.

    ``pose`` (3,) = (x, y, theta) in ``map``; ``pose_cov`` (3, 3); ``landmark_ids`` in the order
    the landmarks were added; ``landmark_means`` (N, 2) and ``landmark_covs`` (N, 2, 2) in the same
    order (marginal covariances); ``odometry`` the estimate of the filter's odometry
    calibration states (None when it has none). Arrays are read-only copies.
    """

    stamp: float
    pose: FloatArray
    pose_cov: FloatArray
    landmark_ids: tuple[int, ...]
    landmark_means: FloatArray
    landmark_covs: FloatArray
    odometry: OdometryCalibration | None = None

    def __post_init__(self) -> None:
        n = len(self.landmark_ids)
        object.__setattr__(self, "stamp", float(self.stamp))
        object.__setattr__(self, "landmark_ids", tuple(int(i) for i in self.landmark_ids))
        object.__setattr__(self, "pose", _frozen(self.pose, (3,), "pose"))
        object.__setattr__(self, "pose_cov", _frozen(self.pose_cov, (3, 3), "pose_cov"))
        object.__setattr__(
            self, "landmark_means", _frozen(self.landmark_means, (n, 2), "landmark_means")
        )
        object.__setattr__(
            self, "landmark_covs", _frozen(self.landmark_covs, (n, 2, 2), "landmark_covs")
        )

    @property
    def n_landmarks(self) -> int:
        """Number of landmarks in the map."""
        return len(self.landmark_ids)

    def index_of(self, landmark_id: int) -> int:
        """Row of ``landmark_id`` in ``landmark_means``; KeyError if it is not in the map."""
        try:
            return self.landmark_ids.index(int(landmark_id))
        except ValueError:
            raise KeyError(f"landmark {landmark_id} is not in the map") from None

    def landmark(self, landmark_id: int) -> tuple[FloatArray, FloatArray]:
        """``(xy (2,), cov (2, 2))`` of one landmark."""
        i = self.index_of(landmark_id)
        return self.landmark_means[i], self.landmark_covs[i]

    def landmark_ellipse(
        self, landmark_id: int, confidence: float = 0.95, n_points: int = 64
    ) -> Ellipse:
        """The covariance ellipse of one landmark at ``confidence``."""
        xy, cov = self.landmark(landmark_id)
        return covariance_ellipse(xy, cov, confidence, n_points)

    def pose_ellipse(self, confidence: float = 0.95, n_points: int = 64) -> Ellipse:
        """The covariance ellipse of the robot's position (x, y) at ``confidence``."""
        return covariance_ellipse(self.pose[:2], self.pose_cov[:2, :2], confidence, n_points)
