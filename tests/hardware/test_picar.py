"""The real car against the fakes: clamping, Errno 121 retries and faults, stop on every exit."""

from __future__ import annotations

import errno
import json
import math
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from hardware.config import CarConfig
from hardware.fakes import FakePCA9685Bus, NullCamera
from hardware.interfaces import Camera, CameraMount, Drive, DriveFault
from hardware.picar import (
    install_car_stop_handlers,
    install_stop_handlers,
    make_picar,
    picar_session,
    probe_picar,
)
from hardware.pins import FakePins, PinsUnavailableError

ROOT = Path(__file__).resolve().parents[2]
TICK = 102 / 25e6 * 1e6  # us at 60 Hz
STEER, PAN, TILT, LEFT, RIGHT = 0, 1, 2, 4, 5


def open_car(bus, pins, clock, config=None, **kw):
    return make_picar(
        config or CarConfig(),
        bus=bus,
        pins=pins,
        camera=NullCamera(),
        clock=clock,
        sleep=clock.sleep,
        register_atexit=False,
        **kw,
    )


def assert_stopped(bus: FakePCA9685Bus) -> None:
    """Motors off and steering centred, read back from the chip's registers."""
    assert bus.duty(LEFT) == 0.0 and bus.duty(RIGHT) == 0.0
    assert bus.pulse_us(STEER) == pytest.approx(1500.0, abs=TICK / 2)


def test_opened_car_is_stopped_and_centred(bus, pins, clock) -> None:
    car = open_car(bus, pins, clock)
    assert isinstance(car.drive, Drive) and isinstance(car.mount, CameraMount)
    assert isinstance(car.camera, Camera) and car.simulated is False
    assert_stopped(bus)
    assert bus.pulse_us(PAN) == pytest.approx(1500.0, abs=TICK / 2)
    assert bus.pulse_us(TILT) == pytest.approx(1500.0, abs=TICK / 2)
    assert car.geometry.wheelbase == CarConfig().geometry.wheelbase_m
    car.close()


def test_apply_converts_and_clamps(bus, pins, clock) -> None:
    car = open_car(bus, pins, clock)
    state = car.drive.apply(0.2, 0.3)
    # 0.2 m/s -> 10 + 0.2 / 0.005 = 50 units -> OFF = 2048; left 0.3 rad -> 90 - 17.19 deg
    assert bus.counts(LEFT)[1] == bus.counts(RIGHT)[1] == round(50 * 4095 / 100)
    assert pins.levels == {17: True, 27: True}
    assert bus.pulse_us(STEER) == pytest.approx(600 + 10 * (90 - math.degrees(0.3)), abs=TICK / 2)
    assert state.speed == pytest.approx(0.2) and state.steering == pytest.approx(0.3, abs=1e-3)
    assert state.fault is None and state.stamp == clock.now()
    state = car.drive.apply(-5.0, -2.0)  # beyond the limits: 0.3 m/s and 0.6 rad
    assert state.speed == pytest.approx(-0.3) and state.steering == pytest.approx(-0.6, abs=1e-3)
    assert pins.levels == {17: False, 27: False}
    assert bus.counts(LEFT)[1] == round(70 * 4095 / 100)
    assert car.drive.state == state
    with pytest.raises(ValueError, match="must be finite"):  # bad data: stop, then refuse
        car.drive.apply(float("nan"), 0.1)
    assert car.drive.state.speed == 0.0
    assert_stopped(bus)
    car.close()


def test_camera_mount_pan_tilt(bus, pins, clock) -> None:
    car = open_car(bus, pins, clock)
    car.mount.set_pan_tilt(math.radians(40), math.radians(-15))
    assert bus.pulse_us(PAN) == pytest.approx(600 + 10 * 130, abs=TICK / 2)
    assert bus.pulse_us(TILT) == pytest.approx(600 + 10 * 75, abs=TICK / 2)
    assert car.mount.pan == pytest.approx(math.radians(40))
    car.mount.set_pan_tilt(math.radians(120), 0.0)  # clamped at the servo's 180 deg
    assert car.mount.pan == pytest.approx(math.radians(90))
    car.close()


def test_errno_121_is_retried(bus, pins, clock) -> None:
    car = open_car(bus, pins, clock)
    bus.fail_next(3)  # i2c.retries = 3: the fourth attempt goes through
    state = car.drive.apply(0.15, 0.0)
    assert state.fault is None
    assert bus.duty(LEFT) > 0
    car.close()


