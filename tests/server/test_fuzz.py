"""A short, seeded schemathesis run against the live service (``benchmarks/fuzz.py``, which runs
the long one): every operation but the MJPEG stream, ``--checks all``, no failure of any check
and no server error."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import pytest

from tests.server.conftest import benchmark_module

ROOT = Path(__file__).resolve().parents[2]
BENCH = ROOT / "benchmarks"
OPERATIONS = 18  # every operation of the OpenAPI document but GET /api/camera.mjpeg


@pytest.fixture(scope="module")
def fuzz() -> Iterator[ModuleType]:
    with benchmark_module("fuzz") as module:
        yield module


def test_the_summary_counts_every_failure_and_each_server_error(fuzz) -> None:
    report = {
        "test_cases": {"generated": 40},
        "operations": {"tested": 3},
        "running_time": 1.0,
        "failures": [
            {"type": "ServerError", "count": 2},
            {"type": "RejectedPositiveData", "count": 1},
        ],
        "errors": [{"title": "Schema Error", "count": 1}],
    }
    log = 'INFO: 127.0.0.1:1 - "GET /api/state HTTP/1.1" 500 Internal Server Error\n'
    s = fuzz.summary(report, log)
    assert (s["cases"], s["failures"], s["server_errors"]) == (40, 4, 3)
    clean = fuzz.summary({**report, "failures": [], "errors": []}, "")
    assert (clean["failures"], clean["server_errors"]) == (0, 0)


def test_a_short_seeded_schemathesis_run_finds_nothing(tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, str(BENCH / "fuzz.py"), "--max-examples", "5", "--seed", "7"]
        + ["--json", "--keep", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
        check=False,
    )
    result = json.loads(out.stdout.strip().splitlines()[-1])
    detail = (tmp_path / "schemathesis.out").read_text()[-4000:]
    assert result["operations"] == OPERATIONS, detail
    assert result["cases"] >= 100, result
    assert result["failures"] == 0 and result["server_errors"] == 0, detail
