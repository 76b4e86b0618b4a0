"""Real photos (ZXing's black-box QR sets): each decoder's read rate per set; the default must
read at least as many as pyzbar in every set, and at least ZXing's own pass count at 0 deg."""

from __future__ import annotations

from pathlib import Path

import cv2
import pytest

from vision.decoders import DEFAULT_DECODER, make_decoder

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT.parent / "shared" / "data" / "qr_real"
# ZXing's QRCodeBlackBox tests: images that must pass at rotation 0 (PROVENANCE.md)
FLOOR = {
    "qrcode-1": 17,
    "qrcode-2": 32,
    "qrcode-3": 38,
    "qrcode-4": 36,
    "qrcode-5": 19,
    "qrcode-6": 15,
}


def read_set(name: str, decoder: str) -> tuple[int, int]:
    dec = make_decoder(decoder)
    ok = total = 0
    for png in sorted((DATA / name).glob("*.png")):
        expected = png.with_suffix(".txt").read_bytes().decode("utf-8")
        gray = cv2.imread(str(png), cv2.IMREAD_GRAYSCALE)
        assert gray is not None, png
        total += 1
        ok += any(d.text == expected for d in dec.decode(gray))
    return ok, total


@pytest.mark.parametrize("name", sorted(FLOOR))
def test_default_at_least_as_robust_as_pyzbar(name: str) -> None:
    assert DATA.is_dir(), f"real photos missing: {DATA}"
    ours, total = read_set(name, DEFAULT_DECODER)
    zbar, _ = read_set(name, "pyzbar")
    assert total > 0
    assert ours >= zbar, (name, ours, zbar, total)
    assert ours >= FLOOR[name], (name, ours, total)


def test_opencv_fallback_reads_real_photos_too() -> None:
    ok, total = read_set("qrcode-3", "opencv")
    assert ok >= total // 2


def test_multi_code_image() -> None:
    expected = (DATA / "multi-qrcode-1" / "expected.txt").read_text(encoding="utf-8").splitlines()
    gray = cv2.imread(str(DATA / "multi-qrcode-1" / "1.png"), cv2.IMREAD_GRAYSCALE)
    texts = {d.text for d in make_decoder(DEFAULT_DECODER).decode(gray)}
    assert {e for e in expected if e} <= texts
