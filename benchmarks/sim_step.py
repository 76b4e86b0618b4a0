"""Cost of one simulated 0.5 s loop step of the simulated car (fast clock).

A step is what the server's loop asks of the car: ``drive.apply``, the clock's advance by 0.5 s,
``camera.frames_since(t_prev)`` (20 frames at 40 fps, each rendered from the true pose at its
own time) and the ground truth. Measured side by side: frames rendered (default world, 8 codes),
frame recipes only (``camera.recipes_since``: what the loop's process pays when the perception
process renders the frames, the service's default), frames not rendered
(``render_frames=False``, what a loop fed by the direct sensor pays), and the direct sensor's
readings. Medians over the steps, one thread (``--cv-threads`` lets OpenCV
use more).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/sim_step.py [--steps 60] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import cv2

# the project root first, so that benchmarks/vision.py does not shadow the vision package
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hardware.sim.car import make_sim_car  # noqa: E402
from hardware.sim.config import SimConfig  # noqa: E402
from hardware.sim.direct_sensor import DirectSensor  # noqa: E402
from hardware.sim.world import default_world  # noqa: E402
from tests.simparts import sim_camera, sim_clock, sim_truth


def _steps(
    config: SimConfig, n: int, direct: bool = False, recipes: bool = False
) -> tuple[list[float], list[float], int]:
    """Wall and CPU seconds of each step, and the frames per step."""
    world = default_world()
    car = make_sim_car(world, config, realtime=False, seed=0)
    sensor = DirectSensor(world, car) if direct else None
    car.mount.set_pan_tilt(0.3, 0.0)
    gamma = math.atan(config.wheelbase / 0.8)
    t_prev = car.clock.now()
    times = []
    cpu = []
    frames_per_step = 0
    for _ in range(n):
        t0 = time.perf_counter()
        c0 = time.process_time()
        car.drive.apply(0.2, gamma)
        sim_clock(car).advance(0.5)
        if recipes:
            frames_per_step = len(sim_camera(car).recipes_since(t_prev))
        else:
            frames = car.camera.frames_since(t_prev)
            frames_per_step = len(frames)
            if sensor is not None:
                sensor.process(frames, car.mount.pan, car.mount.tilt)
        sim_truth(car).true_pose()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        t_prev = car.clock.now()
    return times, cpu, frames_per_step


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--cv-threads", type=int, default=1, help="OpenCV threads (default 1)")
    args = ap.parse_args()
    cv2.setNumThreads(args.cv_threads)
    _steps(SimConfig(), 4)  # warm caches (render maps, textures)
    rendered, rendered_cpu, n_frames = _steps(SimConfig(), args.steps)
    recipes, recipes_cpu, _ = _steps(SimConfig(), args.steps, recipes=True)
    blank, _, _ = _steps(SimConfig(render_frames=False), args.steps)
    direct, _, _ = _steps(SimConfig(render_frames=False), args.steps, direct=True)
    med = {
        "sim_step_20_frames_ms": 1e3 * statistics.median(rendered),
        "sim_step_20_frames_cpu_ms": 1e3 * statistics.median(rendered_cpu),
        "sim_frame_render_ms": 1e3 * statistics.median(rendered) / n_frames,
        "sim_step_recipes_ms": 1e3 * statistics.median(recipes),
        "sim_step_recipes_cpu_ms": 1e3 * statistics.median(recipes_cpu),
        "sim_step_no_render_ms": 1e3 * statistics.median(blank),
        "sim_step_direct_sensor_ms": 1e3 * statistics.median(direct),
        "frames_per_step": n_frames,
        "steps": args.steps,
        "cv_threads": args.cv_threads,
    }
    if args.json:
        print(json.dumps(med))
        return 0
    print(
        f"simulated 0.5 s step, default world, {args.steps} steps, medians, "
        f"{args.cv_threads} OpenCV thread(s)"
    )
    print(f"{'case':<40} {'ms':>8}")
    print(f"{f'{n_frames} rendered frames':<40} {med['sim_step_20_frames_ms']:8.2f}")
    print(f"{'  CPU time (process)':<40} {med['sim_step_20_frames_cpu_ms']:8.2f}")
    print(f"{'  per frame':<40} {med['sim_frame_render_ms']:8.2f}")
    print(f"{'frame recipes (rendered elsewhere)':<40} {med['sim_step_recipes_ms']:8.2f}")
    print(f"{'  CPU time (process)':<40} {med['sim_step_recipes_cpu_ms']:8.2f}")
    print(f"{'frames not rendered':<40} {med['sim_step_no_render_ms']:8.2f}")
    print(f"{'not rendered + direct sensor':<40} {med['sim_step_direct_sensor_ms']:8.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
