"""Landmark EKF-SLAM in Joan Solà's formulation: one Gaussian over the robot pose and the map.

The state is ``(x, y, theta, l1x, l1y, l2x, l2y, ...)``; landmarks are points known by ID
(data association is given: the QR payload). Cost per operation, N landmarks:

- ``predict``: O(N) - only the robot's rows and columns of P change;
- ``correct`` / ``update`` of one reading: O(N^2) - the gain is formed from the robot and the
  landmark columns, then P gets one rank-2 update; no full-size Jacobian is ever built. The
  rank-2 terms of successive corrections are kept pending (``P = P0 - W W^T``, W at most
  ``PENDING_COLUMNS`` wide; the gain of the next correction reads P's columns through them)
  and applied together in one symmetric rank-k product when P is read or W is full - the
  same numbers as applying each at once, at a fraction of the memory traffic;
- ``correct_many`` / ``update_many`` of K readings: one stacked innovation and one rank-2K
  update (``update_many`` falls back to K sequential corrections on small maps, where that is
  faster);
- ``add_landmark``: O(N) - the state lives in preallocated buffers that grow geometrically.

P is kept exactly symmetric (every update is applied as ``P -= W W^T``, which numpy forms
bit-symmetric, and cross blocks are written as transposes of each other) and guarded against
losing positive semi-definiteness (a non-positive variance in the touched blocks gets diagonal
loading, counted in ``stats.repaired``). Joseph form is not used: it is O(N^3).

Linearization (``EkfSlam(..., linearization=...)``, `Linearization`). The map frame's global
translation and rotation are unobservable from odometry and relative readings; the textbook
EKF (``STANDARD``, Sola's equations: bit-for-bit the `slam.dense` numbers, checked to 1e-9 in
tests/slam/test_ekf.py) evaluates each Jacobian at the latest estimate, so its linearized
system gains information along the rotation it does not have (Julier & Uhlmann 2001): after a
long blind stretch its heading variance falls to 1/20 of what the batch solution of the same
data allows (tests/slam/test_unobservable_rotation.py) and the error ends many sigma out.
The default is ``FIRST_ESTIMATES`` (FEJ, Huang, Mourikis & Roumeliotis 2008): the motion
Jacobian takes the displacement from the previous pose *prediction* (so it maps the rotation
null space onto itself), and every observation Jacobian is taken at this step's pose
prediction and the landmark's first estimate (stored beside the mean: O(N) memory, no change
to the O(N^2) cost). ``OBSERVABILITY_CONSTRAINED`` (OC-EKF, Huang et al. 2010; Hesch et al.
2014) keeps the current-estimate Jacobians and projects out their part along the same null
space (a 5x3 solve per reading). Why FEJ: measured, both keep the heading variance at the
batch's (ratio >= 0.999 vs 0.05 for STANDARD) with Monte-Carlo NEES inside its bounds on that
run; on MRCLAM Dataset 6 they give nearly the same figures (mean landmark RMSE 0.338 vs 0.342
m, NEES 2.57 vs 2.63; STANDARD 0.377 m, 3.31), and FEJ is the cheaper of the two. An invariant
EKF (Barrau & Bonnabel 2015) avoids the problem by construction but changes what the
covariance means (errors in a moving frame): every reader of ``pose_cov``/landmark ellipses,
map files and the pending low-rank update would have to change with it. FEJ's known weakness
is a poor first estimate (a landmark first seen from a badly predicted pose keeps Jacobians
from that point); the consistency tests above include that case.

Odometry calibration (``EkfSlam(..., calibration=prior)``, `slam.calibration`). The state can
carry constant parameters of the odometry after the pose - the speed scale and the yaw-rate
scale, for the car's bicycle model also the steering offset - with a Gaussian prior; the motion
model is stepped with their estimate and its Jacobian with respect to them (``F_c``, so the
robot block of F is ``[[F_x, F_c], [0, I]]``), and the readings, which do not depend on them,
correct them through their correlation with the pose. Cost unchanged: O(N) per prediction,
O(N^2) per reading. ``mean``, ``cov``, ``landmark_slot`` and snapshots keep the layout pose then
landmarks (the calibration rows left out: the marginal); ``calibration`` is the parameters'
estimate and ``full_mean``/``full_cov`` the whole internal state (pose, calibration,
landmarks). The calibration states are invariant under the map frame's translation and
rotation, so the unobservable directions and the consistent linearizations above are unchanged.
Without calibration the filter is the textbook one of before, number for number.

Public API, driven step by step::

    from slam.ekf import EkfSlam
    from slam.motion import BicycleModel

    ekf = EkfSlam(pose=(0, 0, 0), pose_cov=np.diag([1e-4, 1e-4, 1e-4]))  # gate_chi2=13.8155
    ekf.predict(BicycleModel(0.14), u=(v, gamma), U=np.diag([sv**2, sg**2]), dt=0.5)
    c = ekf.update(landmark_id, z=(range, bearing), R=R, sensor_offset=(0.1, 0.0))
    # update() adds an unseen landmark from the inverse model, else corrects; a correction
    # answers Correction(accepted, mahalanobis2, innovation). Or explicitly:
    ekf.add_landmark(7, z, R); ekf.correct(7, z, R)           # correct: KeyError if unknown
    ekf.update_many(ids, zs (K,2), Rs (K,2,2), offsets (K,2))  # all readings of one step
    ekf.correct_many(ids, zs, Rs, offsets)                      # known ones, one stacked update
    ekf.pose, ekf.pose_cov, ekf.mean, ekf.cov                   # copies
    ekf.landmark_ids, ekf.landmark_slot(7), ekf.landmark(7)     # order added; slot of x; (xy, cov)
    ekf.stats                                                   # predictions, accepted, gated, ...
    snap = ekf.snapshot(stamp)                                  # an immutable MapSnapshot

Non-finite or malformed input (control, covariance, reading, dt) raises ``ValueError`` and
leaves the state unchanged (counted in ``stats.refused``). Ellipses for display:
``snap.landmark_ellipse(7, 0.95)``, ``snap.pose_ellipse()`` (see :mod:`slam.ellipse`).

An EkfSlam is not thread-safe: drive it from one task and hand snapshots to readers.
"""

