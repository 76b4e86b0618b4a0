"""A cheap direct range-bearing sensor for fast tests: no pixels, no decoder.

:class:`DirectSensor` turns the TRUE pose and the world's landmarks into
:class:`vision.observation.Observation` values, as the vision pipeline would report them: range
and bearing from the sensor origin (the camera's optical centre projected to the ground, at
``sensor_offset`` in base_link, which moves with pan), computed with :func:`slam.observe.observe`
(the estimator's own model) plus seeded Gaussian noise. A landmark is seen only when

- the whole code lies within the camera's field of view (horizontally around the pan direction,
  vertically around the tilt, as the renderer asks all four corners in the image),
- its range is within ``[min_range, max_range]``,
- its printed face points at the camera (angle between the face's normal and the direction to
  the camera at most ``max_incidence``),
- and, with ``occlusion``, no other stand (a disc of the world's ``stand_radius``) cuts the line
  of sight.

Two ways to use it:

- bound to a simulated car, ``DirectSensor(world, car)``: ``observe(t)`` reads the car's true
  pose at clock time ``t`` (default now) and its head's pan/tilt then, with the car's camera
  mounting and camera model; ``process(frames, pan, tilt)`` mirrors
  :class:`vision.sensor.LandmarkSensor` (one observation per visible landmark, stamped at the
  newest frame);
- on its own: ``observe_pose(pose, stamp, pan, tilt)`` from any pose.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hardware.interfaces import Car
from hardware.sim.car import SimTruth
from hardware.sim.world import World
from slam.geometry import to_world, wrap_angle
from slam.observe import observe
from vision.camera import CameraModel
from vision.detection import Detection
from vision.mounting import CameraMounting
from vision.observation import Observation

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class DirectSensorConfig:
    """Noise and visibility of the direct sensor (SI units, radians).

    Range std = ``max(range_sigma_rel * range, range_sigma_min)``; bearing std =
    ``bearing_sigma``. ``half_fov`` ``None`` = from the camera model (``atan(cx / fx)``, 28 deg
    for the default camera).
    """

    range_sigma_rel: float = 0.01
    range_sigma_min: float = 0.003
    bearing_sigma: float = math.radians(0.2)
    min_range: float = 0.25
    max_range: float = 2.5
    half_fov: float | None = None
    max_incidence: float = math.radians(60.0)
    occlusion: bool = True
    check_vertical: bool = True

    def __post_init__(self) -> None:
        for name in ("range_sigma_rel", "range_sigma_min", "bearing_sigma", "min_range"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"DirectSensorConfig.{name} must be a finite number >= 0")
        if not self.max_range > self.min_range:
            raise ValueError("DirectSensorConfig.max_range must exceed min_range")
        if self.half_fov is not None and not 0.0 < self.half_fov < math.pi:
            raise ValueError("DirectSensorConfig.half_fov must be in (0, pi)")
        if not 0.0 < self.max_incidence <= math.pi / 2.0:
            raise ValueError("DirectSensorConfig.max_incidence must be in (0, pi/2]")


@dataclass
class DirectStep:
    """The direct sensor's answer for one loop step (the fields the loop reads of a SensorStep)."""

    observations: list[Observation]
    detections: list[Detection] = field(default_factory=list)  # none: no images
    frames_used: int = 0
    foreign_codes: int = 0


def _segment_point_distance(a: FloatArray, b: FloatArray, p: FloatArray) -> float:
    ab = b - a
    denom = float(ab @ ab)
    s = 0.0 if denom == 0.0 else min(max(float((p - a) @ ab) / denom, 0.0), 1.0)
    return float(np.linalg.norm(a + s * ab - p))


