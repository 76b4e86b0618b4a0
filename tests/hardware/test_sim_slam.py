"""The simulated car feeds the real estimator: a few laps of the default world with the direct
sensor, the commanded (v, gamma) as control, and the map converges on the world file's truth.

This checks the simulator's pieces fit the estimator's (one bicycle model, the sensor offset
and the observation model), and that its drive errors (3 % speed scale, 0.01 rad steering
offset, per-tick noise) stay inside a control noise of 10 % speed and 0.05 rad steering.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hardware.sim.car import make_sim_car
from hardware.sim.config import SimConfig
from hardware.sim.direct_sensor import DirectSensor
from hardware.sim.world import default_world
from slam.ekf import EkfSlam
from slam.motion import BicycleModel
from tests.simparts import sim_clock, sim_truth


@pytest.mark.parametrize("seed", [0, 1])
def test_ekf_on_the_simulated_car_maps_the_world(seed: int) -> None:
    world = default_world()
    cfg = SimConfig(render_frames=False)
    car = make_sim_car(world, cfg, realtime=False, seed=seed)
    sensor = DirectSensor(world, car, seed=seed)
    car.mount.set_pan_tilt(0.3, 0.0)
    ekf = EkfSlam(sim_truth(car).true_pose(), np.eye(3) * 1e-8)
    model = BicycleModel(cfg.wheelbase)
    v, gamma = 0.2, math.atan(cfg.wheelbase / 0.8)
    U = np.diag([(0.1 * v) ** 2, 0.05**2])
    nees = []
    for _ in range(160):  # 80 s, three laps
        car.drive.apply(v, gamma)
        sim_clock(car).advance(0.5)
        ekf.predict(model, (v, gamma), U, 0.5)
        for obs in sensor.observe():
            ekf.update(obs.landmark_id, obs.z, obs.covariance, obs.sensor_offset)
        e = sim_truth(car).true_pose() - ekf.pose
        e[2] = math.remainder(e[2], 2 * math.pi)
        nees.append(float(e @ np.linalg.solve(ekf.pose_cov, e)))
    assert sorted(ekf.landmark_ids) == [lm.tag_id for lm in world.landmarks]
    errors = [np.linalg.norm(ekf.landmark(i)[0] - world.landmark(i).xy) for i in ekf.landmark_ids]
    assert max(errors) < 0.15
    assert np.linalg.norm(e[:2]) < 0.1
    # consistent, not overconfident: the mean pose NEES of 3 dof stays near 3
    assert float(np.mean(nees)) < 9.0
