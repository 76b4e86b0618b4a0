"""The simulated clock: fast mode never waits on the wall clock; real time does."""

from __future__ import annotations

import asyncio
import time

import pytest

from hardware.interfaces import Clock
from hardware.sim.car import make_sim_car
from hardware.sim.clock import SimClock
from hardware.sim.config import SimConfig
from hardware.sim.world import default_world
from tests.simparts import sim_truth


def test_is_a_clock() -> None:
    assert isinstance(SimClock(), Clock) and isinstance(SimClock(realtime=False), Clock)


def test_fast_mode_runs_many_steps_without_waiting() -> None:
    clock = SimClock(realtime=False)

    async def loop(n: int) -> None:
        for k in range(1, n + 1):
            await clock.sleep_until(k * 0.5)

    wall = time.monotonic()
    asyncio.run(loop(20_000))
    elapsed = time.monotonic() - wall
    assert clock.now() == 10_000.0
    # 10 000 simulated seconds; a waiting clock would take hours. A generous bound.
    assert elapsed < 10.0


def test_fast_mode_sleep_into_the_past_keeps_time_and_yields() -> None:
    clock = SimClock(realtime=False, start=5.0)
    order: list[str] = []

    async def other() -> None:
        order.append("other")

    async def main() -> None:
        task = asyncio.create_task(other())
        await clock.sleep_until(1.0)  # in the past: no time change, but the loop runs others
        order.append("after")
        await task

    asyncio.run(main())
    assert clock.now() == 5.0 and order == ["other", "after"]
    assert clock.advance(0.25) == 5.25
    with pytest.raises(ValueError):
        clock.advance(-1.0)


def test_realtime_mode_waits_for_the_deadline() -> None:
    clock = SimClock(realtime=True)

    async def main() -> tuple[float, float]:
        target = clock.now() + 0.05
        wall = time.monotonic()
        await clock.sleep_until(target)
        return time.monotonic() - wall, clock.now() - target

    waited, late = asyncio.run(main())
    assert waited >= 0.045 and late >= 0.0
    with pytest.raises(RuntimeError):
        clock.advance(1.0)


def test_fast_sim_car_loop_of_many_steps() -> None:
    """A 0.5 s loop of 400 steps (200 s simulated) against the car in fast mode: the physics
    follows the clock lazily and the frames are there each step (blank, not rendered)."""
    car = make_sim_car(default_world(), SimConfig(render_frames=False), realtime=False, seed=2)

    async def loop() -> int:
        n_frames = 0
        t_prev = car.clock.now()
        for k in range(1, 401):
            car.drive.apply(0.2, 0.173)
            await car.clock.sleep_until(k * 0.5)
            n_frames += len(car.camera.frames_since(t_prev))
            t_prev = car.clock.now()
        return n_frames

    n = asyncio.run(loop())
    assert n == 400 * 20
    assert car.clock.now() == 200.0
    assert sim_truth(car).distance == pytest.approx(200.0 * 0.2 * 1.03, rel=0.02)
    assert car.drive.state.fault is None  # the circle stays clear of the stands


def test_realtime_car_follows_the_wall_clock() -> None:
    car = make_sim_car(
        default_world(), SimConfig(render_frames=False).ideal(), realtime=True, seed=0
    )

    async def main() -> None:
        car.drive.apply(0.2, 0.0)
        t0 = car.clock.now()
        await car.clock.sleep_until(t0 + 0.15)

    asyncio.run(main())
    now = car.clock.now()
    frames = car.camera.frames_since(0.0)
    assert len(frames) >= 5  # 40 fps over at least 0.15 s
    assert all(f.stamp <= now for f in frames)
    assert [f.stamp for f in frames] == sorted(f.stamp for f in frames)
    pose = sim_truth(car).true_pose()
    # the car has driven at 0.2 m/s for at least 0.15 s of wall time (straight ahead, +x)
    assert pose[0] >= 0.2 * 0.14 and abs(pose[1] + 0.8) < 1e-9
    with pytest.raises(ValueError, match="future"):
        sim_truth(car).pose_at(car.clock.now() + 10.0)
