"""The proof: from 100 seeded start poses around goal poses the simulated car reaches the goal.

The car is the shared bicycle model (``slam.motion.BicycleModel``, wheelbase 0.14 m) with its
limits (steering +-0.6 rad, speed 0.3 m/s, acceleration 0.6 m/s^2), controlled every 0.1 s
(a quarter of the cases every 0.05 s) for at most 60 s of simulated time. The cases include goals
behind the car, goals needing a turn tighter than the car can make, pure rotations and goals
abeam. Every case must end "reached" (checked against the true pose) or "failed" with a reason.
"""

from __future__ import annotations

import collections
import math

import numpy as np
import pytest

from navigation.controller import CarLimits, PolarController
from navigation.follower import FollowerConfig, PathFollower
from navigation.maneuver import within
from slam.geometry import compose, wrap_angle
from slam.motion import BicycleModel

LIMITS = CarLimits(wheelbase=0.14, max_steering=0.6, max_speed=0.3, max_accel=0.6)
R_MIN = LIMITS.min_turning_radius
CONFIG = FollowerConfig(
    position_tolerance=0.05, heading_tolerance=math.radians(10.0), time_limit=55.0
)
SIM_TIME = 60.0


def simulate_goal(
    start,
    goal,
    dt,
    *,
    config=CONFIG,
    limits=LIMITS,
    true_model=None,
    rng=None,
    noise=(0.0, 0.0),
    steer_scale=1.0,
):
    """Drive the follower to ``goal``; returns (final status, true final pose, speeds)."""
    follower = PathFollower(limits, config)
    follower.go_to(goal)
    model = true_model or BicycleModel(limits.wheelbase)
    pose = np.asarray(start, dtype=float).copy()
    speeds = []
    t = 0.0
    status = None
    while t <= SIM_TIME:
        seen = pose
        if rng is not None:
            seen = pose + rng.normal(0.0, [noise[0], noise[0], noise[1]])
        status = follower.step(seen, t)
        if status.state != "driving":
            break
        speeds.append(status.command.speed)
        pose = model.step(pose, (status.command.speed, status.command.steering * steer_scale), dt)[
            0
        ]
        t += dt
    return status, pose, np.array(speeds)


def sign_flips(speeds) -> int:
    s = np.sign(speeds[np.abs(speeds) > 1e-9])
    return int(np.count_nonzero(s[1:] != s[:-1]))


def make_cases(seed: int = 2026):
    """100 (category, start, goal) cases."""
    rng = np.random.default_rng(seed)
    cases = []
    for i in range(100):
        goal = np.array([*rng.uniform(-1.0, 1.0, 2), rng.uniform(-math.pi, math.pi)])
        kind = ("around", "behind", "tight", "rotation", "abeam")[i % 5]
        if kind == "around":  # anywhere 0.3..2 m from the goal, any heading
            r, b = rng.uniform(0.3, 2.0), rng.uniform(-math.pi, math.pi)
            rel = np.array([r * math.cos(b), r * math.sin(b), rng.uniform(-math.pi, math.pi)])
            start = compose(goal, rel)
        elif kind == "behind":  # the goal lies behind the car
            r = rng.uniform(0.3, 1.5)
            heading = rng.uniform(-math.pi, math.pi)
            bearing = math.pi + rng.uniform(-1.0, 1.0)  # of the goal, from the car's heading
            start = np.array(
                [
                    goal[0] - r * math.cos(heading + bearing),
                    goal[1] - r * math.sin(heading + bearing),
                    heading,
                ]
            )
        elif kind == "tight":  # close, off to the side, big heading change: inside the
            # car's full-lock circles, a turn tighter than the car can make
            local = np.array(
                [
                    rng.uniform(-0.25, 0.25),
                    rng.choice([-1.0, 1.0]) * rng.uniform(0.05, 2.0 * R_MIN),
                    rng.choice([-1.0, 1.0]) * rng.uniform(math.radians(45), math.pi),
                ]
            )
            start = compose(goal, local)
        elif kind == "rotation":  # same position, heading off by 30..180 deg: rho = 0
            start = goal.copy()
            start[2] = wrap_angle(
                goal[2] + rng.choice([-1.0, 1.0]) * rng.uniform(math.radians(30), math.pi)
            )
        else:  # abeam: same heading, goal straight to the side
            side = rng.choice([-1.0, 1.0]) * rng.uniform(0.1, 1.0)
            start = compose(goal, [0.0, side, 0.0])
        cases.append((kind, np.asarray(start, dtype=float), goal))
    return cases


def plain_polar_reaches(start, goal, dt=0.1) -> bool:
    """The polar law alone (reverse case and hysteresis, steering clamped), no manoeuvre."""
    ctrl = PolarController(limits=LIMITS)
    model = BicycleModel(LIMITS.wheelbase)
    pose = np.asarray(start, dtype=float).copy()
    for _ in range(int(SIM_TIME / dt)):
        if within(pose, goal, CONFIG.position_tolerance, CONFIG.heading_tolerance):
            return True
        cmd = ctrl.step(pose, goal, dt).command
        pose = model.step(pose, (cmd.speed, cmd.steering), dt)[0]
    return False


