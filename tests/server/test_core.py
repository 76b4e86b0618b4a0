"""The robot core on its own, without threads or a clock: prediction from the control history,
correction at the readings' time, the mode machine, reset/load, the fault latch, and degrading
before faulting on overruns."""

from __future__ import annotations

import threading
import time
from dataclasses import replace

import numpy as np
import pytest

from navigation.command import DriveCommand
from navigation.controller import CarLimits
from navigation.follower import FollowerConfig, PathFollower
from navigation.world import ObstacleConfig
from server.core import (
    OVERRUN_CEILING,
    ClearFault,
    CoreSettings,
    EnterFault,
    LoadMap,
    LoopFaultError,
    ResetMap,
    RobotCore,
    StartCircle,
    StartRoute,
    StepInputs,
    Stop,
    overrun_verdict,
    pose_ahead,
)
from server.health import PerceptionFigures
from server.mapfile import map_json
from server.navigator import Navigator
from server.perception import Perceived
from server.records import Predict, Reset, Update
from server.state import GoalPose
from slam.motion import BicycleModel
from slam.observe import observe
from vision.observation import Observation

WHEELBASE = 0.14
CIRCLE = DriveCommand(0.15, 0.175)


def make_core(
    *, start_observe_s: float = 0.0, overrun_streak: int = CoreSettings.overrun_streak
) -> RobotCore:
    nav = Navigator(
        bounds=(-3.0, -3.0, 3.0, 3.0),
        obstacles=ObstacleConfig(stand_radius=0.1, car_radius=0.15, margin=0.03, k_sigma=2.0),
        follower=PathFollower(CarLimits(), FollowerConfig(control_period=0.5)),
        circle=CIRCLE,
    )
    # the anchored start's hold is off unless asked for (tests/server/test_anchor.py)
    settings = CoreSettings(start_observe_s=start_observe_s, overrun_streak=overrun_streak)
    return RobotCore(nav, settings, WHEELBASE)


def reading(core: RobotCore, lid: int, xy: tuple[float, float], stamp: float) -> Observation:
    """A noiseless reading of a landmark at ``xy`` from the core's current estimate."""
    z, _, _ = observe(core.ekf.pose, np.asarray(xy), (0.0, 0.0))
    return Observation(lid, float(z[0]), float(z[1]), np.diag([1e-4, 1e-4]), stamp=stamp)


def still(*obs: Observation, figures: Perceived | None = None) -> StepInputs:
    """Inputs of a step standing still since time 0 (``figures``: the perception's figures)."""
    perceived = Perceived([]) if figures is None else figures
    return StepInputs(replace(perceived, observations=list(obs)), [(0.0, (0.0, 0.0))])


def test_a_step_reads_no_clock_and_starts_no_thread(monkeypatch: pytest.MonkeyPatch) -> None:
    core = make_core()
    core.apply(StartCircle())
    results = []

    def forbidden(*_: object, **__: object) -> None:
        raise AssertionError("the core read a clock or started a thread")

    with monkeypatch.context() as m:
        for name in ("time", "perf_counter", "monotonic", "process_time", "sleep"):
            m.setattr(time, name, forbidden)
        m.setattr(threading.Thread, "start", forbidden)
        for k in range(1, 6):
            obs = [Observation(1, 1.0, 0.1 * k, np.diag([1e-4, 1e-4]), stamp=0.5 * k - 0.1)]
            inputs = StepInputs(Perceived(obs), [(0.0, (CIRCLE.speed, CIRCLE.steering))])
            results.append(core.step(inputs, 0.5 * k))
    assert all(r.fault is None for r in results) and core.fault is None
    assert results[-1].command == CIRCLE and results[-1].state.step == 5


