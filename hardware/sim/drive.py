"""The simulated drive: :class:`hardware.interfaces.Drive` over :class:`SimPhysics`.

``apply`` clamps the command to the configured limits (as the real drive does) and hands it to
the physics, which lags, slews, biases and noises it (see :mod:`hardware.sim.physics`).

Fault injection for tests of the server's watchdog: :meth:`SimDrive.inject_fault` makes the drive
fail now or at a given clock time (the motors stop, ``state.fault`` says why, and ``apply``
raises :class:`~hardware.interfaces.DriveFault`) until :meth:`SimDrive.clear_fault`; with
``persistent=False`` the fault clears itself after one ``apply`` has raised (a transient glitch).
A collision (body against a stand, obstacle or the arena edge) is a fault of the same kind.
:meth:`SimDrive.inject_i2c_error` is the real car's I2C failure (Errno 121: a flat battery, a
loose HAT) as :class:`hardware.picar.PiCarDrive` reports it after its retries, same message.
"""

from __future__ import annotations

import errno
import logging
import math
import os
import time
from collections import deque

from hardware.interfaces import DriveFault, DriveState
from hardware.picar import i2c_fault_message
from hardware.sim.config import SimConfig
from hardware.sim.physics import SimPhysics

__all__ = ["SimConfig", "SimDrive"]

log = logging.getLogger(__name__)

PCA9685_ADDRESS = 0x40  # where the real car's chip answers (the message names it)
I2C_BUS = 1
I2C_ATTEMPTS = 4  # the real drive's first try and its 3 retries (hardware.config: i2c.retries)
STOP_TIMES_KEPT = 64  # the stops remembered (SimDrive.stop_times)


class SimDrive:
    """Implements :class:`hardware.interfaces.Drive` for the simulated car.

    Every call holds the physics lock (as :class:`hardware.picar.PiCarDrive` holds its own), so
    a ``stop`` from the API thread cannot land inside an ``apply`` of the loop's worker: one of
    the two wins whole, and ``state`` always matches the command the physics has.
    """

    def __init__(self, physics: SimPhysics) -> None:
        self.physics = physics
        self.config = physics.config
        self._state = DriveState(stamp=physics.clock.now())
        self._persistent = True
        self._closed = False
        self.applied = 0  # commands accepted (for tests)
        # when stops were commanded (time.monotonic, in the caller's thread: the latest few), so
        # a benchmark times the command itself, not when a poller, maybe starved, saw it
        self.stop_times: deque[float] = deque(maxlen=STOP_TIMES_KEPT)

    # ------------------------------------------------------------------ Drive
    def apply(self, speed: float, steering: float) -> DriveState:
        with self.physics.lock:  # the loop applies from its worker, the API stops from another
            return self._apply(speed, steering)

    def _apply(self, speed: float, steering: float) -> DriveState:
        ph = self.physics
        ph.advance()
        now = ph.clock.now()
        if self._closed:
            raise DriveFault("the simulated drive is closed")
        if ph.fault is not None:
            msg = ph.fault
            self.stop()
            if not self._persistent:
                ph.clear_fault()
                self._persistent = True
            raise DriveFault(msg)
        if not (math.isfinite(speed) and math.isfinite(steering)):
            self.stop()
            raise ValueError(
                f"drive command must be finite, got speed={speed!r}, steering={steering!r}; "
                "the car has been stopped"
            )
        cfg = self.config
        v = min(max(float(speed), -cfg.max_speed), cfg.max_speed)
        g = min(max(float(steering), -cfg.max_steering), cfg.max_steering)
        ph.set_command(v, g)
        self.applied += 1
        self._state = DriveState(speed=v, steering=g, stamp=now, fault=None)
        return self._state

    def stop(self) -> None:
        self.stop_times.append(time.monotonic())
        try:
            ph = self.physics
            with ph.lock:
                ph.advance()
                ph.set_command(0.0, 0.0)
                self._state = DriveState(0.0, 0.0, ph.clock.now(), ph.fault)
        except Exception:  # never raises
            log.exception("simulated drive: stop failed")

    @property
    def state(self) -> DriveState:
        ph = self.physics
        with ph.lock:
            ph.advance()
            if ph.fault != self._state.fault:
                if ph.fault is not None:
                    self._state = DriveState(0.0, 0.0, ph.clock.now(), ph.fault)
                else:
                    s = self._state
                    self._state = DriveState(s.speed, s.steering, s.stamp, None)
            return self._state

    def close(self) -> None:
        with self.physics.lock:
            self.stop()
            self._closed = True

    # ------------------------------------------------------------------ fault injection
    def inject_fault(
        self,
        message: str = "injected drive fault (simulation): motors stopped",
        at: float | None = None,
        *,
        persistent: bool = True,
    ) -> None:
        """Make the drive fail at clock time ``at`` (default: now)."""
        ph = self.physics
        with ph.lock:
            ph.advance()
            self._persistent = persistent
            when = ph.clock.now() if at is None else float(at)
            if when <= ph.time:
                ph.fail(message)
            else:
                ph.schedule_fault(message, when)

    def inject_i2c_error(
        self, code: int = errno.EREMOTEIO, at: float | None = None, *, persistent: bool = True
    ) -> None:
        """The I2C bus fails (``code``, default Errno 121) at clock time ``at`` (default now):
        the fault the real drive reports when the PCA9685 stops answering, with its message."""
        exc = OSError(code, os.strerror(code))
        message = i2c_fault_message(exc, PCA9685_ADDRESS, I2C_BUS, I2C_ATTEMPTS)
        self.inject_fault(message, at, persistent=persistent)

    def clear_fault(self) -> None:
        """Clear an injected fault or a collision (the car stays where it stopped)."""
        with self.physics.lock:
            self.physics.clear_fault()
            self._persistent = True
            s = self._state
            self._state = DriveState(s.speed, s.steering, s.stamp, None)
