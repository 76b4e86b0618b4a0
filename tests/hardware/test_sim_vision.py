"""Rendered simulated frames, read by a real decoder, give the true range and bearing.

The truth is computed from the world file and the simulator's true pose at the frame's time
with the estimator's observation model (``slam.observe``), from the sensor origin of the camera
mounting. The measurement is zxing-cpp's decode, ``vision.refine`` sub-pixel corners and
``cv2.solvePnP(IPPE_SQUARE)``, then the mounting to base_link: the vision issue's accuracy is 1 %
in range and 0.2 deg in bearing at about 1 m.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from hardware.sim.camera import SimFrameInfo
from hardware.sim.car import make_sim_car
from hardware.sim.config import SimConfig
from hardware.sim.world import World, WorldLandmark, default_world
from slam.observe import observe
from tests.simparts import sim_camera, sim_clock, sim_truth
from vision.camera import CameraModel
from vision.decoders import ZxingDecoder
from vision.mounting import CameraMounting
from vision.payload import parse_payload
from vision.refine import refine_corners

RANGE_TOL = 0.01
BEARING_TOL = math.radians(0.2)


def _measure(
    info: SimFrameInfo, camera: CameraModel, mounting: CameraMounting, sizes: dict[int, float]
) -> dict[int, tuple[float, float]]:
    """Decode a frame and return id -> (planar range, bearing) from the sensor origin."""
    gray = np.asarray(cv2.cvtColor(info.render.image, cv2.COLOR_BGR2GRAY), np.uint8)
    out = {}
    R_bo, t_bo = mounting.transform(info.pan, info.tilt)
    for det in ZxingDecoder().decode(gray):
        payload = parse_payload(det.text)
        assert payload is not None, f"foreign code {det.text!r} in a simulated frame"
        size = sizes[payload.tag_id]
        assert payload.size_m == pytest.approx(size)
        rc = refine_corners(gray, det.corners, camera)
        h = size / 2
        obj = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], dtype=np.float64)
        ok, _, tvec = cv2.solvePnP(
            obj, rc.corners_undistorted, camera.K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE
        )
        assert ok
        p = R_bo @ tvec.reshape(3) + t_bo
        dx, dy = p[0] - t_bo[0], p[1] - t_bo[1]
        out[payload.tag_id] = (math.hypot(dx, dy), math.atan2(dy, dx))
    return out


def _truth(info: SimFrameInfo, world: World, mounting: CameraMounting, tag_id: int):
    _, t_bo = mounting.transform(info.pan, info.tilt)
    z, _, _ = observe(info.pose, world.landmark(tag_id).xy, (t_bo[0], t_bo[1]))
    return z


def _check(measured: dict, info: SimFrameInfo, world: World, mounting: CameraMounting) -> None:
    for tag_id, (r, b) in measured.items():
        z = _truth(info, world, mounting, tag_id)
        assert abs(r / z[0] - 1.0) < RANGE_TOL, (tag_id, r, z[0])
        assert abs(math.remainder(b - z[1], 2 * math.pi)) < BEARING_TOL, (tag_id, b, z[1])


@pytest.mark.parametrize(
    ("r", "bearing_deg", "turn_deg", "pan", "tilt"),
    [
        (0.6, -15.0, 0.0, 0.0, 0.0),
        (1.0, 0.0, 25.0, 0.0, 0.0),
        (1.0, 30.0, -30.0, 0.35, 0.05),
        (1.5, -5.0, 10.0, 0.0, 0.1),
    ],
)
def test_one_code_at_a_known_place(
    r: float, bearing_deg: float, turn_deg: float, pan: float, tilt: float
) -> None:
    cfg = SimConfig()
    _, t_bo = cfg.mounting.transform(pan, tilt)
    b = math.radians(bearing_deg)
    lx, ly = t_bo[0] + r * math.cos(b), t_bo[1] + r * math.sin(b)
    facing = math.atan2(-ly, -lx) + math.radians(turn_deg)
    world = World(
        bounds=(-1.0, -3.0, 4.0, 3.0),
        landmarks=[WorldLandmark(11, lx, ly, facing, 0.2, 0.22)],
        start=(0.0, 0.0, 0.0),
    )
    car = make_sim_car(world, cfg, realtime=False, seed=5)
    car.mount.set_pan_tilt(pan, tilt)
    sim_clock(car).advance(0.2)
    info = sim_camera(car).frame_infos_since(0.1)[-1]
    measured = _measure(info, sim_camera(car).model, cfg.mounting, {11: 0.2})
    assert set(measured) == {11}
    z = _truth(info, world, cfg.mounting, 11)
    assert z[0] == pytest.approx(r, rel=1e-9) and z[1] == pytest.approx(b, abs=1e-9)
    _check(measured, info, world, cfg.mounting)


def test_codes_seen_from_the_moving_car_in_the_default_world() -> None:
    """The car drives its loop (with drive noise); every code decoded in the newest frame of
    each 0.5 s step measures the truth of that frame's time within the vision accuracy."""
    world = default_world()
    cfg = SimConfig()
    car = make_sim_car(world, cfg, realtime=False, seed=11)
    car.mount.set_pan_tilt(0.3, 0.0)
    sizes = {lm.tag_id: lm.size_m for lm in world.landmarks}
    car.drive.apply(0.2, math.atan(cfg.wheelbase / 0.8))
    decoded = 0
    seen_ids: set[int] = set()
    for k in range(1, 41):
        sim_clock(car).advance(0.5)
        info = sim_camera(car).frame_infos_since(car.clock.now() - 0.01)[-1]
        measured = _measure(info, sim_camera(car).model, cfg.mounting, sizes)
        _check(measured, info, world, cfg.mounting)
        decoded += len(measured)
        seen_ids |= set(measured)
        assert set(measured) <= set(info.render.visible), k
    assert decoded >= 30  # 40 steps, about one readable code per frame
    assert len(seen_ids) >= 5  # most of the loop's landmarks along 20 s of driving


