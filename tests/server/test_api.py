"""The REST API through the ASGI app (FastAPI's TestClient runs the lifespan): every endpoint on
the simulated car with a fast clock, auth on and off, every validation error path, stop during a
drive fault, and a property test over the app's own OpenAPI that nothing answers 500."""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from server.perception import Perceived
from tests.server.conftest import no_service

Harness = Any  # tests/server/conftest.py: client, svc, step(n), post(path, auth=True), token
TOKEN = "test-token-0123456789abcdef"  # = conftest.TOKEN (conftest cannot be imported here)
AUTH = {"Authorization": f"Bearer {TOKEN}"}
EST_BGR = (230, 100, 30)  # server/figure.py EST "#1e64e6" in BGR


def mapped(h: Harness, steps: int = 80) -> dict[str, Any]:
    """Drive the circle until the map has landmarks; the published state as JSON."""
    assert h.post("/api/start", json={"mode": "circle"}).status_code == 200
    h.step(steps)
    state = h.get("/api/state").json()
    assert len(state["landmarks"]) >= 5, state["landmarks"]
    return state


# -- reading ------------------------------------------------------------------------------------
def test_status_and_config_describe_the_simulated_car(h: Harness) -> None:
    s = h.get("/api/status").json()
    assert s["mode"] == "idle" and s["running"] is False and s["fault"] is None
    assert s["simulated"] is True and s["step"] == 0
    for key in ("jitter_p50_ms", "jitter_p99_ms", "overruns", "stage_ms", "chart", "drive_faults"):
        assert key in s["health"], key
    c = h.get("/api/config").json()
    assert c["arena"] == [-2.0, -1.5, 2.0, 1.5]  # the default world
    assert c["period_s"] == 0.5 and c["default_planner"] == "voronoi"
    assert c["planners"] == ["voronoi", "visibility"]
    assert c["simulated"] is True and c["camera"] is False and c["auth_read"] is False
    h.step(3)
    s = h.get("/api/status").json()
    assert s["step"] == 3 and s["stamp"] == pytest.approx(1.5)
    assert s["health"]["steps"] >= 2


def test_published_health_counts_the_step_it_belongs_to(h: Harness) -> None:
    h.step(3)
    s = h.get("/api/status").json()
    assert s["health"]["steps"] == s["step"] == 3
    assert s["health"]["chart"][-1]["i"] == 3


def test_state_reports_pose_landmarks_and_truth(h: Harness) -> None:
    state = mapped(h)
    truth = state["truth"]
    pose = state["pose"]
    assert math.hypot(pose["x"] - truth["pose"][0], pose["y"] - truth["pose"][1]) < 0.2
    cov = np.array(pose["cov"])
    assert cov.shape == (3, 3) and np.all(np.linalg.eigvalsh(cov) > 0)
    ids = [lm["id"] for lm in state["landmarks"]]
    assert len(set(ids)) == len(ids)
    for lm in state["landmarks"]:
        true_xy = truth["landmarks"][str(lm["id"])]
        err = math.hypot(lm["x"] - true_xy[0], lm["y"] - true_xy[1])
        assert lm["error_m"] == pytest.approx(err, abs=1e-9)
        assert err < 0.25
        e = lm["ellipse"]
        lam = np.linalg.eigvalsh(np.array(lm["cov"]))
        # the 95 % ellipse of a 2-dof Gaussian: semi-axis = sqrt(chi2_2(0.95) * eigenvalue)
        assert e["semi_major"] == pytest.approx(math.sqrt(5.991464547 * lam[1]), rel=1e-6)
        assert e["semi_minor"] == pytest.approx(math.sqrt(5.991464547 * lam[0]), rel=1e-6)
    assert state["mode"] == "circle" and state["command"][0] > 0
    assert len(state["trail"]) >= 50
    assert state["step"] == h.steps


def test_state_carries_the_laps_and_the_mean_semi_major_at_each_lap_end(h: Harness) -> None:
    state = h.get("/api/state").json()
    assert state["laps"] == {"laps": 0.0, "marks": []}
    h.post("/api/start", json={"mode": "circle"})
    for _ in range(12):  # 36 s: past the end of the first lap (about 33 s)
        h.step(6)
        state = h.get("/api/state").json()
        if state["laps"]["marks"]:
            break
    laps = state["laps"]
    assert laps["laps"] >= 1.0 and laps["marks"][0]["lap"] == 1
    mark = laps["marks"][0]
    assert mark["step"] <= state["step"] and mark["landmarks"] >= 1
    assert 0.0 < mark["semi_major_mean_m"] < 1.0


def test_dashboard_docs_and_openapi_are_served(h: Harness) -> None:
    page = h.get("/")
    assert page.status_code == 200 and 'id="viser"' in page.text and "app.js" in page.text
    for path in ("/web/app.js", "/web/style.css"):
        assert h.get(path).status_code == 200, path
    assert h.get("/docs").status_code == 200
    spec = h.get("/openapi.json").json()
    assert {"/api/status", "/api/goal", "/api/stop", "/api/map/load"} <= set(spec["paths"])