class DirectSensor:
    """Range-bearing readings of the world's landmarks from a (true) pose."""

    def __init__(
        self,
        world: World,
        car: Car | None = None,
        config: DirectSensorConfig | None = None,
        *,
        mounting: CameraMounting | None = None,
        camera: CameraModel | None = None,
        seed: int = 0,
    ) -> None:
        if car is not None and not isinstance(car.truth, SimTruth):
            raise ValueError("DirectSensor(world, car) needs a simulated car (make_sim_car)")
        self.world = world
        self.car = car
        if mounting is None:
            mounting = car.geometry.camera if car is not None else CameraMounting()
        self.mounting = mounting
        if camera is None:
            model = getattr(car.camera, "model", None) if car is not None else None
            camera = model if isinstance(model, CameraModel) else CameraModel.default()
        self.config = config if config is not None else DirectSensorConfig()
        if self.config.half_fov is not None:
            self.half_fov = self.config.half_fov
        else:
            self.half_fov = math.atan2(min(camera.cx, camera.width - camera.cx), camera.fx)
        self.half_vfov = math.atan2(min(camera.cy, camera.height - camera.cy), camera.fy)
        self._rng = np.random.default_rng(seed)

    def sensor_offset(self, pan: float = 0.0, tilt: float = 0.0) -> tuple[float, float]:
        """(forward, left) of the optical centre projected to the ground, in base_link."""
        _, t = self.mounting.transform(pan, tilt)
        return float(t[0]), float(t[1])

    def visible(
        self, pose: ArrayLike, pan: float = 0.0, tilt: float = 0.0
    ) -> list[tuple[int, FloatArray]]:
        """``(key, z_true)`` of the landmarks seen from ``pose`` (no noise), in world order; the
        key is the filter's landmark key (a QR code's ID)."""
        cfg = self.config
        p = np.asarray(pose, dtype=float)
        _, t_cam = self.mounting.transform(pan, tilt)
        off = (float(t_cam[0]), float(t_cam[1]))
        sensor = to_world(p, off)
        out = []
        for lm in self.world.landmarks:
            xy = lm.xy
            d = xy - sensor
            r = float(np.hypot(*d))
            if not cfg.min_range <= r <= cfg.max_range:
                continue
            z, _, _ = observe(p, xy, off)
            # the whole code in view: its half-width seen from here must fit inside the FOV
            half_w = math.atan2(0.5 * lm.size_m, r)
            if abs(wrap_angle(z[1] - pan)) > self.half_fov - half_w:
                continue
            if cfg.check_vertical:
                top = math.atan2(lm.height + 0.5 * lm.size_m - t_cam[2], r) - tilt
                bottom = math.atan2(lm.height - 0.5 * lm.size_m - t_cam[2], r) - tilt
                if top > self.half_vfov or bottom < -self.half_vfov:
                    continue
            to_cam = math.atan2(-d[1], -d[0])
            if abs(wrap_angle(to_cam - lm.facing)) > cfg.max_incidence:
                continue
            if cfg.occlusion and any(
                other.key != lm.key
                and _segment_point_distance(sensor, xy, other.xy) < self.world.stand_radius
                for other in self.world.landmarks
            ):
                continue
            out.append((lm.key, z))
        return out

    def observe_pose(
        self, pose: ArrayLike, stamp: float = 0.0, pan: float = 0.0, tilt: float = 0.0
    ) -> list[Observation]:
        """Noisy observations of the visible landmarks from the true ``pose``."""
        cfg = self.config
        off = self.sensor_offset(pan, tilt)
        theta = float(np.asarray(pose, dtype=float)[2])
        out = []
        for tag_id, z in self.visible(pose, pan, tilt):
            sr = max(cfg.range_sigma_rel * z[0], cfg.range_sigma_min)
            sb = cfg.bearing_sigma
            r = float(z[0] + sr * self._rng.standard_normal())
            b = float(wrap_angle(z[1] + sb * self._rng.standard_normal()))
            lm = self.world.landmark(tag_id)
            out.append(
                Observation(
                    landmark_id=tag_id,
                    range_m=max(r, 1e-3),
                    bearing_rad=b,
                    covariance=np.diag([sr * sr, sb * sb]),
                    stamp=float(stamp),
                    sensor_offset=off,
                    n_frames=1,
                    facing_rad=float(wrap_angle(lm.facing - theta)),
                    tag_size_m=lm.size_m,
                    extras={"simulated": 1.0},
                )
            )
        return out

    def _bound(self) -> tuple[SimTruth, Any]:
        if self.car is None:
            raise RuntimeError("this DirectSensor is not bound to a car: DirectSensor(world, car)")
        assert isinstance(self.car.truth, SimTruth)
        return self.car.truth, self.car.mount

    def observe(self, t: float | None = None) -> list[Observation]:
        """Bound to a car: observations from its true pose at clock time ``t`` (default now),
        with the pan/tilt its head had then."""
        truth, mount = self._bound()
        stamp = self.car.clock.now() if t is None else float(t)  # type: ignore[union-attr]
        at = getattr(mount, "at", None)
        pan, tilt = at(stamp) if at is not None else (mount.pan, mount.tilt)
        return self.observe_pose(truth.pose_at(stamp), stamp, pan, tilt)

    def process(self, frames: Sequence[Any], pan: float = 0.0, tilt: float = 0.0) -> DirectStep:
        """Bound to a car: observations at the newest frame's stamp (its images are not used)."""
        truth, _ = self._bound()
        if not frames:
            return DirectStep([], frames_used=0)
        stamp = max(float(f.stamp) for f in frames)
        obs = self.observe_pose(truth.pose_at(stamp), stamp, pan, tilt)
        return DirectStep(obs, frames_used=len(frames))
