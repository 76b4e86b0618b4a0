"""Motion models of the robot pose ``(x, y, theta)`` with analytic Jacobians.

Every model has the same small interface (:class:`MotionModel`): ``step(pose, u, dt)`` returns
the new pose (theta wrapped to (-pi, pi]) and the Jacobians with respect to the pose (3x3) and to
the control (3xk). Process noise is given as a covariance on the control and mapped through the
control Jacobian by the estimator.

- :class:`BicycleModel`: the car. ``u = (v, gamma)``, speed of the rear-axle centre [m/s] and
  front steering angle [rad]; yaw rate ``v tan(gamma) / L``; exact arc integration.
- :class:`UnicycleModel`: ``u = (v, omega)`` [m/s, rad/s]; exact arc integration.
- :class:`OdometryModel`: the increment model of Solà's course, ``u = (dx, dalpha)``:
  ``x' = x + dx cos(a)``, ``y' = y + dx sin(a)``, ``a' = a + dalpha`` (``dt`` is ignored).
- :class:`IncrementModel`: ``u = (dx, dy, dtheta)``, an SE(2) increment in the robot frame
  (pre-integrated odometry), ``pose' = pose (+) u`` (``dt`` is ignored).

Odometry calibration (`slam.calibration`): every model also has ``calibration``, the parameters
it can be calibrated with, and ``step_calibrated(pose, u, dt, c)`` with their values ``c``, which
also returns the Jacobian with respect to ``c`` (3xk). With the neutral values (scales 1, offset
0) it gives the same pose as ``step``. The speed scale multiplies the distance, the yaw-rate scale
the turn; the bicycle's steering offset is added to the steering angle.

The arc of length ``s`` turning by ``d`` is integrated in the chord form
``x' = x + s * sinc(d/2) * cos(theta + d/2)`` (same for y with sin), which equals the textbook
``(sin(theta + d) - sin(theta)) * s / d`` but has no division by zero on a straight line; near
``d = 0`` ``sinc`` and its derivative come from their Taylor series, so the Jacobians stay exact.
"""

from __future__ import annotations

import math
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam.calibration import BICYCLE, SCALES, OdometryParameter
from slam.geometry import compose, wrap_angle

FloatArray = NDArray[np.float64]

# Below this |h| (h = half the turn angle) sinc(h) = sin(h)/h and its derivative are taken from
# their Taylor series; the truncation error there is below 1e-21.
_SERIES_LIMIT = 1e-2


