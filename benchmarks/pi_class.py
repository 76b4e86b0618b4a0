"""The service on a Pi-class core: does the 0.5 s loop keep time, and does the map form?

Starts ``picar-slam serve --sim --circle --no-record`` (the simulated car driving its circle,
the rendered camera and the real vision pipeline) under ``../shared/tools/pi-core`` (one core
made about as slow as a Raspberry Pi 4 core: pi-core runs K-1 busy loops beside the service on
that core, so the service gets about 1/K of it; K comes from pi-core's calibration unless
``--share`` gives it), then for ``--minutes`` drives the circle with ``--viewers`` viser viewers
and ``--rate`` API requests per second (the clients of ``load.py``; the benchmark itself runs
outside pi-core).

Figures (keys of ``--json``):

- ``pi_core_share``: K as pi-core printed it: the service got about 1/K of one core;
- ``steps``, ``overruns``: the loop's counters over the run; ``faults``: how many times
  ``/api/status`` (polled every 5 s) went from no fault to a fault - a fault is then cleared
  and the circle restarted (``POST /api/fault/clear``, ``/api/start``) at every poll until it
  is gone (a replaced vision worker asks for a clear once it runs), so the run goes on;
  ``cpu_holds``: how often the car stood for a loop thread starved of CPU (``server.starvation``);
- ``jitter_p99_ms`` (step start lateness), ``perception_ms_p50/p99`` and
  ``step_cpu_ms_p50/p99``: per step, from health's chart of the last 60 steps (polled every 5 s,
  merged by step index). The chart's ``perception_ms`` and ``cpu_ms`` are used where the loop
  reports them; without ``perception_ms`` the perception figures are null; without ``cpu_ms``,
  the step CPU is the CPU time of the service's process tree (loop, API, viser, perception
  process: ``/proc`` utime + stime) per step over each 5 s poll window (a mean of ~10 steps);
- ``api_p99_ms``: latency of the API clients' requests;
- ``landmarks_mapped``, ``landmark_error_mean_m`` (estimate to truth) at the end, from
  ``/api/state`` (which carries the simulator's truth);
- ``laps``: the true heading's unwrapped turn / 2 pi (the estimate's when there is no truth), from
  the ``/api/state`` answers of the API clients ordered by step (a lap as ``server/laps.py``
  defines it, the dashboard's chart's); ``semi_major_lap1_m`` and
  ``semi_major_last_m``: the mean 95 % semi-major axis of the landmark ellipses in the first
  state at or past the end of lap 1 and of the last full lap (null when no lap was completed).

    .venv/bin/python benchmarks/pi_class.py [--minutes 10] [--viewers 2] [--rate 10]
        [--share K] [--json]

Goals (issue 9): 0 faults, overruns <= 1 % of steps, perception p99 <= 40 % of the period,
API p99 <= 50 ms, all 8 landmarks of the default world mapped.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from report import emit
from service_load import (
    HEALTH_POLL_S,
    ROOT,
    TOKEN,
    Api,
    Viewer,
    api_load,
    cpu_seconds,
    poll_health,
    start_service,
    stop_service,
    viewer,
    viewer_summary,
    wait_for_config,
)

from server.laps import LapCounter

PI_CORE = ROOT.parent / "shared" / "tools" / "pi-core"
SHARE_RE = re.compile(r"pi-core: .*gets ~1/(\d+) of the core")
START_TIMEOUT_S = 300.0  # importing numpy, OpenCV, viser on a fraction of a core takes a while


def pi_core_share(log_text: str) -> int | None:
    """K from pi-core's line (``... so it gets ~1/K of the core``), None if it is not there."""
    m = SHARE_RE.search(log_text)
    return int(m.group(1)) if m else None


@dataclass(frozen=True)
class MapSample:
    """What one ``/api/state`` answer says about the run."""

    step: int
    heading: float
    semi_major_mean: float | None
    landmarks: int
    error_mean: float | None


def map_sample(state: dict[str, Any]) -> MapSample:
    truth = state.get("truth")
    heading = float(truth["pose"][2]) if truth else float(state["pose"]["theta"])
    lms = state["landmarks"]
    axes = [float(lm["ellipse"]["semi_major"]) for lm in lms]
    errors = [float(lm["error_m"]) for lm in lms if lm.get("error_m") is not None]
    return MapSample(
        step=int(state["step"]),
        heading=heading,
        semi_major_mean=float(np.mean(axes)) if axes else None,
        landmarks=len(lms),
        error_mean=float(np.mean(errors)) if errors else None,
    )