def test_persistent_errno_121_faults_with_the_motors_stopped(bus, pins, clock) -> None:
    car = open_car(bus, pins, clock)
    car.drive.apply(0.25, 0.2)
    assert bus.duty(LEFT) > 0
    bus.fail_next(4)  # 1 + 3 retries all fail; the stop that follows gets through
    with pytest.raises(DriveFault) as info:
        car.drive.apply(0.25, 0.2)
    message = str(info.value)
    for words in ("I2C error 121", "PCA9685 at 0x40", "flat battery", "loose HAT", "stopped"):
        assert words in message
    assert_stopped(bus)
    assert car.drive.state.fault == message and car.drive.state.speed == 0.0
    assert isinstance(info.value.__cause__, OSError) and info.value.__cause__.errno == 121
    # the next command works again (battery swapped, HAT re-seated)
    assert car.drive.apply(0.1, 0.0).fault is None
    car.close()


def test_brown_out_reinitialises_and_restores_the_camera_head(bus, pins, clock) -> None:
    car = open_car(bus, pins, clock)
    car.mount.set_pan_tilt(0.3, 0.1)
    pan_us = bus.pulse_us(PAN)
    car.drive.apply(0.2, 0.0)
    bus.power_off()
    with pytest.raises(DriveFault, match="switch the car off"):
        car.drive.apply(0.2, 0.0)  # the stop could not get through either: it says so
    bus.power_on()  # the chip comes back in its power-up state: asleep, outputs off
    assert bus.pulses_us().sum() == 0.0
    car.drive.apply(0.2, 0.0)
    assert bus.prescale == 101 and bus.outputs_running()
    assert bus.duty(LEFT) > 0
    assert bus.pulse_us(PAN) == pytest.approx(pan_us)  # the mount wrote its angles again
    car.close()


def test_exception_mid_step_ends_with_the_motors_stopped(bus, pins, clock) -> None:
    car = open_car(bus, pins, clock)
    car.drive.apply(0.2, 0.0)
    pins.fail_with = RuntimeError("GPIO line busy")  # fails after the steering was written
    with pytest.raises(DriveFault, match="GPIO line busy") as info:
        car.drive.apply(-0.2, 0.3)
    assert "stopped" in str(info.value)
    assert_stopped(bus)


def test_session_stops_when_the_body_raises(bus, pins, clock) -> None:
    camera = NullCamera()
    with (
        pytest.raises(ZeroDivisionError),
        picar_session(
            CarConfig(),
            bus=bus,
            pins=pins,
            camera=camera,
            clock=clock,
            sleep=clock.sleep,
            register_atexit=False,
        ) as car,
    ):
        car.drive.apply(0.3, -0.5)
        assert bus.duty(LEFT) > 0
        _ = 1 / 0
    assert_stopped(bus)
    assert pins.closed and bus.closed and camera.closed
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # handlers put back


def test_close_is_idempotent_and_final(bus, pins, clock) -> None:
    car = open_car(bus, pins, clock)
    car.drive.apply(0.2, 0.0)
    car.close()
    assert_stopped(bus)
    car.close()
    car.drive.stop()  # never raises
    with pytest.raises(DriveFault, match="closed"):
        car.drive.apply(0.1, 0.0)


@pytest.mark.parametrize(
    ("signum", "exc"), [(signal.SIGTERM, SystemExit), (signal.SIGINT, KeyboardInterrupt)]
)
def test_installed_handler_stops_then_exits(bus, pins, clock, signum, exc) -> None:
    car = open_car(bus, pins, clock)
    uninstall = install_stop_handlers(car.drive.stop)
    try:
        car.drive.apply(0.3, 0.4)
        handler = signal.getsignal(signum)
        assert callable(handler), handler  # the car's handler, not SIG_DFL / SIG_IGN
        with pytest.raises(exc) as info:
            handler(signum, None)
        assert_stopped(bus)
        if exc is SystemExit:
            assert info.value.code == 128 + signal.SIGTERM
    finally:
        uninstall()
        car.close()
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


