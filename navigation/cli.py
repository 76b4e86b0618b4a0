"""The navigation package's subcommand of ``picar-slam``: ``drive-sim``.

``picar-slam drive-sim --goal 1 0.5 90`` drives the simulated car (the shared bicycle model) to
one goal pose with the path follower and prints each change of mode and the result;
``picar-slam drive-sim --random 100`` runs seeded random start/goal pairs (goals anywhere
around, behind the car, needing a turn tighter than the car can make, pure rotations, goals
abeam) and prints the success rate per kind and the failure reasons.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
from typing import TYPE_CHECKING, TypedDict

if TYPE_CHECKING:
    import numpy as np
    from numpy.typing import NDArray

    from navigation.controller import CarLimits
    from navigation.follower import FollowerConfig


class DriveResult(TypedDict):
    """One simulated drive to a goal (the ``--json`` object of ``drive-sim --goal``)."""

    state: str
    reason: str | None
    time_s: float
    position_error_m: float
    heading_error_deg: float


def add_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "drive-sim",
        help="drive the simulated car to a goal pose (or many random ones) with the controller",
        description=(
            "Simulate the car (bicycle model: wheelbase, steering and speed limits) driven by "
            "the polar move-to-pose law, its manoeuvres and the path follower."
        ),
    )
    p.add_argument("--goal", nargs=3, type=float, metavar=("X", "Y", "DEG"), help="goal pose")
    p.add_argument(
        "--start",
        nargs=3,
        type=float,
        default=(0.0, 0.0, 0.0),
        metavar=("X", "Y", "DEG"),
        help="start pose (default 0 0 0)",
    )
    p.add_argument("--random", type=int, metavar="N", help="run N seeded random cases instead")
    p.add_argument("--seed", type=int, default=2026, help="seed for --random (default 2026)")
    p.add_argument("--period", type=float, default=0.1, help="control period in s (default 0.1)")
    p.add_argument("--wheelbase", type=float, default=0.14, help="m (default 0.14)")
    p.add_argument("--max-steering", type=float, default=0.6, help="rad (default 0.6)")
    p.add_argument("--max-speed", type=float, default=0.3, help="m/s (default 0.3)")
    p.add_argument("--time-limit", type=float, default=60.0, help="s per goal (default 60)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_drive_sim)


def _drive_sim(args: argparse.Namespace) -> int:
    import numpy as np

    from navigation.controller import CarLimits
    from navigation.follower import FollowerConfig

    if args.goal is None and args.random is None:
        print("drive-sim: give --goal X Y DEG or --random N")
        return 2
    if not 0.0 < args.period <= 1.0:
        print(f"drive-sim: --period must be in (0, 1] s; got {args.period}")
        return 2
    try:
        limits = CarLimits(
            wheelbase=args.wheelbase, max_steering=args.max_steering, max_speed=args.max_speed
        )
    except ValueError as exc:
        print(f"drive-sim: {exc}")
        return 2
    config = FollowerConfig(control_period=args.period, time_limit=args.time_limit - 1.0)
    if args.random is None:
        start = np.array([args.start[0], args.start[1], math.radians(args.start[2])])
        goal = np.array([args.goal[0], args.goal[1], math.radians(args.goal[2])])
        result = _run(
            start, goal, limits, config, args.period, args.time_limit, verbose=not args.json
        )
        if args.json:
            print(json.dumps(result))
        else:
            print(
                f"{result['state']} after {result['time_s']:.1f} s: "
                f"{result['position_error_m']:.3f} m and {result['heading_error_deg']:.1f} deg "
                f"off" + (f" ({result['reason']})" if result["reason"] else "")
            )
        return 0 if result["state"] == "reached" else 1

    from slam.progress import is_quiet, progress_bars

    rng = np.random.default_rng(args.seed)
    by_kind: dict[str, list[int]] = collections.defaultdict(lambda: [0, 0])
    reasons: collections.Counter[str] = collections.Counter()
    times = []
    with progress_bars(is_quiet(args)) as bars:
        for i in bars.track(range(args.random), description="random cases"):
            kind, start, goal = _random_case(rng, i, limits)
            r = _run(start, goal, limits, config, args.period, args.time_limit, verbose=False)
            by_kind[kind][1] += 1
            if r["state"] == "reached":
                by_kind[kind][0] += 1
                times.append(r["time_s"])
            else:
                reasons[(r["reason"] or "silent timeout").split(":")[0]] += 1
    reached = sum(v[0] for v in by_kind.values())
    summary = {
        "cases": args.random,
        "reached": reached,
        "rate": reached / max(args.random, 1),
        "by_kind": {k: {"reached": v[0], "cases": v[1]} for k, v in by_kind.items()},
        "failures": dict(reasons),
        "median_time_s": float(np.median(times)) if times else None,
        "period_s": args.period,
    }
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{'kind':10s} {'reached':>8s} {'cases':>6s}")
        for k, v in summary["by_kind"].items():
            print(f"{k:10s} {v['reached']:8d} {v['cases']:6d}")
        print(
            f"total: {reached}/{args.random} reached ({100 * summary['rate']:.0f} %), "
            f"median time {summary['median_time_s']:.1f} s, failures {dict(reasons) or 'none'}"
        )
    return 0


def _run(
    start: NDArray[np.float64],
    goal: NDArray[np.float64],
    limits: CarLimits,
    config: FollowerConfig,
    dt: float,
    time_limit: float,
    *,
    verbose: bool,
) -> DriveResult:
    import numpy as np

    from navigation.follower import PathFollower
    from slam.geometry import wrap_angle
    from slam.motion import BicycleModel

    follower = PathFollower(limits, config)
    follower.go_to(goal)
    model = BicycleModel(limits.wheelbase)
    pose = np.asarray(start, dtype=float).copy()
    t, mode, status = 0.0, None, None
    while t <= time_limit:
        status = follower.step(pose, t)
        if verbose and status.mode != mode:
            print(
                f"t={t:5.1f} s  {status.mode:9s} at ({pose[0]:+.2f}, {pose[1]:+.2f}, "
                f"{math.degrees(pose[2]):+6.1f} deg)"
            )
            mode = status.mode
        if status.state != "driving":
            break
        pose = model.move(pose, (status.command.speed, status.command.steering), dt)
        t += dt
    assert status is not None
    return {
        "state": status.state,
        "reason": status.reason,
        "time_s": t,
        "position_error_m": float(math.hypot(pose[0] - goal[0], pose[1] - goal[1])),
        "heading_error_deg": abs(math.degrees(float(wrap_angle(pose[2] - goal[2])))),
    }


def _random_case(
    rng: np.random.Generator, i: int, limits: CarLimits
) -> tuple[str, NDArray[np.float64], NDArray[np.float64]]:
    import numpy as np

    from slam.geometry import compose, wrap_angle

    goal = np.array([*rng.uniform(-1.0, 1.0, 2), rng.uniform(-math.pi, math.pi)])
    kind = ("around", "behind", "tight", "rotation", "abeam")[i % 5]
    r_min = limits.min_turning_radius
    if kind == "around":
        r, b = rng.uniform(0.3, 2.0), rng.uniform(-math.pi, math.pi)
        rel = [r * math.cos(b), r * math.sin(b), rng.uniform(-math.pi, math.pi)]
    elif kind == "behind":
        r, b = rng.uniform(0.3, 1.5), math.pi + rng.uniform(-1.0, 1.0)
        # the car at rel sees the goal at bearing b: put the goal behind it
        h = rng.uniform(-math.pi, math.pi)
        start = np.array([goal[0] - r * math.cos(h + b), goal[1] - r * math.sin(h + b), h])
        return kind, start, goal
    elif kind == "tight":
        rel = [
            rng.uniform(-0.25, 0.25),
            rng.choice([-1.0, 1.0]) * rng.uniform(0.05, 2 * r_min),
            rng.choice([-1.0, 1.0]) * rng.uniform(math.radians(45), math.pi),
        ]
    elif kind == "rotation":
        start = goal.copy()
        start[2] = wrap_angle(goal[2] + rng.choice([-1.0, 1.0]) * rng.uniform(0.5, math.pi))
        return kind, start, goal
    else:
        rel = [0.0, rng.choice([-1.0, 1.0]) * rng.uniform(0.1, 1.0), 0.0]
    return kind, compose(goal, rel), goal
