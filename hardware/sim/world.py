"""The simulated world: arena bounds, landmarks (QR or AprilTag) on cardboard stands, obstacles.

A world file is JSON (``.json``) or TOML (``.toml``). Units are metres and radians; angles may
instead be given in degrees under a ``_deg`` key (``facing_deg``, ``theta_deg``). Example::

    {
      "format": "picar-slam-world",
      "version": 1,
      "name": "test loop",
      "bounds": [-2.0, -1.5, 2.0, 1.5],
      "stand_radius": 0.15,
      "tag_size_m": 0.20,
      "tag_height": 0.22,
      "start": {"x": 0.0, "y": -0.8, "theta_deg": 0},
      "landmarks": [
        {"id": 1, "x": 1.75, "y": 0.0, "facing_deg": 180},
        {"id": 2, "x": 0.9, "y": 1.3, "facing_deg": -110, "size_m": 0.15, "height": 0.2},
        {"id": 2, "family": "apriltag36h11", "x": -1.2, "y": 0.8, "facing_deg": -30}
      ],
      "obstacles": [[[0.1, 0.1], [0.4, 0.1], [0.4, 0.3]]]
    }

Keys (top level; unknown keys are refused):

``format``, ``version``
    optional; when present must be ``"picar-slam-world"`` and ``1``.
``name``
    optional free text.
``bounds``
    ``[xmin, ymin, xmax, ymax]`` of the arena in the ``map`` frame (required). The arena's edge is
    a wall for the simulated car.
``stand_radius``
    radius (m) of every landmark's cardboard stand, a disc centred on the landmark. Default 0.15.
``tag_size_m``, ``tag_height``
    defaults for the landmarks: the printed code's outer square side (m, without the quiet zone)
    and the height of the code's centre above the ground (m). Defaults 0.20 and 0.22.
``start``
    the car's initial true pose ``{x, y, theta | theta_deg}`` (base_link = rear-axle centre).
    Default ``(0, 0, 0)``.
``landmarks``
    list of ``{id, family?, x, y, facing | facing_deg, size_m?, height?}``: ``id`` is the integer
    the code encodes; ``family`` its tag family, ``"qr"`` (the default) or ``"apriltag36h11"``
    (an AprilTag whose ``size_m`` is its black square); ``(x, y)`` the code's centre in the map
    frame (the point SLAM estimates); ``facing`` the yaw of the printed face's outward normal (a
    landmark facing the arena's centre from ``(x, y)`` has ``facing = atan2(-y, -x)``). IDs are
    per family and unique within it (the filter knows a landmark by its key,
    ``slam.landmark_ids.landmark_key``: a QR code's ID); stands lie inside the bounds and do not
    overlap each other or an obstacle.
``obstacles``
    optional list of polygons, each a list of at least three ``[x, y]`` vertices, inside the
    bounds. They stop the simulated car; they are not drawn into camera frames and do not hide
    codes.

A world file is checked by the one config validator (:mod:`common.config`, :class:`WorldFile`):
an unknown key is refused with a "did you mean", a wrong value with what is allowed, and the
world's geometry (bounds, stands, obstacles) by :func:`validate_world`; every error is one
:class:`~common.config.ConfigError` naming the file and the key (``w.json: landmarks[2].x: ...``).
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common.config import (
    ConfigError,
    Float,
    Int,
    NonNegativeFloat,
    PositiveFloat,
    Str,
    config_dataclass,
    json_schema,
    validate,
)
from slam.landmark_ids import DEFAULT_FAMILY, LandmarkIdError, TagFamily, landmark_key, parse_family

WORLD_FORMAT = "picar-slam-world"
WORLD_VERSION = 1
DEFAULT_STAND_RADIUS = 0.15
DEFAULT_TAG_SIZE = 0.20
DEFAULT_TAG_HEIGHT = 0.22

WorldFileError = ConfigError  # the one config error (common.config), by its old name


@dataclass(frozen=True)
class WorldLandmark:
    """One tag on its stand: ID, centre (x, y) in map, facing yaw, code size, centre height, and
    the tag family (its ID space)."""

    tag_id: int
    x: float
    y: float
    facing: float
    size_m: float = DEFAULT_TAG_SIZE
    height: float = DEFAULT_TAG_HEIGHT
    family: TagFamily = DEFAULT_FAMILY

    def __post_init__(self) -> None:
        object.__setattr__(self, "family", parse_family(self.family))  # a name given as text

    @property
    def xy(self) -> NDArray[np.float64]:
        return np.array([self.x, self.y])

    @property
    def key(self) -> int:
        """The filter's landmark key (a QR code's ID; ``slam.landmark_ids``)."""
        return landmark_key(self.family, self.tag_id)

    @property
    def label(self) -> str:
        return (
            f"id {self.tag_id}" if self.family == DEFAULT_FAMILY else f"{self.family} {self.tag_id}"
        )


@dataclass(frozen=True)
class World:
    """The arena the simulated car drives in.

    ``bounds`` = (xmin, ymin, xmax, ymax); ``obstacles`` are (K, 2) polygons; ``start`` is the
    car's initial true pose (x, y, theta).
    """

    bounds: tuple[float, float, float, float]
    landmarks: list[WorldLandmark]
    obstacles: list[NDArray[np.float64]] = field(default_factory=list)
    stand_radius: float = DEFAULT_STAND_RADIUS
    start: tuple[float, float, float] = (0.0, 0.0, 0.0)
    name: str = ""

    def __post_init__(self) -> None:
        if len(self.bounds) != 4:
            raise ConfigError("bounds", f"must be (xmin, ymin, xmax, ymax), got {self.bounds}")
        object.__setattr__(self, "bounds", tuple(float(b) for b in self.bounds))
        object.__setattr__(self, "start", tuple(float(v) for v in self.start))
        obstacles = []
        for k, poly in enumerate(self.obstacles):
            try:
                obstacles.append(np.asarray(poly, dtype=float))
            except (TypeError, ValueError):
                raise ConfigError(f"obstacles[{k}]", "must be a list of [x, y] vertices") from None
        object.__setattr__(self, "obstacles", obstacles)
        validate_world(self)

    def landmark(self, key: int) -> WorldLandmark:
        """The landmark of a landmark key (a QR code's ID)."""
        for lm in self.landmarks:
            if lm.key == key:
                return lm
        raise KeyError(f"no landmark with key {key} in the world")

    def landmark_positions(self) -> dict[int, NDArray[np.float64]]:
        """Landmark key (a QR code's ID) -> (x, y) in the map frame."""
        return {lm.key: lm.xy for lm in self.landmarks}

    def to_dict(self) -> dict[str, Any]:
        """The world as a JSON-ready dictionary (the world file format, radians)."""
        return {
            "format": WORLD_FORMAT,
            "version": WORLD_VERSION,
            "name": self.name,
            "bounds": list(self.bounds),
            "stand_radius": self.stand_radius,
            "start": {"x": self.start[0], "y": self.start[1], "theta": self.start[2]},
            "landmarks": [_landmark_dict(lm) for lm in self.landmarks],
            "obstacles": [np.asarray(p).tolist() for p in self.obstacles],
        }


def _landmark_dict(lm: WorldLandmark) -> dict[str, Any]:
    d: dict[str, Any] = {"id": lm.tag_id}
    if lm.family != DEFAULT_FAMILY:  # QR-only worlds are written as before families existed
        d["family"] = lm.family.value
    d.update(x=lm.x, y=lm.y, facing=lm.facing, size_m=lm.size_m, height=lm.height)
    return d


# ----------------------------------------------------------------------------- geometry helpers


def point_polygon_distance(p: NDArray[np.float64], poly: NDArray[np.float64]) -> float:
    """Distance from point ``p`` to polygon ``poly`` (0 when inside)."""
    if point_in_polygon(p, poly):
        return 0.0
    a = poly
    b = np.roll(poly, -1, axis=0)
    ab = b - a
    denom = np.einsum("ij,ij->i", ab, ab)
    s = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.where(denom > 0, denom, 1.0), 0.0, 1.0)
    closest = a + s[:, None] * ab
    return float(np.min(np.linalg.norm(closest - p, axis=1)))


