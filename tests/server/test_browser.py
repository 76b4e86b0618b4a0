"""The dashboard in a real browser: headless Debian Chromium driven by Playwright, against the real
service (``picar-slam serve --sim`` in a subprocess, the simulated car in real time, its rendered
camera and the real vision pipeline).

It checks what a user sees: the page loads without errors, the viser view inside the iframe draws
the landmarks (read from the WebGL canvas's pixels: the estimated landmarks' blue next to the
true landmarks' green, and the truth vanishing when its checkbox is cleared), a goal typed into
the form and sent with "Go to goal" makes the car drive, STOP stops it, and the page fits a phone.
Screenshots: /tmp/picar/dashboard.png (1280x800) and /tmp/picar/dashboard-phone.png (390x844).

Needs /usr/bin/chromium (CI: ``scripts/system-deps.sh --browser``); never downloads a browser.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, TypeVar

import cv2
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
CHROMIUM = Path("/usr/bin/chromium")
TOKEN = "browser-test-token-0123456789abcdef"
SHOTS = Path("/tmp/picar")
SHOTS.mkdir(parents=True, exist_ok=True)
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--enable-unsafe-swiftshader",  # WebGL in software (FACTS.md 3: not --use-gl=swiftshader)
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
]

pytestmark = pytest.mark.skipif(
    not CHROMIUM.exists(),
    reason="needs Debian chromium at /usr/bin/chromium (scripts/system-deps.sh --browser)",
)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# overrun_streak and the deadlines: two shared cores also run a software-WebGL browser here; an
# overrun streak or a late vision worker must not fault the car in the middle of the test (the
# API, supervisor and fault tests cover faults)
CAMERA_CONFIG = (
    '[car]\nkind = "sim"\nsensor = "camera"\n'
    "[loop]\nframes_per_step = 8\noverrun_streak = 1000\n"
    "perception_deadline_s = 3.0\nstage_deadline_s = 3.0\nheartbeat_timeout_s = 3.0\n"
)


class Server:
    """The real service in a subprocess, and a small JSON client for its API: ``config`` (TOML
    beside the token's table) and ``args`` for ``serve`` (the circle by default)."""

    def __init__(
        self, tmp: Path, config: str = CAMERA_CONFIG, args: Sequence[str] = ("--circle",)
    ) -> None:
        self.port, self.viser_port = free_port(), free_port()
        while self.viser_port == self.port:
            self.viser_port = free_port()
        cfg = tmp / "picar.toml"
        cfg.write_text(f'[service]\ntoken = "{TOKEN}"\ntoken_file = "{tmp / "token"}"\n' + config)
        self.log_path = tmp / "serve.log"
        env = {**os.environ, "HOME": str(tmp), "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "server.cli", "serve", "--config", str(cfg), "--sim"]
            + [*args, "--no-record", "--port", str(self.port)]
            + ["--viser-port", str(self.viser_port)],
            cwd=ROOT,
            env=env,
            stdout=self.log_path.open("w"),
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        self.base = f"http://127.0.0.1:{self.port}"

    def get(self, path: str) -> Any:
        with urllib.request.urlopen(self.base + path, timeout=5) as r:
            return json.loads(r.read())

    def wait_up(self, timeout: float = 30.0) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"the service exited: {self.log_path.read_text()[-2000:]}")
            try:
                self.get("/api/status")
                return
            except (urllib.error.URLError, ConnectionError, TimeoutError):
                time.sleep(0.2)
        raise RuntimeError(f"the service did not answer: {self.log_path.read_text()[-2000:]}")

    def wait_for(self, what: str, cond, timeout: float) -> Any:  # noqa: ANN001
        end = time.monotonic() + timeout
        while True:
            state = self.get("/api/state")
            if cond(state):
                return state
            if time.monotonic() > end:
                pytest.fail(f"timed out waiting for {what}; last state mode={state['mode']}")
            time.sleep(0.25)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)  # uvicorn shuts down: motors stopped, viser off
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


S = TypeVar("S", bound="Server")


