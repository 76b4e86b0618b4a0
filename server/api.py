"""The REST API (FastAPI; OpenAPI docs at ``/docs``) and the dashboard's static files.

Reading endpoints are open unless ``service.auth_read`` is set; acting endpoints need the bearer
token (``Authorization: Bearer TOKEN``, or ``?token=TOKEN`` for links and <img> tags), except
stop: it is the emergency stop, open to anyone who can reach the car, always accepted - also in
fault - and stops the motors at once. Bad input gets a 422 with a
message a person understands; an impossible goal a 409 with the reason; nothing answers 500.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import threading
import time
from collections.abc import AsyncIterator, Callable, Sequence
from typing import Annotated, Any

import cv2
import numpy as np
from fastapi import APIRouter, Depends, FastAPI, Header, HTTPException, Query, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response, StreamingResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

import web
from navigation.path import NoPathError
from navigation.path import Path as NavPath
from server.api_docs import (
    ACT,
    EVERY,
    JPEG,
    MAP_FILE_SCHEMA,
    MAX_MAP_BYTES,
    MJPEG,
    PNG,
    READ,
    REFUSED,
    SVG,
    error_response,
    media_response,
)
from server.auth import redact_access_log, token_matches
from server.figure import map_png, map_svg
from server.http_guard import Guard, GuardMiddleware, HostAllowList
from server.laps import LapChart
from server.loop import LoopFaultError
from server.manual import COMMAND_LIFETIME_S, SEND_PERIOD_S
from server.mapfile import MapFileError, filter_from_json
from server.models import (
    Ack,
    ConfigOut,
    DriveOut,
    DriveRequest,
    Ellipse,
    GoalIn,
    GoalRequest,
    LandmarkOut,
    LapMarkOut,
    LapsOut,
    ManualOut,
    PathOut,
    PlanOut,
    PoseOut,
    RouteOut,
    RouteRequest,
    StartRequest,
    StateOut,
    StatusOut,
    TruthOut,
    ValidationErrorOut,
)
from server.perception import Perceived
from server.service import Service
from server.state import GoalPose, LoopState, RouteProgress
from server.version import package_version
from slam import ellipse as slam_ellipse

log = logging.getLogger(__name__)

AXES_ONLY = 3  # outline points of an ellipse whose axes alone are sent (the fewest allowed)


def _service(request: Request) -> Service:
    return request.app.state.service


def _check(request: Request, authorization: str | None, token: str | None) -> None:
    svc = _service(request)
    if not token_matches(svc.token, authorization, token):
        raise HTTPException(
            status_code=401,
            detail="this action needs the API token: send 'Authorization: Bearer TOKEN' "
            "(the token is printed at start-up and stored in the token file)",
            headers={"WWW-Authenticate": "Bearer"},
        )


async def require_token(
    request: Request,
    authorization: Annotated[str | None, Header()] = None,
    token: Annotated[str | None, Query(description="the API token, for links")] = None,
) -> None:
    _check(request, authorization, token)


async def read_access(
    request: Request,
    authorization: Annotated[str | None, Header()] = None,
    token: Annotated[
        str | None, Query(description="the API token, if reading is protected")
    ] = None,
) -> None:
    if _service(request).config.service.auth_read:
        _check(request, authorization, token)


class PublishedCache:
    """The JSON of a response, built once per published loop state however many readers ask
    for it (the loop publishes at 2 Hz; dashboards poll much more often). Keyed by the identity
    of the state object the loop holds. Reading a built body is one attribute read (no lock);
    building takes a lock, so a reader that comes while the state is being built waits for that
    build instead of making its own."""

    def __init__(self, build: Callable[[Service, LoopState], BaseModel]) -> None:
        self._build = build
        self._build_lock = threading.Lock()
        self._entry: tuple[LoopState | None, bytes] = (None, b"")

    def peek(self, state: LoopState) -> bytes | None:
        key, body = self._entry  # one atomic read of the (state, body) pair
        return body if key is state else None

    def render(self, svc: Service, state: LoopState) -> bytes:
        cached = self.peek(state)
        if cached is not None:
            return cached
        with self._build_lock:
            cached = self.peek(state)
            if cached is not None:  # built while this reader waited for the lock
                return cached
            body = self._build(svc, state).model_dump_json().encode()
            self._entry = (state, body)
        return body


def _status_model(svc: Service, s: LoopState) -> StatusOut:
    return StatusOut(
        mode=s.mode,
        running=s.mode != "idle",
        fault=s.fault,
        simulated=s.simulated,
        message=s.message,
        step=s.step,
        stamp=s.stamp,
        health=s.health,
    )


class Prerender:
    """A loop publisher that renders the cached responses as soon as a state is published -
    while someone polls (a request in the last ``keep_s``) - so that requests find them ready
    instead of building them on the request path. It runs off the loop's thread (on the
    service's publishing :class:`~server.offthread.OffThread`, before the view) and skips a
    state the loop has already replaced."""

    def __init__(self, svc: Service, caches: dict[str, PublishedCache], keep_s: float = 10.0):
        self.svc = svc
        self.caches = caches
        self.keep_s = keep_s
        self.last_request = -math.inf

    def publish(self, state: LoopState) -> None:
        if time.monotonic() - self.last_request > self.keep_s:
            return
        for cache in self.caches.values():
            if self.svc.loop.latest is not state:  # superseded: the next publish renders it
                return
            cache.render(self.svc, state)


async def _published(request: Request, name: str) -> Response:
    """A cached response of the latest state: served on the event loop when cached (no thread
    hop), built in a worker thread otherwise (never blocking the loop's scheduler)."""
    svc = _service(request)
    cache: PublishedCache = request.app.state.caches[name]
    request.app.state.prerender.last_request = time.monotonic()
    state = svc.loop.latest
    body = cache.peek(state)
    if body is None:
        body = await asyncio.to_thread(cache.render, svc, state)
    return Response(body, media_type="application/json")


def _triple(v: Sequence[float] | np.ndarray) -> tuple[float, float, float]:
    """A pose or waypoint (x, y, theta) as three floats (ValueError unless it has three)."""
    x, y, theta = (float(a) for a in v)
    return (x, y, theta)


def _ellipse(e: slam_ellipse.Ellipse) -> Ellipse:
    return Ellipse(semi_major=e.semi_major, semi_minor=e.semi_minor, angle=e.angle)


def _route_out(r: RouteProgress | None) -> RouteOut | None:
    if r is None:
        return None
    return RouteOut(
        goals=[GoalIn(x=g.x, y=g.y, heading=g.heading) for g in r.goals],
        leg=r.leg,
        planner=r.planner,
        state=r.state,
        reason=r.reason,
        distance_remaining_m=r.distance_remaining_m,
    )


def _path_out(p: NavPath) -> PathOut:
    return PathOut(
        waypoints=[_triple(w) for w in p.waypoints],
        length_m=float(p.length_m),
        clearance_m=float(p.clearance_m),
        planner=p.planner,
    )


def state_out(s: LoopState, trail_points: int = 400) -> StateOut:
    """The published loop state as the API's response model."""
    refs = s.reference_landmarks
    ellipses = slam_ellipse.covariance_ellipses(  # all at once: one eigen-decomposition
        np.array([lm.mean for lm in s.landmarks]).reshape(-1, 2),
        np.array([lm.cov for lm in s.landmarks]).reshape(-1, 2, 2),
        0.95,
        AXES_ONLY,
    )
    landmarks = []
    for lm, ellipse in zip(s.landmarks, ellipses, strict=True):
        ref = refs.get(lm.landmark_id)
        err = float(np.hypot(*(lm.mean - np.asarray(ref)[:2]))) if ref is not None else None
        landmarks.append(
            LandmarkOut(
                id=lm.landmark_id,
                x=float(lm.mean[0]),
                y=float(lm.mean[1]),
                cov=lm.cov.tolist(),
                ellipse=_ellipse(ellipse),
                error_m=err,
            )
        )
    trail = s.trail[:, :2]
    if len(trail) > trail_points:
        idx = np.linspace(0, len(trail) - 1, trail_points).astype(int)
        trail = trail[idx]
    truth = None
    if s.truth is not None:
        truth = TruthOut(
            pose=_triple(s.truth.pose),
            landmarks={k: (float(v[0]), float(v[1])) for k, v in s.truth.landmarks.items()},
        )
    return StateOut(
        step=s.step,
        stamp=s.stamp,
        mode=s.mode,
        fault=s.fault,
        pose=PoseOut(
            x=float(s.pose[0]),
            y=float(s.pose[1]),
            theta=float(s.pose[2]),
            cov=s.pose_cov.tolist(),
            ellipse=_ellipse(
                slam_ellipse.covariance_ellipse(s.pose[:2], s.pose_cov[:2, :2], 0.95, AXES_ONLY)
            ),
        ),
        landmarks=landmarks,
        path=[_triple(w) for w in s.path] if s.path is not None else None,
        route=_route_out(s.route),
        command=(float(s.command[0]), float(s.command[1])),
        truth=truth,
        surveyed={k: (float(v[0]), float(v[1])) for k, v in s.surveyed.items()},
        trail=trail.tolist(),  # plain floats in one call: 400 points, every state
        odometry=s.odometry,
        laps=_laps_out(s.laps),
    )


def _laps_out(chart: LapChart) -> LapsOut:
    marks = [LapMarkOut(**dataclasses.asdict(m)) for m in chart.marks]
    return LapsOut(laps=chart.laps, marks=marks)


def _goals(items: list[GoalIn]) -> list[GoalPose]:
    return [GoalPose(g.x, g.y, g.heading) for g in items]


async def _start_route(svc: Service, goals: list[GoalPose], planner: str | None) -> PlanOut:
    try:
        legs = await asyncio.to_thread(svc.loop.start_route, goals, planner)
    except NoPathError as exc:
        raise HTTPException(status_code=409, detail=str(exc)) from exc
    except LoopFaultError as exc:
        raise HTTPException(status_code=409, detail=str(exc)) from exc
    return PlanOut(
        legs=[_path_out(p) for p in legs],
        length_m=float(sum(p.length_m for p in legs)),
        route=_route_out(svc.loop.latest.route),
    )


def build_router() -> APIRouter:
    r = APIRouter(prefix="/api", responses=EVERY)
    read = [Depends(read_access)]
    act = [Depends(require_token)]
    refused = ACT | REFUSED

    @r.get("/status", responses=READ, response_model=StatusOut, dependencies=read)
    async def status(request: Request) -> Response:
        """Mode, fault and loop health (jitter, stage times, overruns, counters, a chart)."""
        return await _published(request, "status")

    @r.get("/state", responses=READ, response_model=StateOut, dependencies=read)
    async def state(request: Request) -> Response:
        """Pose and covariance, landmarks with covariances and 95 % ellipses, path, route,
        command, the trail, and the truth (simulation) or survey where known."""
        return await _published(request, "state")

    @r.get("/config", responses=READ, response_model=ConfigOut, dependencies=read)
    async def config(request: Request) -> ConfigOut:
        svc = _service(request)
        return ConfigOut(
            viser_port=svc.viser_port,
            arena=list(svc.bounds),
            auth_read=svc.config.service.auth_read,
            period_s=svc.config.loop.period_s,
            default_planner=svc.config.navigation.planner,
            simulated=svc.car.simulated,
            camera=svc.camera_model is not None,
            goal_area=list(svc.navigator.goal_area),
            manual=ManualOut(
                max_speed=svc.manual.max_speed,
                max_steering=svc.manual.max_steering,
                lifetime_s=COMMAND_LIFETIME_S,
                send_period_s=SEND_PERIOD_S,
            ),
        )

    @r.get("/map", dependencies=read, responses=READ)
    def download_map(request: Request) -> Response:
        svc = _service(request)
        text = svc.loop.map_json()
        return Response(
            text,
            media_type="application/json",
            headers={"Content-Disposition": 'attachment; filename="picar-map.json"'},
        )

    @r.get(
        "/map/figure.svg",
        dependencies=read,
        responses=READ | media_response(SVG, "the map as an SVG figure"),
        response_class=Response,
    )
    def figure_svg(request: Request) -> Response:
        svc = _service(request)
        return Response(map_svg(svc.loop.latest, svc.bounds), media_type=SVG)

    @r.get(
        "/map/figure.png",
        dependencies=read,
        responses=READ | media_response(PNG, "the map as a PNG figure"),
        response_class=Response,
    )
    def figure_png(request: Request) -> Response:
        svc = _service(request)
        return Response(map_png(svc.loop.latest, svc.bounds), media_type=PNG)

    @r.get(
        "/camera.jpg",
        dependencies=read,
        responses=READ
        | media_response(JPEG, "the newest camera image")
        | {404: error_response("no image")},
        response_class=Response,
    )
    def camera_jpg(request: Request) -> Response:
        jpg = request.app.state.jpeg.get(_service(request).loop.last_perceived)
        if jpg is None:
            raise HTTPException(404, "no camera image yet (or this car has no camera)")
        return Response(jpg, media_type=JPEG, headers={"Cache-Control": "no-store"})

    @r.get(
        "/camera.mjpeg",
        dependencies=read,
        responses=READ | media_response(MJPEG, "the camera as an MJPEG stream (JPEG parts)"),
        response_class=StreamingResponse,
    )
    async def camera_stream(request: Request) -> StreamingResponse:
        svc = _service(request)
        jpeg: JpegCache = request.app.state.jpeg

        async def frames() -> AsyncIterator[bytes]:
            last = None
            while not await request.is_disconnected():
                p = svc.loop.last_perceived
                if p.image is not None and p.newest_stamp != last:
                    last = p.newest_stamp
                    jpg = await asyncio.to_thread(jpeg.get, p)
                    if jpg is not None:
                        yield b"--frame\r\nContent-Type: image/jpeg\r\n\r\n" + jpg + b"\r\n"
                await asyncio.sleep(0.1)

        return StreamingResponse(frames(), media_type=MJPEG)

    @r.post("/start", response_model=PlanOut | Ack, dependencies=act, responses=refused)
    async def start(request: Request, body: StartRequest) -> PlanOut | Ack:
        svc = _service(request)
        if body.mode == "circle":
            if body.goal is not None or body.route is not None:
                raise HTTPException(422, "mode 'circle' takes no goal or route")
            try:  # off the event loop, like every other action: it republishes the state
                await asyncio.to_thread(svc.loop.start_circle)
            except LoopFaultError as exc:
                raise HTTPException(409, str(exc)) from exc
            return Ack(message="driving a circle")
        if body.goal is not None and body.route is not None:
            raise HTTPException(422, "give either 'goal' or 'route', not both")
        goals = body.route if body.route is not None else ([body.goal] if body.goal else None)
        if not goals:
            raise HTTPException(422, "mode 'goal' needs a 'goal' {x, y, heading?} or a 'route'")
        return await _start_route(svc, _goals(goals), body.planner)

    @r.post("/stop", response_model=Ack)
    def stop(request: Request) -> Ack:
        """The emergency stop: needs no token and is always accepted, also in fault."""
        _service(request).loop.stop("stopped from the API")
        return Ack(message="stopped: motors off")

    @r.post(
        "/drive",
        response_model=DriveOut,
        dependencies=act,
        responses=ACT | {409: error_response("the car is in fault")},
        description=f"Manual drive with a normalised stick. The command drives for "
        f"{COMMAND_LIFETIME_S} s (the dead-man rule) unless a newer one replaces it; then the car "
        f"stops. Send it about every {SEND_PERIOD_S} s while driving; the collision guard may "
        "slow, bend or stop it.",
    )
    def drive(request: Request, body: DriveRequest) -> DriveOut:
        svc = _service(request)
        command = svc.manual.command(body.throttle, body.steering)
        try:
            verdict = svc.loop.drive(command)
        except LoopFaultError as exc:
            raise HTTPException(409, str(exc)) from exc
        return DriveOut(
            speed=verdict.command.speed,
            steering=verdict.command.steering,
            guard=verdict.action,
            reason=verdict.reason,
            lifetime_s=COMMAND_LIFETIME_S,
        )

    @r.post("/goal", response_model=PlanOut, dependencies=act, responses=refused)
    async def goal(request: Request, body: GoalRequest) -> PlanOut:
        return await _start_route(_service(request), _goals([body]), body.planner)

    @r.post("/route", response_model=PlanOut, dependencies=act, responses=refused)
    async def route(request: Request, body: RouteRequest) -> PlanOut:
        return await _start_route(_service(request), _goals(body.goals), body.planner)

    @r.post(
        "/plan",
        response_model=PlanOut,
        dependencies=read,
        responses=READ | {409: error_response("no path")},
    )
    async def plan_only(request: Request, body: RouteRequest) -> PlanOut:
        svc = _service(request)
        try:
            legs = await asyncio.to_thread(svc.loop.plan_route, _goals(body.goals), body.planner)
        except NoPathError as exc:
            raise HTTPException(409, str(exc)) from exc
        return PlanOut(legs=[_path_out(p) for p in legs], length_m=sum(p.length_m for p in legs))

    @r.get("/route", responses=READ, response_model=RouteOut | None, dependencies=read)
    async def route_progress(request: Request) -> RouteOut | None:
        return _route_out(_service(request).loop.latest.route)

    @r.delete("/route", response_model=Ack, dependencies=act, responses=ACT)
    def cancel_route(request: Request) -> Ack:
        _service(request).loop.cancel_route()
        return Ack(message="route cancelled: motors off")

    @r.post("/map/reset", response_model=Ack, dependencies=act, responses=ACT)
    def reset_map(request: Request) -> Ack:
        _service(request).loop.reset_map()
        return Ack(message="map reset: landmarks forgotten, the car keeps its pose")

    @r.post(
        "/map/load",
        response_model=Ack,
        dependencies=act,
        responses=ACT | {422: error_response("not a picar-slam map file", ValidationErrorOut)},
        openapi_extra={
            "requestBody": {
                "required": True,
                "content": {"application/json": {"schema": MAP_FILE_SCHEMA}},
            }
        },
    )
    async def load_map(request: Request) -> Ack:
        svc = _service(request)
        raw = await request.body()  # at most MAX_MAP_BYTES: GuardMiddleware refuses more
        if not raw.strip():
            raise HTTPException(422, "send the map file (JSON, as saved by GET /api/map)")
        try:
            ekf = await asyncio.to_thread(
                filter_from_json,
                raw,
                svc.loop.settings.gate_chi2,
                svc.loop.settings.core.filter_start.calibration,
            )
        except MapFileError as exc:
            raise HTTPException(422, str(exc)) from exc
        except (RecursionError, ValueError, TypeError) as exc:  # nested too deep, odd values
            raise HTTPException(
                422, f"the uploaded map is not a picar-slam map file ({type(exc).__name__})"
            ) from exc
        svc.loop.replace_filter(ekf, f"map loaded: {len(ekf.landmark_ids)} landmarks")
        return Ack(message=f"map loaded with {len(ekf.landmark_ids)} landmarks; the car is idle")

    @r.post("/fault/clear", response_model=Ack, dependencies=act, responses=ACT)
    def clear_fault(request: Request) -> Ack:
        _service(request).loop.clear_fault()
        return Ack(message="fault cleared")

    return r


class JpegCache:
    """The newest camera image with its tags drawn, encoded once per perceived step however
    many streams and snapshot requests ask for it."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._key: Perceived | None = None
        self._jpg: bytes | None = None

    def get(self, p: Perceived) -> bytes | None:
        with self._lock:
            if self._key is p:
                return self._jpg
        jpg = _camera_jpeg(p)
        with self._lock:
            self._key, self._jpg = p, jpg
        return jpg


def _camera_jpeg(p: Perceived) -> bytes | None:
    if p.image is None:
        return None
    from vision.draw import draw_detections

    img = draw_detections(p.image.copy(), list(p.detections))
    ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 75])
    return jpg.tobytes() if ok else None


_MESSAGES = {
    "finite_number": "must be a finite number (not NaN or infinity)",
    "float_type": "must be a number (a JSON number such as 1.5, not a string or true/false)",
    "float_parsing": "must be a number (a JSON number such as 1.5)",
    "extra_forbidden": "is not a field of this request (see /docs for the fields it takes)",
    "missing": "is required",
    "model_attributes_type": "must be a JSON object {...}",
    "model_type": "must be a JSON object {...}",
    "dict_type": "must be a JSON object {...}",
    "list_type": "must be a list [...]",
    "too_short": "needs at least one item",
    "string_unicode": "holds a lone UTF-16 surrogate (such as \\ud800), which is not text",
}


def _validation_message(exc: RequestValidationError) -> str:
    """One line a person understands: ``goals.1.x: must be a finite number ...; y: is required``."""
    parts = []
    for e in exc.errors():
        kind = e.get("type", "")
        loc_items = list(e.get("loc", ()))
        if kind == "json_invalid":
            where = (e.get("ctx") or {}).get("error", "")
            parts.append(f"the body is not valid JSON ({where})" if where else "invalid JSON")
            continue
        if loc_items and loc_items[0] == "body":
            loc_items = loc_items[1:]
            if not loc_items and kind == "missing":
                parts.append("this request needs a JSON body (Content-Type: application/json)")
                continue
        loc = ".".join(str(x) for x in loc_items) or "the body"
        msg = _MESSAGES.get(kind) or str(e.get("msg", "invalid"))
        if kind == "value_error" and msg.startswith("Value error, "):
            msg = msg[len("Value error, ") :]
        parts.append(f"{loc}: {msg}")
    return "; ".join(parts) or "invalid request"


def _printable(text: str) -> str:
    """``text`` that can be sent as UTF-8: a lone UTF-16 surrogate (JSON allows ``"\\ud800"``,
    UTF-8 cannot encode it) is shown as its escape instead of failing the whole answer."""
    return text.encode("utf-8", "backslashreplace").decode("utf-8")


def _allowed_methods(request: Request) -> list[str]:
    """Every method some route takes at this path (Starlette's own 405 names one route's)."""
    methods: set[str] = set()
    for route in request.app.state.api_routes:
        match, _ = route.matches(request.scope)
        if match != Match.NONE:
            methods |= set(getattr(route, "methods", None) or ())
    return sorted(methods)


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> Response:
        if exc.status_code != 405:
            return await http_exception_handler(request, exc)
        allowed = _allowed_methods(request)
        return JSONResponse(
            {"detail": f"{request.method} is not allowed here; use {', '.join(allowed)}"},
            status_code=405,
            headers={"Allow": ", ".join(allowed)},
        )

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse(
            status_code=422,
            content={
                "detail": _printable(_validation_message(exc)),
                "errors": _jsonable(exc.errors()),
            },
        )


def _jsonable(errors: Any) -> Any:
    def clean(v: Any) -> Any:
        if isinstance(v, dict):
            return {clean(k): clean(x) for k, x in v.items() if k != "ctx" and k != "url"}
        if isinstance(v, list | tuple):
            return [clean(x) for x in v]
        if isinstance(v, float) and not math.isfinite(v):
            return str(v)
        if isinstance(v, str):
            return _printable(v)
        if isinstance(v, int | float | bool) or v is None:
            return v
        return _printable(str(v))

    return clean(errors)


def mount_web(app: FastAPI) -> None:
    """The dashboard at ``/`` and its files under ``/web``. Refuses with
    :class:`web.WebFilesMissingError` (at start-up, naming what is missing) when the install
    lacks them, rather than serving an API without its dashboard."""
    directory = web.web_dir()

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(directory / web.INDEX)

    app.mount("/web", StaticFiles(directory=directory), name="web")


def _guard(svc: Service) -> Guard:
    cfg = svc.config.service
    return Guard(
        HostAllowList(cfg.host, cfg.allowed_hosts),
        cfg.max_body_bytes,
        {"/api/map/load": MAX_MAP_BYTES},
    )


def create_app(
    service_factory: Callable[[], Service],
    *,
    with_viser: bool = True,
    run_loop: bool = True,
) -> FastAPI:
    """The ASGI app. ``service_factory`` builds the service at start-up (in the lifespan)."""

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        svc = service_factory()
        app.state.service = svc
        app.state.guard = _guard(svc)
        app.state.prerender = Prerender(svc, app.state.caches)
        svc.publish_off_loop(app.state.prerender)  # first: the answers readers wait for
        try:
            if run_loop:
                await svc.start(with_viser=with_viser)
            elif with_viser:
                svc.start_viser()
            yield
        finally:
            await svc.stop()

    app = FastAPI(
        title="picar-slam",
        description="Landmark EKF-SLAM car: map, pose, planning and control.",
        version=package_version(),
        lifespan=lifespan,
    )
    app.state.jpeg = JpegCache()
    app.state.caches = {
        "status": PublishedCache(_status_model),
        "state": PublishedCache(lambda _svc, s: state_out(s)),
    }
    install_error_handlers(app)
    app.add_middleware(GuardMiddleware)
    redact_access_log()  # links carry ?token=: it must not land in the access log
    router = build_router()
    app.state.api_routes = router.routes  # with their full paths: for the 405's Allow
    app.include_router(router)
    mount_web(app)
    return app
