"""One of our tags as found in one frame: what the dashboard draws over the camera image."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class Detection:
    """One of our tags in one frame, for drawing: id, corners (4, 2) image pixels TL TR BR BL."""

    tag_id: int
    corners: NDArray[np.float64]
    stamp: float
    refined: bool = False
    text: str = ""
