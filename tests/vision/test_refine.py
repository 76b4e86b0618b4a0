"""Sub-pixel refinement of the outer corners, measured against the renderer's exact corners."""

from __future__ import annotations

import math

import cv2
import numpy as np

from vision.camera import CameraModel
from vision.decoders import make_decoder
from vision.refine import refine_corners
from vision.scenes import tag_scene


def _errors(camera: CameraModel, ranges, seed: int, decoder: str = "zxing"):
    rng = np.random.default_rng(seed)
    dec = make_decoder(decoder)
    raw, ref = [], []
    for r in ranges:
        sc = tag_scene(
            r,
            float(rng.uniform(-1.0, 1.0)),
            rng,
            camera=camera,
            blur_sigma=float(rng.uniform(0.4, 1.0)),
            noise_sigma=float(rng.uniform(2, 6)),
        )
        out = sc.render(rng)
        truth = out.corners[sc.tags[0].tag_id]
        gray = np.asarray(cv2.cvtColor(out.image, cv2.COLOR_BGR2GRAY), np.uint8)
        dets = dec.decode(gray)
        if not dets:
            continue
        res = refine_corners(gray, dets[0].corners, camera)
        raw.append(np.linalg.norm(dets[0].corners - truth, axis=1).mean())
        ref.append(np.linalg.norm(res.corners - truth, axis=1).mean() if res.refined else np.nan)
    return np.array(raw), np.array(ref)


def test_zxing_corners_refined_below_half_a_pixel() -> None:
    raw, ref = _errors(CameraModel.default(), np.linspace(0.35, 1.4, 14), seed=3)
    assert len(ref) >= 10
    assert np.mean(np.isfinite(ref)) >= 0.8  # refined in most cases
    assert np.nanmedian(ref) <= 0.2 and np.nanmax(ref) <= 0.5
    assert np.nanmedian(ref) < 0.5 * np.median(raw)  # much better than zxing's integer corners


def test_refinement_with_a_strongly_distorted_lens() -> None:
    cam = CameraModel.from_params(560, 560, 322, 236, 640, 480, dist=(-0.32, 0.11, 0, 0, -0.015))
    raw, ref = _errors(cam, np.linspace(0.4, 1.2, 10), seed=8)
    assert len(ref) >= 7
    assert np.nanmedian(ref) <= 0.25 and np.nanmax(ref) <= 0.5


def test_undistorted_corners_are_consistent_with_the_lens() -> None:
    cam = CameraModel.from_params(560, 560, 322, 236, 640, 480, dist=(-0.32, 0.11, 0, 0, -0.015))
    rng = np.random.default_rng(2)
    sc = tag_scene(0.6, 0.3, rng, camera=cam, bearing_rad=math.radians(20))
    out = sc.render(rng)
    gray = np.asarray(cv2.cvtColor(out.image, cv2.COLOR_BGR2GRAY), np.uint8)
    det = make_decoder("zxing").decode(gray)[0]
    res = refine_corners(gray, det.corners, cam)
    assert res.refined
    assert np.allclose(cam.undistort_pixels(res.corners), res.corners_undistorted, atol=1e-3)
    truth_u = cam.undistort_pixels(out.corners[sc.tags[0].tag_id])
    assert np.linalg.norm(res.corners_undistorted - truth_u, axis=1).max() < 0.5


def test_undistorted_corners_are_consistent_with_a_skewed_lens() -> None:
    K = np.array([[560.0, 4.0, 322.0], [0.0, 560.0, 236.0], [0.0, 0.0, 1.0]])  # skew 4 px
    cam = CameraModel(K=K, dist=np.array([-0.32, 0.11, 0, 0, -0.015]), width=640, height=480)
    rng = np.random.default_rng(2)
    sc = tag_scene(0.6, 0.3, rng, camera=cam, bearing_rad=math.radians(20))
    out = sc.render(rng)
    gray = np.asarray(cv2.cvtColor(out.image, cv2.COLOR_BGR2GRAY), np.uint8)
    res = refine_corners(gray, make_decoder("zxing").decode(gray)[0].corners, cam)
    assert res.refined
    assert np.allclose(cam.undistort_pixels(res.corners), res.corners_undistorted, atol=1e-3)
    truth_u = cam.undistort_pixels(out.corners[sc.tags[0].tag_id])
    assert np.linalg.norm(res.corners_undistorted - truth_u, axis=1).max() < 0.5


def test_nothing_to_refine_returns_the_rough_corners() -> None:
    flat = np.full((480, 640), 128, np.uint8)
    quad = np.array([[300.0, 200], [360, 200], [360, 260], [300, 260]])
    res = refine_corners(flat, quad)
    assert not res.refined and np.array_equal(res.corners, quad)
    off_image = quad + [600, 0]
    assert not refine_corners(flat, off_image).refined
    assert not refine_corners(flat, np.full((4, 2), np.nan)).refined


def test_uneven_light_across_the_code() -> None:
    """Light falling from 0.5x to 1.5x across the code: corners stay within 0.3 px."""
    rng = np.random.default_rng(6)
    dec = make_decoder("zxing")
    errs = []
    for r in np.linspace(0.4, 1.2, 8):
        sc = tag_scene(r, float(rng.uniform(-0.8, 0.8)), rng, blur_sigma=0.7, noise_sigma=3.0)
        out = sc.render(rng)
        truth = out.corners[sc.tags[0].tag_id]
        gray = np.asarray(cv2.cvtColor(out.image, cv2.COLOR_BGR2GRAY).astype(np.float64), np.uint8)
        c, side = truth.mean(axis=0), np.linalg.norm(truth[1] - truth[0])
        ramp = 1.0 + 0.5 * np.clip((np.arange(gray.shape[1]) - c[0]) / side, -1.0, 1.0)
        gray = np.clip(gray * ramp[None, :], 0, 255).astype(np.uint8)
        dets = dec.decode(gray)
        if not dets:
            continue
        res = refine_corners(gray, dets[0].corners)
        assert res.refined
        errs.append(np.linalg.norm(res.corners - truth, axis=1).mean())
    assert len(errs) >= 6
    assert np.median(errs) < 0.15 and np.max(errs) < 0.3
