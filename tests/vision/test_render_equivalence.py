"""The renderer (background reused, only the pixels near the cards redrawn: ``vision.compose``)
gives the frames the whole-frame pipeline gave (``render_reference``, the renderer before
issue 9), on a set of poses: near, far, turned, rolled, cut by the image border, several cards
(close together, overlapping, hidden), backs and edge-on cards, with and without lens
distortion, background, blur, noise and looks.

Tolerance: without noise every pixel is identical. With noise a pixel may differ by 1 grey
level where ``sigma * n`` rounds at a tie (the noise is added as integers now, in floating
point before): at most :data:`TIE_FRACTION` of the pixels. The truth (corners, poses, what is
visible and drawn) is identical.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hardware.sim.camera import FrameRecipe, SimRenderer, camera_pose_in_map
from hardware.sim.config import SimConfig
from hardware.sim.world import default_world
from tests.vision.render_reference import render_frame_reference, render_plane_reference
from vision.camera import CameraModel
from vision.compose import _regions, blur_radius
from vision.looks import Look
from vision.mounting import R_BASE_OPTICAL0
from vision.render import Render, TagPlacement, render_frame, render_plane
from vision.scenes import chessboard_texture, wide_lens

TIE_FRACTION = 1e-4  # pixels (x channels) that may differ by 1 grey level with noise
WIDE = CameraModel.from_params(
    330.0, 332.0, 318.0, 243.0, 640, 480, dist=(-0.28, 0.07, 0.0008, -0.0005, -0.006)
)
CAMERAS = {"pinhole": CameraModel.default(), "wide": WIDE}
T0 = np.array([0.0, 0.0, 0.12])
PI = math.pi


def _roll(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return R_BASE_OPTICAL0 @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _tilt(angle: float) -> np.ndarray:
    """The level camera pitched down by ``angle`` (about its optical x axis)."""
    c, s = math.cos(angle), math.sin(angle)
    return R_BASE_OPTICAL0 @ np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


# name -> (tags, R_world_optical); k scales ranges so both cameras see the codes alike
def _scenes(k: float) -> dict[str, tuple[list[TagPlacement], np.ndarray]]:
    level = R_BASE_OPTICAL0
    return {
        "near": ([TagPlacement(5, 0.16, 0.0, 0.12, PI)], level),
        "far": ([TagPlacement(6, 3.0 * k, 0.1, 0.12, PI - 0.2)], level),
        "turned and tilted": ([TagPlacement(7, 0.7 * k, -0.1, 0.05, PI + 0.9)], _tilt(0.2)),
        "rolled": (
            [
                TagPlacement(17, 0.6 * k, 0.0, 0.12, PI + 0.25),
                TagPlacement(4021, 1.0 * k, 0.35 * k, 0.12, PI - 0.2),
            ],
            _roll(math.radians(-35.0)),
        ),
        "cut by the borders": (
            [
                TagPlacement(1, 1.0 * k, 0.53 * k, 0.12, PI),  # the left border
                TagPlacement(2, 0.5 * k, 0.0, 0.30, PI),  # the top border
                TagPlacement(3, 0.6 * k, -0.33 * k, -0.05, PI),  # the bottom right corner
            ],
            level,
        ),
        "several, close and hidden": (
            [
                TagPlacement(1, 2.0 * k, 0.0, 0.12, PI),  # hidden behind 2
                TagPlacement(2, 1.0 * k, 0.0, 0.12, PI),
                TagPlacement(3, 1.0 * k, 0.145 * k, 0.12, PI),  # a few pixels beside 2
                TagPlacement(4, 1.5 * k, -0.2 * k, 0.14, PI + 0.4),
                TagPlacement(8, 0.8 * k, -0.3 * k, 0.10, PI - 0.5),
            ],
            level,
        ),
        "backs and edge-on": (
            [
                TagPlacement(1, 1.0, 0.3, 0.12, 0.0),  # its back
                TagPlacement(2, 1.0, 0.0, 0.12, PI / 2 + 0.05),  # edge-on: a blank card
                TagPlacement(3, -1.0, 0.0, 0.12, 0.0),  # behind the camera
                TagPlacement(4, 1.0, -0.3, 0.12, PI - math.radians(70)),
            ],
            level,
        ),
        "nothing": ([], level),
    }


DEGRADATIONS = [(0.6, 3.0, True), (0.0, 0.0, True), (1.0, 0.0, False), (0.4, 6.0, False)]


def _assert_same_image(new: np.ndarray, ref: np.ndarray, noisy: bool) -> None:
    assert new.shape == ref.shape and new.dtype == ref.dtype == np.uint8
    d = np.abs(new.astype(np.int16) - ref.astype(np.int16))
    if not noisy:
        assert int(d.max()) == 0, f"{int(np.count_nonzero(d))} pixels differ"
        return
    assert int(d.max()) <= 1
    assert np.count_nonzero(d) <= TIE_FRACTION * d.size


def _assert_same_truth(new: Render, ref: Render) -> None:
    assert new.visible == ref.visible and new.drawn == ref.drawn
    assert new.corners.keys() == ref.corners.keys() == new.poses.keys()
    for key in ref.corners:
        np.testing.assert_array_equal(new.corners[key], ref.corners[key])
        np.testing.assert_array_equal(new.poses[key][0], ref.poses[key][0])
        np.testing.assert_array_equal(new.poses[key][1], ref.poses[key][1])


@pytest.mark.parametrize("camera_name", list(CAMERAS))
@pytest.mark.parametrize("scene", list(_scenes(1.0)))
def test_frames_equal_the_whole_frame_pipeline(camera_name: str, scene: str) -> None:
    camera = CAMERAS[camera_name]
    tags, R = _scenes(camera.fx / 600.0)[scene]
    for i, (blur, noise, background) in enumerate(DEGRADATIONS):
        new = render_frame(camera, R, T0, tags, np.random.default_rng(i), blur, noise, background)
        ref = render_frame_reference(
            camera, R, T0, tags, np.random.default_rng(i), blur, noise, background
        )
        _assert_same_image(new.image, ref.image, noise > 0)
        _assert_same_truth(new, ref)


def test_the_scenes_draw_what_they_are_named_for() -> None:
    """The scenes above do exercise the cases (cards drawn, cut, hidden, close)."""
    cam = CameraModel.default()
    scenes = _scenes(1.0)
    rng = np.random.default_rng(0)
    cut_tags, R = scenes["cut by the borders"]
    cut = render_frame(cam, R, T0, cut_tags, rng)
    assert cut.drawn == (1, 2, 3) and cut.visible == ()
    several, R = scenes["several, close and hidden"]
    r = render_frame(cam, R, T0, several, rng)
    assert r.drawn == (1, 2, 3, 4, 8) and 1 not in r.visible and {2, 3} <= set(r.visible)
    gap = r.corners[2][:, 0].min() - r.corners[3][:, 0].max()  # the codes' gap, px
    module = (r.corners[2][1, 0] - r.corners[2][0, 0]) / 21
    assert 0 < gap - 8 * module < 2 * blur_radius(0.6) + 4  # their cards almost touch
    near, R = scenes["near"]
    assert render_frame(cam, R, T0, near, rng).visible == (5,)


def test_cards_whose_redraws_would_overlap_are_redrawn_together() -> None:
    """Regions within the gap of each other are one, also when a union reaches a third."""
    boxes = [(0, 0, 10, 10), (13, 0, 20, 10), (100, 100, 110, 110), (22, 9, 30, 40), (40, 0, 50, 5)]
    assert sorted(_regions(boxes, 4)) == [[0, 1, 3], [2], [4]]
    assert sorted(_regions(boxes, 3)) == [[0], [1, 3], [2], [4]]
    assert _regions([], 4) == []
    # 2 is near neither 0 nor 1, but near the box of the region they make
    chain = [(0, 0, 10, 10), (11, 11, 20, 20), (21, 0, 30, 5)]
    assert _regions(chain, 3) == [[0, 1, 2]]
    assert sorted(_regions(chain[1:], 3)) == [[0], [1]]


@pytest.mark.parametrize("blur", [0.3, 0.6, 0.8, 1.0, 1.4])
def test_blur_radius_is_opencvs(blur: float) -> None:
    """The region margin is the radius of the kernel cv2.GaussianBlur uses: blurring an impulse
    spreads it exactly that far."""
    img = np.zeros((41, 41), np.uint8)
    img[20, 20] = 255
    import cv2

    out = cv2.GaussianBlur(img, (0, 0), blur)
    reach = int(np.max(np.abs(np.argwhere(out > 0) - 20)))
    assert reach <= blur_radius(blur)
    assert (int(round(blur * 6 + 1)) | 1) // 2 == blur_radius(blur)


@pytest.mark.parametrize("look", [Look(contrast=0.4, gradient=0.5), Look(screen_px_per_module=4)])
def test_looks_equal_the_whole_frame_pipeline(look: Look) -> None:
    """A look draws from the rng while the cards are textured: the order is kept."""
    tags, R = _scenes(1.0)["several, close and hidden"]
    for camera in CAMERAS.values():
        new = render_frame(camera, R, T0, tags, np.random.default_rng(4), look=look)
        ref = render_frame_reference(camera, R, T0, tags, np.random.default_rng(4), look=look)
        _assert_same_image(new.image, ref.image, True)
        _assert_same_truth(new, ref)


def test_the_simulated_cameras_frames_equal_the_whole_frame_pipeline() -> None:
    """Frames of the simulated car on its circle in the default world (what the service
    renders), through the renderer the simulated camera holds."""
    cfg = SimConfig()
    world = default_world()
    renderer = SimRenderer.of(world, cfg, CameraModel.default(), seed=3)
    shown = 0
    for k in range(40):
        a = 2 * PI * k / 40
        pose = np.array([0.8 * math.cos(a), 0.8 * math.sin(a), a + PI / 2])
        recipe = FrameRecipe(k, 0.025 * k, pose, 0.3 * math.sin(3 * a), 0.0)
        new = renderer.render(recipe)
        R, t = camera_pose_in_map(pose, *cfg.mounting.transform(recipe.pan, recipe.tilt))
        ref = render_frame_reference(
            renderer.model,
            R,
            t,
            renderer.tags,
            np.random.default_rng([renderer.seed, k]),
            blur_sigma=cfg.blur_sigma,
            noise_sigma=cfg.image_noise_sigma,
            background=cfg.background,
        )
        _assert_same_image(new.image, ref.image, cfg.image_noise_sigma > 0)
        _assert_same_truth(new, ref)
        shown += bool(new.drawn)
    assert shown >= 10  # cards were in view in many of the frames


@pytest.mark.parametrize("camera", [CameraModel.default(), wide_lens()], ids=["pinhole", "wide"])
def test_planes_equal_the_whole_frame_pipeline(camera: CameraModel) -> None:
    """render_plane (the calibration boards) through the same composition."""
    tex = chessboard_texture((11, 8), 40)
    h, w = tex.shape
    Wm, Hm = w / 40 * 0.022, h / 40 * 0.022
    for i, (yaw, dist) in enumerate([(0.0, 0.4), (0.5, 0.3), (-0.4, 0.6)]):
        c, s = math.cos(yaw), math.sin(yaw)
        ex, ey = np.array([c, 0.0, s]), np.array([0.0, 1.0, 0.0])
        tl = np.array([0.0, 0.0, dist]) - ex * Wm / 2 - ey * Hm / 2
        corners = np.array([tl, tl + ex * Wm, tl + ex * Wm + ey * Hm, tl + ey * Hm])
        args = (camera, np.eye(3), np.zeros(3), tex, corners)
        new = render_plane(*args, np.random.default_rng(i))
        ref = render_plane_reference(*args, np.random.default_rng(i))
        _assert_same_image(new, ref, True)
