"""The current map as a figure for a report (SVG, or PNG drawn with OpenCV): landmarks with
their 95 % ellipses and IDs, the car and its ellipse, the trail, the path, and the truth or the
surveyed positions where known - the report's "Simulated" vs "Estimated" comparison."""

from __future__ import annotations

import cv2
import numpy as np

from server.state import LoopState
from slam.ellipse import covariance_ellipse

EST = "#1e64e6"
TRUTH = "#14aa3c"
CAR = "#f08c1e"
PATH = "#c828a0"


def _frame(bounds: tuple[float, float, float, float], width: int, margin: int):
    xmin, ymin, xmax, ymax = bounds
    scale = (width - 2 * margin) / (xmax - xmin)
    height = int(round((ymax - ymin) * scale)) + 2 * margin

    def px(p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, dtype=float).reshape(-1, 2)
        return np.column_stack(
            [margin + (p[:, 0] - xmin) * scale, height - margin - (p[:, 1] - ymin) * scale]
        )

    return px, height, scale


def _poly(points: np.ndarray) -> str:
    return " ".join(f"{x:.1f},{y:.1f}" for x, y in points)


def map_svg(state: LoopState, bounds: tuple[float, float, float, float], width: int = 900) -> str:
    px, height, scale = _frame(bounds, width, 40)
    out = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
        f'viewBox="0 0 {width} {height}" font-family="sans-serif" font-size="12">',
        '<rect width="100%" height="100%" fill="white"/>',
    ]
    a = px(np.array([[bounds[0], bounds[1]], [bounds[2], bounds[3]]]))
    out.append(
        f'<rect x="{a[0, 0]:.1f}" y="{a[1, 1]:.1f}" width="{a[1, 0] - a[0, 0]:.1f}" '
        f'height="{a[0, 1] - a[1, 1]:.1f}" fill="none" stroke="#444"/>'
    )
    if len(state.trail) > 1:
        out.append(
            f'<polyline points="{_poly(px(state.trail[:, :2]))}" fill="none" '
            f'stroke="{CAR}" stroke-width="1.5"/>'
        )
    if state.path is not None and len(state.path) > 1:
        out.append(
            f'<polyline points="{_poly(px(state.path[:, :2]))}" fill="none" '
            f'stroke="{PATH}" stroke-width="2" stroke-dasharray="6 4"/>'
        )
    refs = state.reference_landmarks
    for lid, xy in refs.items():
        c = px(np.asarray(xy)[:2])[0]
        out.append(
            f'<rect x="{c[0] - 4:.1f}" y="{c[1] - 4:.1f}" width="8" height="8" '
            f'fill="{TRUTH}"><title>true {lid}</title></rect>'
        )
    for lm in state.landmarks:
        e = covariance_ellipse(lm.mean, lm.cov, 0.95, 64)
        c = px(lm.mean)[0]
        out.append(f'<polygon points="{_poly(px(e.points))}" fill="none" stroke="{EST}"/>')
        out.append(f'<circle cx="{c[0]:.1f}" cy="{c[1]:.1f}" r="3" fill="{EST}"/>')
        out.append(
            f'<text x="{c[0] + 6:.1f}" y="{c[1] - 6:.1f}" fill="{EST}">{lm.landmark_id}</text>'
        )
    e = covariance_ellipse(state.pose[:2], state.pose_cov[:2, :2], 0.95, 64)
    out.append(f'<polygon points="{_poly(px(e.points))}" fill="none" stroke="{CAR}"/>')
    c = px(state.pose[:2])[0]
    th = state.pose[2]
    tip = px(state.pose[:2] + 0.25 * np.array([np.cos(th), np.sin(th)]))[0]
    out.append(
        f'<line x1="{c[0]:.1f}" y1="{c[1]:.1f}" x2="{tip[0]:.1f}" y2="{tip[1]:.1f}" '
        f'stroke="{CAR}" stroke-width="3"/>'
    )
    if state.truth is not None:
        t = px(state.truth.pose[:2])[0]
        out.append(
            f'<circle cx="{t[0]:.1f}" cy="{t[1]:.1f}" r="5" fill="none" stroke="{TRUTH}" '
            'stroke-width="2"/>'
        )
    legend = [(EST, "estimated landmarks, 95 % ellipses"), (CAR, "car estimate and trail")]
    if refs:
        legend.append((TRUTH, "true / surveyed"))
    for i, (color, text) in enumerate(legend):
        out.append(f'<text x="{44}" y="{20 + 14 * i}" fill="{color}">{text}</text>')
    out.append(f'<text x="{width - 160}" y="{height - 12}" fill="#444">1 m = {scale:.0f} px</text>')
    out.append("</svg>")
    return "\n".join(out)


def _bgr(hex_color: str) -> tuple[int, int, int]:
    h = hex_color.lstrip("#")
    r, g, b = (int(h[i : i + 2], 16) for i in (0, 2, 4))
    return (b, g, r)


def map_png(state: LoopState, bounds: tuple[float, float, float, float], width: int = 900) -> bytes:
    px, height, _ = _frame(bounds, width, 40)
    img = np.full((height, width, 3), 255, np.uint8)

    def pts(p: np.ndarray) -> np.ndarray:
        return np.round(px(p)).astype(np.int32).reshape(-1, 1, 2)

    a = pts(np.array([[bounds[0], bounds[1]], [bounds[2], bounds[3]]])).reshape(-1, 2)
    cv2.rectangle(img, tuple(a[0]), tuple(a[1]), (60, 60, 60), 1)
    if len(state.trail) > 1:
        cv2.polylines(img, [pts(state.trail[:, :2])], False, _bgr(CAR), 1, cv2.LINE_AA)
    if state.path is not None and len(state.path) > 1:
        cv2.polylines(img, [pts(state.path[:, :2])], False, _bgr(PATH), 2, cv2.LINE_AA)
    refs = state.reference_landmarks
    for xy in refs.values():
        c = pts(np.asarray(xy)[:2]).reshape(2)
        cv2.rectangle(img, tuple(c - 4), tuple(c + 4), _bgr(TRUTH), -1)
    for lm in state.landmarks:
        e = covariance_ellipse(lm.mean, lm.cov, 0.95, 64)
        cv2.polylines(img, [pts(e.points)], True, _bgr(EST), 1, cv2.LINE_AA)
        c = pts(lm.mean).reshape(2)
        cv2.circle(img, tuple(c), 3, _bgr(EST), -1)
        cv2.putText(
            img,
            str(lm.landmark_id),
            tuple(c + [6, -6]),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.45,
            _bgr(EST),
            1,
            cv2.LINE_AA,
        )
    e = covariance_ellipse(state.pose[:2], state.pose_cov[:2, :2], 0.95, 64)
    cv2.polylines(img, [pts(e.points)], True, _bgr(CAR), 1, cv2.LINE_AA)
    th = state.pose[2]
    c = pts(state.pose[:2]).reshape(2)
    tip = pts(state.pose[:2] + 0.25 * np.array([np.cos(th), np.sin(th)])).reshape(2)
    cv2.arrowedLine(img, tuple(c), tuple(tip), _bgr(CAR), 2, cv2.LINE_AA)
    ok, png = cv2.imencode(".png", img)
    if not ok:  # pragma: no cover - OpenCV always encodes a valid uint8 image
        raise RuntimeError("PNG encoding failed")
    return png.tobytes()
