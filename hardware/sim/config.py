"""Everything the simulated car can be configured with, in one validated dataclass."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import field
from typing import Annotated, Any

from annotated_types import Interval

from common.config import (
    AllowInf,
    Bool,
    ConfigError,
    Float,
    NonNegativeFloat,
    PositiveFloat,
    PositiveInt,
    Str,
    config_dataclass,
    validate,
)
from vision.mounting import CameraMounting

HALF_PI = math.pi / 2.0


@config_dataclass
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

    wheelbase: PositiveFloat = 0.14
    max_speed: PositiveFloat = 0.3
    max_steering: Annotated[Float, Interval(gt=0, lt=HALF_PI)] = 0.6
    car_radius: PositiveFloat = 0.15
    steering_rate: Annotated[Float, AllowInf, Interval(gt=0)] = 4.0  # inf: instantly
    speed_time_constant: NonNegativeFloat = 0.15
    speed_scale_error: Annotated[Float, Interval(gt=-1)] = 0.03
    steering_offset: Float = 0.01
    speed_noise: NonNegativeFloat = 0.02
    steering_noise: NonNegativeFloat = 0.005
    physics_dt: PositiveFloat = 0.01
    collisions: Bool = True

    camera_fps: PositiveFloat = 40.0
    camera_buffer: PositiveInt = 40
    camera_file: Str | None = None
    mounting: CameraMounting = field(default_factory=CameraMounting)
    blur_sigma: NonNegativeFloat = 0.6
    image_noise_sigma: NonNegativeFloat = 3.0
    background: Bool = True
    render_frames: Bool = True

    pan_limit: NonNegativeFloat = HALF_PI
    tilt_min: Float = -math.pi / 6.0
    tilt_max: Float = math.pi / 3.0

    history_s: PositiveFloat = 30.0

    def __post_init__(self) -> None:
        if abs(self.max_steering + abs(self.steering_offset)) >= HALF_PI:
            raise ConfigError(
                "steering_offset",
                f"{self.steering_offset} rad is too large for max_steering "
                f"{self.max_steering} rad: together they must stay below pi/2",
            )
        if not self.tilt_min <= self.tilt_max:
            raise ConfigError(
                "tilt_min", f"must be <= tilt_max ({self.tilt_min} > {self.tilt_max})"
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
        """From a config-file table (e.g. ``[sim]``): keys are the field names, ``mounting``
        a table of ``x, y, z, lens_offset``. Unknown keys and bad values raise
        :class:`ConfigError` naming the key (``sim.steering_noise: ...``)."""
        return validate(cls, data, prefix=where)
