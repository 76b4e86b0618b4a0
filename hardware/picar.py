"""The real SunFounder PiCar-V behind :mod:`hardware.interfaces`: the drive (rear motors and the
steering servo), the camera mount (pan/tilt servos) and the webcam.

Safety:

- speed and steering are clamped to the config's limits (``speed.max_mps``,
  ``steering.max_angle_rad``); a non-finite command is applied as a stop;
- an I2C ``OSError`` (the well-known Errno 121 is usually a flat battery or a loose HAT) is
  retried ``i2c.retries`` times - re-initialising the PCA9685 when a brown-out has reset it - and
  then becomes a :class:`DriveFault` that says what to check, with the motors stopped;
- the car stops on every exit path: :meth:`PiCarDrive.close` (also a context manager),
  ``atexit``, and SIGINT/SIGTERM through :func:`install_stop_handlers`; stop = both motor
  channels full-off and the steering centred. :func:`picar_session` does all of it.
"""

from __future__ import annotations

import asyncio
import atexit
import contextlib
import errno
import logging
import math
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

from hardware.bus import I2CBus, SMBusI2C, bus_path
from hardware.calibration import (
    mount_to_servo_deg,
    servo_deg_to_mount,
    servo_deg_to_steering,
    speed_to_units,
    steering_to_servo_deg,
    units_to_speed,
)
from hardware.capture import CaptureFactory, ThreadedCamera, opencv_capture_factory
from hardware.config import CarConfig, ServoConfig
from hardware.interfaces import Camera, Car, Clock, DriveFault, DriveState
from hardware.motors import MotorSpec, RearMotors
from hardware.pca9685 import MODE1, PCA9685, PRE_SCALE, PRESCALE_MIN
from hardware.pins import GpiodPins, OutputPins
from hardware.servo import Servo, ServoSpec

log = logging.getLogger(__name__)
T = TypeVar("T")

_ERRNO_HINTS = {
    errno.EREMOTEIO: "usually a flat battery or a loose HAT",
    errno.EIO: "usually a flat battery, a loose HAT or a bad ground",
    errno.ETIMEDOUT: "the bus is stuck: usually a brown-out of the HAT (battery) or a short",
    errno.ENXIO: "no device at that address: the HAT is not powered or not seated",
}


STOPPED = ". The motors have been stopped."
NOT_STOPPED = (
    ". Stopping the motors over I2C failed too: switch the car off (when the battery is flat "
    "the PCA9685 has reset itself, which turns its outputs off)."
)


class SystemClock:
    """Monotonic real time for the loop on the real car."""

    def now(self) -> float:
        return time.monotonic()

    async def sleep_until(self, t: float) -> None:
        await asyncio.sleep(max(0.0, t - self.now()))


def i2c_fault_message(exc: OSError, address: int, bus_number: int | None, attempts: int) -> str:
    code = exc.errno if exc.errno is not None else "?"
    text = exc.strerror or str(exc)
    where = f" on {bus_path(bus_number)}" if bus_number is not None else ""
    hint = _ERRNO_HINTS.get(exc.errno or -1, "a flat battery or a loose HAT is the usual cause")
    return (
        f"I2C error {code} ({text}) talking to the PCA9685 at 0x{address:02x}{where} after "
        f"{attempts} attempt{'s' if attempts != 1 else ''}: {hint}; check that the two 18650 "
        "cells are charged (7.4..8.4 V) and the power switch is on, that the HAT sits firmly on "
        f"the GPIO header, and that `i2cdetect -y {bus_number if bus_number is not None else 1}` "
        f"shows {address:02x}"
    )


