"""Fakes that model the car's hardware, for the tests and for ``hw check --fake``.

:class:`FakePCA9685Bus` is an I2C bus with one PCA9685 on it, holding its 256 registers and
enforcing the datasheet's rules (NXP PCA9685 Rev. 4) instead of echoing what it is told:

- power-up / software-reset state: MODE1 = 0x11 (SLEEP, ALLCALL), MODE2 = 0x04, every
  LEDn_OFF_H = 0x10 (full-off), PRE_SCALE = 0x1E; the chip answers at its address, at the
  all-call address 0x70 while ALLCALL is set (write only), and to the general call 0x00
  (byte 0x06 = software reset); any other address NACKs (``OSError`` errno 121);
- a PRE_SCALE write while SLEEP = 0 is a :class:`DatasheetViolation` (the real chip ignores it);
- block writes auto-increment only when MODE1.AI is set; without AI every byte lands in the
  same register (as on the chip, where the pointer does not move);
- RESTART: going to sleep with a PWM output active sets MODE1.RESTART; after waking, the outputs
  stay off until 1 is written to RESTART, which is a violation sooner than 500 us after SLEEP
  was cleared (time comes from an injected clock, so nothing here is timed);
- writes to the reserved registers 0x46..0xF9 or the TestMode register 0xFF are violations;
  ALL_LED_* registers are write-only (read as 0) and load every channel.

Tests read the outputs back with :meth:`FakePCA9685Bus.pulse_us` (microseconds of high time per
period, 0 when the output is off or the oscillator is not running).
"""

from __future__ import annotations

import errno
import os
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from common.errors import PicarSlamError
from hardware import pca9685 as reg

ALLCALL_ADDRESS = 0x70
RESERVED = range(0x46, 0xFA)
TESTMODE = 0xFF
LAST_LED_REGISTER = 0x45


class DatasheetViolation(PicarSlamError, AssertionError):
    """The driver did something the PCA9685 datasheet forbids."""


