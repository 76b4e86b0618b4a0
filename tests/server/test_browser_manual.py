"""Manual drive and the goal form's limits in a real browser: headless Debian Chromium (as in
``test_browser.py``) against ``picar-slam serve --sim`` in a subprocess, the simulated car in
real time. Its landmark sensor is the direct one (no camera, no vision worker): these tests are
about driving, and on a loaded machine a vision worker late to answer faults the car.

A held key drives the simulated car (its true pose moves) and letting go stops it within 0.5 s;
the on-screen joystick dragged with the mouse drives it; hiding the tab stops it while the key
is still held; a goal the API refuses shows the API's reason under the form, whose hint gives the
numbers the API enforces.
"""

from __future__ import annotations

import json
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.server.test_browser import (  # noqa: F401 (browser: the module's fixture)
    CHROMIUM,
    TOKEN,
    Server,
    Watched,
    _moved,
    browser,
    serving,
)

pytestmark = pytest.mark.skipif(
    not CHROMIUM.exists(),
    reason="needs Debian chromium at /usr/bin/chromium (scripts/system-deps.sh --browser)",
)

STILL_M = 0.01  # the most the car may creep from 0.5 s after the stop on (the speed lag's tail)


class DirectServer(Server):
    """:class:`Server` with the direct landmark sensor, idle at start."""

    def __init__(self, tmp: Path) -> None:
        config = '[car]\nkind = "sim"\nsensor = "direct"\n[loop]\noverrun_streak = 1000\n'
        super().__init__(tmp, config, args=())

    def post(self, path: str) -> Any:
        req = urllib.request.Request(
            self.base + path, method="POST", headers={"Authorization": f"Bearer {TOKEN}"}
        )
        with urllib.request.urlopen(req, timeout=5) as r:
            return json.loads(r.read())


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DirectServer]:
    with serving(DirectServer(tmp_path_factory.mktemp("serve-manual"))) as s:
        yield s


@pytest.fixture(scope="module")
def page(browser: Any, server: DirectServer) -> Iterator[Watched]:  # noqa: F811
    w = Watched(browser, server)
    # the 3D view is test_browser's business: here it would only take the two cores' time (a
    # glob, matched by Playwright's driver: a Python predicate would hold every request until
    # the test next calls Playwright)
    w.page.route(f"http://127.0.0.1:{server.viser_port}/**", lambda route: route.abort())
    w.page.goto(f"{server.base}/?token={TOKEN}")
    w.page.wait_for_function("document.getElementById('arena').textContent.includes('goal')")
    yield w
    w.page.close()


def fresh(server: DirectServer, after: dict[str, Any]) -> Any:
    """The first state published after ``after`` (the truth in a state is as of its step)."""
    return server.wait_for("a new state", lambda s: s["stamp"] > after["stamp"], 5)


def stopped_within_half_a_second(server: DirectServer, released_at: float) -> None:
    """From 0.5 s after ``released_at`` (monotonic) on, the car's true pose stays put."""
    time.sleep(max(0.0, released_at + 0.5 - time.monotonic()))
    first = fresh(server, server.get("/api/state"))
    time.sleep(1.0)
    later = fresh(server, first)
    assert _moved(first, later) < STILL_M, (first["truth"], later["truth"])
    assert later["command"] == [0.0, 0.0] and later["mode"] == "idle"


def idle_at_start(page: Watched, server: DirectServer) -> dict[str, Any]:
    """The car idle, out of any fault, standing; the page's focus on no input (for the keys)."""
    if server.get("/api/status")["fault"] is not None:
        server.post("/api/fault/clear")
    server.post("/api/stop")
    page.page.evaluate("() => document.activeElement && document.activeElement.blur()")
    s = server.wait_for("idle", lambda s: s["mode"] == "idle" and s["command"] == [0.0, 0.0], 5)
    time.sleep(0.6)
    return fresh(server, s)


