"""Everything the simulated car can be configured with, in one validated dataclass."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from vision.mounting import CameraMounting


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


@dataclass(frozen=True)
class SimConfig:
    """The simulated car. SI units, radians. All noise is drawn from the car's seed.

    Drive (kinematic bicycle, pose = rear-axle centre):

    - ``wheelbase`` (m), ``max_speed`` (m/s, |v| clamp), ``max_steering`` (rad, |gamma| clamp),
      ``car_radius`` (m, the body's disc, centred half a wheelbase ahead of the rear axle, used
      for collisions; the same value goes to ``CarGeometry.radius``).
    - ``steering_rate`` (rad/s): the servo slews at most this fast (``inf`` = instantly).
    - ``speed_time_constant`` (s): first-order lag of the true speed toward the command (0 = none).
    - ``speed_scale_error``: systematic, the true speed is ``(1 + e)`` times the lagged command.
    - ``steering_offset`` (rad): systematic, added to the wheel angle (a mis-trimmed servo).
    - ``speed_noise``: relative std of the speed, drawn per physics step (``v *= 1 + n``; a
      parked car does not creep). ``steering_noise`` (rad): std per physics step.
    - ``physics_dt`` (s): the physics tick. A command takes effect at the next tick.
    - ``collisions``: stands, obstacles and the arena edge stop the car with a drive fault.

    Camera: ``camera_fps``; ``camera_buffer`` frames kept (older frames are gone, as in a ring
    buffer); ``camera_file`` (a :mod:`vision.camera` file; ``None`` = ``CameraModel.default()``);
    ``mounting``; the renderer's ``blur_sigma`` (px) and ``image_noise_sigma`` (grey levels) and
    ``background`` (a textured floor and wall instead of plain grey). ``render_frames=False``
    gives frames with a blank grey image instead (for loops fed by the direct sensor).

    Pan/tilt head: ``pan_limit`` (|pan| clamp), ``tilt_min``, ``tilt_max``.

    ``history_s``: how much true-pose history is kept for frames and ground truth.
    """

    wheelbase: float = 0.14
    max_speed: float = 0.3
    max_steering: float = 0.6
    car_radius: float = 0.15
    steering_rate: float = 4.0
    speed_time_constant: float = 0.15
    speed_scale_error: float = 0.03
    steering_offset: float = 0.01
    speed_noise: float = 0.02
    steering_noise: float = 0.005
    physics_dt: float = 0.01
    collisions: bool = True

    camera_fps: float = 40.0
    camera_buffer: int = 40
    camera_file: str | None = None
    mounting: CameraMounting = field(default_factory=CameraMounting)
    blur_sigma: float = 0.6
    image_noise_sigma: float = 3.0
    background: bool = True
    render_frames: bool = True

    pan_limit: float = math.pi / 2.0
    tilt_min: float = -math.pi / 6.0
    tilt_max: float = math.pi / 3.0

    history_s: float = 30.0

    def __post_init__(self) -> None:
        positive: tuple[str, ...] = ("wheelbase", "max_speed", "max_steering", "car_radius")
        positive += ("physics_dt", "camera_fps", "history_s")
        nonneg: tuple[str, ...] = ("speed_time_constant", "speed_noise", "steering_noise")
        nonneg += ("blur_sigma", "image_noise_sigma", "pan_limit")
        finite = ("speed_scale_error", "steering_offset", "tilt_min", "tilt_max")
        for names, ok, what in (
            (positive, lambda v: v > 0.0, "a positive number"),
            (nonneg, lambda v: v >= 0.0, "a finite number >= 0"),
            (finite, lambda v: True, "a finite number"),
        ):
            for name in names:
                v = getattr(self, name)
                if not (_is_number(v) and math.isfinite(v) and ok(v)):
                    raise ValueError(f"SimConfig.{name} must be {what}, got {v!r}")
        if not (_is_number(self.steering_rate) and self.steering_rate > 0.0):
            raise ValueError(
                f"SimConfig.steering_rate must be > 0 (inf = instant), got {self.steering_rate!r}"
            )
        if not (0.0 < self.max_steering < math.pi / 2.0):
            raise ValueError(
                f"SimConfig.max_steering must be in (0, pi/2) rad, got {self.max_steering!r}"
            )
        if not self.speed_scale_error > -1.0:
            raise ValueError(
                f"SimConfig.speed_scale_error must be > -1, got {self.speed_scale_error!r}"
            )
        if abs(self.max_steering + abs(self.steering_offset)) >= math.pi / 2.0:
            raise ValueError("SimConfig.steering_offset too large for max_steering")
        if not self.tilt_min <= self.tilt_max:
            raise ValueError("SimConfig.tilt_min must be <= tilt_max")
        if not (isinstance(self.camera_buffer, int) and self.camera_buffer >= 1):
            raise ValueError(
                f"SimConfig.camera_buffer must be an integer >= 1, got {self.camera_buffer!r}"
            )

    def noiseless(self) -> SimConfig:
        """The same car with no bias and no noise (still lag and limits)."""
        return dataclasses.replace(
            self, speed_scale_error=0.0, steering_offset=0.0, speed_noise=0.0, steering_noise=0.0
        )

    def ideal(self) -> SimConfig:
        """No noise, no bias, no lag, instant steering: the commanded bicycle exactly."""
        return dataclasses.replace(
            self.noiseless(), speed_time_constant=0.0, steering_rate=math.inf
        )

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], where: str = "sim") -> SimConfig:
        """From a config-file table (e.g. ``[car.sim]``): keys are the field names, ``mounting``
        a table of ``x, y, z, lens_offset``. Unknown keys and bad values raise ``ValueError``
        naming the key (``sim.steering_noise: ...``)."""
        if not isinstance(data, Mapping):
            raise ValueError(f"{where}: must be a table of SimConfig settings")
        names = {f.name for f in dataclasses.fields(cls)}
        kwargs: dict[str, Any] = {}
        for key, value in data.items():
            if key not in names:
                raise ValueError(f"{where}.{key}: unknown key (known: {', '.join(sorted(names))})")
            if key == "mounting":
                if not isinstance(value, Mapping):
                    raise ValueError(f"{where}.mounting: must be a table of x, y, z, lens_offset")
                m_names = {f.name for f in dataclasses.fields(CameraMounting)}
                bad = sorted(set(value) - m_names)
                if bad:
                    raise ValueError(f"{where}.mounting.{bad[0]}: unknown key")
                for k, v in value.items():
                    if not _is_number(v):
                        raise ValueError(f"{where}.mounting.{k}: must be a number (m), got {v!r}")
                value = CameraMounting(**{k: float(v) for k, v in value.items()})
            kwargs[key] = value
        try:
            return cls(**kwargs)
        except (TypeError, ValueError) as e:
            msg = str(e)
            for key in kwargs:
                if f"SimConfig.{key} " in msg:
                    raise ValueError(f"{where}.{key}: {msg}") from None
            raise ValueError(f"{where}: {msg}") from None
