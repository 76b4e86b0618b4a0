"""The landmark payload: the text inside a landmark's QR code.

Format, version 1 (a strict grammar; anything else is a foreign code)::

    PSLAM1:<id>             e.g. "PSLAM1:12"
    PSLAM1:<id>:<size_mm>   e.g. "PSLAM1:12:100"  (a 100 mm code)

- ``PSLAM`` is the magic, the digit after it the format version (``1``).
- ``<id>``: the landmark ID, a decimal integer 0..9999 without leading zeros.
- ``<size_mm>``: optional, the side length of the code's outer square (the 21x21 modules, not the
  quiet zone) in whole millimetres, 1..9999, without leading zeros. Without it the registry's size
  for the ID (or its default) applies.
- Only upper-case letters, digits and ``:`` are used, so the text is in the QR alphanumeric
  character set: at most 16 characters, which a 21x21 version-1 code holds at error-correction
  level Q (16 alphanumeric characters) and M (20). :func:`qr_modules` makes that symbol.
- Surrounding whitespace is ignored when parsing; case is not (``pslam1:12`` is foreign).
- A ``PSLAM<n>`` text of another version parses to ``None`` (it is logged): an old reader never
  guesses at a newer layout.
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import NDArray

log = logging.getLogger(__name__)

MAGIC = "PSLAM"
VERSION = 1
MAX_ID = 9999
MAX_SIZE_MM = 9999
QR_MODULES = 21  # a version-1 symbol
_GRAMMAR = re.compile(r"PSLAM1:(0|[1-9][0-9]{0,3})(?::([1-9][0-9]{0,3}))?")
_ANY_VERSION = re.compile(r"PSLAM([0-9]+):")


@dataclass(frozen=True)
class TagPayload:
    """A parsed landmark payload: ``tag_id``, the printed side length ``size_m`` (or ``None``),
    and the format ``version``."""

    tag_id: int
    size_m: float | None
    version: int = VERSION


def encode_payload(tag_id: int, size_m: float | None = None) -> str:
    """The payload text for a landmark ID and (optionally) the code's side length in metres.

    The size is rounded to whole millimetres. Raises ``ValueError`` for an ID outside 0..9999 or
    a size outside 1..9999 mm.
    """
    if isinstance(tag_id, bool) or not isinstance(tag_id, (int, np.integer)):
        raise ValueError(f"tag_id must be an integer, got {tag_id!r}")
    if not 0 <= int(tag_id) <= MAX_ID:
        raise ValueError(f"tag_id must be in 0..{MAX_ID}, got {tag_id}")
    text = f"{MAGIC}{VERSION}:{int(tag_id)}"
    if size_m is not None:
        if not math.isfinite(size_m):
            raise ValueError(f"size_m must be finite, got {size_m!r}")
        size_mm = round(size_m * 1000.0)
        if not 1 <= size_mm <= MAX_SIZE_MM:
            raise ValueError(f"size_m must be 0.001..{MAX_SIZE_MM / 1000} m, got {size_m!r}")
        text += f":{size_mm}"
    return text


def parse_payload(text: str | bytes | None) -> TagPayload | None:
    """The landmark a decoded text names, or ``None`` for a foreign (or malformed) code."""
    if text is None:
        return None
    if isinstance(text, bytes):
        try:
            text = text.decode("ascii")
        except UnicodeDecodeError:
            return None
    if not isinstance(text, str):
        return None
    s = text.strip()
    m = _GRAMMAR.fullmatch(s)
    if m is None:
        v = _ANY_VERSION.match(s)
        if v is not None and v.group(1) != str(VERSION):
            log.info("landmark payload of unsupported version %s ignored: %r", v.group(1), s)
        return None
    size = m.group(2)
    return TagPayload(
        tag_id=int(m.group(1)),
        size_m=None if size is None else int(size) / 1000.0,
        version=VERSION,
    )


_ECC = {
    "L": cv2.QRCodeEncoder_CORRECT_LEVEL_L,
    "M": cv2.QRCodeEncoder_CORRECT_LEVEL_M,
    "Q": cv2.QRCodeEncoder_CORRECT_LEVEL_Q,
    "H": cv2.QRCodeEncoder_CORRECT_LEVEL_H,
}


@lru_cache(maxsize=512)
def _qr_modules_cached(text: str, ecc: str) -> NDArray[np.bool_]:
    params = cv2.QRCodeEncoder.Params()
    params.correction_level = _ECC[ecc]
    params.version = 1
    params.mode = cv2.QRCodeEncoder_MODE_ALPHANUMERIC
    img = cv2.QRCodeEncoder.create(params).encode(text)
    if img is None or img.size == 0:
        raise ValueError(f"cannot encode {text!r} as a version-1 QR code at level {ecc}")
    # OpenCV returns one pixel per module with a 2-module white border.
    n = img.shape[0]
    border = (n - QR_MODULES) // 2
    if img.shape != (n, n) or n - 2 * border != QR_MODULES:
        raise ValueError(f"{text!r} does not fit a 21x21 QR code at level {ecc} ({img.shape})")
    dark = img[border : border + QR_MODULES, border : border + QR_MODULES] < 128
    # The symbol must have its finder patterns at TL, TR, BL (a sanity check of the crop).
    if not (dark[0, :7].all() and dark[:7, 0].all() and dark[0, -7:].all() and dark[-7:, 0].all()):
        raise ValueError("the QR encoder returned an unexpected symbol layout")
    dark.setflags(write=False)
    return dark


def qr_modules(text: str, ecc: str = "Q") -> NDArray[np.bool_]:
    """The 21x21 module matrix (True = dark) of a version-1 QR code holding ``text``.

    Made with OpenCV's ``cv2.QRCodeEncoder`` in alphanumeric mode. ``ecc`` is "L", "M", "Q" or
    "H". Row 0 is the top of the symbol (the side with two finder patterns). Read-only, cached.
    """
    if ecc not in _ECC:
        raise ValueError(f"ecc must be one of L, M, Q, H, got {ecc!r}")
    return _qr_modules_cached(text, ecc)
