"""The small interfaces the control loop talks to. The real PiCar-V and the simulated car both
implement them, and the loop cannot tell which one it has.

Units: metres, seconds, radians. Speed is signed (forward positive); steering is the front-wheel
angle, left positive. Time stamps come from the car's :class:`Clock`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from common.errors import PicarSlamError
from vision.mounting import CameraMounting


@dataclass(frozen=True)
class Frame:
    """One camera image (BGR, uint8, HxWx3) and the clock time it was captured. A simulated
    frame that no one shows (all but the newest of a ``frames_since`` batch) may be grey
    (uint8, HxW): the sensor reads grey; what is shown or recorded is always in colour."""

    stamp: float
    image: NDArray[np.uint8]


@dataclass(frozen=True)
class DriveState:
    """What the drive last applied (after clamping), when, and the fault if it has one."""

    speed: float = 0.0
    steering: float = 0.0
    stamp: float = 0.0
    fault: str | None = None


class DriveFault(PicarSlamError, RuntimeError):
    """The drive could not apply a command (I2C error, ...). The motors have been stopped.

    The message says what failed and what to check.
    """


@runtime_checkable
class Drive(Protocol):
    """Rear motors and the steering servo."""

    def apply(self, speed: float, steering: float) -> DriveState:
        """Command a speed (m/s) and steering angle (rad); returns what was applied after clamping.

        Raises :class:`DriveFault` (with the motors stopped) when the hardware fails, and
        ``ValueError`` (with the motors stopped) for a NaN or infinite command: a bad command
        is a bug upstream, made loud, never applied.
        """
        ...

    def stop(self) -> None:
        """Motors off and steering centred. Never raises; always safe to call."""
        ...

    @property
    def state(self) -> DriveState: ...

    def close(self) -> None:
        """Stop and release the hardware."""
        ...


@runtime_checkable
class CameraMount(Protocol):
    """The pan/tilt head (pan left positive, tilt up positive, radians; 0, 0 looks ahead)."""

    def set_pan_tilt(self, pan: float, tilt: float) -> None: ...

    @property
    def pan(self) -> float: ...

    @property
    def tilt(self) -> float: ...


@runtime_checkable
class Camera(Protocol):
    """Timestamped frames kept in a small ring buffer."""

    def frames_since(self, t: float) -> list[Frame]:
        """Frames captured strictly after clock time ``t``, oldest first."""
        ...

    def latest(self) -> Frame | None: ...

    def staleness(self) -> float:
        """Seconds since the last frame arrived (``inf`` before the first)."""
        ...

    def close(self) -> None: ...


@runtime_checkable
class Clock(Protocol):
    """Time for the loop: real time on the car, real or faster-than-real in simulation."""

    def now(self) -> float: ...

    async def sleep_until(self, t: float) -> None: ...


@runtime_checkable
class GroundTruth(Protocol):
    """What the simulator knows and the estimator must never see (tests, "show truth")."""

    def true_pose(self) -> NDArray[np.float64]:
        """(x, y, theta) of base_link in the map frame."""
        ...

    def true_landmarks(self) -> Mapping[int, NDArray[np.float64]]:
        """Landmark ID -> (x, y) in the map frame."""
        ...


@dataclass(frozen=True)
class CarGeometry:
    """What the estimator and controller need to know about the car's body."""

    wheelbase: float = 0.14
    max_steering: float = 0.6
    max_speed: float = 0.3
    radius: float = 0.15
    camera: CameraMounting = field(default_factory=CameraMounting)


@dataclass
class Car:
    """Everything the loop gets from a car, real or simulated."""

    drive: Drive
    mount: CameraMount
    camera: Camera
    clock: Clock
    geometry: CarGeometry
    simulated: bool
    truth: GroundTruth | None = None

    def close(self) -> None:
        """Stop the motors first, then release the camera."""
        try:
            self.drive.close()
        finally:
            self.camera.close()