def point_in_polygon(p: NDArray[np.float64], poly: NDArray[np.float64]) -> bool:
    """Even-odd rule point-in-polygon test."""
    x, y = float(p[0]), float(p[1])
    inside = False
    n = len(poly)
    for i in range(n):
        x1, y1 = poly[i]
        x2, y2 = poly[(i + 1) % n]
        if (y1 > y) != (y2 > y):
            xc = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
            if x < xc:
                inside = not inside
    return inside


# ----------------------------------------------------------------------------- validation


def validate_world(world: World) -> None:
    """Check a world's geometry; raises :class:`~common.config.ConfigError` naming the key."""
    xmin, ymin, xmax, ymax = world.bounds
    if not (xmin < xmax and ymin < ymax):
        raise ConfigError("bounds", f"need xmin < xmax and ymin < ymax, got {world.bounds}")
    r = world.stand_radius
    if not (math.isfinite(r) and r >= 0.0):
        raise ConfigError("stand_radius", f"must be a finite number >= 0, got {r}")
    seen: dict[int, int] = {}
    for i, lm in enumerate(world.landmarks):
        key = f"landmarks[{i}]"
        try:
            lm_key = lm.key
        except LandmarkIdError as exc:
            raise ConfigError(f"{key}.id", str(exc)) from None
        if lm_key in seen:
            raise ConfigError(
                f"{key}.id", f"{lm.label} is used twice (also landmarks[{seen[lm_key]}])"
            )
        seen[lm_key] = i
        if not (lm.size_m > 0.0 and math.isfinite(lm.size_m)):
            raise ConfigError(f"{key}.size_m", f"must be > 0, got {lm.size_m}")
        if not (lm.height >= lm.size_m / 2.0 and math.isfinite(lm.height)):
            raise ConfigError(
                f"{key}.height",
                f"the code's centre height {lm.height} m puts its lower edge below the ground "
                f"(size {lm.size_m} m): use a height >= {lm.size_m / 2.0}",
            )
        if not (xmin + r <= lm.x <= xmax - r):
            raise ConfigError(
                f"{key}.x", f"{lm.x} puts the stand (radius {r}) outside the bounds {xmin}..{xmax}"
            )
        if not (ymin + r <= lm.y <= ymax - r):
            raise ConfigError(
                f"{key}.y", f"{lm.y} puts the stand (radius {r}) outside the bounds {ymin}..{ymax}"
            )
        for j in range(i):
            other = world.landmarks[j]
            d = math.hypot(lm.x - other.x, lm.y - other.y)
            if d < 2.0 * r:
                raise ConfigError(
                    key,
                    f"stand of {lm.label} overlaps the stand of {other.label} "
                    f"(centres {d:.3f} m apart, need >= {2.0 * r:.3f} m)",
                )
    for k, poly in enumerate(world.obstacles):
        key = f"obstacles[{k}]"
        p = np.asarray(poly, dtype=float)
        if p.ndim != 2 or p.shape[0] < 3 or p.shape[1] != 2 or not np.all(np.isfinite(p)):
            raise ConfigError(key, "must be a list of at least three finite [x, y] vertices")
        if (
            p[:, 0].min() < xmin
            or p[:, 0].max() > xmax
            or p[:, 1].min() < ymin
            or (p[:, 1].max() > ymax)
        ):
            raise ConfigError(key, f"has vertices outside the bounds {world.bounds}")
        for i, lm in enumerate(world.landmarks):
            if point_polygon_distance(lm.xy, p) < r:
                raise ConfigError(f"landmarks[{i}]", f"stand of {lm.label} overlaps obstacles[{k}]")
    sx, sy, _ = world.start
    if not (xmin < sx < xmax and ymin < sy < ymax):
        raise ConfigError("start", f"({sx}, {sy}) is outside the bounds {world.bounds}")


