"""Real photos (ZXing's black-box QR sets): each decoder's read rate per set; the default must
read at least as many as pyzbar in every set, and at least ZXing's own pass count at 0 deg.

Each test runs on the handful of photos per set in tests/data/qr_real (always) and on the full
sets when they are beside the repository (../shared/data/qr_real; skipped otherwise). On a
slice the pass count is re-derived from ZXing's: a set of N photos of which ZXing must read F
may miss at most N - F, so k of its photos must give at least k - (N - F) reads.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from tests.images import read_gray
from vision.decoders import DEFAULT_DECODER, make_decoder

REAL = "qr_real"
# ZXing's QRCodeBlackBox tests: (photos in the set, photos that must pass at rotation 0)
MUST_PASS = {
    "qrcode-1": (20, 17),
    "qrcode-2": (35, 32),
    "qrcode-3": (42, 38),
    "qrcode-4": (48, 36),
    "qrcode-5": (19, 19),
    "qrcode-6": (15, 15),
}
SLICE, FULL = "slice", "full"


@pytest.fixture(params=[SLICE, FULL])
def photos(
    request: pytest.FixtureRequest, data_slices: Path, shared_data: Callable[[str], Path]
) -> tuple[str, Path]:
    """(slice or full, the directory holding the photo sets)."""
    if request.param == SLICE:
        return SLICE, data_slices / REAL
    return FULL, shared_data(REAL)


def read_set(root: Path, name: str, decoder: str) -> tuple[int, int]:
    dec = make_decoder(decoder)
    ok = total = 0
    for png in sorted((root / name).glob("*.png")):
        expected = png.with_suffix(".txt").read_bytes().decode("utf-8")
        gray = read_gray(png)
        total += 1
        ok += any(d.text == expected for d in dec.decode(gray))
    return ok, total


@pytest.mark.parametrize("name", sorted(MUST_PASS))
def test_default_at_least_as_robust_as_pyzbar(photos: tuple[str, Path], name: str) -> None:
    kind, root = photos
    ours, total = read_set(root, name, DEFAULT_DECODER)
    zbar, _ = read_set(root, name, "pyzbar")
    size, must_pass = MUST_PASS[name]
    if kind == FULL:
        assert total == size, (name, total)
    assert total > 0
    assert ours >= zbar, (name, ours, zbar, total)
    assert ours >= total - (size - must_pass), (name, ours, total)


def test_opencv_fallback_reads_real_photos_too(photos: tuple[str, Path]) -> None:
    ok, total = read_set(photos[1], "qrcode-3", "opencv")  # measured: 31 of 42, 3 of the 5
    assert total > 0 and ok >= total // 2


def test_multi_code_image(photos: tuple[str, Path]) -> None:
    root = photos[1] / "multi-qrcode-1"
    expected = (root / "expected.txt").read_text(encoding="utf-8").splitlines()
    gray = read_gray(root / "1.png")
    texts = {d.text for d in make_decoder(DEFAULT_DECODER).decode(gray)}
    assert {e for e in expected if e} <= texts