@runtime_checkable
class MotionModel(Protocol):
    """A motion model: ``name``, ``control_dim`` and ``step``."""

    name: str
    control_dim: int

    def step(
        self, pose: ArrayLike, u: ArrayLike, dt: float
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Return ``(new_pose (3,), F_x (3,3), F_u (3,k))``."""
        ...


#: ``(new_pose (3,), F_x (3, 3), F_u (3, k), F_c (3, m))`` of a calibrated step.
CalibratedStep = tuple[FloatArray, FloatArray, FloatArray, FloatArray]


@runtime_checkable
class CalibratedModel(MotionModel, Protocol):
    """A motion model that can also be stepped with calibration parameters."""

    calibration: tuple[OdometryParameter, ...]

    def step_calibrated(
        self, pose: ArrayLike, u: ArrayLike, dt: float, c: ArrayLike
    ) -> CalibratedStep:
        """Return ``(new_pose, F_x, F_u, F_c)``; ``c`` holds the values of ``calibration``."""
        ...


def sinc_half(d: float) -> tuple[float, float]:
    """``c(d) = sin(d/2) / (d/2)`` and ``dc/dd``, smooth through ``d = 0``."""
    h = 0.5 * d
    if abs(h) < _SERIES_LIMIT:
        h2 = h * h
        c = 1.0 - h2 / 6.0 + h2 * h2 / 120.0 - h2 * h2 * h2 / 5040.0
        dc_dh = -h / 3.0 + h * h2 / 30.0 - h * h2 * h2 / 840.0
    else:
        sh, ch = math.sin(h), math.cos(h)
        c = sh / h
        dc_dh = (h * ch - sh) / (h * h)
    return c, 0.5 * dc_dh


def arc_move(pose: ArrayLike, s: float, d: float) -> FloatArray:
    """``pose`` moved along a circular arc of length ``s`` [m] turning by ``d`` [rad] (theta
    wrapped), without Jacobians: for simulations that only need the pose."""
    x, y, th = (float(a) for a in np.asarray(pose, dtype=float))
    sc = s * sinc_half(d)[0]
    phi = th + 0.5 * d
    return np.array([x + sc * math.cos(phi), y + sc * math.sin(phi), wrap_angle(th + d)])


def arc_step(pose: ArrayLike, s: float, d: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Move ``pose`` along a circular arc of length ``s`` [m] turning by ``d`` [rad].

    Returns the new pose (theta wrapped, as :func:`arc_move`), its Jacobian with respect to the
    pose (3x3) and with respect to ``(s, d)`` (3x2). A straight line (``d = 0``) is the smooth
    limit.
    """
    new = arc_move(pose, s, d)
    th = float(np.asarray(pose, dtype=float)[2])
    c, dc = sinc_half(d)
    phi = th + 0.5 * d
    cp, sp = math.cos(phi), math.sin(phi)
    sc = s * c
    F_x = np.array([[1.0, 0.0, -sc * sp], [0.0, 1.0, sc * cp], [0.0, 0.0, 1.0]])
    # d/ds and d/dd of (x', y', theta')
    F_sd = np.array(
        [
            [c * cp, s * dc * cp - 0.5 * sc * sp],
            [c * sp, s * dc * sp + 0.5 * sc * cp],
            [0.0, 1.0],
        ]
    )
    return new, F_x, F_sd


def _control(u: ArrayLike, k: int, name: str) -> FloatArray:
    arr = np.asarray(u, dtype=float).reshape(-1)
    if arr.shape != (k,):
        raise ValueError(f"{name} model: control must have {k} values, got shape {arr.shape}")
    return arr


def _scales(c: ArrayLike, k: int, name: str) -> FloatArray:
    arr = np.asarray(c, dtype=float).reshape(-1)
    if arr.shape != (k,):
        raise ValueError(f"{name} model: calibration must have {k} values, got shape {arr.shape}")
    return arr


def _scaled_arc(
    pose: ArrayLike, s: float, d: float, ds: FloatArray, dd: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Arc step of length ``s`` and turn ``d``, and the Jacobian with respect to any inputs
    whose derivatives of ``s`` and ``d`` are the rows ``ds``, ``dd`` (each (m,))."""
    new, F_x, F_sd = arc_step(pose, s, d)
    return new, F_x, np.outer(F_sd[:, 0], ds) + np.outer(F_sd[:, 1], dd)


class BicycleModel:
    """Kinematic bicycle (the car): ``u = (v, gamma)``, pose at the middle of the rear axle.

    Over ``dt`` the rear-axle centre travels ``s = v dt`` along an arc of curvature
    ``tan(gamma) / L`` (``L`` = wheelbase), so the heading turns by ``s tan(gamma) / L``.
    """

    name = "bicycle"
    control_dim = 2
    calibration = BICYCLE

    def __init__(self, wheelbase: float) -> None:
        if not (math.isfinite(wheelbase) and wheelbase > 0.0):
            raise ValueError(f"wheelbase must be a positive length in metres, got {wheelbase!r}")
        self.wheelbase = float(wheelbase)

    def __repr__(self) -> str:
        return f"BicycleModel(wheelbase={self.wheelbase})"

    def _arc(self, u: ArrayLike, dt: float) -> tuple[float, float, float, float]:
        """``(s, d, tan(gamma), kappa)``: arc length and turn of the step, checked control."""
        v, gamma = _control(u, 2, self.name)
        if abs(gamma) >= 0.5 * math.pi:
            raise ValueError(f"steering angle must be inside (-pi/2, pi/2), got {gamma!r}")
        t = math.tan(gamma)
        s = v * dt
        kappa = t / self.wheelbase
        return s, s * kappa, t, kappa

    def move(self, pose: ArrayLike, u: ArrayLike, dt: float) -> FloatArray:
        """The new pose of :meth:`step` without the Jacobians (for simulating a controller)."""
        s, d, _, _ = self._arc(u, dt)
        return arc_move(pose, s, d)

    def step(
        self, pose: ArrayLike, u: ArrayLike, dt: float
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """One step of the exact arc; Jacobians with respect to pose and ``(v, gamma)``."""
        s, d, t, kappa = self._arc(u, dt)
        new, F_x, F_sd = arc_step(pose, s, d)
        # s = v dt, d = v dt tan(gamma) / L
        ds_du = np.array([dt, 0.0])
        dd_du = np.array([dt * kappa, s * (1.0 + t * t) / self.wheelbase])
        F_u = np.outer(F_sd[:, 0], ds_du) + np.outer(F_sd[:, 1], dd_du)
        return new, F_x, F_u

    def step_calibrated(
        self, pose: ArrayLike, u: ArrayLike, dt: float, c: ArrayLike
    ) -> CalibratedStep:
        """The arc of ``s = k_s v dt``, ``d = k_w s tan(gamma + delta) / L``; Jacobians with
        respect to pose, ``(v, gamma)`` and ``c = (k_s, k_w, delta)``."""
        v, gamma = _control(u, 2, self.name)
        ks, kw, delta = _scales(c, 3, self.name)
        wheel = gamma + delta
        if abs(wheel) >= 0.5 * math.pi:
            raise ValueError(
                f"steering angle plus offset must be inside (-pi/2, pi/2), got {wheel!r}"
            )
        t = math.tan(wheel)
        L = self.wheelbase
        s = ks * v * dt
        d = kw * s * t / L
        dd_dwheel = kw * s * (1.0 + t * t) / L
        # inputs (v, gamma, k_s, k_w, delta)
        ds = np.array([ks * dt, 0.0, v * dt, 0.0, 0.0])
        dd = np.array([kw * ks * dt * t / L, dd_dwheel, kw * v * dt * t / L, s * t / L, dd_dwheel])
        new, F_x, J = _scaled_arc(pose, s, d, ds, dd)
        return new, F_x, J[:, :2], J[:, 2:]


class UnicycleModel:
    """Unicycle: ``u = (v, omega)``, forward speed and yaw rate, exact arc over ``dt``."""

    name = "unicycle"
    control_dim = 2
    calibration = SCALES

    def __repr__(self) -> str:
        return "UnicycleModel()"

    def step(
        self, pose: ArrayLike, u: ArrayLike, dt: float
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """One step of the exact arc; Jacobians with respect to pose and ``(v, omega)``."""
        v, omega = _control(u, 2, self.name)
        new, F_x, F_sd = arc_step(pose, v * dt, omega * dt)
        return new, F_x, F_sd * dt

    def step_calibrated(
        self, pose: ArrayLike, u: ArrayLike, dt: float, c: ArrayLike
    ) -> CalibratedStep:
        """The arc of ``s = k_s v dt``, ``d = k_w omega dt``; Jacobians with respect to pose,
        ``(v, omega)`` and ``c = (k_s, k_w)``."""
        v, omega = _control(u, 2, self.name)
        ks, kw = _scales(c, 2, self.name)
        ds = np.array([ks * dt, 0.0, v * dt, 0.0])
        dd = np.array([0.0, kw * dt, 0.0, omega * dt])
        new, F_x, J = _scaled_arc(pose, ks * v * dt, kw * omega * dt, ds, dd)
        return new, F_x, J[:, :2], J[:, 2:]


class OdometryModel:
    """Solà's increment model: ``u = (dx, dalpha)``; move ``dx`` along the old heading, then
    turn by ``dalpha``. ``dt`` is ignored."""

    name = "odometry"
    control_dim = 2
    calibration = SCALES

    def __repr__(self) -> str:
        return "OdometryModel()"

    def step(
        self, pose: ArrayLike, u: ArrayLike, dt: float = 0.0
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """One increment; Jacobians with respect to pose and ``(dx, dalpha)``."""
        dx, da = _control(u, 2, self.name)
        x, y, a = (float(p) for p in np.asarray(pose, dtype=float))
        ca, sa = math.cos(a), math.sin(a)
        new = np.array([x + dx * ca, y + dx * sa, wrap_angle(a + da)])
        F_x = np.array([[1.0, 0.0, -dx * sa], [0.0, 1.0, dx * ca], [0.0, 0.0, 1.0]])
        F_u = np.array([[ca, 0.0], [sa, 0.0], [0.0, 1.0]])
        return new, F_x, F_u

    def step_calibrated(
        self, pose: ArrayLike, u: ArrayLike, dt: float, c: ArrayLike
    ) -> CalibratedStep:
        """The increment ``(k_s dx, k_w dalpha)``; Jacobians with respect to pose, ``u`` and
        ``c = (k_s, k_w)``."""
        dx, da = _control(u, 2, self.name)
        ks, kw = _scales(c, 2, self.name)
        new, F_x, F_u = self.step(pose, (ks * dx, kw * da), dt)
        return new, F_x, F_u * np.array([ks, kw]), F_u * np.array([dx, da])


class IncrementModel:
    """Motion model for a pre-integrated SE(2) increment ``u = (dx, dy, dth)`` in the robot
    frame: ``pose' = pose (+) u`` (:func:`slam.geometry.compose`). ``dt`` is ignored. For
    odometry pre-integrated over many samples (``slam.evaluate.Preintegration``)."""

    name = "increment"
    control_dim = 3
    calibration = SCALES

    def __init__(self, yaw_scale_jacobian: ArrayLike | None = None) -> None:
        """``yaw_scale_jacobian`` = d(dx, dy) / d(k_w) of the increment at ``k_w = 1``, for
        :meth:`step_calibrated` (from its pre-integration, which knows the path); None: the
        increment is taken as one circular arc, whose chord turns by ``(k_w - 1) dth / 2``."""
        self.yaw_scale_jacobian = (
            None
            if yaw_scale_jacobian is None
            else _control(yaw_scale_jacobian, 2, "increment yaw-scale Jacobian of the")
        )

    def __repr__(self) -> str:
        return f"IncrementModel(yaw_scale_jacobian={self.yaw_scale_jacobian})"

    def step(
        self, pose: ArrayLike, u: ArrayLike, dt: float = 0.0
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``pose (+) u`` and its Jacobians with respect to the pose and to ``u``."""
        th = float(np.asarray(pose, dtype=float)[2])
        dx, dy, _ = (float(a) for a in np.asarray(u, dtype=float).reshape(3))
        c, s = math.cos(th), math.sin(th)
        new = compose(pose, u)
        F_x = np.array([[1.0, 0.0, -s * dx - c * dy], [0.0, 1.0, c * dx - s * dy], [0, 0, 1.0]])
        F_u = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return new, F_x, F_u

    def step_calibrated(
        self, pose: ArrayLike, u: ArrayLike, dt: float, c: ArrayLike
    ) -> CalibratedStep:
        """``pose (+) u_c`` with ``u_c = (k_s (t + (k_w - 1) J), k_w dth)``, t = (dx, dy), J the
        yaw-scale Jacobian (see the constructor); Jacobians with respect to pose, ``u`` and
        ``c = (k_s, k_w)``."""
        uu = _control(u, 3, self.name)
        ks, kw = _scales(c, 2, self.name)
        t, dth = uu[:2], float(uu[2])
        a = kw - 1.0
        A = np.zeros((3, 3))  # d u_c / d u
        A[2, 2] = kw
        if self.yaw_scale_jacobian is None:
            J = 0.5 * dth * np.array([-t[1], t[0]])
            A[:2, :2] = ks * np.array([[1.0, -0.5 * a * dth], [0.5 * a * dth, 1.0]])
            A[:2, 2] = 0.5 * ks * a * np.array([-t[1], t[0]])
        else:
            J = self.yaw_scale_jacobian
            A[:2, :2] = ks * np.eye(2)
        u_c = np.array([*(ks * (t + a * J)), kw * dth])
        B = np.array([[*(t + a * J), 0.0], [*(ks * J), dth]]).T  # d u_c / d (k_s, k_w)
        new, F_x, F_uc = self.step(pose, u_c, dt)
        return new, F_x, F_uc @ A, F_uc @ B


def make_motion_model(name: str, wheelbase: float | None = None) -> MotionModel:
    """Build a model by name: "bicycle" (needs ``wheelbase``), "unicycle" or "odometry"."""
    if name == "bicycle":
        if wheelbase is None:
            raise ValueError("the bicycle model needs a wheelbase in metres")
        return BicycleModel(wheelbase)
    if name == "unicycle":
        return UnicycleModel()
    if name == "odometry":
        return OdometryModel()
    raise ValueError(f"unknown motion model {name!r}: use 'bicycle', 'unicycle' or 'odometry'")
