"""One validator for every config file: pydantic dataclasses, strict types, extra keys refused.

A config section is a frozen dataclass decorated with :func:`config_dataclass`; a key is one
line in it, its type saying what is allowed and its default given there once::

    @config_dataclass
    class LoopSection:
        period_s: PositiveFloat = 0.5
        mode: Literal["idle", "circle"] = "idle"
        share: Annotated[float, Strict(), Interval(gt=0, le=1)] = 0.4

The types are strict as TOML is: a string is not a number, ``1`` is not ``true``, ``1.0`` is
not an integer (an integer is a number, though); NaN and infinity are refused unless a field
allows them (:data:`AllowInf`). Checks across keys go in ``__post_init__`` and raise
:class:`ConfigError` with the key relative to that dataclass.

Every failure is one :class:`ConfigError` naming the file, the dotted key and the problem with
the value and what is allowed (``picar.toml: loop.period_s: must be > 0 (got -1)``), with a
"did you mean" for a misspelt key (:mod:`common.config_errors`). Constructing a section in code
checks it the same way. :func:`validate` builds a dataclass from parsed TOML, :func:`json_schema`
describes it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Annotated, Any, TypeVar, cast, dataclass_transform

import pydantic
import pydantic.dataclasses
from annotated_types import Ge, Gt
from pydantic import ConfigDict, GetCoreSchemaHandler, Strict, TypeAdapter
from pydantic_core import CoreSchema, core_schema

from common.errors import PicarSlamError


class ConfigError(PicarSlamError, ValueError):
    """A config file or value is wrong. ``key`` is the dotted key (None: the file as a whole),
    ``problem`` what is wrong and what to do, ``source`` the file (or the class) it was in.
    ``ConfigError("loop.x: must be > 0")``, one argument, is a whole message (no key)."""

    def __init__(
        self, key: str | None, problem: str | None = None, source: str | None = None
    ) -> None:
        if problem is None:
            key, problem = None, key or ""
        super().__init__(": ".join(p for p in (source, key, problem) if p))
        self.key = key
        self.problem = problem
        self.source = source

    def within(self, source: str | None = None, prefix: str | None = None) -> ConfigError:
        """The same error with its key under ``prefix`` and in ``source``."""
        return ConfigError(join_key(prefix, self.key), self.problem, source or self.source)


def join_key(*parts: str | None) -> str | None:
    """``join_key("sim", "mounting")`` is ``"sim.mounting"``; parts that are None are left out."""
    kept = [p for p in parts if p]
    return ".".join(kept) if kept else None


CONFIG = ConfigDict(extra="forbid", allow_inf_nan=False)

# The key types: strict, as TOML is typed. Ranges: annotated_types' Gt, Ge, Lt, Le, Interval.
Float = Annotated[float, Strict()]
Int = Annotated[int, Strict()]
Bool = Annotated[bool, Strict()]
Str = Annotated[str, Strict()]
PositiveFloat = Annotated[float, Strict(), Gt(0)]
NonNegativeFloat = Annotated[float, Strict(), Ge(0)]
PositiveInt = Annotated[int, Strict(), Ge(1)]
NonNegativeInt = Annotated[int, Strict(), Ge(0)]
AllowInf = pydantic.AllowInfNan(True)  # a float key that may be ``inf`` (TOML writes ``inf``)

_T = TypeVar("_T")


@dataclass_transform(frozen_default=True, field_specifiers=(dataclasses.field,))
def config_dataclass(cls: type[_T]) -> type[_T]:
    """A frozen pydantic dataclass with :data:`CONFIG` whose constructor raises
    :class:`ConfigError` (naming the class and the key) instead of pydantic's error."""
    built = cast("type[_T]", pydantic.dataclasses.dataclass(frozen=True, config=CONFIG)(cls))
    if not getattr(built, "__pydantic_complete__", False):  # pydantic would replace __init__
        raise TypeError(f"{cls.__name__}: a field's type is not defined yet; define it first")
    checked_init: Callable[..., None] = built.__init__

    def init(self: object, *args: object, **kwargs: object) -> None:
        try:
            checked_init(self, *args, **kwargs)
        except pydantic.ValidationError as exc:
            from common.config_errors import config_error

            raise config_error(exc, built, source=built.__name__) from None

    init.__qualname__ = f"{built.__qualname__}.__init__"
    setattr(built, "__init__", init)  # noqa: B010 (mypy refuses assigning a method)
    return built


@dataclass(frozen=True)
class TableOf:
    """Marks a ``dict`` key ``name`` as a table of a dataclass's keys: checked as the class
    ``load()`` returns (imported only when a table is checked, so that importing a config
    module imports no more), kept as the dict it was; :func:`json_schema` describes it as that
    class. ``refused`` maps keys that belong elsewhere to where they go, e.g.
    ``{"budget_ms": "set it as loop.perception_share"}``."""

    load: Callable[[], type]
    name: str
    refused: Mapping[str, str] = dataclasses.field(default_factory=dict)

    def check(self, table: dict[str, Any]) -> dict[str, Any]:
        for key, where in self.refused.items():
            if key in table:
                raise ConfigError(key, where)
        try:
            validate(self.load(), table, prefix=self.name)
        except ConfigError as exc:  # the key relative to the table: the caller puts it there
            inner = (exc.key or "").removeprefix(self.name).removeprefix(".")
            raise ConfigError(inner or None, exc.problem) from None
        return table

    def __get_pydantic_core_schema__(
        self, source: object, handler: GetCoreSchemaHandler
    ) -> CoreSchema:
        return core_schema.no_info_after_validator_function(self.check, handler(source))

    def schema(self) -> dict[str, Any]:
        """The table's JSON Schema (``$defs`` included), without the refused keys."""
        described = TypeAdapter(self.load()).json_schema()
        for key in self.refused:
            described.get("properties", {}).pop(key, None)
        return described


def validate(
    cls: type[_T], data: object, *, source: str | None = None, prefix: str | None = None
) -> _T:
    """``cls`` built from ``data`` (parsed TOML); a bad value raises :class:`ConfigError` with
    the key under ``prefix`` (``"sim"``) and the message starting with ``source`` (the file)."""
    from common.config_errors import config_error

    try:
        return TypeAdapter(cls).validate_python(data)
    except pydantic.ValidationError as exc:
        raise config_error(exc, cls, source=source, prefix=prefix) from None


def json_schema(cls: type, title: str, description: str) -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of a file whose top level is ``cls``, its
    :class:`TableOf` tables described as their classes."""
    schema = TypeAdapter(cls).json_schema()
    defs: dict[str, Any] = schema.pop("$defs", {})
    for name, info in getattr(cls, "__pydantic_fields__", {}).items():
        for table in (m for m in info.metadata if isinstance(m, TableOf)):
            described = table.schema()
            defs.update(described.pop("$defs", {}))
            schema["properties"][name] = described
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": description,
        **{k: v for k, v in schema.items() if k not in ("title", "description")},
        "$defs": defs,
    }