class FakeClock:
    """Virtual time: ``sleep`` advances it at once."""

    def __init__(self, start: float = 1000.0) -> None:
        self.t = start
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.t

    def now(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.sleeps.append(dt)
        self.t += max(0.0, dt)

    def advance(self, dt: float) -> None:
        self.t += dt

    async def sleep_until(self, t: float) -> None:
        self.t = max(self.t, t)


class NullCamera:
    """A camera that never has a frame (for drive tests that do not look)."""

    def __init__(self) -> None:
        self.closed = False

    def frames_since(self, t: float) -> list:
        return []

    def latest(self) -> None:
        return None

    def staleness(self) -> float:
        return float("inf")

    def close(self) -> None:
        self.closed = True


@dataclass(frozen=True)
class Transaction:
    kind: str  # "write_byte_data" | "read_byte_data" | "write_i2c_block_data" | "write_byte"
    address: int
    register: int | None
    data: tuple[int, ...] = ()


def _io_error(code: int) -> OSError:
    return OSError(code, os.strerror(code))


@dataclass
class FakePCA9685Bus:
    """An I2C bus with one PCA9685 at ``address`` (see the module docstring)."""

    address: int = 0x40
    clock: Callable[[], float] = field(default_factory=FakeClock)
    oscillator_hz: float = reg.OSCILLATOR_HZ
    log: list[Transaction] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.regs = bytearray(256)
        self._lock = threading.RLock()  # like SMBusI2C: signal handlers re-enter
        self._fail_next: list[int] = []
        self._powered = True
        self._restart_pending = False
        self._woke_at: float | None = None
        self.closed = False
        self.power_on_reset()

    # -- chip state ---------------------------------------------------------------------------
    def power_on_reset(self) -> None:
        self.regs[:] = bytes(256)
        self.regs[reg.MODE1] = reg.SLEEP | reg.ALLCALL
        self.regs[reg.MODE2] = reg.OUTDRV
        self.regs[0x02], self.regs[0x03], self.regs[0x04], self.regs[0x05] = 0xE2, 0xE4, 0xE8, 0xE0
        for ch in range(reg.N_CHANNELS):
            self.regs[reg.LED0_ON_L + 4 * ch + 3] = reg.FULL_BIT
        self.regs[reg.PRE_SCALE] = 0x1E
        self._restart_pending = False
        self._woke_at = None

    @property
    def sleeping(self) -> bool:
        return bool(self.regs[reg.MODE1] & reg.SLEEP)

    @property
    def prescale(self) -> int:
        return self.regs[reg.PRE_SCALE]

    @property
    def frequency_hz(self) -> float:
        return reg.actual_frequency(self.prescale, self.oscillator_hz)

    @property
    def tick_us(self) -> float:
        return reg.tick_us(self.prescale, self.oscillator_hz)

    def oscillator_running(self) -> bool:
        return (
            not self.sleeping
            and self._woke_at is not None
            and self.clock() - self._woke_at >= reg.OSC_STABILISE_S
        )

    def outputs_running(self) -> bool:
        return self.oscillator_running() and not self._restart_pending

    def counts(self, channel: int) -> tuple[int, int, bool, bool]:
        """(ON, OFF, full_on, full_off) of a channel as the registers hold them."""
        base = reg.channel_register(channel)
        on_l, on_h, off_l, off_h = self.regs[base : base + 4]
        return (
            on_l | (on_h & 0x0F) << 8,
            off_l | (off_h & 0x0F) << 8,
            bool(on_h & reg.FULL_BIT),
            bool(off_h & reg.FULL_BIT),
        )

    def _active(self, channel: int) -> bool:
        on, off, full_on, full_off = self.counts(channel)
        return not full_off and (full_on or on != off)

    def pulse_us(self, channel: int) -> float:
        """High time per period in microseconds as the pin outputs it now."""
        if not self.outputs_running():
            return 0.0
        on, off, full_on, full_off = self.counts(channel)
        if full_off:
            return 0.0
        if full_on:
            return 4096 * self.tick_us
        return ((off - on) % 4096) * self.tick_us

    def duty(self, channel: int) -> float:
        return self.pulse_us(channel) / (4096 * self.tick_us)

    def pulses_us(self) -> NDArray[np.float64]:
        return np.array([self.pulse_us(ch) for ch in range(reg.N_CHANNELS)])

    # -- fault injection ----------------------------------------------------------------------
    def fail_next(self, n: int, code: int = errno.EREMOTEIO) -> None:
        """The next ``n`` transactions fail with ``OSError(code)``."""
        with self._lock:
            self._fail_next.extend([code] * n)

    def power_off(self) -> None:
        """Battery gone: every transaction NACKs until :meth:`power_on`, which resets the chip."""
        with self._lock:
            self._powered = False

    def power_on(self) -> None:
        with self._lock:
            self._powered = True
            self.power_on_reset()

    def _check(self) -> None:
        if self.closed:
            raise ValueError("I/O on a closed bus")
        if not self._powered:
            raise _io_error(errno.EREMOTEIO)
        if self._fail_next:
            raise _io_error(self._fail_next.pop(0))

    def _target(self, address: int, *, reading: bool) -> None:
        if address == self.address:
            return
        if address == ALLCALL_ADDRESS and self.regs[reg.MODE1] & reg.ALLCALL:
            if reading:
                raise DatasheetViolation("the LED All Call address 0x70 is write-only")
            return
        raise _io_error(errno.EREMOTEIO)

    # -- register writes with the datasheet's rules --------------------------------------------
    def _write_register(self, register: int, value: int) -> None:
        if not 0 <= value <= 0xFF:
            raise ValueError(f"byte out of range: {value}")
        if register in RESERVED:
            raise DatasheetViolation(f"write to reserved register 0x{register:02x}")
        if register == TESTMODE:
            raise DatasheetViolation("write to the TestMode register 0xFF")
        now = self.clock()
        if register == reg.MODE1:
            self._write_mode1(value, now)
        elif register == reg.PRE_SCALE:
            if not self.sleeping:
                raise DatasheetViolation("PRE_SCALE written while MODE1.SLEEP = 0 (awake)")
            self.regs[register] = max(reg.PRESCALE_MIN, value)
        elif register >= reg.ALL_LED_ON_L:
            index = register - reg.ALL_LED_ON_L
            for ch in range(reg.N_CHANNELS):
                self.regs[reg.LED0_ON_L + 4 * ch + index] = value
        else:
            self.regs[register] = value

    def _write_mode1(self, value: int, now: float) -> None:
        old = self.regs[reg.MODE1]
        going_to_sleep = bool(value & reg.SLEEP) and not old & reg.SLEEP
        waking = not value & reg.SLEEP and bool(old & reg.SLEEP)
        if value & reg.RESTART:
            if value & reg.SLEEP:
                raise DatasheetViolation("RESTART written together with SLEEP = 1")
            since = None if self._woke_at is None else now - self._woke_at
            if waking or since is None or since < reg.OSC_STABILISE_S:
                raise DatasheetViolation(
                    "RESTART written less than 500 us after SLEEP was cleared "
                    f"({'just now' if since is None or waking else f'{since * 1e6:.0f} us'})"
                )
            self._restart_pending = False
        if going_to_sleep:
            if self.oscillator_running() and any(self._active(c) for c in range(16)):
                self._restart_pending = True
            self._woke_at = None
        if waking:
            self._woke_at = now
        stored = value & ~reg.RESTART & 0xFF
        if self._restart_pending:
            stored |= reg.RESTART
        self.regs[reg.MODE1] = stored

    # -- the I2CBus interface ------------------------------------------------------------------
    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None:
        with self._lock:
            self._check()
            self._target(i2c_addr, reading=False)
            self.log.append(Transaction("write_byte_data", i2c_addr, register, (value,)))
            self._write_register(register, value)

    def read_byte_data(self, i2c_addr: int, register: int) -> int:
        with self._lock:
            self._check()
            self._target(i2c_addr, reading=True)
            self.log.append(Transaction("read_byte_data", i2c_addr, register))
            if reg.ALL_LED_ON_L <= register < reg.PRE_SCALE:
                return 0
            return self.regs[register]

    def write_i2c_block_data(self, i2c_addr: int, register: int, data: Sequence[int]) -> None:
        with self._lock:
            self._check()
            self._target(i2c_addr, reading=False)
            data = tuple(int(b) for b in data)
            if not 1 <= len(data) <= 32:
                raise ValueError("SMBus block writes carry 1..32 bytes")
            self.log.append(Transaction("write_i2c_block_data", i2c_addr, register, data))
            pointer = register
            for byte in data:
                self._write_register(pointer, byte)
                if self.regs[reg.MODE1] & reg.AI:
                    pointer = 0x00 if pointer in (LAST_LED_REGISTER, 0xFF) else pointer + 1

    def write_byte(self, i2c_addr: int, value: int) -> None:
        with self._lock:
            self._check()
            if i2c_addr == reg.GENERAL_CALL_ADDRESS:
                self.log.append(Transaction("write_byte", i2c_addr, None, (value,)))
                if value == reg.SWRST_BYTE:
                    self.power_on_reset()
                return
            self._target(i2c_addr, reading=False)
            self.log.append(Transaction("write_byte", i2c_addr, None, (value,)))

    def close(self) -> None:
        self.closed = True

    def reopen(self) -> None:
        self.closed = False


class FakeCaptureSource:
    """A webcam for :class:`hardware.capture.ThreadedCamera` tests; ``factory`` opens devices.

    Frames come only when the test :meth:`push`-es them (a device with no pushed frame blocks
    in ``read``, like a stalled camera); :meth:`drop` kills the open device (``read`` fails,
    ``isOpened`` goes False); :meth:`unplug` / :meth:`plug` decide whether new devices open.
    Each image carries its sequence number in pixel (0, 0) channel 0 (mod 256).
    """

    def __init__(self, width: int = 64, height: int = 48) -> None:
        self.width, self.height = width, height
        self._cond = threading.Condition()
        self._pending = 0
        self._sequence = 0
        self.plugged = True
        self.opened = 0
        self.attempts = 0
        self.shut = False
        self._current: FakeCaptureDevice | None = None

    def factory(self) -> FakeCaptureDevice:
        with self._cond:
            self.attempts += 1
            device = FakeCaptureDevice(self, opened=self.plugged and not self.shut)
            if device._open:
                self.opened += 1
                self._current = device
            return device

    def push(self, n: int = 1) -> None:
        with self._cond:
            self._pending += n
            self._cond.notify_all()

    def drop(self) -> None:
        with self._cond:
            if self._current is not None:
                self._current._open = False
            self._cond.notify_all()

    def unplug(self) -> None:
        with self._cond:
            self.plugged = False
        self.drop()

    def plug(self) -> None:
        with self._cond:
            self.plugged = True

    def shutdown(self) -> None:
        """Unblock every reader for good (call before closing the camera)."""
        with self._cond:
            self.shut = True
            if self._current is not None:
                self._current._open = False
            self._cond.notify_all()

    def _read(self, device: FakeCaptureDevice) -> tuple[bool, NDArray[np.uint8] | None]:
        with self._cond:
            self._cond.wait_for(lambda: self._pending > 0 or not device._open or self.shut)
            if not device._open or self.shut:
                return False, None
            self._pending -= 1
            self._sequence += 1
            image = np.zeros((self.height, self.width, 3), np.uint8)
            image[0, 0, 0] = self._sequence % 256
            return True, image


class FakeCaptureDevice:
    def __init__(self, source: FakeCaptureSource, opened: bool) -> None:
        self._source = source
        self._open = opened
        self.released = False

    def isOpened(self) -> bool:  # noqa: N802 - OpenCV's name
        return self._open

    def read(self) -> tuple[bool, NDArray[np.uint8] | None]:
        if not self._open:
            return False, None
        return self._source._read(self)

    def release(self) -> None:
        self.released = True
        with self._source._cond:
            self._open = False
            self._source._cond.notify_all()
