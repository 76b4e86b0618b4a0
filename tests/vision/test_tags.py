"""Printable tag sheets: the PNG decodes to the payloads at the stated DPI; the PDF places each
code at exactly the requested size in points. AprilTag sheets (``picar-slam tags --family
apriltag36h11``): the PDF draws each marker's 8x8 cells at exactly the requested size; the PNG,
at its stated DPI, is detected by OpenCV as the right IDs with the black square the right size."""

from __future__ import annotations

import re
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import zxingcpp
from numpy.typing import NDArray

from server.cli import main as cli_main
from slam.landmark_ids import TagFamily
from vision.markers import MARGIN_CELLS, MarkerDetector, marker_cells
from vision.payload import encode_payload, parse_payload, qr_modules
from vision.tags import MM_PER_PT, layout_sheet, render_page_png, write_sheet


def _search(pattern: bytes, data: bytes) -> re.Match[bytes]:
    """``re.search``, failing the test when the PDF lacks the pattern."""
    m = re.search(pattern, data)
    assert m is not None, f"{pattern!r} not in the PDF"
    return m


def _read_grey(path: Path) -> NDArray[np.uint8]:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    assert img is not None, f"{path} is not an image"
    return np.asarray(img, np.uint8)


def _pdf_objects(data: bytes) -> dict[int, bytes]:
    """Objects by number, checked against the xref table's byte offsets."""
    start = int(_search(rb"startxref\s+(\d+)", data).group(1))
    assert data[start:].startswith(b"xref")
    m = re.match(rb"xref\s+0 (\d+)\s+", data[start:])
    assert m is not None, "no xref table at startxref"
    n = int(m.group(1))
    table = data[start + m.end() :].split(b"\n")[:n]
    objs = {}
    for i, line in enumerate(table[1:], start=1):
        off = int(line[:10])
        assert data[off:].startswith(f"{i} 0 obj".encode()), i
        end = data.index(b"endobj", off)
        objs[i] = data[off:end]
    return objs


def _stream(obj: bytes) -> bytes:
    length = int(_search(rb"/Length (\d+)", obj).group(1))
    s = obj.index(b"stream\n") + len(b"stream\n")
    return obj[s : s + length]


@pytest.mark.parametrize("size_mm", [100.0, 55.0])
def test_pdf_code_is_the_requested_size_in_points(tmp_path: Path, size_mm: float) -> None:
    ids = [1, 2, 3, 4021]
    files = write_sheet(tmp_path, ids, size_mm / 1000.0)
    data = files.pdf.read_bytes()
    assert data.startswith(b"%PDF-1.4") and data.rstrip().endswith(b"%%EOF")
    objs = _pdf_objects(data)
    pages = [o for o in objs.values() if b"/Type /Page " in o]
    assert len(pages) == len(files.layout.pages)
    expected_pt = size_mm / 25.4 * 72.0
    seen = []
    for page in pages:
        box = [float(v) for v in _search(rb"/MediaBox \[([^\]]+)\]", page).group(1).split()]
        assert box[2] == pytest.approx(210 / 25.4 * 72, abs=1e-3)  # A4
        assert box[3] == pytest.approx(297 / 25.4 * 72, abs=1e-3)
        content = _stream(objs[int(_search(rb"/Contents (\d+) 0 R", page).group(1))])
        xobjects = dict(re.findall(rb"/(Im\d+) (\d+) 0 R", page))
        for a, b, c, d, _x, _y, name in re.findall(
            rb"q ([\d.]+) ([\d.-]+) ([\d.-]+) ([\d.]+) ([\d.]+) ([\d.]+) cm /(Im\d+) Do Q", content
        ):
            assert float(a) == pytest.approx(expected_pt, abs=1e-3)
            assert float(d) == pytest.approx(expected_pt, abs=1e-3)
            assert float(b) == 0 and float(c) == 0
            image = objs[int(xobjects[name])]
            assert b"/Width 21 /Height 21" in image and b"/Interpolate false" in image
            modules = np.frombuffer(zlib.decompress(_stream(image)), np.uint8).reshape(21, 21)
            seen.append(modules == 0)
        labels = re.findall(rb"\((ID \d+ +[\d.]+ mm)\) Tj", content)
        assert len(labels) == len(xobjects)
    # each page's images are exactly the payloads' QR symbols, in order
    want = [qr_modules(encode_payload(i, size_mm / 1000.0)) for i in ids]
    assert len(seen) == len(want)
    for got, exp in zip(seen, want, strict=True):
        assert np.array_equal(got, exp)


