"""The collision guard: its prediction is the car's own motion model, a free command passes
untouched, a car driving at a stand is stopped or steered before its true body touches it,
reversing out of a tight spot is allowed, and the circle after the issue's stop clears the map."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hardware.sim.world import default_world
from navigation.command import DriveCommand
from navigation.guard import (
    CarBody,
    GuardAction,
    GuardConfig,
    guard_command,
    lap_clearance,
    make_scene,
    pick_circle,
    predict_poses,
    relative_covariances,
)
from navigation.path import NoPathError
from slam.motion import BicycleModel

BODY = CarBody(radius=0.15, offset=0.07, wheelbase=0.14, max_steering=0.6)
STAND = 0.15
BOUNDS = (-2.0, -1.5, 2.0, 1.5)
CONFIG = GuardConfig()


def scene_with(centers: list[tuple[float, float]], sigma: float = 0.0):
    c = np.array(centers, dtype=float).reshape(-1, 2)
    covs = np.tile(np.eye(2) * sigma**2, (len(c), 1, 1))
    pose_cov = np.eye(3) * sigma**2
    return make_scene(BODY, BOUNDS, STAND, c, covs, list(range(1, len(c) + 1)), pose_cov)


def test_the_prediction_is_the_bicycle_model_step_by_step() -> None:
    pose = np.array([0.3, -0.2, 2.5])
    u = np.array([[0.2, 0.4], [-0.15, -0.6], [0.1, 0.0]])
    times = np.arange(0.0, 1.01, 0.1)
    got = predict_poses(pose, u, times, BODY.wheelbase)
    model = BicycleModel(BODY.wheelbase)
    for k, (v, g) in enumerate(u):
        p = pose.copy()
        for j in range(1, len(times)):
            p = model.move(p, (v, g), 0.1)
            assert np.allclose(got[k, j, :2], p[:2], atol=1e-12)
            assert math.isclose(
                math.remainder(got[k, j, 2] - p[2], 2 * math.pi), 0.0, abs_tol=1e-12
            )


def test_relative_covariance_is_the_covariance_of_the_difference() -> None:
    rng = np.random.default_rng(1)
    a = rng.standard_normal((9, 9))
    P = a @ a.T
    rel = relative_covariances(P)
    for k in range(3):
        J = np.zeros((2, 9))
        J[:, 3 + 2 * k : 5 + 2 * k] = np.eye(2)
        J[:, :2] -= np.eye(2)
        assert np.allclose(rel[k], J @ P @ J.T)


def test_a_free_space_command_is_passed_on_untouched() -> None:
    scene = scene_with([(1.5, 1.0)])
    cmd = DriveCommand(0.2, 0.1)
    v = guard_command(np.array([0.0, 0.0, 0.0]), cmd, scene, BODY, CONFIG)
    assert v.command is cmd and v.action is GuardAction.CLEAR and v.reason is None


def _true_contact(pose: np.ndarray, stand: np.ndarray) -> float:
    """Signed gap between the true body disc and the true stand."""
    c = pose[:2] + BODY.offset * np.array([math.cos(pose[2]), math.sin(pose[2])])
    return float(np.hypot(*(c - stand)) - BODY.radius - STAND)


@pytest.mark.parametrize("steering", [0.0, 0.1, -0.15])
def test_a_car_driving_at_a_stand_is_stopped_or_bent_before_contact(steering: float) -> None:
    """True motion in the loop's rhythm: the guarded command is held for a period (0.5 s) on the
    bicycle model with the sim's first-order speed lag, from a slightly wrong estimate."""
    stand = np.array([1.0, 0.0])
    scene = scene_with([tuple(stand)], sigma=0.01)
    model = BicycleModel(BODY.wheelbase)
    true = np.array([-0.5, 0.02, 0.0])
    speed = 0.0
    reasons = []
    for _ in range(40):
        est = true + np.array([0.005, -0.005, 0.0])
        v = guard_command(est, DriveCommand(0.25, steering), scene, BODY, CONFIG)
        if v.reason:
            reasons.append(v.reason)
        for _ in range(50):  # 0.5 s at 10 ms, lag 0.15 s
            speed += (v.command.speed - speed) * (1.0 - math.exp(-0.01 / 0.15))
            true = model.move(true, (speed, v.command.steering), 0.01)
            assert _true_contact(true, stand) > 0.0
            assert abs(true[0] + BODY.offset * math.cos(true[2])) < 2.0 - BODY.radius
            assert abs(true[1] + BODY.offset * math.sin(true[2])) < 1.5 - BODY.radius
    assert reasons and all(("landmark 1's stand" in r or "arena wall" in r) for r in reasons)
    assert all(r.startswith(("slowed", "steered", "stopped")) for r in reasons)
    if steering == 0.0:
        assert "landmark 1's stand" in reasons[0]


