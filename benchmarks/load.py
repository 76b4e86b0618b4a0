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
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import websockets

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "load-benchmark-token-0123456789"
MAX_IN_FLIGHT = 32


def free_port(avoid: set[int]) -> int:
    while True:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = int(s.getsockname()[1])
        if port not in avoid:
            return port


def start_service(tmp: Path, sensor: str) -> tuple[subprocess.Popen[bytes], int, int, Path]:
    port = free_port(set())
    viser_port = free_port({port, port + 1})
    cfg = tmp / "picar.toml"
    cfg.write_text(
        f'[service]\ntoken = "{TOKEN}"\ntoken_file = "{tmp / "token"}"\n'
        f'[car]\nkind = "sim"\nsensor = "{sensor}"\n'
    )
    log = tmp / "serve.log"
    env = {**os.environ, "HOME": str(tmp), "OPENBLAS_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "serve", "--config", str(cfg), "--sim", "--circle"]
        + ["--no-record", "--port", str(port), "--viser-port", str(viser_port)],
        cwd=ROOT,
        env=env,
        stdout=log.open("w"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    return proc, port, viser_port, log


def stop_service(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process and its descendants (all threads; the perception process
    pool does the vision work), from /proc/*/stat."""
    parent: dict[int, int] = {}
    ticks: dict[int, int] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:  # gone meanwhile
            continue
        fields = text[text.rindex(")") + 2 :].split()
        p = int(stat.parent.name)
        parent[p], ticks[p] = int(fields[1]), int(fields[11]) + int(fields[12])
    tree = {pid}
    while grown := {p for p, pp in parent.items() if pp in tree} - tree:
        tree |= grown
    return sum(ticks.get(p, 0) for p in tree) / os.sysconf("SC_CLK_TCK")


@dataclass
class Viewer:
    messages: int = 0
    bytes: int = 0
    bad_frames: int = 0
    connected: bool = False
    error: str | None = None


@dataclass
class Api:
    latencies: list[float] = field(default_factory=list)
    errors: int = 0
    skipped: int = 0
    sent: int = 0


async def viewer(url: str, v: Viewer, until: float) -> None:
    import viser

    try:
        async with websockets.connect(
            url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None, compression=None
        ) as ws:
            v.connected = True
            while time.monotonic() < until:
                try:
                    raw = await asyncio.wait_for(
                        ws.recv(), timeout=max(0.05, until - time.monotonic())
                    )
                except TimeoutError:
                    break
                if isinstance(raw, str) or len(raw) < 16:
                    v.bad_frames += 1
                    continue
                zlen = int.from_bytes(raw[8:16], "little")
                if 16 + zlen > len(raw):
                    v.bad_frames += 1
                v.messages += 1
                v.bytes += len(raw)
    except Exception as exc:  # a viewer that cannot connect is a result, not a crash
        v.error = f"{type(exc).__name__}: {exc}"


async def api_load(base: str, rate: float, t0: float, until: float, api: Api) -> None:
    paths = ["/api/status", "/api/state"]
    limits = httpx.Limits(max_connections=MAX_IN_FLIGHT, max_keepalive_connections=MAX_IN_FLIGHT)
    in_flight = 0
    tasks: set[asyncio.Task[None]] = set()
    async with httpx.AsyncClient(base_url=base, limits=limits, timeout=10.0) as client:

        async def one(path: str) -> None:
            nonlocal in_flight
            in_flight += 1
            start = time.perf_counter()
            try:
                r = await client.get(path)
                r.raise_for_status()
                r.read()
                api.latencies.append(time.perf_counter() - start)
            except Exception:
                api.errors += 1
            finally:
                in_flight -= 1

        k = 0
        while True:
            slot = t0 + k / rate
            if slot >= until:
                break
            delay = slot - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            if in_flight >= MAX_IN_FLIGHT:
                api.skipped += 1
            else:
                api.sent += 1
                task = asyncio.create_task(one(paths[k % 2]))
                tasks.add(task)
                task.add_done_callback(tasks.discard)
            k += 1
        if tasks:
            await asyncio.wait(tasks, timeout=10.0)


async def poll_health(base: str, until: float, steps: dict[int, dict[str, float]]) -> None:
    async with httpx.AsyncClient(base_url=base, timeout=10.0) as client:
        while True:
            r = await client.get("/api/status")
            for p in r.json()["health"]["chart"]:
                steps[int(p["i"])] = p
            if time.monotonic() >= until:
                return
            await asyncio.sleep(min(5.0, max(0.0, until - time.monotonic())))


async def run(args: argparse.Namespace) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="picar-load-") as d:
        proc, port, viser_port, log = start_service(Path(d), args.sensor)
        base = f"http://127.0.0.1:{port}"
        try:
            async with httpx.AsyncClient(base_url=base, timeout=2.0) as client:
                end = time.monotonic() + 60
                while True:
                    if proc.poll() is not None:
                        raise RuntimeError(f"the service exited:\n{log.read_text()[-3000:]}")
                    with contextlib.suppress(httpx.HTTPError):
                        cfg = (await client.get("/api/config")).json()
                        break
                    if time.monotonic() > end:
                        raise RuntimeError("the service did not start within 60 s")
                    await asyncio.sleep(0.2)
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
        "viewers": sum(1 for v in viewers if v.connected and v.error is None and v.messages > 0),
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
        "_viewer_msgs": sum(v.messages for v in viewers),
        "_viewer_kib_s": sum(v.bytes for v in viewers) / 1024 / (args.warmup + args.duration),
        "_viewer_bad": sum(v.bad_frames for v in viewers),
        "_viewer_errors": [v.error for v in viewers if v.error],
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
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args()
    if not (0 < args.duration <= 600 and 0 <= args.viewers <= 50 and 0 < args.rate <= 200):
        ap.error("keep it bounded: duration 0..600 s, viewers 0..50, rate 0..200 per s")
    result = asyncio.run(run(args))
    if args.json:
        print(json.dumps({k: v for k, v in result.items() if not k.startswith("_")}))
    else:
        print(table(result, args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