@contextlib.contextmanager
def serving(s: S) -> Iterator[S]:
    """``s`` once it answers; closed after."""
    try:
        s.wait_up()
        yield s
    finally:
        s.close()


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    with serving(Server(tmp_path_factory.mktemp("serve"))) as s:
        yield s


@pytest.fixture(scope="module")
def browser(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    os.environ.setdefault("PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD", "1")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            str(tmp_path_factory.mktemp("chromium-profile")),  # a fresh user-data-dir
            executable_path=str(CHROMIUM),
            headless=True,
            args=CHROMIUM_ARGS,
            viewport={"width": 1280, "height": 800},
        )
        try:
            yield ctx
        finally:
            ctx.close()


class Watched:
    """A page with its JS errors and failed requests collected."""

    def __init__(self, ctx: Any, server: Server) -> None:
        self.page = ctx.new_page()
        self.errors: list[str] = []
        self.bad: list[str] = []
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))
        self.page.on(
            "response",
            lambda r: (
                self.bad.append(f"{r.status} {r.url}")
                if r.status >= 400 and r.url.startswith(server.base)
                else None
            ),
        )


@pytest.fixture(scope="module")
def dashboard(browser: Any, server: Server) -> Iterator[Watched]:
    w = Watched(browser, server)
    w.page.goto(f"{server.base}/?token={TOKEN}")
    yield w
    w.page.close()


def viser_frame(page: Any) -> Any:
    page.wait_for_function("document.getElementById('viser').src.includes(':')", timeout=20_000)
    handle = page.locator("#viser").element_handle()
    end = time.monotonic() + 30
    while time.monotonic() < end:
        frame = handle.content_frame()
        if frame is not None and frame.url.startswith("http"):
            frame.wait_for_selector("canvas", state="attached", timeout=30_000)
            return frame
        time.sleep(0.2)
    pytest.fail("the viser iframe never loaded")


def canvas_pixels(page: Any, frame: Any) -> np.ndarray:
    """The iframe as drawn with every DOM overlay (viser's panel, notices) hidden: the canvas."""
    tag = frame.add_style_tag(
        content="* { visibility: hidden !important; } canvas { visibility: visible !important; }"
    )
    try:
        time.sleep(0.3)
        png = page.locator("#viser").screenshot()
    finally:
        tag.evaluate("t => t.remove()")
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None, "the screenshot is not a PNG"
    return img.astype(int)


def blobs(mask: np.ndarray, min_pixels: int = 6, join_px: int = 11) -> list[tuple[float, float]]:
    """Centres of the mask's blobs; pieces closer than ``join_px`` are one blob (a ring cut in
    two where a landmark's ellipse is drawn across it; landmarks stand ~100 px apart)."""
    grown = cv2.dilate(mask.astype(np.uint8), np.ones((join_px, join_px), np.uint8))
    n, labels, _, centres = cv2.connectedComponentsWithStats(grown)
    return [
        (float(centres[i][0]), float(centres[i][1]))
        for i in range(1, n)
        if np.count_nonzero(mask[labels == i]) >= min_pixels
    ]


def estimate_mask(img: np.ndarray) -> np.ndarray:
    """server/view.py EST (30, 100, 230) RGB, shaded: blue with a little green, hardly red."""
    b, g, r = img[..., 0], img[..., 1], img[..., 2]
    return (b > 120) & (g > 0.25 * b) & (g < 0.65 * b) & (r < 0.35 * b)


def truth_mask(img: np.ndarray) -> np.ndarray:
    """server/view.py TRUTH (20, 170, 60) RGB, shaded."""
    b, g, r = img[..., 0], img[..., 1], img[..., 2]
    return (g > 110) & (r < 0.55 * g) & (b < 0.75 * g) & (g - r > 50)


def contrast(fg: str, bg: str) -> float:
    """WCAG contrast ratio of two CSS rgb()/rgba() colours."""

    def lum(css: str) -> float:
        vals = [float(v) for v in css[css.index("(") + 1 : css.index(")")].split(",")[:3]]
        lin = [(c / 255) / 12.92 if c <= 10.3 else ((c / 255 + 0.055) / 1.055) ** 2.4 for c in vals]
        return 0.2126 * lin[0] + 0.7152 * lin[1] + 0.0722 * lin[2]

    a, b = sorted((lum(fg), lum(bg)), reverse=True)
    return (a + 0.05) / (b + 0.05)