CHILD = r"""
import atexit, json, sys, time
from hardware.config import CarConfig
from hardware.fakes import FakeClock, FakePCA9685Bus, NullCamera
from hardware.picar import install_car_stop_handlers, make_picar
from hardware.pins import FakePins

clock = FakeClock()
bus = FakePCA9685Bus(clock=clock)
pins = FakePins([17, 27])
# registered first, so it runs last: reports what the chip outputs when the process ends
atexit.register(lambda: print(json.dumps([bus.duty(4), bus.duty(5), bus.pulse_us(0)]), flush=True))
car = make_picar(CarConfig(), bus=bus, pins=pins, camera=NullCamera(), clock=clock,
                 sleep=clock.sleep)
if sys.argv[1] == "signal":
    install_car_stop_handlers(car)
car.drive.apply(0.3, 0.5)
print("driving", flush=True)
if sys.argv[1] == "signal":
    while True:
        time.sleep(0.05)
# "exit": fall off the end without closing the car; atexit must stop it
"""


def run_child(mode: str) -> tuple[int, list[float]]:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, mode], cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True
    )
    watchdog = threading.Timer(60.0, proc.kill)  # a hung child fails the test, not the suite
    watchdog.start()
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "driving"
        if mode == "signal":
            proc.send_signal(signal.SIGTERM)
        out = proc.stdout.read()
        proc.wait()
    finally:
        watchdog.cancel()
        if proc.poll() is None:
            proc.kill()
    return proc.returncode, json.loads(out.strip().splitlines()[-1])


def test_sigterm_to_a_driving_process_stops_the_car() -> None:
    code, (left, right, steer_us) = run_child("signal")
    assert code == 128 + signal.SIGTERM
    assert left == right == 0.0
    assert steer_us == pytest.approx(1500.0, abs=TICK / 2)


def test_exit_without_close_stops_the_car_through_atexit() -> None:
    code, (left, right, steer_us) = run_child("exit")
    assert code == 0
    assert left == right == 0.0
    assert steer_us == pytest.approx(1500.0, abs=TICK / 2)


def test_probe(bus, clock) -> None:
    assert probe_picar(bus) is True
    assert probe_picar(FakePCA9685Bus(address=0x41, clock=clock)) is False
    bus.power_off()
    assert probe_picar(bus) is False


def test_make_picar_without_a_chip_says_what_to_check(clock) -> None:
    bus = FakePCA9685Bus(clock=clock)
    bus.power_off()
    with pytest.raises(DriveFault, match="I2C error 121.*flat battery"):
        open_car(bus, FakePins([17, 27]), clock)
    assert bus.closed


def test_missing_gpio_fails_at_start_up_with_the_motors_off(bus, clock) -> None:
    pins = FakePins([17, 27])
    pins.fail_with = PinsUnavailableError("the gpiod package is missing")
    with pytest.raises(PinsUnavailableError, match="gpiod"):
        open_car(bus, pins, clock)
    assert bus.duty(LEFT) == bus.duty(RIGHT) == 0.0
    assert bus.closed and pins.closed


def test_other_errnos_get_their_own_hint(bus, pins, clock) -> None:
    car = open_car(bus, pins, clock)
    bus.fail_next(4, errno.ETIMEDOUT)
    with pytest.raises(DriveFault, match="I2C error 110.*brown-out"):
        car.drive.apply(0.1, 0.0)
    assert_stopped(bus)
    car.close()


def test_keyboard_interrupt_mid_step_stops_and_propagates(bus, pins, clock) -> None:
    car = open_car(bus, pins, clock)
    car.drive.apply(0.2, 0.0)
    pins.fail_with = KeyboardInterrupt()
    with pytest.raises(KeyboardInterrupt):
        car.drive.apply(-0.2, 0.0)
    assert_stopped(bus)
    pins.fail_with = None
    car.close()


def test_signal_landing_mid_command_leaves_the_car_stopped(bus, pins, clock) -> None:
    car = open_car(bus, pins, clock)
    seen = []
    old = signal.signal(signal.SIGTERM, lambda signum, frame: seen.append(signum))
    uninstall = install_car_stop_handlers(car)  # chains to the program's handler, which returns
    try:
        original = pins.set

        def set_then_signal(line: int, value: bool) -> None:
            original(line, value)
            if line == 27:  # between the right motor's direction pin and its PWM write
                handler = signal.getsignal(signal.SIGTERM)
                assert callable(handler), handler
                handler(signal.SIGTERM, None)

        pins.set = set_then_signal
        with pytest.raises(DriveFault, match="halted"):
            car.drive.apply(0.3, 0.2)
        assert seen == [signal.SIGTERM]
        assert_stopped(bus)
        pins.set = original
        with pytest.raises(DriveFault, match="halted"):
            car.drive.apply(0.1, 0.0)  # it stays halted
        assert_stopped(bus)
    finally:
        uninstall()
        signal.signal(signal.SIGTERM, old)
        car.close()