def test_a_held_key_drives_and_letting_go_stops_within_half_a_second(
    page: Watched,
    server: DirectServer,
) -> None:
    p = page.page
    start = idle_at_start(page, server)
    p.keyboard.down("ArrowUp")
    try:
        moving = server.wait_for("the car to move", lambda s: _moved(start, s) > 0.05, 10)
        assert moving["mode"] == "manual" and moving["command"][0] > 0.0
        p.wait_for_function("document.getElementById('mode').textContent === 'manual drive'")
        assert "speed" in p.inner_text("#drive-state")
    finally:
        p.keyboard.up("ArrowUp")
    stopped_within_half_a_second(server, time.monotonic())
    assert page.errors == [] and page.bad == []


def test_the_joystick_dragged_with_the_mouse_drives(page: Watched, server: DirectServer) -> None:
    p = page.page
    start = idle_at_start(page, server)
    box = p.locator("#joystick").bounding_box()
    assert box is not None
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    p.mouse.move(cx, cy)
    p.mouse.down()
    try:
        p.mouse.move(cx, cy + 0.4 * box["height"], steps=5)  # pulled down: backwards
        moving = server.wait_for("the car to back up", lambda s: _moved(start, s) > 0.05, 10)
        assert moving["mode"] == "manual" and moving["command"][0] < 0.0
        knob = p.eval_on_selector("#joystick-knob", "k => k.style.transform")
        assert "translate(" in knob and not knob.endswith("0px, 0px)")
    finally:
        p.mouse.up()
    stopped_within_half_a_second(server, time.monotonic())
    assert p.eval_on_selector("#joystick-knob", "k => k.style.transform") == "translate(0px, 0px)"
    assert page.errors == [] and page.bad == []


HIDE = """() => {
  Object.defineProperty(document, "hidden", { value: true, configurable: true });
  Object.defineProperty(document, "visibilityState", { value: "hidden", configurable: true });
  document.dispatchEvent(new Event("visibilitychange"));
}"""
SHOW = """() => {
  delete document.hidden; delete document.visibilityState;
  document.dispatchEvent(new Event("visibilitychange"));
}"""


def test_hiding_the_tab_stops_the_car_while_the_key_is_held(
    page: Watched,
    server: DirectServer,
) -> None:
    p = page.page
    start = idle_at_start(page, server)
    p.keyboard.down("KeyW")
    try:
        server.wait_for("the car to move", lambda s: _moved(start, s) > 0.05, 10)
        p.evaluate(HIDE)
        hidden_at = time.monotonic()
        stopped_within_half_a_second(server, hidden_at)  # the key is still down
    finally:
        p.keyboard.up("KeyW")
        p.evaluate(SHOW)
    assert page.errors == [] and page.bad == []


def test_a_refused_goal_shows_the_apis_reason_and_the_hint_its_numbers(
    page: Watched,
    server: DirectServer,
) -> None:
    p = page.page
    xmin, ymin, xmax, ymax = server.get("/api/config")["goal_area"]
    hint = p.inner_text("#arena")
    assert f"x {xmin:.2f} … {xmax:.2f} m, y {ymin:.2f} … {ymax:.2f} m" in hint, hint
    assert float(p.get_attribute("#goal-x", "max") or "nan") == pytest.approx(xmax)
    p.fill("#goal-x", f"{xmax + 0.1:.2f}")  # inside the walls, outside where a goal may lie
    p.fill("#goal-y", "0")
    p.click("#go")
    p.wait_for_function("!document.getElementById('goal-refusal').hidden", timeout=10_000)
    refusal = p.inner_text("#goal-refusal")
    assert refusal.startswith("Refused: ") and "outside the area the car can reach" in refusal
    assert f"x {xmin:.2f} to {xmax:.2f} m" in refusal, refusal
    assert server.get("/api/status")["mode"] == "idle"
    p.fill("#goal-x", "0")  # an accepted goal clears it
    p.fill("#goal-y", "-0.8")
    p.click("#go")
    p.wait_for_function("document.getElementById('goal-refusal').hidden", timeout=10_000)
    server.post("/api/stop")
    page.bad[:] = [b for b in page.bad if "/api/goal" not in b]  # the 409 was the point
    assert page.errors == [] and page.bad == []
