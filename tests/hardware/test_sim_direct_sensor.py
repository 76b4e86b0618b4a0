"""The direct range-bearing sensor: truth without noise, the noise it is given, visibility."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from hardware.sim.car import make_sim_car
from hardware.sim.config import SimConfig
from hardware.sim.direct_sensor import DirectSensor, DirectSensorConfig
from hardware.sim.world import World, WorldLandmark, default_world
from slam.observe import observe
from tests.simparts import sim_camera, sim_clock, sim_truth
from vision.mounting import CameraMounting

EXACT = DirectSensorConfig(range_sigma_rel=0.0, range_sigma_min=0.0, bearing_sigma=0.0)


def _world(*lms: WorldLandmark) -> World:
    return World(bounds=(-5.0, -5.0, 5.0, 5.0), landmarks=list(lms), stand_radius=0.1)


def _facing_origin(tag_id: int, x: float, y: float, turn: float = 0.0) -> WorldLandmark:
    return WorldLandmark(tag_id, x, y, math.atan2(-y, -x) + turn)


def test_noise_free_readings_are_the_observation_model() -> None:
    world = _world(_facing_origin(1, 1.5, 0.3), _facing_origin(2, 1.3, -0.25))
    sensor = DirectSensor(world, config=EXACT)
    pose = np.array([0.1, -0.05, 0.05])
    obs = sensor.observe_pose(pose, stamp=2.5)
    assert [o.landmark_id for o in obs] == [1, 2]
    off = sensor.sensor_offset()
    assert off == pytest.approx((0.12, 0.0))  # pivot 0.10 + lens 0.02 ahead
    for o in obs:
        z, _, _ = observe(pose, world.landmark(o.landmark_id).xy, off)
        assert (o.range_m, o.bearing_rad) == pytest.approx((z[0], z[1]), abs=1e-12)
        assert o.sensor_offset == off and o.stamp == 2.5 and o.tag_size_m == 0.2
        lm = world.landmark(o.landmark_id)
        assert o.facing_rad == pytest.approx(math.remainder(lm.facing - pose[2], 2 * math.pi))


def test_sensor_offset_follows_pan() -> None:
    sensor = DirectSensor(_world(), config=EXACT, mounting=CameraMounting(0.1, 0.0, 0.12, 0.02))
    f, left = sensor.sensor_offset(pan=math.pi / 2)
    assert (f, left) == pytest.approx((0.10, 0.02))


@pytest.mark.parametrize(
    ("lm", "why"),
    [
        (_facing_origin(1, -1.5, 0.0), "behind"),
        (_facing_origin(1, 1.0, 1.0), "outside the 28 deg half field of view"),
        (_facing_origin(1, 3.0, 0.0), "beyond max_range 2.5 m"),
        (_facing_origin(1, 0.3, 0.0), "nearer than min_range"),
        (_facing_origin(1, 1.5, 0.0, turn=math.pi), "facing away"),
        (_facing_origin(1, 1.5, 0.0, turn=math.radians(70)), "seen at 70 deg incidence"),
    ],
)
def test_not_seen(lm: WorldLandmark, why: str) -> None:
    sensor = DirectSensor(_world(lm), config=EXACT)
    assert sensor.observe_pose(np.zeros(3)) == [], why


def test_occluded_by_a_nearer_stand_and_vertical_field_of_view() -> None:
    near = _facing_origin(1, 0.8, 0.0)
    far = _facing_origin(2, 1.8, 0.01)
    sensor = DirectSensor(_world(near, far), config=EXACT)
    assert [o.landmark_id for o in sensor.observe_pose(np.zeros(3))] == [1]
    no_occ = DirectSensor(_world(near, far), config=DirectSensorConfig(occlusion=False))
    assert [o.landmark_id for o in no_occ.observe_pose(np.zeros(3))] == [1, 2]
    # a tall code close by sticks out of the 21.8 deg vertical half field of view
    tall = WorldLandmark(3, 0.45, 0.0, math.pi, size_m=0.2, height=0.4)
    assert DirectSensor(_world(tall), config=EXACT).observe_pose(np.zeros(3)) == []


def test_noise_matches_the_covariance_it_reports() -> None:
    polar = [(1.0 + 0.2 * i, math.radians(8.0 * (i - 2))) for i in range(5)]
    world = _world(
        *(_facing_origin(i, r * math.cos(b), r * math.sin(b)) for i, (r, b) in enumerate(polar))
    )
    cfg = DirectSensorConfig(range_sigma_rel=0.01, bearing_sigma=math.radians(0.2))
    sensor = DirectSensor(world, config=cfg, seed=7)
    pose = np.zeros(3)
    truth = {lm.tag_id: observe(pose, lm.xy, sensor.sensor_offset())[0] for lm in world.landmarks}
    nees = []
    for _ in range(400):
        for o in sensor.observe_pose(pose):
            e = o.z - truth[o.landmark_id]
            e[1] = math.remainder(e[1], 2 * math.pi)
            assert o.covariance[0, 0] == pytest.approx((0.01 * truth[o.landmark_id][0]) ** 2)
            nees.append(float(e @ np.linalg.solve(o.covariance, e)))
    n = len(nees)
    assert n == 2000
    # the sum of n chi2(2) values lies in its two-sided 99.9 % interval
    lo, hi = (float(chi2.ppf(q, 2 * n)) for q in (0.0005, 0.9995))
    assert lo < sum(nees) < hi


def test_agrees_with_what_the_renderer_shows() -> None:
    """Over a lap of the default world, the direct sensor sees the codes the renderer draws
    readable in (nearly) every frame: its field-of-view model is the camera's."""
    world = default_world()
    car = make_sim_car(world, SimConfig().noiseless(), realtime=False, seed=0)
    sensor = DirectSensor(
        world,
        config=DirectSensorConfig(max_range=10.0, min_range=0.0, max_incidence=math.radians(80)),
    )
    car.drive.apply(0.2, math.atan(0.14 / 0.8))
    agree = 0
    for _ in range(50):
        sim_clock(car).advance(0.5)
        info = sim_camera(car).frame_infos_since(car.clock.now() - 0.01)[-1]
        seen = {tag_id for tag_id, _ in sensor.visible(info.pose)}
        agree += seen == set(info.render.visible)
    assert agree >= 45