class I2CGuard:
    """Runs chip actions with bounded retries; a persistent ``OSError`` becomes a DriveFault."""

    def __init__(
        self,
        pwm: PCA9685,
        retries: int,
        retry_delay_s: float,
        bus_number: int | None,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.pwm = pwm
        self.retries = retries
        self.retry_delay_s = retry_delay_s
        self.bus_number = bus_number
        self._sleep = sleep
        self.errors = 0
        self.reinits = 0
        self.suspect = False
        self.on_reinit: list[Callable[[], None]] = []
        self._lock = threading.RLock()

    def _recover(self) -> None:
        """After an error: re-init the chip if it lost its state (brown-out), then let the
        owners of other channels (the camera mount) write them again."""
        if self.pwm.ensure_running():
            self.reinits += 1
            for rewrite in self.on_reinit:
                rewrite()
        self.suspect = False

    def run(self, action: Callable[[], T]) -> T:
        with self._lock:
            attempts = self.retries + 1
            last: OSError | None = None
            for attempt in range(attempts):
                if attempt:
                    self._sleep(self.retry_delay_s)
                try:
                    if self.suspect:
                        self._recover()
                    return action()
                except OSError as exc:
                    last = exc
                    self.errors += 1
                    self.suspect = True
                    log.warning("I2C error (attempt %d of %d): %s", attempt + 1, attempts, exc)
            assert last is not None
            raise DriveFault(
                i2c_fault_message(last, self.pwm.address, self.bus_number, attempts)
            ) from last


def _servo_spec(name: str, s: ServoConfig) -> ServoSpec:
    return ServoSpec(name, s.channel, s.min_deg, s.max_deg, s.centre_deg, s.offset_deg)


@dataclass
class PiCarHardware:
    """The opened chip and its parts, for the commands that drive them directly (hw check,
    calibrate-car). ``close`` stops the motors, centres the steering and releases the bus."""

    config: CarConfig
    bus: I2CBus
    pwm: PCA9685
    guard: I2CGuard
    pins: OutputPins
    motors: RearMotors
    steering: Servo
    pan: Servo
    tilt: Servo

    def stop(self) -> bool:
        """Motors off, steering centred; True when both got through. Never raises."""
        ok = True
        try:
            self.guard.run(self.motors.stop)
        except Exception as exc:
            ok = False
            log.error("could not stop the motors: %s", exc)
            with contextlib.suppress(Exception):
                self.pwm.all_off()  # last resort: every channel full-off in one transaction
        try:
            self.guard.run(self.steering.centre)
        except Exception as exc:
            ok = False
            log.error("could not centre the steering: %s", exc)
        return ok

    def release(self) -> None:
        """Release the GPIO lines and the bus (no stop)."""
        for release in (self.pins.close, self.bus.close):
            with contextlib.suppress(Exception):
                release()

    def close(self) -> None:
        try:
            self.stop()
        finally:
            self.release()


def open_hardware(
    config: CarConfig,
    *,
    bus: I2CBus | None = None,
    pins: OutputPins | None = None,
    sleep: Callable[[float], None] = time.sleep,
) -> PiCarHardware:
    """Init the PCA9685 (with retries; DriveFault with a diagnosis if it never answers), stop
    the motors, centre the servos and open the direction pins (PinsUnavailableError says what
    is missing)."""
    own_bus = bus is None
    bus = bus if bus is not None else SMBusI2C(config.i2c.bus)
    pwm = PCA9685(
        bus,
        config.i2c.address,
        frequency_hz=config.pwm.frequency_hz,
        oscillator_hz=config.pwm.oscillator_hz,
        software_reset=config.i2c.software_reset,
        sleep=sleep,
    )
    guard = I2CGuard(
        pwm,
        config.i2c.retries,
        config.i2c.retry_delay_s,
        config.i2c.bus if own_bus else None,
        sleep,
    )
    try:
        guard.run(pwm.init)
        if pins is None:
            pins = GpiodPins([config.motors.left_pin, config.motors.right_pin], config.gpio.chip)
    except BaseException:
        with contextlib.suppress(Exception):
            bus.close()
        raise
    m = config.motors
    hw = PiCarHardware(
        config=config,
        bus=bus,
        pwm=pwm,
        guard=guard,
        pins=pins,
        motors=RearMotors(
            pwm,
            pins,
            MotorSpec("left", m.left_channel, m.left_pin, m.left_forward_high),
            MotorSpec("right", m.right_channel, m.right_pin, m.right_forward_high),
        ),
        steering=Servo(pwm, _servo_spec("steering", config.steering)),
        pan=Servo(pwm, _servo_spec("pan", config.pan)),
        tilt=Servo(pwm, _servo_spec("tilt", config.tilt)),
    )
    try:
        for action in (hw.motors.stop, hw.steering.centre, hw.pan.centre, hw.tilt.centre):
            guard.run(action)
        # drive the direction lines now, so a GPIO problem shows at start-up, not mid-drive
        pins.set(m.left_pin, m.left_forward_high)
        pins.set(m.right_pin, m.right_forward_high)
    except BaseException:
        hw.close()
        raise
    return hw


class PiCarDrive:
    """Rear motors and steering servo (:class:`hardware.interfaces.Drive`) on opened hardware;
    :meth:`close` stops and releases the hardware (pins and bus)."""

    def __init__(
        self,
        hw: PiCarHardware,
        clock: Clock,
        *,
        on_close: Sequence[Callable[[], None]] = (),
    ) -> None:
        self.hw = hw
        self.config = hw.config
        self.pins = hw.pins
        self.guard = hw.guard
        self.motors = hw.motors
        self.steering = hw.steering
        self.clock = clock
        self._state = DriveState()
        self._closed = False
        self._halted: str | None = None
        self._on_close = list(on_close)
        self._lock = threading.RLock()

    def clamp(self, speed: float, steering: float) -> tuple[float, float]:
        lim_v, lim_g = self.config.speed.max_mps, self.config.steering.max_angle_rad
        if not (math.isfinite(speed) and math.isfinite(steering)):
            log.error("non-finite drive command (%r, %r): stopping", speed, steering)
            return 0.0, 0.0
        return min(lim_v, max(-lim_v, speed)), min(lim_g, max(-lim_g, steering))

    def apply(self, speed: float, steering: float) -> DriveState:
        with self._lock:
            if self._closed:
                raise DriveFault("the drive is closed; open the car again")
            if self._halted:
                raise DriveFault(f"the drive was halted by {self._halted}; the motors are off")
            if not (math.isfinite(speed) and math.isfinite(steering)):
                self.hw.stop()
                self._state = DriveState(0.0, 0.0, self.clock.now(), None)
                raise ValueError(
                    f"drive command must be finite, got speed={speed!r}, "
                    f"steering={steering!r}; the car has been stopped"
                )
            speed, steering = self.clamp(float(speed), float(steering))
            units = speed_to_units(speed, self.config.speed)
            servo_deg = steering_to_servo_deg(steering, self.config.steering)

            def act() -> None:
                self.steering.write(servo_deg)
                self.motors.set(units)

            try:
                self.guard.run(act)
            except BaseException as exc:
                stopped = self.hw.stop()
                if not isinstance(exc, Exception):  # KeyboardInterrupt, SystemExit: stopped
                    raise
                message = str(exc) if isinstance(exc, DriveFault) else f"drive failed: {exc}"
                message += STOPPED if stopped else NOT_STOPPED
                self._state = DriveState(0.0, 0.0, self.clock.now(), message)
                cause = exc.__cause__ if isinstance(exc, DriveFault) and exc.__cause__ else exc
                raise DriveFault(message) from cause
            if self._halted:  # a signal handler ran while the command was being written
                self.hw.stop()
                raise DriveFault(f"the drive was halted by {self._halted}; the motors are off")
            angle = self.steering.angle
            applied_steer = (
                0.0 if angle is None else servo_deg_to_steering(angle, self.config.steering)
            )
            self._state = DriveState(
                units_to_speed(units, self.config.speed), applied_steer, self.clock.now(), None
            )
            return self._state

    def halt(self, reason: str = "a stop signal") -> None:
        """Stop and refuse every later command (for signal handlers: once SIGINT/SIGTERM has
        arrived the car must not drive again, even if the program carries on for a while)."""
        self._halted = reason
        self.stop()

    def stop(self) -> None:
        """Motors off and steering centred. Never raises."""
        with self._lock:
            if self._closed:
                return
            self.hw.stop()
            self._state = DriveState(0.0, 0.0, self.clock.now(), self._state.fault)

    @property
    def state(self) -> DriveState:
        return self._state

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self.stop()
            self._closed = True
            for release in (*self._on_close, self.hw.release):
                try:
                    release()
                except Exception as exc:
                    log.debug("release on close failed: %s", exc)

    def __enter__(self) -> PiCarDrive:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class PiCarMount:
    """The pan/tilt head (:class:`hardware.interfaces.CameraMount`); a fault stops the car."""

    def __init__(self, hw: PiCarHardware, on_fault: Callable[[], None]) -> None:
        self.config = hw.config
        self.guard = hw.guard
        self.pan_servo = hw.pan
        self.tilt_servo = hw.tilt
        self._on_fault = on_fault

    def set_pan_tilt(self, pan: float, tilt: float) -> None:
        if not (math.isfinite(pan) and math.isfinite(tilt)):
            raise ValueError(f"pan and tilt must be finite, not ({pan!r}, {tilt!r})")
        pan_deg = mount_to_servo_deg(pan, self.config.pan)
        tilt_deg = mount_to_servo_deg(tilt, self.config.tilt)

        def act() -> None:
            self.pan_servo.write(pan_deg)
            self.tilt_servo.write(tilt_deg)

        try:
            self.guard.run(act)
        except DriveFault as exc:
            self._on_fault()
            raise DriveFault(f"{exc} (moving the camera){STOPPED}") from exc

    def rewrite(self) -> None:
        """Write the last angles again (after the chip was re-initialised); no retries here."""
        for servo in (self.pan_servo, self.tilt_servo):
            if servo.angle is not None:
                servo.write(servo.angle)

    @property
    def pan(self) -> float:
        a = self.pan_servo.angle
        return 0.0 if a is None else servo_deg_to_mount(a, self.config.pan)

    @property
    def tilt(self) -> float:
        a = self.tilt_servo.angle
        return 0.0 if a is None else servo_deg_to_mount(a, self.config.tilt)


# -- exit paths --------------------------------------------------------------------------------
def install_stop_handlers(
    stop: Callable[[], None], signals: Sequence[int] = (signal.SIGINT, signal.SIGTERM)
) -> Callable[[], None]:
    """Handlers that stop the car first, then do what the previous handler did (SIGINT:
    KeyboardInterrupt; SIGTERM: ``SystemExit(143)``, so ``finally`` blocks and ``atexit`` run).

    Returns a function that puts the previous handlers back. Only the main thread can install
    signal handlers; from another thread this logs a warning and does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        log.warning("stop handlers not installed: not in the main thread")
        return lambda: None
    previous: dict[int, Any] = {}

    def handler(signum: int, frame: Any) -> None:
        try:
            stop()
        finally:
            prev = previous.get(signum)
            if callable(prev):
                prev(signum, frame)
            elif prev != signal.SIG_IGN:
                if signum == signal.SIGINT:
                    raise KeyboardInterrupt
                raise SystemExit(128 + signum)

    for s in signals:
        previous[s] = signal.signal(s, handler)

    def uninstall() -> None:
        for s, prev in previous.items():
            if signal.getsignal(s) is handler:
                signal.signal(s, prev if prev is not None else signal.SIG_DFL)

    return uninstall


def install_car_stop_handlers(car: Car) -> Callable[[], None]:
    """:func:`install_stop_handlers` for a car: halts the drive (so it refuses later commands)
    where it can, else stops it. Returns the function that puts the old handlers back."""
    drive: Any = car.drive
    halt = getattr(drive, "halt", None)
    return install_stop_handlers(halt if callable(halt) else drive.stop)


def make_picar(
    config: CarConfig | None = None,
    *,
    bus: I2CBus | None = None,
    pins: OutputPins | None = None,
    capture_factory: CaptureFactory | None = None,
    camera: Camera | None = None,
    clock: Clock | None = None,
    sleep: Callable[[float], None] = time.sleep,
    register_atexit: bool = True,
) -> Car:
    """Open the real car: init the PCA9685, motors off, steering and camera centred, camera
    thread started. Raises :class:`DriveFault` (with a diagnosis) when the chip does not answer.
    Everything is injectable so the tests run it against the fakes."""
    config = config or CarConfig()
    clock = clock or SystemClock()
    hw = open_hardware(config, bus=bus, pins=pins, sleep=sleep)
    drive = PiCarDrive(hw, clock)
    try:
        mount = PiCarMount(hw, on_fault=drive.stop)
        hw.guard.on_reinit.append(mount.rewrite)
        mount.set_pan_tilt(0.0, 0.0)
        if camera is None:
            c = config.camera
            camera = ThreadedCamera(
                capture_factory or opencv_capture_factory(c.device, c.width, c.height, c.fps),
                clock=clock.now,
                buffer_frames=c.buffer_frames,
                stale_after_s=c.stale_after_s,
                reconnect_delay_s=c.reconnect_delay_s,
            )
    except BaseException:
        drive.close()
        raise
    if register_atexit:
        atexit.register(drive.stop)
        drive._on_close.append(lambda: atexit.unregister(drive.stop))
    return Car(
        drive=drive,
        mount=mount,
        camera=camera,
        clock=clock,
        geometry=config.geometry_for_estimator(),
        simulated=False,
    )


@contextlib.contextmanager
def picar_session(config: CarConfig | None = None, **inject: Any) -> Iterator[Car]:
    """``with picar_session(cfg) as car:`` - stop handlers installed, the car closed (motors
    off, steering centred, camera released) however the block ends."""
    car = make_picar(config, **inject)
    uninstall = install_car_stop_handlers(car)
    try:
        yield car
    finally:
        try:
            car.close()
        finally:
            uninstall()


def probe_picar(target: I2CBus | CarConfig | None = None, address: int | None = None) -> bool:
    """Is a PCA9685 answering? Reads MODE1 and PRE_SCALE (which the chip never holds below 3).

    ``target`` is a bus, or a car config (its bus is opened and closed again). Returns False
    when nothing answers; raises :class:`hardware.bus.BusUnavailableError` when the I2C device
    file itself is missing (I2C not enabled) so the caller can say so.
    """
    own = not hasattr(target, "read_byte_data")
    if own:
        cfg = target if isinstance(target, CarConfig) else CarConfig()
        bus: Any = SMBusI2C(cfg.i2c.bus)
        address = cfg.i2c.address if address is None else address
    else:
        bus = target
        address = 0x40 if address is None else address
    try:
        bus.read_byte_data(address, MODE1)
        prescale = bus.read_byte_data(address, PRE_SCALE)
    except OSError as exc:
        if own and exc.errno in (errno.ENOENT, errno.EACCES):
            raise
        log.debug("no PCA9685 at 0x%02x: %s", address, exc)
        return False
    finally:
        if own:
            with contextlib.suppress(Exception):
                bus.close()
    return prescale >= PRESCALE_MIN