def test_the_dashboard_loads_and_shows_the_live_state(dashboard: Watched, server: Server) -> None:
    page = dashboard.page
    assert page.title() == "picar-slam"
    assert "token=" not in page.url  # the token is taken from the link and hidden
    page.wait_for_function("document.getElementById('mode').textContent.includes('circle')")
    assert page.locator("#sim").is_visible()
    server.wait_for("a mapped landmark", lambda s: len(s["landmarks"]) >= 1, timeout=40)
    page.wait_for_function(
        "document.querySelectorAll('#landmarks tbody tr').length >= 1", timeout=10_000
    )
    ids = {int(t) for t in page.locator("#landmarks tbody tr td:first-child").all_inner_texts()}
    assert ids <= {lm["id"] for lm in server.get("/api/state")["landmarks"]}
    assert "±" in page.inner_text("#pose") and "steps" in page.inner_text("#health")
    for sel in ("#mode", "#stop"):
        fg, bg = page.eval_on_selector(
            sel, "e => [getComputedStyle(e).color, getComputedStyle(e).backgroundColor]"
        )
        assert contrast(fg, bg) >= 4.5, (sel, fg, bg)  # readable, not red on red
    # the camera stream (MJPEG with the tags outlined) shows frames of the simulated camera
    page.wait_for_function("document.getElementById('camera').naturalWidth === 640", timeout=15_000)
    assert dashboard.errors == [] and dashboard.bad == []


def test_a_degraded_loop_shows_its_badge_with_the_reason(
    dashboard: Watched, server: Server
) -> None:
    # the status as the service sends it, with the health saying the loop is degraded (and not
    # in fault, which the badge gives way to: on a busy machine the camera watchdog may trip)
    reason = "perception: 6 of 20 frames used to fit the 200 ms budget"

    def degraded(route: Any) -> None:
        try:
            answer = route.fetch()
            body = answer.json()
            body["health"]["degraded"] = reason
            body["fault"] = None
            route.fulfill(response=answer, json=body)
        except Exception as exc:  # a poll still in flight when the test unroutes: let it be
            if "already handled" not in str(exc) and "closed" not in str(exc):
                raise

    page = dashboard.page  # the page already open: no second 3D view on a busy machine
    page.route("**/api/status*", degraded)
    try:
        # the faked reason itself (on a busy machine the real loop may be degraded already, so
        # a visible badge alone says nothing)
        page.wait_for_function(
            "(b => !b.hidden && b.textContent.includes('6 of 20'))"
            "(document.getElementById('degraded'))",
            timeout=40_000,
        )
        badge = page.locator("#degraded")
        assert badge.inner_text() == "degraded: " + reason
        assert badge.get_attribute("title") == "degraded: " + reason
        assert "degraded: " + reason in page.inner_text("#health")
        fg, bg = page.eval_on_selector(
            "#degraded", "e => [getComputedStyle(e).color, getComputedStyle(e).backgroundColor]"
        )
        assert contrast(fg, bg) >= 4.5, (fg, bg)
    finally:
        page.unroute("**/api/status*")
    # the real status again: the badge goes (or shows the service's own reason, if the machine
    # is so busy that the loop really degrades)
    page.wait_for_function(
        "(b => b.hidden || !b.textContent.includes('6 of 20'))"
        "(document.getElementById('degraded'))",
        timeout=40_000,
    )
    assert dashboard.errors == [] and dashboard.bad == []


