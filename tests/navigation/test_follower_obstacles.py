"""Following planned paths among obstacles: the car never drives through one.

Seeded worlds of 5..20 landmark stands (radius 0.10 m) in a 4 x 4 m arena; nav-plan's planners
(Voronoi and visibility) plan on the world inflated by the car radius (0.16 m) plus the default
margin (0.03 m) and 2 sigma of a small position uncertainty; the follower drives the simulated
car (shared bicycle model) along the path to a random goal heading, its manoeuvres checked
against that same planning world. The property checked is on the TRUE car centre, densely
along the motion: it never enters a stand disc grown by the car radius (stand + car = 0.26 m).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from navigation.controller import CarLimits
from navigation.follower import FollowerConfig, PathFollower
from navigation.path import NoPathError
from navigation.planner import plan
from navigation.world import ObstacleConfig, world_from_map
from slam.geometry import wrap_angle
from slam.motion import BicycleModel

LIMITS = CarLimits(wheelbase=0.14, max_steering=0.6, max_speed=0.3, max_accel=0.6)
STAND, CAR = 0.10, 0.16
OBSTACLES = ObstacleConfig(stand_radius=STAND, car_radius=CAR, margin=0.03, k_sigma=2.0)
ARENA = (0.0, 0.0, 4.0, 4.0)
SUBSTEPS, SIM_TIME = 5, 90.0


def make_world(rng):
    n = int(rng.integers(5, 21))
    centers = rng.uniform(0.3, 3.7, (n, 2))
    sigma = rng.uniform(0.0, 0.01, n)  # up to 1 cm of landmark uncertainty
    covs = np.array([np.eye(2) * s**2 for s in sigma])
    return centers, world_from_map(centers, covs, OBSTACLES, ARENA)


def free_endpoints(rng, world):
    while True:
        s, g = rng.uniform(0.3, 3.7, 2), rng.uniform(0.3, 3.7, 2)
        if np.all(world.point_clearance(np.array([s, g])) >= 0.0) and np.hypot(*(s - g)) > 1.0:
            return s, g


def drive(world, path, start, goal_heading, dt, rng=None):
    """Follow ``path``; with ``rng`` the car is not the model the follower believes (wheelbase
    10 % longer, steering reaching 90 % of the command) and it sees its pose with 1 cm / 0.6 deg
    of noise."""
    config = FollowerConfig(control_period=dt)
    follower = PathFollower(LIMITS, config, clearance=world.point_clearance)
    follower.start(path, goal_heading)
    model = BicycleModel(LIMITS.wheelbase if rng is None else 1.1 * LIMITS.wheelbase)
    steer_scale = 1.0 if rng is None else 0.9
    pose = np.asarray(start, dtype=float).copy()
    trace = [pose.copy()]
    t, status = 0.0, None
    while t <= SIM_TIME:
        seen = pose if rng is None else pose + rng.normal(0.0, [0.01, 0.01, 0.01])
        status = follower.step(seen, t)
        if status.state != "driving":
            break
        u = (status.command.speed, status.command.steering * steer_scale)
        for _ in range(SUBSTEPS):  # the same exact arc, cut in pieces for a dense check
            pose = model.step(pose, u, dt / SUBSTEPS)[0]
            trace.append(pose.copy())
        t += dt
    return status, pose, np.array(trace)


@pytest.mark.parametrize(
    ("dt", "mismatch", "min_rate"), [(0.1, False, 0.9), (0.5, False, 0.8), (0.5, True, 0.75)]
)
def test_planned_paths_are_followed_without_entering_an_obstacle(dt, mismatch, min_rate):
    # 0.1 s control period, and the server's 0.5 s (each command held for half a second);
    # and a car unlike its model with a noisy pose (its manoeuvres re-checked as it drifts)
    rng = np.random.default_rng(42)
    noise = np.random.default_rng(7) if mismatch else None
    cases = reached = 0
    reasons = []
    worst = math.inf
    for _ in range(12):
        centers, world = make_world(rng)
        for planner in ("voronoi", "visibility"):
            s, g = free_endpoints(rng, world)
            start = np.array([*s, rng.uniform(-math.pi, math.pi)])
            goal_heading = float(rng.uniform(-math.pi, math.pi))
            try:
                path = plan(world, start, g, planner, goal_heading=goal_heading)
            except NoPathError:
                continue
            cases += 1
            status, pose, trace = drive(world, path, start, goal_heading, dt, noise)
            d = np.hypot(
                trace[:, None, 0] - centers[None, :, 0], trace[:, None, 1] - centers[None, :, 1]
            )
            clearance = float((d - (STAND + CAR)).min())
            worst = min(worst, clearance)
            assert clearance > 0.0, (
                f"{planner}: the car centre came {-clearance:.3f} m into a stand"
            )
            assert status.state in ("reached", "failed")
            assert status.command.speed == 0.0
            if status.state == "reached":
                reached += 1
                # judged on the pose it saw: with noise, the true pose is within 3 sigma more
                extra = (0.03, 0.03) if mismatch else (0.0, 0.0)
                assert math.hypot(*(pose[:2] - g)) <= 0.05 + extra[0]
                assert abs(wrap_angle(pose[2] - goal_heading)) <= math.radians(10) + extra[1]
            else:
                assert status.reason
                reasons.append(status.reason.split(":")[0])
    print(
        f"\nobstacle worlds, period {dt} s, mismatch {mismatch}: reached {reached}/{cases}, "
        f"failures {reasons}, "
        f"smallest clearance to a stand + car disc {worst:.3f} m"
    )
    assert cases >= 20
    assert reached >= min_rate * cases


def follow_corner(clearance_on: bool):
    from navigation.path import Path
    from navigation.world import Disc, PlanningWorld

    # a right-angle corner with an (already inflated) obstacle just outside it: the path
    # clears it by 2 cm, but a car turning at its minimum radius swings out into it
    world = PlanningWorld((-1.0, -1.0, 3.0, 3.0), [Disc(np.array([1.22, 0.0]), 0.2)])
    xy = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    assert world.path_clearance(xy) > 0.0
    path = Path(np.column_stack([xy, [0.0, math.pi / 2, math.pi / 2]]), 2.0, 0.02, "test")
    follower = PathFollower(
        LIMITS, FollowerConfig(), clearance=world.point_clearance if clearance_on else None
    )
    follower.start(path)
    model = BicycleModel(LIMITS.wheelbase)
    pose, t, worst, modes = np.zeros(3), 0.0, math.inf, set()
    while t < 60.0:
        st = follower.step(pose, t)
        modes.add(st.mode)
        if st.state != "driving":
            break
        for _ in range(SUBSTEPS):
            pose = model.step(pose, (st.command.speed, st.command.steering), 0.1 / SUBSTEPS)[0]
            worst = min(worst, float(world.point_clearance(pose[None, :2])[0]))
        t += 0.1
    return st, worst, modes


def test_a_corner_too_sharp_for_the_car_is_taken_by_stopping_and_turning():
    st, worst, _ = follow_corner(clearance_on=False)
    assert worst < -0.05  # tracking alone swings into the obstacle
    st, worst, modes = follow_corner(clearance_on=True)
    assert st.state == "reached", st.reason
    assert "align" in modes  # it stopped and turned
    assert worst >= -FollowerConfig().clearance_allowance


def follow_out_of_a_wedge(config: FollowerConfig):
    """The car left between two stands by a circle (seen in the live service: landmarks 4 and 5
    of the default world, their discs grown by 6 cm of uncertainty), facing one of them, sent
    to a goal across the arena."""
    from navigation.world import Disc, PlanningWorld

    stands = np.array([[-1.382, 0.744], [-1.662, -0.223]])
    world = PlanningWorld((-1.78, -1.28, 1.78, 1.28), [Disc(c, 0.54) for c in stands])
    start = np.array([-1.27, 0.2, math.radians(60.0)])
    assert 0.0 < world.point_clearance(start[None, :2])[0] < 0.03
    path = plan(world, start, np.array([0.5, 0.3]), "voronoi")
    follower = PathFollower(LIMITS, config, clearance=world.point_clearance)
    follower.start(path, 0.0)
    model = BicycleModel(LIMITS.wheelbase)
    pose, t, worst = start.copy(), 0.0, math.inf
    while t < 90.0:
        st = follower.step(pose, t)
        if st.state != "driving":
            break
        for _ in range(SUBSTEPS):
            pose = model.step(pose, (st.command.speed, st.command.steering), 0.5 / SUBSTEPS)[0]
            worst = min(worst, float(world.point_clearance(pose[None, :2])[0]))
        t += 0.5
    return st, worst


def test_a_car_wedged_between_two_stands_turns_out_a_little_into_the_margin():
    tight = FollowerConfig(control_period=0.5)
    st, worst = follow_out_of_a_wedge(tight)
    assert st.state == "reached", st.reason
    assert worst >= -tight.tight_allowance - 1e-6  # never deeper than allowed: the body clears
    st, _ = follow_out_of_a_wedge(FollowerConfig(control_period=0.5, tight_allowance=0.0))
    assert st.state == "failed" and st.reason.startswith("blocked"), st.reason