# ----------------------------------------------------------------------------- parsing


def _one_angle(rad: float | None, deg: float | None, name: str, default: float | None) -> float:
    """An angle given in radians (``name``) or degrees (``name_deg``), not both."""
    if rad is not None and deg is not None:
        raise ConfigError(name, f"give either {name} or {name}_deg, not both")
    if rad is not None:
        return rad
    if deg is not None:
        return math.radians(deg)
    if default is None:
        raise ConfigError(name, f"missing (give {name} in rad or {name}_deg)")
    return default


@config_dataclass
class StartEntry:
    """The world file's ``start``: the car's initial true pose."""

    x: Float = 0.0
    y: Float = 0.0
    theta: Float | None = None
    theta_deg: Float | None = None

    def __post_init__(self) -> None:
        self.pose()  # theta or theta_deg, not both

    def pose(self) -> tuple[float, float, float]:
        return (self.x, self.y, _one_angle(self.theta, self.theta_deg, "theta", 0.0))


@config_dataclass
class LandmarkEntry:
    """One entry of the world file's ``landmarks`` (``size_m``, ``height``: the file's
    ``tag_size_m`` and ``tag_height`` when not given)."""

    id: Int
    x: Float
    y: Float
    family: Str = DEFAULT_FAMILY.value
    facing: Float | None = None
    facing_deg: Float | None = None
    size_m: PositiveFloat | None = None
    height: Float | None = None

    def __post_init__(self) -> None:
        try:
            parse_family(self.family)
        except LandmarkIdError as exc:
            raise ConfigError("family", str(exc)) from None
        self.facing_rad()  # facing or facing_deg, exactly one

    def facing_rad(self) -> float:
        return _one_angle(self.facing, self.facing_deg, "facing", None)

    def landmark(self, size_m: float, height: float) -> WorldLandmark:
        return WorldLandmark(
            tag_id=self.id,
            x=self.x,
            y=self.y,
            facing=self.facing_rad(),
            size_m=size_m if self.size_m is None else self.size_m,
            height=height if self.height is None else self.height,
            family=parse_family(self.family),
        )


