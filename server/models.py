"""Pydantic models of every request and response of the REST API."""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, JsonValue, computed_field, field_validator

from navigation.guard import GuardAction
from navigation.planner import PLANNERS, PlannerName
from server.manual import STICK_LIMIT
from slam.landmark_ids import LandmarkIdError, split_key

Planner = PlannerName  # the planners defined once, in navigation.planner
HEADING_LIMIT_RAD = 4 * math.pi  # a goal heading beyond this is surely degrees, not radians


class Strict(BaseModel):
    """Requests: unknown keys refused, numbers finite and given as JSON numbers (not strings)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class GoalIn(Strict):
    """A goal pose in the map frame (metres, radians)."""

    x: float = Field(strict=True, description="metres, map frame")
    y: float = Field(strict=True, description="metres, map frame")
    heading: float | None = Field(
        default=None,
        strict=True,
        description="radians, counter-clockwise from map x, within [-4 pi, 4 pi]; omit (or "
        "null) for any heading",
        json_schema_extra={"minimum": -HEADING_LIMIT_RAD, "maximum": HEADING_LIMIT_RAD},
    )

    @field_validator("heading")
    @classmethod
    def _heading_range(cls, v: float | None) -> float | None:
        if v is not None and abs(v) > HEADING_LIMIT_RAD:
            raise ValueError("heading is in radians; give a value within [-4 pi, 4 pi]")
        return v


class GoalRequest(GoalIn):
    planner: Planner | None = Field(default=None, description="voronoi (clearance) or visibility")


class RouteRequest(Strict):
    goals: list[GoalIn] = Field(min_length=1, max_length=50)
    planner: Planner | None = None


def _null() -> dict[str, JsonValue]:
    return {"type": "null"}


class StartRequest(Strict):
    """``circle`` takes no goal or route; ``goal`` takes a goal or a route (not both)."""

    model_config = ConfigDict(
        json_schema_extra={
            "oneOf": [
                {
                    "properties": {"mode": {"const": "circle"}, "goal": _null(), "route": _null()},
                },
                {
                    "properties": {
                        "mode": {"const": "goal"},
                        "goal": {"type": "object"},
                        "route": _null(),
                    },
                    "required": ["goal"],
                },
                {
                    "properties": {
                        "mode": {"const": "goal"},
                        "route": {"type": "array"},
                        "goal": _null(),
                    },
                    "required": ["route"],
                },
            ]
        }
    )

    mode: Literal["circle", "goal"]
    goal: GoalIn | None = None
    route: list[GoalIn] | None = Field(default=None, min_length=1, max_length=50)
    planner: Planner | None = None


class DriveRequest(Strict):
    """Manual drive: a normalised stick. The command lives a short while (the dead-man rule:
    ``manual.lifetime_s`` of GET /api/config): send it again while driving (every
    ``manual.send_period_s``); the car stops when no newer one came."""

    throttle: float = Field(
        strict=True,
        ge=-STICK_LIMIT,
        le=STICK_LIMIT,
        description="-1..1: +1 drives forward at navigation.manual_max_speed, -1 backwards, "
        "0 stops",
    )
    steering: float = Field(
        strict=True,
        ge=-STICK_LIMIT,
        le=STICK_LIMIT,
        description="-1..1: +1 the car's full steering to the left, -1 to the right",
    )


class DriveOut(BaseModel):
    """What the motors got: the stick's command after the collision guard."""

    speed: float = Field(description="m/s, forward positive")
    steering: float = Field(description="radians, left positive")
    guard: GuardAction = Field(description="what the collision guard did to the command")
    reason: str | None = Field(default=None, description="why the guard acted, if it did")
    lifetime_s: float = Field(description="how long this command drives unless a newer comes")


class PathOut(BaseModel):
    waypoints: list[tuple[float, float, float]]
    length_m: float
    clearance_m: float
    planner: str


class RouteOut(BaseModel):
    goals: list[GoalIn]
    leg: int
    planner: str
    state: str
    reason: str | None = None
    distance_remaining_m: float | None = None


