"""Load on the running service: does the 0.5 s loop keep time with viewers and API clients?

Starts the real service (``picar-slam serve --sim --circle --no-record``: the simulated car in
real time, driving its circle, with the rendered camera and the real vision pipeline by default,
``--sensor direct`` for the simulator's direct range-bearing sensor) in a subprocess on free
loopback ports, then for ``--duration`` seconds:

- ``--viewers`` websocket clients connect to the viser port exactly as viser's web client does
  (subprotocol ``viser-v<version>``) and keep reading the scene messages (each frame's header is
  checked: ``[8 B inner size][8 B zstd size][zstd msgpack][binary buffers]``);
- API clients send ``--rate`` requests per second, open loop on a fixed schedule (GET
  /api/status and /api/state alternately, keep-alive, at most 32 in flight; a request whose slot
  comes while 32 are pending is counted as skipped), and time each one.

Loop figures come from the loop itself: each step's start lateness (the time from its deadline
to its start) from ``/api/status`` health (its chart of the last 60 steps, polled every 5 s and
merged by step index), overruns as the difference of the counter over the run, CPU per step as
the CPU time of the service and its child processes (``/proc/*/stat`` utime + stime: loop, API,
viser, the perception process and all) over the run divided by the steps run.

    .venv/bin/python benchmarks/load.py [--duration 30] [--viewers 10] [--rate 50]
        [--sensor camera|direct] [--json]

Goal (issue 6): jitter p99 <= 20 ms, no overrun, API p99 <= 20 ms.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from report import emit
from service_load import (
    MAX_IN_FLIGHT,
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


async def run(args: argparse.Namespace) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="picar-load-") as d:
        proc, port, log = start_service(Path(d), args.sensor)
        base = f"http://127.0.0.1:{port}"
        try:
            cfg = await wait_for_config(base, proc, log, timeout_s=60.0)
            ws_url = f"ws://127.0.0.1:{cfg['viser_port']}"
            viewers = [Viewer() for _ in range(args.viewers)]
            t_conn = time.monotonic()
            run_until = t_conn + args.warmup + args.duration
            vtasks = [asyncio.create_task(viewer(ws_url, v, run_until)) for v in viewers]
            await asyncio.sleep(args.warmup)  # viewers connect and take their backlog

            async with httpx.AsyncClient(base_url=base, timeout=10.0) as client:
                status0 = (await client.get("/api/status")).json()
            cpu0 = cpu_seconds(proc.pid)
            t0 = time.monotonic()
            until = t0 + args.duration
            api = Api()
            chart: dict[int, dict[str, float]] = {}
            await asyncio.gather(
                api_load(base, args.rate, t0, until, api), poll_health(base, until, chart)
            )
            cpu1 = cpu_seconds(proc.pid)
            async with httpx.AsyncClient(base_url=base, timeout=10.0) as client:
                status1 = (await client.get("/api/status")).json()
            await asyncio.gather(*vtasks)
        finally:
            stop_service(proc)

    h0, h1 = status0["health"], status1["health"]
    first, last = int(status0["step"]), int(status1["step"])
    run_steps = [chart[i] for i in sorted(chart) if first < i <= last]
    late = np.array([p["late_ms"] for p in run_steps])
    step_ms = np.array([p["step_ms"] for p in run_steps])
    n_steps = max(1, last - first)
    lat = np.array(api.latencies) * 1e3
    return {
        "jitter_p50_ms": float(np.percentile(late, 50)) if late.size else float("nan"),
        "jitter_p99_ms": float(np.percentile(late, 99)) if late.size else float("nan"),
        "overruns": int(h1["overruns"]) - int(h0["overruns"]),
        "api_p50_ms": float(np.percentile(lat, 50)) if lat.size else float("nan"),
        "api_p99_ms": float(np.percentile(lat, 99)) if lat.size else float("nan"),
        "cpu_ms_per_step": (cpu1 - cpu0) * 1e3 / n_steps,
        **viewer_summary(viewers, args.warmup + args.duration),
        "requests_per_s": len(api.latencies) / args.duration,
        # for the table only
        "_steps": last - first,
        "_steps_seen": len(run_steps),
        "_expected_steps": args.duration / float(cfg["period_s"]),
        "_step_ms_p50": float(np.percentile(step_ms, 50)) if step_ms.size else float("nan"),
        "_step_ms_max": float(step_ms.max()) if step_ms.size else float("nan"),
        "_stage_ms": h1["stage_ms"],
        "_api_p90_ms": float(np.percentile(lat, 90)) if lat.size else float("nan"),
        "_api_max_ms": float(lat.max()) if lat.size else float("nan"),
        "_jitter_max_ms": float(late.max()) if late.size else float("nan"),
        "_late_over_20": int(np.count_nonzero(late > 20.0)),
        "_api_errors": api.errors,
        "_api_skipped": api.skipped,
        "_api_sent": api.sent,
        "_fault": status1["fault"],
        "_mode": status1["mode"],
        "_loadavg": os.getloadavg(),
        "_sensor": args.sensor,
    }


def table(r: dict[str, Any], args: argparse.Namespace) -> str:
    ok = lambda good: "ok" if good else "MISSED"  # noqa: E731
    stages = ", ".join(f"{k} {v:.1f}" for k, v in r["_stage_ms"].items())
    lines = [
        f"service load: {args.duration:.0f} s, sensor {r['_sensor']}, {r['viewers']} of "
        f"{args.viewers} viewers reading, {r['requests_per_s']:.1f} API requests/s answered",
        f"machine load average {r['_loadavg'][0]:.1f} / {r['_loadavg'][1]:.1f} (1 / 5 min), "
        f"{os.cpu_count()} cores",
        "",
        f"{'figure':<28}{'value':>12}  goal",
        f"{'loop jitter p50 [ms]':<28}{r['jitter_p50_ms']:>12.2f}",
        f"{'loop jitter p99 [ms]':<28}{r['jitter_p99_ms']:>12.2f}  <= 20  "
        f"{ok(r['jitter_p99_ms'] <= 20)}",
        f"{'overruns':<28}{r['overruns']:>12d}  0  {ok(r['overruns'] == 0)}",
        f"{'API latency p50 [ms]':<28}{r['api_p50_ms']:>12.2f}",
        f"{'API latency p99 [ms]':<28}{r['api_p99_ms']:>12.2f}  <= 20  {ok(r['api_p99_ms'] <= 20)}",
        f"{'CPU per step [ms]':<28}{r['cpu_ms_per_step']:>12.1f}  (service + children)",
        "",
        f"steps {r['_steps']} (expected {r['_expected_steps']:.0f}), lateness seen for "
        f"{r['_steps_seen']}; step time p50 {r['_step_ms_p50']:.1f} ms, max "
        f"{r['_step_ms_max']:.1f} ms",
        f"mean stage times [ms]: {stages}",
        f"API latency p90 {r['_api_p90_ms']:.1f} ms, max {r['_api_max_ms']:.1f} ms; loop "
        f"lateness max {r['_jitter_max_ms']:.1f} ms, {r['_late_over_20']} steps started over 20 ms "
        "late (with 60 steps, p99 is about the worst step)",
        f"API: {r['_api_sent']} sent, {r['_api_errors']} errors, {r['_api_skipped']} skipped "
        f"(over {MAX_IN_FLIGHT} in flight)",
        f"viewers: {r['_viewer_msgs']} websocket frames, {r['_viewer_kib_s']:.1f} KiB/s in all, "
        f"{r['_viewer_bad']} malformed",
        f"service at the end: mode {r['_mode']}, fault {r['_fault']}",
    ]
    if r["_viewer_errors"]:
        lines.append(f"viewer errors: {r['_viewer_errors'][:3]}")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=30.0, help="seconds of load (default 30)")
    ap.add_argument("--viewers", type=int, default=10, help="viser websocket clients")
    ap.add_argument("--rate", type=float, default=50.0, help="API requests per second")
    ap.add_argument("--sensor", choices=["camera", "direct"], default="camera")
    ap.add_argument("--warmup", type=float, default=5.0, help="seconds before measuring")
    ap.add_argument(
        "--json", action="store_true", help="print one JSON object (the table on stderr)"
    )
    args = ap.parse_args()
    if not (0 < args.duration <= 600 and 0 <= args.viewers <= 50 and 0 < args.rate <= 200):
        ap.error("keep it bounded: duration 0..600 s, viewers 0..50, rate 0..200 per s")
    result = asyncio.run(run(args))
    emit(result, table(result, args), args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