@dataclass(frozen=True)
class Laps:
    laps: float
    semi_major_lap1_m: float | None
    semi_major_last_m: float | None


def laps_of(samples: list[MapSample]) -> Laps:
    """Laps of the heading (samples ordered by step; server/laps.py's definition, the one the
    dashboard charts), and the mean semi-major axis in the first sample at or past the end of
    lap 1 and of the last full lap."""
    ordered = sorted({s.step: s for s in samples}.values(), key=lambda s: s.step)
    counter = LapCounter()
    at_end: dict[int, float | None] = {}
    for s in ordered:
        lap = counter.add(s.heading)
        if lap is not None:
            at_end[lap] = s.semi_major_mean
    full = counter.completed
    return Laps(counter.laps, at_end.get(1), at_end.get(full) if full else None)


def percentile(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def service_pid(wrapper: subprocess.Popen[bytes]) -> int:
    """The service's pid: the wrapper's child running ``server.cli`` (not a busy loop)."""
    end = time.monotonic() + 10.0
    while time.monotonic() < end:
        for stat in Path("/proc").glob("[0-9]*/stat"):
            try:
                text = stat.read_text()
                cmd = (stat.parent / "cmdline").read_bytes()
            except OSError:
                continue
            ppid = int(text[text.rindex(")") + 2 :].split()[1])
            if ppid == wrapper.pid and b"server.cli" in cmd:
                return int(stat.parent.name)
        time.sleep(0.1)
    raise RuntimeError("pi-core's child running the service was not found")


@dataclass
class Watch:
    """What the pollers collect: the chart by step, CPU by poll, faults, the map samples."""

    chart: dict[int, dict[str, float]] = field(default_factory=dict)
    cpu: list[tuple[int, float]] = field(default_factory=list)  # (step, CPU seconds)
    faults: list[str] = field(default_factory=list)
    in_fault: bool = False
    samples: list[MapSample] = field(default_factory=list)
    recoveries: set[asyncio.Task[None]] = field(default_factory=set)

    def on_state(self, path: str, body: bytes) -> None:
        if path == "/api/state":
            self.samples.append(map_sample(json.loads(body)))


async def _recover(base: str) -> None:
    """Clear the fault and drive the circle again, so the run goes on."""
    headers = {"Authorization": f"Bearer {TOKEN}"}
    async with httpx.AsyncClient(base_url=base, timeout=10.0, headers=headers) as client:
        await client.post("/api/fault/clear")
        await client.post("/api/start", json={"mode": "circle"})


def _status_watcher(watch: Watch, base: str, pid: int):  # noqa: ANN202 - a closure
    def on_status(status: dict[str, Any]) -> None:
        watch.cpu.append((int(status["step"]), cpu_seconds(pid)))
        fault = status.get("fault")
        if fault and not watch.in_fault:
            watch.faults.append(f"step {status['step']}: {fault}")
        if fault and not watch.recoveries:  # counted once, cleared at every poll until it goes
            task = asyncio.get_running_loop().create_task(_recover(base))
            watch.recoveries.add(task)
            task.add_done_callback(watch.recoveries.discard)
        watch.in_fault = bool(fault)

    return on_status


async def run(args: argparse.Namespace) -> dict[str, Any]:
    wrapper = [str(args.pi_core)] + (["--share", str(args.share)] if args.share else [])
    wrapper += (["--cpu", str(args.cpu)] if args.cpu is not None else []) + ["--"]
    with tempfile.TemporaryDirectory(prefix="picar-pi-class-") as d:
        proc, port, log = start_service(Path(d), "camera", wrapper)
        base = f"http://127.0.0.1:{port}"
        try:
            cfg = await wait_for_config(base, proc, log, timeout_s=START_TIMEOUT_S)
            share = pi_core_share(log.read_text())
            pid = service_pid(proc)
            async with httpx.AsyncClient(base_url=base, timeout=10.0) as client:
                status0 = (await client.get("/api/status")).json()
            t0 = time.monotonic()
            until = t0 + args.minutes * 60.0
            watch = Watch()
            viewers = [Viewer() for _ in range(args.viewers)]
            api = Api()
            ws_url = f"ws://127.0.0.1:{cfg['viser_port']}"
            await asyncio.gather(
                *(viewer(ws_url, v, until) for v in viewers),
                api_load(base, args.rate, t0, until, api, watch.on_state),
                poll_health(base, until, watch.chart, _status_watcher(watch, base, pid)),
            )
            async with httpx.AsyncClient(base_url=base, timeout=10.0) as client:
                status1 = (await client.get("/api/status")).json()
                final = map_sample(state1 := (await client.get("/api/state")).json())
        finally:
            stop_service(proc)
            _say_holds_and_faults(log)
    return summarise(args, cfg, share, status0, status1, state1, final, watch, api, viewers)


def _say_holds_and_faults(log: Path) -> None:
    """The service's CPU holds and faults as its log has them (stderr): what held the car."""
    with contextlib.suppress(OSError):
        for line in log.read_text(errors="replace").splitlines():
            if "cpu: " in line or "fault: " in line:
                print(f"service: {line.strip()}", file=sys.stderr)


def _step_cpu_ms(watch: Watch, run_steps: list[dict[str, float]]) -> tuple[list[float], str]:
    if run_steps and all("cpu_ms" in p for p in run_steps):
        return [float(p["cpu_ms"]) for p in run_steps], "per step (health chart cpu_ms)"
    per_window = [
        (c1 - c0) * 1e3 / (s1 - s0)
        for (s0, c0), (s1, c1) in zip(watch.cpu, watch.cpu[1:], strict=False)
        if s1 > s0
    ]
    return per_window, f"service process tree per {HEALTH_POLL_S:.0f} s window (/proc)"


def summarise(
    args: argparse.Namespace,
    cfg: dict[str, Any],
    share: int | None,
    status0: dict[str, Any],
    status1: dict[str, Any],
    state1: dict[str, Any],
    final: MapSample,
    watch: Watch,
    api: Api,
    viewers: list[Viewer],
) -> dict[str, Any]:
    h0, h1 = status0["health"], status1["health"]
    first, last = int(status0["step"]), int(status1["step"])
    run_steps = [watch.chart[i] for i in sorted(watch.chart) if first < i <= last]
    late = [float(p["late_ms"]) for p in run_steps]
    perception = [float(p["perception_ms"]) for p in run_steps if "perception_ms" in p]
    cpu, cpu_source = _step_cpu_ms(watch, run_steps)
    lat = [x * 1e3 for x in api.latencies]
    laps = laps_of(watch.samples + [final])
    truth = state1.get("truth") or {}
    seen = viewer_summary(viewers, args.minutes * 60.0)
    seen["_viewers"] = seen.pop("viewers")
    return {
        "minutes": args.minutes,
        "pi_core_share": share,
        "steps": last - first,
        "overruns": int(h1["overruns"]) - int(h0["overruns"]),
        "faults": len(watch.faults),
        "cpu_holds": int(h1.get("cpu_holds", 0)) - int(h0.get("cpu_holds", 0)),
        "period_ms": float(cfg["period_s"]) * 1e3,
        "perception_ms_p50": percentile(perception, 50),
        "perception_ms_p99": percentile(perception, 99),
        "step_cpu_ms_p50": percentile(cpu, 50),
        "step_cpu_ms_p99": percentile(cpu, 99),
        "api_p99_ms": percentile(lat, 99),
        "jitter_p99_ms": percentile(late, 99),
        "landmarks_mapped": final.landmarks,
        "laps": laps.laps,
        "semi_major_lap1_m": laps.semi_major_lap1_m,
        "semi_major_last_m": laps.semi_major_last_m,
        "landmark_error_mean_m": final.error_mean,
        # for the table only
        **seen,
        "_landmarks_true": len(truth.get("landmarks", {})),
        "_steps_seen": len(run_steps),
        "_fault_list": watch.faults,
        "_cpu_source": cpu_source,
        "_stage_ms": h1["stage_ms"],
        "_step_ms_p50": percentile([float(p["step_ms"]) for p in run_steps], 50),
        "_step_ms_p99": percentile([float(p["step_ms"]) for p in run_steps], 99),
        "_api_p50_ms": percentile(lat, 50),
        "_api_answered": len(lat),
        "_api_errors": api.errors,
        "_api_skipped": api.skipped,
        "_mode": status1["mode"],
        "_fault": status1["fault"],
        "_loadavg": os.getloadavg(),
    }


def _f(v: float | None, fmt: str = ".1f") -> str:
    return "-" if v is None else format(v, fmt)


def table(r: dict[str, Any]) -> str:
    ok = lambda good: "ok" if good else "MISSED"  # noqa: E731
    period = r["period_ms"]
    steps = max(1, r["steps"])
    p99 = r["perception_ms_p99"]
    stages = ", ".join(f"{k} {v:.1f}" for k, v in r["_stage_ms"].items())
    lines = [
        f"Pi-class run: {r['minutes']:g} min, the service got ~1/{r['pi_core_share']} of one core "
        f"(pi-core), {r['_viewers']} viewers reading, {r['_api_answered']} API answers",
        f"machine load average {r['_loadavg'][0]:.1f} / {r['_loadavg'][1]:.1f} (1 / 5 min), "
        f"{os.cpu_count()} cores (shared: other work runs beside it)",
        "",
        f"{'figure':<30}{'value':>10}  goal",
        f"{'steps':<30}{r['steps']:>10d}",
        f"{'overruns':<30}{r['overruns']:>10d}  <= 1 % ({steps // 100})  "
        f"{ok(r['overruns'] <= steps / 100)}",
        f"{'faults':<30}{r['faults']:>10d}  0  {ok(r['faults'] == 0)}",
        f"{'CPU holds (car stood)':<30}{r['cpu_holds']:>10d}",
        f"{'perception p50 [ms]':<30}{_f(r['perception_ms_p50']):>10}",
        f"{'perception p99 [ms]':<30}{_f(p99):>10}  <= {0.4 * period:.0f}  "
        f"{'-' if p99 is None else ok(p99 <= 0.4 * period)}",
        f"{'step CPU p50 [ms]':<30}{_f(r['step_cpu_ms_p50']):>10}",
        f"{'step CPU p99 [ms]':<30}{_f(r['step_cpu_ms_p99']):>10}",
        f"{'API p99 [ms]':<30}{_f(r['api_p99_ms']):>10}  <= 50  "
        f"{ok((r['api_p99_ms'] or math.inf) <= 50)}",
        f"{'loop jitter p99 [ms]':<30}{_f(r['jitter_p99_ms']):>10}",
        f"{'landmarks mapped':<30}{r['landmarks_mapped']:>10d}  all {r['_landmarks_true']}  "
        f"{ok(r['landmarks_mapped'] >= r['_landmarks_true'])}",
        f"{'laps':<30}{r['laps']:>10.2f}",
        f"{'semi-major, lap 1 [m]':<30}{_f(r['semi_major_lap1_m'], '.3f'):>10}",
        f"{'semi-major, last lap [m]':<30}{_f(r['semi_major_last_m'], '.3f'):>10}",
        f"{'landmark error mean [m]':<30}{_f(r['landmark_error_mean_m'], '.3f'):>10}",
        "",
        f"step CPU: {r['_cpu_source']}; step wall time p50 {_f(r['_step_ms_p50'])} ms, "
        f"p99 {_f(r['_step_ms_p99'])} ms; lateness seen for {r['_steps_seen']} steps",
        f"mean stage times of the last 240 steps [ms]: {stages}",
        f"API p50 {_f(r['_api_p50_ms'])} ms, {r['_api_errors']} errors, "
        f"{r['_api_skipped']} skipped; viewers: {r['_viewer_msgs']} frames, "
        f"{r['_viewer_kib_s']:.1f} KiB/s, {r['_viewer_bad']} malformed",
        f"service at the end: mode {r['_mode']}, fault {r['_fault']}",
    ]
    lines += [f"fault: {f}" for f in r["_fault_list"][:5]]
    if r["_viewer_errors"]:
        lines.append(f"viewer errors: {r['_viewer_errors'][:3]}")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="minutes of driving (default 10)")
    ap.add_argument("--viewers", type=int, default=2, help="viser websocket clients")
    ap.add_argument("--rate", type=float, default=10.0, help="API requests per second")
    ap.add_argument("--share", type=int, default=0, help="pi-core's K (default: its calibration)")
    ap.add_argument(
        "--cpu", type=int, default=None, help="the core pi-core pins to (two runs side by side)"
    )
    ap.add_argument("--pi-core", type=Path, default=PI_CORE, help="the pi-core tool")
    ap.add_argument(
        "--json", action="store_true", help="print one JSON object (the table on stderr)"
    )
    args = ap.parse_args()
    if not (0 < args.minutes <= 60 and 0 <= args.viewers <= 20 and 0 < args.rate <= 100):
        ap.error("keep it bounded: minutes 0..60, viewers 0..20, rate 0..100 per s")
    if args.share < 0:
        ap.error("--share is pi-core's K, a whole number >= 1 (or 0 for its calibration)")
    if not args.pi_core.is_file():
        ap.error(f"pi-core not found at {args.pi_core}: give its path with --pi-core")
    result = asyncio.run(run(args))
    emit(result, table(result), args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