def test_png_decodes_to_the_payload_at_the_stated_dpi(tmp_path: Path) -> None:
    files = write_sheet(tmp_path, [12, 7], 0.05, dpi=300)
    found = []
    for png in files.pngs:
        raw = png.read_bytes()
        k = raw.index(b"pHYs")
        ppm_x, ppm_y, unit = struct.unpack(">IIB", raw[k + 4 : k + 13])
        assert unit == 1 and ppm_x == ppm_y == round(300 / 0.0254)
        img = _read_grey(png)
        assert img.shape == (round(297 / 25.4 * 300), round(210 / 25.4 * 300))
        for res in zxingcpp.read_barcodes(img):
            p = parse_payload(res.text)
            assert p is not None and p.size_m == 0.05
            found.append(p.tag_id)
            # the code's printed width: 50 mm at 300 dpi = 590.6 px
            pts = np.array([[q.x, q.y] for q in (res.position.top_left, res.position.top_right)])
            assert abs(np.linalg.norm(pts[1] - pts[0]) - 50 / 25.4 * 300) < 3
    assert sorted(found) == [7, 12]


@pytest.mark.parametrize(
    ("family", "size_mm", "margin_mm"),
    [("qr", 100.0, 100.0 * 4 / 21), ("apriltag36h11", 80.0, 80.0 * MARGIN_CELLS / 8)],
)
def test_png_code_edges_are_exact(family: str, size_mm: float, margin_mm: float) -> None:
    layout = layout_sheet([3], size_mm / 1000.0, family=family)
    img = render_page_png(layout, 0, dpi=300)
    tag = layout.pages[0][0]
    s = 300 / 25.4
    assert layout.quiet_mm == pytest.approx(margin_mm)
    # a window reaching half-way into the quiet zone (crop marks and label are further out)
    h = layout.quiet_mm / 2
    wx0, wy0 = int((tag.x_mm - h) * s), int((tag.y_mm - h) * s)
    wx1, wy1 = int((tag.x_mm + tag.size_mm + h) * s), int((tag.y_mm + tag.size_mm + h) * s)
    dark = np.argwhere(img[wy0:wy1, wx0:wx1] == 0) + [wy0, wx0]
    # the code's dark bounding box (finder patterns or a marker's border reach all four sides)
    y0, x0 = dark.min(axis=0)
    y1, x1 = dark.max(axis=0) + 1
    assert abs((x1 - x0) - size_mm * s) <= 1 and abs((y1 - y0) - size_mm * s) <= 1
    assert abs(x0 - tag.x_mm * s) <= 1 and abs(y0 - tag.y_mm * s) <= 1


def test_layout_keeps_cards_apart_and_on_the_page() -> None:
    layout = layout_sheet(list(range(10)), 0.04)
    assert sum(len(p) for p in layout.pages) == 10
    assert len(layout.pages[0]) > 1
    for page in layout.pages:
        cards = [layout.card_mm(t) for t in page]
        for x, y, w, h in cards:
            assert x > 6 and y > 6 and x + w < 210 - 6 and y + h < 297 - 6
        for i, a in enumerate(cards):
            for b in cards[i + 1 :]:
                apart_x = a[0] + a[2] < b[0] or b[0] + b[2] < a[0]
                apart_y = a[1] + a[3] < b[1] or b[1] + b[3] < a[1]
                assert apart_x or apart_y
    # quiet zone: 4 modules around the code
    t = layout.pages[0][0]
    assert layout.card_mm(t)[0] == pytest.approx(t.x_mm - 4 * 40 / 21)
    assert pytest.approx(0.352777, abs=1e-6) == MM_PER_PT


