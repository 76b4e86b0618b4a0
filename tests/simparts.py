"""The simulated car's parts by their concrete types, for tests that drive the simulation.

``make_sim_car`` returns the general :class:`~hardware.interfaces.Car` (its clock a ``Clock``,
its camera a ``Camera``...); a test that advances the sim clock or reads the sim camera's
frame infos narrows the part here, and fails clearly if the car is not the simulated one.
"""

from __future__ import annotations

from typing import TypeVar

from hardware.interfaces import Car
from hardware.sim.camera import SimCamera
from hardware.sim.car import SimTruth
from hardware.sim.clock import SimClock
from hardware.sim.drive import SimDrive

Part = TypeVar("Part")


def _simulated(part: object, kind: type[Part]) -> Part:
    assert isinstance(part, kind), f"not the simulated car's part: {type(part).__name__}"
    return part


def sim_clock(car: Car) -> SimClock:
    """The car's clock as the :class:`SimClock` (the one that can ``advance``)."""
    return _simulated(car.clock, SimClock)


def sim_camera(car: Car) -> SimCamera:
    """The car's camera as the :class:`SimCamera` (its model, its frame infos)."""
    return _simulated(car.camera, SimCamera)


def sim_drive(car: Car) -> SimDrive:
    """The car's drive as the :class:`SimDrive` (the one that can inject and clear a fault)."""
    return _simulated(car.drive, SimDrive)


def sim_truth(car: Car) -> SimTruth:
    """The car's ground truth as the :class:`SimTruth` (pose at a time, contact, distance)."""
    return _simulated(car.truth, SimTruth)
