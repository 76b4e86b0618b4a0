"""The slam package's subcommands of ``picar-slam``: ``demo`` (and ``eval``, see below)."""

from __future__ import annotations

import argparse
import time


def add_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register the slam subcommands on the ``picar-slam`` parser."""
    _add_demo(sub)
    # `picar-slam eval mrclam ...` (helper "mrclam")
    from slam.evaluate_cli import add_eval_command

    add_eval_command(sub)


def _add_demo(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "demo",
        help="simulated EKF-SLAM: a car drives a circle among landmarks",
        description=(
            "Simulate a car (bicycle model) driving laps of a circle among landmarks with a "
            "range-bearing sensor, run EKF-SLAM on it, and print per lap how the landmark "
            "errors and the 95 % covariance ellipses shrink."
        ),
    )
    p.add_argument("--laps", type=int, default=5, help="number of laps (default 5)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument(
        "--standstill",
        type=int,
        default=20,
        help="readings taken while parked at the start (default 20)",
    )
    p.add_argument("--save-map", metavar="PATH", help="write the final map to a JSON file")
    p.set_defaults(func=_demo)


def _demo(args: argparse.Namespace) -> int:
    if args.laps < 1 or args.standstill < 0:
        print("picar-slam demo: --laps must be at least 1 and --standstill at least 0")
        return 2
    from slam.demo import run_demo  # imported here: keeps `picar-slam --help` fast

    t0 = time.perf_counter()
    reports, ekf = run_demo(laps=args.laps, seed=args.seed, standstill_steps=args.standstill)
    seconds = time.perf_counter() - t0
    print(f"EKF-SLAM demo: circle among landmarks, {args.laps} laps, seed {args.seed}")
    print(
        f"{'lap':>3} {'landmarks':>9} {'RMSE m':>8} {'aligned m':>9} {'95% semi-major m':>16} "
        f"{'95% area m2':>11} {'pose err m':>10} {'readings':>8} {'gated':>5}"
    )
    for r in reports:
        print(
            f"{r.lap:3d} {r.landmarks:9d} {r.landmark_rmse_m:8.4f} {r.landmark_rmse_aligned_m:9.4f}"
            f" {r.mean_semi_major_m:16.4f} {r.mean_ellipse_area_m2:11.5f} {r.pose_error_m:10.4f}"
            f" {r.readings:8d} {r.gated:5d}"
        )
    first, last = reports[0], reports[-1]
    print(
        f"ellipse semi-major {first.mean_semi_major_m:.3f} m -> {last.mean_semi_major_m:.3f} m, "
        f"landmark RMSE {first.landmark_rmse_m:.3f} m -> {last.landmark_rmse_m:.3f} m "
        f"({seconds:.2f} s)"
    )
    print(
        "RMSE: estimated vs true landmarks; aligned: after the best rigid 2D fit (the map's "
        "shape). Absolute errors level off at the uncertainty of the start, which anchors the map."
    )
    if args.save_map:
        from slam.mapio import save_map

        save_map(args.save_map, ekf, metadata={"source": "picar-slam demo", "seed": args.seed})
        print(f"map written to {args.save_map}")
    return 0
