"""``picar-slam hw check`` and ``picar-slam calibrate-car``: the real car's commands.

Both take their hardware through :func:`run_hw_check` / :func:`run_calibration`, which the tests
call with the fakes (``hw check --fake`` runs against them too, to show what it does).
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import functools
import glob
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from hardware.bus import BusUnavailableError, I2CBus, SMBusI2C, bus_path
from hardware.calibration import (
    CircleRun,
    StraightRun,
    fit_speed,
    fit_steering,
    mount_to_servo_deg,
)
from hardware.capture import CaptureFactory, opencv_capture_factory
from hardware.config import (
    CarConfig,
    ConfigError,
    default_config_path,
    load_car_config,
    save_config,
    steering_reach_rad,
    top_speed_mps,
)
from hardware.interfaces import DriveFault
from hardware.pca9685 import MODE1, PRE_SCALE
from hardware.picar import PiCarHardware, i2c_fault_message, open_hardware
from hardware.pins import GpiodPins, OutputPins, PinsUnavailableError

PCF8591_ADDRESS = 0x48
Say = Callable[[str], None]
Ask = Callable[[str], str]


def add_commands(sub: argparse._SubParsersAction) -> None:
    hw = sub.add_parser("hw", help="the real PiCar-V's hardware (hw check)")
    hw_sub = hw.add_subparsers(dest="hw_command", metavar="HW_COMMAND")
    hw.set_defaults(func=lambda _args: _help(hw))
    check = hw_sub.add_parser(
        "check",
        help="find the I2C bus and the PCA9685, wiggle each servo, pulse each motor",
        description="Finds the I2C bus and the PCA9685, reports battery-related failures, "
        "wiggles the steering, pan and tilt servos and pulses each rear motor briefly "
        "(lift the rear wheels off the ground first).",
    )
    check.add_argument("--config", help=f"car config (default: {default_config_path()})")
    check.add_argument("--no-move", action="store_true", help="only find the chip and camera")
    check.add_argument("--no-camera", action="store_true", help="skip the camera")
    check.add_argument("--yes", action="store_true", help="do not ask before the motors run")
    check.add_argument(
        "--fake", action="store_true", help="run against the simulated chip (no car needed)"
    )
    check.set_defaults(func=_hw_check_command)

    cal = sub.add_parser(
        "calibrate-car",
        help="measure speed per motor unit, steering and camera mounting; write the car config",
        description="Walks you through measuring the car: timed straight lines (metres per "
        "second per motor unit and the dead band), full-lock circles (front-wheel angle per "
        "servo degree, with the wheelbase) and the camera mounting, then writes the config.",
    )
    cal.add_argument("--config", help="start from this config (default: the default file)")
    cal.add_argument("--out", help=f"where to write (default: {default_config_path()})")
    cal.add_argument("--vendor-config", help="import SunFounder's picar 'config' file first")
    cal.add_argument(
        "--units", default="40,70", help="motor settings for the straight lines (default 40,70)"
    )
    cal.add_argument("--seconds", type=float, default=2.0, help="straight-line duration")
    cal.add_argument(
        "--no-drive",
        action="store_true",
        help="do not drive the car: enter measurements you made another way",
    )
    cal.add_argument("--fake", action="store_true", help="drive the simulated chip")
    cal.set_defaults(func=_calibrate_command)


def _help(parser: argparse.ArgumentParser) -> int:
    parser.print_help(sys.stderr)
    return 2


# -- hw check ----------------------------------------------------------------------------------
def _fake_hardware(cfg: CarConfig) -> tuple[I2CBus, OutputPins, Callable[[float], None]]:
    from hardware.fakes import FakeClock, FakePCA9685Bus
    from hardware.pins import FakePins

    clock = FakeClock()
    pins = FakePins([cfg.motors.left_pin, cfg.motors.right_pin])
    return FakePCA9685Bus(address=cfg.i2c.address, clock=clock), pins, clock.sleep


def _load(path: str | None, say: Say) -> CarConfig | None:
    try:
        cfg = load_car_config(path)
    except ConfigError as exc:
        say(f"FAIL  car config: {exc}")
        return None
    if not path and not default_config_path().exists():
        say("note  no car config file: using the defaults (run `picar-slam calibrate-car`)")
    return cfg


def _hw_check_command(args: argparse.Namespace) -> int:
    cfg = _load(args.config, print)
    if cfg is None:
        return 2
    bus = pins = None
    sleep: Callable[[float], None] = time.sleep
    if args.fake:
        bus, pins, sleep = _fake_hardware(cfg)
        print("note  --fake: a simulated PCA9685 and GPIO lines; nothing moves")
    capture = None
    if not args.no_camera and not args.fake:
        c = cfg.camera
        capture = opencv_capture_factory(c.device, c.width, c.height, c.fps)
    return run_hw_check(
        cfg,
        bus=bus,
        pins=pins,
        capture_factory=capture,
        move=not args.no_move,
        confirm=None if args.yes else _confirm,
        say=print,
        sleep=sleep,
    )


def _confirm(question: str) -> bool:
    try:
        return input(f"{question} [y/N] ").strip().lower() in ("y", "yes")
    except EOFError:
        return False


def _probe(bus: I2CBus, address: int) -> OSError | None:
    try:
        bus.read_byte_data(address, MODE1)
    except OSError as exc:
        return exc
    return None


def run_hw_check(
    cfg: CarConfig,
    *,
    bus: I2CBus | None = None,
    pins: OutputPins | None = None,
    capture_factory: CaptureFactory | None = None,
    move: bool = True,
    confirm: Callable[[str], bool] | None = None,
    say: Say = print,
    sleep: Callable[[float], None] = time.sleep,
    dwell_s: float = 0.4,
) -> int:
    """0 when everything answered, 1 when something failed, 2 when the bus is missing."""
    address = cfg.i2c.address
    where = bus_path(cfg.i2c.bus)
    real_bus = bus is None
    if bus is None:
        bus = SMBusI2C(cfg.i2c.bus)
    # 1. the bus and the chip
    err = _probe(bus, address)
    if isinstance(err, BusUnavailableError) or (real_bus and err and err.errno == errno.ENOENT):
        others = sorted(glob.glob("/dev/i2c-*"))
        say(f"FAIL  I2C bus: {err}")
        say(f"      I2C buses present: {', '.join(others) if others else 'none'}")
        return 2
    if err is not None:
        adc = _probe(bus, PCF8591_ADDRESS)
        say(f"FAIL  PCA9685: {i2c_fault_message(err, address, cfg.i2c.bus, 1)}")
        if adc is None:
            say(
                f"      the board's ADC answers at 0x{PCF8591_ADDRESS:02x} but the PCA9685 does "
                "not: check i2c.address in the car config"
            )
        else:
            say("      nothing on the HAT answers: the HAT has no power or is not seated")
        with contextlib.suppress(Exception):
            bus.close()
        return 1
    say(f"ok    I2C bus {where}: a device answers at 0x{address:02x}")
    try:
        hw = open_hardware(cfg, bus=bus, pins=pins, sleep=sleep)
    except DriveFault as exc:
        say(f"FAIL  PCA9685 init: {exc}")
        return 1
    except PinsUnavailableError as exc:
        say(f"FAIL  GPIO: {exc}")
        return 1
    m = cfg.motors
    chip = "fake" if not isinstance(hw.pins, GpiodPins) else hw.pins.chip
    say(f"ok    GPIO: direction lines BCM {m.left_pin} and {m.right_pin} on {chip}")
    failures = 0
    try:
        prescale = hw.guard.run(lambda: bus.read_byte_data(address, PRE_SCALE))
        mode1 = hw.guard.run(lambda: bus.read_byte_data(address, MODE1))
        if prescale != hw.pwm.prescale:
            say(
                f"FAIL  PCA9685 holds prescale {prescale}, not {hw.pwm.prescale}: the chip did "
                "not take the settings (another program may be driving it)"
            )
            failures += 1
        else:
            say(
                f"ok    PCA9685 at 0x{address:02x}: prescale {prescale} "
                f"({hw.pwm.frequency_hz:.2f} Hz), MODE1 0x{mode1:02x}"
            )
        if move:
            failures += _wiggle_servos(hw, say, sleep, dwell_s)
            if confirm is None or confirm(
                "The rear motors will run briefly. Are the rear wheels off the ground?"
            ):
                failures += _pulse_motors(hw, say, sleep, dwell_s)
            else:
                say("skip  motors (not confirmed)")
    except DriveFault as exc:
        say(f"FAIL  {exc}")
        failures += 1
    finally:
        hw.close()
    if capture_factory is not None:
        failures += _check_camera(cfg, capture_factory, say, sleep)
    say("all checks passed" if not failures else f"{failures} check(s) failed")
    return 0 if not failures else 1


def _wiggle_servos(
    hw: PiCarHardware, say: Say, sleep: Callable[[float], None], dwell: float
) -> int:
    cfg = hw.config
    plans = [
        (
            "steering",
            hw.steering,
            cfg.steering.channel,
            (cfg.steering.min_deg, cfg.steering.max_deg),
        ),
        (
            "pan",
            hw.pan,
            cfg.pan.channel,
            (
                mount_to_servo_deg(math.radians(30), cfg.pan),
                mount_to_servo_deg(math.radians(-30), cfg.pan),
            ),
        ),
        (
            "tilt",
            hw.tilt,
            cfg.tilt.channel,
            (
                mount_to_servo_deg(math.radians(20), cfg.tilt),
                mount_to_servo_deg(math.radians(-20), cfg.tilt),
            ),
        ),
    ]
    for name, servo, channel, extremes in plans:
        centre = servo.spec.centre_deg
        angles = [centre, *extremes, centre]

        def wiggle(servo=servo, angles=angles) -> list[float]:
            applied = []
            for a in angles:
                applied.append(servo.write(a))
                sleep(dwell)
            return applied

        applied = hw.guard.run(wiggle)
        path = " -> ".join(f"{a:.0f}" for a in applied)
        say(f"ok    {name} servo (channel {channel}): {path} deg - did it move and come back?")
    return 0


def _pulse_motors(hw: PiCarHardware, say: Say, sleep: Callable[[float], None], dwell: float) -> int:
    m = hw.config.motors
    units = min(100.0, hw.config.speed.dead_band_units + 30.0)
    for name, motor, channel, pin, key in (
        ("left", hw.motors.left, m.left_channel, m.left_pin, "left_forward_high"),
        ("right", hw.motors.right, m.right_channel, m.right_pin, "right_forward_high"),
    ):
        # each write guarded on its own: a retried write must not run the pulse again
        try:
            hw.guard.run(functools.partial(motor.set, units))
            sleep(dwell)
            hw.guard.run(motor.stop)
            sleep(dwell / 2)
            hw.guard.run(functools.partial(motor.set, -units))
            sleep(dwell)
        finally:
            hw.guard.run(motor.stop)
        say(
            f"ok    {name} motor (channel {channel}, BCM {pin}): forward, then backward at "
            f"{units:.0f} units - if it turned backward first, flip motors.{key}"
        )
    return 0


def _check_camera(
    cfg: CarConfig, factory: CaptureFactory, say: Say, sleep: Callable[[float], None]
) -> int:
    try:
        cap = factory()
    except Exception as exc:
        say(f"FAIL  camera {cfg.camera.device!r}: {exc}")
        return 1
    try:
        if not cap.isOpened():
            say(
                f"FAIL  camera {cfg.camera.device!r} does not open: check the USB cable and "
                "`ls /dev/video*`; stop other programs using it (the vendor's mjpg-streamer)"
            )
            return 1
        for _ in range(20):
            ok, image = cap.read()
            if ok and image is not None:
                h, w = image.shape[:2]
                note = (
                    ""
                    if (w, h) == (cfg.camera.width, cfg.camera.height)
                    else (f" (asked for {cfg.camera.width}x{cfg.camera.height})")
                )
                say(f"ok    camera {cfg.camera.device!r}: {w}x{h} frames{note}")
                return 0
            sleep(0.05)
        say(f"FAIL  camera {cfg.camera.device!r} opens but gives no frames: replug it")
        return 1
    finally:
        with contextlib.suppress(Exception):
            cap.release()


# -- calibrate-car -----------------------------------------------------------------------------
def _calibrate_command(args: argparse.Namespace) -> int:
    try:
        cfg = load_car_config(args.config)
        if args.vendor_config:
            from hardware.vendor import apply_vendor_calibration, load_vendor_config

            cfg = apply_vendor_calibration(cfg, load_vendor_config(args.vendor_config))
            print(f"imported the vendor calibration from {args.vendor_config}")
        units = [float(u) for u in args.units.split(",") if u.strip()]
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else default_config_path()
    hw = None
    sleep: Callable[[float], None] = time.sleep
    if not args.no_drive:
        bus = pins = None
        if args.fake:
            bus, pins, sleep = _fake_hardware(cfg)
        try:
            hw = open_hardware(cfg, bus=bus, pins=pins, sleep=sleep)
        except (DriveFault, PinsUnavailableError, BusUnavailableError) as exc:
            print(f"error: {exc}\n(use --no-drive to enter measurements by hand)", file=sys.stderr)
            return 1
    try:
        new = run_calibration(
            cfg, hw=hw, ask=input, say=print, units=units, seconds=args.seconds, sleep=sleep
        )
    except (KeyboardInterrupt, EOFError):
        print("\ncalibration abandoned; nothing written")
        return 130
    except (ValueError, DriveFault) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    finally:
        if hw is not None:
            hw.close()
    save_config(new, out, header="picar-slam car config, written by `picar-slam calibrate-car`")
    print(f"wrote {out}")
    return 0


def _ask_float(
    ask: Ask, say: Say, prompt: str, default: float | None = None, minimum: str = "positive"
) -> float:
    """Ask until the answer is a finite number; ``minimum``: "positive", "zero" (>= 0), "any"."""
    suffix = f" [{default:g}]" if default is not None else ""
    while True:
        text = ask(f"{prompt}{suffix}: ").strip()
        if not text and default is not None:
            return default
        try:
            value = float(text)
        except ValueError:
            say(f"  '{text}' is not a number; try again")
            continue
        if not math.isfinite(value):
            say("  a finite number, please")
        elif minimum == "positive" and value <= 0:
            say("  a positive number, please")
        elif minimum == "zero" and value < 0:
            say("  zero or more, please")
        else:
            return value


def run_calibration(
    cfg: CarConfig,
    *,
    hw: PiCarHardware | None,
    ask: Ask,
    say: Say,
    units: Sequence[float] = (40.0, 70.0),
    seconds: float = 2.0,
    sleep: Callable[[float], None] = time.sleep,
) -> CarConfig:
    """The interactive walk-through; returns the new config (the caller writes it). With
    ``hw`` None the owner enters measurements made another way (durations included)."""
    say("1. Speed: timed straight lines. Mark the start, give the car 2-3 m of floor ahead.")
    runs = []
    for u in units:
        if hw is not None:
            ask(
                f"   Place the car at the mark; press Enter to drive at {u:g} units for "
                f"{seconds:g} s "
            )
            _drive_straight(hw, u, seconds, sleep)
            duration = seconds
        else:
            duration = _ask_float(ask, say, f"   run at {u:g} units: how long did it drive (s)")
        distance = _ask_float(ask, say, "   how far did it go, in metres", minimum="zero")
        runs.append(StraightRun(u, distance, duration))
    speed = fit_speed(runs)
    say(
        f"   -> {speed.mps_per_unit:.5f} m/s per unit above a dead band of "
        f"{speed.dead_band_units:.1f} units (rms residual {speed.rms_residual_mps:.3f} m/s)"
    )

    say("2. Steering: measure the car, then drive full-lock circles.")
    wheelbase = _ask_float(
        ask, say, "   wheelbase, rear axle to front axle (m)", cfg.geometry.wheelbase_m
    )
    track = _ask_float(ask, say, "   rear track, between the rear wheels' centres (m)", 0.12)
    st = cfg.steering
    circles = []
    for side, target in (
        ("left", _lock_deg(cfg, left=True)),
        ("right", _lock_deg(cfg, left=False)),
    ):
        deflection = abs(target - st.centre_deg)
        if hw is not None:
            ask(
                f"   Give the car 2 m of clear floor. Press Enter: it turns full {side} and "
                "drives slowly; press Enter again once it has drawn a whole circle "
            )
            _drive_circle(hw, target, cfg, ask)
        diameter = _ask_float(
            ask, say, f"   diameter of the circle the OUTER rear wheel drew ({side}, m)"
        )
        circles.append(CircleRun(deflection, diameter))
    steer = fit_steering(wheelbase, track, circles)
    angles = ", ".join(f"{math.degrees(a):.1f}" for a in steer.lock_angles_rad)
    say(
        f"   -> full lock {angles} deg of front-wheel angle, {steer.wheel_per_servo:.3f} "
        "wheel degrees per servo degree"
    )

    say(
        "3. Camera mounting: the pan/tilt pivot from the rear-axle centre (x forward, y left, "
        "z up from the floor) and the lens in front of the pivot."
    )
    m = cfg.camera_mount
    x = _ask_float(ask, say, "   x (m)", m.x, minimum="any")
    y = _ask_float(ask, say, "   y (m)", m.y, minimum="any")
    z = _ask_float(ask, say, "   z (m)", m.z)
    lens = _ask_float(ask, say, "   lens offset (m)", m.lens_offset, minimum="any")

    top = top_speed_mps(speed.mps_per_unit, speed.dead_band_units)
    reach = steering_reach_rad(st, steer.wheel_per_servo)
    new = cfg.replace(
        "speed",
        mps_per_unit=speed.mps_per_unit,
        dead_band_units=speed.dead_band_units,
        max_mps=min(cfg.speed.max_mps, 0.9 * top),
    )
    new = new.replace(
        "steering",
        wheel_per_servo=steer.wheel_per_servo,
        max_angle_rad=0.95 * min(steer.max_angle_rad, reach),
    )
    new = new.replace("geometry", wheelbase_m=wheelbase)
    return new.replace("camera_mount", x=x, y=y, z=z, lens_offset=lens)


def _lock_deg(cfg: CarConfig, left: bool) -> float:
    st = cfg.steering
    lower = left != st.positive_is_higher
    return st.min_deg if lower else st.max_deg


def _drive_straight(
    hw: PiCarHardware, units: float, seconds: float, sleep: Callable[[float], None]
) -> None:
    """One timed run. Each write goes through the guard on its own: a retried write must not
    drive the whole run again (the measured distance would be wrong, the car twice as far)."""
    try:
        hw.guard.run(hw.steering.centre)
        hw.guard.run(lambda: hw.motors.set(units))
        sleep(seconds)
    finally:
        hw.guard.run(hw.motors.stop)


def _drive_circle(hw: PiCarHardware, servo_deg: float, cfg: CarConfig, ask: Ask) -> None:
    units = min(100.0, cfg.speed.dead_band_units + 20.0)
    try:
        hw.guard.run(lambda: hw.steering.write(servo_deg))
        hw.guard.run(lambda: hw.motors.set(units))
        ask("   ... press Enter to stop ")
    finally:
        hw.stop()
