"""``picar-slam eval mrclam DATASET_DIR``: EKF-SLAM on the UTIAS MRCLAM data set, scored.

Registered by `slam.cli` through `add_eval_command`. Prints a table per robot plus the mean, or
with ``--json`` exactly one JSON object ``{"robots": [{"robot": 1, "landmark_rmse_m": ..,
"landmark_rmse_aligned_m": .., "ate_m": .., "nees_mean": .., "readings_used": ..,
"readings_gated": .., "readings_skipped": .., "seconds": ..}, ...], "mean": {the same keys}}``
(a figure that does not exist, e.g. the map error of dead reckoning, is ``null``). With
``--refine`` every robot object and the mean also hold ``"refined": {the same keys}``: the
batch smoother's figures over the same run (`slam.evaluate_refine`; ``seconds`` is the
smoother's own time). With ``--calibrate`` the filter also estimates each robot's odometry
scales, and each robot object holds ``"odometry": {"speed_scale": {"value": .., "sigma": ..},
"yaw_rate_scale": {...}}``, their final estimate.

``--plot FILE`` (.svg or .png) draws each robot's run (`slam.trajectory_plot`): the estimated
and true trajectories, the map with 95 % ellipses and the surveyed landmarks, and the errors
over time; with several robots each gets its own file, ``FILE`` with ``_robotN`` before the
suffix. A progress bar per robot goes to stderr when it is a terminal (``--quiet``: none).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

from slam.evaluate import RESULT_KEYS, MrclamSetting, RobotResult, mean_result
from slam.progress import is_quiet, progress_bars

if TYPE_CHECKING:
    from slam.mrclam import MrclamDataset

ROBOT_CHOICES = (1, 2, 3, 4, 5)


def add_eval_command(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``eval`` (with its data set subcommand ``mrclam``) on the ``picar-slam`` parser."""
    p = sub.add_parser(
        "eval",
        help="run EKF-SLAM on a recorded data set and score it against ground truth",
        description="Run EKF-SLAM on a recorded data set and score it against ground truth.",
    )
    datasets = p.add_subparsers(dest="dataset", metavar="DATASET")
    datasets.required = True
    m = datasets.add_parser(
        "mrclam",
        help="UTIAS MRCLAM (five robots, barcoded landmarks, Vicon ground truth)",
        description=(
            "Run EKF-SLAM with the unicycle model on each robot's odometry and landmark readings "
            "(readings of other robots and unknown barcodes are skipped and counted), from the "
            "first ground-truth pose, and print per robot: landmark RMSE (raw and after a 2D "
            "rigid alignment), position ATE RMSE, mean pose NEES (3 dof), readings used / gated "
            "/ skipped and run time, then the mean over the robots."
        ),
    )
    m.add_argument("dataset_dir", metavar="DATASET_DIR", help="e.g. .../MRCLAM_Dataset6")
    m.add_argument(
        "--robots",
        type=int,
        nargs="+",
        choices=ROBOT_CHOICES,
        metavar="N",
        help="robots to run (1..5; default all)",
    )
    m.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    m.add_argument(
        "--tum-dir",
        metavar="DIR",
        help="write robotN_estimate.tum and robotN_groundtruth.tum (for evo) into DIR",
    )
    m.add_argument(
        "--window",
        type=float,
        nargs=2,
        metavar=("START", "END"),
        help="run only this part of each recording, seconds after its first odometry sample",
    )
    m.add_argument(
        "--plain",
        action="store_true",
        help="the textbook setting instead of the tuned one (for comparison)",
    )
    m.add_argument(
        "--dead-reckoning",
        action="store_true",
        help="odometry only, no landmark corrections (for comparison)",
    )
    m.add_argument(
        "--refine",
        action="store_true",
        help="also smooth each run offline (batch least squares) and score it under 'refined'",
    )
    m.add_argument(
        "--calibrate",
        action="store_true",
        help="also estimate each robot's speed and yaw-rate scale in the filter and report them"
        " under 'odometry' (see MrclamSetting.calibrate_odometry)",
    )
    m.add_argument(
        "--per-sample",
        action="store_true",
        help="predict once per odometry sample instead of once per reading time (slower)",
    )
    m.add_argument(
        "--plot",
        metavar="FILE",
        type=Path,
        help="draw each robot's run into FILE (.svg or .png; FILE_robotN.svg for several)",
    )
    m.set_defaults(func=_eval_mrclam)


def _eval_mrclam(args: argparse.Namespace) -> int:
    from slam.evaluate import evaluate_dataset, write_tum_pair
    from slam.mrclam import MrclamError, load_dataset

    robots = sorted(set(args.robots)) if args.robots else list(ROBOT_CHOICES)
    if args.window is not None and not args.window[1] > args.window[0] >= 0.0:
        sys.stderr.write("picar-slam eval mrclam: --window needs 0 <= START < END seconds\n")
        return 2
    plot = getattr(args, "plot", None)
    if plot is not None:
        from slam.plot import check_plot_path

        try:
            check_plot_path(plot)
        except ValueError as exc:
            sys.stderr.write(f"picar-slam eval mrclam: --plot: {exc}\n")
            return 2
    setting = MrclamSetting.plain() if args.plain else MrclamSetting()
    if args.per_sample:
        setting = setting.replace(merge_predictions=False)
    if args.calibrate:
        setting = setting.replace(calibrate_odometry=True)
    try:
        dataset = load_dataset(args.dataset_dir, robots)
        with progress_bars(is_quiet(args)) as bars:
            tasks = {r: bars.add_task(f"robot {r}", total=None) for r in robots}
            results = evaluate_dataset(
                dataset,
                robots,
                setting,
                window=tuple(args.window) if args.window else None,
                slam=not args.dead_reckoning,
                refine=args.refine,
                on_step=lambda r, done, total: bars.update(tasks[r], completed=done, total=total),
            )
    except MrclamError as exc:
        sys.stderr.write(f"picar-slam eval mrclam: {exc}\n")
        return 2
    if args.tum_dir:
        for res in results:
            write_tum_pair(args.tum_dir, res, dataset.robots[res.robot].groundtruth)
    if plot is not None:
        try:
            written = write_plots(plot, results, dataset)
        except (OSError, ValueError) as exc:
            sys.stderr.write(f"picar-slam eval mrclam: cannot write the plot: {exc}\n")
            return 1
        for path in written:
            sys.stderr.write(f"plot written: {path}\n")
    if args.json:
        write_json(sys.stdout, results)
    else:
        write_table(sys.stdout, results, args)
    return 0


