"""The landmark sensor end to end on renders: accuracy, fusion against a planted outlier frame,
foreign codes, bad frames, an edge-on tag, and drawing."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pytest
from numpy.typing import NDArray

from vision.camera import CameraModel
from vision.draw import draw_detections
from vision.fusion import FusionConfig
from vision.mounting import R_BASE_OPTICAL0, CameraMounting
from vision.payload import encode_payload
from vision.registry import LandmarkInfo, LandmarkRegistry
from vision.render import Render, TagPlacement, render_frame
from vision.scenes import CAMERA_HEIGHT, Scene, tag_scene
from vision.sensor import LandmarkSensor, SensorConfig, SensorConfigError

CAM = CameraModel.default()
MOUNT = CameraMounting(x=0.0, y=0.0, z=CAMERA_HEIGHT, lens_offset=0.0)  # the scenes' camera


@dataclass
class F:
    stamp: float
    image: NDArray[np.uint8]


@dataclass
class BadFrame:
    """A frame as a broken camera might hand it over: any image (or none), any stamp."""

    stamp: float
    image: object


def frames_of(scene: Scene, n: int, seed: int) -> list[F]:
    rng = np.random.default_rng(seed)
    return [F(0.025 * i, scene.render(rng).image) for i in range(n)]


def render_tags(
    tags: Sequence[TagPlacement], seed: int = 0, blur: float = 0.6, noise: float = 3.0
) -> Render:
    return render_frame(
        CAM,
        R_BASE_OPTICAL0,
        np.array([0.0, 0.0, CAMERA_HEIGHT]),
        tuple(tags),
        np.random.default_rng(seed),
        blur,
        noise,
    )


def test_one_step_is_accurate() -> None:
    rng = np.random.default_rng(1)
    sc = tag_scene(1.0, 0.4, rng, tag_id=5, bearing_rad=0.2, blur_sigma=0.7, noise_sigma=4.0)
    step = LandmarkSensor(CAM, MOUNT).process(frames_of(sc, 20, 2))
    assert step.frames_used == 20 and step.foreign_codes == 0
    (obs,) = step.observations
    assert obs.landmark_id == 5 and obs.n_frames >= 15
    assert abs(obs.range_m - 1.0) < 0.01
    assert abs(math.degrees(obs.bearing_rad - 0.2)) < 0.2
    assert obs.sensor_offset == pytest.approx((0.0, 0.0))
    assert obs.tag_size_m == 0.10
    facing_truth = sc.tags[0].facing
    assert obs.facing_rad is not None
    assert abs(math.remainder(obs.facing_rad - facing_truth, 2 * math.pi)) < math.radians(5)
    assert obs.covariance.shape == (2, 2) and np.all(np.linalg.eigvalsh(obs.covariance) > 0)
    assert obs.stamp == pytest.approx(np.median([0.025 * i for i in range(20)]), abs=0.1)
    assert [d.tag_id for d in step.detections] == [5] and step.detections[0].refined


def test_planted_outlier_frame_is_rejected() -> None:
    good = TagPlacement(4, 1.0, 0.1, CAMERA_HEIGHT, math.pi + 0.1, 0.10)
    moved = TagPlacement(4, 1.25, -0.15, CAMERA_HEIGHT, math.pi + 0.1, 0.10)
    frames = [F(0.025 * i, render_tags([good], seed=i).image) for i in range(19)]
    frames.insert(9, F(0.2251, render_tags([moved], seed=99).image))
    step = LandmarkSensor(CAM, MOUNT).process(frames)
    (obs,) = step.observations
    assert obs.extras["n_rejected"] == 1.0 and obs.n_frames == 19
    assert obs.range_m == pytest.approx(math.hypot(1.0, 0.1), rel=0.01)
    assert obs.bearing_rad == pytest.approx(math.atan2(0.1, 1.0), abs=math.radians(0.2))


def test_too_few_frames_no_observation() -> None:
    sc = tag_scene(0.8, 0.0, np.random.default_rng(0), tag_id=2)
    blank = np.full((480, 640, 3), 128, np.uint8)
    frames = frames_of(sc, 2, 0) + [F(1.0 + i, blank) for i in range(10)]
    step = LandmarkSensor(CAM, MOUNT, config=SensorConfig(fusion=FusionConfig(min_frames=3)))
    out = step.process(frames)
    assert out.observations == []
    assert any("too few" in r.reason and r.tag_id == 2 for r in out.rejected)


def test_foreign_codes_are_counted_not_fatal() -> None:
    ours = TagPlacement(1, 0.7, 0.12, CAMERA_HEIGHT, math.pi, 0.10)
    foreign = TagPlacement(2, 0.7, -0.12, CAMERA_HEIGHT, math.pi, 0.10, text="HELLO WORLD")
    frames = [F(0.1 * i, render_tags([ours, foreign], seed=i).image) for i in range(5)]
    step = LandmarkSensor(CAM, MOUNT).process(frames)
    assert step.foreign_codes == 1
    assert [o.landmark_id for o in step.observations] == [1]


def test_bad_frames_are_reported_not_raised() -> None:
    sc = tag_scene(0.8, 0.0, np.random.default_rng(0), tag_id=2)
    good = frames_of(sc, 3, 0)
    rng = np.random.default_rng(3)
    bad = [
        BadFrame(1.0, np.zeros((0, 0, 3), np.uint8)),  # empty
        BadFrame(1.1, np.zeros((240, 320, 3), np.uint8)),  # wrong size
        BadFrame(1.2, np.zeros((480, 640, 3), np.float32)),  # wrong dtype
        BadFrame(1.3, None),  # no image at all
        BadFrame(1.4, np.zeros((480, 640, 5), np.uint8)),  # wrong channel count
        BadFrame(float("nan"), good[0].image),  # broken stamp
        BadFrame(1.5, rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)),  # corrupt: noise
    ]
    frames: list[F | BadFrame] = [*good, *bad]
    # the wrong images on purpose: the sensor reports each, it does not raise
    step = LandmarkSensor(CAM, MOUNT).process(frames)  # type: ignore[arg-type]
    reasons = " | ".join(r.reason for r in step.rejected)
    for word in ("empty", "320x240", "float32", "NoneType", "shape", "stamp"):
        assert word in reasons
    assert step.frames_used == 4  # 3 good + the noise frame (usable, holds nothing)
    assert [o.landmark_id for o in step.observations] == [2]
    assert step.detections == []  # the newest frame (noise) shows nothing
    empty = LandmarkSensor(CAM, MOUNT).process([])
    assert empty.observations == [] and empty.frames_used == 0


def _turned(deg: float) -> list[F]:
    tag = TagPlacement(6, 0.5, 0.0, CAMERA_HEIGHT, math.pi + math.radians(deg), 0.10)
    return [F(0.1 * i, render_tags([tag], seed=i, blur=0.4, noise=2.0).image) for i in range(5)]


def test_edge_on_tag_gives_no_observation_and_no_crash() -> None:
    # 78 deg from face-on: drawn (the renderer's limit is 80) but a sliver nothing decodes
    step = LandmarkSensor(CAM, MOUNT).process(_turned(78.0))
    assert step.observations == [] and step.frames_used == 5
    # 60 deg: decoded, and refused by a 50 deg incidence limit with a reason
    sensor = LandmarkSensor(CAM, MOUNT, config=SensorConfig(max_incidence_deg=50.0))
    step = sensor.process(_turned(60.0))
    assert step.observations == []
    edge = [r for r in step.rejected if r.tag_id == 6 and "edge-on" in r.reason]
    assert len(edge) >= 3
    # the default limit (80 deg) takes it
    (obs,) = LandmarkSensor(CAM, MOUNT).process(_turned(60.0)).observations
    assert obs.range_m == pytest.approx(0.5, rel=0.01)
    assert obs.extras["incidence_rad"] == pytest.approx(math.radians(60), abs=math.radians(3))


def test_registry_size_is_used() -> None:
    tag = TagPlacement(8, 1.0, 0.0, CAMERA_HEIGHT, math.pi, 0.20, text=encode_payload(8))
    frames = [F(0.1 * i, render_tags([tag], seed=i).image) for i in range(5)]
    reg = LandmarkRegistry.from_infos([LandmarkInfo(8, 0.20)])
    (obs,) = LandmarkSensor(CAM, MOUNT, reg).process(frames).observations
    assert obs.tag_size_m == 0.20 and obs.range_m == pytest.approx(1.0, rel=0.01)
    # with the default 0.10 m the same images read at half the range
    (half,) = LandmarkSensor(CAM, MOUNT).process(frames).observations
    assert half.range_m == pytest.approx(0.5, rel=0.01)


def test_config_errors_name_the_key() -> None:
    with pytest.raises(SensorConfigError, match="decoder: 'nope' is not one of zxing"):
        SensorConfig(decoder="nope")
    with pytest.raises(SensorConfigError, match="frames_per_step"):
        SensorConfig.from_mapping({"frames_per_step": 0})
    with pytest.raises(SensorConfigError, match="unknown key"):
        SensorConfig.from_mapping({"framez": 3})
    cfg = SensorConfig.from_mapping({"decoder": "opencv", "fusion": {"min_frames": 2}})
    assert cfg.fusion.min_frames == 2


def test_config_with_a_noise_table_builds_the_noise_model() -> None:
    cfg = SensorConfig.from_mapping({"fusion": {"noise": {"range_floor_m": 0.02}}})
    assert cfg.fusion.noise.range_var(1.0, 600.0, 0.1) > 0.02**2  # a NoiseModel, not a dict
    with pytest.raises(
        SensorConfigError,
        match="fusion.noise.range_flor_m: unknown key; did you mean 'range_floor_m'",
    ):
        SensorConfig.from_mapping({"fusion": {"noise": {"range_flor_m": 0.02}}})


def test_draw_detections_outlines_tags() -> None:
    sc = tag_scene(0.6, 0.0, np.random.default_rng(4), tag_id=9)
    frames = frames_of(sc, 3, 4)
    step = LandmarkSensor(CAM, MOUNT).process(frames)
    out = draw_detections(frames[-1].image, step.detections)
    assert out.shape == frames[-1].image.shape and out is not frames[-1].image
    diff = np.any(out != frames[-1].image, axis=2)
    c = step.detections[0].corners
    mid = ((c[0] + c[1]) / 2).round().astype(int)  # middle of the top edge is drawn over
    assert diff[mid[1] - 2 : mid[1] + 3, mid[0] - 2 : mid[0] + 3].any()
    assert draw_detections(np.zeros((10, 10), np.uint8), []).shape == (10, 10, 3)
    with pytest.raises(ValueError, match="uint8"):
        draw_detections(np.zeros((10, 10), np.float64), [])


def test_planar_and_3d_range_with_a_high_tilted_camera() -> None:
    """Camera 0.40 m up, tilted down; tag centre 0.10 m up at 1.2 m: the planar range is the
    ground distance, the 3D range the slant one."""
    mount = CameraMounting(x=0.10, y=0.0, z=0.40, lens_offset=0.02)
    tilt = -0.15
    R_bo, t_bo = mount.transform(0.0, tilt)
    ox, oy = t_bo[0], t_bo[1]
    tag = TagPlacement(3, ox + 1.2, oy + 0.1, 0.10, math.pi, 0.10)
    frames = [
        F(0.05 * i, render_frame(CAM, R_bo, t_bo, (tag,), np.random.default_rng(i), 0.6, 3.0).image)
        for i in range(8)
    ]
    (obs,) = LandmarkSensor(CAM, mount).process(frames, 0.0, tilt).observations
    planar = math.hypot(1.2, 0.1)
    slant = math.sqrt(planar**2 + (t_bo[2] - 0.10) ** 2)
    assert obs.sensor_offset == pytest.approx((ox, oy))
    assert obs.range_m == pytest.approx(planar, rel=0.01)
    assert obs.extras["range_3d_m"] == pytest.approx(slant, rel=0.01)
    assert obs.extras["range_3d_m"] - obs.range_m > 0.03
    assert obs.bearing_rad == pytest.approx(math.atan2(0.1, 1.2), abs=math.radians(0.3))


def test_distorted_lens_end_to_end() -> None:
    cam = CameraModel.from_params(560, 560, 322, 236, 640, 480, dist=(-0.32, 0.11, 0, 0, -0.015))
    rng = np.random.default_rng(7)
    for b in (0.0, 0.45):  # centre, and near the edge of the view where distortion is strong
        sc = tag_scene(0.9, 0.3, rng, camera=cam, tag_id=4, bearing_rad=b)
        step = LandmarkSensor(cam, MOUNT).process(frames_of(sc, 6, 1))
        (obs,) = step.observations
        assert obs.range_m == pytest.approx(0.9, rel=0.01)
        assert obs.bearing_rad == pytest.approx(b, abs=math.radians(0.2))


def test_pose_fix_from_a_surveyed_tag() -> None:
    from vision.sensor import pose_fixes

    mount = CameraMounting()
    car = np.array([0.5, 0.2, 0.3])
    c, s = math.cos(car[2]), math.sin(car[2])
    R_mb = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    R_bo, t_bo = mount.transform(0.0, 0.0)
    R_mo, t_mo = R_mb @ R_bo, R_mb @ t_bo + [car[0], car[1], 0.0]
    tag = TagPlacement(12, 1.6, 0.8, 0.12, math.pi + 0.5, 0.10)
    frames = [
        F(0.05 * i, render_frame(CAM, R_mo, t_mo, (tag,), np.random.default_rng(i), 0.6, 3.0).image)
        for i in range(10)
    ]
    step = LandmarkSensor(CAM, mount).process(frames)
    reg = LandmarkRegistry.from_infos(
        [LandmarkInfo(12, 0.10, (tag.x, tag.y, tag.z), tag.facing), LandmarkInfo(13, 0.1)]
    )
    fixes = pose_fixes(step.observations, reg)
    assert set(fixes) == {12}
    fix = fixes[12]
    # a few cm at 1.2 m (1.6 cm with every frame decoded, 3.0 with 8 of the 10 tracked: the
    # facing's error, about a degree, dominates)
    assert math.hypot(*(fix[:2] - car[:2])) < 0.04
    assert abs(math.remainder(fix[2] - car[2], 2 * math.pi)) < math.radians(2.0)


def test_camera_moving_during_the_step() -> None:
    """Driving 0.10 m towards the tag over the step: the reading is the range at the median
    stamp, with a small spread, and no frame is thrown away for the motion."""
    tag = TagPlacement(2, 1.2, 0.15, CAMERA_HEIGHT, math.pi, 0.10)
    frames = []
    for i in range(20):
        x = 0.1 * i / 19
        t_wo = np.array([x, 0.0, CAMERA_HEIGHT])
        img = render_frame(CAM, R_BASE_OPTICAL0, t_wo, (tag,), np.random.default_rng(i), 0.6, 3.0)
        frames.append(F(0.025 * i, img.image))
    (obs,) = LandmarkSensor(CAM, MOUNT).process(frames).observations
    t_mid = 0.025 * 9.5
    x_mid = 0.1 * (t_mid / 0.025) / 19
    assert obs.stamp == pytest.approx(t_mid)
    assert obs.range_m == pytest.approx(math.hypot(1.2 - x_mid, 0.15), rel=0.005)
    assert obs.n_frames == 20
    assert obs.extras["range_rate_mps"] == pytest.approx(-0.1 / 0.475, rel=0.2)
    assert obs.extras["range_spread_m"] < 0.005