def test_no_response_gives_the_token_away(h: Harness) -> None:
    h.step(2)
    for path in ("/api/status", "/api/state", "/api/config", "/api/map", "/api/map/figure.svg"):
        assert TOKEN not in h.get(path).text, path


def test_map_download_reset_and_load_round_trip(h: Harness) -> None:
    state = mapped(h)
    r = h.get("/api/map")
    assert r.status_code == 200 and r.headers["content-type"].startswith("application/json")
    assert "attachment" in r.headers["content-disposition"]
    saved = r.json()
    assert saved["format"] == "picar-slam-map"
    before = {lm["id"]: (lm["x"], lm["y"]) for lm in state["landmarks"]}

    assert h.post("/api/map/reset").status_code == 200
    after_reset = h.get("/api/state").json()
    assert after_reset["landmarks"] == [] and after_reset["mode"] == "idle"

    r = h.post("/api/map/load", content=json.dumps(saved))
    assert r.status_code == 200, r.text
    assert f"{len(before)} landmarks" in r.json()["message"]
    loaded = h.get("/api/state").json()
    assert loaded["mode"] == "idle"
    got = {lm["id"]: (lm["x"], lm["y"]) for lm in loaded["landmarks"]}
    assert got.keys() == before.keys()
    for k, xy in before.items():
        assert got[k] == pytest.approx(xy, abs=1e-9)
    # the full covariance came back too: the downloaded map is the same file again
    again = h.get("/api/map").json()
    full_before, full_again = np.array(saved["covariance"]), np.array(again["covariance"])
    assert full_before.shape == full_again.shape == (3 + 2 * len(before),) * 2
    # the map block (landmarks and their correlations) is kept exactly; the pose restarts
    # uncorrelated with the map (slam.mapio.ekf_from_map, by design)
    assert np.allclose(full_again[3:, 3:], full_before[3:, 3:], atol=1e-12)
    assert np.allclose(full_again[:3, :3], full_before[:3, :3], atol=1e-12)
    assert np.all(full_again[:3, 3:] == 0.0)


def _px(bounds: tuple[float, ...], xy: tuple[float, float], width: int = 900, margin: int = 40):
    xmin, ymin, xmax, ymax = bounds
    scale = (width - 2 * margin) / (xmax - xmin)
    height = round((ymax - ymin) * scale) + 2 * margin
    return margin + (xy[0] - xmin) * scale, height - margin - (xy[1] - ymin) * scale, height


