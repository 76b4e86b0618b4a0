"""Publishing's CPU per step, on the loop's thread and on the publishing threads.

Builds the app as ``picar-slam serve`` does (the ASGI app's lifespan: the service, the viser view
and the API's prerender, each registered as the service registers them) around the simulated
car with a fast clock and the direct sensor, drives the circle until the map has formed, then
runs ``--steps`` steps by hand while a reader polls ``/api/state`` and ``/api/status`` once per
step (so the prerender stays on). Per step it takes the CPU time (``CLOCK_THREAD_CPUTIME``, so a
busy machine does not inflate it) of:

- the loop's thread: building the published state and each publisher's ``publish`` call;
- every other thread of the process whose name says it publishes (``*publish*``,
  ``*prerender*``): the work moved off the loop's thread.

    .venv/bin/python benchmarks/publish.py [--steps 200] [--json]

Goal (issue 9): publishing's mean per step on the loop's thread much lower than before.
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import tempfile
import threading
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from server.api import create_app  # noqa: E402
from server.config import ServiceConfig, with_overrides  # noqa: E402
from server.service import Service, build_service  # noqa: E402
from tests.simparts import sim_clock  # noqa: E402

WARMUP_STEPS = 120  # the circle passes most landmarks: the map has formed
PUBLISHING_THREADS = ("publish",)  # server.service.PUBLISH_THREAD (none before issue 9)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _thread_cpu(names: tuple[str, ...]) -> float:
    """CPU seconds so far of the live threads whose name contains one of ``names``."""
    total = 0.0
    for t in threading.enumerate():
        if t.ident is not None and any(n in t.name for n in names):
            total += time.clock_gettime(time.pthread_getcpuclockid(t.ident))
    return total


def _timed(f: Callable[..., Any], into: list[float]) -> Callable[..., Any]:
    def wrapper(*a: Any, **k: Any) -> Any:
        t = time.thread_time()
        try:
            return f(*a, **k)
        finally:
            into.append(time.thread_time() - t)

    return wrapper


def _name(publisher: Any) -> str:
    targets = getattr(publisher, "targets", None)  # an OffThread hands over to its targets
    if targets is not None:
        return f"hand-over to {', '.join(type(t).__name__ for t in targets)}"
    return type(publisher).__name__


def measure(steps: int) -> dict[str, Any]:
    tmp = Path(tempfile.mkdtemp(prefix="picar-publish-"))
    cfg = with_overrides(
        ServiceConfig(),
        car={"kind": "sim", "sensor": "direct", "realtime": False},
        record={"enabled": False},
        service={
            "token": "publish-benchmark-token-0123",
            "token_file": str(tmp / "token"),
            "viser_port": _free_port(),
        },
    )
    built: list[Service] = []

    def make_service() -> Service:  # the app builds the service; the benchmark keeps a handle on it
        built.append(build_service(cfg))
        return built[0]

    app = create_app(make_service, run_loop=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from fastapi.testclient import TestClient
    with TestClient(app) as client:
        svc = built[0]
        svc.loop.start_circle()
        for _ in range(WARMUP_STEPS):
            sim_clock(svc.car).advance(svc.config.loop.period_s)
            svc.loop.step_once()
        build: list[float] = []
        per_publisher: dict[str, list[float]] = {}
        svc.loop._build_state = _timed(svc.loop._build_state, build)  # type: ignore[method-assign]
        for p in svc.loop.publishers:
            times = per_publisher.setdefault(_name(p), [])
            p.publish = _timed(p.publish, times)  # type: ignore[method-assign]
        off0 = _thread_cpu(PUBLISHING_THREADS)
        for _ in range(steps):
            sim_clock(svc.car).advance(svc.config.loop.period_s)
            svc.loop.step_once()
            client.get("/api/status")
            client.get("/api/state")
        time.sleep(0.5)  # the last hand-overs finish
        off = (_thread_cpu(PUBLISHING_THREADS) - off0) / steps
        landmarks = len(svc.loop.latest.landmarks)
    pubs = {k: float(np.mean(v[-steps:]) * 1e3) for k, v in per_publisher.items()}
    on_loop = float(np.mean(build[-steps:]) * 1e3) + sum(pubs.values())
    return {
        "steps": steps,
        "landmarks": landmarks,
        "loop_thread_ms": on_loop,
        "build_state_ms": float(np.mean(build[-steps:]) * 1e3),
        "off_loop_ms": off * 1e3,
        "_publishers_ms": pubs,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=200, help="steps measured (default 200)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args()
    if not 10 <= args.steps <= 5000:
        ap.error("--steps: 10..5000")
    r = measure(args.steps)
    if args.json:
        print(json.dumps({k: v for k, v in r.items() if not k.startswith("_")}))
        return 0
    print(f"publishing CPU per step, {r['steps']} steps, {r['landmarks']} landmarks mapped")
    print(f"{'on the loop thread [ms]':<34}{r['loop_thread_ms']:>8.2f}")
    print(f"{'  of which building the state':<34}{r['build_state_ms']:>8.2f}")
    for name, ms in r["_publishers_ms"].items():
        print(f"{'  ' + name:<34}{ms:>8.2f}")
    print(f"{'on the publishing threads [ms]':<34}{r['off_loop_ms']:>8.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
