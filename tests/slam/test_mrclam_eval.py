"""EKF-SLAM on MRCLAM: pre-integration, metrics, TUM output, the eval command, and the figures.

The real-data tests run on the slice in tests/data (robot 3's first 240 s of Dataset 6) always,
and on the full Dataset 6 when it is beside the repository (they skip otherwise, saying so).
"""

from __future__ import annotations

import argparse
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from slam.evaluate import (
    RESULT_KEYS,
    Controls,
    MrclamSetting,
    Preintegration,
    condition_controls,
    evaluate_dataset,
    landmark_errors,
    mean_result,
    pose_nees,
    run_robot,
    write_tum,
)
from slam.evaluate_cli import add_eval_command
from slam.geometry import rot2, wrap_angle
from slam.motion import IncrementModel, UnicycleModel
from slam.mrclam import GroundTruth, MrclamDataset, Odometry, load_dataset

# ------------------------------------------------------------------ pre-integration


def _random_controls(rng: np.random.Generator, n: int) -> Controls:
    t = np.concatenate([[0.0], np.cumsum(rng.uniform(0.005, 0.05, n))])
    v = rng.uniform(0.0, 0.3, n)
    w = rng.choice([0.0, 1e-7, 0.4, -0.6], n) + rng.normal(0.0, 0.05, n)
    return Controls(t=t, v=v, omega=w)


def test_preintegration_equals_chained_unicycle_steps() -> None:
    """One increment (mean and covariance) equals predicting every sample with UnicycleModel."""
    rng = np.random.default_rng(3)
    controls = _random_controls(rng, 80)
    setting = MrclamSetting()
    extra = rng.uniform(controls.t[0], controls.t[-1], 5)
    pre = Preintegration(controls, extra, setting)
    i, j = 7, pre.times.size - 3
    start = np.array([0.4, -1.2, 2.9])
    P0 = np.diag([0.01, 0.02, 0.003])
    pose, P = start.copy(), P0.copy()
    model = UnicycleModel()
    for k in range(i, j):
        pose, F_x, F_u = model.step(pose, (pre.v[k], pre.omega[k]), float(pre.dt[k]))
        P = F_x @ P @ F_x.T + F_u @ pre.U[k] @ F_u.T
    u, U = pre.increment(i, j)
    new, F_x, F_u = IncrementModel().step(start, u)
    assert new[:2] == pytest.approx(pose[:2], abs=1e-12)
    assert wrap_angle(new[2] - pose[2]) == pytest.approx(0.0, abs=1e-12)
    assert F_x @ P0 @ F_x.T + F_u @ U @ F_u.T == pytest.approx(P, abs=1e-12)
    # and the poses on the grid are the dead-reckoned ones
    assert pre.poses_from(i, j, start)[-1] == pytest.approx(new, abs=1e-12)


def test_preintegrated_yaw_scale_jacobian_matches_central_differences() -> None:
    """d(dx, dy)/d(k_w) of an increment: the pre-integration with every yaw rate scaled."""
    rng = np.random.default_rng(5)
    controls = _random_controls(rng, 120)
    setting = MrclamSetting()
    pre = Preintegration(controls, [], setting)
    eps = 1e-6

    def increment(scale: float, i: int, j: int) -> np.ndarray:
        c = Controls(controls.t, controls.v, controls.omega * scale)
        return Preintegration(c, [], setting).increment(i, j)[0]

    for i, j in [(0, pre.times.size - 1), (17, 90), (40, 41)]:
        numeric = (increment(1 + eps, i, j) - increment(1 - eps, i, j)) / (2 * eps)
        assert pre.yaw_scale_jacobian(i, j) == pytest.approx(numeric[:2], abs=1e-7)
        # the turn scales with k_w exactly
        assert numeric[2] == pytest.approx(pre.increment(i, j)[0][2], abs=1e-7)


