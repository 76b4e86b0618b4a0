"""The simulated camera's render, before and after issue 9, per frame, on this machine and under
pi-core (one core made about as slow as a Raspberry Pi 4 core), side by side in one run.

Before: the whole-frame pipeline (``tests/vision/render_reference.py``: crop the background,
warp each card, remap the canvas, blur the frame, add float noise). After: ``vision.render``
(the blurred background reused, only the pixels near the cards redrawn: ``vision.compose``).
Grey: ``vision.render`` in one channel (``render_frame(..., grey=True)``: what the simulated
camera renders for every frame of a step but the newest, the sensor reading only grey). All
three render the same frames, in turn (so that the machine's load falls on them alike):

- ``sim``: the simulated car on its circle in the default world, through the renderer the
  simulated camera holds (``SimRenderer``: the default pinhole camera, blur 0.6, noise 3,
  background): what the service's perception process renders;
- ``five_tags_pinhole`` and ``five_tags_wide``: ``benchmarks/render_calib.py``'s scene (five
  0.10 m codes) through the FACTS.md pinhole camera and through a wide lens (strong barrel
  distortion: the whole-frame path, since the remap mixes the moving background in everywhere).

Figures per case: CPU ms per frame (this thread, ``time.thread_time``) and wall ms, medians over
the frames, before, after and grey, the ratios before / after (``speedup_*``) and after / grey
(``grey_speedup_*``); where the time goes, per stage (the same frames again with each stage
timed: before = background crop, card warps, remap, blur, noise and the rest, Python's
placement and truth; after and grey = placement and truth, and the composition). OpenCV on one
thread. The pi-core column is this script run again under ``../shared/tools/pi-core
--share K`` (``--share``, default 3, as issue 9's runs; ``--share 0`` skips it).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/render_speed.py [--frames 200]
        [--share 3] [--cpu 0] [--json]
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the project first: benchmarks/vision.py would shadow vision

from render_calib import _five_tags  # noqa: E402
from report import emit  # noqa: E402

import tests.vision.render_reference as before_mod  # noqa: E402
import vision.render as after_mod  # noqa: E402
from hardware.sim.camera import FrameRecipe, camera_pose_in_map  # noqa: E402
from hardware.sim.car import make_sim_car  # noqa: E402
from hardware.sim.config import SimConfig  # noqa: E402
from hardware.sim.world import default_world  # noqa: E402
from tests.simparts import sim_camera, sim_clock  # noqa: E402
from vision.camera import CameraModel  # noqa: E402
from vision.mounting import R_BASE_OPTICAL0  # noqa: E402
from vision.render import TagPlacement  # noqa: E402
from vision.scenes import wide_lens  # noqa: E402

PI_CORE = ROOT.parent / "shared" / "tools" / "pi-core"
CASES = ("sim", "five_tags_pinhole", "five_tags_wide")
BEFORE_STAGES: dict[str, tuple[str, ...]] = {  # stage -> the functions it is the time of
    "background crop": ("_start",),
    "card warps": ("_warp_texture",),
    "remap": ("_distort",),
    "blur": ("_blur",),
    "noise": ("_noise",),
}
AFTER_STAGES: dict[str, tuple[str, ...]] = {
    "placement and truth": ("_place", "_card", "_truth"),
    "composition": ("compose",),
}


class Frame:
    """One frame to render: camera, pose, tags, rng seed, degradations."""

    def __init__(
        self,
        camera: CameraModel,
        R: np.ndarray,
        t: np.ndarray,
        tags: tuple[TagPlacement, ...],
        seed: list[int],
        blur: float,
        noise: float,
    ) -> None:
        self.camera, self.R, self.t, self.tags = camera, R, t, tags
        self.seed, self.blur, self.noise = seed, blur, noise

    def render(self, fn: Callable[..., Any]) -> Any:
        rng = np.random.default_rng(self.seed)
        return fn(self.camera, self.R, self.t, self.tags, rng, self.blur, self.noise, True)


def sim_frames(n: int) -> list[Frame]:
    """``n`` frames of the simulated car driving the service's circle in the default world (the
    camera panned 0.3 rad), every other frame of the 40 fps stream."""
    cfg = SimConfig()
    car = make_sim_car(default_world(), cfg, realtime=False, seed=0)
    camera = sim_camera(car)
    car.mount.set_pan_tilt(0.3, 0.0)
    car.drive.apply(0.15, 0.175)  # the service's circle (as benchmarks/vision.py drives it)
    recipes: list[FrameRecipe] = []
    since = 0.0
    while len(recipes) < 2 * n:
        sim_clock(car).advance(0.5)
        recipes += camera.recipes_since(since)
        since = car.clock.now()
    r = camera.renderer
    out = []
    for rec in recipes[: 2 * n : 2]:
        R, t = camera_pose_in_map(rec.pose, *r.mounting.transform(rec.pan, rec.tilt))
        out.append(Frame(r.model, R, t, r.tags, [r.seed, rec.index], r.blur_sigma, r.noise_sigma))
    return out


def tag_frames(camera: CameraModel, n: int) -> list[Frame]:
    """render_calib's five-tag scene, the camera moved a little each frame."""
    tags = tuple(_five_tags(camera))
    t = np.array([0.0, 0.0, 0.12])
    return [
        Frame(
            camera,
            R_BASE_OPTICAL0,
            t + np.array([0.0004 * (i % 25), 0.0003 * (i % 30), 0.0]),
            tags,
            [0, i],
            0.6,
            3.0,
        )
        for i in range(n)
    ]


