import json
import math

import numpy as np
import pytest

from slam.calibration import BICYCLE, SCALES, prior
from slam.ekf import EkfSlam
from slam.mapio import (
    MAP_FORMAT,
    MapFileError,
    ekf_from_map,
    load_map,
    map_document,
    map_from_document,
    save_map,
)
from slam.motion import BicycleModel, UnicycleModel

R = np.diag([0.01, 0.001])


def _ekf() -> EkfSlam:
    ekf = EkfSlam((0.5, -0.2, 0.4), np.diag([0.01, 0.01, 0.003]))
    for i, z in enumerate([(1.0, 0.2), (2.0, -0.5), (1.5, 1.1)]):
        ekf.add_landmark(10 + i, z, R, (0.1, 0.0))
    ekf.predict(UnicycleModel(), (0.3, 0.2), np.diag([1e-4, 1e-4]), 0.5)
    ekf.correct(11, (1.8, -0.6), R, (0.1, 0.0))
    return ekf


def test_round_trip_of_an_ekf_and_restart(tmp_path) -> None:
    ekf = _ekf()
    path = tmp_path / "room.json"
    save_map(path, ekf, full_covariance=True, metadata={"room": "kitchen"})
    saved = load_map(path)
    snap = ekf.snapshot()
    assert saved.landmark_ids == (10, 11, 12)
    np.testing.assert_array_equal(saved.pose, snap.pose)
    np.testing.assert_array_equal(saved.pose_cov, snap.pose_cov)
    np.testing.assert_array_equal(saved.landmark_means, snap.landmark_means)
    np.testing.assert_array_equal(saved.landmark_covs, snap.landmark_covs)
    np.testing.assert_array_equal(saved.covariance, ekf.cov)
    assert saved.metadata == {"room": "kitchen"}
    assert saved.snapshot().landmark_ids == snap.landmark_ids
    # a new filter on the saved map, from a new start pose
    new = ekf_from_map(saved, pose=(0, 0, 0), pose_cov=np.eye(3) * 1e-4)
    assert new.landmark_ids == [10, 11, 12]
    np.testing.assert_array_equal(new.cov[3:, 3:], ekf.cov[3:, 3:])
    np.testing.assert_array_equal(new.pose, [0, 0, 0])
    assert np.all(new.cov[:3, 3:] == 0)
    c = new.correct(10, (1.0, 0.0), R)
    assert c.mahalanobis2 > 0


def test_snapshot_round_trip(tmp_path) -> None:
    snap = _ekf().snapshot(3.25)
    save_map(tmp_path / "m.json", snap)
    saved = load_map(tmp_path / "m.json")
    assert saved.stamp == 3.25 and saved.covariance is None
    np.testing.assert_array_equal(saved.landmark_covs, snap.landmark_covs)
    new = ekf_from_map(saved)
    np.testing.assert_array_equal(new.landmark_covs(), snap.landmark_covs)
    with pytest.raises(ValueError, match="full covariance"):
        save_map(tmp_path / "x.json", snap, full_covariance=True)


def _write(tmp_path, content) -> str:
    p = tmp_path / "bad.json"
    p.write_text(content if isinstance(content, str) else json.dumps(content))
    return str(p)