def test_increment_model_jacobians(num_jac) -> None:
    model = IncrementModel()
    pose, u = np.array([1.0, -2.0, 2.5]), np.array([0.3, -0.1, 0.7])
    _, F_x, F_u = model.step(pose, u)
    assert F_x == pytest.approx(
        num_jac(lambda p: model.step(p, u)[0], pose, angle_outputs=(2,)), abs=1e-8
    )
    assert F_u == pytest.approx(
        num_jac(lambda q: model.step(pose, q)[0], u, angle_outputs=(2,)), abs=1e-8
    )


def test_condition_controls_lag_delay_and_turn_speed_loss() -> None:
    t = np.arange(0.0, 3.0, 0.01)
    odo = Odometry(t=t, v=np.full(t.size, 0.1), omega=np.where(t >= 1.0, 0.4, 0.0))
    plain = condition_controls(odo, MrclamSetting.plain())
    assert plain.v == pytest.approx(odo.v) and plain.omega == pytest.approx(odo.omega)
    assert plain.t[:-1] == pytest.approx(t)
    s = MrclamSetting(odometry_delay_s=0.05, control_time_constant_s=0.2)
    c = condition_controls(odo, s)
    assert c.t[0] == pytest.approx(0.05)
    step = np.searchsorted(t, 1.0)
    # first-order response to the yaw-rate step: 63 % after one time constant, from rest
    assert c.omega[step + 20] / s.yaw_rate_scale == pytest.approx(0.4 * (1 - math.exp(-1)), 0.03)
    assert c.omega[-1] == pytest.approx(0.4 * s.yaw_rate_scale, 1e-4)
    assert c.v[0] < 0.1 * s.speed_scale * 0.1  # starts at rest
    # turning costs speed: 1 - 0.4 s/rad * speed_loss_per_yaw_rate
    expected = 0.1 * s.speed_scale * (1 - 0.4 * s.speed_loss_per_yaw_rate)
    assert c.v[-1] == pytest.approx(expected, rel=1e-3)


# ------------------------------------------------------------------ metrics and output


def test_landmark_errors_raw_and_aligned() -> None:
    rng = np.random.default_rng(1)
    truth = {i: tuple(rng.uniform(-5, 5, 2)) for i in range(6, 16)}
    R, t = rot2(0.1), np.array([0.3, -0.2])
    est = {i: R @ np.array(p) + t for i, p in truth.items()}
    raw, aligned = landmark_errors(est, truth)
    assert raw > 0.3 and aligned < 1e-9
    est[20] = np.array([0.0, 0.0])  # a landmark not in the survey is ignored
    assert landmark_errors(est, truth) == pytest.approx((raw, aligned), abs=1e-9)
    noisy = {i: np.array(p) + rng.normal(0, 0.05, 2) for i, p in truth.items()}
    raw, aligned = landmark_errors(noisy, truth)
    assert 0.02 < aligned <= raw < 0.1


def test_pose_nees_wraps_heading() -> None:
    cov = np.diag([0.04, 0.04, 0.01])[None]
    truth = np.array([[0.0, 0.0, math.pi - 0.05]])
    est = np.array([[0.2, 0.0, -math.pi + 0.05]])  # 0.1 rad apart, across +-pi
    assert pose_nees(est, cov, truth)[0] == pytest.approx(0.2**2 / 0.04 + 0.1**2 / 0.01)


def test_tum_lines() -> None:
    out = io.StringIO()
    write_tum(out, [1.5, 2.0], [[1.0, 2.0, math.pi / 2], [0.0, -1.0, -math.pi]])
    lines = out.getvalue().splitlines()
    assert len(lines) == 2
    first = [float(x) for x in lines[0].split()]
    assert first == pytest.approx(
        [1.5, 1.0, 2.0, 0.0, 0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)]
    )
    assert len(lines[1].split()) == 8


# ------------------------------------------------------------------ real data


