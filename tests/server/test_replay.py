"""Replaying logs: a log in the shape written before the typed records replays the same, the
``replay`` command says whether a log reproduces, and a bad record is named. ``replay --plot``:
the replayed run drawn (its map with one 95 % ellipse per landmark, its 1-sigma over time, the
true landmarks of a simulated run), the format by the suffix, a bad suffix refused before any
work; no progress bar when stderr is not a terminal."""

from __future__ import annotations

import argparse
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from hardware.sim.world import default_world
from server.cli import main
from server.commands import replay_command
from server.recorder import Recorder
from server.records import FilterStart
from server.replay import replay, true_landmarks
from slam.motion import BicycleModel
from slam.plot import MARGIN_PX

NS = "{http://www.w3.org/2000/svg}"

META = {"initial_pose": [0.0, 0.0, 0.0], "initial_sigma_xy": 0.001}
META |= {"initial_sigma_theta": 0.001, "gate_chi2": 13.8155, "wheelbase": 0.14}


def _old_steps() -> list[dict[str, Any]]:
    """Three steps as the loop wrote them before the records had types (plain dicts), with
    the estimates a direct run of the same filter calls gives."""
    ekf = FilterStart(0.001, 0.001, 13.8155).new((0.0, 0.0, 0.0))
    model = BicycleModel(0.14)
    U = [[0.0004, 0.0], [0.0, 0.0025]]
    out = []
    for k in range(3):
        ops: list[dict[str, Any]] = [
            {"op": "predict", "u": [0.15, 0.1], "U": U, "dt": 0.5, "wheelbase": 0.14}
        ]
        ekf.predict(model, np.array([0.15, 0.1]), np.array(U), 0.5)
        z = [1.0 - 0.05 * k, 0.2 + 0.01 * k]
        R = [[1e-4, 0.0], [0.0, 1e-4]]
        ops.append({"op": "update", "id": 5, "z": z, "R": R, "offset": [0.1, 0.0]})
        ekf.update(5, np.array(z), np.array(R), (0.1, 0.0))
        out.append(
            {
                "step": k,
                "stamp": 0.5 * (k + 1),
                "ops": ops,
                "pose": ekf.pose.tolist(),
                "pose_cov": ekf.pose_cov.tolist(),
                "landmarks": {"5": ekf.landmark(5)[0].tolist()},
                "command": [0.15, 0.1],
                "mode": "circle",
            }
        )
    return out


def _write(directory: Path, steps: list[dict[str, Any]]) -> Path:
    rec = Recorder(directory, META)
    for s in steps:
        rec._add("/step", s, float(s["stamp"]))  # the raw JSON, as an old log holds it
    rec.close()
    return directory


def test_a_log_of_the_old_shape_replays_to_the_same_estimates(tmp_path: Path) -> None:
    result = replay(_write(tmp_path / "old", _old_steps()))
    assert result.steps == 3 and result.landmarks == 1
    assert result.max_pose_diff == 0.0 and result.max_landmark_diff == 0.0


def test_the_replay_command_says_whether_the_log_reproduces(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    good = _write(tmp_path / "good", _old_steps())
    assert replay_command(argparse.Namespace(log=good)) == 0
    assert "reproduces the recorded estimates" in capsys.readouterr().out
    steps = _old_steps()
    steps[1]["pose"][0] += 1e-3  # a log whose estimate the filter calls do not give
    assert replay_command(argparse.Namespace(log=_write(tmp_path / "bad", steps))) == 1
    assert "DIFFERS" in capsys.readouterr().out


def test_a_bad_record_in_a_log_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    steps = _old_steps()
    steps[2]["ops"][0] = {"op": "teleport", "pose": [1, 2, 3]}
    log = _write(tmp_path / "broken", steps)
    with pytest.raises(ValueError, match=r"step 2 of the log.*unknown filter call 'teleport'"):
        replay(log)
    assert replay_command(argparse.Namespace(log=log)) == 2
    assert "teleport" in capsys.readouterr().err


@pytest.fixture
def log(tmp_path: Path) -> Path:
    return _write(tmp_path / "run", _old_steps())


def _classes(root: ET.Element, cls: str) -> list[ET.Element]:
    return [e for e in root.iter() if cls in (e.get("class") or "").split()]


def test_replay_plot_svg_draws_the_replayed_map_and_its_sigma(
    log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "replay.svg"
    assert main(["replay", str(log), "--plot", str(out)]) == 0
    captured = capsys.readouterr()
    assert "reproduces the recorded estimates" in captured.out
    assert f"plot written: {out}" in captured.err
    assert "\u2501" not in captured.err  # no bar drawn: stderr is not a terminal here
    root = ET.fromstring(out.read_text())
    result = replay(log)
    assert len(_classes(root, "landmark-ellipse")) == result.landmarks == 1
    assert {t.text for t in _classes(root, "landmark-label")} == {"5"}
    (est,) = _classes(root, "trajectory-estimate")
    assert len(est.get("points", "").split()) == result.steps == 3
    assert len(_classes(root, "sigma-position")) == len(_classes(root, "sigma-heading")) == 1
    assert not _classes(root, "trajectory-true") and not _classes(root, "landmark-true")


def test_replay_plot_png_decodes(log: Path, tmp_path: Path) -> None:
    out = tmp_path / "replay.png"
    assert replay_command(argparse.Namespace(log=log, plot=out, quiet=True)) == 0
    img = cv2.imdecode(np.frombuffer(out.read_bytes(), np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.shape[1] == 900 and img.shape[0] > 2 * 200 + 2 * MARGIN_PX


def test_a_bad_plot_suffix_is_refused_before_replaying(
    log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["replay", str(log), "--plot", str(tmp_path / "x.jpg")]) == 2
    err = capsys.readouterr()
    assert ".svg or .png" in err.err and "steps" not in err.out


def test_a_simulated_run_knows_its_true_landmarks(tmp_path: Path) -> None:
    world = default_world()
    refs = true_landmarks({"simulated": True, "config": {"car": {"world": None}}})
    assert refs == {lm.key: (lm.x, lm.y) for lm in world.landmarks} and len(refs) > 3
    assert true_landmarks({"simulated": False}) == {}
    missing = {"simulated": True, "config": {"car": {"world": str(tmp_path / "gone.json")}}}
    assert true_landmarks(missing) == {}  # the run is still drawn, without them
