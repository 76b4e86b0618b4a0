"""Time EKF-SLAM predict + correct per step as the map grows, beside a dense textbook filter.

For N = 10, 50, 100, 200, 500, 1000 landmarks and N/5 readings a step (one thread), it prints
the median ms per step of ``EkfSlam`` (``--linearization``, default the filter's default;
``--mode batched``: all readings of a step in one stacked
update, ``correct_many``; ``--mode sequential``: one ``correct`` per reading) and, up to N = 200,
of the dense textbook filter (``slam.dense``: full-size Jacobians, full matrix products) doing
the same update on the same inputs, with the ratio and the largest difference between the two
estimates. A timed step ends with a read of the pose covariance (as the server reads the map
each step), so corrections still pending in ``EkfSlam`` are applied inside the timed step. It
fits the growth exponent of ms per step against N (log-log least squares over N >= 100, where
the O(.) terms dominate Python overhead). With ``--json`` it prints one object:
``{"rows": [{"n", "observations", "ms_per_step", "dense_ms_per_step"}, ...], "exponent"}``.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/ekf_scaling.py [--json] [--mode ...]
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from slam.dense import DenseEkfSlam  # noqa: E402
from slam.ekf import DEFAULT_LINEARIZATION, EkfSlam, Linearization  # noqa: E402
from slam.geometry import wrap_angle  # noqa: E402
from slam.motion import BicycleModel  # noqa: E402
from slam.observe import observe_many  # noqa: E402

SIZES = (10, 50, 100, 200, 500, 1000)
DENSE_MAX_N = 200
R = np.diag([0.05**2, math.radians(2.0) ** 2])
U = np.diag([0.02**2, math.radians(2.0) ** 2])
MODEL = BicycleModel(0.14)
DT = 0.5


def make_inputs(n: int, steps: int, seed: int) -> tuple[np.ndarray, list[tuple], list[tuple]]:
    """Landmarks, their first readings, and per step (u, ids, readings) from a true run."""
    rng = np.random.default_rng(seed)
    side = max(4.0, math.sqrt(n) * 1.0)
    lms = rng.uniform(-side / 2, side / 2, (n, 2))
    pose = np.array([0.0, 0.0, 0.0])
    z0, _, _ = observe_many(pose, lms, (0.0, 0.0))
    first = [(i, z0[i] + rng.normal(0, [0.05, 0.035])) for i in range(n)]
    k = max(1, n // 5)
    plan = []
    for _ in range(steps):
        u = np.array([0.3, 0.2])
        u_true = u + rng.normal(0, [0.02, 0.035])
        pose, _, _ = MODEL.step(pose, u_true, DT)
        ids = rng.choice(n, k, replace=False)
        z, _, _ = observe_many(pose, lms[ids], (0.0, 0.0))
        z = z + rng.normal(0, 1, (k, 2)) * [0.05, math.radians(2.0)]
        z[:, 1] = wrap_angle(z[:, 1])
        plan.append((u, ids, z))
    return lms, first, plan


def _sparse_filter(first: list[tuple], linearization: Linearization) -> EkfSlam:
    ekf = EkfSlam((0, 0, 0), np.eye(3) * 1e-4, gate_chi2=None, linearization=linearization)
    for i, z in first:
        ekf.add_landmark(int(i), z, R)
    return ekf


def _dense_filter(first: list[tuple]) -> DenseEkfSlam:
    ekf = DenseEkfSlam((0, 0, 0), np.eye(3) * 1e-4)
    for i, z in first:
        ekf.add_landmark(int(i), z, R)
    return ekf


def run_step(ekf: EkfSlam | DenseEkfSlam, step: tuple, mode: str) -> None:
    """One predict and the step's corrections (batched: one stacked update)."""
    u, ids, z = step
    ekf.predict(MODEL, u, U, DT)
    if mode == "batched":
        ekf.correct_many(ids.tolist(), z, np.broadcast_to(R, (len(ids), 2, 2)))
    else:
        for i, zi in zip(ids, z, strict=True):
            ekf.correct(int(i), zi, R)


