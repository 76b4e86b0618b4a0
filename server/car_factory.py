"""Choosing the car: the real PiCar-V when its PWM chip answers on I2C, else the simulated car."""

from __future__ import annotations

import logging
from typing import Any

from common.errors import PicarSlamError
from hardware.interfaces import Car
from server.config import ServiceConfig

log = logging.getLogger(__name__)


class CarNotFoundError(PicarSlamError, RuntimeError):
    """``car.kind = "picar"`` but no PiCar-V answered."""


def open_car(config: ServiceConfig) -> tuple[Car, Any]:
    """``(car, world)``: ``world`` is the simulator's world (None for the real car)."""
    kind = config.car.kind
    if kind in ("auto", "picar"):
        car = _try_picar(config, required=kind == "picar")
        if car is not None:
            return car, None
    from hardware.sim.car import make_sim_car
    from hardware.sim.config import SimConfig
    from hardware.sim.world import default_world, load_world
    from vision.camera import CameraModel

    world = load_world(config.car.world) if config.car.world else default_world()
    sim = SimConfig.from_mapping(config.sim, where="sim")
    lens = CameraModel.load(config.car.camera_file) if config.car.camera_file else None
    car = make_sim_car(world, sim, realtime=config.car.realtime, seed=config.car.seed, camera=lens)
    if kind == "auto":
        log.info('no PiCar-V found: running the SIMULATED car (set car.kind = "picar" to insist)')
    return car, world


def _try_picar(config: ServiceConfig, required: bool) -> Car | None:
    from hardware.config import load_car_config
    from hardware.picar import make_picar, probe_picar

    car_config = load_car_config(config.car.config)
    try:
        found = probe_picar(car_config)
    except Exception as exc:  # no bus, no permission, no smbus: not a car here
        found = False
        reason = str(exc)
    else:
        reason = "no PCA9685 answered at its address"
    if not found:
        if required:
            raise CarNotFoundError(
                f'car.kind is "picar" but the PiCar-V was not found: {reason}. Check that I2C '
                "is enabled (raspi-config), the HAT is seated and the battery is charged."
            )
        log.info("PiCar-V not found (%s)", reason)
        return None
    log.info("PiCar-V found: using the real car")
    return make_picar(car_config)
