"""AprilTag 36h11 landmarks: the detector reads rendered tags with the corner order of the
symbol, the edge refinement on the black border lands on the true corners, no wrong ID, and the
sensor reads QR codes and AprilTags in one frame as distinct landmarks."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from slam.landmark_ids import LandmarkIdError, TagFamily, landmark_key
from vision.camera import CameraModel
from vision.markers import MarkerDetector, identify, marker_cells
from vision.mounting import R_BASE_OPTICAL0, CameraMounting
from vision.refine import refine_corners
from vision.render import TagPlacement, render_frame
from vision.scenes import CAMERA_HEIGHT, tag_scene
from vision.sensor import LandmarkSensor, SensorConfig, SensorConfigError

AT = TagFamily.APRILTAG_36H11.value
CAM = CameraModel.default()
WIDE = CameraModel.from_params(
    330.0, 332.0, 318.0, 243.0, 640, 480, dist=(-0.28, 0.07, 0.0008, -0.0005, -0.006)
)
MOUNT = CameraMounting(x=0.0, y=0.0, z=CAMERA_HEIGHT, lens_offset=0.0)
T0 = np.array([0.0, 0.0, CAMERA_HEIGHT])


def _gray(render) -> np.ndarray:
    return cv2.cvtColor(render.image, cv2.COLOR_BGR2GRAY)


def test_marker_cells_are_opencvs_codes_with_a_black_border() -> None:
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    for tag_id in (0, 11, 586):
        cells = marker_cells(AT, tag_id)
        assert cells.shape == (8, 8) and cells[0].all() and cells[:, -1].all()
        bits = (~cells[1:-1, 1:-1]).astype(np.uint8)  # OpenCV: white bits are 1
        ok, idx, rot = d.identify(bits, 0.0)
        assert ok and idx == tag_id and rot == 0
    with pytest.raises(LandmarkIdError, match="0..586"):
        marker_cells(AT, 587)


@pytest.mark.parametrize("camera", [CAM, WIDE], ids=["pinhole", "wide"])
@pytest.mark.parametrize("roll", [0.0, math.pi / 2, 2.5])
def test_detected_corners_follow_the_symbol_and_refine_onto_the_truth(camera, roll) -> None:
    c, s = math.cos(roll), math.sin(roll)
    R = R_BASE_OPTICAL0 @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    tag = TagPlacement(42, 0.8, 0.1, CAMERA_HEIGHT, math.pi - 0.4, 0.10, family=AT)
    render = render_frame(camera, R, T0, [tag], np.random.default_rng(3), 0.7, 3.0)
    truth = render.corners[tag.key]
    gray = _gray(render)
    (det,) = MarkerDetector([AT]).detect(gray)
    assert det.tag_id == 42 and det.family == AT and det.modules == 8
    raw_err = np.linalg.norm(det.corners - truth, axis=1)
    assert raw_err.max() < 3.0  # the same corners in the same order (a side is 40+ px)
    ref = refine_corners(gray, det.corners, camera, 8, bordered=True)
    err = np.linalg.norm(ref.corners - truth, axis=1)
    assert ref.refined and err.max() < 0.25 and err.mean() < raw_err.mean()


def test_no_wrong_ids_on_clutter_qr_codes_and_far_tags() -> None:
    det = MarkerDetector([AT])
    rng = np.random.default_rng(9)
    wrong = read = 0
    for k in range(40):
        family = AT if k % 2 else "qr"
        sc = tag_scene(float(rng.uniform(0.4, 4.0)), float(rng.uniform(-1, 1)), rng, family=family)
        tag = sc.tags[0]
        for d in det.detect(_gray(sc.render(rng))):
            ok = family == AT and d.tag_id == tag.tag_id
            read += ok
            wrong += not ok
    assert wrong == 0 and read >= 15


def test_identify_gives_each_family_its_own_key() -> None:
    tags = [
        TagPlacement(5, 1.0, 0.25, CAMERA_HEIGHT, math.pi - 0.2, 0.10),
        TagPlacement(5, 1.0, -0.25, CAMERA_HEIGHT, math.pi + 0.2, 0.10, family=AT),
    ]
    render = render_frame(CAM, R_BASE_OPTICAL0, T0, tags, np.random.default_rng(0), 0.6, 3.0)
    assert sorted(render.corners) == [5, landmark_key(AT, 5)]
    (d,) = MarkerDetector([AT]).detect(_gray(render))
    ident = identify(d)
    assert ident is not None and (ident.key, ident.tag_id) == (10005, 5) and ident.family == AT


def test_the_sensor_reads_both_families_in_one_frame() -> None:
    tags = [
        TagPlacement(5, 1.2, 0.3, CAMERA_HEIGHT, math.pi - 0.3, 0.10),
        TagPlacement(5, 2.0, -0.4, CAMERA_HEIGHT, math.pi + 0.2, 0.10, family=AT),
    ]
    frames = []
    for i in range(20):
        r = render_frame(CAM, R_BASE_OPTICAL0, T0, tags, np.random.default_rng(i), 0.7, 4.0)
        frames.append(type("F", (), {"stamp": 0.025 * i, "image": r.image})())
    step = LandmarkSensor(CAM, MOUNT).process(frames)
    obs = {o.landmark_id: o for o in step.observations}
    assert sorted(obs) == [5, 10005]
    for tag in tags:
        o = obs[tag.key]
        true_range = math.hypot(tag.x, tag.y)
        assert abs(o.range_m - true_range) / true_range < 0.005
        assert abs(math.degrees(o.bearing_rad - math.atan2(tag.y, tag.x))) < 0.1
        assert o.n_frames >= 15
    assert sorted(d.tag_id for d in step.detections) == [5, 10005]
    only_qr = LandmarkSensor(CAM, MOUNT, config=SensorConfig(families=("qr",))).process(frames)
    assert [o.landmark_id for o in only_qr.observations] == [5]
    only_at = LandmarkSensor(CAM, MOUNT, config=SensorConfig(families=(AT,))).process(frames)
    assert [o.landmark_id for o in only_at.observations] == [10005]


def test_bad_families_setting_names_the_key() -> None:
    with pytest.raises(SensorConfigError, match="families: unknown tag family 'aprltag'"):
        SensorConfig(families=("qr", "aprltag"))
    with pytest.raises(SensorConfigError, match="families: no tag family"):
        SensorConfig(families=())
    cfg = SensorConfig.from_mapping({"families": ["apriltag36h11", "qr", "qr"]})
    assert cfg.families == ("apriltag36h11", "qr")