def test_lens_from_a_camera_file_is_used(tmp_path) -> None:
    """A distorted wide lens from a camera file: the frame is rendered through it (the exact
    corners are where that lens puts them) and the decoded code still measures the truth."""
    lens = CameraModel.from_params(420.0, 420.0, 322.0, 236.0, 640, 480, (-0.28, 0.08, 0, 0, 0))
    path = tmp_path / "cam.json"
    lens.save(path)
    cfg = SimConfig(camera_file=str(path))
    _, t_bo = cfg.mounting.transform(0.0, 0.0)
    # (at -20 deg with this lens zxing's bottom-right corner is 7 px off and vision.refine keeps
    # the rough corners: a vision matter, reported; the simulator's part is checked below)
    b = math.radians(10.0)
    lx, ly = t_bo[0] + 0.8 * math.cos(b), t_bo[1] + 0.8 * math.sin(b)
    world = World(
        bounds=(-1.0, -3.0, 4.0, 3.0),
        landmarks=[WorldLandmark(4, lx, ly, math.atan2(-ly, -lx), 0.2, 0.22)],
        start=(0.0, 0.0, 0.0),
    )
    car = make_sim_car(world, cfg, realtime=False, seed=2)
    assert sim_camera(car).model == lens
    sim_clock(car).advance(0.1)
    info = sim_camera(car).frame_infos_since(0.0)[-1]
    # the renderer's exact corners are the lens's projection of the code's corners
    R_bo, t_bo3 = cfg.mounting.transform(0.0, 0.0)
    tag = world.landmarks[0]
    h = tag.size_m / 2
    right = np.array([-math.sin(tag.facing), math.cos(tag.facing), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    centre = np.array([tag.x, tag.y, tag.height])
    corners_w = [centre - h * right + h * up, centre + h * right + h * up]
    corners_w += [centre + h * right - h * up, centre - h * right - h * up]
    x, y, th = info.pose
    R_mb = np.array([[math.cos(th), -math.sin(th), 0], [math.sin(th), math.cos(th), 0], [0, 0, 1]])
    R_wo = R_mb @ R_bo
    t_wo = R_mb @ t_bo3 + np.array([x, y, 0.0])
    P_o = (np.array(corners_w) - t_wo) @ R_wo
    assert np.allclose(info.render.corners[4], lens.project(P_o), atol=1e-6)
    measured = _measure(info, lens, cfg.mounting, {4: 0.2})
    assert set(measured) == {4}
    _check(measured, info, world, cfg.mounting)


def test_landmark_sensor_on_the_moving_car_measures_the_truth() -> None:
    """The real pipeline (vision.sensor.LandmarkSensor: decode, refine, PnP, fusion of a step's
    20 frames) on the simulated car driving its loop: every fused observation matches the truth
    at its stamp, from its sensor offset, within the vision accuracy."""
    from vision.registry import LandmarkInfo, LandmarkRegistry
    from vision.sensor import LandmarkSensor

    world = default_world()
    cfg = SimConfig()
    car = make_sim_car(world, cfg, realtime=False, seed=3)
    registry = LandmarkRegistry.from_infos(
        [LandmarkInfo(lm.tag_id, lm.size_m) for lm in world.landmarks]
    )
    sensor = LandmarkSensor(sim_camera(car).model, cfg.mounting, registry)
    car.mount.set_pan_tilt(0.3, 0.0)
    car.drive.apply(0.2, math.atan(cfg.wheelbase / 0.8))
    t_prev = 0.0
    n_obs = 0
    ids: set[int] = set()
    for _ in range(20):
        sim_clock(car).advance(0.5)
        frames = car.camera.frames_since(t_prev)
        t_prev = car.clock.now()
        step = sensor.process(frames, car.mount.pan, car.mount.tilt)
        assert step.frames_used == 20 and step.foreign_codes == 0
        for obs in step.observations:
            pose = sim_truth(car).pose_at(obs.stamp)
            z, _, _ = observe(pose, world.landmark(obs.landmark_id).xy, obs.sensor_offset)
            assert abs(obs.range_m / z[0] - 1.0) < RANGE_TOL, (obs, z)
            assert abs(math.remainder(obs.bearing_rad - z[1], 2 * math.pi)) < BEARING_TOL
            n_obs += 1
            ids.add(obs.landmark_id)
    assert n_obs >= 15
    assert len(ids) >= 3


def test_the_sensor_reads_the_grey_frames_as_they_are() -> None:
    """A batch of the simulated camera (all but the newest grey) gives the sensor what the same
    frames all in colour give it, within the noise; the grey images are read, not changed."""
    from hardware.interfaces import Frame
    from vision.sensor import LandmarkSensor

    world = default_world()
    car = make_sim_car(world, SimConfig(), realtime=False, seed=6)
    car.mount.set_pan_tilt(0.3, 0.0)
    car.drive.apply(0.2, math.atan(SimConfig().wheelbase / 0.8))
    camera = sim_camera(car)
    sim_clock(car).advance(0.5)
    frames = camera.frames_since(0.0)
    assert [f.image.ndim for f in frames] == [2] * 19 + [3]
    copies = [f.image.copy() for f in frames]
    recipes = camera.recipes_since(0.0)
    colour = [Frame(r.stamp, camera.renderer.render(r).image) for r in recipes]
    grey_step = LandmarkSensor(camera.model, SimConfig().mounting).process(frames, 0.3, 0.0)
    colour_step = LandmarkSensor(camera.model, SimConfig().mounting).process(colour, 0.3, 0.0)
    assert all(np.array_equal(f.image, c) for f, c in zip(frames, copies, strict=True))
    assert grey_step.frames_used == 20 and not grey_step.rejected
    ids = [o.landmark_id for o in grey_step.observations]
    assert ids and ids == [o.landmark_id for o in colour_step.observations]
    for g, c in zip(grey_step.observations, colour_step.observations, strict=True):
        assert abs(g.range_m / c.range_m - 1.0) < 0.005
        assert abs(g.bearing_rad - c.bearing_rad) < math.radians(0.1)