class PlanOut(BaseModel):
    legs: list[PathOut]
    length_m: float
    route: RouteOut | None = None


class Ellipse(BaseModel):
    semi_major: float
    semi_minor: float
    angle: float
    confidence: float = 0.95


class PoseOut(BaseModel):
    x: float
    y: float
    theta: float
    cov: list[list[float]]
    ellipse: Ellipse


class LandmarkOut(BaseModel):
    id: int = Field(description="the landmark key (a QR code's ID; slam.landmark_ids)")
    x: float
    y: float
    cov: list[list[float]]
    ellipse: Ellipse
    error_m: float | None = Field(default=None, description="distance to truth or survey")

    @computed_field  # type: ignore[prop-decorator]
    @property
    def family(self) -> str | None:
        """The tag family ("qr", "apriltag36h11"; None for a key no family owns)."""
        try:
            return split_key(self.id).family.value
        except LandmarkIdError:
            return None

    @computed_field  # type: ignore[prop-decorator]
    @property
    def tag_id(self) -> int | None:
        """The ID printed on the tag, within its family."""
        try:
            return split_key(self.id).tag_id
        except LandmarkIdError:
            return None


class TruthOut(BaseModel):
    pose: tuple[float, float, float]
    landmarks: dict[int, tuple[float, float]]


class LapMarkOut(BaseModel):
    lap: int
    step: int = Field(description="the step at which the lap ended")
    stamp: float
    semi_major_mean_m: float | None = Field(
        description="mean 95 % semi-major axis of the landmark ellipses at the lap's end"
    )
    landmarks: int


class LapsOut(BaseModel):
    """Laps of the car's heading since the map started (server/laps.py), and the map's mean
    95 % semi-major axis at the end of each."""

    laps: float = 0.0
    marks: list[LapMarkOut] = Field(default_factory=list)


class StateOut(BaseModel):
    step: int
    stamp: float
    mode: str
    fault: str | None
    pose: PoseOut
    landmarks: list[LandmarkOut]
    path: list[tuple[float, float, float]] | None
    route: RouteOut | None
    command: tuple[float, float]
    truth: TruthOut | None = None
    surveyed: dict[int, tuple[float, float]] = Field(default_factory=dict)
    trail: list[tuple[float, float]] = Field(default_factory=list)
    # the odometry calibration the filter estimates: {name: {"value": .., "sigma": ..}}
    odometry: dict[str, dict[str, float]] | None = None
    laps: LapsOut = Field(default_factory=LapsOut)


class StatusOut(BaseModel):
    mode: str
    running: bool
    fault: str | None
    simulated: bool
    message: str | None
    step: int
    stamp: float
    health: dict[str, object]


class ManualOut(BaseModel):
    """Manual drive's limits and its dead-man rule."""

    max_speed: float = Field(description="m/s at full throttle (either way)")
    max_steering: float = Field(description="radians at full steering")
    lifetime_s: float = Field(description="how long a command drives unless a newer one comes")
    send_period_s: float = Field(description="how often the dashboard resends a held stick")


class ConfigOut(BaseModel):
    viser_port: int
    arena: list[float] = Field(
        min_length=4, max_length=4, description="[xmin, ymin, xmax, ymax], metres"
    )
    auth_read: bool
    auth_required_for_actions: bool = True
    period_s: float
    planners: list[str] = list(PLANNERS)
    default_planner: str
    simulated: bool
    camera: bool
    goal_area: list[float] = Field(
        min_length=4,
        max_length=4,
        description="[xmin, ymin, xmax, ymax], metres: where a goal may lie (the arena less "
        "the car's body at each wall), as POST /api/goal and /api/route enforce",
    )
    manual: ManualOut


class Ack(BaseModel):
    ok: bool = True
    message: str


class ErrorOut(BaseModel):
    """A refusal: ``detail`` says what was wrong and what to do."""

    detail: str


class ValidationErrorOut(ErrorOut):
    """A 422: ``detail`` is one line a person understands; ``errors`` (when the request did not
    match its schema) the validator's own list, one object per problem."""

    errors: list[dict[str, JsonValue]] | None = None
