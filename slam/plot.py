"""Figures for reports without a plotting library: SVG text, or a PNG drawn with OpenCV.

A `Figure` is a column of `Panel`s, each mapping its data bounds onto pixels: a map keeps
metres square (its height follows from its bounds), a chart stretches each axis to its own
height and draws ticks. A panel holds `Line`s (trajectories, paths, 95 % ellipses as closed
polygons), `Mark`s (landmarks, the car; with an optional label), `Arrow`s (a heading) and a
legend. `svg` writes the figure as SVG, every element carrying a ``class`` that names what it
shows (its `Line.role` / `Mark.role`); `png` draws the same with OpenCV; `save` picks the format
by the file's suffix. The drawing code knows nothing of what is drawn: `server.figure` makes the
live map's figure, `slam.trajectory_plot` the one of a run against its ground truth.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
Bounds = tuple[float, float, float, float]  # xmin, ymin, xmax, ymax

MARGIN_PX = 40
LEGEND_LINE_PX = 14
FONT_PX = 12
AXIS_COLOR = "#444"
BACKGROUND = "#ffffff"
PLOT_SUFFIXES = (".svg", ".png")


class Shape(StrEnum):
    DOT = "dot"  # a filled disc
    SQUARE = "square"  # a filled square
    RING = "ring"  # a circle outline


@dataclass(frozen=True)
class Line:
    """A polyline in data coordinates, (N, 2); ``closed`` joins its ends (an ellipse)."""

    points: FloatArray
    color: str
    role: str
    width: float = 1.5
    dashed: bool = False
    closed: bool = False


@dataclass(frozen=True)
class Mark:
    """A point marker of ``size`` px (radius, or half the side), with an optional label."""

    xy: tuple[float, float]
    color: str
    role: str
    shape: Shape = Shape.DOT
    size: float = 3.0
    label: str | None = None


@dataclass(frozen=True)
class Arrow:
    start: tuple[float, float]
    end: tuple[float, float]
    color: str
    role: str
    width: float = 3.0


@dataclass(frozen=True)
class Panel:
    """One plot area. ``chart_height`` None: a map (equal axes, no ticks, a scale note);
    else a chart of that many pixels with ticks and axis labels."""

    bounds: Bounds
    lines: tuple[Line, ...] = ()
    marks: tuple[Mark, ...] = ()
    arrows: tuple[Arrow, ...] = ()
    legend: tuple[tuple[str, str], ...] = ()  # (color, text)
    title: str = ""
    chart_height: int | None = None
    x_label: str = ""
    y_label: str = ""

    def __post_init__(self) -> None:
        xmin, ymin, xmax, ymax = self.bounds
        if not all(math.isfinite(v) for v in self.bounds) or xmax <= xmin or ymax <= ymin:
            raise ValueError(f"panel bounds must be finite with max > min, got {self.bounds}")


@dataclass(frozen=True)
class Figure:
    panels: tuple[Panel, ...]
    width: int = 900


@dataclass(frozen=True)
class _Frame:
    """Pixel placement of a panel: data (x, y) -> pixel (u, v), v down, at vertical offset."""

    panel: Panel
    top: int  # the panel's first pixel row in the figure
    height: int
    sx: float
    sy: float

    def px(self, points: ArrayLike) -> FloatArray:
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        xmin, ymin = self.panel.bounds[0], self.panel.bounds[1]
        u = MARGIN_PX + (p[:, 0] - xmin) * self.sx
        v = self.top + self.height - MARGIN_PX - (p[:, 1] - ymin) * self.sy
        out: FloatArray = np.column_stack([u, v])
        return out


def _layout(fig: Figure) -> tuple[list[_Frame], int]:
    frames: list[_Frame] = []
    top = 0
    inner = fig.width - 2 * MARGIN_PX
    for panel in fig.panels:
        xmin, ymin, xmax, ymax = panel.bounds
        sx = inner / (xmax - xmin)
        if panel.chart_height is None:
            height = int(round((ymax - ymin) * sx)) + 2 * MARGIN_PX
            sy = sx
        else:
            height = panel.chart_height
            sy = (height - 2 * MARGIN_PX) / (ymax - ymin)
        frames.append(_Frame(panel, top, height, sx, sy))
        top += height
    return frames, top


def nice_ticks(lo: float, hi: float, count: int = 5) -> list[float]:
    """About ``count`` round tick values (1, 2 or 5 times a power of ten apart) in [lo, hi]."""
    span = hi - lo
    raw = span / max(count, 1)
    power = 10.0 ** math.floor(math.log10(raw))
    step = next(m * power for m in (1.0, 2.0, 5.0, 10.0) if m * power >= raw)
    first = math.ceil(lo / step - 1e-9) * step
    n = int(math.floor((hi - first) / step + 1e-9)) + 1
    return [round(first + i * step, 12) for i in range(n)]


def _tick_text(v: float) -> str:
    return f"{v:g}"


# ---------------------------------------------------------------------------------------------
# SVG


def _poly(points: FloatArray) -> str:
    return " ".join(f"{x:.1f},{y:.1f}" for x, y in points)


def _svg_text(x: float, y: float, color: str, text: str, role: str, anchor: str = "") -> str:
    extra = f' text-anchor="{anchor}"' if anchor else ""
    safe = text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
    return f'<text class="{role}" x="{x:.1f}" y="{y:.1f}" fill="{color}"{extra}>{safe}</text>'


def _svg_line(f: _Frame, line: Line) -> str:
    tag = "polygon" if line.closed else "polyline"
    dash = ' stroke-dasharray="6 4"' if line.dashed else ""
    return (
        f'<{tag} class="{line.role}" points="{_poly(f.px(line.points))}" fill="none" '
        f'stroke="{line.color}" stroke-width="{line.width:g}"{dash}/>'
    )


def _svg_mark(f: _Frame, m: Mark) -> list[str]:
    c = f.px(m.xy)[0]
    s = m.size
    if m.shape is Shape.SQUARE:
        body = (
            f'<rect class="{m.role}" x="{c[0] - s:.1f}" y="{c[1] - s:.1f}" width="{2 * s:g}" '
            f'height="{2 * s:g}" fill="{m.color}"><title>{m.label or ""}</title></rect>'
        )
        return [body]
    fill = f'fill="{m.color}"' if m.shape is Shape.DOT else f'fill="none" stroke="{m.color}"'
    width = ' stroke-width="2"' if m.shape is Shape.RING else ""
    out = [f'<circle class="{m.role}" cx="{c[0]:.1f}" cy="{c[1]:.1f}" r="{s:g}" {fill}{width}/>']
    if m.label is not None:
        out.append(_svg_text(c[0] + 6, c[1] - 6, m.color, m.label, m.role + "-label"))
    return out


def _svg_axes(f: _Frame, width: int) -> list[str]:
    p = f.panel
    xmin, ymin, xmax, ymax = p.bounds
    corner = f.px([[xmin, ymin], [xmax, ymax]])
    out = [
        f'<rect class="frame" x="{corner[0, 0]:.1f}" y="{corner[1, 1]:.1f}" '
        f'width="{corner[1, 0] - corner[0, 0]:.1f}" height="{corner[0, 1] - corner[1, 1]:.1f}" '
        f'fill="none" stroke="{AXIS_COLOR}"/>'
    ]
    if p.chart_height is None:
        out.append(
            _svg_text(
                width - 160, f.top + f.height - 12, AXIS_COLOR, f"1 m = {f.sx:.0f} px", "scale"
            )
        )
        return out
    for t in nice_ticks(xmin, xmax):
        u = f.px([t, ymin])[0]
        out.append(_svg_text(u[0], u[1] + 14, AXIS_COLOR, _tick_text(t), "tick", "middle"))
    for t in nice_ticks(ymin, ymax, 4):
        u = f.px([xmin, t])[0]
        out.append(_svg_text(u[0] - 4, u[1] + 4, AXIS_COLOR, _tick_text(t), "tick", "end"))
    if p.x_label:
        out.append(
            _svg_text(
                width / 2, f.top + f.height - 6, AXIS_COLOR, p.x_label, "axis-label", "middle"
            )
        )
    return out


def _legend_rows(p: Panel) -> list[tuple[str, str]]:
    """The panel's title, its y axis' label (a chart's unit), then its legend: (color, text)."""
    rows = [(AXIS_COLOR, p.title)] if p.title else []
    if p.y_label:
        rows.append((AXIS_COLOR, p.y_label))
    return rows + list(p.legend)


def _svg_legend(f: _Frame) -> list[str]:
    return [
        _svg_text(MARGIN_PX + 4, f.top + 20 + LEGEND_LINE_PX * i, color, text, "legend")
        for i, (color, text) in enumerate(_legend_rows(f.panel))
    ]


def svg(fig: Figure) -> str:
    """The figure as an SVG document."""
    frames, height = _layout(fig)
    w = fig.width
    out = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{height}" '
        f'viewBox="0 0 {w} {height}" font-family="sans-serif" font-size="{FONT_PX}">',
        f'<rect width="100%" height="100%" fill="{BACKGROUND}"/>',
    ]
    for f in frames:
        kind = "map" if f.panel.chart_height is None else "chart"
        out.append(f'<g class="panel {kind}">')
        out += _svg_axes(f, w)
        out += [_svg_line(f, line) for line in f.panel.lines if len(line.points) > 1]
        for m in f.panel.marks:
            out += _svg_mark(f, m)
        for a in f.panel.arrows:
            s, e = f.px([a.start, a.end])
            out.append(
                f'<line class="{a.role}" x1="{s[0]:.1f}" y1="{s[1]:.1f}" x2="{e[0]:.1f}" '
                f'y2="{e[1]:.1f}" stroke="{a.color}" stroke-width="{a.width:g}"/>'
            )
        out += _svg_legend(f)
        out.append("</g>")
    out.append("</svg>")
    return "\n".join(out)