def test_bad_requests_are_refused() -> None:
    with pytest.raises(ValueError, match="more than fits"):
        layout_sheet([1], 0.3)
    with pytest.raises(ValueError, match="repeat"):
        layout_sheet([1, 1], 0.1)
    with pytest.raises(ValueError, match="0..9999"):
        layout_sheet([10000], 0.1)
    with pytest.raises(ValueError, match="paper"):
        layout_sheet([1], 0.1, paper="B7")
    with pytest.raises(ValueError, match="no tag"):
        layout_sheet([], 0.1)
    assert layout_sheet([5], 0.1, paper="letter").paper_mm == (215.9, 279.4)
    assert layout_sheet([5], 0.1, include_size=False).pages[0][0].payload == "PSLAM1:5"


AT = TagFamily.APRILTAG_36H11.value


@pytest.mark.parametrize("size_mm", [100.0, 45.0])
def test_pdf_marker_is_the_requested_size_in_points(tmp_path: Path, size_mm: float) -> None:
    ids = [0, 7, 586]
    files = write_sheet(tmp_path, ids, size_mm / 1000.0, family=AT)
    objs = _pdf_objects(files.pdf.read_bytes())
    expected_pt = size_mm / 25.4 * 72.0
    seen = []
    for page in (o for o in objs.values() if b"/Type /Page " in o):
        content = _stream(objs[int(_search(rb"/Contents (\d+) 0 R", page).group(1))])
        xobjects = dict(re.findall(rb"/(Im\d+) (\d+) 0 R", page))
        for a, _b, _c, d, name in re.findall(
            rb"q ([\d.]+) ([\d.-]+) ([\d.-]+) ([\d.]+) [\d.]+ [\d.]+ cm /(Im\d+) Do Q", content
        ):
            assert float(a) == pytest.approx(expected_pt, abs=1e-3)
            assert float(d) == pytest.approx(expected_pt, abs=1e-3)
            image = objs[int(xobjects[name])]
            assert b"/Width 8 /Height 8" in image and b"/Interpolate false" in image
            seen.append(np.frombuffer(zlib.decompress(_stream(image)), np.uint8).reshape(8, 8) == 0)
        labels = re.findall(rb"\((apriltag36h11 +ID \d+ +[\d.]+ mm)\) Tj", content)
        assert len(labels) == len(xobjects)
    assert len(seen) == len(ids)
    for got, tag_id in zip(seen, ids, strict=True):
        assert np.array_equal(got, marker_cells(AT, tag_id))


def test_png_is_detected_at_the_stated_size_and_dpi(tmp_path: Path) -> None:
    files = write_sheet(tmp_path, [3, 40, 501], 0.06, dpi=200, family=AT)
    found: dict[int, float] = {}
    for png in files.pngs:
        raw = png.read_bytes()
        k = raw.index(b"pHYs")
        ppm_x, ppm_y, unit = struct.unpack(">IIB", raw[k + 4 : k + 13])
        assert unit == 1 and ppm_x == ppm_y == round(200 / 0.0254)
        img = _read_grey(png)
        small = np.asarray(
            cv2.resize(img, None, fx=0.25, fy=0.25, interpolation=cv2.INTER_AREA), np.uint8
        )
        for det in MarkerDetector([AT]).detect(small):
            side = np.linalg.norm(np.roll(det.corners, -1, axis=0) - det.corners, axis=1)
            assert det.tag_id is not None
            found[det.tag_id] = float(side.mean()) * 4.0  # back to sheet pixels
    assert sorted(found) == [3, 40, 501]
    for side_px in found.values():  # 60 mm at 200 dpi = 472.4 px (corners of a 4x smaller copy)
        assert side_px == pytest.approx(60 / 25.4 * 200, abs=6.0)


def test_cli_writes_an_apriltag_sheet_and_refuses_bad_ids(tmp_path: Path, capsys) -> None:
    out = tmp_path / "sheet"
    assert cli_main(["tags", "--family", AT, "--ids", "1", "2", "--out", str(out)]) == 0
    assert (out / "tags.pdf").is_file() and (out / "tags_p1.png").is_file()
    assert "apriltag36h11" in capsys.readouterr().out
    assert cli_main(["tags", "--family", AT, "--ids", "587", "--out", str(out)]) == 2
    assert "0..586" in capsys.readouterr().err
