"""The service's subcommands: ``serve`` (the dashboard and the car), ``replay`` (a log),
``init`` (the config file) and ``install-service`` (start on boot with systemd).

Errors go to stderr with a non-zero exit code: 2 for bad input or a refused start, 1 for a
failure while working."""

from __future__ import annotations

import argparse
import dataclasses
import getpass
import logging
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from server.config import ConfigError, with_overrides
from server.userfiles import Discovered, discover

if TYPE_CHECKING:
    from server.replay import ReplayResult

log = logging.getLogger(__name__)

BAD_INPUT = 2
FAILED = 1


def fail(message: str, code: int = BAD_INPUT) -> int:
    """Print ``message`` to stderr and return the exit code."""
    print(f"picar-slam: {message}", file=sys.stderr)
    return code


def os_error_text(exc: OSError) -> str:
    """``PATH: No such file or directory`` rather than ``[Errno 2] No such file ...: 'PATH'``."""
    if exc.filename is not None and exc.strerror:
        return f"{exc.filename}: {exc.strerror}"
    return exc.strerror or str(exc)


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="run the car (real or simulated) with its dashboard")
    p.add_argument(
        "--config",
        type=Path,
        help="a TOML config file (default: picar.toml in $XDG_CONFIG_HOME/picar-slam, if any)",
    )
    p.add_argument("--host", help="listen address (default 127.0.0.1; 0.0.0.0 for the Wi-Fi)")
    p.add_argument("--port", type=int, help="HTTP port of the dashboard and API (default 8000)")
    p.add_argument("--viser-port", type=int, help="port of the 3D view (default 8080)")
    p.add_argument(
        "--sim", action="store_true", help="use the simulated car even if a car is found"
    )
    p.add_argument("--circle", action="store_true", help="start driving the circle at once")
    p.add_argument("--no-record", action="store_true", help="do not write a log of the run")
    p.set_defaults(func=serve)

    r = sub.add_parser("replay", help="re-run a recorded log's filter and compare the estimates")
    r.add_argument("log", type=Path, help="a run directory or its run.mcap")
    r.add_argument(
        "--plot",
        type=Path,
        metavar="FILE",
        help="draw the replayed run into FILE (.svg or .png): trajectory, map, 1-sigma over time",
    )
    r.set_defaults(func=replay_command)

    i = sub.add_parser("init", help="write a commented config file for serve to find")
    i.add_argument("--force", action="store_true", help="replace an existing config file")
    i.set_defaults(func=init_command)

    s = sub.add_parser("install-service", help="write a systemd unit: serve on every boot")
    scope = s.add_mutually_exclusive_group()
    scope.add_argument("--user", dest="system", action="store_false", help="a user unit (default)")
    scope.add_argument("--system", action="store_true", help="a system unit (needs root)")
    s.add_argument("--user-name", help="system unit: the account it runs as (default: you)")
    s.add_argument("--unit-dir", type=Path, help="write the unit here instead")
    s.add_argument("--force", action="store_true", help="replace an existing unit file")
    s.add_argument("serve_args", nargs=argparse.REMAINDER, help="arguments for serve, after --")
    s.set_defaults(func=install_service_command, system=False)


def _serve_config(args: argparse.Namespace) -> tuple[Discovered, str]:
    """The discovered config with the command line's overrides, and the token."""
    from server.auth import load_or_create_token

    found = discover(args.config)
    listen = {
        k: v
        for k, v in (("host", args.host), ("port", args.port), ("viser_port", args.viser_port))
        if v is not None
    }
    car = {"kind": "sim"} if args.sim else {}
    loop = {"start_mode": "circle"} if args.circle else {}
    record = {"enabled": False} if args.no_record else {}
    cfg = with_overrides(found.config, service=listen, car=car, loop=loop, record=record)
    token = load_or_create_token(cfg.service.token, cfg.service.token_file)
    cfg = with_overrides(cfg, service={"token": token})
    return dataclasses.replace(found, config=cfg), token


def serve(args: argparse.Namespace) -> int:
    import uvicorn

    from server.api import create_app
    from server.service import Service, build_service
    from web import WebFilesMissingError

    try:
        found, token = _serve_config(args)
    except ConfigError as exc:
        return fail(f"bad configuration: {exc}")
    cfg = found.config
    holder: list[Service] = []
    try:
        app = create_app(lambda: holder[0])  # before the car opens: a broken install refuses
    except WebFilesMissingError as exc:
        return fail(f"cannot start: {exc}")
    try:
        holder.append(build_service(cfg))  # before the server starts: a bad file is a message
    except OSError as exc:
        return fail(f"cannot start: {os_error_text(exc)}")
    except (ConfigError, ValueError, RuntimeError) as exc:
        return fail(f"cannot start: {exc}")
    print(banner(found.report(), cfg.service.host, cfg.service.port, cfg.service.viser_port, token))
    sys.stdout.flush()
    uvicorn.run(app, host=cfg.service.host, port=cfg.service.port, log_level="info")
    return 0


