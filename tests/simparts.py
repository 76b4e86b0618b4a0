"""The simulated car's parts by their concrete types, for tests that drive the simulation.

``make_sim_car`` returns the general :class:`~hardware.interfaces.Car` (its clock a ``Clock``,
its camera a ``Camera``...); a test that advances the sim clock or reads the sim camera's
frame infos narrows the part here, and fails clearly if the car is not the simulated one.
"""

from __future__ import annotations

from hardware.interfaces import Car
from hardware.sim.camera import SimCamera
from hardware.sim.car import SimTruth
from hardware.sim.clock import SimClock
from hardware.sim.drive import SimDrive


def sim_clock(car: Car) -> SimClock:
    """The car's clock as the :class:`SimClock` (the one that can ``advance``)."""
    assert isinstance(car.clock, SimClock), f"not a simulated clock: {type(car.clock).__name__}"
    return car.clock


def sim_camera(car: Car) -> SimCamera:
    """The car's camera as the :class:`SimCamera` (its model, its frame infos)."""
    assert isinstance(car.camera, SimCamera), f"not a simulated camera: {type(car.camera)}"
    return car.camera


def sim_drive(car: Car) -> SimDrive:
    """The car's drive as the :class:`SimDrive` (its injected faults)."""
    assert isinstance(car.drive, SimDrive), f"not a simulated drive: {type(car.drive).__name__}"
    return car.drive


def sim_truth(car: Car) -> SimTruth:
    """The car's ground truth as the :class:`SimTruth` (pose at a time, contact, distance)."""
    assert isinstance(car.truth, SimTruth), f"no simulated truth: {type(car.truth).__name__}"
    return car.truth
