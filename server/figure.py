"""The current map as a figure for a report (SVG, or PNG drawn with OpenCV): landmarks with
their 95 % ellipses and IDs, the car and its ellipse, the trail, the path, and the truth or the
surveyed positions where known - the report's "Simulated" vs "Estimated" comparison. The
drawing is `slam.plot`'s; this module only says what the live state shows."""

from __future__ import annotations

import numpy as np

from server.state import LoopState
from slam import plot
from slam.ellipse import covariance_ellipse

EST = "#1e64e6"
TRUTH = "#14aa3c"
CAR = "#f08c1e"
PATH = "#c828a0"
ELLIPSE_POINTS = 64
HEADING_ARROW_M = 0.25


def map_panel(state: LoopState, bounds: plot.Bounds) -> plot.Panel:
    """The live map of ``state`` in ``bounds`` (xmin, ymin, xmax, ymax)."""
    lines: list[plot.Line] = []
    if len(state.trail) > 1:
        lines.append(plot.Line(state.trail[:, :2], CAR, "trail"))
    if state.path is not None and len(state.path) > 1:
        lines.append(plot.Line(state.path[:, :2], PATH, "path", width=2.0, dashed=True))
    refs = state.reference_landmarks
    marks = [
        plot.Mark(_xy(xy), TRUTH, "landmark-true", plot.Shape.SQUARE, 4.0, f"true {lid}")
        for lid, xy in refs.items()
    ]
    for lm in state.landmarks:
        e = covariance_ellipse(lm.mean, lm.cov, 0.95, ELLIPSE_POINTS)
        lines.append(plot.Line(e.points, EST, "landmark-ellipse", width=1.0, closed=True))
        marks.append(plot.Mark(_xy(lm.mean), EST, "landmark", label=str(lm.landmark_id)))
    e = covariance_ellipse(state.pose[:2], state.pose_cov[:2, :2], 0.95, ELLIPSE_POINTS)
    lines.append(plot.Line(e.points, CAR, "car-ellipse", width=1.0, closed=True))
    th = float(state.pose[2])
    tip = state.pose[:2] + HEADING_ARROW_M * np.array([np.cos(th), np.sin(th)])
    arrow = plot.Arrow(_xy(state.pose), _xy(tip), CAR, "car")
    if state.truth is not None:
        marks.append(plot.Mark(_xy(state.truth.pose), TRUTH, "car-true", plot.Shape.RING, 5.0))
    legend = [(EST, "estimated landmarks, 95 % ellipses"), (CAR, "car estimate and trail")]
    if refs:
        legend.append((TRUTH, "true / surveyed"))
    return plot.Panel(bounds, tuple(lines), tuple(marks), (arrow,), tuple(legend))


def _xy(p: np.ndarray | tuple[float, ...]) -> tuple[float, float]:
    return (float(p[0]), float(p[1]))


def map_svg(state: LoopState, bounds: plot.Bounds, width: int = 900) -> str:
    return plot.svg(plot.Figure((map_panel(state, bounds),), width))


def map_png(state: LoopState, bounds: plot.Bounds, width: int = 900) -> bytes:
    return plot.png(plot.Figure((map_panel(state, bounds),), width))