def banner(files: list[str], host: str, port: int, viser_port: int, token: str) -> str:
    """The files used, then the dashboard's address(es) with the token, as Jupyter prints."""
    from server.address import shown_hosts

    hosts = [f"[{name}]" if ":" in name else name for name in shown_hosts(host)]
    dashboard = "  picar-slam dashboard: "
    lines = ["", *(f"  {line}" for line in files), ""]
    lines += [
        (dashboard if i == 0 else " " * len(dashboard)) + f"http://{name}:{port}/?token={token}"
        for i, name in enumerate(hosts)
    ]
    lines += [
        f"  3D view:              http://{hosts[0]}:{viser_port}/",
        f"  API docs:             http://{hosts[0]}:{port}/docs",
    ]
    return "\n".join(lines) + "\n"


def replay_command(args: argparse.Namespace) -> int:
    from server.replay import replay
    from slam.plot import check_plot_path
    from slam.progress import is_quiet, progress_bars

    plot = getattr(args, "plot", None)  # absent when the command's parser is used alone
    try:
        if plot is not None:
            check_plot_path(plot)
    except ValueError as exc:
        return fail(f"replay --plot: {exc}")
    try:
        with progress_bars(is_quiet(args)) as bars:
            task = bars.add_task("replay", total=None)
            result = replay(
                args.log, lambda done, total: bars.update(task, completed=done, total=total)
            )
    except OSError as exc:
        return fail(f"replay: cannot read the log {os_error_text(exc)}")
    except ValueError as exc:
        return fail(f"replay: {exc}")
    if plot is not None and (code := _replay_plot(result, args.log, plot)) != 0:
        return code
    same = result.max_pose_diff <= 1e-9 and result.max_landmark_diff <= 1e-9
    if result.cut is not None:
        print(
            f"the log was cut short ({result.cut}); "
            f"{result.steps} complete steps recovered up to the cut"
        )
    print(f"steps {result.steps}, landmarks {result.landmarks}")
    print(f"max |pose - recorded|     {result.max_pose_diff:.3g}")
    print(f"max |landmark - recorded| {result.max_landmark_diff:.3g}")
    print("the replay reproduces the recorded estimates" if same else "the replay DIFFERS")
    return 0 if same else FAILED


def _replay_plot(result: ReplayResult, log_path: Path, plot: Path) -> int:
    from server.replay import run_plot
    from slam.plot import save
    from slam.trajectory_plot import run_figure

    try:
        written = save(run_figure(run_plot(result, f"replay of {log_path}")), plot)
    except ValueError as exc:
        return fail(f"replay --plot: {exc}")
    except OSError as exc:
        return fail(f"replay --plot: cannot write {os_error_text(exc)}", FAILED)
    print(f"plot written: {written}", file=sys.stderr)
    return 0


def init_command(args: argparse.Namespace) -> int:
    from server.initfile import write_config
    from server.userfiles import CAMERA_FILES, config_dir, config_path

    try:
        path = write_config(config_path(), force=args.force)
    except FileExistsError as exc:
        return fail(str(exc))
    except OSError as exc:
        return fail(f"cannot write the config: {os_error_text(exc)}", FAILED)
    print(f"config written: {path}")
    print(f"picar-slam serve now reads it, and finds in {config_dir()}:")
    print("  car.toml     (picar-slam calibrate-car writes it)")
    print(f"  {CAMERA_FILES[0]}  (picar-slam calibrate --out {config_dir() / CAMERA_FILES[0]})")
    print("start on boot: picar-slam install-service")
    return 0


def install_service_command(args: argparse.Namespace) -> int:
    from server import systemd

    scope = systemd.UnitScope.SYSTEM if args.system else systemd.UnitScope.USER
    run_as = args.user_name or os.environ.get("SUDO_USER") or getpass.getuser()
    serve_args = [a for a in args.serve_args if a != "--"]
    spec = systemd.UnitSpec(
        scope, systemd.serve_command(serve_args), run_as if args.system else None
    )
    try:
        path = systemd.write_unit(spec, args.unit_dir or systemd.unit_dir(scope), force=args.force)
    except FileExistsError as exc:
        return fail(str(exc))
    except OSError as exc:
        hint = " (a system unit needs root: sudo)" if args.system else ""
        return fail(f"cannot write the unit: {os_error_text(exc)}{hint}", FAILED)
    print(f"systemd unit written: {path}")
    print("enable it (start now and on every boot):")
    for step in systemd.enable_steps(scope, run_as):
        print(f"  {step}")
    return 0
