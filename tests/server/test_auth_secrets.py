"""The token stays a secret: its file is private on every start and no log line shows it."""

from __future__ import annotations

import logging
import socket
import stat
import threading
import time
import urllib.request
from pathlib import Path

import pytest
import uvicorn

from server.api import create_app
from server.auth import load_or_create_token, redact_token
from tests.server.conftest import no_service

SECRET = "s3cret-token-0123456789"


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o666, 0o604])
def test_an_open_token_file_is_made_private_on_start(tmp_path: Path, mode: int) -> None:
    f = tmp_path / "token"
    f.write_text(SECRET + "\n")
    f.chmod(mode)
    assert load_or_create_token(None, f) == SECRET
    assert stat.S_IMODE(f.stat().st_mode) == 0o600
    f.chmod(mode)  # every start, not only the first
    load_or_create_token(None, f)
    assert stat.S_IMODE(f.stat().st_mode) == 0o600


def test_a_new_token_file_is_private(tmp_path: Path) -> None:
    f = tmp_path / "sub" / "token"
    load_or_create_token(None, f)
    assert stat.S_IMODE(f.stat().st_mode) == 0o600


@pytest.mark.parametrize(
    ("line", "expected"),
    [
        ("GET /?token=abc HTTP/1.1", "GET /?token=REDACTED HTTP/1.1"),
        ("/api/camera.jpg?x=1&token=abc&y=2", "/api/camera.jpg?x=1&token=REDACTED&y=2"),
        ("/a?TOKEN=abc", "/a?TOKEN=REDACTED"),
        ("/a?tokens=abc", "/a?tokens=abc"),  # another parameter
    ],
)
def test_redact_token(line: str, expected: str) -> None:
    assert redact_token(line) == expected


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class _Lines(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(self.format(record))


def test_a_token_in_the_url_never_reaches_uvicorns_access_log() -> None:
    app = create_app(no_service, with_viser=False, run_loop=False)
    port = _free_port()
    # configured as `picar-slam serve` does: uvicorn's own logging config, after create_app
    config = uvicorn.Config(app, host="127.0.0.1", port=port, lifespan="off", log_level="info")
    lines = _Lines()
    logging.getLogger("uvicorn.access").addHandler(lines)
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 10
        while not server.started and time.monotonic() < deadline:
            time.sleep(0.02)
        url = f"http://127.0.0.1:{port}/openapi.json?token={SECRET}"
        with urllib.request.urlopen(url, timeout=5) as r:
            assert r.status == 200
        while not lines.lines and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        server.should_exit = True
        thread.join(10)
        logging.getLogger("uvicorn.access").removeHandler(lines)
    assert any("/openapi.json?token=REDACTED" in line for line in lines.lines), lines.lines
    assert not any(SECRET in line for line in lines.lines), lines.lines