def test_bound_to_a_car_reads_its_truth_and_head() -> None:
    world = default_world()
    car = make_sim_car(world, SimConfig(render_frames=False), realtime=False, seed=1)
    sensor = DirectSensor(world, car, EXACT)
    other = DirectSensor(world, config=EXACT)
    car.drive.apply(0.2, 0.17)
    car.mount.set_pan_tilt(0.3, 0.05)
    sim_clock(car).advance(3.0)
    car.mount.set_pan_tilt(-0.3, 0.0)  # after the frames below
    frames = car.camera.frames_since(2.5)
    step = sensor.process(frames, 0.3, 0.05)
    assert step.frames_used == 20
    pose = sim_truth(car).pose_at(frames[-1].stamp)
    expected = other.observe_pose(pose, frames[-1].stamp, 0.3, 0.05)
    assert [o.landmark_id for o in step.observations] == [o.landmark_id for o in expected]
    assert step.observations and all(o.stamp == frames[-1].stamp for o in step.observations)
    # observe(t): the pose and the pan/tilt of time t
    obs = sensor.observe(2.9)
    want = other.observe_pose(sim_truth(car).pose_at(2.9), 2.9, 0.3, 0.05)
    assert [(o.landmark_id, o.range_m, o.bearing_rad) for o in obs] == [
        (o.landmark_id, o.range_m, o.bearing_rad) for o in want
    ]
    now = sensor.observe()
    assert all(o.stamp == 3.0 for o in now)
    assert sensor.process([]).observations == []
    with pytest.raises(RuntimeError, match="not bound"):
        other.process(frames)
    with pytest.raises(RuntimeError, match="not bound"):
        other.observe(1.0)
