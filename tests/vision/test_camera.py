"""The camera model: validation, files (JSON and OpenCV YAML), undistortion, projection."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from vision.camera import CameraFileError, CameraModel

# A ~125 deg (diagonal) lens with strong barrel distortion, monotonic out to the image corners.
WIDE = CameraModel.from_params(
    330.0, 332.0, 318.0, 243.0, 640, 480, dist=(-0.28, 0.07, 0.0008, -0.0005, -0.006)
)


def test_default_is_the_facts_setup() -> None:
    cam = CameraModel.default()
    assert (cam.width, cam.height) == (640, 480)
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (600.0, 600.0, 320.0, 240.0)
    assert not cam.has_distortion
    assert cam.K.shape == (3, 3) and cam.dist.shape == (5,)
    with pytest.raises(ValueError):
        cam.K[0, 0] = 1.0  # read-only


@pytest.mark.parametrize("suffix", [".json", ".yaml", ".xml"])
def test_save_load_round_trip(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"cam{suffix}"
    WIDE.save(path, extra={"rms_px": 0.2})
    back = CameraModel.load(path)
    assert back == WIDE
    np.testing.assert_allclose(back.K, WIDE.K, rtol=0, atol=1e-12)


def test_reads_what_opencv_filestorage_writes(tmp_path: Path) -> None:
    path = tmp_path / "calib.yml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 1280)
    fs.write("image_height", 720)
    fs.write("camera_matrix", np.array([[900.0, 0, 640], [0, 901.0, 360], [0, 0, 1]]))
    fs.write("distortion_coefficients", np.array([[-0.1, 0.01, 0, 0, 0.001]]))
    fs.write("avg_reprojection_error", 0.3)
    fs.release()
    cam = CameraModel.load(path)
    assert (cam.width, cam.height, cam.fx, cam.fy) == (1280, 720, 900.0, 901.0)
    np.testing.assert_allclose(cam.dist, [-0.1, 0.01, 0, 0, 0.001])


def test_reads_ros_camera_info_yaml(tmp_path: Path) -> None:
    path = tmp_path / "ost.yaml"
    path.write_text(
        "image_width: 640\nimage_height: 480\ncamera_name: picar\n"
        "camera_matrix:\n  rows: 3\n  cols: 3\n  data: [500.0, 0.0, 320.0, 0.0, 501.0, 240.0,"
        " 0.0, 0.0, 1.0]\ndistortion_model: plumb_bob\n"
        "distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [-0.2, 0.05, 0.0, 0.0, 0.0]\n"
    )
    cam = CameraModel.load(path)
    assert (cam.fx, cam.fy, cam.cx) == (500.0, 501.0, 320.0)
    np.testing.assert_allclose(cam.dist, [-0.2, 0.05, 0, 0, 0])


def _good() -> dict:
    return CameraModel.default().to_dict()


@pytest.mark.parametrize(
    ("change", "key"),
    [
        ({"camera_matrix": None}, "camera_matrix"),
        ({"camera_matrix": [[600, 0, 320], [0, 600, 240]]}, "camera_matrix"),
        ({"camera_matrix": [[-600, 0, 320], [0, 600, 240], [0, 0, 1]]}, "camera_matrix"),
        ({"camera_matrix": [[600, 0, 320], [0, 600, 240], [0, 1, 1]]}, "camera_matrix"),
        ({"camera_matrix": "abc"}, "camera_matrix"),
        ({"distortion_coefficients": [0.1, 0.2, 0.3]}, "distortion_coefficients"),
        ({"distortion_coefficients": [0.1, "x", 0, 0, 0]}, "distortion_coefficients"),
        ({"image_width": 0}, "image_width"),
        ({"image_width": 640.5}, "image_width"),
        ({"image_height": "tall"}, "image_height"),
        ({"image_height": True}, "image_height"),
        ({"format": "something-else"}, "format"),
        ({"version": 7}, "version"),
    ],
)
def test_bad_values_name_the_key(tmp_path: Path, change: dict, key: str) -> None:
    data = _good()
    data.update(change)
    path = tmp_path / "cam.json"
    path.write_text(json.dumps(data))
    with pytest.raises(CameraFileError) as err:
        CameraModel.load(path)
    assert err.value.key == key
    assert key in str(err.value) and str(path) in str(err.value)


@pytest.mark.parametrize(
    "key", ["camera_matrix", "distortion_coefficients", "image_width", "image_height"]
)
def test_missing_key_is_named(tmp_path: Path, key: str) -> None:
    data = _good()
    del data[key]
    path = tmp_path / "cam.json"
    path.write_text(json.dumps(data))
    with pytest.raises(CameraFileError, match=f"'{key}': is missing"):
        CameraModel.load(path)


@pytest.mark.parametrize(
    "text",
    [
        "",
        "{not json",
        "[1, 2, 3]",
        "%YAML:1.0\ncamera_matrix: [1, 2\n",
        "\x00\x01binary",
        "image_width: 640\n",
    ],
)
def test_corrupt_files_give_a_clear_error(tmp_path: Path, text: str) -> None:
    path = tmp_path / "cam.yaml"
    path.write_text(text)
    with pytest.raises(CameraFileError):
        CameraModel.load(path)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(CameraFileError, match="no such file"):
        CameraModel.load(tmp_path / "nope.json")


def test_project_matches_pinhole_without_distortion() -> None:
    cam = CameraModel.default()
    P = np.array([[0.1, -0.2, 2.0], [0.0, 0.0, 1.0], [0.3, 0.1, -1.0]])
    uv = cam.project(P)
    np.testing.assert_allclose(uv[:2], [[350.0, 180.0], [320.0, 240.0]])
    assert np.all(np.isnan(uv[2]))


def test_undistort_inverts_project_to_the_image_corners() -> None:
    # Distorted pixels all over the image, including the corners of a wide lens.
    rng = np.random.default_rng(1)
    px = np.vstack(
        [rng.uniform([0, 0], [639, 479], size=(200, 2)), [[0, 0], [639, 0], [639, 479], [0, 479]]]
    )
    und = WIDE.undistort_pixels(px)
    rays = np.c_[(und - [WIDE.cx, WIDE.cy]) / [WIDE.fx, WIDE.fy], np.ones(len(und))]
    np.testing.assert_allclose(WIDE.project(rays * 3.0), px, atol=1e-6)
    # ... and undistorted pixels are the ideal pinhole projection of the same rays
    np.testing.assert_allclose(WIDE.project_undistorted(rays), und, atol=1e-9)
    # barrel distortion: corners of the image are further out once undistorted
    assert np.linalg.norm(und[-4] - [WIDE.cx, WIDE.cy]) > np.linalg.norm(
        px[-4] - [WIDE.cx, WIDE.cy]
    )


def test_pixels_beyond_the_lens_fold_are_nan() -> None:
    # This polynomial turns back (r_d has a maximum) inside the image: no ray maps to the corner.
    folded = CameraModel.from_params(
        330.0, 330.0, 320.0, 240.0, 640, 480, dist=(-0.32, 0.12, 0.0, 0.0, -0.02)
    )
    px = np.array([[0.0, 0.0], [320.0, 240.0], [400.0, 300.0]])
    xy = folded.undistort_normalized(px)
    assert np.all(np.isnan(xy[0])) and np.all(np.isnan(folded.undistort_pixels(px)[0]))
    np.testing.assert_allclose(folded.project(np.c_[xy[1:], [1.0, 1.0]]), px[1:], atol=1e-6)


def test_a_non_finite_ray_is_no_solution_for_any_pixel() -> None:
    # The residual that decides "converged" must not score a NaN ray as the point (0, 0), which
    # reprojects exactly onto the principal point.
    err = WIDE._residual(np.array([[np.nan, np.nan], [0.0, 0.0]]), np.array([[WIDE.cx, WIDE.cy]]))
    assert np.isinf(err[0]) and err[1] < 1e-9


def test_shapes_are_checked() -> None:
    cam = CameraModel.default()
    assert cam.undistort_pixels(np.zeros((0, 2))).shape == (0, 2)
    with pytest.raises(ValueError):
        cam.undistort_pixels(np.zeros((3, 3)))
    with pytest.raises(ValueError):
        cam.project(np.zeros((3, 2)))


def test_scaled_keeps_the_field_of_view() -> None:
    half = WIDE.scaled(320, 240)
    ray = np.array([[0.4, -0.25, 1.0]])
    np.testing.assert_allclose((half.project(ray) + 0.5) * 2.0, WIDE.project(ray) + 0.5)


def test_half_fov_through_the_lens() -> None:
    import math

    from vision.scenes import wide_lens

    hx, hy = CameraModel.default().half_fov()
    assert hx == pytest.approx(math.atan(319 / 600)) and hy == pytest.approx(math.atan(239 / 600))
    wide = wide_lens()
    pinhole = math.atan(min(wide.cx, wide.width - 1 - wide.cx) / wide.fx)
    assert wide.half_fov()[0] > pinhole + math.radians(5)  # barrel distortion widens the view