def _good() -> dict:
    return {
        "format": MAP_FORMAT,
        "version": 1,
        "stamp": 0.0,
        "pose": [0, 0, 0],
        "pose_cov": np.eye(3).tolist(),
        "landmarks": [{"id": 1, "x": 1.0, "y": 2.0, "cov": [[0.1, 0], [0, 0.1]]}],
    }


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: '{"format": "picar-slam-map", "vers', "not valid JSON"),
        (lambda d: "\x00\x01binary", "not valid JSON"),
        (lambda d: {"type": "FeatureCollection", "features": []}, "not a picar-slam map"),
        (lambda d: [1, 2, 3], "not a picar-slam map"),
        (lambda d: {**d, "format": "rtabmap"}, "not a picar-slam map"),
        (lambda d: {**d, "version": 2}, "version 2.*newer"),
        (lambda d: {**d, "version": "1"}, "'version' must be an integer"),
        (lambda d: {k: v for k, v in d.items() if k != "pose"}, "missing key 'pose'"),
        (lambda d: {**d, "pose": [0, 0]}, "'pose' must have shape"),
        (lambda d: {**d, "pose_cov": [[1, 2, 3], [4, 5, 6], [7, 8, 9]]}, "symmetric"),
        (lambda d: {**d, "landmarks": [{"id": 1, "x": 1.0, "y": 2.0}]}, "has no 'cov'"),
        (lambda d: {**d, "landmarks": d["landmarks"] * 2}, "appears twice"),
        (
            lambda d: {**d, "landmarks": [{"id": 1, "x": 1, "y": 2, "cov": [[-1, 0], [0, 1]]}]},
            "positive semi-definite",
        ),
        (lambda d: {**d, "covariance": np.eye(3).tolist()}, "'covariance' must have shape"),
        (lambda d: {**d, "pose": [1e308, 1e308, 1e308]}, "'pose' must be x and y .* within 1000"),
        (lambda d: {**d, "pose": [1000.5, 0, 0]}, "'pose' must be x and y"),
        (lambda d: {**d, "pose": [0, 0, 13.0]}, "'pose' must be theta"),
        (lambda d: {**d, "pose_cov": (1e300 * np.eye(3)).tolist()}, "'pose_cov' must be var"),
        (
            lambda d: {**d, "landmarks": [{"id": 1, "x": -2e3, "y": 2, "cov": np.eye(2).tolist()}]},
            r"'landmarks\[0\].x/y' must be metres within 1000",
        ),
        (
            lambda d: {**d, "landmarks": [{"id": 1, "x": 1, "y": 2, "cov": [[1e7, 0], [0, 1]]}]},
            r"'landmarks\[0\].cov' must be variances",
        ),
        (lambda d: {**d, "covariance": (1e9 * np.eye(5)).tolist()}, "'covariance' must be var"),
    ],
)
def test_bad_files_give_clear_errors(tmp_path, mutate, message) -> None:
    path = _write(tmp_path, mutate(_good()))
    with pytest.raises(MapFileError, match=message) as info:
        load_map(path)
    assert "bad.json" in str(info.value)


def test_the_largest_plausible_values_load(tmp_path) -> None:
    d = _good()
    d["pose"] = [-1000.0, 1000.0, -4 * math.pi]
    d["landmarks"][0].update(x=1000.0, cov=[[1e6, 0], [0, 1e6]])
    d["covariance"] = (1e6 * np.eye(5)).tolist()
    saved = load_map(_write(tmp_path, d))
    assert saved.pose[0] == -1000.0 and saved.landmark_covs[0, 0, 0] == 1e6


def test_missing_file_and_nan(tmp_path) -> None:
    with pytest.raises(MapFileError, match="no such file"):
        load_map(tmp_path / "nope.json")
    text = json.dumps(_good()).replace('"x": 1.0', '"x": NaN')
    with pytest.raises(MapFileError, match="non-finite"):
        load_map(_write(tmp_path, text))
    assert math.isfinite(load_map(_write(tmp_path, _good())).landmark_means[0, 0])


def test_the_map_keeps_each_landmarks_family(tmp_path) -> None:
    from slam.landmark_ids import TagFamily, landmark_key

    ekf = EkfSlam((0.0, 0.0, 0.0), np.diag([0.01, 0.01, 0.003]))
    april = landmark_key(TagFamily.APRILTAG_36H11, 7)
    for key, z in ((7, (1.0, 0.2)), (april, (2.0, -0.5)), (123456, (1.5, 1.0))):
        ekf.add_landmark(key, z, R, (0.1, 0.0))
    path = tmp_path / "mixed.json"
    save_map(path, ekf)
    doc = json.loads(path.read_text())
    rows = {lm["id"]: lm for lm in doc["landmarks"]}
    assert (rows[7]["family"], rows[7]["tag_id"]) == ("qr", 7)
    assert (rows[april]["family"], rows[april]["tag_id"]) == ("apriltag36h11", 7)
    assert april != 7 and "family" not in rows[123456]  # a key no family owns: the id alone
    assert load_map(path).landmark_ids == (7, april, 123456)