# ---------------------------------------------------------------------------------------------
# PNG (OpenCV)


def bgr(hex_color: str) -> tuple[int, int, int]:
    """``#rrggbb`` (or ``#rgb``) as an OpenCV BGR triple."""
    h = hex_color.lstrip("#")
    if len(h) == 3:
        h = "".join(c * 2 for c in h)
    r, g, b = (int(h[i : i + 2], 16) for i in (0, 2, 4))
    return (b, g, r)


def png(fig: Figure) -> bytes:
    """The figure as PNG bytes (OpenCV; the same layout and colours as `svg`)."""
    import cv2

    frames, height = _layout(fig)
    img = np.full((height, fig.width, 3), bgr(BACKGROUND), np.uint8)

    def pts(f: _Frame, p: ArrayLike) -> NDArray[np.int32]:
        return np.round(f.px(p)).astype(np.int32).reshape(-1, 1, 2)

    def text(x: float, y: float, color: str, s: str) -> None:
        org = (int(round(x)), int(round(y)))
        cv2.putText(img, s, org, cv2.FONT_HERSHEY_SIMPLEX, 0.4, bgr(color), 1, cv2.LINE_AA)

    for f in frames:
        p = f.panel
        xmin, ymin, xmax, ymax = p.bounds
        a = pts(f, [[xmin, ymin], [xmax, ymax]]).reshape(-1, 2)
        cv2.rectangle(
            img, (int(a[0, 0]), int(a[1, 1])), (int(a[1, 0]), int(a[0, 1])), bgr(AXIS_COLOR), 1
        )
        if p.chart_height is not None:
            for t in nice_ticks(xmin, xmax):
                u = f.px([t, ymin])[0]
                text(u[0] - 8, u[1] + 14, AXIS_COLOR, _tick_text(t))
            for t in nice_ticks(ymin, ymax, 4):
                u = f.px([xmin, t])[0]
                text(u[0] - 34, u[1] + 4, AXIS_COLOR, _tick_text(t))
        for i, (color, row) in enumerate(_legend_rows(p)):
            text(MARGIN_PX + 4, f.top + 20 + LEGEND_LINE_PX * i, color, row)
        for line in p.lines:
            if len(line.points) > 1:
                cv2.polylines(
                    img,
                    [pts(f, line.points)],
                    line.closed,
                    bgr(line.color),
                    max(1, int(round(line.width))),
                    cv2.LINE_AA,
                )
        for m in p.marks:
            c = pts(f, m.xy).reshape(2)
            r = int(round(m.size))
            cx, cy = int(c[0]), int(c[1])
            if m.shape is Shape.SQUARE:
                cv2.rectangle(img, (cx - r, cy - r), (cx + r, cy + r), bgr(m.color), -1)
            else:
                thick = -1 if m.shape is Shape.DOT else 2
                cv2.circle(img, (cx, cy), r, bgr(m.color), thick, cv2.LINE_AA)
            if m.label is not None:
                text(cx + 6, cy - 6, m.color, m.label)
        for ar in p.arrows:
            s0, e0 = pts(f, [ar.start, ar.end]).reshape(2, 2)
            cv2.arrowedLine(
                img,
                (int(s0[0]), int(s0[1])),
                (int(e0[0]), int(e0[1])),
                bgr(ar.color),
                max(1, int(round(ar.width)) - 1),
                cv2.LINE_AA,
            )
    ok, data = cv2.imencode(".png", img)
    if not ok:  # pragma: no cover - OpenCV always encodes a valid uint8 image
        raise RuntimeError("PNG encoding failed")
    return data.tobytes()