def test_prediction_integrates_the_applied_control_history_piece_by_piece() -> None:
    core = make_core()
    history = [(0.0, (0.2, 0.1)), (0.3, (0.0, 0.0)), (0.4, (-0.1, -0.2))]
    result = core.step(StepInputs(Perceived([]), history), 0.5)
    predicts = [r for r in result.records if isinstance(r, Predict)]
    assert [p.dt for p in predicts] == pytest.approx([0.3, 0.1, 0.1])
    assert [p.u for p in predicts] == [(0.2, 0.1), (0.0, 0.0), (-0.1, -0.2)]
    model = BicycleModel(WHEELBASE)
    pose = np.zeros(3)
    for dt, u in ((0.3, (0.2, 0.1)), (0.1, (0.0, 0.0)), (0.1, (-0.1, -0.2))):
        pose = model.step(pose, np.array(u), dt)[0]
    assert np.allclose(result.state.pose, pose, atol=1e-12)
    # the process noise grows with the speed: sigma_v = 0.1 |v| + 0.01 per loop period (0.5 s),
    # white: over a piece of dt its variance is that times period / dt
    assert predicts[0].U[0][0] == pytest.approx((0.1 * 0.2 + 0.01) ** 2 * 0.5 / 0.3)
    assert predicts[1].U[0][0] == pytest.approx(0.01**2 * 0.5 / 0.1)
    assert predicts[2].U[1][1] == pytest.approx(0.05**2 * 0.5 / 0.1)
    assert core.t_last == 0.5


def test_readings_correct_the_estimate_at_their_own_times() -> None:
    core = make_core()
    obs = [
        Observation(i, 1.0 + i, 0.1, np.diag([1e-4, 1e-4]), stamp=s)
        for i, s in ((3, 0.4), (1, 0.1), (2, 0.2), (4, 0.4))
    ]
    result = core.step(StepInputs(Perceived(obs), [(0.0, (0.1, 0.0))]), 0.5)
    kinds = [(type(r).__name__, getattr(r, "dt", None)) for r in result.records]
    assert [k for k, _ in kinds] == ["Predict", "Update", "Predict", "Update", "Predict"] + [
        "Update",
        "Update",
        "Predict",
    ]
    dts = [dt for _, dt in kinds if dt is not None]
    assert dts == [pytest.approx(0.1), pytest.approx(0.1), pytest.approx(0.2), pytest.approx(0.1)]
    updates = [r.landmark_id for r in result.records if isinstance(r, Update)]
    assert updates == [1, 2, 3, 4]  # in time order
    assert result.state.health["observations_new"] == 4
    assert sorted(lm.landmark_id for lm in result.state.landmarks) == [1, 2, 3, 4]


def test_a_reading_is_placed_from_the_pose_at_its_own_time() -> None:
    """The car turns at 0.27 rad/s; two tags read exactly early and late in the step land where
    they are (a reading applied at the step's median time was off by the turn between)."""
    u = (0.2, 0.175)  # the circle's command
    model = BicycleModel(WHEELBASE)
    truth = {1: np.array([1.2, -0.5]), 2: np.array([1.0, 0.9])}
    obs = []
    for lid, stamp in ((1, 0.05), (2, 0.45)):
        pose = model.move(np.zeros(3), u, stamp)
        z, _, _ = observe(pose, truth[lid], (0.05, 0.0))
        cov = np.diag([1e-6, 1e-8])
        obs.append(Observation(lid, float(z[0]), float(z[1]), cov, stamp, (0.05, 0.0)))
    core = make_core()
    core.step(StepInputs(Perceived(obs), [(0.0, u)]), 0.5)
    for lid, xy in truth.items():
        assert np.allclose(core.ekf.landmark(lid)[0], xy, atol=1e-9)


def test_the_process_noise_does_not_depend_on_how_a_step_is_cut() -> None:
    """Readings at their own times cut a step into pieces; the pose's noise is a random walk in
    time, so a step cut at three readings ends as uncertain as one that is not cut."""
    history = [(0.0, (0.2, 0.3))]
    whole = make_core()
    whole.step(StepInputs(Perceived([]), history), 0.5)
    cut = make_core()
    stamps = (0.05, 0.2, 0.35)
    obs = [Observation(9, 1.0, 0.0, np.diag([1e4, 1e4]), stamp=s) for s in stamps]  # no info
    cut.step(StepInputs(Perceived(obs), history), 0.5)
    assert np.allclose(cut.ekf.pose, whole.ekf.pose, atol=1e-12)
    # dt = 0.5 in one piece vs four pieces: same trace to within the arc's curvature
    assert np.trace(cut.ekf.pose_cov) == pytest.approx(np.trace(whole.ekf.pose_cov), rel=0.05)
    # (the old noise, U per piece, gave the cut step about a quarter of the variance)