def test_the_3d_view_draws_the_landmarks(dashboard: Watched, server: Server) -> None:
    page = dashboard.page
    frame = viser_frame(page)
    frame.wait_for_function("document.body.innerText.includes('Connected')", timeout=30_000)
    before = server.wait_for("three mapped landmarks", lambda s: len(s["landmarks"]) >= 3, 40)
    n_truth = len(before["truth"]["landmarks"])
    end = time.monotonic() + 20
    while True:  # software WebGL draws a few frames a second: let the scene catch up
        img = canvas_pixels(page, frame)
        # the true car's marker shows as a few green pixels beside the car (9 seen), the
        # farthest landmark's ring as 30 and more
        truth = blobs(truth_mask(img), min_pixels=20)
        est = estimate_mask(img)
        ys, xs = np.nonzero(est)
        near = [t for t in truth if np.any(np.hypot(xs - t[0], ys - t[1]) < 60)]
        if (len(truth) == n_truth and len(near) >= 3) or time.monotonic() > end:
            break
        time.sleep(1.0)
    cv2.imwrite(str(SHOTS / "dashboard-canvas.png"), img.astype(np.uint8))
    assert len(truth) == n_truth, f"{len(truth)} true landmarks drawn of {n_truth}"
    # every mapped landmark is drawn (blue sphere and ellipse) beside its true position
    assert len(near) >= 3, f"estimates drawn near {len(near)} true landmarks"
    assert est.sum() > 60

    box = frame.get_by_label("Show truth (simulation)")
    # only a viewer with the token may flip it (for every viewer): type it in the Token box
    # (viser 1.1.1's label of a text box names another id, and its text boxes carry no type
    # attribute: it is found as the last text box, added after viser's own settings boxes)
    frame.locator("input:not([type]), input[type=text]").last.fill(TOKEN)
    time.sleep(0.5)  # the typed token reaches the server
    box.uncheck()
    end = time.monotonic() + 15
    while len(blobs(truth_mask(canvas_pixels(page, frame)))) > 0 and time.monotonic() < end:
        time.sleep(0.5)
    img = canvas_pixels(page, frame)
    assert blobs(truth_mask(img)) == [], "the truth stays drawn after 'Show truth' is cleared"
    assert estimate_mask(img).sum() > 60, "the estimates went with the truth"
    box.check()
    assert dashboard.errors == []


def _moved(a: dict[str, Any], b: dict[str, Any]) -> float:
    """How far the (simulated) car really moved between two states."""
    return math.dist(a["truth"]["pose"][:2], b["truth"]["pose"][:2])


def _estimate_moved(a: dict[str, Any], b: dict[str, Any]) -> float:
    return math.hypot(a["pose"]["x"] - b["pose"]["x"], a["pose"]["y"] - b["pose"]["y"])


def test_a_goal_from_the_page_drives_the_car_and_stop_stops_it(
    dashboard: Watched, server: Server
) -> None:
    page = dashboard.page
    page.click("#stop")
    stopped = server.wait_for(
        "STOP", lambda s: s["mode"] == "idle" and s["command"] == [0.0, 0.0], 5
    )
    page.wait_for_function("document.getElementById('mode').textContent === 'idle'")
    time.sleep(1.0)
    still = server.get("/api/state")
    assert _moved(stopped, still) < 0.04  # coasting out the speed lag (0.15 s), no more

    page.fill("#goal-x", "0")
    page.fill("#goal-y", "0")
    page.select_option("#planner", "visibility")
    page.click("#go")
    page.wait_for_function(
        "document.getElementById('notice').textContent.includes('Planned')", timeout=10_000
    )
    driving = server.wait_for("goal mode", lambda s: s["mode"] == "goal", 5)
    assert driving["route"]["goals"][0] == {"x": 0.0, "y": 0.0, "heading": None}
    assert driving["route"]["planner"] == "visibility"
    moving = server.wait_for("the car to move", lambda s: _moved(s, still) > 0.1, 12)
    assert moving["route"]["state"] in ("driving", "reached"), moving["route"]
    # and the estimate follows it (within a few steps: it is a step behind the live truth)
    server.wait_for("the estimate to follow", lambda s: _estimate_moved(still, s) > 0.05, 12)
    assert server.get("/api/status")["fault"] is None
    page.wait_for_function("document.getElementById('mode').textContent.includes('goal')")

    page.click("#stop")
    halted = server.wait_for(
        "STOP", lambda s: s["mode"] == "idle" and s["command"] == [0.0, 0.0], 5
    )
    assert halted["route"]["state"] == "cancelled"
    time.sleep(1.5)
    assert _moved(halted, server.get("/api/state")) < 0.04  # it stays stopped
    page.wait_for_function("document.getElementById('mode').textContent === 'idle'")
    page.screenshot(path=str(SHOTS / "dashboard.png"))
    assert dashboard.errors == [] and dashboard.bad == []


