"""The figure of one run (``eval mrclam --plot``, ``replay --plot``): the estimated trajectory
against the true one, the landmarks with their 95 % ellipses (and the true or surveyed ones
where known), and under the map the errors over time: position and heading error against the
ground truth, or, for a run without one, the filter's own 1-sigma (what it believes its error
is). Drawn by `slam.plot`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from slam import plot
from slam.ellipse import covariance_ellipse
from slam.geometry import wrap_angle

FloatArray = plot.FloatArray

EST = "#1e64e6"
TRUTH = "#14aa3c"
ERROR = "#d62728"
HEADING = "#9467bd"
MAX_PLOT_POINTS = 2000  # a trajectory is thinned to about this many points for the figure
CHART_HEIGHT_PX = 200
ELLIPSE_POINTS = 64
CONFIDENCE = 0.95


@dataclass(frozen=True)
class RunPlot:
    """What the figure of a run shows. ``truth`` (n, 3) at the estimate's ``times`` (n,) when
    known; ``pose_covs`` (n, 3, 3) give the 1-sigma chart of a run without it. ``landmarks``:
    ID -> (mean (2,), covariance (2, 2)); ``reference``: ID -> true or surveyed (x, y)."""

    title: str
    times: FloatArray
    estimate: FloatArray
    truth: FloatArray | None = None
    pose_covs: FloatArray | None = None
    landmarks: Mapping[int, tuple[FloatArray, FloatArray]] = field(default_factory=dict)
    reference: Mapping[int, tuple[float, float]] = field(default_factory=dict)
    reference_label: str = "true landmarks"

    def __post_init__(self) -> None:
        n = len(self.times)
        if self.estimate.shape != (n, 3):
            raise ValueError(f"estimate must be ({n}, 3) poses, got {self.estimate.shape}")
        if self.truth is not None and self.truth.shape != (n, 3):
            raise ValueError(f"truth must be ({n}, 3) poses, got {self.truth.shape}")
        if self.pose_covs is not None and self.pose_covs.shape != (n, 3, 3):
            raise ValueError(f"pose_covs must be ({n}, 3, 3), got {self.pose_covs.shape}")


def thinned(n: int, max_points: int = MAX_PLOT_POINTS) -> np.ndarray:
    """Indices of about ``max_points`` of ``n`` samples, evenly spread, first and last kept."""
    if n <= max_points:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max_points).round().astype(np.intp))


def _map_panel(run: RunPlot, keep: np.ndarray) -> plot.Panel:
    est = run.estimate[keep, :2]
    lines: list[plot.Line] = []
    marks: list[plot.Mark] = []
    legend: list[tuple[str, str]] = [(EST, "estimate: trajectory, landmarks and 95 % ellipses")]
    extent: list[np.ndarray] = [est]
    if run.truth is not None:
        lines.append(plot.Line(run.truth[keep, :2], TRUTH, "trajectory-true"))
        legend.append((TRUTH, "ground truth trajectory"))
        extent.append(run.truth[keep, :2])
    lines.append(plot.Line(est, EST, "trajectory-estimate"))
    for lid, (xy, cov) in sorted(run.landmarks.items()):
        e = covariance_ellipse(xy, cov, CONFIDENCE, ELLIPSE_POINTS)
        lines.append(plot.Line(e.points, EST, "landmark-ellipse", width=1.0, closed=True))
        marks.append(plot.Mark((float(xy[0]), float(xy[1])), EST, "landmark", label=str(lid)))
        extent.append(e.points)  # the whole ellipse in view
    for lid, (x, y) in sorted(run.reference.items()):
        marks.append(plot.Mark((x, y), TRUTH, "landmark-true", plot.Shape.SQUARE, 4.0, str(lid)))
        extent.append(np.array([[x, y]]))
    if run.reference:
        legend.append((TRUTH, run.reference_label))
    start = (float(est[0, 0]), float(est[0, 1]))
    marks.append(plot.Mark(start, EST, "start", plot.Shape.RING, 5.0))
    return plot.Panel(
        plot.padded_bounds(extent, 0.05),
        tuple(lines),
        tuple(marks),
        legend=tuple(legend),
        title=run.title,
    )


def _chart(
    t: FloatArray, values: FloatArray, color: str, role: str, title: str, unit: str
) -> plot.Panel:
    finite = values[np.isfinite(values)]
    top = float(finite.max()) if finite.size else 1.0
    top = top * 1.05 if top > 0.0 else 1.0
    t_end = float(t[-1]) if len(t) > 1 and t[-1] > t[0] else float(t[0]) + 1.0
    points = np.column_stack([t, values])[np.isfinite(values)]
    return plot.Panel(
        (float(t[0]), 0.0, t_end, top),
        (plot.Line(points, color, role),),
        title=title,
        chart_height=CHART_HEIGHT_PX,
        x_label="time since the start [s]",
        y_label=unit,
    )


def _error_panels(run: RunPlot, keep: np.ndarray) -> list[plot.Panel]:
    t = run.times[keep] - run.times[0]
    est = run.estimate[keep]
    if run.truth is not None:
        tru = run.truth[keep]
        pos = np.hypot(est[:, 0] - tru[:, 0], est[:, 1] - tru[:, 1])
        head = np.degrees(np.abs(np.asarray(wrap_angle(est[:, 2] - tru[:, 2]), dtype=float)))
        rms = math.sqrt(float(np.mean(pos**2))) if pos.size else math.nan
        return [
            _chart(t, pos, ERROR, "error-position", f"position error (RMS {rms:.3f} m)", "m"),
            _chart(t, head, HEADING, "error-heading", "heading error", "deg"),
        ]
    if run.pose_covs is None:
        return []
    covs = run.pose_covs[keep]
    pos_sd = np.sqrt(np.maximum(covs[:, 0, 0] + covs[:, 1, 1], 0.0))
    head_sd = np.degrees(np.sqrt(np.maximum(covs[:, 2, 2], 0.0)))
    note = "(no ground truth: the filter's own 1-sigma)"
    return [
        _chart(t, pos_sd, ERROR, "sigma-position", f"position 1-sigma {note}", "m"),
        _chart(t, head_sd, HEADING, "sigma-heading", f"heading 1-sigma {note}", "deg"),
    ]


def run_figure(run: RunPlot, width: int = 900) -> plot.Figure:
    """The map of the run and, under it, its errors over time."""
    if len(run.times) == 0:
        raise ValueError("a run with no poses has nothing to plot")
    keep = thinned(len(run.times))
    return plot.Figure((_map_panel(run, keep), *_error_panels(run, keep)), width)