def plot_path(path: Path, robot: int, several: bool) -> Path:
    """Where robot ``robot``'s figure goes: ``path`` itself, or with ``_robotN`` for several."""
    return path.with_name(f"{path.stem}_robot{robot}{path.suffix}") if several else path


def write_plots(path: Path, results: list[RobotResult], dataset: MrclamDataset) -> list[Path]:
    """Draw each robot's run (see the module docstring); the files written."""
    from slam.plot import save
    from slam.trajectory_plot import RunPlot, run_figure

    written = []
    for res in results:
        truth = dataset.robots[res.robot].groundtruth
        inside = truth.covers(res.trajectory_t)
        times = res.trajectory_t[inside]
        run = RunPlot(
            title=f"MRCLAM robot {res.robot}",
            times=times,
            estimate=res.trajectory[inside],
            truth=truth.interpolate(times),
            landmarks={k: (xy, res.landmark_covs[k]) for k, xy in res.landmarks.items()},
            reference=dataset.landmarks,
            reference_label="surveyed landmarks",
        )
        written.append(save(run_figure(run), plot_path(path, res.robot, len(results) > 1)))
    return written


def _finite_or_none(value: float | int) -> float | int | None:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def results_json(results: list[RobotResult]) -> dict[str, object]:
    """The ``--json`` object of `results`."""
    robots: list[dict[str, object]] = []
    for r in results:
        row: dict[str, object] = {k: _finite_or_none(v) for k, v in r.as_dict().items()}
        if r.odometry is not None:
            row["odometry"] = r.odometry
        if r.refined is not None:
            row["refined"] = {k: _finite_or_none(v) for k, v in r.refined.as_dict().items()}
        robots.append(row)
    mean: dict[str, object] = {k: _finite_or_none(v) for k, v in mean_result(results).items()}
    refined = [r.refined for r in results if r.refined is not None]
    if refined and len(refined) == len(results):
        mean["refined"] = {k: _finite_or_none(v) for k, v in mean_result(refined).items()}
    return {"robots": robots, "mean": mean}


def write_json(stream: TextIO, results: list[RobotResult]) -> None:
    """Write the ``--json`` object as one line."""
    stream.write(json.dumps(results_json(results)) + "\n")


def write_table(stream: TextIO, results: list[RobotResult], args: argparse.Namespace) -> None:
    """Write the per-robot table and the mean."""
    what = "dead reckoning" if args.dead_reckoning else "EKF-SLAM, unicycle model"
    setting = "textbook setting" if args.plain else "MrclamSetting defaults"
    window = f", window {args.window[0]:g}..{args.window[1]:g} s" if args.window else ""
    stream.write(f"MRCLAM {args.dataset_dir}: {what}, {setting}{window}\n")
    head = (
        f"{'robot':>5} {'lm RMSE m':>9} {'aligned m':>9} {'ATE m':>7} {'NEES':>7} "
        f"{'used':>6} {'gated':>6} {'skipped':>7} {'s':>6}\n"
    )
    stream.write(head)

    def row(label: str, d: dict[str, float | int]) -> str:
        return (
            f"{label:>5} {d['landmark_rmse_m']:9.3f} {d['landmark_rmse_aligned_m']:9.3f} "
            f"{d['ate_m']:7.3f} {d['nees_mean']:7.2f} {d['readings_used']:6.0f} "
            f"{d['readings_gated']:6.0f} {d['readings_skipped']:7.0f} {d['seconds']:6.2f}\n"
        )

    for r in results:
        stream.write(row(str(r.robot), r.as_dict()))
    stream.write(row("mean", mean_result(results)))
    for r in results:
        if r.odometry is not None:
            scales = ", ".join(
                f"{k} {v['value']:.3f} +- {v['sigma']:.3f}" for k, v in r.odometry.items()
            )
            stream.write(f"robot {r.robot} odometry calibration: {scales}\n")
    refined = [r.refined for r in results if r.refined is not None]
    if refined:
        stream.write("refined (batch least-squares smoother over the same run):\n")
        for r in refined:
            stream.write(row(str(r.robot), r.as_dict()))
        stream.write(row("mean", mean_result(refined)))
    stream.write(
        "lm RMSE: final map vs surveyed landmarks (aligned: after the best 2D rigid fit); ATE: "
        "position RMSE vs ground truth; NEES: 3-dof pose, mean over reading times (3 is "
        "consistent); gated: rejected by the Mahalanobis gate; skipped: other robots and "
        "unknown barcodes.\n"
    )


__all__ = ["RESULT_KEYS", "add_eval_command", "results_json", "write_json", "write_table"]