def test_readings_are_counted_new_accepted_gated_or_refused() -> None:
    core = make_core()
    core.step(still(reading(core, 5, (1.0, 0.0), 0.5)), 0.5)
    ok = reading(core, 5, (1.0, 0.0), 1.0)
    far = Observation(5, 3.0, 1.0, np.diag([1e-6, 1e-6]), stamp=1.0)  # 2 m off: gated
    bad = Observation(6, float("nan"), 0.0, np.diag([1e-4, 1e-4]), stamp=1.0)
    result = core.step(still(ok, far, bad), 1.0)
    h = result.state.health
    assert (h["observations_new"], h["observations_accepted"]) == (1, 1)
    assert (h["observations_gated"], h["observations_refused"]) == (1, 1)
    updates = [r for r in result.records if isinstance(r, Update)]
    assert [u.landmark_id for u in updates] == [5, 5]  # the refused one is no filter call
    assert [lm.landmark_id for lm in result.state.landmarks] == [5]


def test_circle_stop_and_the_route_that_is_cancelled() -> None:
    core = make_core()
    core.apply(StartCircle())
    assert core.step(still(), 0.5).command == CIRCLE and core.message == "driving a circle"
    pose, view = core.plan_view()
    goals = (GoalPose(2.0, 0.0),)
    legs = tuple(core.navigator.plan_route(pose, goals, "visibility", view))
    core.apply(StartRoute(goals, "visibility", legs))
    r = core.step(still(), 1.0)
    assert r.state.mode == "goal" and r.command.speed > 0 and r.state.path is not None
    assert r.state.route is not None and r.state.route.state == "driving"
    core.apply(Stop("pressed"))
    r = core.step(still(), 1.5)
    assert r.command == DriveCommand(0.0, 0.0) and r.state.mode == "idle"
    assert r.state.route is not None and r.state.route.state == "cancelled"
    assert r.state.route.reason == "pressed" and r.state.message == "pressed"


def test_a_route_whose_goal_turns_out_blocked_fails_with_the_reason() -> None:
    core = make_core()
    pose, view = core.plan_view()
    goals = (GoalPose(2.0, 0.0),)
    core.apply(
        StartRoute(
            goals, "visibility", tuple(core.navigator.plan_route(pose, goals, "visibility", view))
        )
    )
    r = core.step(still(reading(core, 9, (2.0, 0.0), 0.5)), 0.5)  # a stand on the goal
    assert r.state.mode == "idle" and r.command == DriveCommand(0.0, 0.0)
    assert r.state.route is not None and r.state.route.state == "failed"
    reason = r.state.route.reason or ""
    assert "too close to landmark 9's stand" in reason and "Pick a goal" in reason, reason
    assert r.state.message == reason  # the Drive card says how the route ended


def test_reset_forgets_the_map_keeps_the_pose_and_is_recorded() -> None:
    core = make_core()
    history = [(0.0, (0.2, 0.0))]
    core.step(StepInputs(Perceived([reading(core, 1, (1.5, 0.0), 0.5)]), history), 0.5)
    pose = core.ekf.pose.copy()
    core.apply(StartCircle())
    core.apply(ResetMap())
    assert core.ekf.landmark_ids == [] and np.array_equal(core.ekf.pose, pose)
    assert core.navigator.mode == "idle" and core.message == "map reset"
    r = core.step(still(), 1.0)
    assert isinstance(r.records[0], Reset) and r.records[0].pose == tuple(pose)


def test_a_loaded_map_replaces_the_filter_through_its_text() -> None:
    other = make_core()
    other.step(still(reading(other, 4, (1.0, 0.5), 0.5), reading(other, 8, (0.5, -1.0), 0.5)), 0.5)
    text = map_json(other.ekf)
    core = make_core()
    core.apply(StartCircle())
    core.apply(LoadMap(text, "map loaded: 2 landmarks"))
    assert core.ekf.landmark_ids == [4, 8] and core.navigator.mode == "idle"
    assert np.allclose(core.ekf.landmark(8)[0], other.ekf.landmark(8)[0], atol=1e-12)
    r = core.step(still(), 1.0)
    assert r.records[0].op == "load" and r.state.message == "map loaded: 2 landmarks"


