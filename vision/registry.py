"""The landmark registry: which tag IDs exist, their printed size, and optionally where they are.

A registry file is JSON::

    {
      "format": "picar-slam-landmarks",
      "version": 1,
      "default_size_m": 0.10,
      "landmarks": [
        {"id": 1, "size_m": 0.10},
        {"id": 2, "size_m": 0.20, "position": [1.5, 0.0, 0.15], "facing_rad": 3.14159},
        {"id": 2, "family": "apriltag36h11", "size_m": 0.10}
      ]
    }

``family`` is the tag family (``"qr"`` when left out, so files from before families load
unchanged); IDs are per family, and the registry is keyed by the filter's landmark key
(``slam.landmark_ids.landmark_key``; a QR code's key is its ID).

``size_m`` is the side of the code's outer square (the dark modules, without the quiet zone; a
marker's black square).
``position`` is the surveyed tag centre (x, y, z) in the map frame, metres; ``facing_rad`` the yaw
of the printed face's outward normal in the map frame. Both are optional, but a position needs a
facing for a pose fix. Tags not listed use ``default_size_m``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.errors import PicarSlamError
from slam.landmark_ids import DEFAULT_FAMILY, LandmarkIdError, TagFamily, landmark_key, parse_family

FORMAT = "picar-slam-landmarks"
VERSION = 1
DEFAULT_SIZE_M = 0.10


class RegistryFileError(PicarSlamError, ValueError):
    """A registry file or entry is unusable; the message names the file and the key."""


@dataclass(frozen=True)
class LandmarkInfo:
    """One registered tag: its ID, side length, (if surveyed) position and facing, family."""

    tag_id: int
    size_m: float
    position: tuple[float, float, float] | None = None
    facing_rad: float | None = None
    family: TagFamily = DEFAULT_FAMILY

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "family", parse_family(self.family))  # a name given as text
        except LandmarkIdError as exc:
            raise RegistryFileError(f"landmark {self.tag_id}: {exc}") from None

    @property
    def key(self) -> int:
        """The filter's landmark key (``slam.landmark_ids``)."""
        return landmark_key(self.family, self.tag_id)

    @property
    def surveyed(self) -> bool:
        """True when both the position and the facing are known (a pose fix is possible)."""
        return self.position is not None and self.facing_rad is not None


