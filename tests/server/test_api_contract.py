"""The API's contract under hostile input: odd strings, bad hosts, big bodies, the token kept
out of the logs, and an OpenAPI document that says what the server does."""

from __future__ import annotations

import json
import math
import socket
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from server.http_guard import HostAllowList, host_name, machine_addresses
from tests.server.conftest import no_service

Harness = Any  # tests/server/conftest.py (conftest cannot be imported here)
TOKEN = "test-token-0123456789abcdef"  # = conftest.TOKEN
AUTH = {"Authorization": f"Bearer {TOKEN}"}
JSON = {**AUTH, "Content-Type": "application/json"}


def test_a_lone_surrogate_in_a_string_is_a_422_not_a_500(h: Harness) -> None:
    body = b'{"x": 0, "y": 0, "planner": "\\ud800"}'
    r = h.client.post("/api/goal", content=body, headers=JSON)
    assert r.status_code == 422, r.text
    assert "planner" in r.json()["detail"]
    r = h.client.post("/api/goal", content=b'{"x": 0, "y": 0, "\\udfff": 1}', headers=JSON)
    assert r.status_code == 422, r.text
    assert "surrogate" in r.json()["detail"], r.json()


# -- Host allow-list (DNS rebinding) -------------------------------------------------------------
@pytest.mark.parametrize(
    "host",
    [
        "localhost",
        "localhost:8000",
        "127.0.0.1:8000",
        "[::1]:8000",
        socket.gethostname(),
        f"{socket.gethostname()}.local:8000",
        "testserver",  # the harness's allowed_hosts
    ],
)
def test_the_cars_own_names_are_answered(h: Harness, host: str) -> None:
    assert h.get("/api/status", headers={"Host": host}).status_code == 200
    assert h.post("/api/stop", headers={"Host": host}).status_code == 200


@pytest.mark.parametrize(
    "host", ["evil.example", "evil.example:8000", "192.0.2.66", "[2001:db8::9]"]
)
def test_another_host_is_refused_with_what_to_configure(h: Harness, host: str) -> None:
    for r in (
        h.get("/api/state", headers={"Host": host}),
        h.get("/", headers={"Host": host}),
        h.post("/api/goal", json={"x": 0.3, "y": 0.0}, headers={"Host": host}),
    ):
        assert r.status_code == 400, r.text
        detail = r.json()["detail"]
        assert "allowed_hosts" in detail and host_name(host) in detail, detail
    assert h.get("/api/status").json()["mode"] == "idle"  # the goal was not taken


def test_configured_names_are_answered(make_harness: Callable[..., Harness]) -> None:
    h = make_harness(allowed_hosts=["testserver", "PiCar.LAN"])
    assert h.get("/api/status", headers={"Host": "picar.lan:8000"}).status_code == 200
    assert h.get("/api/status", headers={"Host": "picar.lan.evil"}).status_code == 400


def test_listening_on_every_address_answers_the_machines_addresses() -> None:
    allowed = HostAllowList("0.0.0.0")
    addresses = machine_addresses()
    assert addresses  # at least the resolver's answer for the hostname
    for a in addresses:
        assert allowed.allows(f"[{a}]:8000" if ":" in a else f"{a}:8000"), a
    assert not allowed.allows("192.0.2.66")
    assert HostAllowList("192.168.7.2").allows("192.168.7.2:8000")
    assert not HostAllowList("127.0.0.1").allows("192.168.7.2:8000")


def test_a_new_address_is_looked_up_again() -> None:
    found = {"10.0.0.5"}
    allowed = HostAllowList("0.0.0.0", lookup=lambda _h: set(found))
    assert not allowed.allows("10.0.0.6")
    found.add("10.0.0.6")  # the Wi-Fi got a new address
    allowed.refreshed -= 10.0
    assert allowed.allows("10.0.0.6")


# -- body-size limit -----------------------------------------------------------------------------
def test_a_large_json_body_is_refused_on_every_endpoint(h: Harness) -> None:
    big = json.dumps({"x": 0.3, "y": 0.0, "pad": "x" * 70_000})
    for path in ("/api/goal", "/api/route", "/api/plan", "/api/start", "/api/stop"):
        r = h.post(path, content=big, headers={"Content-Type": "application/json"})
        assert r.status_code == 413, (path, r.text)
        assert "64 KiB" in r.json()["detail"] and "/api/map/load" in r.json()["detail"]
    assert h.get("/api/status").json()["mode"] == "idle"


def test_a_body_is_refused_from_its_declared_length_before_the_endpoint_runs(h: Harness) -> None:
    h.post("/api/start", json={"mode": "circle"})
    r = h.post("/api/stop", auth=False, content=b"{}", headers={"Content-Length": "900000"})
    assert r.status_code == 413
    assert h.get("/api/status").json()["mode"] == "circle"  # refused, not half-run
    assert h.get("/api/state", headers={"Content-Length": "900000"}).status_code == 413