def check_plot_path(path: str | Path) -> Path:
    """``path`` if its suffix names a format (.svg, .png), else ValueError saying which do."""
    p = Path(path)
    if p.suffix.lower() not in PLOT_SUFFIXES:
        raise ValueError(
            f"the plot file {p} needs the suffix .svg or .png (it picks the format), "
            f"got {p.suffix or 'none'!r}"
        )
    return p


def save(fig: Figure, path: str | Path) -> Path:
    """Write the figure to ``path``: SVG or PNG by its suffix (see `check_plot_path`)."""
    p = check_plot_path(path)
    if p.suffix.lower() == ".svg":
        p.write_text(svg(fig), encoding="utf-8")
    else:
        p.write_bytes(png(fig))
    return p


def padded_bounds(points: Sequence[ArrayLike], pad: float = 0.1) -> Bounds:
    """Bounds of all (N, 2+) point sets, grown by ``pad`` of the larger side on each side."""
    sets = [np.atleast_2d(np.asarray(p, dtype=np.float64)) for p in points]
    xy = np.concatenate([np.zeros((0, 2))] + [s[:, :2] for s in sets if s.size])
    xy = xy[np.all(np.isfinite(xy), axis=1)]
    if not len(xy):
        xy = np.zeros((1, 2))
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    side = max(float(np.max(hi - lo)), 1.0)
    m = pad * side
    return (float(lo[0] - m), float(lo[1] - m), float(hi[0] + m), float(hi[1] + m))
