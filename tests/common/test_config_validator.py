"""The one config validator (common.config): each error one line naming the key, the value and
what is allowed; a "did you mean" for near misses; the same class on every floor."""

from __future__ import annotations

import math
from dataclasses import field
from typing import Annotated, Any, Literal

import pytest
from annotated_types import Interval
from hypothesis import given
from hypothesis import strategies as st

from common.config import (
    Bool,
    ConfigError,
    Float,
    Int,
    PositiveFloat,
    Str,
    TableOf,
    config_dataclass,
    json_schema,
    validate,
)


@config_dataclass
class Inner:
    gain: PositiveFloat = 1.0
    share: Annotated[Float, Interval(gt=0, le=1)] = 0.5
    port: Annotated[Int, Interval(ge=1, le=65535)] = 8000


@config_dataclass
class Section:
    period_s: PositiveFloat = 0.5
    count: Int = 3
    enabled: Bool = True
    name: Str = "car"
    mode: Literal["idle", "circle"] = "idle"
    pose: tuple[Float, Float, Float] = (0.0, 0.0, 0.0)
    hosts: tuple[Str, ...] = ()
    device: Int | Str = 0
    inner: Inner = field(default_factory=Inner)

    def __post_init__(self) -> None:
        if self.count > 10 and not self.enabled:
            raise ConfigError("count", f"{self.count}: more than 10 needs enabled = true")


def _table() -> type:
    return Inner


@config_dataclass
class File:
    loop: Section = field(default_factory=Section)
    other: Section = field(default_factory=Section)
    extra: Annotated[dict[str, Any], TableOf(_table, "extra", {"gain2": "set it as loop.gain"})] = (
        field(default_factory=dict)
    )


def error(data: object) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        validate(File, data, source="picar.toml")
    return info.value


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"loop": {"period": 1}}, "loop.period: unknown key; did you mean 'period_s'?"),
        ({"loop": {"zzz": 1}}, "loop.zzz: unknown key ([loop] knows: count, device, enabled"),
        ({"lop": {}}, "lop: unknown section [lop]; did you mean 'loop'? (known sections: extra"),
        ({"loop": {"period_s": "fast"}}, "loop.period_s: 'fast' is not a number"),
        ({"loop": {"period_s": True}}, "loop.period_s: True is not a number"),
        ({"loop": {"period_s": math.nan}}, "loop.period_s: nan is not a number: use a finite"),
        ({"loop": {"period_s": -1}}, "loop.period_s: must be > 0 (got -1)"),
        ({"loop": {"count": 1.0}}, "loop.count: 1.0 is not an integer (a whole number)"),
        ({"loop": {"count": True}}, "loop.count: True is not an integer"),
        ({"loop": {"enabled": 1}}, "loop.enabled: 1 is not true or false"),
        ({"loop": {"name": 5}}, "loop.name: 5 is not a string (in quotes)"),
        ({"loop": {"mode": "circel"}}, "loop.mode: must be one of 'idle', 'circle' (got 'circel')"),
        ({"loop": {"pose": [0, 0]}}, "loop.pose: must be a list of 3 values (got [0, 0])"),
        ({"loop": {"pose": [0, "x", 0]}}, "loop.pose[1]: 'x' is not a number"),
        ({"loop": {"hosts": "a"}}, "loop.hosts: 'a' is not a list"),
        ({"loop": {"device": 1.5}}, "loop.device: 1.5 is not an integer (a whole number) or a str"),
        ({"loop": {"inner": {"share": 1.5}}}, "loop.inner.share: must be > 0 and <= 1 (got 1.5)"),
        ({"loop": {"inner": {"port": 0}}}, "loop.inner.port: must be in 1..65535 (got 0)"),
        ({"loop": {"count": 11, "enabled": False}}, "loop.count: 11: more than 10 needs enabled"),
        ({"loop": 3}, "loop: expected a table [loop], not 3"),
        (3, "expected a table of tables, not 3"),
        ({"extra": {"gian": 1.0}}, "extra.gian: unknown key; did you mean 'gain'? ([extra] knows"),
        ({"extra": {"gain": 0}}, "extra.gain: must be > 0 (got 0)"),
        ({"extra": {"gain2": 1}}, "extra.gain2: set it as loop.gain"),
        ({"extra": []}, "extra: expected a table [extra], not []"),
    ],
)
def test_each_error_is_one_line_naming_file_key_value_and_what_is_allowed(
    data: object, message: str
) -> None:
    text = str(error(data))
    assert text.startswith(f"picar.toml: {message}"), text
    assert "\n" not in text