def frames_of(case: str, n: int) -> list[Frame]:
    if case == "sim":
        return sim_frames(n)
    return tag_frames(CameraModel.default() if case == "five_tags_pinhole" else wide_lens(), n)


@contextmanager
def stage_timers(
    module: Any, stages: dict[str, tuple[str, ...]], spent: dict[str, float]
) -> Iterator[None]:
    """Time the module's functions named in ``stages`` into ``spent`` (CPU s) meanwhile."""
    saved = {}
    for stage, names in stages.items():
        for name in names:
            fn = getattr(module, name)
            saved[name] = fn

            def timed(*a: Any, _fn: Any = fn, _stage: str = stage, **k: Any) -> Any:
                c0 = time.thread_time()
                try:
                    return _fn(*a, **k)
                finally:
                    spent[_stage] += time.thread_time() - c0

            setattr(module, name, timed)
    try:
        yield
    finally:
        for name, fn in saved.items():
            setattr(module, name, fn)


def measure(case: str, n: int) -> dict[str, Any]:
    frames = frames_of(case, n)
    fns: dict[str, Callable[..., Any]] = {
        "before": before_mod.render_frame_reference,
        "after": after_mod.render_frame,
        "grey": functools.partial(after_mod.render_frame, grey=True),
    }
    for fn in fns.values():
        frames[0].render(fn)  # the caches (textures, blurred background, noise banks)
    cpu: dict[str, list[float]] = {k: [] for k in fns}
    wall: dict[str, list[float]] = {k: [] for k in fns}
    for f in frames:
        for key, fn in fns.items():
            t0, c0 = time.perf_counter(), time.thread_time()
            f.render(fn)
            cpu[key].append(1e3 * (time.thread_time() - c0))
            wall[key].append(1e3 * (time.perf_counter() - t0))
    out: dict[str, Any] = {}
    for key in fns:
        out[f"{key}_cpu_ms"] = round(statistics.median(cpu[key]), 3)
        out[f"{key}_wall_ms"] = round(statistics.median(wall[key]), 3)
    out["speedup_cpu"] = round(out["before_cpu_ms"] / out["after_cpu_ms"], 2)
    out["speedup_wall"] = round(out["before_wall_ms"] / out["after_wall_ms"], 2)
    out["grey_speedup_cpu"] = round(out["after_cpu_ms"] / out["grey_cpu_ms"], 2)
    out["grey_speedup_wall"] = round(out["after_wall_ms"] / out["grey_wall_ms"], 2)
    out["stages_before_ms"] = stages(frames, fns["before"], before_mod, BEFORE_STAGES)
    out["stages_after_ms"] = stages(frames, fns["after"], after_mod, AFTER_STAGES)
    out["stages_grey_ms"] = stages(frames, fns["grey"], after_mod, AFTER_STAGES)
    out["cards_drawn_per_frame"] = round(
        statistics.mean(len(f.render(after_mod.render_frame).drawn) for f in frames[::5]), 2
    )
    return out