SLOW_STATE = """
window.__inflight = 0; window.__maxInflight = 0; window.__answered = 0;
const realFetch = window.fetch;
window.fetch = async (...args) => {
  if (!String(args[0]).includes("/api/state")) return realFetch(...args);
  window.__inflight++;
  window.__maxInflight = Math.max(window.__maxInflight, window.__inflight);
  try {
    const res = await realFetch(...args);
    await new Promise((done) => setTimeout(done, 1500));  // a slow link: 3 poll periods
    window.__answered++;
    return res;
  } finally {
    window.__inflight--;
  }
};
"""


def test_polls_do_not_pile_up_on_a_slow_link(browser: Any, server: Server) -> None:
    w = Watched(browser, server)
    try:
        w.page.add_init_script(SLOW_STATE)
        w.page.goto(f"{server.base}/?token={TOKEN}")
        w.page.wait_for_function("window.__answered >= 2", timeout=20_000)
        assert w.page.evaluate("window.__maxInflight") == 1  # one poll at a time, never 3
        assert w.page.locator("#pose").inner_text().startswith("x ")  # and the state shows
        assert w.errors == [] and w.bad == []
    finally:
        w.page.close()


def test_the_dashboard_fits_a_phone(dashboard: Watched, server: Server) -> None:
    page = dashboard.page
    page.set_viewport_size({"width": 390, "height": 844})
    try:
        page.evaluate("window.scrollTo(0, 0)")
        time.sleep(0.5)
        assert page.evaluate("document.documentElement.scrollWidth") <= 390  # no sideways scroll
        box = page.locator("#stop").bounding_box()
        assert box is not None and box["x"] + box["width"] <= 390 and box["y"] < 60
        assert box["height"] >= 36  # a thumb can hit it
        view = page.locator("#viser").bounding_box()
        assert view is not None and view["width"] >= 360 and view["height"] >= 300
        for sel in ("#goal-x", "#go", "#landmarks"):
            b = page.locator(sel).bounding_box()
            assert b is not None and b["x"] >= 0 and b["x"] + b["width"] <= 390, sel
        # every badge at once (driving, simulated, degraded with a long reason, the Wi-Fi gone):
        # STOP still on screen. One synchronous script, so the page's own polling cannot redraw
        # the header in between.
        crowded = page.evaluate(
            """() => {
              const mode = document.getElementById("mode"), conn = document.getElementById("conn");
              const sim = document.getElementById("sim"), deg = document.getElementById("degraded");
              const was = [mode.textContent, conn.hidden, sim.hidden, deg.hidden, deg.textContent];
              mode.textContent = "driving to goal"; conn.hidden = false; sim.hidden = false;
              deg.hidden = false;
              deg.textContent = "degraded: steps run long: 5 overruns in a row (period 0.50 s)";
              const r = document.getElementById("stop").getBoundingClientRect();
              const d = deg.getBoundingClientRect();
              const out = {right: r.right, width: document.documentElement.scrollWidth,
                           degradedWidth: d.width, degradedRight: d.right};
              [mode.textContent, conn.hidden, sim.hidden, deg.hidden, deg.textContent] = was;
              return out;
            }"""
        )
        assert crowded["right"] <= 390 and crowded["width"] <= 390, crowded
        assert crowded["degradedWidth"] > 0 and crowded["degradedRight"] <= crowded["right"]
        page.screenshot(path=str(SHOTS / "dashboard-phone.png"))
        page.mouse.wheel(0, 1500)  # STOP stays on screen while scrolling (sticky header)
        time.sleep(0.5)
        assert page.evaluate("window.scrollY") > 500
        box = page.locator("#stop").bounding_box()
        assert box is not None and 0 <= box["y"] < 60
        page.screenshot(path=str(SHOTS / "dashboard-phone-scrolled.png"))
        assert dashboard.errors == [] and dashboard.bad == []
    finally:
        page.set_viewport_size({"width": 1280, "height": 800})
