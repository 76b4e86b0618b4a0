"""A tiny I2C bus interface: the four smbus2 calls the PCA9685 driver uses.

The real bus is :class:`SMBusI2C` (``smbus2.SMBus``, opened on first use). Tests and the
``hw check`` dry run use :class:`hardware.fakes.FakePCA9685Bus`, which models the chip.
"""

from __future__ import annotations

import errno
import logging
import threading
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

from common.errors import PicarSlamError

if TYPE_CHECKING:
    import smbus2

log = logging.getLogger(__name__)


@runtime_checkable
class I2CBus(Protocol):
    """The subset of ``smbus2.SMBus`` the drivers use. Errors are ``OSError`` (errno 121 when
    nothing acknowledges the address)."""

    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None: ...

    def read_byte_data(self, i2c_addr: int, register: int) -> int: ...

    def write_i2c_block_data(self, i2c_addr: int, register: int, data: Sequence[int]) -> None: ...

    def write_byte(self, i2c_addr: int, value: int) -> None: ...

    def close(self) -> None: ...


class BusUnavailableError(PicarSlamError, OSError):
    """The I2C device file cannot be opened; the message says what to do."""


def bus_path(bus_number: int) -> str:
    return f"/dev/i2c-{bus_number}"


class SMBusI2C:
    """``smbus2.SMBus`` on ``/dev/i2c-<bus_number>``, opened lazily on the first transaction.

    Calls are serialised with a lock so the drive and the camera mount can share one bus.
    """

    def __init__(self, bus_number: int = 1) -> None:
        self.bus_number = bus_number
        self._bus: smbus2.SMBus | None = None
        self._lock = threading.RLock()  # re-entrant: a signal handler may stop the car

    @property
    def path(self) -> str:
        return bus_path(self.bus_number)

    def _open(self) -> Any:
        if self._bus is None:
            import smbus2

            try:
                self._bus = smbus2.SMBus(self.bus_number)
            except FileNotFoundError as exc:
                raise BusUnavailableError(
                    errno.ENOENT,
                    f"{self.path} does not exist: enable I2C with raspi-config "
                    "(Interface Options -> I2C) and reboot, or set i2c.bus in the car config",
                ) from exc
            except PermissionError as exc:
                raise BusUnavailableError(
                    errno.EACCES,
                    f"no permission to open {self.path}: add your user to the 'i2c' group "
                    "(sudo adduser $USER i2c) and log in again",
                ) from exc
            log.debug("opened %s", self.path)
        return self._bus

    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None:
        with self._lock:
            self._open().write_byte_data(i2c_addr, register, value)

    def read_byte_data(self, i2c_addr: int, register: int) -> int:
        with self._lock:
            return int(self._open().read_byte_data(i2c_addr, register))

    def write_i2c_block_data(self, i2c_addr: int, register: int, data: Sequence[int]) -> None:
        with self._lock:
            self._open().write_i2c_block_data(i2c_addr, register, list(data))

    def write_byte(self, i2c_addr: int, value: int) -> None:
        with self._lock:
            self._open().write_byte(i2c_addr, value)

    def close(self) -> None:
        with self._lock:
            if self._bus is not None:
                try:
                    self._bus.close()
                finally:
                    self._bus = None
