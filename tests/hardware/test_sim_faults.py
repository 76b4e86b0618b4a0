"""The simulated car's fault seams the fault benchmark uses: an I2C error as the real drive
reports it, and a camera stall (a read that blocks, no frames) that the staleness watch can
still see without blocking."""

from __future__ import annotations

import threading
import time

import pytest

from hardware.interfaces import DriveFault
from hardware.sim.car import make_sim_car
from hardware.sim.config import SimConfig
from hardware.sim.world import default_world
from tests.simparts import sim_camera, sim_clock, sim_drive


def test_an_i2c_error_is_the_real_drives_fault_with_the_motors_stopped() -> None:
    car = make_sim_car(default_world(), SimConfig().noiseless(), realtime=False)
    car.drive.apply(0.2, 0.0)
    sim_drive(car).inject_i2c_error()
    fault = car.drive.state.fault
    assert fault is not None and fault.startswith("I2C error 121 (Remote I/O error)")
    assert "PCA9685 at 0x40" in fault and "battery" in fault and "i2cdetect -y 1" in fault
    assert car.drive.state.speed == 0.0
    with pytest.raises(DriveFault, match="I2C error 121"):
        car.drive.apply(0.2, 0.0)
    sim_drive(car).clear_fault()
    assert car.drive.apply(0.2, 0.0).fault is None


def test_a_stalled_camera_blocks_its_reads_but_not_its_staleness() -> None:
    car = make_sim_car(default_world(), SimConfig(camera_fps=20.0), realtime=True)
    cam = sim_camera(car)
    time.sleep(0.2)
    since = car.clock.now()
    cam.stall(0.6)
    time.sleep(0.35)
    t = time.monotonic()
    assert cam.staleness() >= 0.3 and time.monotonic() - t < 0.05, "seen, and never blocks"
    frames = cam.frames_since(since - 1.0)
    took = time.monotonic() - t
    assert took >= 0.15, f"the read returned after {took:.2f} s, before the stall ended"
    assert all(not since <= f.stamp < since + 0.6 for f in frames), "no frames from the stall"


def test_resume_ends_a_stall_for_a_blocked_reader() -> None:
    car = make_sim_car(default_world(), SimConfig(camera_fps=20.0), realtime=True)
    cam = sim_camera(car)
    cam.stall(30.0)
    done = threading.Event()

    def read() -> None:
        cam.recipes_since(0.0)
        done.set()

    threading.Thread(target=read, daemon=True).start()
    assert not done.wait(0.2), "blocked while stalled"
    cam.resume()
    assert done.wait(2.0), "the reader is let go"
    time.sleep(0.1)
    assert cam.frames_since(car.clock.now() - 0.1), "frames again"


def test_a_stall_on_a_fast_clock_is_a_drop() -> None:
    car = make_sim_car(default_world(), SimConfig(camera_fps=20.0), realtime=False)
    clock, cam = sim_clock(car), sim_camera(car)
    clock.advance(1.0)
    cam.stall(0.5)
    clock.advance(0.45)
    t = time.monotonic()
    assert cam.frames_since(1.0) == [] and cam.staleness() >= 0.45
    assert time.monotonic() - t < 0.1, "nothing blocks on a clock only the loop moves"
    with pytest.raises(ValueError, match="stall duration"):
        cam.stall(0.0)
