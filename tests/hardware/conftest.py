"""Fixtures for the real-car tests: the PCA9685 model on a virtual clock, fake GPIO lines."""

from __future__ import annotations

import pytest

from hardware.config import CarConfig
from hardware.fakes import FakeClock, FakePCA9685Bus
from hardware.pins import FakePins


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def bus(clock: FakeClock) -> FakePCA9685Bus:
    return FakePCA9685Bus(clock=clock)


@pytest.fixture
def pins() -> FakePins:
    return FakePins([17, 27])


@pytest.fixture
def config() -> CarConfig:
    return CarConfig()
