"""The simulated car: :func:`make_sim_car` bundles clock, physics, drive, mount, camera and truth.

Usage::

    car = make_sim_car(default_world(), realtime=False, seed=1)
    car.drive.apply(0.2, 0.17)            # m/s, rad
    await car.clock.sleep_until(car.clock.now() + 0.5)
    frames = car.camera.frames_since(t_prev)
    car.truth.true_pose()                 # tests and "show truth" only, never the estimator

Fault injection (tests of the server's watchdog): ``car.drive.inject_fault(msg, at=None)``,
``car.drive.clear_fault()``, ``car.camera.drop_frames(duration, start=None)``,
``car.camera.resume()``.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from numpy.typing import NDArray

from hardware.interfaces import Car, CarGeometry
from hardware.sim.camera import SimCamera, SimMount
from hardware.sim.clock import SimClock
from hardware.sim.config import SimConfig
from hardware.sim.drive import SimDrive
from hardware.sim.physics import Contact, SimPhysics
from hardware.sim.world import World
from vision.camera import CameraModel

__all__ = ["SimConfig", "SimTruth", "make_sim_car", "sim_geometry"]


class SimTruth:
    """Implements :class:`hardware.interfaces.GroundTruth` (what the estimator never sees)."""

    def __init__(self, physics: SimPhysics) -> None:
        self._physics = physics
        self.world = physics.world
        self._landmarks = physics.world.landmark_positions()

    def true_pose(self) -> NDArray[np.float64]:
        return self._physics.pose_now()

    def pose_at(self, t: float) -> NDArray[np.float64]:
        """The true pose at clock time ``t`` (not in the future; within the kept history)."""
        return self._physics.pose_at(t)

    def true_landmarks(self) -> Mapping[int, NDArray[np.float64]]:
        return {k: v.copy() for k, v in self._landmarks.items()}

    def true_speed_steering(self) -> tuple[float, float]:
        """The last physics tick's true rear-axle speed and wheel angle (bias and noise in)."""
        self._physics.advance()
        return self._physics.true_speed, self._physics.true_steering

    @property
    def distance(self) -> float:
        """Path length driven so far (m)."""
        self._physics.advance()
        return self._physics.distance

    @property
    def contact(self) -> Contact | None:
        """The last collision, if any (cleared with the drive's fault)."""
        self._physics.advance()
        return self._physics.contact


def sim_geometry(config: SimConfig) -> CarGeometry:
    """What the estimator and controller are told about the simulated car's body."""
    return CarGeometry(
        wheelbase=config.wheelbase,
        max_steering=config.max_steering,
        max_speed=config.max_speed,
        radius=config.car_radius,
        camera=config.mounting,
    )


def make_sim_car(
    world: World,
    config: SimConfig | None = None,
    *,
    realtime: bool = True,
    seed: int = 0,
    camera: CameraModel | None = None,
    clock: SimClock | None = None,
) -> Car:
    """A simulated car in ``world`` (``Car.simulated`` True, ``Car.truth`` a :class:`SimTruth`).

    ``realtime`` picks the clock (real time, or as fast as the loop runs); ``seed`` seeds the
    drive noise and the frames' image noise. ``camera`` overrides ``config.camera_file``.
    """
    cfg = config if config is not None else SimConfig()
    clk = clock if clock is not None else SimClock(realtime=realtime)
    physics_seq, camera_seq = np.random.SeedSequence(seed).spawn(2)
    physics = SimPhysics(world, cfg, clk, np.random.default_rng(physics_seq))
    mount = SimMount(physics)
    cam = SimCamera(physics, mount, cfg, camera=camera, seed=int(camera_seq.generate_state(1)[0]))
    return Car(
        drive=SimDrive(physics),
        mount=mount,
        camera=cam,
        clock=clk,
        geometry=sim_geometry(cfg),
        simulated=True,
        truth=SimTruth(physics),
    )
