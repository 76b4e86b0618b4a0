"""``picar-slam refine RUN_DIR`` on a recorded simulated run: the core drives the default world's
circle (direct sensor, by hand, no threads), its steps are written as the service's recorder
writes them, and the refined map and trajectory are not worse than the filter's against the
simulator's truth; the map file loads as the service loads one, the TUM file parses; a bad log
gets a clear message."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from hardware.sim.car import make_sim_car
from hardware.sim.config import SimConfig
from hardware.sim.direct_sensor import DirectSensor
from hardware.sim.world import default_world
from server.cli import main
from server.core import LoadMap, StartCircle
from server.mapfile import filter_from_json, map_json
from server.recorder import Recorder
from server.refine_run import REFINED_MAP, REFINED_TUM, run_problem
from tests.integration.test_core_run import HandShell, _core
from tests.simparts import sim_truth

STEPS = 140  # 70 s: two laps of the circle


class LoggedShell(HandShell):
    """The hand shell, with the pose its log starts from."""

    log_start: list[float]


def _record(directory: Path, shell: LoggedShell) -> None:
    core = shell.core
    start = core.start
    meta = {
        "initial_pose": shell.log_start,
        "initial_sigma_xy": start.sigma_xy,
        "initial_sigma_theta": start.sigma_theta,
        "gate_chi2": start.gate_chi2,
        "wheelbase": core.wheelbase,
        "simulated": True,
    }
    rec = Recorder(directory, meta)
    for step in shell.log:
        rec.write_step(step)
    rec.close()


def _drive(steps: int, seed: int) -> tuple[LoggedShell, dict[float, np.ndarray]]:
    world = default_world()
    car = make_sim_car(world, SimConfig(render_frames=False), realtime=False, seed=seed)
    # the service's default filter (no odometry calibration states: the smoother has none either)
    core = _core(world, car, calibrate_odometry=False)
    shell = LoggedShell(world, car, core, DirectSensor(world, car, seed=seed + 1))
    shell.log_start = [float(v) for v in core.ekf.pose]
    core.apply(StartCircle())
    truth: dict[float, np.ndarray] = {}
    for _ in range(steps):
        st = shell.step()
        truth[round(st.stamp, 6)] = sim_truth(car).true_pose().copy()
    return shell, truth


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, LoggedShell, dict]:
    shell, truth = _drive(STEPS, seed=11)
    run = tmp_path_factory.mktemp("run")
    _record(run, shell)
    return run, shell, truth


def _tum(path: Path) -> dict[float, np.ndarray]:
    rows = {}
    for line in path.read_text().splitlines():
        t, x, y, z, qx, qy, qz, qw = (float(v) for v in line.split())
        assert z == 0.0 and qx == 0.0 and qy == 0.0
        assert qz**2 + qw**2 == pytest.approx(1.0)
        rows[round(t, 6)] = np.array([x, y, 2.0 * math.atan2(qz, qw)])
    return rows


def test_refine_writes_a_map_and_trajectory_not_worse_than_the_filter(
    recorded, capsys: pytest.CaptureFixture[str]
) -> None:
    run, shell, truth = recorded
    assert main(["refine", str(run)]) == 0
    out, err = capsys.readouterr()
    assert "refine: replaying" in err and "refine: smoothing" in err and "cost" in err
    assert str(run / REFINED_MAP) in out and str(run / REFINED_TUM) in out

    true_lms = shell.car.truth.true_landmarks()
    refined = filter_from_json((run / REFINED_MAP).read_text(), gate_chi2=13.8)
    filt = shell.core.ekf
    assert sorted(refined.landmark_ids) == sorted(filt.landmark_ids) == sorted(true_lms)

    def error(ekf) -> float:  # noqa: ANN001
        return float(np.mean([np.hypot(*(ekf.landmark(i)[0] - true_lms[i])) for i in true_lms]))

    assert error(refined) <= error(filt), (error(refined), error(filt))
    # honest covariances: each refined landmark within its 99.9 % ellipse of the truth
    for i in true_lms:
        mean, cov = refined.landmark(i)
        e = mean - true_lms[i]
        assert float(e @ np.linalg.solve(cov, e)) < 13.8, i

    # the trajectory at the step ends (nodes there) against the truth, as the filter's
    traj = _tum(run / REFINED_TUM)
    filt_xy = {round(s.stamp, 6): np.array(s.pose) for s in shell.log}
    common = sorted(set(truth) & set(traj))
    assert len(common) == STEPS
    ate_refined = np.sqrt(np.mean([np.sum((traj[t][:2] - truth[t][:2]) ** 2) for t in common]))
    ate_filter = np.sqrt(np.mean([np.sum((filt_xy[t][:2] - truth[t][:2]) ** 2) for t in common]))
    assert ate_refined <= ate_filter, (ate_refined, ate_filter)
    times = sorted(traj)
    assert times == sorted(set(times)) and len(times) == run_problem(run).problem.n_nodes


def test_the_problem_has_a_node_per_prediction_and_every_reading(recorded) -> None:
    run, shell, _ = recorded
    rp = run_problem(run)
    ops = [r for s in shell.log for r in s.records]
    assert rp.problem.n_nodes == 1 + sum(r.op == "predict" for r in ops)
    assert rp.problem.obs_node.size == sum(r.op == "update" for r in ops)
    assert rp.first_step == 0 and rp.steps == STEPS
    np.testing.assert_array_equal(rp.problem.poses[0], shell.log_start)


def test_a_missing_log_and_a_loaded_map_are_refused_with_the_reason(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["refine", str(tmp_path / "nowhere")]) == 2
    assert "refine: cannot read the log" in capsys.readouterr().err

    shell, _ = _drive(12, seed=21)
    shell.core.apply(LoadMap(map_json(shell.core.ekf), "map loaded"))
    shell.step()
    _record(tmp_path / "loaded", shell)
    assert main(["refine", str(tmp_path / "loaded")]) == 2
    err = capsys.readouterr().err
    assert "loads a saved map at step 12" in err and "refine the run that made the map" in err