@dataclass(frozen=True)
class FarBetter:
    """Bounds on one robot's run: SLAM's errors, and how much better than dead reckoning."""

    robot: int
    landmark_rmse_m: float
    landmark_rmse_aligned_m: float
    ate_m: float
    readings_skipped: int
    dead_reckoning_ate_m: float  # at least
    gain: float  # SLAM's ATE at most dead reckoning's / gain


# Robot 1 of the full set: a looser version of the goal (measured: 0.21 / 0.044 / 0.25,
# NEES 1.5); the dead-reckoning baseline is 2.6 m on this robot.
ROBOT1 = FarBetter(1, 0.35, 0.08, 0.40, 408, 2.0, 5.0)
# The slice, robot 3's first 240 s (measured: 0.185 / 0.071 / 0.332, NEES 0.74, dead reckoning
# 1.10 m): the same margins (about 1.5x) on its own figures. In 4 minutes dead reckoning drifts
# less than in robot 1's whole 15-minute run, so SLAM's gain is a factor 3.3 here, bound 2.5.
SLICE3 = FarBetter(3, 0.30, 0.10, 0.50, 387, 0.9, 2.5)


@pytest.mark.parametrize(
    ("mrclam", "bounds"), [("mrclam_slice", SLICE3), ("dataset6", ROBOT1)], indirect=["mrclam"]
)
def test_far_better_than_dead_reckoning(mrclam: MrclamDataset, bounds: FarBetter) -> None:
    rec = mrclam.robots[bounds.robot]
    res = run_robot(rec, mrclam.landmarks)
    assert res.landmark_rmse_m <= bounds.landmark_rmse_m
    assert res.landmark_rmse_aligned_m <= bounds.landmark_rmse_aligned_m
    assert res.ate_m <= bounds.ate_m
    assert 0.5 <= res.nees_mean <= 6.0  # neither overconfident nor uselessly cautious
    assert sorted(res.landmarks) == list(range(6, 21))  # the slice too sees all 15
    assert res.readings_used + res.readings_gated == len(rec.readings)
    assert res.readings_skipped == bounds.readings_skipped
    dead = run_robot(rec, mrclam.landmarks, MrclamSetting.plain(), slam=False)
    assert dead.ate_m > bounds.dead_reckoning_ate_m
    assert res.ate_m < dead.ate_m / bounds.gain


def test_slice_runs_as_the_full_recording_over_its_window(
    dataset6: MrclamDataset, mrclam_slice: MrclamDataset
) -> None:
    """The slice gives the figures of the full robot 3 run cut to the slice's time span."""
    cut = mrclam_slice.robots[3]
    span = float(cut.odometry.t[-1] - cut.odometry.t[0])
    on_slice = run_robot(cut, mrclam_slice.landmarks)
    on_full = run_robot(dataset6.robots[3], dataset6.landmarks, window=(0.0, span))
    assert on_slice.readings_used == on_full.readings_used
    assert on_slice.readings_skipped == on_full.readings_skipped
    for key in ("landmark_rmse_m", "landmark_rmse_aligned_m", "ate_m", "nees_mean"):
        # the ATE's last samples differ by where the window ends (measured: 4e-6 m)
        assert getattr(on_slice, key) == pytest.approx(getattr(on_full, key), rel=1e-4), key


def test_dataset6_goal_with_one_setting(dataset6: MrclamDataset) -> None:
    """The issue's goal, averaged over the five robots, with the default setting."""
    results = evaluate_dataset(dataset6)
    mean = mean_result(results)
    assert mean["landmark_rmse_m"] <= 0.45
    assert mean["landmark_rmse_aligned_m"] <= 0.08
    assert mean["ate_m"] <= 0.40
    assert 1.0 <= mean["nees_mean"] <= 6.0
    for r in results:  # no robot is left behind, and every robot is honest (the goal)
        assert r.landmark_rmse_aligned_m < 0.12 and r.ate_m < 0.6
        assert 0.5 <= r.nees_mean <= 6.0, r.robot


