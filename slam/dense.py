"""A textbook dense EKF-SLAM, for tests and benchmarks only.

It builds the full-size Jacobians (F: n x n, H: 2 x n), multiplies full matrices and copies P
when a landmark is added, exactly as a first implementation from the equations would. It uses
the same motion and observation models as :class:`slam.ekf.EkfSlam`, so both give the same
numbers (up to rounding) on the same inputs; it is O(N^3) per correction and step. With a
``calibration`` prior the state is (pose, calibration states, landmarks), as the whole internal
state of an EkfSlam with the same prior (``full_mean``, ``full_cov``), and the prediction's F
has the model's calibration Jacobian.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam.calibration import OdometryCalibration
from slam.geometry import wrap_angle
from slam.motion import CalibratedModel, MotionModel
from slam.observe import inverse_observe, observe

FloatArray = NDArray[np.float64]


class DenseEkfSlam:
    """Dense reference filter: ``x`` (n,), ``P`` (n, n), ``slots`` {id: index of x}."""

    def __init__(
        self, pose: ArrayLike, pose_cov: ArrayLike, calibration: OdometryCalibration | None = None
    ) -> None:
        self.x = np.array(pose, dtype=float)
        self.P = np.array(pose_cov, dtype=float)
        self.k = 0  # number of calibration states, after the pose
        if calibration is not None:
            self.k = len(calibration.parameters)
            self.x = np.concatenate([self.x, calibration.mean])
            P = np.zeros((3 + self.k, 3 + self.k))
            P[:3, :3] = self.P
            P[3:, 3:] = calibration.cov
            self.P = P
        self.slots: dict[int, int] = {}

    def predict(self, model: MotionModel, u: ArrayLike, U: ArrayLike, dt: float) -> None:
        """x = f(x, u), P = F P F^T + G U G^T with full-size F and G."""
        n = self.x.size
        F = np.eye(n)
        if self.k:
            assert isinstance(model, CalibratedModel)
            new, F_x, F_u, F_c = model.step_calibrated(self.x[:3], u, dt, self.x[3 : 3 + self.k])
            F[:3, 3 : 3 + self.k] = F_c
        else:
            new, F_x, F_u = model.step(self.x[:3], u, dt)
        F[:3, :3] = F_x
        G = np.zeros((n, F_u.shape[1]))
        G[:3] = F_u
        self.x[:3] = new
        self.P = F @ self.P @ F.T + G @ np.asarray(U, dtype=float) @ G.T

    def add_landmark(
        self, landmark_id: int, z: ArrayLike, R: ArrayLike, sensor_offset: ArrayLike = (0.0, 0.0)
    ) -> None:
        """Augment the state: x = [x; g(x, z)], P = J P J^T + K R K^T (full Jacobians)."""
        n = self.x.size
        lm, G_p, G_z = inverse_observe(self.x[:3], z, sensor_offset)
        J = np.zeros((n + 2, n))
        J[:n, :n] = np.eye(n)
        J[n:, :3] = G_p
        Kz = np.zeros((n + 2, 2))
        Kz[n:] = G_z
        self.x = np.concatenate([self.x, lm])
        self.P = J @ self.P @ J.T + Kz @ np.asarray(R, dtype=float) @ Kz.T
        self.slots[int(landmark_id)] = n

    def _jacobian(self, landmark_id: int, sensor_offset: ArrayLike) -> tuple[FloatArray, ...]:
        s = self.slots[int(landmark_id)]
        z_hat, H_r, H_l = observe(self.x[:3], self.x[s : s + 2], sensor_offset)
        H = np.zeros((2, self.x.size))
        H[:, :3] = H_r
        H[:, s : s + 2] = H_l
        return z_hat, H

    def correct(
        self, landmark_id: int, z: ArrayLike, R: ArrayLike, sensor_offset: ArrayLike = (0.0, 0.0)
    ) -> float:
        """Textbook update with a full 2 x n H; returns the squared Mahalanobis distance."""
        zs, Rs, offsets = (np.asarray(a, dtype=float)[None] for a in (z, R, sensor_offset))
        return self.correct_many([landmark_id], zs, Rs, offsets)[0]

    def correct_many(
        self,
        landmark_ids: Sequence[int],
        zs: ArrayLike,
        Rs: ArrayLike,
        sensor_offsets: ArrayLike = (0.0, 0.0),
    ) -> list[float]:
        """Stacked update: H (2K x n), S = H P H^T + R, K = P H^T S^-1, P = (I - K H) P."""
        k = len(landmark_ids)
        zs = np.asarray(zs, dtype=float).reshape(k, 2)
        Rs = np.asarray(Rs, dtype=float).reshape(k, 2, 2)
        offs = np.broadcast_to(np.asarray(sensor_offsets, dtype=float), (k, 2))
        n = self.x.size
        H = np.zeros((2 * k, n))
        y = np.zeros(2 * k)
        R = np.zeros((2 * k, 2 * k))
        d2 = []
        for i, lid in enumerate(landmark_ids):
            z_hat, Hi = self._jacobian(lid, offs[i])
            H[2 * i : 2 * i + 2] = Hi
            yi = zs[i] - z_hat
            yi[1] = wrap_angle(yi[1])
            y[2 * i : 2 * i + 2] = yi
            R[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] = Rs[i]
            Si = Hi @ self.P @ Hi.T + Rs[i]
            d2.append(float(yi @ np.linalg.solve(Si, yi)))
        S = H @ self.P @ H.T + R
        K = self.P @ H.T @ np.linalg.inv(S)
        self.x = self.x + K @ y
        self.x[2] = wrap_angle(self.x[2])
        self.P = (np.eye(n) - K @ H) @ self.P
        return d2
