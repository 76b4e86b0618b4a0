"""Perception stage of the loop: from the car's camera (or the simulator's direct sensor) to
this step's observations, plus what the dashboard shows of it (the newest frame, tags drawn)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from hardware.interfaces import Camera
from vision.observation import Observation
from vision.sensor import LandmarkSensor


@dataclass(frozen=True)
class Perceived:
    """One step's perception result."""

    observations: list[Observation]
    frames_used: int = 0
    foreign_codes: int = 0
    newest_stamp: float | None = None
    image: NDArray[np.uint8] | None = None
    detections: Sequence[object] = field(default_factory=tuple)


class Perception(Protocol):
    def perceive(self, since: float, pan: float, tilt: float) -> Perceived: ...


class CameraPerception:
    """Frames since the last step -> the vision pipeline -> fused observations."""

    def __init__(self, camera: Camera, sensor: LandmarkSensor, frames_per_step: int) -> None:
        self.camera = camera
        self.sensor = sensor
        self.frames_per_step = frames_per_step

    def perceive(self, since: float, pan: float, tilt: float) -> Perceived:
        frames = self.camera.frames_since(since)
        if not frames:
            return Perceived([])
        newest = frames[-1]
        frames = frames[-self.frames_per_step :]
        step = self.sensor.process(frames, pan, tilt)
        return Perceived(
            observations=list(step.observations),
            frames_used=int(step.frames_used),
            foreign_codes=int(step.foreign_codes),
            newest_stamp=newest.stamp,
            image=newest.image,
            detections=tuple(step.detections),
        )


class DirectPerception:
    """The simulator's cheap range-bearing sensor (no images): ``observe(t)`` per step."""

    def __init__(self, observe: Callable[[float], list[Observation]], now: Callable[[], float]):
        self._observe = observe
        self._now = now

    def perceive(self, since: float, pan: float, tilt: float) -> Perceived:
        t = self._now()
        return Perceived(self._observe(t), newest_stamp=t)
