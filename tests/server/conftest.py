"""Shared fixtures of the server tests: the ASGI app around a service on the simulated car with a
fast (simulated) clock, stepped by hand so every test is deterministic."""

from __future__ import annotations

import contextlib
import importlib
import sys
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

with warnings.catch_warnings():  # starlette nags about httpx vs httpx2; the client works
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

from server.api import create_app
from server.config import ServiceConfig, with_overrides
from server.service import Service, build_service
from tests.simparts import sim_clock, sim_truth

TOKEN = "test-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@dataclass
class Harness:
    """A TestClient on the app plus the service behind it (the loop is stepped by hand)."""

    client: TestClient
    svc: Service
    token: str = TOKEN
    steps: int = 0
    log: list[Any] = field(default_factory=list)

    def step(self, n: int = 1, dt: float | None = None) -> Any:
        """Advance the simulated clock by one period and run one loop step, ``n`` times."""
        period = self.svc.config.loop.period_s if dt is None else dt
        state = None
        for _ in range(n):
            sim_clock(self.svc.car).advance(period)
            state = self.svc.loop.step_once()
            self.steps += 1
        return state

    def true_pose(self) -> np.ndarray:
        return np.asarray(sim_truth(self.svc.car).true_pose(), dtype=float)

    def get(self, path: str, **kw: Any) -> Any:
        return self.client.get(path, **kw)

    def post(self, path: str, auth: bool = True, **kw: Any) -> Any:
        headers = dict(kw.pop("headers", {}))
        if auth:
            headers.update(AUTH)
        return self.client.post(path, headers=headers, **kw)


def no_service() -> Service:
    """The service factory of an app whose lifespan never runs (its OpenAPI spec, its
    middleware): building a service there is a test's mistake."""
    raise AssertionError("this app's lifespan is not run: no service is built")


def service_config(tmp_path: Path, sensor: str = "direct", **service: Any) -> ServiceConfig:
    return with_overrides(
        ServiceConfig(),
        car={"kind": "sim", "sensor": sensor, "realtime": False},
        record={"enabled": False},
        service={
            "token": TOKEN,
            "token_file": str(tmp_path / "token"),
            "allowed_hosts": ["testserver"],  # the TestClient's Host
            **service,
        },
    )


@pytest.fixture
def make_harness(tmp_path: Path) -> Iterator[Callable[..., Harness]]:
    """``make_harness(sensor="direct", auth_read=False)`` -> a running :class:`Harness`."""
    opened: list[TestClient] = []

    def make(sensor: str = "direct", **service: Any) -> Harness:
        cfg = service_config(tmp_path, sensor, **service)
        built: list[Service] = []

        def factory() -> Service:
            built.append(build_service(cfg))
            return built[0]

        app = create_app(factory, with_viser=False, run_loop=False)
        client = TestClient(app, raise_server_exceptions=False)
        client.__enter__()
        opened.append(client)
        return Harness(client, built[0])

    yield make
    for c in opened:
        c.__exit__(None, None, None)


@pytest.fixture
def h(make_harness: Callable[..., Harness]) -> Harness:
    """The default harness: direct sensor, token required for acting, reading open."""
    return make_harness()


BENCHMARKS = Path(__file__).resolve().parents[2] / "benchmarks"


@contextlib.contextmanager
def benchmark_module(name: str) -> Iterator[ModuleType]:
    """A script of benchmarks/ imported as a module (its neighbours, e.g. service_load, import
    too); sys.path is restored whole afterwards, since a child process spawned later inherits it
    and benchmarks/vision.py would then stand in for the vision package."""
    saved = list(sys.path)
    sys.path.insert(0, str(BENCHMARKS))
    try:
        yield importlib.import_module(name)
    finally:
        sys.path[:] = saved
