"""The wheel is the product: built from a copy of the sources, installed into a fresh venv
outside the checkout, ``picar-slam serve --sim`` serves the dashboard from the installed files.

Offline and fast: the wheel is built without build isolation (with the setuptools of the test
venv, which the ``test`` extra declares), installed with ``--no-deps``, and the fresh venv (made
without ``--system-site-packages``) borrows the already installed dependencies through a
``.pth`` line naming this venv's site-packages; a ``.pth`` line adds the folder only, not the
editable install's finder in it, so ``server`` and ``web`` come from the wheel alone.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import sysconfig
import time
import zipfile
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[2]
STARTUP_TIMEOUT_S = 45.0
CHROMIUM = Path("/usr/bin/chromium")  # Debian's (scripts/system-deps.sh --browser); optional here
TOKEN = "wheel-test-token-0123456789abcdef"
NOT_SOURCES = (".*", "tests", "build", "dist", "*.egg-info", "__pycache__", "runs")

pytestmark = pytest.mark.slow


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def run(*argv: str | Path, cwd: Path) -> str:
    done = subprocess.run(
        [str(a) for a in argv], cwd=cwd, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, f"{argv}:\n{done.stdout}\n{done.stderr}"
    return done.stdout


def build_and_install(tmp: Path) -> Path:
    """The fresh venv's interpreter, with the wheel installed in it."""
    src = tmp / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(*NOT_SOURCES))
    dist = tmp / "dist"
    pip = (sys.executable, "-m", "pip")
    run(*pip, "wheel", src, "--no-deps", "--no-build-isolation", "--no-index", "-w", dist, cwd=tmp)
    (wheel,) = dist.glob("picar_slam-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert {"web/index.html", "web/app.js", "web/style.css"} <= set(names)
    venv = tmp / "venv"
    run(sys.executable, "-m", "venv", "--without-pip", venv, cwd=tmp)
    python = venv / "bin" / "python"
    run(*pip, "--python", python, "install", "--no-deps", "--no-index", "-q", wheel, cwd=tmp)
    purelib = "import sysconfig; print(sysconfig.get_paths()['purelib'])"
    fresh_site = run(python, "-c", purelib, cwd=tmp)
    Path(fresh_site.strip(), "project-deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return python


def test_the_installed_wheel_serves_the_dashboard(tmp_path: Path) -> None:
    python = build_and_install(tmp_path)
    modules = "import server, web; print(server.__file__); print(web.__file__)"
    where = run(python, "-c", modules, cwd=tmp_path)
    for line in where.split():
        assert Path(line).is_relative_to(tmp_path / "venv"), where  # not the checkout's files
    home = tmp_path / "home"
    config = home / ".config" / "picar-slam" / "picar.toml"
    config.parent.mkdir(parents=True)
    config.write_text(
        f'[service]\ntoken = "{TOKEN}"\n[car]\nsensor = "direct"\n[loop]\noverrun_streak = 1000\n'
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith(("XDG_", "PYTHON"))}
    env |= {"HOME": str(home), "PYTHONUNBUFFERED": "1"}
    port, viser_port = free_port(), free_port()
    log = tmp_path / "serve.log"
    with log.open("w") as out:
        proc = subprocess.Popen(
            [
                python.parent / "picar-slam",
                "serve",
                "--sim",
                "--port",
                str(port),
                "--viser-port",
                str(viser_port),
                "--no-record",
            ],
            cwd=tmp_path,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    try:
        index = wait_for(f"http://127.0.0.1:{port}/", proc, log)
        assert "<title>picar-slam</title>" in index.text
        for name in ("app.js", "style.css"):
            got = httpx.get(f"http://127.0.0.1:{port}/web/{name}", timeout=10)
            assert got.status_code == 200 and got.content == (ROOT / "web" / name).read_bytes()
        assert f"config:      {config}" in log.read_text()  # found by itself, and said so
        if CHROMIUM.exists():
            errors = load_in_browser(f"http://127.0.0.1:{port}/?token={TOKEN}", tmp_path)
            assert errors == [], errors
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def wait_for(url: str, proc: subprocess.Popen[bytes], log: Path) -> httpx.Response:
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"serve exited with {proc.returncode}:\n{log.read_text()}")
        try:
            response = httpx.get(url, timeout=5)
        except httpx.TransportError:
            time.sleep(0.3)
            continue
        assert response.status_code == 200, response.text
        return response
    pytest.fail(f"serve did not answer within {STARTUP_TIMEOUT_S} s:\n{log.read_text()}")


def load_in_browser(url: str, tmp: Path) -> list[str]:
    """Load the dashboard in headless Chromium until its script has shown the car's mode; the
    page's script errors and its failed requests."""
    os.environ.setdefault("PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD", "1")
    from playwright.sync_api import Response, sync_playwright

    problems: list[str] = []
    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            str(tmp / "chromium-profile"),
            executable_path=str(CHROMIUM),
            headless=True,
            args=["--no-sandbox", "--disable-background-networking", "--no-first-run"],
        )
        try:
            page = ctx.new_page()

            def failed(response: Response) -> None:
                if response.status >= 400:
                    problems.append(f"{response.status} {response.url}")

            page.on("pageerror", lambda e: problems.append(str(e)))
            page.on("response", failed)
            page.goto(url)
            page.wait_for_function("document.getElementById('mode').textContent === 'idle'")
        finally:
            ctx.close()
    return problems
