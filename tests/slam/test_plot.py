"""Figures: the SVG parses and holds what the run shows (one ellipse per landmark, the error
charts with their figures), the PNG decodes at the layout's size with the landmarks where they
are, the file format follows the suffix, and a bad suffix is refused with what to use."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import cv2
import numpy as np
import pytest

from slam import plot
from slam.trajectory_plot import EST, MAX_PLOT_POINTS, RunPlot, run_figure, thinned

NS = "{http://www.w3.org/2000/svg}"


def _run(n: int = 300, truth: bool = True, offset: float = 0.1) -> RunPlot:
    t = np.linspace(0.0, 30.0, n)
    true = np.column_stack([np.cos(t / 5), np.sin(t / 5), t / 5 + math.pi / 2])
    est = true + np.array([offset, 0.0, 0.02])
    cov = np.diag([0.01, 0.02])
    return RunPlot(
        title="a circle",
        times=t,
        estimate=est,
        truth=true if truth else None,
        pose_covs=None if truth else np.repeat(np.diag([0.04, 0.05, 0.01])[None], n, axis=0),
        landmarks={7: (np.array([1.5, 0.0]), cov), 9: (np.array([-1.5, 0.2]), 2 * cov)},
        reference={7: (1.45, 0.05), 9: (-1.5, 0.25), 11: (0.0, 1.5)},
    )


def _by_class(root: ET.Element, tag: str, cls: str) -> list[ET.Element]:
    return [e for e in root.iter(NS + tag) if cls in (e.get("class") or "").split()]


def test_the_svg_draws_the_run_against_the_truth() -> None:
    run = _run()
    root = ET.fromstring(plot.svg(run_figure(run)))
    assert _by_class(root, "g", "map") and len(_by_class(root, "g", "chart")) == 2
    assert len(_by_class(root, "polygon", "landmark-ellipse")) == len(run.landmarks) == 2
    assert len(_by_class(root, "circle", "landmark")) == 2
    assert len(_by_class(root, "rect", "landmark-true")) == len(run.reference) == 3
    assert len(_by_class(root, "polyline", "trajectory-estimate")) == 1
    assert len(_by_class(root, "polyline", "trajectory-true")) == 1
    (pos,) = _by_class(root, "polyline", "error-position")
    assert len(_by_class(root, "polyline", "error-heading")) == 1
    legend = " ".join(t.text or "" for t in _by_class(root, "text", "legend"))
    assert "RMS 0.100 m" in legend  # the estimate is 0.1 m off the truth throughout
    # the error line is flat at 0.1 m: every point at one pixel row
    rows = {p.split(",")[1] for p in (pos.get("points") or "").split()}
    assert len(rows) == 1
    labels = {t.text for t in _by_class(root, "text", "landmark-label")}
    assert labels == {"7", "9"}


def test_an_ellipse_is_the_95_percent_contour_of_its_landmark() -> None:
    run = _run()
    fig = run_figure(run)
    root = ET.fromstring(plot.svg(fig))
    map_panel = fig.panels[0]
    ellipses = _by_class(root, "polygon", "landmark-ellipse")
    k2 = -2.0 * math.log(0.05)  # chi-square, 2 dof, 95 %
    sx = (fig.width - 2 * plot.MARGIN_PX) / (map_panel.bounds[2] - map_panel.bounds[0])
    for poly, (xy, cov) in zip(ellipses, (run.landmarks[7], run.landmarks[9]), strict=True):
        px = np.array(
            [[float(v) for v in p.split(",")] for p in (poly.get("points") or "").split()]
        )
        xmin, ymax = map_panel.bounds[0], map_panel.bounds[3]
        data = np.column_stack(
            [(px[:, 0] - plot.MARGIN_PX) / sx + xmin, ymax - (px[:, 1] - plot.MARGIN_PX) / sx]
        )
        d = data - xy
        m2 = np.einsum("ij,jk,ik->i", d, np.linalg.inv(cov), d)
        assert np.allclose(m2, k2, rtol=0.02)  # pixel rounding to 0.1 px


def test_without_truth_the_charts_show_the_filters_sigma() -> None:
    root = ET.fromstring(plot.svg(run_figure(_run(truth=False))))
    assert not _by_class(root, "polyline", "trajectory-true")
    assert not _by_class(root, "polyline", "error-position")
    (sig,) = _by_class(root, "polyline", "sigma-position")
    assert len(_by_class(root, "polyline", "sigma-heading")) == 1
    legend = " ".join(t.text or "" for t in _by_class(root, "text", "legend"))
    assert "no ground truth" in legend
    assert len({p.split(",")[1] for p in (sig.get("points") or "").split()}) == 1  # constant


def test_the_png_decodes_at_the_layouts_size_with_the_landmarks_drawn(tmp_path: Path) -> None:
    run = _run()
    fig = run_figure(run, width=700)
    path = plot.save(fig, tmp_path / "run.png")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, f"{path} does not decode"
    map_panel = fig.panels[0]
    xmin, ymin, xmax, ymax = map_panel.bounds
    sx = (700 - 2 * plot.MARGIN_PX) / (xmax - xmin)
    map_h = round((ymax - ymin) * sx) + 2 * plot.MARGIN_PX
    assert img.shape == (map_h + 2 * 200, 700, 3)
    for xy, _ in run.landmarks.values():
        u = plot.MARGIN_PX + (xy[0] - xmin) * sx
        v = map_h - plot.MARGIN_PX - (xy[1] - ymin) * sx
        assert tuple(int(c) for c in img[round(v), round(u)]) == plot.bgr(EST)
    assert np.count_nonzero(np.all(img == 255, axis=2)) > 0.7 * img.shape[0] * img.shape[1]


def test_the_suffix_picks_the_format_and_a_bad_one_is_refused(tmp_path: Path) -> None:
    fig = run_figure(_run())
    svg = plot.save(fig, tmp_path / "a.SVG")
    assert ET.fromstring(svg.read_text()).tag == NS + "svg"
    assert plot.save(fig, tmp_path / "b.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match=r"\.svg or \.png"):
        plot.save(fig, tmp_path / "c.pdf")
    assert not (tmp_path / "c.pdf").exists()


def test_long_runs_are_thinned_keeping_both_ends() -> None:
    idx = thinned(100_000)
    assert idx[0] == 0 and idx[-1] == 99_999 and len(idx) <= MAX_PLOT_POINTS
    assert np.all(np.diff(idx) > 0)
    assert np.array_equal(thinned(10), np.arange(10))
    root = ET.fromstring(plot.svg(run_figure(_run(n=20_000))))
    (est,) = _by_class(root, "polyline", "trajectory-estimate")
    assert len((est.get("points") or "").split()) <= MAX_PLOT_POINTS


@pytest.mark.parametrize(("lo", "hi"), [(0.0, 1.0), (0.0, 237.0), (-3.2, 4.9), (0.0, 0.0031)])
def test_ticks_are_round_and_inside(lo: float, hi: float) -> None:
    ticks = plot.nice_ticks(lo, hi)
    assert 2 <= len(ticks) <= 11
    assert all(lo - 1e-12 <= t <= hi + 1e-12 for t in ticks)
    steps = np.diff(ticks)
    assert np.allclose(steps, steps[0])
    mantissa = steps[0] / 10 ** math.floor(math.log10(steps[0]))
    assert any(math.isclose(mantissa, m) for m in (1.0, 2.0, 5.0))


def test_a_run_plot_refuses_mismatched_arrays() -> None:
    with pytest.raises(ValueError, match=r"estimate must be \(3, 3\)"):
        RunPlot("x", np.zeros(3), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="bounds"):
        plot.Panel((0.0, 0.0, 0.0, 1.0))