def test_a_streamed_body_is_refused_as_it_grows(h: Harness) -> None:
    def chunks() -> Iterator[bytes]:
        yield b'{"x": 0.3, "y": 0.0, "pad": "'
        for _ in range(100):
            yield b"x" * 1000
        yield b'"}'

    r = h.post("/api/goal", content=chunks(), headers={"Content-Type": "application/json"})
    assert r.status_code == 413, r.text
    assert "at most" in r.json()["detail"]


def test_the_map_upload_keeps_its_larger_limit(h: Harness) -> None:
    r = h.post("/api/map/load", content=b" " * 1_000_000 + b"[]")
    assert r.status_code == 422, r.text  # read and refused as a map, not for its size


def test_the_body_limit_is_configurable(make_harness: Callable[..., Harness]) -> None:
    h = make_harness(max_body_bytes=10)
    r = h.post("/api/goal", json={"x": 0.3, "y": 0.0})
    assert r.status_code == 413 and "at most 10 bytes" in r.json()["detail"]


# -- uploaded maps -------------------------------------------------------------------------------
def test_a_map_at_an_implausible_pose_is_refused_and_the_car_keeps_its_own(h: Harness) -> None:
    saved = h.get("/api/map").json()
    before = h.get("/api/state").json()["pose"]
    r = h.post("/api/map/load", json={**saved, "pose": [1e308, 1e308, 1e308]})
    assert r.status_code == 422, r.text
    assert "'pose'" in r.json()["detail"] and "1000" in r.json()["detail"]
    assert h.get("/api/state").json()["pose"] == before


# -- the OpenAPI document says what the server does ----------------------------------------------
@pytest.fixture(scope="module")
def spec() -> dict[str, Any]:
    from server.api import create_app

    return create_app(no_service, with_viser=False, run_loop=False).openapi()


def _ops(spec: dict[str, Any]) -> Iterator[tuple[str, str, dict[str, Any]]]:
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            yield method, path, op


def _schema(spec: dict[str, Any], response: dict[str, Any]) -> dict[str, Any]:
    ref = response["content"]["application/json"]["schema"]["$ref"]
    return spec["components"]["schemas"][ref.rsplit("/", 1)[1]]


def test_422_is_documented_as_the_message_it_is(spec: dict[str, Any], h: Harness) -> None:
    for method, path, op in _ops(spec):
        schema = _schema(spec, op["responses"]["422"])
        assert schema["properties"]["detail"]["type"] == "string", (method, path)
    r = h.post("/api/goal", json={"x": "a", "y": 0})
    assert isinstance(r.json()["detail"], str) and isinstance(r.json()["errors"], list)


@pytest.mark.parametrize(
    ("path", "media"),
    [
        ("/api/map/figure.svg", "image/svg+xml"),
        ("/api/map/figure.png", "image/png"),
        ("/api/camera.jpg", "image/jpeg"),
        ("/api/camera.mjpeg", "multipart/x-mixed-replace; boundary=frame"),
    ],
)
def test_images_are_documented_as_images(spec: dict[str, Any], path: str, media: str) -> None:
    responses = spec["paths"][path]["get"]["responses"]
    assert list(responses["200"]["content"]) == [media]
    assert list(responses["401"]["content"]) == ["application/json"]  # errors stay JSON


def test_every_refusal_is_documented_where_it_can_happen(spec: dict[str, Any]) -> None:
    acting = {("post", p) for p in ("/api/start", "/api/goal", "/api/route", "/api/map/reset")}
    acting |= {("post", "/api/map/load"), ("post", "/api/fault/clear"), ("delete", "/api/route")}
    for method, path, op in _ops(spec):
        codes = set(op["responses"])
        assert {"400", "413", "422"} <= codes, (method, path)
        if (method, path) != ("post", "/api/stop"):
            assert "401" in codes, (method, path)  # acting, or reading with auth_read
    for path in ("/api/start", "/api/goal", "/api/route", "/api/plan"):
        assert "409" in spec["paths"][path]["post"]["responses"], path
    assert acting <= {(m, p) for m, p, _ in _ops(spec)}


def test_the_heading_bounds_of_the_schema_are_the_servers(spec: dict[str, Any], h: Harness) -> None:
    heading = spec["components"]["schemas"]["GoalIn"]["properties"]["heading"]
    top = heading["maximum"]
    assert heading["minimum"] == -top and top == pytest.approx(4 * math.pi)
    assert (
        h.post("/api/plan", json={"goals": [{"x": 0.3, "y": 0.0, "heading": top}]}).status_code
        == 200
    )
    over = math.nextafter(top, math.inf)
    r = h.post("/api/plan", json={"goals": [{"x": 0.3, "y": 0.0, "heading": over}]})
    assert r.status_code == 422 and "radians" in r.json()["detail"]


def test_a_wrong_method_names_every_method_the_path_takes(h: Harness) -> None:
    r = h.client.request("OPTIONS", "/api/route")
    assert r.status_code == 405
    assert set(r.headers["allow"].split(", ")) >= {"GET", "POST", "DELETE"}
    assert "use" in r.json()["detail"]
    assert h.client.put("/api/stop").headers["allow"] == "POST"