def time_steps(ekf: EkfSlam | DenseEkfSlam, plan: list[tuple], mode: str) -> float:
    """Median seconds per step of ``ekf`` over ``plan`` (the first step not counted).

    ``EkfSlam``'s step ends with a read of the pose covariance, as the server reads the map
    each step: that applies its pending updates to P inside the timed step.
    """
    times = []
    for step in plan:
        t0 = time.perf_counter()
        run_step(ekf, step, mode)
        if isinstance(ekf, EkfSlam):
            _ = ekf.pose_cov
        times.append(time.perf_counter() - t0)
    return float(np.median(times[1:] if len(times) > 2 else times))


def steps_for(n: int, mode: str, dense: bool) -> int:
    """Enough steps for a stable median without taking minutes."""
    if dense:
        return 4 if mode == "sequential" and n >= 100 else 8
    if mode == "sequential":
        return {500: 6, 1000: 3}.get(n, 30)
    return {200: 60, 500: 12, 1000: 5}.get(n, 40)


def fit_exponent(ns: list[int], ms: list[float], n_min: int = 100) -> float:
    """Slope of log(ms) against log(N) over N >= n_min."""
    pts = [(math.log(n), math.log(t)) for n, t in zip(ns, ms, strict=True) if n >= n_min]
    x, y = np.array(pts).T
    return float(np.polyfit(x, y, 1)[0])


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the table (or the JSON object)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--mode", choices=("batched", "sequential"), default="batched")
    parser.add_argument("--sizes", type=int, nargs="+", default=list(SIZES))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--linearization",
        choices=[m.value for m in Linearization],
        default=DEFAULT_LINEARIZATION.value,
        help="EkfSlam's linearization (max |dx| is 0 to rounding only for 'standard')",
    )
    args = parser.parse_args(argv)
    lin = Linearization(args.linearization)
    rows = []
    for n in args.sizes:
        steps = steps_for(n, args.mode, dense=False)
        _, first, plan = make_inputs(n, steps, args.seed)
        sec = time_steps(_sparse_filter(first, lin), plan, args.mode)
        row = {
            "n": n,
            "observations": max(1, n // 5),
            "ms_per_step": sec * 1e3,
            "dense_ms_per_step": None,
        }
        diff = None
        if n <= DENSE_MAX_N:
            d_steps = steps_for(n, args.mode, dense=True)
            dense = _dense_filter(first)
            row["dense_ms_per_step"] = time_steps(dense, plan[:d_steps], args.mode) * 1e3
            ref = _sparse_filter(first, lin)  # the same steps as the dense filter
            for step in plan[:d_steps]:
                run_step(ref, step, args.mode)
            diff = float(np.abs(ref.mean - dense.x).max())
        row["_max_diff"] = diff
        rows.append(row)
    exponent = fit_exponent([r["n"] for r in rows], [r["ms_per_step"] for r in rows])
    if args.json:
        out = {
            "rows": [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows],
            "exponent": exponent,
        }
        print(json.dumps(out))
        return 0
    print(
        f"EKF-SLAM predict + correct per step ({args.mode}, {lin.value} linearization),"
        " one thread, median"
    )
    print(
        f"{'N':>5} {'obs':>4} {'ms/step':>10} {'us/reading':>10} {'dense ms':>10} {'ratio':>8}"
        f" {'max |dx|':>9}"
    )
    for r in rows:
        d = r["dense_ms_per_step"]
        dtxt = f"{d:10.2f}" if d is not None else f"{'-':>10}"
        ratio = f"{d / r['ms_per_step']:8.1f}" if d is not None else f"{'-':>8}"
        dx = f"{r['_max_diff']:9.1e}" if r["_max_diff"] is not None else f"{'-':>9}"
        per = 1e3 * r["ms_per_step"] / r["observations"]
        print(
            f"{r['n']:5d} {r['observations']:4d} {r['ms_per_step']:10.3f} {per:10.1f} {dtxt}"
            f" {ratio} {dx}"
        )
    per_reading = [r["ms_per_step"] / r["observations"] for r in rows]
    print(f"fitted growth exponent of ms/step vs N (N >= 100): {exponent:.2f}")
    print(
        "fitted growth exponent of ms per reading vs N (N >= 100): "
        f"{fit_exponent([r['n'] for r in rows], per_reading):.2f}"
    )
    print("(N/5 readings a step, each an O(N^2) update: O(N^3) per step is the expected growth;")
    print(" dense = slam.dense doing the same update with full-size matrices, same inputs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
