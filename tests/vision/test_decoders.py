"""Decoders: the text, the corner order (TL, TR, BR, BL of the symbol) for every back end at
every in-plane rotation, the fallback when a library is missing, and bad images."""

from __future__ import annotations

import logging
import math

import cv2
import numpy as np
import pytest

from vision import decoders
from vision.camera import CameraModel
from vision.decoders import DecoderError, OpenCvDecoder, as_gray, make_decoder
from vision.mounting import R_BASE_OPTICAL0
from vision.payload import encode_payload
from vision.render import TagPlacement, render_frame
from vision.scenes import CAMERA_HEIGHT

ALL = ("zxing", "pyzbar", "opencv")


def _roll(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def render_rolled(roll_deg: float, seed: int = 0, range_m: float = 0.5, yaw: float = 0.3):
    """A tag at ``range_m`` seen by a camera rolled about its optical axis by ``roll_deg``."""
    rng = np.random.default_rng(seed)
    tag = TagPlacement(7, range_m, 0.02, CAMERA_HEIGHT, math.pi + yaw, 0.10)
    R = R_BASE_OPTICAL0 @ _roll(math.radians(roll_deg))
    return render_frame(
        CameraModel.default(),
        R,
        np.array([0.0, 0.0, CAMERA_HEIGHT]),
        (tag,),
        rng,
        blur_sigma=0.5,
        noise_sigma=2.0,
    )


@pytest.mark.parametrize("name", ALL)
@pytest.mark.parametrize("roll", [0, 90, 180, 270, 33])
def test_corner_order_follows_the_symbol(name: str, roll: int) -> None:
    r = render_rolled(roll)
    truth = r.corners[7]
    dets = make_decoder(name).decode(cv2.cvtColor(r.image, cv2.COLOR_BGR2GRAY))
    ours = [d for d in dets if d.text == encode_payload(7, 0.10)]
    assert len(ours) == 1, f"{name} read {[d.text for d in dets]}"
    err = np.linalg.norm(ours[0].corners - truth, axis=1)
    side = np.linalg.norm(truth[1] - truth[0])
    # right order: every corner near its own truth; a rotated order is off by a side or more
    assert err.max() < 0.1 * side, (name, roll, err, side)
    assert ours[0].corners.dtype == np.float64 and ours[0].decoder == name


def test_pyzbar_raw_points_differ_from_its_convex_hull() -> None:
    """The trap FACTS.md names: the hull polygon loses the order; the raw points keep it."""
    from pyzbar import pyzbar

    wrong = 0
    for roll in (0, 90, 180, 270):
        r = render_rolled(roll)
        gray = np.asarray(cv2.cvtColor(r.image, cv2.COLOR_BGR2GRAY), np.uint8)
        hull = np.array([(p.x, p.y) for p in pyzbar.decode(gray)[0].polygon], dtype=float)
        if hull.shape == (4, 2):
            # zbar's order TL, BL, BR, TR would be hull order if the hull kept it
            wrong += int(np.linalg.norm(hull[[0, 3, 2, 1]] - r.corners[7], axis=1).max() > 5)
        ours = make_decoder("pyzbar").decode(gray)[0].corners
        assert np.linalg.norm(ours - r.corners[7], axis=1).max() < 5.0
    assert wrong >= 1  # the hull does scramble the order for some rotation


def test_missing_library_falls_back_to_opencv(monkeypatch, caplog) -> None:
    def broken(**_):
        raise ImportError("Unable to find zbar shared library")

    monkeypatch.setitem(decoders._FACTORIES, "pyzbar", broken)
    with caplog.at_level(logging.WARNING, logger="vision.decoders"):
        dec = make_decoder("pyzbar")
    assert isinstance(dec, OpenCvDecoder)
    assert "falling back" in caplog.text and "zbar" in caplog.text


def test_unknown_decoder_and_options_are_refused() -> None:
    with pytest.raises(DecoderError, match="unknown decoder 'zbarx'"):
        make_decoder("zbarx")
    with pytest.raises(DecoderError, match="binarizer"):
        make_decoder("zxing", binarizers=("Nope",))


def test_an_option_the_decoder_does_not_take_is_a_decoder_error() -> None:
    for name in ("zxing", "opencv"):
        with pytest.raises(DecoderError, match="roi_scal.*check the decoder options"):
            make_decoder(name, roi_scal=2.0)


def test_bad_images_give_clear_errors() -> None:
    with pytest.raises(DecoderError, match="uint8"):
        as_gray(np.zeros((480, 640), np.float32))
    with pytest.raises(DecoderError, match="too small"):
        as_gray(np.zeros((0, 0), np.uint8))
    with pytest.raises(DecoderError, match="shape"):
        as_gray(np.zeros((4, 480, 640, 3), np.uint8))
    rng = np.random.default_rng(5)
    noise = rng.integers(0, 256, (480, 640), dtype=np.uint8)
    for name in ALL:
        assert make_decoder(name).decode(noise) == []  # a corrupt frame: nothing, no crash


def test_zxing_roi_retry_reads_more_far_codes() -> None:
    """The upscaled-region retry and the second binarizer read far codes plain zxing misses."""
    from vision.scenes import tag_scene

    rng = np.random.default_rng(11)
    plain = make_decoder("zxing", binarizers=("LocalAverage",), roi_retry=False)
    ours = make_decoder("zxing")
    n_plain = n_ours = 0
    for _ in range(30):
        sc = tag_scene(
            float(rng.uniform(1.3, 1.9)),
            float(rng.uniform(-1.0, 1.0)),
            rng,
            blur_sigma=0.8,
            noise_sigma=4.0,
        )
        gray = np.asarray(cv2.cvtColor(sc.render(rng).image, cv2.COLOR_BGR2GRAY), np.uint8)
        text = sc.tags[0].payload
        n_plain += any(d.text == text for d in plain.decode(gray))
        n_ours += any(d.text == text for d in ours.decode(gray))
    assert n_ours > n_plain