def test_an_old_map_without_families_loads_and_a_contradiction_is_refused(tmp_path) -> None:
    path = tmp_path / "old.json"
    save_map(path, _ekf())
    doc = json.loads(path.read_text())
    for lm in doc["landmarks"]:
        del lm["family"], lm["tag_id"]
    path.write_text(json.dumps(doc))
    assert load_map(path).landmark_ids == (10, 11, 12)
    doc["landmarks"][1]["family"] = "apriltag36h11"
    doc["landmarks"][1]["tag_id"] = 11
    path.write_text(json.dumps(doc))
    with pytest.raises(MapFileError, match=r"landmarks\[1\]' is apriltag36h11 tag 11.*10011.*11"):
        load_map(path)
    doc["landmarks"][1]["family"] = "aruco9x9"
    path.write_text(json.dumps(doc))
    with pytest.raises(MapFileError, match="unknown tag family 'aruco9x9'"):
        load_map(path)


def _calibrating_ekf() -> EkfSlam:
    ekf = EkfSlam((0.5, -0.2, 0.4), np.diag([0.01, 0.01, 0.003]), calibration=prior(BICYCLE))
    for i, z in enumerate([(1.0, 0.2), (2.0, -0.5), (1.5, 1.1)]):
        ekf.add_landmark(10 + i, z, R, (0.1, 0.0))
    ekf.predict(BicycleModel(0.14), (0.3, 0.2), np.diag([1e-4, 1e-4]), 0.5)
    ekf.correct(11, (1.8, -0.6), R, (0.1, 0.0))
    return ekf


def test_the_odometry_calibration_is_saved_and_carries_over(tmp_path) -> None:
    ekf = _calibrating_ekf()
    cal = ekf.calibration
    assert cal is not None
    save_map(tmp_path / "m.json", ekf, full_covariance=True)
    saved = load_map(tmp_path / "m.json")
    assert saved.odometry is not None and saved.odometry.parameters == BICYCLE
    np.testing.assert_array_equal(saved.odometry.mean, cal.mean)
    np.testing.assert_array_equal(saved.odometry.cov, cal.cov)
    np.testing.assert_array_equal(saved.covariance, ekf.cov)  # pose and landmarks only
    # a calibrating filter on the map starts from the saved calibration ...
    new = ekf_from_map(saved, calibration=prior(BICYCLE))
    np.testing.assert_array_equal(new.calibration.mean, cal.mean)  # type: ignore[union-attr]
    np.testing.assert_array_equal(new.cov[3:, 3:], ekf.cov[3:, 3:])
    # ... one of another model from its default prior, one that does not calibrate from none
    other = ekf_from_map(saved, calibration=prior(SCALES))
    np.testing.assert_array_equal(other.calibration.mean, [1.0, 1.0])  # type: ignore[union-attr]
    assert ekf_from_map(saved).calibration is None
    assert saved.snapshot().odometry == saved.odometry


def test_a_map_without_odometry_loads_and_a_bad_one_is_refused(tmp_path) -> None:
    doc = json.loads(json.dumps(map_document(_ekf(), full_covariance=True)))
    assert "odometry" not in doc  # written by a filter that does not calibrate
    old = map_from_document(doc)
    assert old.odometry is None
    new = ekf_from_map(old, calibration=prior(BICYCLE))
    np.testing.assert_array_equal(new.calibration.mean, prior(BICYCLE).mean)  # type: ignore[union-attr]
    doc["odometry"] = {"parameters": ["speed_scale"], "mean": [1.0], "cov": [[-1.0]]}
    with pytest.raises(MapFileError, match="'odometry'.*positive definite"):
        map_from_document(doc)
    doc["odometry"] = {"parameters": ["wheel"], "mean": [1.0], "cov": [[1.0]]}
    with pytest.raises(MapFileError, match="'odometry'.*speed_scale"):
        map_from_document(doc)
    doc["odometry"] = [1.0]
    with pytest.raises(MapFileError, match="'odometry' must be an object"):
        map_from_document(doc)
