"""The files a user's install keeps: ``init`` writes the config where ``serve`` finds it, with
the car and camera files beside it; runs go to the state directory; ``install-service`` writes a
systemd unit; the printed addresses; ``--version``; errors on stderr. Every test points HOME and
the XDG variables at its own temporary folder."""

from __future__ import annotations

import argparse
import ipaddress
import re
import socket
import tomllib
from pathlib import Path

import pytest
from fastapi import FastAPI

import web
from server.address import lan_addresses, shown_hosts
from server.cli import main
from server.commands import banner, replay_command
from server.config import ServiceConfig, load_config
from server.initfile import template
from server.systemd import UNIT_NAME
from server.userfiles import discover
from server.version import package_version
from tests.server.conftest import no_service


@pytest.fixture
def home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "cfg"))
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    monkeypatch.delenv("PICAR_SLAM_CAR_CONFIG", raising=False)
    monkeypatch.setattr("server.systemd.SYSTEM_UNIT_DIR", tmp_path / "etc")  # never the real one
    return tmp_path


def test_init_writes_a_config_that_loads_as_the_defaults_commented_or_not(
    home: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["init"]) == 0
    path = home / "cfg" / "picar-slam" / "picar.toml"
    assert str(path) in capsys.readouterr().out
    text = path.read_text()
    assert load_config(path) == ServiceConfig()  # all commented out
    # uncommented, every key holds its default (the two XDG paths shown where serve puts them)
    lines = [re.sub(r"^# (\w+ = )", r"\1", line) for line in text.splitlines()]
    data = tomllib.loads("\n".join(line for line in lines if "(unset)" not in line))
    assert data["service"]["token_file"] == str(home / "cfg" / "picar-slam" / "token")
    assert data["record"]["directory"] == str(home / "state" / "picar-slam" / "runs")
    assert len(data["slam"]) == len(ServiceConfig().slam.__dataclass_fields__)
    uncommented = home / "uncommented.toml"
    uncommented.write_text("\n".join(line for line in lines if "(unset)" not in line))
    assert discover(uncommented).config == discover(None).config
    # a second init keeps the file the user may have edited
    path.write_text("[loop]\nperiod_s = 0.25\n")
    assert main(["init"]) == 2
    assert "--force" in capsys.readouterr().err
    assert load_config(path).loop.period_s == 0.25
    assert main(["init", "--force"]) == 0 and path.read_text() == template()


def test_serve_finds_the_config_the_car_and_camera_files_and_puts_runs_in_the_state_dir(
    home: Path,
) -> None:
    bare = discover(None)
    assert bare.config_file is None and bare.car_file is None and bare.camera_file is None
    assert bare.config.record.directory == str(home / "state" / "picar-slam" / "runs")
    assert bare.config.service.token_file == str(home / "cfg" / "picar-slam" / "token")
    assert any("none" in line and "picar.toml" in line for line in bare.report())

    folder = home / "cfg" / "picar-slam"
    folder.mkdir(parents=True)
    (folder / "picar.toml").write_text('[navigation]\nplanner = "visibility"\n')
    (folder / "car.toml").write_text("")
    (folder / "camera.json").write_text("{}")
    found = discover(None)
    assert found.config.navigation.planner == "visibility"
    assert found.config_file == folder / "picar.toml"
    assert found.config.car.config == str(folder / "car.toml")
    assert found.config.car.camera_file == str(folder / "camera.json")
    report = "\n".join(found.report())
    for name in ("picar.toml", "car.toml", "camera.json"):
        assert str(folder / name) in report

    # what the command line or the config names wins over what is found
    own = home / "own.toml"
    own.write_text('[car]\ncamera_file = "/elsewhere/cam.yaml"\n[record]\ndirectory = "/r"\n')
    chosen = discover(own)
    assert chosen.config_file == own and chosen.camera_file == Path("/elsewhere/cam.yaml")
    assert chosen.config.record.directory == "/r"
    assert chosen.car_file == folder / "car.toml"