Vertex = tuple[Float, Float]


@config_dataclass
class WorldFile:
    """A world file as read (the module doc lists the keys), checked by :mod:`common.config`:
    unknown keys are refused with a "did you mean", every error names its key
    (``landmarks[3].size_m``); :meth:`world` builds the :class:`World` and checks its geometry."""

    bounds: tuple[Float, Float, Float, Float]
    format: Str = WORLD_FORMAT
    version: Int = WORLD_VERSION
    name: Str = ""
    stand_radius: NonNegativeFloat = DEFAULT_STAND_RADIUS
    tag_size_m: PositiveFloat = DEFAULT_TAG_SIZE
    tag_height: Float = DEFAULT_TAG_HEIGHT
    start: StartEntry = field(default_factory=StartEntry)
    landmarks: tuple[LandmarkEntry, ...] = ()
    obstacles: tuple[tuple[Vertex, ...], ...] = ()  # World checks each has three vertices

    def __post_init__(self) -> None:
        if self.format != WORLD_FORMAT:
            raise ConfigError(
                "format", f"expected {WORLD_FORMAT!r}, got {self.format!r}: not a world file"
            )
        if self.version != WORLD_VERSION:
            raise ConfigError(
                "version", f"version {self.version!r} is not supported (this reads {WORLD_VERSION})"
            )

    def world(self) -> World:
        """The world; :class:`ConfigError` naming the key when its geometry is wrong."""
        return World(
            bounds=self.bounds,
            landmarks=[lm.landmark(self.tag_size_m, self.tag_height) for lm in self.landmarks],
            obstacles=[np.array(poly, dtype=float).reshape(-1, 2) for poly in self.obstacles],
            stand_radius=self.stand_radius,
            start=self.start.pose(),
            name=self.name,
        )


def world_from_dict(data: object, source: str | None = None) -> World:
    """Build and validate a :class:`World` from a parsed world file (``source``: the file)."""
    checked = validate(WorldFile, data, source=source)
    try:
        return checked.world()
    except ConfigError as exc:
        raise exc.within(source) from None


def load_world(path: str | Path) -> World:
    """Read a world file (``.json`` or ``.toml``); errors name the file and the key."""
    p = Path(path)
    src = str(p)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise ConfigError("(file)", f"cannot read: {e.strerror or e}", src) from None
    try:
        if p.suffix.lower() == ".toml":
            data = tomllib.loads(raw.decode("utf-8"))
        else:
            data = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, tomllib.TOMLDecodeError) as e:
        kind = p.suffix.lstrip(".") or "JSON"
        raise ConfigError("(file)", f"not valid {kind}: {e}", src) from None
    return world_from_dict(data, src)


def world_file_schema() -> dict[str, object]:
    """The JSON Schema of a world file (``.json``, or the same keys in ``.toml``)."""
    return json_schema(
        WorldFile,
        "picar-slam simulated world file",
        "The simulated arena: its bounds, the car's start, the landmarks (codes on stands) "
        "and obstacle polygons; unknown keys are refused.",
    )


def save_world(world: World, path: str | Path) -> None:
    """Write a world as JSON (radians)."""
    Path(path).write_text(json.dumps(world.to_dict(), indent=2) + "\n", encoding="utf-8")


def default_world() -> World:
    """The default arena (``hardware/sim/default_world.json``): see the README there."""
    text = resources.files("hardware.sim").joinpath("default_world.json").read_text("utf-8")
    return world_from_dict(json.loads(text), "default_world.json")
