"""The whole stack, faster than real time: the simulated car drives the report's circle for three
simulated minutes, seen through the real rendered-camera pipeline (render -> decode -> refine ->
PnP -> fusion) and mapped by the EKF through the service's own loop; then it plans and drives
to goals across the arena; then the recorded log replays to the same estimates.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from server.config import ServiceConfig, with_overrides
from server.replay import replay
from server.service import Service, build_service
from server.state import GoalPose, LoopState
from slam.geometry import wrap_angle
from tests.simparts import sim_clock, sim_truth

CIRCLE_STEPS = 360  # 3 simulated minutes at 0.5 s
Mapped = tuple[Service, list[float], LoopState]  # the service after the circle, its NEES, state


def _pose_nees(st: LoopState) -> float:
    assert st.truth is not None
    e = st.truth.pose - st.pose
    e[2] = wrap_angle(e[2])
    return float(e @ np.linalg.solve(st.pose_cov, e))


@pytest.fixture(scope="module")
def mapped(tmp_path_factory: pytest.TempPathFactory) -> Mapped:
    d = tmp_path_factory.mktemp("run")
    cfg = with_overrides(
        ServiceConfig(),
        car={"kind": "sim", "sensor": "camera", "realtime": False, "seed": 3},
        record={"enabled": True, "directory": str(d)},
        service={"token": "t" * 24, "token_file": str(d / "token")},
        sim={"camera_fps": 16.0},  # 8 rendered frames a step keeps the test quick
        # the goals below were laid out for the uncalibrated estimate: with the odometry
        # calibrated the car ends the first leg at another pose, from which the follower finds
        # no manoeuvre to the second goal (goal-mode replanning: issue 12)
        slam={"calibrate_odometry": False},
    )
    svc = build_service(cfg)
    svc.loop.start_circle()
    nees = []
    st = svc.loop.latest
    for _ in range(CIRCLE_STEPS):
        sim_clock(svc.car).advance(cfg.loop.period_s)
        st = svc.loop.step_once()
        nees.append(_pose_nees(st))
    return svc, nees, st


def test_circle_maps_every_landmark_consistently(mapped: Mapped) -> None:
    svc, nees, st = mapped
    assert st.fault is None
    assert st.truth is not None
    assert sorted(lm.landmark_id for lm in st.landmarks) == sorted(st.truth.landmarks)
    frames_used = st.health["frames_used"]
    assert isinstance(frames_used, int) and frames_used > CIRCLE_STEPS * 4  # the camera ran

    err = np.array([lm.mean - st.truth.landmarks[lm.landmark_id] for lm in st.landmarks])
    rmse = float(np.sqrt(np.mean(np.sum(err**2, axis=1))))
    assert rmse < 0.10, f"landmark RMSE {rmse:.3f} m"

    # Joint landmark NEES of the final map, with the map's joint covariance (the landmarks are
    # correlated through the map frame they share, more with every lap: the sum of their
    # marginal NEES is no chi-square): chi-square with 2N dof. One-sided here: the filter's
    # process noise is a real car's (slam section defaults), and the simulated car errs far
    # less (a constant 3 % and 0.01 rad, which no white noise models), so the filter is
    # cautious on it by design and must never be overconfident. Two-sided checks: with matched
    # noise (tests/slam/test_consistency.py) and on real robots (tests/slam/test_mrclam_eval.py).
    n = len(st.landmarks)
    ekf = svc.loop.ekf
    slots = [ekf.landmark_slot(lm.landmark_id) for lm in st.landmarks]
    idx = np.ravel([(s, s + 1) for s in slots])
    joint = float(err.ravel() @ np.linalg.solve(ekf.cov[np.ix_(idx, idx)], err.ravel()))
    hi = float(chi2.ppf(0.975, 2 * n))
    assert joint <= hi, f"landmark NEES {joint:.1f} above {hi:.1f}: overconfident"

    # Pose NEES: successive steps are strongly correlated, so the per-step test is used: the
    # 3-dof 99 % bound holds in >= 95 % of the steps, and the run's mean is at most 6 (an
    # overconfident filter - the textbook failure - gives tens). One-sided, as above.
    nees_arr = np.array(nees[20:])
    inside = float(np.mean(nees_arr <= chi2.ppf(0.99, 3)))
    assert inside >= 0.95, f"pose NEES inside the 99 % bound in only {inside:.0%} of steps"
    assert float(nees_arr.mean()) <= 6.0, f"mean pose NEES {nees_arr.mean():.2f}"


def test_then_plans_and_reaches_goals_across_the_arena_without_contact(mapped: Mapped) -> None:
    svc, _, _ = mapped
    loop = svc.loop
    loop.stop("mapping done")
    for goal, planner in (
        (GoalPose(0.0, 0.75), "voronoi"),
        (GoalPose(-0.9, -0.4, 0.0), "visibility"),
    ):
        legs = loop.start_route([goal], planner)
        assert legs[0].clearance_m > 0.0
        st = loop.latest
        for _ in range(240):
            sim_clock(svc.car).advance(0.5)
            st = loop.step_once()
            if st.mode == "idle":
                break
        assert st.route is not None and st.route.state == "reached", st.route
        assert st.truth is not None
        assert np.hypot(st.truth.pose[0] - goal.x, st.truth.pose[1] - goal.y) < 0.12
        if goal.heading is not None:
            assert abs(wrap_angle(st.truth.pose[2] - goal.heading)) < np.radians(20)
        contact = sim_truth(svc.car).contact
        assert contact is None, contact
        assert st.command == (0.0, 0.0)


def test_the_recorded_log_replays_to_the_same_estimates(mapped: Mapped) -> None:
    svc, _, _ = mapped
    svc.loop.reset_map()  # a reset is a recorded filter call too
    sim_clock(svc.car).advance(0.5)
    svc.loop.step_once()
    recorder = svc.recorder
    assert recorder is not None
    recorder.close()
    result = replay(recorder.directory)
    assert result.steps >= CIRCLE_STEPS
    assert result.max_pose_diff == 0.0 and result.max_landmark_diff == 0.0
    assert Path(recorder.directory, "trajectory.tum").read_text().count("\n") == result.steps