from __future__ import annotations

import enum
import logging
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import solve_triangular

from common.errors import PicarSlamError
from slam.calibration import OdometryCalibration, OdometryParameter
from slam.geometry import wrap_angle
from slam.motion import CalibratedModel, MotionModel
from slam.observe import inverse_observe, observe, observe_many
from slam.snapshot import MapSnapshot

FloatArray = NDArray[np.float64]
log = logging.getLogger(__name__)

#: Default innovation gate: the 99.9 % quantile of chi-square with 2 degrees of freedom.
DEFAULT_GATE_CHI2 = 13.815510557964274

#: A variance in a touched block below this (after an update) is repaired by diagonal loading.
VARIANCE_FLOOR = 1e-12


class Linearization(enum.Enum):
    """Where the filter evaluates its Jacobians (see the module docstring)."""

    #: At the current estimate: Sola's textbook EKF (bit-for-bit the `slam.dense` numbers).
    STANDARD = "standard"
    #: First estimates (Huang, Mourikis & Roumeliotis 2008): motion Jacobians from the predicted
    #: poses, observation Jacobians at the pose prediction and the landmark's first estimate.
    FIRST_ESTIMATES = "first-estimates"
    #: Observability-constrained (Huang et al. 2010; Hesch et al. 2014): motion Jacobians as
    #: with first estimates, observation Jacobians at the current estimate with their component
    #: along the unobservable directions projected out (the least change that keeps them).
    OBSERVABILITY_CONSTRAINED = "observability-constrained"


#: The filter's default: consistent along the unobservable directions.
DEFAULT_LINEARIZATION = Linearization.FIRST_ESTIMATES

#: Sequential corrections keep their rank-2 terms pending (``P = P0 - W W^T``) up to this many
#: columns, then apply them to P in one symmetric rank-k product.
PENDING_COLUMNS = 128


class UnknownLandmarkError(PicarSlamError, KeyError):
    """A correction named a landmark ID that is not in the map (add it first)."""

    def __str__(self) -> str:  # KeyError would print the repr of the message
        return str(self.args[0]) if self.args else "unknown landmark"


class DuplicateLandmarkError(PicarSlamError, ValueError):
    """``add_landmark`` was called for an ID that is already in the map."""


@dataclass(frozen=True)
class Correction:
    """The answer to one correction.

    ``accepted`` is False when the reading was gated (its squared Mahalanobis distance
    ``mahalanobis2`` exceeded the gate); ``innovation`` is ``z - h(x)`` with the bearing wrapped.
    """

    accepted: bool
    mahalanobis2: float
    innovation: FloatArray
    landmark_id: int = -1


@dataclass
class EkfStats:
    """Counters of what the filter did (a copy is handed out)."""

    predictions: int = 0
    accepted: int = 0
    gated: int = 0
    added: int = 0
    refused: int = 0
    repaired: int = 0

    def as_dict(self) -> dict[str, int]:
        """The counters as a plain dict."""
        return asdict(self)


def _finite_vector(a: ArrayLike, n: int, what: str) -> FloatArray:
    try:
        arr = np.asarray(a, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} must be {n} numbers: {exc}") from None
    if arr.shape != (n,):
        raise ValueError(f"{what} must have {n} values, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{what} is not finite: {arr.tolist()}; refused, state unchanged")
    return arr


def _covariance(a: ArrayLike, n: int, what: str, allow_singular: bool = True) -> FloatArray:
    try:
        arr = np.asarray(a, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} must be a {n}x{n} matrix: {exc}") from None
    if arr.shape != (n, n):
        raise ValueError(f"{what} must be {n}x{n}, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{what} is not finite; refused, state unchanged")
    if n == 2:  # the common case (a reading or a control): closed form, no LAPACK call
        a, b, c, d = (float(v) for v in arr.reshape(-1))
        if abs(b - c) > 1e-9 * max(abs(b), abs(c)) + 1e-15:
            raise ValueError(f"{what} must be symmetric")
        b = 0.5 * (b + c)
        det = a * d - b * b
        tol = 1e-12 * max(1.0, abs(a), abs(d))
        if allow_singular:
            ok = a >= -tol and d >= -tol and det >= -tol * max(1.0, abs(a) + abs(d))
        else:
            ok = a > 0.0 and det > 0.0
        if not ok:
            kind = "positive semi-definite" if allow_singular else "positive definite"
            raise ValueError(f"{what} must be {kind}, got {arr.tolist()}")
        return np.array([[a, b], [b, d]])
    if not np.allclose(arr, arr.T, rtol=1e-9, atol=1e-15):
        raise ValueError(f"{what} must be symmetric")
    arr = 0.5 * (arr + arr.T)
    w = np.linalg.eigvalsh(arr)
    tol = 1e-12 * max(1.0, float(np.abs(w).max()))
    if w.min() < -tol or (not allow_singular and w.min() <= 0.0):
        kind = "positive semi-definite" if allow_singular else "positive definite"
        raise ValueError(f"{what} must be {kind}, eigenvalues {w.tolist()}")
    out: FloatArray = arr
    return out


