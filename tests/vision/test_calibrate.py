"""Calibration on rendered chessboards through a known wide lens recovers that lens."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from vision.calibrate import (
    BoardView,
    CalibrationError,
    calibrate,
    find_board,
    fit_boards,
    grab_frames,
    images_in,
    parse_pattern,
)
from vision.camera import CameraModel
from vision.scenes import chessboard_views, wide_lens

PATTERN = (11, 8)  # inner corners: a board of 12 x 9 squares
SQUARE_M = 0.022
TRUE = wide_lens()  # ~125 deg diagonal, strong barrel distortion


@pytest.fixture(scope="module")
def views() -> list[tuple[str, np.ndarray]]:
    return chessboard_views(TRUE, np.random.default_rng(42), 28, PATTERN, SQUARE_M)


def test_calibration_recovers_the_wide_lens(views: list[tuple[str, np.ndarray]]) -> None:
    res = calibrate(views, PATTERN, SQUARE_M)
    cam = res.camera
    assert res.n_used >= 24
    assert res.rms_px < 0.2
    assert set(res.per_image_px) | set(res.rejected) == {name for name, _ in views}
    assert abs(cam.fx / TRUE.fx - 1) < 0.01 and abs(cam.fy / TRUE.fy - 1) < 0.01
    assert abs(cam.cx - TRUE.cx) < 2.0 and abs(cam.cy - TRUE.cy) < 2.0
    # Undistorted corners: each detected corner undistorted by the fitted model and by the true
    # lens (each with its own K, as the pipeline hands them to PnP).
    px = np.vstack(list(res.corners.values()))
    err = np.linalg.norm(cam.undistort_pixels(px) - TRUE.undistort_pixels(px), axis=1)
    assert np.sqrt(np.mean(err**2)) < 0.3, (np.median(err), np.percentile(err, 95), err.max())
    assert np.median(err) < 0.1
    # Where the wide lens bends least (within 200 px of the centre) every corner is within 0.3 px.
    inner = np.linalg.norm(px - [TRUE.cx, TRUE.cy], axis=1) < 200
    assert inner.sum() > 500 and err[inner].max() < 0.3
    assert res.coverage > 0.7
    # The rational model (8 coefficients) fits the same boards as well.
    views_found = [BoardView(n, c) for n, c in res.corners.items()]
    rat = fit_boards(views_found, PATTERN, SQUARE_M, (640, 480), (), False, rational=True)
    assert rat.camera.dist.shape == (8,) and rat.rms_px < res.rms_px + 0.01
    assert abs(rat.camera.fx / TRUE.fx - 1) < 0.01


def test_too_few_boards_is_refused_with_a_clear_message(
    views: list[tuple[str, np.ndarray]],
) -> None:
    blank = [(f"blank{k}", np.full((480, 640, 3), 128, np.uint8)) for k in range(2)]
    msg = r"11x8 board was found in only 3 of 5 images; at least 8"
    with pytest.raises(CalibrationError, match=msg):
        calibrate(views[:3] + blank, PATTERN, SQUARE_M)
    with pytest.raises(CalibrationError, match="differs"):
        calibrate([views[0], ("small", np.zeros((240, 320, 3), np.uint8))], PATTERN, SQUARE_M)
    with pytest.raises(CalibrationError, match="no images"):
        calibrate([], PATTERN, SQUARE_M)
    with pytest.raises(CalibrationError, match="found in only 0 of 2 images; at least 1"):
        calibrate(blank, PATTERN, SQUARE_M, min_boards=0)  # --min-boards 0, no board seen


def test_wrong_board_size_finds_nothing(views: list[tuple[str, np.ndarray]]) -> None:
    assert find_board(views[4][1], (13, 10)) is None
    assert find_board(np.zeros((0, 0), np.uint8), PATTERN) is None


def test_images_in_folder(tmp_path: Path, views: list[tuple[str, np.ndarray]]) -> None:
    for name, img in views[:2]:
        cv2.imwrite(str(tmp_path / f"{name}.png"), img)
    (tmp_path / "notes.txt").write_text("not an image")
    (tmp_path / "broken.jpg").write_bytes(b"\xff\xd8 nonsense")
    got = list(images_in(tmp_path))
    assert [n for n, _ in got] == ["broken.jpg", "view00.png", "view01.png"]
    assert got[0][1].size == 0
    (tmp_path / "empty").mkdir()
    with pytest.raises(CalibrationError, match="no image files"):
        list(images_in(tmp_path / "empty"))


def test_parse_pattern() -> None:
    assert parse_pattern("9x6") == (9, 6)
    assert parse_pattern("7X5") == (7, 5)
    for bad in ("9", "9x", "1x5", "axb", "9x6x2"):
        with pytest.raises(ValueError):
            parse_pattern(bad)


def test_lens_is_really_wide() -> None:
    corner = TRUE.undistort_normalized([[0.0, 0.0]])[0]
    assert math.degrees(2 * math.atan(np.hypot(*corner))) > 120


def test_calibrate_command_writes_a_loadable_camera_file(
    tmp_path: Path,
    views: list[tuple[str, np.ndarray]],
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from server.cli import main

    folder = tmp_path / "shots"
    folder.mkdir()
    for name, img in views[:10]:
        cv2.imwrite(str(folder / f"{name}.png"), img)
    cv2.imwrite(str(folder / "empty.png"), np.full((480, 640, 3), 90, np.uint8))
    out = tmp_path / "camera.json"
    rc = main(
        [
            "calibrate",
            "--images",
            str(folder),
            "--board",
            "11x8",
            "--square-mm",
            "22",
            "--out",
            str(out),
        ]
    )
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "RMS reprojection error" in text and "empty.png" in text and "no board" in text
    cam = CameraModel.load(out)
    assert abs(cam.fx / TRUE.fx - 1) < 0.02
    # no --out: into $XDG_CONFIG_HOME/picar-slam (made if missing), where serve looks for it
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "cfg"))
    assert main(["calibrate", "--images", str(folder), "--board", "11x8", "--square-mm", "22"]) == 0
    default = tmp_path / "cfg" / "picar-slam" / "camera.json"
    assert f"camera file written: {default}" in capsys.readouterr().out
    assert CameraModel.load(default).fx == cam.fx
    # a camera file that cannot be written: a message and exit code 1, not a traceback
    nowhere = tmp_path / "no-such-folder" / "camera.json"
    rc = main(["calibrate", "--images", str(folder), "--board", "11x8", "--out", str(nowhere)])
    assert rc == 1 and "cannot write the camera file" in capsys.readouterr().err
    # too few boards: refused, exit code 1, nothing written
    few = tmp_path / "few"
    few.mkdir()
    for name, img in views[:2]:
        cv2.imwrite(str(few / f"{name}.png"), img)
    cv2.imwrite(str(few / "empty.png"), np.full((480, 640, 3), 90, np.uint8))
    out2 = tmp_path / "camera2.json"
    rc = main(["calibrate", "--images", str(few), "--board", "11x8", "--out", str(out2)])
    assert rc == 1 and not out2.exists()
    assert "found in only 2 of 3 images; at least 8" in capsys.readouterr().err
    assert main(["calibrate", "--images", str(tmp_path / "nope"), "--out", str(out2)]) == 1
    assert main(["calibrate", "--images", str(folder), "--board", "11", "--out", str(out2)]) == 2
    capsys.readouterr()
    assert (
        main(["calibrate", "--images", str(folder), "--square-mm", "-1", "--out", str(out2)]) == 2
    )
    assert "--square-mm" in capsys.readouterr().err and not out2.exists()


def test_an_outlier_view_is_dropped_and_reported_as_one(
    tmp_path: Path,
    views: list[tuple[str, np.ndarray]],
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import vision.calibrate as cal
    from server.cli import main

    shots = views[:10]
    name, bent_image = shots[3]
    real = cal.find_board
    rng = np.random.default_rng(5)

    def find_bent(image: np.ndarray, pattern: tuple[int, int]) -> np.ndarray | None:
        corners = real(image, pattern)
        if corners is not None and np.array_equal(image, bent_image):  # misdetected: 3 px off
            corners = corners + rng.normal(0.0, 3.0, corners.shape)
        return corners

    monkeypatch.setattr(cal, "find_board", find_bent)
    res = calibrate(shots, PATTERN, SQUARE_M)
    assert res.outliers == (name,) and name in res.rejected
    assert res.n_used == 9 and res.rms_px < 0.2

    folder = tmp_path / "shots"
    folder.mkdir()
    for n, img in shots:
        cv2.imwrite(str(folder / f"{n}.png"), img)  # lossless: read back equal
    cv2.imwrite(str(folder / "empty.png"), np.full((480, 640, 3), 90, np.uint8))
    args = ["--board", "11x8", "--square-mm", "22", "--out", str(tmp_path / "cam.json")]
    assert main(["calibrate", "--images", str(folder), *args]) == 0
    rows = [line.split() for line in capsys.readouterr().out.splitlines() if ".png" in line]
    label = {row[0]: " ".join(row[1:]) for row in rows}
    assert label[f"{name}.png"] == "outlier" and label["empty.png"] == "no board"


def test_tags_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from server.cli import main

    assert main(["tags", "--ids", "1", "2", "3", "--size-mm", "60", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "tags.pdf").exists() and (tmp_path / "tags_p1.png").exists()
    assert "PSLAM1:3:60" in capsys.readouterr().out
    assert main(["tags", "--ids", "1", "--size-mm", "400", "--out", str(tmp_path)]) == 2
    assert "more than fits" in capsys.readouterr().err
    # a size the user gave in mm is refused in mm, on stderr, with nothing on stdout
    assert main(["tags", "--ids", "1", "--size-mm", "-5", "--out", str(tmp_path / "n")]) == 2
    out, err = capsys.readouterr()
    assert "--size-mm" in err and "-5 mm" in err and " m)" not in err and out == ""
    assert not (tmp_path / "n").exists()
    a_file = tmp_path / "a-file"
    a_file.write_text("not a folder")
    assert main(["tags", "--ids", "1", "--out", str(a_file)]) == 1
    assert "cannot write the sheet" in capsys.readouterr().err


class _FakeCapture:
    """A camera that shows the given frames in turn (None = a failed read)."""

    def __init__(self, frames: list[np.ndarray | None], opened: bool = True) -> None:
        self.frames = list(frames)
        self.opened = opened
        self.released = False
        self.props: dict[int, float] = {}

    def isOpened(self) -> bool:  # noqa: N802 - OpenCV's name
        return self.opened

    def read(self) -> tuple[bool, np.ndarray | None]:
        if not self.frames:
            return False, None
        f = self.frames.pop(0)
        return f is not None, f

    def set(self, prop: int, value: float) -> bool:
        self.props[prop] = value
        return True

    def release(self) -> None:
        self.released = True


def test_live_capture_keeps_board_frames_and_releases_the_camera(
    tmp_path: Path, views: list[tuple[str, np.ndarray]]
) -> None:
    blank = np.full((480, 640, 3), 100, np.uint8)
    fake = _FakeCapture([blank, views[0][1], None, views[1][1], blank, views[2][1], views[3][1]])
    got = list(
        grab_frames(
            0,
            3,
            PATTERN,
            interval_s=0.0,
            capture=lambda i: fake,
            width=640,
            height=480,
            save_dir=tmp_path,
        )
    )
    assert [n for n, _ in got] == ["live_001.png", "live_002.png", "live_003.png"]
    assert np.array_equal(got[1][1], views[1][1])
    assert sorted(p.name for p in tmp_path.iterdir()) == [n for n, _ in got]
    assert fake.released and fake.props[cv2.CAP_PROP_FRAME_WIDTH] == 640
    closed = _FakeCapture([], opened=False)
    with pytest.raises(CalibrationError, match="cannot be opened"):
        list(grab_frames(3, 2, PATTERN, capture=lambda i: closed))
    dead = _FakeCapture([None] * 10)
    with pytest.raises(CalibrationError, match="stopped delivering"):
        list(grab_frames(0, 2, PATTERN, capture=lambda i: dead, max_failed_reads=3))
    assert dead.released
