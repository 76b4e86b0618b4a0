"""The grey render (``render_frame(..., grey=True)``: one channel, for the sensor) is the grey of
the colour render (``cv2.COLOR_BGR2GRAY``) on the poses of ``test_render_equivalence.py``:
near, far, turned, rolled, cut by the border, several cards, backs and edge-on, with and
without lens distortion, background, blur and looks; its truth is the colour render's.

Tolerance without noise: the colour frame rounds to whole grey levels in each of its three
channels at every stage (card warp, lens remap, blur), the grey frame in its one channel, so
the grey of the colour frame and the grey frame differ by up to 1 level, and by 2 where the
roundings add up: at most :data:`TWO_LEVEL_FRACTION` of the pixels (a few hundred of 307200
seen), none by more. With noise: the noise's standard deviation (noisy minus clean frame) is
that of the grey of the colour frame's independent channel noise, ``0.668 sigma``, within
:data:`NOISE_STD_TOL`.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from tests.vision.test_render_equivalence import CAMERAS, DEGRADATIONS, T0, _scenes
from vision.compose import BT601, GREY_NOISE_SCALE
from vision.looks import Look
from vision.render import Render, render_frame

TWO_LEVEL_FRACTION = 1e-3  # pixels of a 640x480 frame that may differ by 2 grey levels
NOISE_STD_TOL = 0.03  # relative difference of the two noises' standard deviations
LOOKS = [None, Look(contrast=0.4, gradient=0.5), Look(screen_px_per_module=4)]


def _grey_of(render: Render) -> np.ndarray:
    return np.asarray(cv2.cvtColor(render.image, cv2.COLOR_BGR2GRAY), np.int16)


def _assert_same_truth(grey: Render, colour: Render) -> None:
    assert grey.visible == colour.visible and grey.drawn == colour.drawn
    assert grey.corners.keys() == colour.corners.keys() == grey.poses.keys()
    for key in colour.corners:
        np.testing.assert_array_equal(grey.corners[key], colour.corners[key])
        for a, b in zip(grey.poses[key], colour.poses[key], strict=True):
            np.testing.assert_array_equal(a, b)


def test_the_noise_scale_is_the_norm_of_opencvs_grey_weights() -> None:
    """BT601 are the weights cv2.COLOR_BGR2GRAY gives B, G and R (read off a full channel)."""
    for c, w in enumerate(BT601):
        px = np.zeros((1, 1, 3), np.uint8)
        px[0, 0, c] = 200
        assert int(cv2.cvtColor(px, cv2.COLOR_BGR2GRAY)[0, 0]) == round(200 * w)
    assert math.isclose(GREY_NOISE_SCALE, math.hypot(0.299, 0.587, 0.114))


@pytest.mark.parametrize("look", LOOKS, ids=["plain", "faded", "screen"])
@pytest.mark.parametrize("camera_name", list(CAMERAS))
@pytest.mark.parametrize("scene", list(_scenes(1.0)))
def test_grey_frames_are_the_grey_of_the_colour_frames(
    camera_name: str, scene: str, look: Look | None
) -> None:
    camera = CAMERAS[camera_name]
    tags, R = _scenes(camera.fx / 600.0)[scene]
    for i, (blur, _, background) in enumerate(DEGRADATIONS):
        args = (camera, R, T0, tags)
        colour = render_frame(*args, np.random.default_rng(i), blur, 0.0, background, look)
        grey = render_frame(*args, np.random.default_rng(i), blur, 0.0, background, look, True)
        assert grey.image.shape == (camera.height, camera.width) and grey.image.dtype == np.uint8
        d = np.abs(grey.image.astype(np.int16) - _grey_of(colour))
        assert int(d.max()) <= 2
        assert np.count_nonzero(d == 2) <= TWO_LEVEL_FRACTION * d.size
        assert float(d.mean()) < 0.5
        _assert_same_truth(grey, colour)


@pytest.mark.parametrize("camera_name", list(CAMERAS))
@pytest.mark.parametrize("sigma,background", [(3.0, True), (6.0, False)])
def test_grey_noise_is_the_grey_of_the_colour_noise(
    camera_name: str, sigma: float, background: bool
) -> None:
    """Noise = the noisy frame minus the clean one (the same seed: the same background crop)."""
    camera = CAMERAS[camera_name]
    tags, R = _scenes(camera.fx / 600.0)["several, close and hidden"]

    def frame(noise: float, grey: bool, seed: int) -> np.ndarray:
        rng = np.random.default_rng(seed)
        r = render_frame(camera, R, T0, tags, rng, 0.6, noise, background, grey=grey)
        return (r.image if grey else _grey_of(r)).astype(np.float64)

    for seed in (0, 1):
        clean_c, clean_g = frame(0.0, False, seed), frame(0.0, True, seed)
        noise_c = frame(sigma, False, seed) - clean_c
        noise_g = frame(sigma, True, seed) - clean_g
        keep = (clean_c > 4 * sigma) & (clean_c < 255 - 4 * sigma)  # no clipping at 0 or 255
        std_c, std_g = float(noise_c[keep].std()), float(noise_g[keep].std())
        assert std_g == pytest.approx(std_c, rel=NOISE_STD_TOL)
        assert std_c == pytest.approx(GREY_NOISE_SCALE * sigma, rel=NOISE_STD_TOL)
        assert abs(float(noise_g[keep].mean())) < 0.05 * sigma  # no bias