class EkfSlam:
    """EKF-SLAM over pose (x, y, theta) and 2D point landmarks identified by integer IDs.

    ``gate_chi2`` is the bound on a reading's squared Mahalanobis distance (None: no gating);
    ``initial_capacity`` the number of landmarks the buffers hold before they first grow;
    ``calibration`` the prior of odometry calibration states estimated with the pose (see
    "Odometry calibration" in the module docstring; None: none, the textbook filter).
    """

    def __init__(
        self,
        pose: ArrayLike,
        pose_cov: ArrayLike,
        gate_chi2: float | None = DEFAULT_GATE_CHI2,
        initial_capacity: int = 16,
        linearization: Linearization = DEFAULT_LINEARIZATION,
        calibration: OdometryCalibration | None = None,
    ) -> None:
        p = _finite_vector(pose, 3, "initial pose")
        C = _covariance(pose_cov, 3, "initial pose covariance")
        if gate_chi2 is not None and not (math.isfinite(gate_chi2) and gate_chi2 > 0):
            raise ValueError(f"gate_chi2 must be a positive number or None, got {gate_chi2!r}")
        if initial_capacity < 0:
            raise ValueError("initial_capacity must be >= 0")
        self.gate_chi2 = None if gate_chi2 is None else float(gate_chi2)
        self.linearization = Linearization(linearization)
        self._cal: tuple[OdometryParameter, ...] = (
            () if calibration is None else calibration.parameters
        )
        rb = self._rb = 3 + len(self._cal)  # the robot block: pose, then calibration states
        size = rb + 2 * max(int(initial_capacity), 1)
        self._x = np.zeros(size)
        self._xl = np.zeros(size)  # first estimates: pose prediction of this step, landmarks
        self._P = np.zeros((size, size))
        self._Wp = np.zeros((size, PENDING_COLUMNS))  # pending low-rank terms of P
        self._r = 0
        self._n = rb
        self._x[:3] = p
        self._x[2] = wrap_angle(p[2])
        self._xl[:3] = self._x[:3]
        self._P[:3, :3] = C
        if calibration is not None:
            self._x[3:rb] = calibration.mean
            self._P[3:rb, 3:rb] = calibration.cov
        self._ids: list[int] = []
        self._slots: dict[int, int] = {}
        self._stats = EkfStats()

    # ------------------------------------------------------------------ construction helpers
    @classmethod
    def from_landmarks(
        cls,
        pose: ArrayLike,
        pose_cov: ArrayLike,
        landmark_ids: Sequence[int],
        landmark_means: ArrayLike,
        landmark_covs: ArrayLike,
        gate_chi2: float | None = DEFAULT_GATE_CHI2,
        covariance: ArrayLike | None = None,
        linearization: Linearization = DEFAULT_LINEARIZATION,
        calibration: OdometryCalibration | None = None,
    ) -> EkfSlam:
        """A filter that starts with a known map (e.g. a saved one).

        Without ``covariance`` the landmarks are independent of each other and of the pose
        (block-diagonal P); with it (full (n, n), state order pose then landmarks, as
        :attr:`cov`) P is restored exactly, except that its pose block is replaced by
        ``pose_cov`` and pose cross terms are dropped when ``pose``/``pose_cov`` are a new
        start. ``calibration``: the prior of the calibration states, independent of the map.
        """
        ids = [int(i) for i in landmark_ids]
        means = np.asarray(landmark_means, dtype=float).reshape(-1, 2)
        covs = np.asarray(landmark_covs, dtype=float).reshape(-1, 2, 2)
        if len(set(ids)) != len(ids):
            raise ValueError("landmark IDs must be unique")
        if means.shape[0] != len(ids) or covs.shape[0] != len(ids):
            raise ValueError("landmark_ids, landmark_means and landmark_covs differ in length")
        if not (np.all(np.isfinite(means)) and np.all(np.isfinite(covs))):
            raise ValueError("landmark means and covariances must be finite")
        ekf = cls(
            pose,
            pose_cov,
            gate_chi2=gate_chi2,
            initial_capacity=max(len(ids), 16),
            linearization=linearization,
            calibration=calibration,
        )
        rb = ekf._rb
        n = rb + 2 * len(ids)
        ekf._reserve(n)
        ekf._x[rb:n] = means.reshape(-1)
        ekf._xl[rb:n] = means.reshape(-1)  # a loaded map's means are its first estimates
        if covariance is not None:
            full = _covariance(covariance, 3 + 2 * len(ids), "map covariance")
            ekf._P[rb:n, rb:n] = full[3:, 3:]
        else:
            for i in range(len(ids)):
                s = rb + 2 * i
                ekf._P[s : s + 2, s : s + 2] = _covariance(covs[i], 2, f"landmark {ids[i]} cov")
        ekf._n = n
        ekf._ids = ids
        ekf._slots = {lid: rb + 2 * i for i, lid in enumerate(ids)}
        return ekf

    def copy(self) -> EkfSlam:
        """An independent deep copy (same capacity, same counters)."""
        self._flush()
        other = object.__new__(EkfSlam)
        other.gate_chi2 = self.gate_chi2
        other.linearization = self.linearization
        other._cal = self._cal
        other._rb = self._rb
        other._x = self._x.copy()
        other._xl = self._xl.copy()
        other._P = self._P.copy()
        other._Wp = np.zeros_like(self._Wp)
        other._r = 0
        other._n = self._n
        other._ids = list(self._ids)
        other._slots = dict(self._slots)
        other._stats = EkfStats(**self._stats.as_dict())
        return other

    # ------------------------------------------------------------------ reading the estimate
    @property
    def dim(self) -> int:
        """Size of :attr:`mean`, pose and landmarks (3 + 2 N)."""
        return 3 + 2 * len(self._ids)

    @property
    def capacity(self) -> int:
        """Number of landmarks the buffers hold before the next growth."""
        return (self._x.shape[0] - self._rb) // 2

    @property
    def calibration_parameters(self) -> tuple[OdometryParameter, ...]:
        """The calibration states the filter estimates (empty: none)."""
        return self._cal

    @property
    def calibration(self) -> OdometryCalibration | None:
        """The estimate of the calibration states (mean, marginal covariance), or None."""
        if not self._cal:
            return None
        self._flush()
        rb = self._rb
        return OdometryCalibration(self._cal, self._x[3:rb], self._P[3:rb, 3:rb])

    @property
    def n_landmarks(self) -> int:
        """Number of landmarks in the map."""
        return len(self._ids)

    @property
    def pose(self) -> FloatArray:
        """Robot pose (x, y, theta), a copy."""
        return self._x[:3].copy()

    @property
    def pose_cov(self) -> FloatArray:
        """3x3 covariance of the pose, a copy."""
        self._flush()
        return self._P[:3, :3].copy()

    @property
    def mean(self) -> FloatArray:
        """Pose and landmarks ``(x, y, theta, l1x, l1y, ...)`` (3 + 2N,), a copy; without the
        calibration states (see :attr:`full_mean`)."""
        if not self._cal:
            return self._x[: self._n].copy()
        return np.concatenate((self._x[:3], self._x[self._rb : self._n]))

    @property
    def cov(self) -> FloatArray:
        """The covariance of :attr:`mean` (3 + 2N, 3 + 2N), a copy (the marginal of pose and
        map when the filter calibrates: the calibration rows are left out)."""
        self._flush()
        if not self._cal:
            return self._P[: self._n, : self._n].copy()
        idx = np.r_[0:3, self._rb : self._n]
        out: FloatArray = self._P[np.ix_(idx, idx)]
        return out

    @property
    def full_mean(self) -> FloatArray:
        """The whole state: pose, calibration states, landmarks (n,), a copy."""
        return self._x[: self._n].copy()

    @property
    def full_cov(self) -> FloatArray:
        """The covariance of :attr:`full_mean` (n, n), a copy."""
        self._flush()
        return self._P[: self._n, : self._n].copy()

    @property
    def landmark_ids(self) -> list[int]:
        """Landmark IDs in the order they were added (= order of their slots)."""
        return list(self._ids)

    @property
    def stats(self) -> EkfStats:
        """A copy of the counters."""
        return EkfStats(**self._stats.as_dict())

    def has_landmark(self, landmark_id: int) -> bool:
        """Whether ``landmark_id`` is in the map."""
        return int(landmark_id) in self._slots

    def landmark_slot(self, landmark_id: int) -> int:
        """Index of the landmark's x in ``mean`` (its y follows); UnknownLandmarkError if absent."""
        return self._slot(landmark_id) - len(self._cal)

    def _slot(self, landmark_id: int) -> int:
        """Index of the landmark's x in the internal state (after the calibration states)."""
        try:
            return self._slots[int(landmark_id)]
        except KeyError:
            raise UnknownLandmarkError(f"landmark {landmark_id} is not in the map") from None

    def landmark(self, landmark_id: int) -> tuple[FloatArray, FloatArray]:
        """``(xy (2,), cov (2, 2))`` of one landmark (copies)."""
        s = self._slot(landmark_id)
        self._flush()
        return self._x[s : s + 2].copy(), self._P[s : s + 2, s : s + 2].copy()

    def landmark_means(self) -> FloatArray:
        """All landmark positions (N, 2) in the order added."""
        return self._x[self._rb : self._n].reshape(-1, 2).copy()

    def landmark_covs(self) -> FloatArray:
        """All marginal landmark covariances (N, 2, 2) in the order added."""
        self._flush()
        i = self._rb + 2 * np.arange(len(self._ids))
        P = self._P
        out = np.empty((len(i), 2, 2))
        out[:, 0, 0] = P[i, i]
        out[:, 0, 1] = P[i, i + 1]
        out[:, 1, 0] = P[i + 1, i]
        out[:, 1, 1] = P[i + 1, i + 1]
        return out

    def snapshot(self, stamp: float = 0.0) -> MapSnapshot:
        """An immutable copy of pose, landmarks and their covariances."""
        self._flush()
        return MapSnapshot(
            stamp=stamp,
            pose=self._x[:3],
            pose_cov=self._P[:3, :3],
            landmark_ids=tuple(self._ids),
            landmark_means=self._x[self._rb : self._n].reshape(-1, 2),
            landmark_covs=self.landmark_covs(),
            odometry=self.calibration,
        )

    def is_psd(self, tol: float = 1e-9) -> bool:
        """Full check that P is symmetric positive semi-definite (O(N^3): for tests)."""
        self._flush()
        P = self._P[: self._n, : self._n]
        if not np.array_equal(P, P.T) and not np.allclose(P, P.T, rtol=0, atol=tol):
            return False
        w = np.linalg.eigvalsh(P)
        return bool(w.min() >= -tol * max(1.0, float(w.max())))

    # ------------------------------------------------------------------ prediction
    def predict(
        self,
        model: MotionModel,
        u: ArrayLike,
        U: ArrayLike,
        dt: float,
        pose_noise: ArrayLike | None = None,
    ) -> None:
        """Move the robot with ``model`` under control ``u`` (covariance ``U``) over ``dt``.

        ``pose_noise`` (optional 3x3) is extra process noise added directly to the pose.
        O(N): only the robot's rows and columns of P change. A calibrating filter steps the
        model with its calibration estimate (``model.step_calibrated``), so the model must have
        the filter's calibration parameters. ValueError on bad input, with the state unchanged.
        """
        try:
            k = int(model.control_dim)
            uu = _finite_vector(u, k, f"{model.name} control")
            UU = _covariance(U, k, f"{model.name} control covariance")
            try:
                dtf = float(dt)
            except (TypeError, ValueError):
                raise ValueError(f"dt must be a number of seconds, got {dt!r}") from None
            if not (math.isfinite(dtf) and dtf >= 0.0):
                raise ValueError(f"dt must be a finite number >= 0, got {dt!r}")
            Q = None if pose_noise is None else _covariance(pose_noise, 3, "pose_noise")
            new, F_x, F_u, F_c = self._step(model, uu, dtf)
            if not (np.isfinite(new).all() and np.isfinite(F_x).all()):
                raise ValueError("motion model produced a non-finite pose; refused")
        except ValueError:
            self._stats.refused += 1
            raise
        if self.linearization is not Linearization.STANDARD:
            # every model moves the pose rigidly in its own frame, so dp'/dtheta is the
            # displacement turned by 90 deg; FEJ takes it from the last pose *prediction*
            # (Huang et al. 2008, eq. 20): Phi maps the rotation null space onto itself.
            F_x = F_x.copy()
            F_x[0, 2] -= self._x[1] - self._xl[1]
            F_x[1, 2] += self._x[0] - self._xl[0]
        self._xl[:3] = new
        n, rb = self._n, self._rb
        P = self._P
        F = F_x
        if F_c is not None:  # the robot block (pose, calibration): [[F_x, F_c], [0, I]]
            F = np.eye(rb)
            F[:3, :3] = F_x
            F[:3, 3:] = F_c
        # P = P0 - W W^T with pending W: F P F^T = F P0 F^T - (F W)(F W)^T on the robot rows,
        # so the same F is applied to P0 and to the robot rows of W.
        Prr = F @ P[:rb, :rb] @ F.T
        Prr[:3, :3] += F_u @ UU @ F_u.T
        if Q is not None:
            Prr[:3, :3] += Q
        P[:rb, :rb] = 0.5 * (Prr + Prr.T)
        if n > rb:
            Prm = F @ P[:rb, rb:n]
            P[:rb, rb:n] = Prm
            P[rb:n, :rb] = Prm.T
        if self._r:
            self._Wp[:rb, : self._r] = F @ self._Wp[:rb, : self._r]
        self._x[:3] = new
        self._stats.predictions += 1

    def _step(
        self, model: MotionModel, u: FloatArray, dt: float
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray | None]:
        """``model``'s step from the current pose: ``(new, F_x, F_u, F_c)``, F_c None when the
        filter does not calibrate; ValueError if the model lacks the filter's calibration."""
        if not self._cal:
            new, F_x, F_u = model.step(self._x[:3], u, dt)
            return new, F_x, F_u, None
        if not isinstance(model, CalibratedModel) or tuple(model.calibration) != self._cal:
            have = (
                [p.value for p in model.calibration] if isinstance(model, CalibratedModel) else []
            )
            raise ValueError(
                f"the filter calibrates {[p.value for p in self._cal]}, the {model.name} model "
                f"{have or 'nothing'}: build the filter with that model's calibration prior "
                "(slam.calibration.prior(model.calibration))"
            )
        return model.step_calibrated(self._x[:3], u, dt, self._x[3 : self._rb])

    # ------------------------------------------------------------------ landmarks
    def _reserve(self, n_needed: int) -> None:
        size = self._x.shape[0]
        if n_needed <= size:
            return
        rb = self._rb
        new_size = rb + 2 * max(2 * ((size - rb) // 2), (n_needed - rb + 1) // 2)
        n = self._n
        x = np.zeros(new_size)
        x[:n] = self._x[:n]
        xl = np.zeros(new_size)
        xl[:n] = self._xl[:n]
        self._xl = xl
        self._flush()
        P = np.zeros((new_size, new_size))
        P[:n, :n] = self._P[:n, :n]
        self._x, self._P = x, P
        self._Wp = np.zeros((new_size, PENDING_COLUMNS))
        log.debug("state buffers grown to %d landmarks", (new_size - 3) // 2)

    def _check_reading(
        self, z: ArrayLike, R: ArrayLike, sensor_offset: ArrayLike
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        try:
            zz = _finite_vector(z, 2, "reading (range, bearing)")
            if not zz[0] > 0.0:
                raise ValueError(f"range must be > 0, got {zz[0]!r}")
            RR = _covariance(R, 2, "reading covariance R", allow_singular=False)
            off = _finite_vector(sensor_offset, 2, "sensor_offset")
        except ValueError:
            self._stats.refused += 1
            raise
        zz[1] = wrap_angle(zz[1])
        return zz, RR, off

    def add_landmark(
        self,
        landmark_id: int,
        z: ArrayLike,
        R: ArrayLike,
        sensor_offset: ArrayLike = (0.0, 0.0),
    ) -> None:
        """Initialise a new landmark from its first reading with the inverse model (O(N))."""
        lid = int(landmark_id)
        if lid in self._slots:
            raise DuplicateLandmarkError(f"landmark {lid} is already in the map")
        zz, RR, off = self._check_reading(z, R, sensor_offset)
        n = self._n
        lm, G_p, G_z = inverse_observe(self._x[:3], zz, off)
        # the landmark's anchor: G_p carries the pose's rotation generator (about its anchor,
        # the pose prediction) to the rotation generator about this point
        anchor = lm + self._xl[:2] - self._x[:2]
        if self.linearization is Linearization.FIRST_ESTIMATES:
            # Jacobians at the pose prediction; the landmark's first estimate is the point
            # they were taken at
            anchor, G_p, G_z = inverse_observe(self._xl[:3], zz, off)
        self._flush()
        self._reserve(n + 2)
        P = self._P
        Plx = G_p @ P[:3, :n]  # (2, n)
        Pll = G_p @ P[:3, :3] @ G_p.T + G_z @ RR @ G_z.T
        P[n : n + 2, :n] = Plx
        P[:n, n : n + 2] = Plx.T
        P[n : n + 2, n : n + 2] = 0.5 * (Pll + Pll.T)
        self._x[n : n + 2] = lm
        self._xl[n : n + 2] = anchor
        self._n = n + 2
        self._ids.append(lid)
        self._slots[lid] = n
        self._stats.added += 1

    # ------------------------------------------------------------------ corrections
    def correct(
        self,
        landmark_id: int,
        z: ArrayLike,
        R: ArrayLike,
        sensor_offset: ArrayLike = (0.0, 0.0),
    ) -> Correction:
        """Correct with one reading of a known landmark (O(N^2), one rank-2 update of P).

        Returns the :class:`Correction`; a gated reading changes nothing but is counted.
        UnknownLandmarkError if the ID is not in the map.
        """
        s = self._slot(landmark_id)
        zz, RR, off = self._check_reading(z, R, sensor_offset)
        n = self._n
        x = self._x
        P = self._P[:n, :n]
        try:
            z_hat, H_r, H_l = observe(x[:3], x[s : s + 2], off)
            if self.linearization is Linearization.FIRST_ESTIMATES:
                _, H_r, H_l = observe(self._xl[:3], self._xl[s : s + 2], off)
            elif self.linearization is Linearization.OBSERVABILITY_CONSTRAINED:
                H_r, H_l = self._constrained(H_r[None], H_l[None], np.array([s]), off)
                H_r, H_l = H_r[0], H_l[0]
        except ValueError:
            self._stats.refused += 1
            raise
        y = zz - z_hat
        y[1] = wrap_angle(y[1])
        r = self._r
        PHt = P[:, :3] @ H_r.T
        PHt += P[:, s : s + 2] @ H_l.T  # (n, 2) = P H^T, P = P0 - W W^T with W pending:
        if r:
            Wp = self._Wp[:n, :r]
            PHt -= Wp @ (Wp[:3].T @ H_r.T + Wp[s : s + 2].T @ H_l.T)
        S = H_r @ PHt[:3] + H_l @ PHt[s : s + 2] + RR
        # 2x2 Cholesky in closed form: S = L L^T
        a = S[0, 0]
        b = 0.5 * (S[0, 1] + S[1, 0])
        if not a > 0.0 or not S[1, 1] - b * b / a > 0.0:
            self._stats.refused += 1
            raise ValueError("innovation covariance is not positive definite; refused")
        l11 = math.sqrt(a)
        l21 = b / l11
        l22 = math.sqrt(S[1, 1] - l21 * l21)
        nu0 = y[0] / l11
        nu1 = (y[1] - l21 * nu0) / l22
        d2 = float(nu0 * nu0 + nu1 * nu1)
        lid = int(landmark_id)
        if self.gate_chi2 is not None and d2 > self.gate_chi2:
            self._stats.gated += 1
            log.debug("landmark %d reading gated: mahalanobis2 %.2f", lid, d2)
            return Correction(False, d2, y, lid)
        # W = PHt L^-T, so that K = W L^-1, K y = W nu and K S K^T = W W^T
        W = np.empty((n, 2))
        W[:, 0] = PHt[:, 0] / l11
        W[:, 1] = (PHt[:, 1] - l21 * W[:, 0]) / l22
        x[:n] += W @ np.array([nu0, nu1])
        x[2] = wrap_angle(x[2])
        # P -= W W^T, kept pending and applied with others in one rank-k product
        if r + 2 > self._Wp.shape[1]:
            self._flush()
            r = 0
        self._Wp[:n, r : r + 2] = W
        self._r = r + 2
        self._guard_pending((*self._robot_rows, s, s + 1))
        self._stats.accepted += 1
        return Correction(True, d2, y, lid)

    def update(
        self,
        landmark_id: int,
        z: ArrayLike,
        R: ArrayLike,
        sensor_offset: ArrayLike = (0.0, 0.0),
    ) -> Correction:
        """Add the landmark if it is new (answering accepted, distance 0), else correct."""
        if int(landmark_id) not in self._slots:
            self.add_landmark(landmark_id, z, R, sensor_offset)
            return Correction(True, 0.0, np.zeros(2), int(landmark_id))
        return self.correct(landmark_id, z, R, sensor_offset)

    def _check_batch(
        self, k: int, zs: ArrayLike, Rs: ArrayLike, sensor_offsets: ArrayLike
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        try:
            try:
                Z = np.array(zs, dtype=float).reshape(k, 2)
                RR = np.array(Rs, dtype=float).reshape(k, 2, 2)
                off = np.array(np.broadcast_to(np.asarray(sensor_offsets, dtype=float), (k, 2)))
            except (TypeError, ValueError) as exc:
                raise ValueError(
                    f"readings must be (K, 2), covariances (K, 2, 2), offsets (K, 2) or (2,)"
                    f" for K = {k}: {exc}"
                ) from None
            finite = np.isfinite(Z).all() and np.isfinite(RR).all() and np.isfinite(off).all()
            if not finite:
                raise ValueError("a reading, covariance or offset is not finite; refused")
            if not np.all(Z[:, 0] > 0):
                raise ValueError("ranges must be > 0")
            det = RR[:, 0, 0] * RR[:, 1, 1] - RR[:, 0, 1] * RR[:, 1, 0]
            if not (np.all(RR[:, 0, 0] > 0) and np.all(det > 0)):
                raise ValueError("every reading covariance R must be positive definite")
            asym = np.abs(RR[:, 0, 1] - RR[:, 1, 0])
            if np.any(asym > 1e-9 * np.abs(RR[:, 0, 1]) + 1e-15):
                raise ValueError("every reading covariance R must be symmetric")
        except ValueError:
            self._stats.refused += 1
            raise
        Z[:, 1] = wrap_angle(Z[:, 1])
        return Z, RR, off

    def correct_many(
        self,
        landmark_ids: Sequence[int],
        zs: ArrayLike,
        Rs: ArrayLike,
        sensor_offsets: ArrayLike = (0.0, 0.0),
    ) -> list[Correction]:
        """Correct with K readings of known landmarks at once (stacked innovation, one gain).

        Each reading is gated on its own (individual Mahalanobis distance against
        ``gate_chi2``); the accepted ones then update the state together with one rank-2A
        update of P. All inputs are checked first: any bad one raises and changes nothing.
        """
        ids = [int(i) for i in landmark_ids]
        k = len(ids)
        if k == 0:
            return []
        slots = np.array([self._slot(i) for i in ids])
        Z, RR, off = self._check_batch(k, zs, Rs, sensor_offsets)
        self._flush()
        n = self._n
        x = self._x
        P = self._P[:n, :n]
        pair = slots[:, None] + np.array([0, 1])
        try:
            z_hat, H_r, H_l = observe_many(x[:3], x[pair], off)
            H_r, H_l = self._constrained(H_r, H_l, slots, off)
        except ValueError:
            self._stats.refused += 1
            raise
        y = Z - z_hat
        y[:, 1] = wrap_angle(y[:, 1])
        cols = (slots[:, None] + np.array([0, 1])).reshape(-1)  # (2K,)
        # PHt (n, 2K): robot part by one product, landmark part block by block
        PHt = P[:, :3] @ H_r.reshape(2 * k, 3).T
        PL = P[:, cols].reshape(n, k, 1, 2)
        PHt += (PL * H_l[None, :, :, :]).sum(axis=-1).reshape(n, 2 * k)
        # S = H P H^T + R
        HPHt = H_r.reshape(2 * k, 3) @ PHt[:3]
        rows = PHt[cols].reshape(k, 2, 2 * k)
        HPHt += np.einsum("kij,kjm->kim", H_l, rows).reshape(2 * k, 2 * k)
        S = 0.5 * (HPHt + HPHt.T)
        idx = np.arange(k)
        S4 = S.reshape(k, 2, k, 2)
        S4[idx, :, idx, :] += RR
        # individual gating on the 2x2 diagonal blocks
        Sd = S4[idx, :, idx, :]  # (K, 2, 2), symmetric
        a, b, d = Sd[:, 0, 0], Sd[:, 0, 1], Sd[:, 1, 1]
        d2 = (d * y[:, 0] ** 2 - 2.0 * b * y[:, 0] * y[:, 1] + a * y[:, 1] ** 2) / (a * d - b * b)
        ok = np.ones(k, dtype=bool) if self.gate_chi2 is None else d2 <= self.gate_chi2
        out = [Correction(bool(ok[i]), float(d2[i]), y[i].copy(), ids[i]) for i in range(k)]
        n_ok = int(ok.sum())
        self._stats.gated += k - n_ok
        if n_ok == 0:
            return out
        sel = np.repeat(ok, 2)
        if n_ok < k:
            S = S[np.ix_(sel, sel)]
            PHt = PHt[:, sel]
        ya = y[ok].reshape(-1)
        try:
            L = np.linalg.cholesky(S)
        except np.linalg.LinAlgError:
            self._stats.refused += 1
            raise ValueError("stacked innovation covariance is not positive definite") from None
        rhs = np.empty((ya.size, n + 1))
        rhs[:, :n] = PHt.T
        rhs[:, n] = ya
        sol = solve_triangular(L, rhs, lower=True, check_finite=False)
        W = sol[:, :n].T  # (n, 2A) = P H^T L^-T
        nu = sol[:, n]  # L^-1 y
        x[:n] += W @ nu
        x[2] = wrap_angle(x[2])
        P -= W @ W.T  # numpy forms W W^T with syrk: bit-symmetric, so P stays symmetric
        self._guard((*self._robot_rows, *cols[sel].tolist()))
        self._stats.accepted += n_ok
        return out

    def update_many(
        self,
        landmark_ids: Sequence[int],
        zs: ArrayLike,
        Rs: ArrayLike,
        sensor_offsets: ArrayLike = (0.0, 0.0),
        batched: bool | None = None,
    ) -> list[Correction]:
        """All readings of one step: known landmarks are corrected, then new ones are added
        from their first reading. Returns one Correction per reading, in input order (a new
        landmark's first reading: accepted, distance 0).

        ``batched=True`` corrects the known landmarks together (:meth:`correct_many`, one
        stacked update), ``False`` one after the other (:meth:`correct`); ``None`` picks the
        faster: batched from 3 readings on a map of 20 or more landmarks. Every input is
        checked before the state changes.
        """
        ids = [int(i) for i in landmark_ids]
        k = len(ids)
        Z, RR, off = self._check_batch(k, zs, Rs, sensor_offsets)
        known = [i for i in range(k) if ids[i] in self._slots]
        if known:  # a degenerate reading must fail before anything changes
            slots = np.array([self._slots[ids[i]] for i in known])
            try:
                observe_many(self._x[:3], self._x[slots[:, None] + np.array([0, 1])], off[known])
            except ValueError:
                self._stats.refused += 1
                raise
        seen: set[int] = set()
        new = []
        for i in range(k):
            if ids[i] not in self._slots and ids[i] not in seen:
                seen.add(ids[i])
                new.append(i)
        if batched is None:
            batched = len(known) >= 3 and self._n >= 43
        result: list[Correction | None] = [None] * k
        if known and batched:
            res = self.correct_many([ids[i] for i in known], Z[known], RR[known], off[known])
            for i, c in zip(known, res, strict=True):
                result[i] = c
        elif known:
            for i in known:
                result[i] = self.correct(ids[i], Z[i], RR[i], off[i])
        for i in new:
            self.add_landmark(ids[i], Z[i], RR[i], off[i])
            result[i] = Correction(True, 0.0, np.zeros(2), ids[i])
        # a second reading of a landmark first seen in this step corrects it
        for i in range(k):
            if result[i] is None:
                result[i] = self.correct(ids[i], Z[i], RR[i], off[i])
        return [c for c in result if c is not None]

    def _constrained(
        self,
        H_r: FloatArray,
        H_l: FloatArray,
        slots: NDArray[np.int_],
        off: ArrayLike = (0.0, 0.0),
    ) -> tuple[FloatArray, FloatArray]:
        """The observation Jacobians (K, 2, 3) and (K, 2, 2) of the linearization mode.

        STANDARD: as given (at the current estimate). FIRST_ESTIMATES: at the pose prediction
        and the landmarks' first estimates. OBSERVABILITY_CONSTRAINED: as given, minus their
        part along the unobservable directions N (translation x, y and the rotation about the
        anchors): ``H* = H - H N (N^T N)^-1 N^T`` on the 5 columns (pose, landmark).
        """
        mode = self.linearization
        if mode is Linearization.STANDARD:
            return H_r, H_l
        xl = self._xl
        lm = xl[slots[:, None] + np.array([0, 1])]
        if mode is Linearization.FIRST_ESTIMATES:
            _, H_r, H_l = observe_many(xl[:3], lm, off)
            return H_r, H_l
        k = slots.size
        N = np.zeros((k, 5, 3))
        N[:, [0, 3], 0] = 1.0
        N[:, [1, 4], 1] = 1.0
        N[:, 0, 2], N[:, 1, 2], N[:, 2, 2] = -xl[1], xl[0], 1.0
        N[:, 3, 2], N[:, 4, 2] = -lm[:, 1], lm[:, 0]
        H = np.concatenate([H_r, H_l], axis=2)  # (K, 2, 5)
        HN = H @ N
        H = H - HN @ np.linalg.solve(N.transpose(0, 2, 1) @ N, N.transpose(0, 2, 1))
        return np.ascontiguousarray(H[:, :, :3]), np.ascontiguousarray(H[:, :, 3:])

    # ------------------------------------------------------------------ pending updates, guard
    @property
    def _robot_rows(self) -> tuple[int, ...]:
        """Indices of the robot block (pose and calibration states), touched by every update."""
        return tuple(range(self._rb))

    def _flush(self) -> None:
        """Apply the pending rank-2 terms of sequential corrections: ``P -= W W^T``."""
        r = self._r
        if r:
            n = self._n
            Wp = self._Wp[:n, :r]
            self._P[:n, :n] -= Wp @ Wp.T  # numpy forms W W^T with syrk: bit-symmetric
            self._r = 0

    def _guard_pending(self, touched: tuple[int, ...]) -> None:
        """The guard of :meth:`_guard` on ``P0 - W W^T`` without applying W (cheap)."""
        r = self._r
        P = self._P
        idx = np.asarray(touched)
        Wt = self._Wp[idx, :r]
        d = P[idx, idx] - np.einsum("ij,ij->i", Wt, Wt)
        Wr = self._Wp[:3, :r]
        C = P[:3, :3] - Wr @ Wr.T
        a, b, c = C[0, 0], C[0, 1], C[0, 2]
        e, f, g = C[1, 1], C[1, 2], C[2, 2]
        m2 = a * e - b * b
        m3 = a * (e * g - f * f) - b * (b * g - f * c) + c * (b * f - e * c)
        if np.all(d >= VARIANCE_FLOOR) and a > 0.0 and m2 > 0.0 and m3 > 0.0:
            return
        self._flush()
        self._guard(touched)

    def _guard(self, touched: tuple[int, ...]) -> None:
        """Diagonal loading where an update left a touched variance non-positive."""
        P = self._P
        idx = np.asarray(touched)
        d = P[idx, idx]
        bad = d < VARIANCE_FLOOR
        if np.any(bad):
            fix = idx[bad]
            P[fix, fix] += VARIANCE_FLOOR - d[bad]
            self._stats.repaired += 1
            log.warning("covariance lost positivity at %s: diagonal loading applied", fix)
        # Sylvester's criterion on the pose block; eigenvalues only when it fails
        a, b, c = P[0, 0], P[0, 1], P[0, 2]
        d, e, f = P[1, 1], P[1, 2], P[2, 2]
        m2 = a * d - b * b
        m3 = a * (d * f - e * e) - b * (b * f - e * c) + c * (b * e - d * c)
        if a > 0.0 and m2 > 0.0 and m3 > 0.0:
            return
        w = np.linalg.eigvalsh(P[:3, :3])
        if w[0] < 0.0:
            P[:3, :3] += (VARIANCE_FLOOR - w[0]) * np.eye(3)
            self._stats.repaired += 1
            log.warning("pose covariance lost positivity: diagonal loading applied")
