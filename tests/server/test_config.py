import dataclasses
from pathlib import Path

import pytest

from server.auth import load_or_create_token, token_matches
from server.config import ConfigError, ServiceConfig, load_config, with_overrides


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "picar.toml"
    p.write_text(text)
    return p


def test_defaults_are_a_simulated_car_on_loopback() -> None:
    cfg = load_config(None)
    assert cfg == ServiceConfig()
    assert cfg.service.host == "127.0.0.1" and cfg.car.kind == "auto" and cfg.loop.period_s == 0.5


def test_a_file_sets_sections(tmp_path: Path) -> None:
    cfg = load_config(write(tmp_path, '[loop]\nperiod_s = 0.25\n[car]\nkind = "sim"\n'))
    assert cfg.loop.period_s == 0.25 and cfg.car.kind == "sim"


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("[loop]\nperiod = 0.5\n", "loop.period"),
        ("[loop]\nperiod_s = -1\n", "loop.period_s"),
        ('[loop]\nperiod_s = "fast"\n', "loop.period_s"),
        ('[car]\nkind = "tank"\n', "car.kind"),
        ("[wheels]\nn = 4\n", "wheels"),
        ("[service]\nport = 70000\n", "service.port"),
        ("[service]\nport = 8080\n", "service.viser_port"),
        ('[service]\ntoken = "short"\n', "service.token"),
        ("[navigation]\narena = [0, 0, -1, 2]\n", "navigation.arena"),
        ("[navigation]\narena = [0, 0]\n", "navigation.arena"),
        ("[record]\nenabled = 1\n", "record.enabled"),
        ("[slam]\ngate_chi2 = nan\n", "slam.gate_chi2"),
    ],
)
def test_bad_files_name_the_key(tmp_path: Path, text: str, key: str) -> None:
    with pytest.raises(ConfigError) as err:
        load_config(write(tmp_path, text))
    assert key in str(err.value)