def test_stopped_names_the_wall_and_what_to_do() -> None:
    scene = scene_with([])
    pose = np.array([1.765, 0.0, 0.0])  # the body 0.015 m from touching the wall at x = 2
    v = guard_command(pose, DriveCommand(0.2, 0.0), scene, BODY, CONFIG)
    assert v.action is GuardAction.STOPPED and v.command.speed == 0.0
    assert v.reason is not None and v.reason.startswith("stopped: the arena wall")
    assert "drive backwards" in v.reason


def test_reversing_out_of_a_tight_spot_is_allowed() -> None:
    stand = (0.5, 0.0)
    scene = scene_with([stand], sigma=0.02)
    pose = np.array([0.5 - 0.07 - 0.31, 0.0, 0.0])  # body 0.01 from the stand, inside k sigma
    forward = guard_command(pose, DriveCommand(0.1, 0.0), scene, BODY, CONFIG)
    assert forward.action is GuardAction.STOPPED
    back = DriveCommand(-0.1, 0.3)
    v = guard_command(pose, back, scene, BODY, CONFIG)
    assert v.command is back and v.action is GuardAction.CLEAR


def test_the_circle_after_the_issues_stop_clears_every_stand() -> None:
    world = default_world()
    c = np.array([[lm.x, lm.y] for lm in world.landmarks])
    ids = [lm.tag_id for lm in world.landmarks]
    covs = np.tile(np.eye(2) * 1e-4, (len(c), 1, 1))
    scene = make_scene(BODY, world.bounds, world.stand_radius, c, covs, ids, np.eye(3) * 1e-4)
    configured = DriveCommand(0.15, 0.175)
    blocked = 0
    for heading in np.radians(np.arange(-180.0, 180.0, 15.0)):
        pose = np.array([1.15, 0.21, heading])
        if lap_clearance(pose, configured, scene, BODY)[0] < 0.0:
            blocked += 1
        circle = pick_circle(pose, configured, scene, BODY, margin=0.03)
        # the true body over the whole lap keeps clear of every true stand and the walls
        kappa = math.tan(abs(circle.steering)) / BODY.wheelbase
        times = np.linspace(0.0, 2 * math.pi / (kappa * circle.speed), 721)
        poses = predict_poses(pose, [[circle.speed, circle.steering]], times, BODY.wheelbase)[0]
        for stand in c:
            assert min(_true_contact(p, stand) for p in poses) > 0.0
        centres = poses[:, :2] + BODY.offset * np.c_[np.cos(poses[:, 2]), np.sin(poses[:, 2])]
        assert np.all(np.abs(centres[:, 0]) < 2.0 - BODY.radius)
        assert np.all(np.abs(centres[:, 1]) < 1.5 - BODY.radius)
    assert blocked > 0  # the configured circle itself would hit something from here (the bug)


def test_no_circle_is_refused_with_what_to_do() -> None:
    scene = scene_with([(0.0, 0.6), (0.0, -0.6), (0.6, 0.0), (-0.6, 0.0)])
    with pytest.raises(NoPathError) as err:
        pick_circle(np.zeros(3), DriveCommand(0.15, 0.175), scene, BODY, margin=0.03)
    assert err.value.reason == "no_circle" and "open space" in str(err.value)
