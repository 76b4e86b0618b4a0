"""The polar "move to pose" law (Corke, *Robotics, Vision and Control*, sec. 4.2.4) mapped onto an
Ackermann car.

With the goal pose ``(x*, y*, theta*)`` and the car at ``(x, y, theta)``::

    rho   = |goal - car|                    distance to the goal
    alpha = atan2(dy, dx) - theta           bearing of the goal from the car's heading
    beta  = theta* - atan2(dy, dx)          goal heading relative to the line of approach
    v     = k_rho * rho
    omega = k_alpha * alpha + k_beta * beta

(Corke writes ``beta = -theta - alpha`` for a goal heading of zero; that is the same angle.) The
linearised closed loop is stable for ``k_rho > 0``, ``k_beta < 0`` and ``k_alpha - k_rho > 0``;
:class:`PolarGains` refuses gains that break these conditions.

Reverse case: when the goal lies behind the car (``alpha`` in (-pi, -pi/2] or (pi/2, pi]) the car
drives backwards as if its heading were ``theta + pi``::

    alpha' = wrap(alpha + pi),  beta' = wrap(beta + pi),  v' = -v,
    omega = k_alpha * alpha' + k_beta * beta'

so it backs up to a goal behind it instead of circling. The choice of direction has hysteresis
(:func:`select_direction`) so that a goal near +-pi/2 does not flip the sign of ``v`` every step.

On the car the yaw rate becomes a front-wheel angle through the path curvature,
``steering = atan(omega * L / v)`` (:func:`to_ackermann`), computed so that it stays finite as
``v -> 0`` and clamped to the steering limit; the speed is clamped and its change per step is
limited by an acceleration bound (:func:`ramp`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike

from navigation.command import DriveCommand
from slam.geometry import wrap_angle

FORWARD = 1
REVERSE = -1


class CarGeometryLike(Protocol):
    """What `CarLimits.from_geometry` reads (the car's `CarGeometry` has it)."""

    @property
    def wheelbase(self) -> float: ...
    @property
    def max_steering(self) -> float: ...
    @property
    def max_speed(self) -> float: ...


def _finite(name: str, value: object) -> float:
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number; got {value!r}") from None
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite; got {value!r}")
    return x


@dataclass(frozen=True)
class PolarGains:
    """Gains of the polar law, checked against the stability conditions when made.

    The defaults make the angular modes of the linearised loop (roots of
    ``s^2 + (k_alpha - k_rho) s - k_beta k_rho``: -1.5 and -3 per second here) decay faster than
    the distance (rate ``k_rho``), so the path curvature falls as the car closes in; a car with a
    turning-radius limit can follow that, where it cannot follow a law whose heading converges
    last.
    """

    k_rho: float = 1.0
    k_alpha: float = 5.5
    k_beta: float = -4.5

    def __post_init__(self) -> None:
        k_rho = _finite("k_rho", self.k_rho)
        k_alpha = _finite("k_alpha", self.k_alpha)
        k_beta = _finite("k_beta", self.k_beta)
        if k_rho <= 0.0:
            raise ValueError(f"k_rho must be > 0 (stability condition); got {k_rho}")
        if k_beta >= 0.0:
            raise ValueError(f"k_beta must be < 0 (stability condition); got {k_beta}")
        if k_alpha - k_rho <= 0.0:
            raise ValueError(
                f"k_alpha must exceed k_rho (stability condition k_alpha - k_rho > 0); "
                f"got k_alpha={k_alpha}, k_rho={k_rho}"
            )

    @classmethod
    def from_mapping(cls, data: Mapping[str, object], where: str = "gains") -> PolarGains:
        """Gains from a config section; unknown keys and bad values raise ValueError naming them."""
        known = {"k_rho", "k_alpha", "k_beta"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"{where}: unknown key(s) {unknown}; expected some of {sorted(known)}")
        try:
            return cls(**{k: _finite(f"{where}.{k}", v) for k, v in data.items()})
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None


@dataclass(frozen=True)
class CarLimits:
    """What the car can do: wheelbase (m), steering limit (rad), speed limit (m/s),
    acceleration limit (m/s^2) for the speed ramp, and the smallest speed that still moves it
    (m/s, the motor dead band; 0 in simulation)."""

    wheelbase: float = 0.14
    max_steering: float = 0.6
    max_speed: float = 0.3
    max_accel: float = 0.6
    min_speed: float = 0.0

    def __post_init__(self) -> None:
        for name in ("wheelbase", "max_steering", "max_speed", "max_accel"):
            if _finite(name, getattr(self, name)) <= 0.0:
                raise ValueError(f"{name} must be > 0; got {getattr(self, name)}")
        if not 0.0 < self.max_steering < math.pi / 2:
            raise ValueError(f"max_steering must be in (0, pi/2) rad; got {self.max_steering}")
        if not 0.0 <= _finite("min_speed", self.min_speed) < self.max_speed:
            raise ValueError(f"min_speed must be in [0, max_speed); got {self.min_speed}")

    @property
    def min_turning_radius(self) -> float:
        """Radius (m) of the rear-axle centre's circle at full lock."""
        return self.wheelbase / math.tan(self.max_steering)

    @property
    def max_curvature(self) -> float:
        return math.tan(self.max_steering) / self.wheelbase

    @classmethod
    def from_geometry(cls, geometry: CarGeometryLike, **overrides: float) -> CarLimits:
        """From anything with ``wheelbase``, ``max_steering`` and ``max_speed`` (CarGeometry)."""
        values = {
            "wheelbase": geometry.wheelbase,
            "max_steering": geometry.max_steering,
            "max_speed": geometry.max_speed,
        }
        values.update(overrides)
        return cls(**values)


@dataclass(frozen=True)
class PolarErrors:
    """``rho`` (m), ``alpha``, ``beta`` (rad, wrapped) of the forward law."""

    rho: float
    alpha: float
    beta: float


def polar_errors(pose: ArrayLike, goal: ArrayLike) -> PolarErrors:
    """rho, alpha, beta of the car at ``pose`` for the goal pose ``goal`` (both (x, y, theta))."""
    x, y, theta = (float(c) for c in np.asarray(pose, dtype=float)[:3])
    gx, gy, gtheta = (float(c) for c in np.asarray(goal, dtype=float)[:3])
    dx, dy = gx - x, gy - y
    rho = math.hypot(dx, dy)
    phi = math.atan2(dy, dx) if rho > 0.0 else theta
    return PolarErrors(rho, float(wrap_angle(phi - theta)), float(wrap_angle(gtheta - phi)))


def is_behind(alpha: float) -> bool:
    """True when ``alpha`` lies in (-pi, -pi/2] U (pi/2, pi] (the goal is behind the car)."""
    return not (-math.pi / 2 < alpha <= math.pi / 2)


def select_direction(alpha: float, current: int | None, hysteresis: float) -> int:
    """FORWARD or REVERSE for the bearing ``alpha``, keeping ``current`` inside a band of
    +-``hysteresis`` rad around +-pi/2 so that a goal abeam does not flip the direction."""
    a = abs(alpha)
    if current == FORWARD:
        return REVERSE if a > math.pi / 2 + hysteresis else FORWARD
    if current == REVERSE:
        return FORWARD if a < math.pi / 2 - hysteresis else REVERSE
    return REVERSE if is_behind(alpha) else FORWARD


def polar_law(errors: PolarErrors, gains: PolarGains, direction: int) -> tuple[float, float]:
    """``(v, omega)`` of the polar law, forward or (``direction = REVERSE``) the reverse case."""
    alpha, beta = errors.alpha, errors.beta
    if direction == REVERSE:
        alpha = float(wrap_angle(alpha + math.pi))
        beta = float(wrap_angle(beta + math.pi))
    v = gains.k_rho * errors.rho
    omega = gains.k_alpha * alpha + gains.k_beta * beta
    return (v if direction == FORWARD else -v), omega


def to_ackermann(v: float, omega: float, wheelbase: float, max_steering: float) -> float:
    """Front-wheel angle ``atan(omega L / v)`` clamped to +-``max_steering``.

    Written as ``atan2(omega L sgn(v), |v|)`` (with sgn(0) = +1) so it stays finite at ``v = 0``:
    a yaw rate asked at no speed turns the wheels to full lock on that side.
    """
    sign = -1.0 if v < 0.0 else 1.0
    steering = math.atan2(omega * wheelbase * sign, abs(v))
    return max(-max_steering, min(max_steering, steering))


def ramp(previous: float, target: float, max_accel: float, dt: float) -> float:
    """``target`` moved at most ``max_accel * dt`` away from ``previous``."""
    step = max_accel * max(dt, 0.0)
    return max(previous - step, min(previous + step, target))


@dataclass(frozen=True)
class PolarStep:
    """One output of :class:`PolarController`: the command and what it came from."""

    command: DriveCommand
    errors: PolarErrors
    direction: int
    v: float
    omega: float


class PolarController:
    """The polar law with the reverse case, direction hysteresis, and the car's limits.

    Stateful only in the chosen direction and the last commanded speed (for the ramp);
    :meth:`reset` forgets both.
    """

    def __init__(
        self,
        gains: PolarGains | None = None,
        limits: CarLimits | None = None,
        *,
        reverse_hysteresis: float = 0.35,
        allow_reverse: bool = True,
    ) -> None:
        self.gains = gains or PolarGains()
        self.limits = limits or CarLimits()
        if not 0.0 <= reverse_hysteresis < math.pi / 2:
            raise ValueError(
                f"reverse_hysteresis must be in [0, pi/2) rad; got {reverse_hysteresis}"
            )
        self.reverse_hysteresis = reverse_hysteresis
        self.allow_reverse = allow_reverse
        self.direction: int | None = None
        self.last_speed = 0.0

    def fresh(self) -> PolarController:
        """A new controller with the same settings and none of the state (for simulations)."""
        return PolarController(
            self.gains,
            self.limits,
            reverse_hysteresis=self.reverse_hysteresis,
            allow_reverse=self.allow_reverse,
        )

    def reset(self, last_speed: float | None = None) -> None:
        self.direction = None
        if last_speed is not None:
            self.last_speed = last_speed

    def desired(
        self, pose: ArrayLike, goal: ArrayLike, *, speed_cap: float | None = None
    ) -> PolarStep:
        """The command before the speed ramp (the path shape and the clamped speed)."""
        errors = polar_errors(pose, goal)
        if self.allow_reverse:
            self.direction = select_direction(errors.alpha, self.direction, self.reverse_hysteresis)
        else:
            self.direction = FORWARD
        v, omega = polar_law(errors, self.gains, self.direction)
        lim = self.limits
        cap = lim.max_speed if speed_cap is None else min(speed_cap, lim.max_speed)
        # The path shape comes from the unclamped law (curvature omega / v); the speed along it
        # is clamped separately, so a speed limit does not bend the path.
        steering = to_ackermann(v, omega, lim.wheelbase, lim.max_steering)
        speed = math.copysign(min(abs(v), cap), v) if v != 0.0 else 0.0
        if 0.0 < abs(speed) < lim.min_speed:
            speed = math.copysign(lim.min_speed, speed)
        return PolarStep(DriveCommand(speed, steering), errors, self.direction, v, omega)

    def step(
        self, pose: ArrayLike, goal: ArrayLike, dt: float, *, speed_cap: float | None = None
    ) -> PolarStep:
        """The command for this control period, the speed ramped from the last one."""
        out = self.desired(pose, goal, speed_cap=speed_cap)
        speed = ramp(self.last_speed, out.command.speed, self.limits.max_accel, dt)
        self.last_speed = speed
        return PolarStep(
            DriveCommand(speed, out.command.steering), out.errors, out.direction, out.v, out.omega
        )
