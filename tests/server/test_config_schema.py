"""``picar-slam config schema`` prints a JSON Schema (draft 2020-12) that accepts what the
validator accepts and refuses unknown keys and wrong types; ``config check`` reads a file as
``serve`` would."""

from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path
from typing import Any

import jsonschema_rs
import pytest

from server.cli import main
from server.initfile import template

CAR_EXAMPLE = Path(__file__).resolve().parents[2] / "hardware" / "car.example.toml"


@pytest.fixture
def xdg(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "cfg"))
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    monkeypatch.delenv("PICAR_SLAM_CAR_CONFIG", raising=False)
    return tmp_path


def schema_of(capsys: pytest.CaptureFixture[str], *args: str) -> jsonschema_rs.Validator:
    assert main(["config", "schema", *args]) == 0
    schema = json.loads(capsys.readouterr().out)
    assert jsonschema_rs.meta.is_valid(schema)  # a valid JSON Schema, by the metaschema
    assert schema["$schema"].endswith("/draft/2020-12/schema")
    return jsonschema_rs.validator_for(schema)


def uncommented_init_config() -> dict[str, Any]:
    """``picar-slam init``'s file with every key uncommented (each at its default)."""
    lines = [re.sub(r"^# (\w+ = )", r"\1", line) for line in template().splitlines()]
    return tomllib.loads("\n".join(line for line in lines if "(unset)" not in line))


def test_the_service_schema_accepts_the_init_config_and_refuses_unknown_keys(
    xdg: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    schema = schema_of(capsys)
    assert schema.is_valid(tomllib.loads(template()))  # as written: all commented out
    full = uncommented_init_config()
    assert len(full["loop"]) > 3 and schema.is_valid(full)
    assert schema.is_valid({"sim": {"camera_fps": 16.0, "mounting": {"x": 0.1}}})
    assert schema.is_valid({"sensor": {"decoder": "pyzbar", "fusion": {"min_frames": 2}}})
    bad_files: tuple[dict[str, dict[str, object]], ...] = (
        {"wheels": {}},
        {"loop": {"period": 0.5}},
        {"sim": {"camera_fpz": 16.0}},
        {"sensor": {"fusion": {"noise": {"range_flor_m": 0.02}}}},
        {"sensor": {"fusion": {"min_frames": 0}}},  # the nested tables' ranges too
        {"sensor": {"fusion": {"noise": {"corner_sigma_px": -1.0}}}},
        {"sensor": {"track": {"min_points_frac": 1.5}}},
        {"sensor": {"track": {"enabled": "yes"}}},
        {"sensor": {"frames_per_step": 3}},  # set as loop.frames_per_step
        {"loop": {"period_s": "fast"}},
        {"loop": {"period_s": -1}},
        {"service": {"port": 70000}},
        {"car": {"kind": "tank"}},
        {"navigation": {"arena": [0, 0]}},
    )
    for bad in bad_files:
        assert not schema.is_valid(bad), bad


def test_the_car_schema_is_chosen_by_name_and_accepts_the_example_car_file(
    capsys: pytest.CaptureFixture[str],
) -> None:
    schema = schema_of(capsys, "car")
    assert schema.is_valid(tomllib.loads(CAR_EXAMPLE.read_text()))
    assert not schema.is_valid({"steering": {"max_angle": 0.5}})
    assert not schema.is_valid({"stearing": {}})
    assert not schema.is_valid({"camera": {"device": 1.5}})
    assert schema.is_valid({"camera": {"device": "/dev/video2"}})


def test_config_check_reads_a_file_as_serve_would(
    xdg: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    good = xdg / "good.toml"
    good.write_text('[car]\nkind = "sim"\n')
    assert main(["config", "check", str(good)]) == 0
    assert capsys.readouterr().out == f"{good}: ok\n"
    bad = xdg / "bad.toml"
    bad.write_text("[loop]\nperiod = 0.5\n")
    assert main(["config", "check", str(bad)]) == 2
    err = capsys.readouterr().err
    prefix = f"picar-slam: {bad}: loop.period: unknown key; did you mean 'period_s'? ([loop] "
    assert err.startswith(prefix) and err.count("\n") == 1
    assert main(["config", "check", "--as", "car", str(CAR_EXAMPLE)]) == 0
    assert main(["config", "check"]) == 2  # serve's file: none written yet
    assert "does not exist" in capsys.readouterr().err


def test_the_world_schema_accepts_the_default_world_and_check_reads_a_world_file(
    xdg: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    schema = schema_of(capsys, "world")
    default = json.loads(
        (
            Path(__file__).resolve().parents[2] / "hardware" / "sim" / "default_world.json"
        ).read_text()
    )
    assert schema.is_valid(default)
    assert not schema.is_valid({**default, "landmark": []}), "an unknown key"
    assert not schema.is_valid({k: v for k, v in default.items() if k != "bounds"}), "required"
    bad = xdg / "w.json"
    bad.write_text(json.dumps({**default, "tag_size_m": -0.1}))
    assert main(["config", "check", "--as", "world", str(bad)]) == 2
    assert f"{bad}: tag_size_m: must be > 0" in capsys.readouterr().err
    assert main(["config", "check", "--as", "world"]) == 2
    assert "name the file to check" in capsys.readouterr().err
