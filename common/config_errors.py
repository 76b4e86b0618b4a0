"""pydantic's ValidationError as one :class:`~common.config.ConfigError` line.

The error's location is walked through the dataclasses to the dotted key a user writes
(``navigation.arena``, ``sim.mounting.x``); what is left of it (a union member's tag, an
unknown key) is explained rather than shown. The message gives the value as read and what
is allowed: the field's full range, the choices of a ``Literal`` (with a "did you mean" for a
near miss), the keys a table knows (likewise).
"""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from collections.abc import Iterable, Mapping
from typing import Annotated, Literal, get_args, get_origin

from annotated_types import Ge, Gt, Interval, Le, Lt
from pydantic import ValidationError
from pydantic.fields import FieldInfo
from pydantic_core import ErrorDetails

from common.config import ConfigError, TableOf, join_key

Loc = tuple[int | str, ...]
SHOWN_CHARS = 60  # of a value's repr in a message
SUGGEST_CUTOFF = 0.7  # difflib's similarity for a "did you mean"

_NOUNS = {
    "int_type": "an integer (a whole number)",
    "int_parsing": "an integer (a whole number)",
    "float_type": "a number",
    "float_parsing": "a number",
    "bool_type": "true or false",
    "bool_parsing": "true or false",
    "string_type": "a string (in quotes)",
    "tuple_type": "a list",
    "list_type": "a list",
    "none_required": "unset",
}
_TABLE_ERRORS = {"dataclass_type", "dict_type", "model_type", "mapping_type"}
_UNKNOWN_ERRORS = {"unexpected_keyword_argument", "extra_forbidden"}
_LENGTH_ERRORS = {"missing", "too_short", "too_long"}
_RANGE_ERRORS = {"greater_than", "greater_than_equal", "less_than", "less_than_equal"}


def suggest(word: str, choices: Iterable[str]) -> str:
    """``"; did you mean 'x'?"`` for the nearest of ``choices``, or ``""``."""
    close = difflib.get_close_matches(word, list(choices), n=1, cutoff=SUGGEST_CUTOFF)
    return f"; did you mean {close[0]!r}?" if close else ""


def shown(value: object) -> str:
    """A value for a message: its repr, cut to :data:`SHOWN_CHARS`."""
    text = repr(value)
    return text if len(text) <= SHOWN_CHARS else text[: SHOWN_CHARS - 3] + "..."


def _fields(tp: object) -> Mapping[str, FieldInfo] | None:
    found = getattr(tp, "__pydantic_fields__", None)
    if isinstance(found, Mapping):
        return found
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        hints = typing.get_type_hints(tp, include_extras=True)
        return {f.name: FieldInfo.from_annotation(hints[f.name]) for f in dataclasses.fields(tp)}
    return None


def _is_table(field: FieldInfo) -> bool:
    tagged = any(isinstance(m, TableOf) for m in field.metadata)
    return tagged or _fields(field.annotation) is not None


def _unwrap(tp: object) -> object:
    """``tp`` without ``Annotated`` and, for an optional value, without ``None``."""
    if get_origin(tp) is Annotated:
        tp = get_args(tp)[0]
    if get_origin(tp) in (typing.Union, types.UnionType):
        members = [a for a in get_args(tp) if a is not type(None)]
        if len(members) == 1:
            return _unwrap(members[0])
    return tp


def _element(tp: object, item: int | str) -> object | None:
    if not isinstance(item, int) or get_origin(tp) is not tuple:
        return None
    args: tuple[object, ...] = get_args(tp)
    if args[1:] == (Ellipsis,):
        return args[0]
    return args[item] if item < len(args) else None


@dataclasses.dataclass(frozen=True)
class _Place:
    """Where an error is: the key's parts, its field, its type and the unresolved rest."""

    path: tuple[str | int, ...]
    field: FieldInfo | None
    tp: object
    rest: Loc


def _place(root: type, loc: Loc) -> _Place:
    tp: object = root
    field: FieldInfo | None = None
    path: list[str | int] = []
    for i, item in enumerate(loc):
        tp = _unwrap(tp)
        fields = _fields(tp)
        if isinstance(item, str) and fields is not None and item in fields:
            field = fields[item]
            path.append(item)
            tp = field.annotation
            continue
        element = _element(tp, item)
        if element is None:
            return _Place(tuple(path), field, tp, loc[i:])
        path.append(item)
        field, tp = None, element
    return _Place(tuple(path), field, _unwrap(tp), ())