def _check_size(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise RegistryFileError(f"{where}: must be a number of metres, got {value!r}")
    v = float(value)
    if not math.isfinite(v) or not 0.005 <= v <= 5.0:
        raise RegistryFileError(f"{where}: {v} m is not a plausible tag size (0.005..5 m)")
    return v


def _check_id(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise RegistryFileError(f"{where}: must be a non-negative integer, got {value!r}")
    return value


def _check_float(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise RegistryFileError(f"{where}: must be a finite number, got {value!r}")
    return float(value)


@dataclass
class LandmarkRegistry:
    """Landmark key -> LandmarkInfo, with a default size for tags that are not listed."""

    default_size_m: float = DEFAULT_SIZE_M
    entries: dict[int, LandmarkInfo] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.default_size_m = _check_size(self.default_size_m, "default_size_m")

    @classmethod
    def from_infos(
        cls, infos: Iterable[LandmarkInfo], default_size_m: float = DEFAULT_SIZE_M
    ) -> LandmarkRegistry:
        reg = cls(default_size_m=default_size_m)
        for info in infos:
            reg.add(info)
        return reg

    def add(self, info: LandmarkInfo) -> None:
        """Register (or replace) one tag."""
        _check_id(info.tag_id, "id")
        _check_size(info.size_m, f"landmark {info.tag_id}: size_m")
        try:
            key = info.key
        except LandmarkIdError as exc:
            raise RegistryFileError(f"landmark {info.tag_id}: {exc}") from None
        self.entries[key] = info

    def __contains__(self, tag_id: object) -> bool:
        return tag_id in self.entries

    def __len__(self) -> int:
        return len(self.entries)

    def get(self, key: int) -> LandmarkInfo | None:
        """The registered entry of a landmark key (a QR code's ID), or None when not listed."""
        return self.entries.get(key)

    def size_of(self, key: int, payload_size_m: float | None = None) -> float:
        """Tag side length: the registry's entry, else the size in the payload, else the default."""
        info = self.entries.get(key)
        if info is not None:
            return info.size_m
        if payload_size_m is not None and payload_size_m > 0:
            return float(payload_size_m)
        return self.default_size_m

    def surveyed(self) -> list[LandmarkInfo]:
        """The entries with a known position and facing, by ID."""
        return [self.entries[k] for k in sorted(self.entries) if self.entries[k].surveyed]

    # ------------------------------------------------------------------ files

    def to_dict(self) -> dict[str, Any]:
        items = []
        for k in sorted(self.entries):
            info = self.entries[k]
            d: dict[str, Any] = {"id": info.tag_id, "size_m": info.size_m}
            if info.family != DEFAULT_FAMILY:
                d["family"] = info.family.value
            if info.position is not None:
                d["position"] = list(info.position)
            if info.facing_rad is not None:
                d["facing_rad"] = info.facing_rad
            items.append(d)
        return {
            "format": FORMAT,
            "version": VERSION,
            "default_size_m": self.default_size_m,
            "landmarks": items,
        }

    @classmethod
    def from_dict(cls, data: Any, source: str = "registry") -> LandmarkRegistry:
        """Build from the JSON structure; RegistryFileError naming the key on any problem."""
        if not isinstance(data, Mapping):
            raise RegistryFileError(f"{source}: the top level must be a JSON object")
        if data.get("format") != FORMAT:
            raise RegistryFileError(
                f"{source}: key 'format' must be {FORMAT!r}, got {data.get('format')!r} "
                "(is this a landmark registry file?)"
            )
        if data.get("version") != VERSION:
            raise RegistryFileError(
                f"{source}: key 'version' is {data.get('version')!r}; this program reads "
                f"version {VERSION}"
            )
        default = _check_size(
            data.get("default_size_m", DEFAULT_SIZE_M), f"{source}: default_size_m"
        )
        reg = cls(default_size_m=default)
        items = data.get("landmarks", [])
        if not isinstance(items, list):
            raise RegistryFileError(f"{source}: key 'landmarks' must be a list")
        for i, item in enumerate(items):
            where = f"{source}: landmarks[{i}]"
            if not isinstance(item, Mapping):
                raise RegistryFileError(f"{where} must be an object")
            unknown = set(item) - {"id", "family", "size_m", "position", "facing_rad"}
            if unknown:
                raise RegistryFileError(f"{where}: unknown key(s) {sorted(unknown)}")
            if "id" not in item:
                raise RegistryFileError(f"{where}: key 'id' is missing")
            tag_id = _check_id(item["id"], f"{where}.id")
            try:
                family = parse_family(item.get("family", DEFAULT_FAMILY))
                key = landmark_key(family, tag_id)
            except LandmarkIdError as exc:
                raise RegistryFileError(f"{where}: {exc}") from None
            if key in reg.entries:
                raise RegistryFileError(f"{where}.id: {family.value} tag {tag_id} is listed twice")
            size = _check_size(item.get("size_m", default), f"{where}.size_m")
            position = None
            if item.get("position") is not None:
                pos = item["position"]
                if not isinstance(pos, list) or len(pos) not in (2, 3):
                    raise RegistryFileError(
                        f"{where}.position: must be [x, y] or [x, y, z] in metres, got {pos!r}"
                    )
                vals = [_check_float(v, f"{where}.position") for v in pos]
                position = (vals[0], vals[1], vals[2] if len(vals) == 3 else 0.0)
            facing = None
            if item.get("facing_rad") is not None:
                facing = _check_float(item["facing_rad"], f"{where}.facing_rad")
            reg.add(LandmarkInfo(tag_id, size, position, facing, family))
        return reg

    @classmethod
    def load(cls, path: str | Path) -> LandmarkRegistry:
        """Read a registry file; RegistryFileError (naming file and key) when it is unusable."""
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as exc:
            raise RegistryFileError(f"{p}: cannot read the landmark registry ({exc})") from exc
        except UnicodeDecodeError as exc:
            raise RegistryFileError(f"{p}: not a text file ({exc})") from exc
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise RegistryFileError(
                f"{p}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})"
            ) from exc
        return cls.from_dict(data, source=str(p))

    def save(self, path: str | Path) -> None:
        """Write the registry as JSON (the format ``load`` reads)."""
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n", encoding="utf-8")