def test_the_hard_cases_defeat_the_plain_law():
    # "tight", "rotation" and "abeam" goals need a turn tighter than the car can make: the
    # polar law alone (with the car's steering limit) misses most of them; the easy kinds
    # it mostly reaches
    hard = {"tight": [0, 0], "rotation": [0, 0], "abeam": [0, 0], "around": [0, 0]}
    for kind, start, goal in make_cases():
        if kind in hard:
            hard[kind][0] += plain_polar_reaches(start, goal)
            hard[kind][1] += 1
    print(f"\nplain polar law alone, reached/cases: {hard}")
    for kind in ("tight", "rotation", "abeam"):
        reached, n = hard[kind]
        assert reached <= 0.5 * n, (kind, reached, n)
    assert hard["around"][0] >= 0.7 * hard["around"][1]


def test_hundred_starts_reach_the_goal_and_every_failure_has_a_reason():
    outcomes: collections.Counter[str] = collections.Counter()
    reasons: collections.Counter[str] = collections.Counter()
    flips = collections.defaultdict(list)
    for i, (kind, start, goal) in enumerate(make_cases()):
        dt = 0.05 if i % 4 == 3 else 0.1
        status, pose, speeds = simulate_goal(start, goal, dt)
        assert status is not None
        # no silent timeout: the follower itself ended the goal
        assert status.state in ("reached", "failed"), f"case {i} ({kind}) still driving"
        assert status.command.speed == 0.0
        flips[kind].append(sign_flips(speeds))
        if status.state == "reached":
            # checked on the TRUE pose, not on what the follower believed
            assert math.hypot(*(pose[:2] - goal[:2])) <= CONFIG.position_tolerance + 1e-9
            assert abs(wrap_angle(pose[2] - goal[2])) <= CONFIG.heading_tolerance + 1e-9
            outcomes[kind] += 1
        else:
            assert status.reason, f"case {i} ({kind}) failed without a reason"
            reasons[status.reason.split(":")[0]] += 1
    reached = sum(outcomes.values())
    print(
        f"\n100-start test: reached {reached}/100 by kind {dict(outcomes)}; "
        f"failures {dict(reasons)}; max sign flips by kind "
        f"{ {k: max(v) for k, v in flips.items()} }"
    )
    assert reached >= 95


def test_hundred_starts_at_the_servers_half_second_period():
    # the server's loop runs every 0.5 s: each command is held for half a second
    config = FollowerConfig(control_period=0.5, time_limit=55.0)
    reached = 0
    for kind, start, goal in make_cases(seed=7):
        status, pose, _ = simulate_goal(start, goal, 0.5, config=config)
        assert status.state in ("reached", "failed"), f"{kind}: still driving"
        if status.state == "reached":
            assert math.hypot(*(pose[:2] - goal[:2])) <= config.position_tolerance + 1e-9
            assert abs(wrap_angle(pose[2] - goal[2])) <= config.heading_tolerance + 1e-9
            reached += 1
        else:
            assert status.reason
    print(f"\n100 starts at a 0.5 s period: reached {reached}/100")
    assert reached >= 95


def test_goals_abeam_do_not_dither():
    # the PythonRobotics trap: with speed limits a goal mostly sideways makes v flip sign
    # every step. Here v changes sign only for the manoeuvre's few arcs.
    rng = np.random.default_rng(7)
    for _ in range(12):
        side = rng.choice([-1.0, 1.0]) * rng.uniform(0.1, 1.2)
        along = rng.uniform(-0.1, 0.1)
        goal = np.array([0.0, 0.0, 0.0])
        start = compose(goal, [along, side, rng.uniform(-0.2, 0.2)])
        status, pose, speeds = simulate_goal(start, goal, 0.1)
        assert status.state == "reached", status.reason
        assert sign_flips(speeds) <= 6, sign_flips(speeds)
        assert len(speeds) < 450


@pytest.mark.parametrize("turn_deg", [30.0, 90.0, 180.0, -135.0])
def test_pure_rotation_goal_is_reached_by_manoeuvring(turn_deg):
    # the other trap: with rho = 0 the plain law does nothing
    goal = np.array([0.5, -0.2, 0.3])
    start = goal.copy()
    start[2] = wrap_angle(goal[2] - math.radians(turn_deg))
    status, pose, speeds = simulate_goal(start, goal, 0.1)
    assert status.state == "reached", status.reason
    assert np.max(np.abs(speeds)) > 0.05  # it moved
    assert abs(wrap_angle(pose[2] - goal[2])) <= CONFIG.heading_tolerance


def test_position_alone_is_not_reached():
    # the third trap: stopping on position and ignoring heading. Start 1 cm from the goal
    # but 90 deg off: the follower must not report "reached" until the heading is right.
    goal = np.array([0.0, 0.0, 0.0])
    follower = PathFollower(LIMITS, CONFIG)
    follower.go_to(goal)
    status = follower.step([0.01, 0.0, math.pi / 2], 0.0)
    assert status.state == "driving"


def test_robust_to_model_mismatch_and_pose_noise():
    # true wheelbase 10 % longer, steering servo reaching only 90 % of the command, 1 cm / 0.6
    # deg of pose noise, a 0.2 s control period: still reaches nearly every goal
    rng = np.random.default_rng(11)
    cases = make_cases(seed=99)[:40]
    reached = 0
    for _kind, start, goal in cases:
        status, pose, _ = simulate_goal(
            start,
            goal,
            0.2,
            true_model=BicycleModel(0.154),
            rng=rng,
            noise=(0.01, 0.01),
            steer_scale=0.9,
        )
        assert status.state in ("reached", "failed")
        assert status.state == "reached" or status.reason
        reached += status.state == "reached"
    print(f"\nmismatch and noise, 40 starts at 0.2 s: reached {reached}/40")
    assert reached >= 36