def _dotted(path: Iterable[str | int]) -> str | None:
    text = ""
    for part in path:
        text += f"[{part}]" if isinstance(part, int) else (f".{part}" if text else part)
    return text or None


def _number(x: object) -> str:
    if isinstance(x, float) and x.is_integer() and abs(x) < 1e15:
        return str(int(x))
    return f"{x:.6g}" if isinstance(x, float) else str(x)


def _bounds(field: FieldInfo | None, ctx: Mapping[str, object]) -> str:
    """``"> 0"``, ``"in 1..65535"``, ``"> 0 and <= 1"``: the field's whole range."""
    limits: dict[str, object] = {}
    for m in field.metadata if field is not None else ():
        for name in ("gt", "ge", "lt", "le"):
            if isinstance(m, Gt | Ge | Lt | Le | Interval) and getattr(m, name, None) is not None:
                limits[name] = getattr(m, name)
    limits = limits or {k: ctx[k] for k in ("gt", "ge", "lt", "le") if k in ctx}
    if "ge" in limits and "le" in limits:
        return f"in {_number(limits['ge'])}..{_number(limits['le'])}"
    signs = {"gt": ">", "ge": ">=", "lt": "<", "le": "<="}
    return " and ".join(f"{signs[k]} {_number(v)}" for k, v in limits.items())


def _unknown(container: object, name: str, where: str | None) -> str:
    fields = _fields(container) or {}
    known = sorted(fields)
    hint = suggest(name, known)
    if where is None and fields and all(_is_table(f) for f in fields.values()):
        return f"unknown section [{name}]{hint} (known sections: {', '.join(known)})"
    table = f"[{where}]" if where else "the top level"
    return f"unknown key{hint} ({table} knows: {', '.join(known)})"


def _value_problem(err: ErrorDetails, place: _Place, same: list[ErrorDetails]) -> str:
    kind, value = err["type"], err.get("input")
    item = bool(err["loc"]) and isinstance(err["loc"][-1], int)  # a list's item, not a key
    if kind == "missing" and not item:
        return "is required: give it a value"
    if kind in _LENGTH_ERRORS and get_origin(place.tp) is tuple:
        n = len(get_args(place.tp))
        return f"must be a list of {n} values (got {shown(value)})"
    if kind == "literal_error" and get_origin(place.tp) is Literal:
        choices = [str(c) for c in get_args(place.tp)]
        hint = suggest(value, choices) if isinstance(value, str) else ""
        listed = ", ".join(repr(c) for c in get_args(place.tp))
        return f"must be one of {listed} (got {shown(value)}){hint}"
    if kind in _RANGE_ERRORS:
        return f"must be {_bounds(place.field, err.get('ctx', {}))} (got {shown(value)})"
    if kind == "finite_number":
        return f"{shown(value)} is not a number: use a finite value"
    if kind in _NOUNS:
        nouns = dict.fromkeys(_NOUNS[e["type"]] for e in same if e["type"] in _NOUNS)
        return f"{shown(value)} is not {' or '.join(nouns)}"
    return f"{err['msg']} (got {shown(value)})"


def config_error(
    exc: ValidationError, root: type, *, source: str | None = None, prefix: str | None = None
) -> ConfigError:
    """The first of ``exc``'s errors (validating ``root``) as one :class:`ConfigError`."""
    errors = exc.errors(include_url=False)
    err = errors[0]
    loc: Loc = tuple(err["loc"])
    if err["type"] == "missing" and loc and isinstance(loc[-1], int):
        loc = loc[:-1]  # a list of the wrong length: the list's key, not the missing item's
    place = _place(root, loc)
    key = join_key(prefix, _dotted(place.path))
    if err["type"] == "value_error":
        cause = err.get("ctx", {}).get("error")
        if isinstance(cause, ConfigError):
            return cause.within(source, key)
        return ConfigError(key, str(cause) if cause is not None else err["msg"], source)
    if err["type"] in _UNKNOWN_ERRORS and place.rest:
        name = str(place.rest[0])
        return ConfigError(join_key(key, name), _unknown(place.tp, name, key), source)
    if err["type"] in _TABLE_ERRORS:
        table = f"[{key}]" if key else "of tables"
        return ConfigError(key, f"expected a table {table}, not {shown(err['input'])}", source)
    same = [e for e in errors if _place(root, tuple(e["loc"])).path == place.path]
    return ConfigError(key, _value_problem(err, place, same), source)