def test_figures_show_every_landmark_where_it_is(h: Harness) -> None:
    state = mapped(h)
    bounds = tuple(h.get("/api/config").json()["arena"])
    svg = h.get("/api/map/figure.svg")
    assert svg.status_code == 200 and svg.headers["content-type"].startswith("image/svg+xml")
    root = ET.fromstring(svg.text)
    ns = "{http://www.w3.org/2000/svg}"
    dots = [c for c in root.iter(ns + "circle") if c.get("fill") == "#1e64e6"]
    labels = {t.text for t in root.iter(ns + "text")}
    assert len(dots) == len(state["landmarks"])
    for lm in state["landmarks"]:
        assert str(lm["id"]) in labels
        x, y, _ = _px(bounds, (lm["x"], lm["y"]))
        assert any(
            abs(float(c.get("cx", "nan")) - x) < 0.2 and abs(float(c.get("cy", "nan")) - y) < 0.2
            for c in dots
        ), lm["id"]

    png = h.get("/api/map/figure.png")
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    img = cv2.imdecode(np.frombuffer(png.content, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None, "not a PNG"
    _, _, height = _px(bounds, (0, 0))
    assert img.shape == (height, 900, 3)
    for lm in state["landmarks"]:
        x, y, _ = _px(bounds, (lm["x"], lm["y"]))
        assert tuple(int(v) for v in img[round(y), round(x)]) == EST_BGR, lm["id"]
    assert np.count_nonzero(np.all(img == 255, axis=2)) > 0.8 * img.shape[0] * img.shape[1]


def test_camera_jpeg_404_without_a_camera(h: Harness) -> None:
    h.step(2)
    r = h.get("/api/camera.jpg")
    assert r.status_code == 404 and "no camera image" in r.json()["detail"]


def test_camera_jpeg_with_the_rendered_camera(make_harness: Callable[..., Harness]) -> None:
    h = make_harness(sensor="camera")
    assert h.get("/api/config").json()["camera"] is True
    assert h.get("/api/camera.jpg").status_code == 404  # no step yet: no image
    h.step(1)
    r = h.get("/api/camera.jpg")
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
    assert r.headers["cache-control"] == "no-store"
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None, "not a JPEG"
    assert img.shape == (480, 640, 3)
    assert 20 < float(img.mean()) < 235 and float(img.std()) > 10  # a scene, not a blank frame


def test_the_camera_image_is_encoded_once_per_step(
    make_harness: Callable[..., Harness], monkeypatch: pytest.MonkeyPatch
) -> None:
    import server.api as api

    h = make_harness(sensor="camera")
    encoded: list[Perceived] = []
    real = api._camera_jpeg

    def counted(p: Perceived) -> bytes | None:
        encoded.append(p)
        return real(p)

    monkeypatch.setattr(api, "_camera_jpeg", counted)
    h.step(1)
    shots = [h.get("/api/camera.jpg").content for _ in range(3)]  # three viewers, one step
    assert len(encoded) == 1 and shots[0] == shots[1] == shots[2]
    h.step(1)
    assert h.get("/api/camera.jpg").content != shots[0] and len(encoded) == 2


# -- acting -------------------------------------------------------------------------------------
def test_start_circle_drives_and_stop_stops(h: Harness) -> None:
    p0 = h.true_pose()
    r = h.post("/api/start", json={"mode": "circle"})
    assert r.status_code == 200 and r.json()["ok"] is True
    assert h.get("/api/status").json()["mode"] == "circle"
    h.step(6)
    assert np.hypot(*(h.true_pose()[:2] - p0[:2])) > 0.2
    assert h.get("/api/state").json()["command"][0] > 0
    r = h.post("/api/stop", auth=False)
    assert r.status_code == 200 and "motors off" in r.json()["message"]
    assert h.svc.car.drive.state.speed == 0.0
    s = h.get("/api/state").json()
    assert s["mode"] == "idle" and s["command"] == [0.0, 0.0]
    p1 = h.true_pose()
    h.step(4)
    assert np.hypot(*(h.true_pose()[:2] - p1[:2])) < 0.03  # coasts out the speed lag, no more


def test_goal_plans_drives_and_reports_progress(h: Harness) -> None:
    mapped(h, 60)
    r = h.post("/api/goal", json={"x": 0.0, "y": 0.0, "heading": 0.0, "planner": "visibility"})
    assert r.status_code == 200, r.text
    plan = r.json()
    leg = plan["legs"][0]
    assert leg["planner"] == "visibility" and plan["length_m"] == pytest.approx(leg["length_m"])
    assert leg["waypoints"][-1][:2] == pytest.approx([0.0, 0.0], abs=1e-6)
    assert plan["route"]["state"] == "driving" and plan["route"]["leg"] == 0
    assert h.get("/api/status").json()["mode"] == "goal"
    path = h.get("/api/state").json()["path"]
    assert path is not None and len(path) >= 2
    d0 = np.hypot(*h.true_pose()[:2])
    for _ in range(120):
        h.step()
        route = h.get("/api/route").json()
        if route["state"] != "driving":
            break
    assert route["state"] == "reached", route
    assert np.hypot(*h.true_pose()[:2]) < min(0.25, d0)
    assert h.get("/api/status").json()["mode"] == "idle"


def test_route_visits_goals_in_order_and_can_be_cancelled(h: Harness) -> None:
    mapped(h, 60)
    goals = [{"x": 0.6, "y": 0.0}, {"x": -0.6, "y": 0.0, "heading": math.pi}]
    r = h.post("/api/route", json={"goals": goals, "planner": "voronoi"})
    assert r.status_code == 200, r.text
    plan = r.json()
    assert len(plan["legs"]) == 2 and plan["route"]["goals"][1]["x"] == -0.6
    assert plan["length_m"] == pytest.approx(sum(leg["length_m"] for leg in plan["legs"]))
    assert plan["legs"][0]["waypoints"][-1][:2] == pytest.approx([0.6, 0.0], abs=1e-6)
    assert plan["legs"][1]["waypoints"][0][:2] == pytest.approx([0.6, 0.0], abs=1e-6)
    for _ in range(80):
        h.step()
        if h.get("/api/route").json()["leg"] == 1:
            break
    progress = h.get("/api/route").json()
    assert progress["leg"] == 1 and progress["state"] == "driving", progress
    r = h.client.delete("/api/route", headers=AUTH)
    assert r.status_code == 200 and "cancelled" in r.json()["message"]
    progress = h.get("/api/route").json()
    assert progress["state"] == "cancelled"
    s = h.get("/api/state").json()
    assert s["mode"] == "idle" and s["command"] == [0.0, 0.0] and s["path"] is None
    assert h.svc.car.drive.state.speed == 0.0


def test_start_goal_mode_with_a_goal_or_a_route(h: Harness) -> None:
    r = h.post("/api/start", json={"mode": "goal", "goal": {"x": 0.5, "y": -0.3}})
    assert r.status_code == 200 and r.json()["route"]["goals"] == [
        {"x": 0.5, "y": -0.3, "heading": None}
    ]
    assert h.get("/api/status").json()["mode"] == "goal"
    r = h.post("/api/start", json={"mode": "goal", "route": [{"x": 0.5, "y": -0.3}] * 2})
    assert r.status_code == 200 and len(r.json()["legs"]) == 2


def test_plan_only_answers_a_path_and_does_not_move(h: Harness) -> None:
    r = h.post("/api/plan", json={"goals": [{"x": 0.0, "y": 0.8}]}, auth=False)
    assert r.status_code == 200 and r.json()["legs"][0]["planner"] == "voronoi"
    assert r.json()["route"] is None
    assert h.get("/api/status").json()["mode"] == "idle"
    assert h.get("/api/route").json() is None
    r = h.post("/api/plan", json={"goals": [{"x": 9.0, "y": 0.0}]}, auth=False)
    assert r.status_code == 409 and "outside the area the car can reach" in r.json()["detail"]


def test_goal_outside_the_arena_is_refused_with_the_reason(h: Harness) -> None:
    r = h.post("/api/goal", json={"x": 3.0, "y": 0.0})
    assert r.status_code == 409
    detail = r.json()["detail"]
    # the numbers the dashboard's form gets from /api/config (the arena less the car's body)
    xmin, ymin, xmax, ymax = h.get("/api/config").json()["goal_area"]
    assert "outside the area the car can reach" in detail and "x -1.78 to 1.78 m" in detail
    assert f"x {xmin:.2f} to {xmax:.2f} m, y {ymin:.2f} to {ymax:.2f} m" in detail
    r = h.post("/api/route", json={"goals": [{"x": 0.0, "y": 0.5}, {"x": 0.0, "y": -7.0}]})
    assert r.status_code == 409 and "(0.00, -7.00) m is outside the area" in r.json()["detail"]
    assert h.get("/api/status").json()["mode"] == "idle"  # nothing was started


def test_a_route_goal_outside_the_arena_is_named_by_its_place(h: Harness) -> None:
    r = h.post("/api/route", json={"goals": [{"x": 0.0, "y": 0.5}, {"x": 0.0, "y": -7.0}]})
    assert r.status_code == 409 and "Goal 2 of 2" in r.json()["detail"]


def test_a_goal_near_the_arena_edge_does_not_drive_into_it(h: Harness) -> None:
    r = h.post("/api/goal", json={"x": 1.84, "y": -0.3})  # inside the walls, not the goal area
    assert r.status_code == 409  # refused: too close to the edge for the car's body
    assert "outside the area the car can reach (x -1.78 to 1.78 m" in r.json()["detail"]
    r = h.post("/api/goal", json={"x": 1.75, "y": -0.3})  # just inside it
    assert r.status_code == 200, r.text
    for _ in range(120):
        h.step()
        if h.get("/api/status").json()["mode"] == "idle":
            break
    s = h.get("/api/status").json()
    assert s["fault"] is None, s["fault"]


def test_goal_on_a_mapped_landmark_stand_is_refused(h: Harness) -> None:
    state = mapped(h)
    lm = state["landmarks"][0]
    r = h.post("/api/goal", json={"x": lm["x"], "y": lm["y"]})
    assert r.status_code == 409, r.text
    assert f"too close to landmark {lm['id']}'s stand" in r.json()["detail"], r.text


def test_map_reset_forgets_landmarks_and_keeps_the_pose(h: Harness) -> None:
    state = mapped(h, 40)
    r = h.post("/api/map/reset")
    assert r.status_code == 200
    s = h.get("/api/state").json()
    assert s["landmarks"] == [] and s["mode"] == "idle"
    assert (s["pose"]["x"], s["pose"]["y"]) == pytest.approx(
        (state["pose"]["x"], state["pose"]["y"]), abs=0.05
    )


def test_a_stop_between_steps_keeps_the_motion_before_it_in_the_estimate(h: Harness) -> None:
    assert h.post("/api/start", json={"mode": "circle"}).status_code == 200
    h.step(20)
    p0 = h.true_pose()
    h.svc.car.clock.advance(0.45)
    assert h.post("/api/stop", auth=False).status_code == 200
    h.step(1, dt=0.05)
    moved = np.hypot(*(h.true_pose()[:2] - p0[:2]))
    s = h.get("/api/state").json()
    err = np.hypot(s["pose"]["x"] - s["truth"]["pose"][0], s["pose"]["y"] - s["truth"]["pose"][1])
    assert moved > 0.05  # the car drove 0.45 s at 0.15 m/s before the stop
    assert err < 0.02, f"estimate {err:.3f} m off after a stop (the car moved {moved:.3f} m)"


# -- stop during a fault ------------------------------------------------------------------------
def test_stop_during_a_drive_fault_and_start_refused_until_cleared(h: Harness) -> None:
    assert h.post("/api/start", json={"mode": "circle"}).status_code == 200
    h.step(4)
    h.svc.car.drive.inject_fault("injected: motor driver lost")
    h.step(1)
    s = h.get("/api/status").json()
    assert s["fault"] is not None and "motor driver lost" in s["fault"]
    assert s["mode"] == "idle" and s["health"]["drive_faults"] >= 1
    assert h.svc.car.drive.state.speed == 0.0
    p = h.true_pose()
    h.step(4)
    assert np.hypot(*(h.true_pose()[:2] - p[:2])) < 0.03  # the motors stay stopped
    assert h.get("/api/state").json()["command"] == [0.0, 0.0]

    assert h.post("/api/stop", auth=False).status_code == 200  # always accepted
    assert h.get("/api/status").json()["fault"] is not None  # stop does not clear it
    for path, body in (
        ("/api/start", {"mode": "circle"}),
        ("/api/goal", {"x": 0.0, "y": 0.5}),
        ("/api/route", {"goals": [{"x": 0.0, "y": 0.5}]}),
    ):
        r = h.post(path, json=body)
        assert r.status_code == 409 and "fault" in r.json()["detail"], (path, r.text)
    assert h.get("/api/status").json()["mode"] == "idle"

    h.svc.car.drive.clear_fault()  # the driver is repaired
    r = h.post("/api/fault/clear")
    assert r.status_code == 200 and h.get("/api/status").json()["fault"] is None
    assert h.post("/api/start", json={"mode": "circle"}).status_code == 200
    p = h.true_pose()
    h.step(4)
    assert np.hypot(*(h.true_pose()[:2] - p[:2])) > 0.1


def test_clearing_while_the_drive_is_still_broken_faults_again(h: Harness) -> None:
    assert h.post("/api/start", json={"mode": "circle"}).status_code == 200
    h.step(2)
    h.svc.car.drive.inject_fault("injected: still broken")
    h.step(1)
    assert h.post("/api/fault/clear").status_code == 200
    assert h.post("/api/start", json={"mode": "circle"}).status_code == 200
    h.step(1)
    s = h.get("/api/status").json()
    assert s["fault"] is not None and "still broken" in s["fault"] and s["mode"] == "idle"
    assert h.svc.car.drive.state.speed == 0.0


# -- auth ---------------------------------------------------------------------------------------
def _acting(h: Harness) -> list[tuple[str, str, Any]]:
    saved = h.get("/api/map", headers=AUTH).text
    return [
        ("POST", "/api/start", {"json": {"mode": "circle"}}),
        ("POST", "/api/goal", {"json": {"x": 0.0, "y": 0.8}}),
        ("POST", "/api/route", {"json": {"goals": [{"x": 0.0, "y": 0.8}]}}),
        ("DELETE", "/api/route", {}),
        ("POST", "/api/map/reset", {}),
        ("POST", "/api/map/load", {"content": saved}),
        ("POST", "/api/fault/clear", {}),
    ]


READING = [
    ("GET", "/api/status", {}),
    ("GET", "/api/state", {}),
    ("GET", "/api/config", {}),
    ("GET", "/api/map", {}),
    ("GET", "/api/map/figure.svg", {}),
    ("GET", "/api/map/figure.png", {}),
    ("GET", "/api/route", {}),
    ("POST", "/api/plan", {"json": {"goals": [{"x": 0.0, "y": 0.8}]}}),
]


def _call(h: Harness, method: str, path: str, kw: dict[str, Any], **extra: Any) -> Any:
    headers = {**extra.pop("headers", {})}
    return h.client.request(method, path, headers=headers, **kw, **extra)


@pytest.mark.parametrize(
    "headers",
    [
        {},
        {"Authorization": "Bearer wrong-token-0123456789"},
        {"Authorization": f"Basic {TOKEN}"},
        {"Authorization": TOKEN},
        {"Authorization": "Bearer "},
    ],
    ids=["none", "wrong", "basic-scheme", "no-scheme", "empty"],
)
def test_acting_needs_the_token(h: Harness, headers: dict[str, str]) -> None:
    for method, path, kw in _acting(h):
        r = _call(h, method, path, kw, headers=headers)
        assert r.status_code == 401, (method, path, r.text)
        assert "token" in r.json()["detail"] and r.headers["www-authenticate"] == "Bearer"
    r = _call(h, "POST", "/api/start", {"json": {"mode": "circle"}}, params={"token": "nope"})
    assert r.status_code == 401
    assert h.get("/api/status").json()["mode"] == "idle"  # nothing happened


@pytest.mark.parametrize("via", ["header", "lowercase-scheme", "query"])
def test_acting_with_the_right_token(h: Harness, via: str) -> None:
    for method, path, kw in _acting(h):
        if via == "header":
            r = _call(h, method, path, kw, headers=AUTH)
        elif via == "lowercase-scheme":
            r = _call(h, method, path, kw, headers={"Authorization": f"bearer {TOKEN}"})
        else:
            r = _call(h, method, path, kw, params={"token": TOKEN})
        assert r.status_code == 200, (method, path, r.text)


def test_reading_is_open_by_default(h: Harness) -> None:
    for method, path, kw in READING:
        assert _call(h, method, path, kw).status_code == 200, path


def test_auth_read_protects_reading(make_harness: Callable[..., Harness]) -> None:
    h = make_harness(auth_read=True)
    for method, path, kw in [*READING, ("GET", "/api/camera.jpg", {})]:
        r = _call(h, method, path, kw)
        assert r.status_code == 401, (path, r.text)
        r = _call(h, method, path, kw, headers={"Authorization": "Bearer wrong-wrong-wrong"})
        assert r.status_code == 401, path
    for method, path, kw in READING:
        assert _call(h, method, path, kw, headers=AUTH).status_code == 200, path
        assert _call(h, method, path, kw, params={"token": TOKEN}).status_code == 200, path
    assert h.get("/api/config", headers=AUTH).json()["auth_read"] is True
    # the page itself stays reachable, so a person can type the token into it
    assert h.get("/").status_code == 200 and h.get("/web/app.js").status_code == 200


def test_stop_needs_no_token_also_with_auth_read(make_harness: Callable[..., Harness]) -> None:
    h = make_harness(auth_read=True)
    assert h.post("/api/start", json={"mode": "circle"}).status_code == 200
    h.step(2)
    assert h.svc.car.drive.state.speed > 0
    r = h.client.post("/api/stop", headers={"Authorization": "Bearer wrong-wrong-wrong"})
    assert r.status_code == 200
    assert h.svc.car.drive.state.speed == 0.0
    assert h.get("/api/status", headers=AUTH).json()["mode"] == "idle"


# -- validation ---------------------------------------------------------------------------------
BAD = [
    # (path, raw body, words the detail must contain)
    ("/api/goal", '{"x": NaN, "y": 0}', ["x", "finite"]),
    ("/api/goal", '{"x": 0, "y": Infinity}', ["y", "finite"]),
    ("/api/goal", '{"x": 0, "y": -Infinity}', ["y", "finite"]),
    ("/api/goal", '{"x": 1e999, "y": 0}', ["x", "finite"]),
    ("/api/goal", '{"x": "inf", "y": 0}', ["x", "number"]),
    ("/api/goal", '{"x": "1.5", "y": 0}', ["x", "number"]),
    ("/api/goal", '{"x": "one", "y": 0}', ["x", "number"]),
    ("/api/goal", '{"x": true, "y": 0}', ["x", "number"]),
    ("/api/goal", '{"x": null, "y": 0}', ["x", "number"]),
    ("/api/goal", '{"x": [1], "y": 0}', ["x", "number"]),
    ("/api/goal", '{"x": 0}', ["y", "required"]),
    ("/api/goal", "{}", ["x", "y", "required"]),
    ("/api/goal", '{"x": 0, "y": 0, "planner": "astar"}', ["planner", "voronoi", "visibility"]),
    ("/api/goal", '{"x": 0, "y": 0, "planner": 3}', ["planner"]),
    ("/api/goal", '{"x": 0, "y": 0, "speed": 2}', ["speed", "not a field"]),
    ("/api/goal", '{"x": 0, "y": 0, "heading": 90}', ["heading", "radians"]),
    ("/api/goal", '{"x": 0, "y": 0, "heading": NaN}', ["heading", "finite"]),
    ("/api/goal", "not json", ["not valid JSON"]),
    ("/api/goal", '{"x": 0, "y": ', ["not valid JSON"]),
    ("/api/goal", "[1, 2]", ["JSON object"]),
    ("/api/goal", '"x"', ["JSON object"]),
    ("/api/goal", "", ["needs a JSON body"]),
    ("/api/route", '{"goals": []}', ["goals", "at least one"]),
    ("/api/route", "{}", ["goals", "required"]),
    ("/api/route", '{"goals": {"x": 0, "y": 0}}', ["goals", "list"]),
    ("/api/route", '{"goals": [{"x": 0, "y": 0}, {"x": NaN, "y": 0}]}', ["goals.1.x", "finite"]),
    ("/api/route", '{"goals": [{"x": 0, "y": 0, "z": 1}]}', ["goals.0.z", "not a field"]),
    ("/api/route", json.dumps({"goals": [{"x": 0, "y": 0}] * 51}), ["goals", "50"]),
    ("/api/route", '{"goals": [{"x": 0, "y": 0}], "planner": "rrt"}', ["planner"]),
    ("/api/plan", '{"goals": []}', ["goals", "at least one"]),
    ("/api/start", "{}", ["mode", "required"]),
    ("/api/start", '{"mode": "fly"}', ["mode", "circle", "goal"]),
    ("/api/start", '{"mode": "goal"}', ["needs a 'goal'"]),
    ("/api/start", '{"mode": "goal", "route": []}', ["route", "at least one"]),
    ("/api/start", '{"mode": "circle", "goal": {"x": 0, "y": 0}}', ["circle", "no goal"]),
    ("/api/start", '{"mode": "circle", "route": [{"x": 0, "y": 0}]}', ["circle", "no goal"]),
    (
        "/api/start",
        '{"mode": "goal", "goal": {"x": 0, "y": 0}, "route": [{"x": 0, "y": 0}]}',
        ["either", "not both"],
    ),
    ("/api/start", '{"mode": "goal", "goal": {"x": "a", "y": 0}}', ["goal.x", "number"]),
]


@pytest.mark.parametrize(("path", "body", "words"), BAD, ids=[f"{p}:{b[:40]}" for p, b, _ in BAD])
def test_bad_input_is_a_422_a_person_understands(
    h: Harness, path: str, body: str, words: list[str]
) -> None:
    r = h.post(path, content=body, headers={"Content-Type": "application/json"})
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert isinstance(detail, str) and 0 < len(detail) < 300
    for w in words:
        assert w in detail, (w, detail)
    for jargon in ("Traceback", "pydantic", "model_attributes_type", "loc", "body."):
        assert jargon not in detail, detail
    assert h.get("/api/status").json()["mode"] == "idle"  # nothing was started


def _map_file(h: Harness) -> dict[str, Any]:
    mapped(h, 40)
    saved = h.get("/api/map").json()
    h.post("/api/stop", auth=False)
    return saved


BAD_MAPS: list[tuple[str, Callable[[dict[str, Any]], Any], str]] = [
    ("truncated", lambda m: json.dumps(m)[:200], "not valid JSON"),
    ("binary", lambda m: b"\x89PNG\r\n\x1a\n\x00\x00", "the uploaded map"),
    ("foreign-json", lambda m: '{"type": "FeatureCollection", "features": []}', "not a picar"),
    ("a-list", lambda m: "[1, 2, 3]", "the uploaded map"),
    ("newer-version", lambda m: json.dumps({**m, "version": 99}), "version 99"),
    ("no-pose", lambda m: json.dumps({k: v for k, v in m.items() if k != "pose"}), "pose"),
    ("nan-pose", lambda m: json.dumps({**m, "pose": [float("nan"), 0, 0]}), "pose"),
    ("nested-deep", lambda m: "[" * 100_000 + "]" * 100_000, "not a picar-slam map"),
    ("empty", lambda m: "", "send the map file"),
]


@pytest.mark.parametrize(("name", "make", "words"), BAD_MAPS, ids=[b[0] for b in BAD_MAPS])
def test_a_bad_map_upload_is_a_422_and_keeps_the_map(
    h: Harness, name: str, make: Callable[[dict[str, Any]], Any], words: str
) -> None:
    saved = _map_file(h)
    before = h.get("/api/state").json()["landmarks"]
    r = h.post("/api/map/load", content=make(saved))
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert words in detail, detail
    assert "/tmp" not in detail, detail  # no server-side temporary path in the message
    assert h.get("/api/state").json()["landmarks"] == before


def test_a_huge_map_upload_is_refused_early(h: Harness) -> None:
    r = h.post("/api/map/load", content=b" " * 20_000_001)
    assert r.status_code == 413 and "at most" in r.json()["detail"]
    # refused from its declared length, before reading it (a Pi has little memory to spare)
    r = h.post("/api/map/load", content=b"{}", headers={"Content-Length": "900000000"})
    assert r.status_code == 413 and "at most" in r.json()["detail"]


# -- property: nothing answers 500 ---------------------------------------------------------------
def _resolve(schema: dict[str, Any], spec: dict[str, Any]) -> dict[str, Any]:
    while "$ref" in schema:
        name = schema["$ref"].rsplit("/", 1)[-1]
        schema = spec["components"]["schemas"][name]
    return schema


def mostly(good: st.SearchStrategy[Any], bad: st.SearchStrategy[Any], n: int = 7):
    """``good`` n times in n + 1, else ``bad``."""
    return st.integers(0, n).flatmap(lambda k: good if k else bad)


NUMBERS = mostly(
    st.floats(-2.5, 2.5),
    st.one_of(
        st.floats(allow_nan=True, allow_infinity=True),
        st.integers(-10, 10),
        st.sampled_from([1e308, -1e308, 5e-324, 2.0, -2.0, 1.5, -1.5, 0.0, 4 * math.pi + 1e-9]),
    ),
    n=2,
)
JUNK = st.recursive(
    st.none() | st.booleans() | NUMBERS | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner),
    max_leaves=8,
)


def from_schema(schema: dict[str, Any], spec: dict[str, Any]) -> st.SearchStrategy[Any]:
    """A strategy of values shaped by an OpenAPI schema, often valid, sometimes not."""
    s = _resolve(schema, spec)
    if "anyOf" in s:
        strat = st.one_of([from_schema(x, spec) for x in s["anyOf"]])
    elif "enum" in s:
        strat = st.sampled_from(s["enum"])
    elif s.get("type") == "object" and "properties" in s:
        props = {k: from_schema(v, spec) for k, v in s["properties"].items()}
        required = set(s.get("required", []))
        strat = st.fixed_dictionaries(
            {k: v for k, v in props.items() if k in required},
            optional={k: v for k, v in props.items() if k not in required},
        )
    elif s.get("type") == "array":
        strat = st.lists(
            from_schema(s.get("items", {}), spec),
            min_size=s.get("minItems", 0),
            max_size=min(s.get("maxItems", 4), 4),
        )
    elif s.get("type") in ("number", "integer"):
        strat = NUMBERS
    elif s.get("type") == "string":
        strat = st.text(max_size=10)
    elif s.get("type") == "null":
        strat = st.none()
    else:
        strat = JUNK
    return mostly(strat, JUNK)  # mostly well-shaped, sometimes anything


def operations(spec: dict[str, Any]) -> list[tuple[str, str, dict[str, Any] | None]]:
    ops = []
    for path, methods in spec["paths"].items():
        if path.endswith(".mjpeg"):  # an endless stream; the browser test reads it
            continue
        for method, op in methods.items():
            body = op.get("requestBody", {}).get("content", {}).get("application/json", {})
            ops.append((method.upper(), path, body.get("schema")))
    return ops


@pytest.fixture(scope="module")
def spec() -> dict[str, Any]:
    from server.api import create_app

    return create_app(no_service, with_viser=False, run_loop=False).openapi()


def test_the_property_walk_covers_every_endpoint(spec: dict[str, Any]) -> None:
    ops = {(m, p) for m, p, _ in operations(spec)}
    assert len(ops) == 18 and ("POST", "/api/map/load") in ops and ("POST", "/api/stop") in ops
    assert ("POST", "/api/drive") in ops


@st.composite
def api_calls(draw: st.DrawFn, spec: dict[str, Any]) -> tuple[str, str, dict[str, Any]]:
    ops = operations(spec)
    ops += [op for op in ops if op[2] is not None] * 2  # the ones with a body, more often
    method, path, schema = draw(st.sampled_from(ops))
    kw: dict[str, Any] = {}
    auth = draw(st.sampled_from(["header", "header", "query", "none", "wrong"]))
    if auth == "header":
        kw["headers"] = dict(AUTH)
    elif auth == "query":
        kw["params"] = {"token": TOKEN}
    elif auth == "wrong":
        text = st.text(st.characters(max_codepoint=255, exclude_categories=["Cc"]), max_size=20)
        kw["headers"] = {
            "Authorization": draw(text.map(lambda t: ("Bearer " + t).encode("latin-1")))
        }
    if schema is not None:
        value = draw(from_schema(schema, spec))
        raw = json.dumps(value, allow_nan=True)
        if draw(st.integers(0, 9)) == 0:
            raw = raw[: draw(st.integers(0, len(raw)))]  # cut short
        kw["content"] = raw
        kw.setdefault("headers", {})["Content-Type"] = "application/json"
    return method, path, kw


def test_nothing_answers_500(make_harness: Callable[..., Harness], spec: dict[str, Any]) -> None:
    h = make_harness()
    mapped(h, 30)  # a map with landmarks, so planning has obstacles to plan around
    seen: set[tuple[str, str, int]] = set()

    @settings(
        max_examples=250,
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )
    @given(call=api_calls(spec))
    @example(call=("POST", "/api/start", {"json": {"mode": "circle"}, "headers": AUTH}))
    @example(call=("POST", "/api/goal", {"json": {"x": 0.0, "y": 0.0}, "headers": AUTH}))
    @example(call=("POST", "/api/start", {"json": {"mode": "circle"}, "params": {"token": ""}}))
    @example(call=("POST", "/api/stop", {}))
    def walk(call: tuple[str, str, dict[str, Any]]) -> None:
        method, path, kw = call
        r = h.client.request(method, path, **kw)
        assert r.status_code < 500, (method, path, kw, r.status_code, r.text[:300])
        seen.add((method, path, r.status_code))
        if r.status_code >= 400:
            detail = r.json()["detail"]
            assert isinstance(detail, str) and detail, r.text
        h.step()  # the loop moves on between calls (routes progress, faults show)

    walk()
    codes = {c for _, _, c in seen}
    assert {200, 401, 422} <= codes, seen  # the walk reached valid, refused and invalid calls
    assert {p for _, p, c in seen if c == 200} >= {"/api/goal", "/api/start", "/api/stop"}


def test_the_token_here_is_the_services(h: Harness) -> None:
    assert h.svc.token == TOKEN == h.token


def test_status_and_state_are_the_latest_published_never_stale(h: Harness) -> None:
    from server.api import state_out

    assert h.post("/api/start", json={"mode": "circle"}).status_code == 200
    for _ in range(5):
        h.step()
        for _ in range(3):  # repeated polls of one published state: the same answer
            got = h.get("/api/state").json()
            want = json.loads(state_out(h.svc.loop.latest).model_dump_json())
            assert got == want
        assert h.get("/api/status").json()["step"] == h.svc.loop.latest.step == h.steps
    h.post("/api/stop", auth=False)  # an action republishes between steps: seen at once
    assert h.get("/api/state").json()["mode"] == "idle"
    assert h.get("/api/status").json()["message"] == "stopped from the API"


def test_a_published_state_is_rendered_once_off_the_loops_thread(h: Harness) -> None:
    import threading

    from server.service import PUBLISH_THREAD

    app = h.client.app
    cache = app.state.caches["state"]
    builds: list[str] = []
    build = cache._build

    def counting(svc: Any, s: Any) -> Any:
        builds.append(threading.current_thread().name)
        return build(svc, s)

    cache._build = counting
    h.get("/api/state")  # someone polls: from now on each published state is prerendered
    builds.clear()
    for _ in range(3):
        h.step()  # the loop's step (here on the test's thread) only hands the state over
        assert h.svc.publishing.flush(5.0)
        body = cache.peek(h.svc.loop.latest)
        assert body is not None  # ready before anyone asks
        for _ in range(3):  # many readers, one build: the same bytes
            assert h.get("/api/state").content == body
    assert builds == [PUBLISH_THREAD] * 3, builds