def test_not_toml_and_missing_file_are_clear(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(write(tmp_path, "[loop\n"))
    with pytest.raises(ConfigError, match="cannot read config file"):
        load_config(tmp_path / "nope.toml")


def test_overrides_are_validated_like_a_file() -> None:
    cfg = with_overrides(ServiceConfig(), car={"kind": "sim"}, loop={"period_s": 0.1})
    assert cfg.car.kind == "sim" and cfg.loop.period_s == 0.1
    with pytest.raises(ConfigError, match="loop.period_s"):
        with_overrides(cfg, loop={"period_s": 0})


def test_token_is_generated_once_and_stored_private(tmp_path: Path) -> None:
    f = tmp_path / "sub" / "token"
    t1 = load_or_create_token(None, f)
    assert len(t1) >= 16 and f.stat().st_mode & 0o777 == 0o600
    assert load_or_create_token(None, f) == t1
    assert load_or_create_token("configured-token-123", f) == "configured-token-123"


def test_token_matching() -> None:
    t = "abcdefghijklmnopqrstuvwxyz"
    assert token_matches(t, f"Bearer {t}", None)
    assert token_matches(t, None, t)
    assert not token_matches(t, f"Basic {t}", None)
    assert not token_matches(t, "Bearer wrong", "also-wrong")
    assert not token_matches(t, None, None)


def test_the_sim_table_is_checked_by_the_simulator(tmp_path: Path) -> None:
    cfg = load_config(write(tmp_path, "[sim]\ncamera_fps = 16.0\n"))
    assert cfg.sim == {"camera_fps": 16.0}
    with pytest.raises(ConfigError, match="sim.camera_fpz"):
        load_config(write(tmp_path, "[sim]\ncamera_fpz = 16.0\n"))


def test_the_sensor_table_is_checked_by_the_sensor(tmp_path: Path) -> None:
    cfg = load_config(write(tmp_path, '[sensor]\ndecoder = "pyzbar"\n'))
    assert cfg.sensor == {"decoder": "pyzbar"}
    with pytest.raises(ConfigError, match="sensor.decoder: .eyes. is not one of"):
        load_config(write(tmp_path, '[sensor]\ndecoder = "eyes"\n'))
    with pytest.raises(ConfigError, match="loop.frames_per_step"):
        load_config(write(tmp_path, "[sensor]\nframes_per_step = 3\n"))


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("[sensor.fusion]\nmin_frames = 0\n", "sensor.fusion.min_frames: must be >= 1 (got 0)"),
        (
            "[sensor.fusion]\nmin_frame = 3\n",
            "sensor.fusion.min_frame: unknown key; did you mean 'min_frames'?",
        ),
        (
            "[sensor.fusion.noise]\nrange_floor_m = -0.01\n",
            "sensor.fusion.noise.range_floor_m: must be >= 0 (got -0.01)",
        ),
        ('[sensor.track]\nenabled = "no"\n', "sensor.track.enabled: 'no' is not true or false"),
        (
            "[sensor.track]\nmax_gap = 0.2\n",
            "sensor.track.max_gap: unknown key; did you mean 'max_gap_s'?",
        ),
        (
            "[sensor.track]\nmin_points_frac = 1.5\n",
            "sensor.track.min_points_frac: must be in 0..1 (got 1.5)",
        ),
        ("[sensor]\ntrack = 3\n", "sensor.track: expected a table [sensor.track], not 3"),
    ],
)
def test_the_sensors_nested_tables_are_checked_with_the_whole_key(
    tmp_path: Path, text: str, problem: str
) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert str(err.value).startswith(f"{path}: {problem}")  # (unknown keys: then the known)


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        (b"[loop]\nperiod_s = 0.5\n# caf\xe9\n", r"not UTF-8 text \(byte 0xe9 at line 3\)"),
        (b"\xff\xfe[\x00l\x00", r"not UTF-8 text \(byte 0xff at line 1\)"),
        (b"[sim]\nx = " + b"[" * 3000 + b"]" * 3000 + b"\n", "nested too deeply"),
        (b"[sim]\nx = " + b"{a = " * 3000 + b"1" + b"}" * 3000 + b"\n", "nested too deeply"),
    ],
    ids=["latin-1", "utf-16", "arrays-3000-deep", "tables-3000-deep"],
)
def test_undecodable_and_absurdly_nested_files_are_one_clear_line(
    tmp_path: Path, content: bytes, expected: str
) -> None:
    f = tmp_path / "bad.toml"
    f.write_bytes(content)
    with pytest.raises(ConfigError, match=expected) as info:
        load_config(f)
    message = str(info.value)
    assert "\n" not in message and message.startswith(str(f)) and len(message) < 300


def test_the_simulated_camera_has_its_own_noise_model_unless_the_config_sets_it() -> None:
    from server.config import SIMULATED_CAMERA_NOISE, sensor_settings
    from vision.sensor import SensorConfig

    cfg = ServiceConfig()
    real = SensorConfig.from_mapping(sensor_settings(cfg, real_time=True))
    sim = SensorConfig.from_mapping(sensor_settings(cfg, real_time=False, simulated_camera=True))
    assert real.fusion.noise.range_floor_m > 0 and real.fusion.noise.bearing_floor_rad > 0
    assert sim.fusion.noise.range_floor_m == SIMULATED_CAMERA_NOISE["range_floor_m"] == 0.0
    assert sim.fusion.noise.bearing_floor_rad == SIMULATED_CAMERA_NOISE["bearing_floor_rad"] == 0.0
    assert sim.fusion.noise.corner_sigma_px == SIMULATED_CAMERA_NOISE["corner_sigma_px"]
    assert sim.fusion.noise.corner_sigma_px < real.fusion.noise.corner_sigma_px
    assert sim.fusion.noise.range_gain == SIMULATED_CAMERA_NOISE["range_gain"]
    assert sim.fusion == dataclasses.replace(real.fusion, noise=sim.fusion.noise)  # the rest
    mine = with_overrides(
        cfg, sensor={"fusion": {"min_frames": 4, "noise": {"range_floor_m": 0.004}}}
    )
    given = SensorConfig.from_mapping(sensor_settings(mine, real_time=False, simulated_camera=True))
    assert given.fusion.noise.range_floor_m == 0.004 and given.fusion.min_frames == 4
    assert given.fusion.noise.bearing_floor_rad == 0.0
