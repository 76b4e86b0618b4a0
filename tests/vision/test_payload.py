"""The landmark payload format: round trip, strictness, capacity of a version-1 QR code."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import zxingcpp

from vision.payload import TagPayload, encode_payload, parse_payload, qr_modules


@pytest.mark.parametrize(
    ("tag_id", "size_m", "text"),
    [
        (0, None, "PSLAM1:0"),
        (12, None, "PSLAM1:12"),
        (12, 0.1, "PSLAM1:12:100"),
        (9999, 9.999, "PSLAM1:9999:9999"),
        (7, 0.0254, "PSLAM1:7:25"),
    ],
)
def test_encode_and_parse_round_trip(tag_id: int, size_m: float | None, text: str) -> None:
    assert encode_payload(tag_id, size_m) == text
    p = parse_payload(text)
    assert p == TagPayload(tag_id, None if size_m is None else round(size_m * 1000) / 1000, 1)


@pytest.mark.parametrize(
    "text",
    [
        "",
        "hello",
        "PSLAM1",
        "PSLAM1:",
        "PSLAM1:012",
        "PSLAM1:12:",
        "PSLAM1:12:0",
        "PSLAM1:12:0100",
        "PSLAM1:10000",
        "PSLAM1:12:100:5",
        "pslam1:12",
        "PSLAM1:-3",
        "PSLAM1:1 2",
        "PSLAM2:12",
        "PSLAM1:12:1e2",
        "http://example.com/PSLAM1:12",
        "PSLAM1:12\x00",
        "PSLAM1:١٢",
    ],
)
def test_foreign_or_malformed_text_is_none(text: str) -> None:
    assert parse_payload(text) is None


def test_parse_tolerates_whitespace_bytes_and_junk_types() -> None:
    assert parse_payload("  PSLAM1:5:80\n") == TagPayload(5, 0.08, 1)
    assert parse_payload(b"PSLAM1:5") == TagPayload(5, None, 1)
    assert parse_payload(b"\xff\xfe") is None
    assert parse_payload(None) is None
    assert parse_payload(12) is None  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("tag_id", "size_m"),
    [(-1, None), (10000, None), (1.5, None), (True, None), (1, 0.0), (1, 10.0), (1, float("nan"))],
)
def test_encode_refuses_out_of_range(tag_id: object, size_m: float | None) -> None:
    with pytest.raises(ValueError):
        encode_payload(tag_id, size_m)  # type: ignore[arg-type]


@pytest.mark.parametrize("ecc", ["M", "Q"])
def test_longest_payload_fits_version_1_and_decodes(ecc: str) -> None:
    text = encode_payload(9999, 9.999)
    modules = qr_modules(text, ecc)
    assert modules.shape == (21, 21)
    img = np.full((29, 29), 255, np.uint8)
    img[4:25, 4:25] = np.where(modules, 0, 255)
    img = np.asarray(cv2.resize(img, None, fx=8, fy=8, interpolation=cv2.INTER_NEAREST), np.uint8)
    (res,) = zxingcpp.read_barcodes(img)
    assert res.text == text
    assert res.ec_level == ecc
    assert parse_payload(res.text) == TagPayload(9999, 9.999, 1)


def test_every_id_decodes_back_for_a_sample() -> None:
    rng = np.random.default_rng(3)
    for tag_id in rng.integers(0, 10000, size=20):
        text = encode_payload(int(tag_id), 0.1)
        img = np.full((29, 29), 255, np.uint8)
        img[4:25, 4:25] = np.where(qr_modules(text), 0, 255)
        img = np.asarray(
            cv2.resize(img, None, fx=4, fy=4, interpolation=cv2.INTER_NEAREST), np.uint8
        )
        (res,) = zxingcpp.read_barcodes(img)
        assert parse_payload(res.text) == TagPayload(int(tag_id), 0.1, 1)