def stages(
    frames: list[Frame],
    fn: Callable[..., Any],
    module: Any,
    named: dict[str, tuple[str, ...]],
) -> dict[str, float]:
    """Mean CPU ms per frame of each stage, and the rest of the frame's time."""
    spent: dict[str, float] = defaultdict(float)
    total = 0.0
    with stage_timers(module, named, spent):
        for f in frames:
            c0 = time.thread_time()
            f.render(fn)
            total += time.thread_time() - c0
    n = len(frames)
    out = {stage: round(1e3 * spent[stage] / n, 3) for stage in named}
    out["rest"] = round(1e3 * (total - sum(spent.values())) / n, 3)
    return out


def under_pi_core(args: argparse.Namespace) -> tuple[dict[str, Any], int | None]:
    """This benchmark's figures from a run under pi-core (and pi-core's K)."""
    from pi_class import pi_core_share  # noqa: PLC0415 - only for the outer run

    cmd = [str(PI_CORE), "--share", str(args.share)]
    cmd += (["--cpu", str(args.cpu)] if args.cpu is not None else []) + ["--"]
    cmd += [sys.executable, str(Path(__file__).resolve()), "--inner", "--frames", str(args.frames)]
    done = subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=ROOT)
    return json.loads(done.stdout)["here"], pi_core_share(done.stderr)


def table(result: dict[str, Any]) -> str:
    cols = [("here", result["here"])]
    if result.get("pi_core"):
        cols.append((f"pi-core 1/{result['pi_core_share']}", result["pi_core"]))
    lines = [
        f"render ms per 640x480 frame, before (whole frame), after (issue 9) and grey (after, "
        f"one channel), medians of {result['frames']} frames, OpenCV on 1 thread; CPU time "
        "(wall in brackets); ratios before/after and after/grey",
        f"{'case':<20}" + "".join(f"{name:>63}" for name, _ in cols),
        f"{'':<20}" + f"{'before':>13}{'after':>13}{'grey':>13}{'b/a':>12}{'a/g':>12}" * len(cols),
    ]
    for case in CASES:
        row = f"{case:<20}"
        for _, figs in cols:
            c = figs[case]
            for key in ("before", "after", "grey"):
                row += f"{c[f'{key}_cpu_ms']:>7.2f} ({c[f'{key}_wall_ms']:>4.1f})"
            row += f"{c['speedup_cpu']:>6.1f}x ({c['speedup_wall']:>3.1f})"
            row += f"{c['grey_speedup_cpu']:>6.1f}x ({c['grey_speedup_wall']:>3.1f})"
        lines.append(row)
    for which in ("before", "after", "grey"):
        lines.append(f"\nwhere the time goes, {which} (CPU ms per frame, mean)")
        for case in CASES:
            for name, figs in cols:
                st = figs[case][f"stages_{which}_ms"]
                parts = ", ".join(f"{k} {v:.2f}" for k, v in st.items())
                lines.append(f"  {case:<18} {name:<12} {parts}")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--share", type=int, default=3, help="pi-core's K (0: no pi-core run)")
    ap.add_argument("--cpu", type=int, default=None, help="the core pi-core pins to")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--inner", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.frames < 5:
        ap.error("--frames must be at least 5")
    if args.share < 0:
        ap.error("--share is pi-core's K, a whole number >= 1 (or 0: no pi-core run)")
    cv2.setNumThreads(1)
    here = {case: measure(case, args.frames) for case in CASES}
    if args.inner:
        print(json.dumps({"here": here}))
        return 0
    result: dict[str, Any] = {"frames": args.frames, "here": here, "pi_core": None}
    result["pi_core_share"] = None
    if args.share > 0:
        if not PI_CORE.is_file():
            ap.error(f"pi-core is not at {PI_CORE} (or run with --share 0)")
        result["pi_core"], result["pi_core_share"] = under_pi_core(args)
    emit(result, table(result), args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
