"""The loop's perception stage on the simulated car: the frames are rendered where the vision
pipeline runs (in the perception process by default, lazily in a thread), the loop's process
renders none, and what comes back (observations, the dashboard's colour frame, the budget
figures) is what the in-process pipeline gives for the same frames."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hardware.sim.car import make_sim_car
from hardware.sim.config import SimConfig
from hardware.sim.world import default_world
from server.perception import CameraPerception, SensorSetup
from slam.observe import observe
from tests.simparts import sim_camera, sim_clock, sim_truth
from vision.registry import LandmarkInfo, LandmarkRegistry
from vision.sensor import LandmarkSensor, SensorConfig


def _setup(car, world, budget_ms: float | None = None) -> SensorSetup:
    registry = LandmarkRegistry.from_infos(
        [LandmarkInfo(lm.tag_id, lm.size_m) for lm in world.landmarks]
    )
    cfg = SimConfig()
    return SensorSetup(
        sim_camera(car).model, cfg.mounting, registry, SensorConfig(budget_ms=budget_ms)
    )


def _drive(car) -> None:
    car.mount.set_pan_tilt(0.3, 0.0)
    car.drive.apply(0.2, math.atan(SimConfig().wheelbase / 0.8))


@pytest.mark.parametrize("in_process", [True, False], ids=["thread", "process"])
def test_perception_renders_where_it_runs_and_sees_what_the_sensor_sees(in_process) -> None:
    world = default_world()
    car = make_sim_car(world, SimConfig(), realtime=False, seed=3)
    twin = make_sim_car(world, SimConfig(), realtime=False, seed=3)  # the same run, rendered here
    setup = _setup(car, world)
    sensor = setup.build()
    perception = CameraPerception(car.camera, setup, 20, in_process=in_process)
    try:
        for c in (car, twin):
            _drive(c)
        since, n_obs = 0.0, 0
        for _ in range(4):
            for c in (car, twin):
                sim_clock(c).advance(0.5)
            p = perception.perceive(since, car.mount.pan, car.mount.tilt)
            frames = twin.camera.frames_since(since)
            step = sensor.process(frames, twin.mount.pan, twin.mount.tilt)
            since = car.clock.now()
            assert p.newest_stamp == pytest.approx(frames[-1].stamp)
            assert p.image is not None and np.array_equal(p.image, frames[-1].image)
            assert p.frames_used == 20 == p.frames_decoded + p.frames_tracked
            assert (p.frames_decoded, p.frames_tracked) == (
                step.frames_decoded,
                step.frames_tracked,
            )
            assert p.frames_decoded <= 4  # the first frame, one mid-step, a lost track or two
            assert [o.landmark_id for o in p.observations] == [
                o.landmark_id for o in step.observations
            ]
            for a, b in zip(p.observations, step.observations, strict=True):
                assert a.range_m == b.range_m and a.bearing_rad == b.bearing_rad
                z, _, _ = observe(
                    sim_truth(car).pose_at(a.stamp),
                    world.landmark(a.landmark_id).xy,
                    a.sensor_offset,
                )
                assert abs(a.range_m / z[0] - 1.0) < 0.03
                n_obs += 1
            assert p.cpu_ms > 0 and p.elapsed_ms > 0 and p.budget_ms is None
            assert p.degraded is None and not p.at_minimum
            tags = {d.tag_id for d in p.detections}
            assert tags <= {o.landmark_id for o in p.observations}
        assert n_obs >= 4
        assert sim_camera(car).rendered == 0  # the loop's process rendered nothing
    finally:
        perception.close()


def test_a_tight_budget_degrades_the_step_and_reports_it() -> None:
    world = default_world()
    car = make_sim_car(world, SimConfig(), realtime=False, seed=3)
    perception = CameraPerception(car.camera, _setup(car, world, budget_ms=1.0), 20)
    try:
        _drive(car)
        sim_clock(car).advance(0.5)
        p = perception.perceive(0.0, car.mount.pan, car.mount.tilt)
        assert p.budget_ms == 1.0 and p.elapsed_ms > 1.0
        assert (
            p.frames_used
            == LandmarkSensor(sim_camera(car).model, SimConfig().mounting).config.fewest_frames
        )
        assert p.at_minimum and p.degraded is not None and "of 20 frames" in p.degraded
        assert p.image is not None  # the newest frame is always among those used
    finally:
        perception.close()
