"""How the map converges lap after lap on the simulated car, free of the machine's load.

Builds the service as ``picar-slam serve --sim`` does (the default world, the rendered camera
and the real vision pipeline in its worker process), but on the simulated clock (``car.realtime
= false``): each step runs to its end however long the machine takes, so a busy machine changes
nothing but the wall time. Drives the circle (the anchored start first) for ``--minutes`` of
simulated time and reports the dashboard's own lap chart (``/api/state``'s ``laps``,
``server/laps.py``) and the landmark error against the simulator's truth at the end.
``benchmarks/pi_class.py`` measures the same figures live under a Pi-class core.

Figures (keys of ``--json``): ``steps``, ``laps``, ``semi_major_lap1_m`` and
``semi_major_last_m`` (the mean 95 % semi-major axis at the end of lap 1 and of the last full
lap; null without one), ``landmarks_mapped``, ``landmark_error_mean_m``, ``faults``, ``seconds``.

    .venv/bin/python benchmarks/map_laps.py [--minutes 3] [--seed 0] [--json]

Goals (issue 10): semi_major_last_m <= 1/3 of semi_major_lap1_m and <= 0.03 m,
landmark_error_mean_m <= 0.02 m.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

# the repository first: benchmarks/vision.py must not stand in for the vision package (here and
# in the perception worker the service spawns, which inherits sys.path)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from report import emit

from server.config import ServiceConfig, with_overrides  # noqa: E402
from server.service import build_service  # noqa: E402
from server.state import LoopState  # noqa: E402
from tests.simparts import sim_clock


def drive(minutes: float, seed: int) -> tuple[LoopState, int, float]:
    """The state after ``minutes`` of the circle, the faults seen and the wall time."""
    with tempfile.TemporaryDirectory(prefix="picar-map-laps-") as d:
        cfg = with_overrides(
            ServiceConfig(),
            car={"kind": "sim", "sensor": "camera", "realtime": False, "seed": seed},
            record={"enabled": False},
            service={"token": "m" * 24, "token_file": str(Path(d) / "token")},
        )
        svc = build_service(cfg)
        started = time.perf_counter()
        faults = 0
        try:
            svc.loop.start_circle()
            period = cfg.loop.period_s
            state = svc.loop.latest
            for _ in range(int(round(minutes * 60.0 / period))):
                sim_clock(svc.car).advance(period)
                state = svc.loop.step_once()
                if state.fault is not None:  # as pi_class: count it, clear it, drive on
                    faults += 1
                    svc.loop.clear_fault()
                    svc.loop.start_circle()
        finally:
            svc.loop.shutdown()
            svc.car.close()
    return state, faults, time.perf_counter() - started


def figures(state: LoopState, faults: int, seconds: float) -> dict[str, Any]:
    marks = [m for m in state.laps.marks if m.semi_major_mean_m is not None]
    truth = state.reference_landmarks
    errors = [
        float(np.hypot(*(lm.mean - truth[lm.landmark_id][:2])))
        for lm in state.landmarks
        if lm.landmark_id in truth
    ]
    return {
        "steps": state.step,
        "laps": state.laps.laps,
        "semi_major_lap1_m": marks[0].semi_major_mean_m if marks else None,
        "semi_major_last_m": marks[-1].semi_major_mean_m if marks else None,
        "landmarks_mapped": len(state.landmarks),
        "landmark_error_mean_m": float(np.mean(errors)) if errors else None,
        "faults": faults,
        "seconds": seconds,
        "_marks": [(m.lap, m.step, m.semi_major_mean_m) for m in marks],
    }


def table(r: dict[str, Any]) -> str:
    f = lambda v: "-" if v is None else f"{v:.4f}"  # noqa: E731
    lap1, last = r["semi_major_lap1_m"], r["semi_major_last_m"]
    ratio = "-" if not (lap1 and last) else f"{last / lap1:.2f}"
    lines = [
        f"map convergence on the simulated clock: {r['steps']} steps, {r['laps']:.2f} laps, "
        f"{r['faults']} faults, {r['seconds']:.0f} s wall",
        "",
        f"{'lap':>4} {'step':>6} {'mean 95 % semi-major [m]':>26}",
        *(f"{lap:>4} {step:>6} {v:>26.4f}" for lap, step, v in r["_marks"]),
        "",
        f"semi-major last / lap 1: {ratio} (goal <= 0.33); last {f(last)} m (goal <= 0.03)",
        f"landmarks mapped {r['landmarks_mapped']}, landmark error mean "
        f"{f(r['landmark_error_mean_m'])} m (goal <= 0.02)",
    ]
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=3.0, help="simulated minutes (default 3)")
    ap.add_argument("--seed", type=int, default=0, help="the simulated car's seed")
    ap.add_argument("--json", action="store_true", help="one JSON object (the table on stderr)")
    args = ap.parse_args()
    if not 0 < args.minutes <= 60:
        ap.error("--minutes: 0..60")
    result = figures(*drive(args.minutes, args.seed))
    emit(result, table(result), args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
