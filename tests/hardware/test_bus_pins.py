"""The real bus and GPIO wrappers fail with messages that say what to do."""

from __future__ import annotations

import sys
import types
from collections.abc import Callable
from pathlib import Path

import pytest

from hardware.bus import BusUnavailableError, SMBusI2C
from hardware.config import CarConfig
from hardware.picar import probe_picar
from hardware.pins import FakePins, GpiodPins, PinsUnavailableError

MISSING_BUS = 99  # no machine that runs these tests has /dev/i2c-99


def test_missing_i2c_device_says_enable_i2c() -> None:
    assert not Path(f"/dev/i2c-{MISSING_BUS}").exists()
    bus = SMBusI2C(MISSING_BUS)  # nothing is opened until the first transaction
    with pytest.raises(BusUnavailableError, match="enable I2C with raspi-config") as info:
        bus.read_byte_data(0x40, 0x00)
    assert "/dev/i2c-99" in str(info.value)
    bus.close()


def test_probe_with_a_config_reports_the_missing_bus() -> None:
    with pytest.raises(BusUnavailableError, match="raspi-config"):
        probe_picar(CarConfig().replace("i2c", bus=MISSING_BUS))


def test_missing_gpiod_names_the_pi_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "gpiod", None)  # import gpiod -> ImportError
    pins = GpiodPins([17, 27])
    with pytest.raises(PinsUnavailableError, match=r"picar-slam\[pi\]"):
        pins.set(17, True)


class FakeGpiodLine(types.ModuleType):
    """``gpiod.line``'s names that GpiodPins uses."""

    Direction = types.SimpleNamespace(OUTPUT="output")
    Value = types.SimpleNamespace(ACTIVE=1, INACTIVE=0)


class FakeGpiod(types.ModuleType):
    """A stand-in for the gpiod module: settings are their keywords, ``request_lines`` given."""

    def __init__(self, line: FakeGpiodLine, request_lines: Callable[..., object]) -> None:
        super().__init__("gpiod")
        self.line = line
        self.request_lines = request_lines

    @staticmethod
    def LineSettings(**kw: object) -> dict[str, object]:  # noqa: N802 (gpiod's name)
        return kw


def test_missing_chip_mentions_the_pi5_rename(monkeypatch: pytest.MonkeyPatch) -> None:
    # a stand-in for the gpiod module whose request_lines fails the way libgpiod does for a
    # chip path that does not exist (FileNotFoundError, checked against gpiod 2.5)
    requested: list[tuple[str, str, object]] = []

    def request_lines(path: str, consumer: str, config: object) -> object:
        requested.append((path, consumer, config))
        raise FileNotFoundError(2, "No such file or directory")

    line = FakeGpiodLine("gpiod.line")
    gpiod = FakeGpiod(line, request_lines)
    monkeypatch.setitem(sys.modules, "gpiod", gpiod)
    monkeypatch.setitem(sys.modules, "gpiod.line", line)
    pins = GpiodPins([17, 27], chip="gpiochip0")
    with pytest.raises(PinsUnavailableError, match="gpiochip4") as info:
        pins.set(27, False)
    assert "6.6.45" in str(info.value)
    ((path, consumer, config),) = requested
    assert path == "/dev/gpiochip0" and consumer == "picar-slam"
    assert config == {(17, 27): {"direction": "output", "output_value": 0}}


def test_pins_refuse_lines_they_do_not_own() -> None:
    with pytest.raises(ValueError, match="not requested"):
        GpiodPins([17, 27]).set(22, True)
    fake = FakePins([17])
    with pytest.raises(ValueError, match="not requested"):
        fake.set(27, True)
