"""The QR cascade's first pass is a superset of plain ``zxingcpp.read_barcodes``: on every real
photo and on renders of codes on screens (moire), inverted, faded, in glare and uneven light, the
default decoder reads every QR code that zxing-cpp with its default options reads."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.images import read_gray
from vision.decoders import ZxingDecoder, make_decoder, missed_reads, zxing_default_reads
from vision.looks import Look
from vision.scenes import tag_scene

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "qr_real"
LOOKS = {
    "screen2": Look(screen_px_per_module=2),
    "screen3": Look(screen_px_per_module=3),
    "screen6": Look(screen_px_per_module=6),
    "dark_mode": Look(invert=True),
    "dark_screen": Look(invert=True, screen_px_per_module=4),
    "faded": Look(contrast=0.15),
    "glare": Look(glare=160.0, glare_radius=0.25),
    "uneven": Look(gradient=0.7),
    "glossy": Look(contrast=0.5, glare=110.0, gradient=0.4, screen_px_per_module=4),
}


def _renders(look: Look, n: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        sc = tag_scene(
            float(rng.uniform(0.3, 1.5)),
            float(rng.uniform(-0.8, 0.8)),
            rng,
            blur_sigma=float(rng.uniform(0.4, 1.0)),
            noise_sigma=float(rng.uniform(2.0, 6.0)),
        )
        out.append(cv2.cvtColor(sc.render(rng, look=look).image, cv2.COLOR_BGR2GRAY))
    return out


@pytest.mark.skipif(not DATA.is_dir(), reason=f"the real photos are missing: {DATA}")
def test_never_below_zxing_on_the_real_photos() -> None:
    dec = make_decoder()
    images = sorted(DATA.glob("*/*.png"))
    assert len(images) > 100
    reference = 0
    for png in images:
        gray = read_gray(png)
        ref = zxing_default_reads(gray)
        reference += len(ref)
        assert missed_reads(ref, dec.decode(gray)) == [], png
    assert reference > 150  # zxing reads most of them: the property is not vacuous


@pytest.mark.parametrize("name", sorted(LOOKS))
def test_never_below_zxing_on_hard_renders(name: str) -> None:
    dec = make_decoder()
    for gray in _renders(LOOKS[name], 12, seed=sorted(LOOKS).index(name)):
        assert missed_reads(zxing_default_reads(gray), dec.decode(gray)) == [], name


def test_the_hard_renders_defeat_a_cascade_without_the_default_pass() -> None:
    """The renders reproduce what the real screen photos showed: the earlier cascade (a fixed
    threshold, then zxing's binarizer without its downscaled and inverted searches) read less
    than plain read_barcodes, so the property above can fail."""
    old = ZxingDecoder(binarizers=("FixedThreshold", "LocalAverage"))
    missed = {}
    for name in ("dark_mode", "screen2", "screen3", "screen6"):
        grays = _renders(LOOKS[name], 12, seed=sorted(LOOKS).index(name))
        missed[name] = sum(len(missed_reads(zxing_default_reads(g), old.decode(g))) for g in grays)
    assert missed["dark_mode"] > 0
    assert missed["screen2"] + missed["screen3"] + missed["screen6"] > 0


def test_looks_are_off_by_default_and_checked() -> None:
    sc = tag_scene(0.8, 0.2, np.random.default_rng(0), tag_id=3)
    plain = sc.render(np.random.default_rng(1)).image
    assert np.array_equal(plain, sc.render(np.random.default_rng(1), look=None).image)
    assert not np.array_equal(plain, sc.render(np.random.default_rng(1), look=Look(glare=90)).image)
    for bad in (
        {"contrast": 0.0},
        {"gradient": 1.0},
        {"glare": -1.0},
        {"screen_px_per_module": -2},
    ):
        with pytest.raises(ValueError):
            Look(**bad)
