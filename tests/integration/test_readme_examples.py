"""The README's example requests, run as written against the running service.

``picar-slam serve --sim --circle`` starts in a fresh home directory (its token is generated
into ``~/.config/picar-slam/token``, where the README's ``TOKEN=$(cat ...)`` reads it; a
``picar.toml`` there picks the simulated car's direct range-bearing sensor, so the map forms in
a lap without rendering). Once the circle has mapped every landmark of the default world, every
``sh`` code block of the README that makes a request to the API (it names ``/api/``) runs in
bash, in the README's order, with the one substitution the README documents: the port
``8000`` becomes the test's free port. ``curl`` is wrapped so that each request must answer
2xx (``--fail-with-body``) and its status is seen.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
BLOCK_RE = re.compile(r"^```(?:sh|bash|shell)\n(.*?)^```", re.M | re.S)
PORT_RE = re.compile(r"\b(localhost|127\.0\.0\.1):8000\b")  # the README's documented port
START_S = 120.0
MAP_S = 150.0
# every request prints its status on a line of its own; a failing one stops the block
CURL_WRAPPER = """
curl() { command curl -sS --fail-with-body -w '\\nHTTP %{http_code}\\n' "$@"; }
set -e
"""

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(shutil.which("curl") is None, reason="the README's examples use curl"),
]


def api_blocks(text: str) -> list[str]:
    """The README's shell code blocks that talk to the API, in order."""
    return [b for b in BLOCK_RE.findall(text) if "/api/" in b]


def test_the_readme_has_api_examples_on_the_documented_port() -> None:
    blocks = api_blocks(README.read_text(encoding="utf-8"))
    assert blocks, "the README's REST API section lost its examples"
    for b in blocks:  # the port is the one substitution: each request must name it
        for request in re.findall(r"curl [^\n]*", b):
            assert PORT_RE.search(request), f"a README example without localhost:8000: {request}"


def _free_port(avoid: set[int]) -> int:
    while True:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = int(s.getsockname()[1])
        if port not in avoid:
            return port


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[int, Path]]:
    home = tmp_path_factory.mktemp("home")
    conf = home / ".config" / "picar-slam"
    conf.mkdir(parents=True)
    (conf / "picar.toml").write_text('[car]\nkind = "sim"\nsensor = "direct"\n')
    port = _free_port(set())
    viser = _free_port({port, port + 1})
    env = {k: v for k, v in os.environ.items() if not k.startswith("XDG_")}
    env |= {"HOME": str(home), "OPENBLAS_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    log = home / "serve.log"
    proc = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "serve", "--sim", "--circle", "--no-record"]
        + ["--port", str(port), "--viser-port", str(viser)],
        cwd=home,
        env=env,
        stdout=log.open("w"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    try:
        _wait_for_map(port, proc, log)
        yield port, home
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(5)


def _wait_for_map(port: int, proc: subprocess.Popen[bytes], log: Path) -> None:
    """Until the service answers and its circle has mapped every landmark of the world."""
    base = f"http://127.0.0.1:{port}"
    end = time.monotonic() + START_S + MAP_S
    while time.monotonic() < end:
        if proc.poll() is not None:
            pytest.fail(f"the service exited:\n{log.read_text()[-3000:]}")
        try:
            s = httpx.get(f"{base}/api/state", timeout=5.0).json()
        except httpx.HTTPError:
            time.sleep(0.5)
            continue
        if s["truth"] and len(s["landmarks"]) >= len(s["truth"]["landmarks"]):
            return
        time.sleep(1.0)
    pytest.fail(f"the map did not form in time:\n{log.read_text()[-2000:]}")


def test_every_readme_api_example_runs_as_written(service: tuple[int, Path]) -> None:
    port, home = service
    blocks = api_blocks(README.read_text(encoding="utf-8"))
    env = {k: v for k, v in os.environ.items() if not k.startswith("XDG_")} | {"HOME": str(home)}
    # one terminal session, as a reader types them: a block's variables hold in the next
    script = CURL_WRAPPER + "\n".join(PORT_RE.sub(f"\\1:{port}", b) for b in blocks)
    r = subprocess.run(["bash", "-c", script], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, f"a README example failed:\n{r.stdout}\n{r.stderr}"
    statuses = re.findall(r"^HTTP (\d{3})$", r.stdout, re.M)
    expected = sum(len(re.findall(r"^\s*curl ", b, re.M)) for b in blocks)
    assert len(statuses) == expected >= 3 and all(s.startswith("2") for s in statuses), r.stdout
    for body in re.split(r"^HTTP \d{3}$", r.stdout, flags=re.M)[:-1]:
        json.loads(body)  # every answer is the JSON the README promises
