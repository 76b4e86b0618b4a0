"""``picar-slam eval mrclam DIR --plot FILE`` on the MRCLAM slice: one figure per robot with its
estimate against the Vicon truth, one 95 % ellipse per mapped landmark and the surveyed ones,
and errors that match the reported ATE; ``_robotN`` files for several robots."""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import cv2
import numpy as np
import pytest

from server.cli import main
from slam.evaluate_cli import plot_path
from slam.mrclam import MrclamDataset


def _classes(root: ET.Element, cls: str) -> list[ET.Element]:
    return [e for e in root.iter() if cls in (e.get("class") or "").split()]


def test_eval_plot_draws_the_run_against_the_truth(
    mrclam_slice: MrclamDataset, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "robot3.svg"
    argv = ["eval", "mrclam", str(mrclam_slice.root), "--robots", "3", "--json"]
    assert main([*argv, "--window", "0", "120", "--plot", str(out)]) == 0
    captured = capsys.readouterr()
    (row,) = json.loads(captured.out)["robots"]  # stdout keeps its one JSON object
    assert f"plot written: {out}" in captured.err
    root = ET.fromstring(out.read_text())
    ellipses = _classes(root, "landmark-ellipse")
    labels = {t.text for t in _classes(root, "landmark-label")}
    assert len(ellipses) == len(labels) >= 2  # one ellipse per mapped landmark
    assert len(_classes(root, "landmark-true")) == len(mrclam_slice.landmarks)
    assert len(_classes(root, "trajectory-true")) == len(_classes(root, "trajectory-estimate"))
    (pos,) = _classes(root, "error-position")
    assert len(_classes(root, "error-heading")) == 1
    legend = " ".join(t.text or "" for t in _classes(root, "legend"))
    rms = float(legend.split("position error (RMS ")[1].split(" m")[0])
    # the chart's RMS is taken over the plotted (thinned) points: close to the reported ATE
    assert math.isclose(rms, row["ate_m"], rel_tol=0.1, abs_tol=0.01)
    assert len(pos.get("points", "").split()) > 100


def test_a_png_plot_and_the_file_names_of_several_robots(
    mrclam_slice: MrclamDataset, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # the slice holds robot 3 only: several robots' names are checked on the function
    assert plot_path(Path("a/run.png"), 2, several=True) == Path("a/run_robot2.png")
    assert plot_path(Path("a/run.png"), 2, several=False) == Path("a/run.png")
    out = tmp_path / "run.png"
    argv = ["-q", "eval", "mrclam", str(mrclam_slice.root), "--robots", "3", "--window", "0", "20"]
    assert main([*argv, "--plot", str(out)]) == 0
    img = cv2.imdecode(np.frombuffer(out.read_bytes(), np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.shape[1] == 900 and img.shape[0] > 400
    assert "robot 3" not in capsys.readouterr().err  # -q: no progress bar


def test_a_bad_plot_suffix_is_refused_first(
    mrclam_slice: MrclamDataset, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["eval", "mrclam", str(mrclam_slice.root), "--plot", str(tmp_path / "x.pdf")]
    assert main(argv) == 2
    assert ".svg or .png" in capsys.readouterr().err