def test_a_relative_xdg_variable_is_ignored_as_the_specification_says(
    home: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("XDG_STATE_HOME", "relative/state")
    runs = discover(None).config.record.directory
    assert runs == str(home / "home" / ".local" / "state" / "picar-slam" / "runs")


def test_install_service_writes_a_user_unit_and_says_how_to_enable_it(
    home: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["install-service", "--", "--host", "0.0.0.0"]) == 0
    unit = home / "cfg" / "systemd" / "user" / UNIT_NAME
    out = capsys.readouterr().out
    assert str(unit) in out and "systemctl --user enable --now" in out and "enable-linger" in out
    text = unit.read_text()
    exec_start = next(line for line in text.splitlines() if line.startswith("ExecStart="))
    argv = exec_start.removeprefix("ExecStart=").split()
    assert Path(argv[0]).is_absolute() and Path(argv[0]).exists()
    assert argv[-3:] == ["serve", "--host", "0.0.0.0"]
    assert "WantedBy=default.target" in text and "User=" not in text
    assert not (home / "etc").exists()  # a user unit by default
    assert main(["install-service"]) == 2  # kept unless --force
    assert "--force" in capsys.readouterr().err


def test_install_service_writes_a_system_unit_run_as_the_user(
    home: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    units = home / "units"
    args = ["install-service", "--system", "--user-name", "pi", "--unit-dir", str(units)]
    assert main(args) == 0
    text = (units / UNIT_NAME).read_text()
    assert "User=pi" in text and "WantedBy=multi-user.target" in text and "i2c" in text
    assert "sudo systemctl enable --now picar-slam.service" in capsys.readouterr().out


def test_the_lan_addresses_are_this_machines_own() -> None:
    for address in lan_addresses():
        assert not ipaddress.ip_address(address).is_loopback
        with socket.socket() as s:
            s.bind((address, 0))  # only an address of one of this machine's interfaces binds


def test_a_wildcard_listen_address_prints_the_mdns_name_and_the_lan_addresses() -> None:
    hosts = shown_hosts("0.0.0.0")
    assert hosts[0] == socket.gethostname().split(".")[0] + ".local"
    assert hosts[1:] == (lan_addresses() or ["127.0.0.1"])
    assert shown_hosts("127.0.0.1") == ["127.0.0.1"]
    text = banner(["config: x"], "0.0.0.0", 8000, 8080, "tok")
    for host in hosts:
        assert f"http://{host}:8000/?token=tok" in text
    assert "0.0.0.0" not in text


def test_version_comes_from_the_package_metadata(capsys: pytest.CaptureFixture[str]) -> None:
    from importlib.metadata import version

    with pytest.raises(SystemExit) as stop:
        main(["--version"])
    assert stop.value.code == 0
    assert capsys.readouterr().out.strip() == f"picar-slam {version('picar-slam')}"
    assert package_version() == version("picar-slam")
    pyproject = tomllib.loads((Path(__file__).parents[2] / "pyproject.toml").read_text())
    assert package_version() == pyproject["project"]["version"]


def test_replay_of_a_missing_log_says_so_on_stderr(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert replay_command(argparse.Namespace(log=tmp_path / "nope")) == 2
    out, err = capsys.readouterr()
    assert out == "" and "nope" in err and "Errno" not in err


def test_serve_with_a_bad_config_says_so_on_stderr(
    home: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = home / "bad.toml"
    bad.write_text("[loop]\nperiod_s = -1\n")
    assert main(["serve", "--config", str(bad)]) == 2
    out, err = capsys.readouterr()
    assert out == "" and "loop.period_s" in err


def test_the_dashboard_files_are_those_index_html_loads() -> None:
    index = (web.web_dir() / web.INDEX).read_text()
    loaded = set(re.findall(r'(?:src|href)="/web/([^"]+)"', index))
    assert loaded == set(web.FILES) - {web.INDEX}


def test_an_install_without_the_dashboard_files_refuses_to_start(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from server.api import create_app

    monkeypatch.setattr(web, "files", lambda _name: tmp_path)  # an empty package folder
    every = ", ".join(web.FILES).replace(".", r"\.")
    with pytest.raises(web.WebFilesMissingError, match=every):
        create_app(no_service)


@pytest.mark.slow
def test_init_then_serve_on_a_clean_home_needs_no_other_argument(
    home: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """``init`` then ``serve``: the service starts with the found config and serves the page.
    uvicorn's server is replaced by one pass through the app's lifespan (start, one request,
    stop), and only the 3D view's port is chosen: the shared test machine may hold 8080."""
    import asyncio

    import httpx
    import uvicorn

    served: list[int] = []

    def one_pass(app: FastAPI, host: str, port: int, log_level: str) -> None:
        async def run() -> None:
            async with app.router.lifespan_context(app):
                transport = httpx.ASGITransport(app=app)
                async with httpx.AsyncClient(transport=transport, base_url="http://localhost") as c:
                    served.append((await c.get("/")).status_code)

        asyncio.run(run())

    monkeypatch.setattr(uvicorn, "run", one_pass)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        viser_port = s.getsockname()[1]
    assert main(["init"]) == 0
    assert main(["serve", "--viser-port", str(viser_port)]) == 0
    out = capsys.readouterr().out
    assert served == [200]
    assert f"config:      {home / 'cfg' / 'picar-slam' / 'picar.toml'}" in out
    assert f"runs:        {home / 'state' / 'picar-slam' / 'runs'}" in out
    assert (home / "cfg" / "picar-slam" / "token").is_file()
    assert list((home / "state" / "picar-slam" / "runs").iterdir())  # the run was recorded there


def test_serve_with_a_missing_camera_file_names_it_on_stderr(
    home: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = home / "cam.toml"
    cfg.write_text(f'[car]\nkind = "sim"\ncamera_file = "{home / "no-camera.json"}"\n')
    assert main(["serve", "--config", str(cfg), "--no-record"]) == 2
    out, err = capsys.readouterr()
    assert "no-camera.json" in err and "Errno" not in err and "dashboard" not in out


def test_calibrate_and_calibrate_car_write_where_serve_finds_the_files(home: Path) -> None:
    from hardware.config import default_config_path
    from server.cli import build_parser
    from server.userfiles import found_camera_file, found_car_file

    camera = build_parser().parse_args(["calibrate", "--images", "shots"]).out
    assert camera == home / "cfg" / "picar-slam" / "camera.json"
    camera.parent.mkdir(parents=True)
    camera.write_text("{}")
    assert found_camera_file() == camera
    assert found_car_file() is None
    default_config_path().write_text("")  # where calibrate-car writes by default
    assert found_car_file() == home / "cfg" / "picar-slam" / "car.toml"