@pytest.mark.parametrize(
    ("mrclam", "robot"), [("mrclam_slice", 3), ("dataset6", 2)], indirect=["mrclam"]
)
def test_merged_predictions_match_per_sample(mrclam: MrclamDataset, robot: int) -> None:
    rec = mrclam.robots[robot]
    window = (0.0, 60.0)
    merged = run_robot(rec, mrclam.landmarks, window=window)
    single = run_robot(rec, mrclam.landmarks, MrclamSetting(merge_predictions=False), window=window)
    assert merged.readings_used == single.readings_used > 40
    for key in ("landmark_rmse_m", "landmark_rmse_aligned_m", "ate_m", "nees_mean"):
        assert getattr(merged, key) == pytest.approx(getattr(single, key), rel=1e-6)


@pytest.mark.parametrize(
    ("mrclam", "skipped_in_file"),
    # the slice's count: awk over its Robot3_Measurement.dat (robot barcodes 5, 14, 23, 32)
    [("mrclam_slice", 387), ("dataset6", 1279)],
    indirect=["mrclam"],
)
def test_eval_command_json_and_tum(
    mrclam: MrclamDataset,
    skipped_in_file: int,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    parser = argparse.ArgumentParser(prog="picar-slam")
    add_eval_command(parser.add_subparsers(dest="command"))
    args = parser.parse_args(
        ["eval", "mrclam", str(mrclam.root), "--robots", "3", "--json", "--window", "0", "120"]
        + ["--tum-dir", str(tmp_path)]
    )
    assert args.func(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"robots", "mean"}
    (row,) = out["robots"]
    assert list(row) == ["robot", *RESULT_KEYS] and row["robot"] == 3
    assert set(out["mean"]) == set(RESULT_KEYS)
    # only the skipped readings inside the window are counted, not all in the file
    rec = load_dataset(mrclam.root, robots=[3]).robots[3]
    rd, t0 = rec.readings, rec.odometry.t[0]
    in_window = int(np.count_nonzero((rd.skipped_t > t0) & (rd.skipped_t <= t0 + 120.0)))
    assert rd.skipped == skipped_in_file
    assert 0 < row["readings_skipped"] == in_window < skipped_in_file
    assert row["readings_used"] > 300
    # the TUM files: same stamps, and the ATE recomputed from them is the reported one
    est = np.loadtxt(tmp_path / "robot3_estimate.tum")
    gt = np.loadtxt(tmp_path / "robot3_groundtruth.tum")
    assert est.shape == gt.shape and est.shape[1] == 8
    assert np.array_equal(est[:, 0], gt[:, 0])
    assert np.allclose(np.linalg.norm(est[:, 4:], axis=1), 1.0)
    ate = math.sqrt(np.mean(np.sum((est[:, 1:3] - gt[:, 1:3]) ** 2, axis=1)))
    assert ate == pytest.approx(row["ate_m"], rel=1e-4)


def test_eval_command_calibrate_reports_each_robots_odometry(
    dataset6: MrclamDataset, capsys: pytest.CaptureFixture[str]
) -> None:
    mrclam = dataset6
    parser = argparse.ArgumentParser(prog="picar-slam")
    add_eval_command(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["eval", "mrclam", str(mrclam.root), "--robots", "3", "--json"])
    assert args.func(args) == 0
    (plain,) = json.loads(capsys.readouterr().out)["robots"]
    assert "odometry" not in plain  # the default setting does not calibrate
    args = parser.parse_args(
        ["eval", "mrclam", str(mrclam.root), "--robots", "3", "--json", "--calibrate"]
    )
    assert args.func(args) == 0
    (row,) = json.loads(capsys.readouterr().out)["robots"]
    odo = row["odometry"]
    assert set(odo) == {"speed_scale", "yaw_rate_scale"}
    for v in odo.values():
        assert set(v) == {"value", "sigma"} and 0.0 < v["sigma"] < 0.05  # below the prior's
    # robot 3 over-reports its turns: Vicon says 0.92..0.95 (MrclamSetting.calibrate_odometry)
    yaw = odo["yaw_rate_scale"]
    assert abs(yaw["value"] - 0.935) < 3 * yaw["sigma"] + 0.015


def test_refine_on_robot4_lowers_ate_with_honest_covariance(dataset6: MrclamDataset) -> None:
    """The smoother over robot 4's whole run (measured: filter ATE 0.46 m, refined 0.31 m,
    refined NEES 1.3): lower ATE, NEES within the issue's [0.5, 6], every landmark kept."""
    res = run_robot(dataset6.robots[4], dataset6.landmarks, refine=True)
    ref = res.refined
    assert ref is not None
    assert ref.ate_m <= 0.8 * res.ate_m
    assert 0.5 <= ref.nees_mean <= 6.0
    assert sorted(ref.landmarks) == sorted(res.landmarks)
    assert ref.landmark_rmse_aligned_m < 0.12
    assert np.array_equal(ref.trajectory_t, res.trajectory_t)  # ATE at the same times
    assert ref.readings_used + ref.readings_gated == res.readings_used + res.readings_gated


def test_eval_command_refine_json(
    mrclam_slice: MrclamDataset, capsys: pytest.CaptureFixture[str]
) -> None:
    parser = argparse.ArgumentParser(prog="picar-slam")
    add_eval_command(parser.add_subparsers(dest="command"))
    args = parser.parse_args(
        ["eval", "mrclam", str(mrclam_slice.root), "--robots", "3", "--json", "--window", "0", "90"]
        + ["--refine"]
    )
    assert args.func(args) == 0
    out = json.loads(capsys.readouterr().out)
    (row,) = out["robots"]
    assert list(row) == ["robot", *RESULT_KEYS, "refined"]
    assert list(row["refined"]) == ["robot", *RESULT_KEYS]
    assert set(out["mean"]) == {*RESULT_KEYS, "refined"}
    ref = row["refined"]
    # the same readings (all accepted here), scored at the same times
    assert ref["readings_used"] + ref["readings_gated"] == row["readings_used"]
    assert ref["readings_skipped"] == row["readings_skipped"]
    assert 0.0 < ref["ate_m"] < 0.3 and 0.5 <= ref["nees_mean"] <= 6.0


@pytest.mark.parametrize(
    ("mrclam", "robot"), [("mrclam_slice", "3"), ("dataset6", "4")], indirect=["mrclam"]
)
def test_eval_command_table_and_bad_directory(
    mrclam: MrclamDataset, robot: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    parser = argparse.ArgumentParser(prog="picar-slam")
    add_eval_command(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["eval", "mrclam", str(tmp_path / "nowhere")])
    assert args.func(args) == 2
    assert "not a directory" in capsys.readouterr().err
    args = parser.parse_args(
        [
            "eval",
            "mrclam",
            str(mrclam.root),
            "--robots",
            robot,
            "--dead-reckoning",
            "--window",
            "0",
            "60",
        ]
    )
    assert args.func(args) == 0
    text = capsys.readouterr().out
    assert "dead reckoning" in text and "mean" in text


def test_picar_slam_has_the_eval_command(tmp_path: Path) -> None:
    from server.cli import build_parser

    args = build_parser().parse_args(["eval", "mrclam", str(tmp_path), "--json"])
    assert args.func.__name__ == "_eval_mrclam"


def test_groundtruth_interpolation_is_used_for_ate() -> None:
    from slam.evaluate import position_ate

    gt = GroundTruth(t=np.array([0.0, 10.0]), pose=np.array([[0.0, 0, 0], [10.0, 0, 0]]))
    times = np.array([-1.0, 2.0, 5.0, 11.0])  # outside the span: not scored
    est = np.array([[50.0, 0], [2.0, 0.3], [5.0, -0.4], [50.0, 0]])
    assert position_ate(times, est, gt) == pytest.approx(math.sqrt((0.09 + 0.16) / 2))