def test_a_fault_latches_until_cleared() -> None:
    core = make_core()
    core.apply(StartCircle())
    core.apply(EnterFault("drive: I2C error 121"))
    r = core.step(still(), 0.5)
    assert r.command == DriveCommand(0.0, 0.0) and r.state.fault == "drive: I2C error 121"
    with pytest.raises(LoopFaultError, match="clear the fault first"):
        core.apply(StartCircle())
    r = core.step(StepInputs(Perceived([]), [(0.0, (0, 0))], requests=[StartCircle()]), 1.0)
    assert r.state.mode == "idle" and "clear the fault first" in (r.state.message or "")
    core.apply(ClearFault())
    r = core.step(StepInputs(Perceived([]), [(0.0, (0, 0))], requests=[StartCircle()]), 1.5)
    assert r.state.fault is None and r.command == CIRCLE


def test_an_estimator_error_is_a_fault_of_the_step() -> None:
    core = make_core()
    core.apply(StartCircle())

    def broken(*_: object, **__: object) -> None:
        raise FloatingPointError("covariance blew up")

    core.ekf.predict = broken  # type: ignore[method-assign]
    r = core.step(StepInputs(Perceived([]), [(0.0, (0.15, 0.1))]), 0.5)
    assert r.fault is not None and "FloatingPointError" in r.fault and "blew up" in r.fault
    assert r.command == DriveCommand(0.0, 0.0) and r.state.fault == r.fault
    assert r.records == ()  # the refused call is not recorded


# -- degrade before faulting -------------------------------------------------------------------
def test_perception_shedding_frames_shows_degraded_with_its_figures() -> None:
    core = make_core()
    core.apply(StartCircle())
    r = core.step(
        still(
            figures=Perceived(
                [],
                frames_decoded=2,
                frames_tracked=6,
                cpu_ms=120.0,
                budget_ms=200.0,
                degraded="8 of 20 frames used to fit the budget",
            )
        ),
        0.5,
    )
    assert r.state.degraded == "perception: 8 of 20 frames used to fit the budget"
    assert r.state.health["degraded"] == r.state.degraded and r.fault is None
    p = r.state.health["perception"]
    assert isinstance(p, dict)
    assert (p["frames_decoded"], p["frames_tracked"], p["cpu_ms"], p["budget_ms"]) == (
        2,
        6,
        120.0,
        200.0,
    )
    assert r.command == CIRCLE  # degraded, still driving
    back = core.step(still(figures=Perceived([], budget_ms=200.0)), 1.0)
    assert back.state.degraded is None  # back to normal


def test_an_overrun_streak_degrades_while_perception_can_shed_and_faults_at_its_minimum() -> None:
    core = make_core(overrun_streak=5)
    core.apply(StartCircle())
    shedding = Perceived([], budget_ms=200.0, degraded="10 of 20 frames")
    r = core.step(StepInputs(shedding, [(0.0, (0, 0))], overrun_streak=7), 0.5)
    assert r.fault is None and r.command == CIRCLE
    assert r.state.degraded is not None
    assert r.state.degraded.startswith("steps run long: 7 overruns in a row (period 0.50 s)")
    assert "perception: 10 of 20 frames" in r.state.degraded
    minimum = Perceived([], budget_ms=200.0, degraded="4 of 20 frames", at_minimum=True)
    r = core.step(StepInputs(minimum, [(0.0, (0, 0))], overrun_streak=8), 1.0)
    assert r.fault is not None and r.fault.startswith("loop: 8 overruns in a row")
    assert "fewest frames" in r.fault and r.command == DriveCommand(0.0, 0.0)
    assert r.state.fault == r.fault and r.state.mode == "idle"


def test_overrun_verdicts() -> None:
    unbounded = PerceptionFigures()  # no budget: nothing to shed, as before the budget existed
    assert overrun_verdict(4, 5, 0.5, unbounded) == (None, None)
    assert overrun_verdict(5, 5, 0.5, unbounded) == (
        "loop: 5 overruns in a row (period 0.50 s); "
        "lower loop.frames_per_step or raise loop.period_s",
        None,
    )
    can_shed = PerceptionFigures(budget_ms=200.0)
    fault, degraded = overrun_verdict(5, 5, 0.5, can_shed)
    assert fault is None and degraded is not None and degraded.startswith("steps run long")
    fault, degraded = overrun_verdict(OVERRUN_CEILING * 5, 5, 0.5, can_shed)
    assert degraded is None and fault is not None and "although perception shed" in fault


