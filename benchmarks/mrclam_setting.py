"""Check the MRCLAM setting: per robot, on each half of the recordings, and one idea at a time.

Runs EKF-SLAM on MRCLAM Dataset 6 (all five robots) with the default `MrclamSetting`, on the
first and the second half of each recording (0..450 s and 450..900 s after its first odometry
sample, each started from the ground truth there), refined by the batch smoother
(`slam.evaluate_refine`), with the textbook setting, dead reckoning,
and the default setting with ONE of its ideas undone at a time (so each idea's effect is
measured in the same run). Prints the mean over the robots of landmark RMSE raw / aligned, ATE,
mean NEES, readings used / gated and seconds; ``--per-robot`` adds each robot's row. With
``--json``: ``{"rows": [{"name", "landmark_rmse_m", "landmark_rmse_aligned_m", "ate_m",
"nees_mean", "readings_used", "readings_gated", "readings_skipped", "seconds", "robots":
[{"robot", ...}, ...]}, ...]}``.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/mrclam_setting.py [DATASET_DIR] [--json]
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from slam.ekf import Linearization  # noqa: E402
from slam.evaluate import MrclamSetting, evaluate_dataset, mean_result  # noqa: E402
from slam.mrclam import load_dataset  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DIR = ROOT.parent / "shared" / "data" / "mrclam" / "MRCLAM_Dataset6"


Run = tuple[str, MrclamSetting, tuple[float, float] | None, bool, bool]
"""name, setting, window, slam (else dead reckoning), refined (the batch smoother's figures)"""


def _runs() -> list[Run]:
    d = MrclamSetting()
    plain = MrclamSetting.plain()
    const_noise: dict[str, object] = {
        "speed_noise_per_speed": 0.0,
        "speed_noise_floor": plain.speed_noise_floor,
        "yaw_noise_per_yaw_rate": 0.0,
        "yaw_noise_per_speed": 0.0,
        "yaw_noise_floor": plain.yaw_noise_floor,
        "yaw_noise_per_command_change_s": 0.0,
    }
    variants: list[tuple[str, dict[str, object]]] = [
        ("undo: no lag (delay 0, tau 0)", {"odometry_delay_s": 0, "control_time_constant_s": 0}),
        ("alt: pure delay 0.25 s", {"odometry_delay_s": 0.25, "control_time_constant_s": 0}),
        ("alt: yaw-rate scale 0.8", {"yaw_rate_scale": 0.8}),
        ("alt: yaw-rate scale 0.95", {"yaw_rate_scale": 0.95}),
        ("undo: no speed loss turning", {"speed_scale": 1.0, "speed_loss_per_yaw_rate": 0.0}),
        ("undo: constant process noise", const_noise),
        ("undo: no command-change noise", {"yaw_noise_per_command_change_s": 0.0}),
        (
            "alt: yaw dead zone 0.01, change 0.06 s",
            {"yaw_rate_dead_zone": 0.01, "yaw_noise_per_command_change_s": 0.06},
        ),
        ("alt: camera delay 0.05 s", {"camera_delay_s": 0.05}),
        ("undo: range noise 0.15 m", {"range_noise_floor_m": 0.15, "range_noise_per_m": 0}),
        ("undo: no repeat inflation", {"correction_inflation": 1.0}),
        ("alt: repeat inflation 3.5", {"correction_inflation": 3.5}),
        ("alt: repeat inflation 7", {"correction_inflation": 7.0}),
        ("undo: no gate", {"gate_chi2": None}),
        ("alt: gate 99 % (9.21)", {"gate_chi2": 9.21}),
        ("alt: ignore readings beyond 5 m", {"max_range_m": 5.0}),
        ("alt: ignore readings under 1.5 m", {"min_range_m": 1.5}),
        ("alt: one prediction per odometry sample", {"merge_predictions": False}),
        ("undo: textbook linearization (STANDARD)", {"linearization": Linearization.STANDARD}),
        (
            "alt: observability-constrained EKF",
            {"linearization": Linearization.OBSERVABILITY_CONSTRAINED},
        ),
    ]
    runs: list[Run] = [
        ("default setting", d, None, True, False),
        ("  refined: batch smoother over the run", d, None, True, True),
        ("  first half 0..450 s", d, (0.0, 450.0), True, False),
        ("  second half 450..900 s", d, (450.0, 900.0), True, False),
        ("textbook (MrclamSetting.plain)", plain, None, True, False),
        ("dead reckoning, textbook odometry", plain, None, False, False),
        ("dead reckoning, default odometry", d, None, False, False),
    ]
    runs += [(name, d.replace(**changes), None, True, False) for name, changes in variants]
    return runs


def clean(v: float) -> float | None:
    """A figure for JSON: NaN and infinity (no figure) as null."""
    return None if isinstance(v, float) and not math.isfinite(v) else v


def _fmt(x: float) -> str:
    return "     -" if not math.isfinite(x) else f"{x:6.3f}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset_dir", nargs="?", default=str(DEFAULT_DIR))
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--per-robot", action="store_true", help="print each robot's row too")
    args = parser.parse_args()
    dataset = load_dataset(args.dataset_dir)
    rows: list[dict[str, object]] = []
    if not args.json:
        print(f"MRCLAM {args.dataset_dir}, mean over robots {sorted(dataset.robots)}")
        print(
            f"{'run':42s} {'lm m':>6} {'align':>6} {'ATE m':>6} {'NEES':>7} {'used':>6} "
            f"{'gated':>5} {'s':>5}"
        )
    for name, setting, window, slam, refined in _runs():
        results = evaluate_dataset(
            dataset, setting=setting, window=window, slam=slam, refine=refined
        )
        if refined:
            results = [r.refined for r in results if r.refined is not None]
        mean = mean_result(results)
        rows.append(
            {
                "name": name,
                **{k: clean(v) for k, v in mean.items()},
                "robots": [{k: clean(v) for k, v in r.as_dict().items()} for r in results],
            }
        )
        if args.json:
            continue
        nees = "      -" if not math.isfinite(mean["nees_mean"]) else f"{mean['nees_mean']:7.2f}"
        print(
            f"{name:42s} {_fmt(mean['landmark_rmse_m'])} {_fmt(mean['landmark_rmse_aligned_m'])}"
            f" {_fmt(mean['ate_m'])} {nees} {mean['readings_used']:6.0f}"
            f" {mean['readings_gated']:5.0f} {mean['seconds']:5.2f}",
            flush=True,
        )
        if args.per_robot:
            for r in results:
                print(
                    f"{'    robot ' + str(r.robot):42s} {_fmt(r.landmark_rmse_m)}"
                    f" {_fmt(r.landmark_rmse_aligned_m)} {_fmt(r.ate_m)} {r.nees_mean:7.2f}"
                    f" {r.readings_used:6d} {r.readings_gated:5d} {r.seconds:5.2f}"
                )
    if args.json:
        print(json.dumps({"rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
