"""Image files read for tests, typed as the decoders take them."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray


def read_gray(path: Path) -> NDArray[np.uint8]:
    """``path`` as a uint8 grayscale image; fails the test clearly if it does not decode."""
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    assert img is not None, f"{path} does not decode"
    return np.asarray(img, np.uint8)