def test_the_key_is_kept_apart_from_the_file_and_the_problem() -> None:
    err = error({"loop": {"inner": {"gain": -2.0}}})
    assert (err.source, err.key, err.problem) == ("picar.toml", "loop.inner.gain", err.problem)
    assert err.problem == "must be > 0 (got -2.0)"


def test_a_table_stays_the_dict_it_was_and_values_take_their_types() -> None:
    cfg = validate(File, {"loop": {"period_s": 1, "pose": [1, 2, 3]}, "extra": {"gain": 2}})
    assert cfg.loop.period_s == 1.0 and isinstance(cfg.loop.period_s, float)
    assert cfg.loop.pose == (1.0, 2.0, 3.0) and cfg.extra == {"gain": 2}
    assert validate(File, {}) == File()


def test_no_suggestion_for_a_name_like_none_of_the_keys() -> None:
    assert "did you mean" not in str(error({"loop": {"wheels": 4}}))


def test_building_a_section_in_code_is_checked_the_same_way() -> None:
    with pytest.raises(ConfigError, match=r"^Section: period_s: must be > 0 \(got 0\)$"):
        Section(period_s=0)
    with pytest.raises(ConfigError, match=r"^Section: periodd: unknown key; did you mean"):
        Section(periodd=1)  # type: ignore[call-arg]
    with pytest.raises(ConfigError, match=r"^Section: count: 11: more than 10"):
        Section(count=11, enabled=False)
    assert isinstance(ConfigError(None, "x"), ValueError)
    whole = ConfigError("loop.x: must be > 0")  # one argument: a whole message, no key
    assert (str(whole), whole.key, whole.problem) == ("loop.x: must be > 0", None, str(whole))


def test_one_config_error_class_on_every_floor() -> None:
    import hardware.config
    import server.config
    import vision.sensor

    assert hardware.config.ConfigError is ConfigError
    assert server.config.ConfigError is ConfigError
    assert vision.sensor.SensorConfigError is ConfigError


def test_the_schema_describes_keys_types_ranges_and_tables() -> None:
    schema = json_schema(File, "t", "d")
    loop = schema["$defs"]["Section"]
    assert loop["additionalProperties"] is False
    assert loop["properties"]["period_s"]["exclusiveMinimum"] == 0
    assert loop["properties"]["mode"]["enum"] == ["idle", "circle"]
    extra = schema["properties"]["extra"]
    assert set(extra["properties"]) == {"gain", "share", "port"}  # described as Inner
    assert extra["additionalProperties"] is False


VALUES = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**70), 2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20),
    st.lists(st.integers(-5, 5), max_size=5),
    st.dictionaries(st.text(max_size=5), st.integers(), max_size=3),
)
KEYS = st.sampled_from(["period_s", "count", "enabled", "name", "mode", "pose", "hosts", "inner"])


@given(key=KEYS, value=VALUES)
def test_any_value_is_taken_or_refused_in_one_line_naming_its_key(key: str, value: object) -> None:
    try:
        cfg = validate(File, {"loop": {key: value}}, source="f.toml")
    except ConfigError as exc:
        text = str(exc)
        assert text.startswith(f"f.toml: loop.{key}") and "\n" not in text and len(text) < 400
        return
    assert isinstance(getattr(cfg.loop, key), type(getattr(Section(), key)))