def test_the_trail_keeps_the_last_poses_and_views_handed_out_never_change() -> None:
    from server.core import Trail

    trail = Trail(4)
    views = []
    for k in range(11):
        trail.append(np.array([k, -k, 0.1 * k]))
        views.append((k, trail.view().copy(), trail.view()))
    for k, copied, view in views:
        assert np.array_equal(view, copied), k  # later appends (and buffer swaps) left it alone
        first = max(0, k - 3)
        assert np.array_equal(view[:, 0], np.arange(first, k + 1)), k
    with pytest.raises(ValueError):
        trail.view()[0, 0] = 5.0  # read-only: a published state cannot be changed


def test_every_step_publishes_the_guards_verdict() -> None:
    core = make_core()
    core.apply(StartCircle())
    r = core.step(still(), 0.5)
    guard = r.state.health["guard"]
    assert isinstance(guard, dict)
    assert guard["action"] == "clear" and guard["reason"] is None  # an empty, open arena
    assert r.command == CIRCLE  # untouched


def test_a_circle_that_cannot_keep_clear_is_refused_with_the_reason() -> None:
    from server.core import CircleRefusedError

    core = make_core()
    t = 0.0
    for lid, xy in enumerate([(0.0, 0.5), (0.0, -0.5), (0.5, 0.0), (-0.5, 0.0)], start=1):
        t += 0.5
        core.step(still(reading(core, lid, xy, t - 0.1)), t)
    with pytest.raises(CircleRefusedError, match="open space"):
        core.apply(StartCircle())
    assert core.navigator.mode == "idle" and core.fault is None
    assert core.message is not None and core.message.startswith("circle refused")
    assert isinstance(CircleRefusedError("x"), LoopFaultError)  # the API answers 409


# -- the command for the pose at the motors ----------------------------------------------------
def test_a_goal_is_judged_where_the_car_will_be_when_the_command_reaches_the_motors() -> None:
    """At 0.2 m/s the car is 0.06 m short of the goal at the step's time (outside the 0.05 m
    tolerance) and 0.02 m short when the step's command reaches the motors 0.2 s later: the
    core stops it there - without the delay it would drive on and stop past the goal."""
    moving = [(0.0, (0.2, 0.0))]
    for delay, reached in ((0.2, True), (0.0, False)):
        core = make_core()
        goals = (GoalPose(0.3, 0.0),)
        pose, view = core.plan_view()
        core.apply(
            StartRoute(
                goals,
                "visibility",
                tuple(core.navigator.plan_route(pose, goals, "visibility", view)),
            )
        )
        r = core.step(StepInputs(Perceived([]), moving, actuation_delay_s=delay), 1.2)
        assert np.allclose(r.state.pose, [0.24, 0.0, 0.0])  # the estimate at the step's time
        route = core.navigator.route
        assert route is not None and (route.state == "reached") is reached, (delay, route)
        assert (r.command.speed == 0.0) is reached


def test_pose_ahead_dead_reckons_the_applied_controls_over_the_delay() -> None:
    history = [(0.0, (0.2, 0.0)), (1.3, (0.1, 0.3))]  # a new command reaches the motors at 1.3
    pose = np.array([0.5, -0.2, 0.4])
    model = BicycleModel(WHEELBASE)
    expect = model.move(model.move(pose, (0.2, 0.0), 0.1), (0.1, 0.3), 0.2)
    assert np.allclose(pose_ahead(pose, history, 1.2, 0.3, WHEELBASE), expect)
    assert pose_ahead(pose, history, 1.2, 0.0, WHEELBASE) is pose


@pytest.mark.parametrize("delay", [-0.1, float("nan"), 5.0])
def test_an_actuation_delay_out_of_range_is_refused_saying_which(delay: float) -> None:
    with pytest.raises(ValueError, match="actuation_delay_s"):
        StepInputs(Perceived([]), [(0.0, (0.0, 0.0))], actuation_delay_s=delay)
