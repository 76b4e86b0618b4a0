"""What the service benchmarks (``load.py``, ``pi_class.py``) share: starting the real service in
a subprocess on free loopback ports (optionally under a wrapper such as ``pi-core``), viser
viewers that read the scene as viser's web client does, open-loop API clients, the loop's health
polled from ``/api/status`` and the CPU time of the service's process tree.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import websockets
from websockets.typing import Subprotocol

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "load-benchmark-token-0123456789"
MAX_IN_FLIGHT = 32
API_PATHS = ("/api/status", "/api/state")
HEALTH_POLL_S = 5.0  # the chart holds the last 60 steps (30 s): 5 s polls miss none

OnResponse = Callable[[str, bytes], None]


def free_port(avoid: set[int]) -> int:
    while True:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = int(s.getsockname()[1])
        if port not in avoid:
            return port


def start_service(
    tmp: Path, sensor: str, wrapper: Sequence[str] = ()
) -> tuple[subprocess.Popen[bytes], int, Path]:
    """``picar-slam serve --sim --circle --no-record`` on free ports, its output in ``serve.log``
    (``wrapper``'s too: pi-core prints its share there). Returns the process, API port and log."""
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
        [*wrapper, sys.executable, "-m", "server.cli", "serve", "--config", str(cfg)]
        + ["--sim", "--circle", "--no-record", "--port", str(port)]
        + ["--viser-port", str(viser_port)],
        cwd=ROOT,
        env=env,
        stdout=log.open("w"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    return proc, port, log


def stop_service(proc: subprocess.Popen[bytes]) -> None:
    """Ctrl-C (the service stops its motors and children; pi-core passes it on), then kill the
    process group that is left."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)


async def wait_for_config(
    base: str, proc: subprocess.Popen[bytes], log: Path, timeout_s: float
) -> dict[str, Any]:
    """``/api/config`` once the service answers; a clear error when it exits or never answers."""
    async with httpx.AsyncClient(base_url=base, timeout=2.0) as client:
        end = time.monotonic() + timeout_s
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"the service exited:\n{log.read_text()[-3000:]}")
            with contextlib.suppress(httpx.HTTPError):
                return dict((await client.get("/api/config")).json())
            if time.monotonic() > end:
                raise RuntimeError(f"the service did not start within {timeout_s:.0f} s")
            await asyncio.sleep(0.2)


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
    """One websocket client as viser's web client connects (subprotocol ``viser-v<version>``),
    reading scene messages until ``until``; each frame's header is checked:
    ``[8 B inner size][8 B zstd size][zstd msgpack][binary buffers]``."""
    import viser

    try:
        async with websockets.connect(
            url,
            subprotocols=[Subprotocol(f"viser-v{viser.__version__}")],
            max_size=None,
            compression=None,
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


async def api_load(
    base: str,
    rate: float,
    t0: float,
    until: float,
    api: Api,
    on_response: OnResponse | None = None,
) -> None:
    """``rate`` requests per second, open loop on a fixed schedule (GET /api/status and
    /api/state alternately, keep-alive, at most 32 in flight; a request whose slot comes while
    32 are pending is counted as skipped), each one timed; ``on_response(path, body)`` sees
    every answered body (after its time is taken)."""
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
                body = r.read()
                api.latencies.append(time.perf_counter() - start)
            except Exception:
                api.errors += 1
                return
            finally:
                in_flight -= 1
            if on_response is not None:
                on_response(path, body)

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
                task = asyncio.create_task(one(API_PATHS[k % 2]))
                tasks.add(task)
                task.add_done_callback(tasks.discard)
            k += 1
        if tasks:
            await asyncio.wait(tasks, timeout=10.0)


async def poll_health(
    base: str,
    until: float,
    steps: dict[int, dict[str, float]],
    on_status: Callable[[dict[str, Any]], None] | None = None,
    every_s: float = HEALTH_POLL_S,
) -> None:
    """Merge ``/api/status`` health's chart (the last 60 steps) into ``steps`` by step index,
    every ``every_s`` until ``until``; ``on_status`` sees each whole status."""
    async with httpx.AsyncClient(base_url=base, timeout=10.0) as client:
        while True:
            status = (await client.get("/api/status")).json()
            for p in status["health"]["chart"]:
                steps[int(p["i"])] = p
            if on_status is not None:
                on_status(status)
            if time.monotonic() >= until:
                return
            await asyncio.sleep(min(every_s, max(0.0, until - time.monotonic())))


def viewer_summary(viewers: list[Viewer], seconds: float) -> dict[str, Any]:
    """How many viewers read scene messages, and what they received in all."""
    return {
        "viewers": sum(1 for v in viewers if v.connected and v.error is None and v.messages > 0),
        "_viewer_msgs": sum(v.messages for v in viewers),
        "_viewer_kib_s": sum(v.bytes for v in viewers) / 1024 / max(seconds, 1e-9),
        "_viewer_bad": sum(v.bad_frames for v in viewers),
        "_viewer_errors": [v.error for v in viewers if v.error],
    }
