"""Builds the running service from the config: the car (real or simulated), perception, the
estimator loop, the navigator, the viser view and the recorder; and tears it down in reverse
order with the motors stopped."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hardware.interfaces import Car
from navigation.command import DriveCommand
from navigation.controller import CarLimits
from navigation.follower import PathFollower
from navigation.guard import CarBody, GuardConfig
from navigation.path import NoPathError
from navigation.world import ObstacleConfig
from server.auth import load_or_create_token
from server.car_factory import open_car
from server.config import ServiceConfig, sensor_settings
from server.core import CoreSettings
from server.loop import ControlLoop, LoopFaultError, LoopSettings, Publisher
from server.manual import ManualLimits
from server.navigator import Navigator, follower_config
from server.offthread import OffThread
from server.perception import CameraPerception, DirectPerception, Perception, SensorSetup
from server.recorder import Opener, Recorder, open_file
from server.retention import RUN_DIR_FORMAT, prune_runs
from server.state import GoalPose
from vision.camera import CameraModel
from vision.registry import LandmarkInfo, LandmarkRegistry
from vision.sensor import SensorConfig

log = logging.getLogger(__name__)

PUBLISH_THREAD = "publish"  # the thread that renders the API's answers and updates the view


@dataclass
class Service:
    """Everything that runs; built by :func:`build_service`, started by :meth:`start`."""

    config: ServiceConfig
    car: Car
    loop: ControlLoop
    navigator: Navigator
    bounds: tuple[float, float, float, float]
    token: str
    camera_model: CameraModel | None
    manual: ManualLimits  # manual drive's full stick: speed (car's top at most), steering
    recorder: Recorder | None = None
    viser_server: Any = None
    view: Any = None
    publishing: OffThread | None = None
    task: asyncio.Task[None] | None = None

    async def start(self, with_viser: bool = True) -> None:
        """Start the viser server (optional) and the control loop task."""
        if with_viser:
            self.start_viser()
        if self.config.loop.start_mode == "circle":
            self.loop.start_circle()
        self.task = asyncio.create_task(self.loop.run(), name="picar-loop")

    def start_viser(self) -> None:
        import viser

        from server.view import ViserMap

        cfg = self.config.service
        self.viser_server = viser.ViserServer(host=cfg.host, port=cfg.viser_port, verbose=False)
        hfov = math.radians(60.0)
        if self.camera_model is not None:
            hfov = 2.0 * self.camera_model.half_fov()[0]
        self.view = ViserMap(
            self.viser_server,
            self.bounds,
            token=self.token,
            on_goal_click=self.goal_from_click,
            camera_hfov=hfov,
            camera_x=self.car.geometry.camera.x,
        )
        self.view.publish(self.loop.latest)
        self.publish_off_loop(self.view)

    def publish_off_loop(self, target: Publisher) -> None:
        """Have ``target`` see each published state on the one publishing thread (never on the
        loop's), after the publishers added before it."""
        if self.publishing is None:
            self.publishing = OffThread(PUBLISH_THREAD)
            self.loop.publishers.append(self.publishing)
        self.publishing.add(target)

    @property
    def viser_port(self) -> int:
        if self.viser_server is not None:
            return int(self.viser_server.get_port())
        return self.config.service.viser_port

    def goal_from_click(self, x: float, y: float) -> str:
        """A goal set by clicking the viser ground plane (runs in viser's thread)."""
        try:
            legs = self.loop.start_route([GoalPose(x, y)], None)
        except (NoPathError, LoopFaultError) as exc:
            return f"No: {exc}"
        return f"Driving to ({x:.2f}, {y:.2f}) m, path {legs[0].length_m:.2f} m"

    async def stop(self) -> None:
        """Motors first, whatever else fails: stop the car, then the loop, viser, the recorder
        and last the car's close (motors off, camera released), each even when one before it
        fails; the first failure is raised at the end (e.g. a full disk on the log's close)."""
        errors: list[BaseException] = []
        with _kept(errors):
            self.car.drive.stop()
        with _kept(errors):
            self.loop.stop("service stopping")
        if self.task is not None:
            self.task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self.task
        with _kept(errors):
            self.loop.shutdown()
        if self.publishing is not None:
            with _kept(errors):
                self.publishing.close()
        if self.viser_server is not None:
            with contextlib.suppress(Exception):
                self.viser_server.stop()
        if self.recorder is not None:
            with _kept(errors):
                self.recorder.close()
        with _kept(errors):
            self.car.close()
        if errors:
            raise errors[0]


@contextlib.contextmanager
def _kept(errors: list[BaseException]) -> Iterator[None]:
    """Run a shutdown stage; a failure is logged and kept, and the next stages still run."""
    try:
        yield
    except Exception as exc:
        log.exception("shutdown: a stage failed; carrying on with the others")
        errors.append(exc)


def _registry(config: ServiceConfig, world: Any | None) -> LandmarkRegistry:
    """The registry file when configured; in simulation the world's tag sizes are added."""
    reg = LandmarkRegistry.load(config.car.registry) if config.car.registry else LandmarkRegistry()
    if world is not None:
        for lm in world.landmarks:
            if lm.key not in reg:
                reg.add(LandmarkInfo(lm.tag_id, lm.size_m, family=lm.family))
    return reg


def _world_families(config: ServiceConfig, world: Any | None) -> dict[str, list[str]]:
    """In simulation, unless the config names them, read only the families the world has (a
    family not in the world costs its detector on every frame for nothing)."""
    if world is None or "families" in config.sensor or not world.landmarks:
        return {}
    return {"families": sorted({lm.family.value for lm in world.landmarks})}


def build_service(
    config: ServiceConfig, *, car: Car | None = None, world: Any = None, opener: Opener = open_file
) -> Service:
    """Build (but do not start) the service. ``car``/``world`` may be injected (tests), and
    ``opener``, which opens the recorder's files (a full disk in tests and benchmarks)."""
    token = load_or_create_token(config.service.token, config.service.token_file)
    if car is None:
        car, world = open_car(config)
    try:
        return _build(config, car, world, token, opener)
    except BaseException:
        car.close()  # a bad file after the car was opened: motors off, camera released
        raise


def _build(config: ServiceConfig, car: Car, world: Any, token: str, opener: Opener) -> Service:
    geometry = car.geometry

    bounds: tuple[float, float, float, float]
    if world is not None:
        xmin, ymin, xmax, ymax = (float(b) for b in world.bounds)
        bounds = (xmin, ymin, xmax, ymax)
    elif config.navigation.arena is not None:
        bounds = config.navigation.arena
    else:
        bounds = (-5.0, -5.0, 5.0, 5.0)

    camera_model: CameraModel | None = None
    perception: Perception
    surveyed: dict[int, np.ndarray] = {}
    if config.car.sensor == "direct" and car.simulated and world is not None:
        from hardware.sim.direct_sensor import DirectSensor

        direct = DirectSensor(world, car, seed=config.car.seed + 1)
        perception = DirectPerception(direct.observe, car.clock.now)
    else:
        lens = getattr(car.camera, "model", None)  # the simulator's lens, when it has one
        if config.car.camera_file:
            camera_model = CameraModel.load(config.car.camera_file)
        elif isinstance(lens, CameraModel):
            camera_model = lens
        else:
            camera_model = CameraModel.default()
        registry = _registry(config, world)
        surveyed = {
            info.key: np.array(info.position[:2], dtype=float)
            for info in registry.entries.values()
            if info.position is not None
        }
        setup = SensorSetup(
            camera_model,
            geometry.camera,
            registry,
            SensorConfig.from_mapping(
                sensor_settings(
                    config,
                    real_time=not car.simulated or config.car.realtime,
                    # rendered through the lens and mounting the sensor reads them with
                    simulated_camera=car.simulated,
                )
                | _world_families(config, world)
            ),
        )
        perception = CameraPerception(
            car.camera,
            setup,
            config.loop.frames_per_step,
            in_process=config.loop.perception == "thread",
            heartbeat_timeout_s=config.loop.heartbeat_timeout_s,
        )

    nav = config.navigation
    stand = nav.stand_radius
    if stand is None:
        stand = float(getattr(world, "stand_radius", 0.10))
    limits = CarLimits.from_geometry(geometry)
    follower = PathFollower(
        limits,
        follower_config(
            config.loop.period_s, min(nav.cruise_speed, geometry.max_speed), nav.margin
        ),
    )
    navigator = Navigator(
        bounds=bounds,
        obstacles=ObstacleConfig(
            stand_radius=stand,
            car_radius=geometry.radius + geometry.wheelbase / 2,  # body disc ahead of the axle
            margin=nav.margin,
            k_sigma=nav.k_sigma,
        ),
        follower=follower,
        circle=DriveCommand(nav.circle_speed, nav.circle_steering),
        polygons=list(getattr(world, "obstacles", []) or []),
        default_planner=nav.planner,
        body=CarBody(
            geometry.radius, geometry.wheelbase / 2, limits.wheelbase, limits.max_steering
        ),
        guard_config=GuardConfig(  # never less than a period: the next step may change it
            horizon_s=max(nav.guard_horizon_s, config.loop.period_s), k_sigma=nav.guard_k_sigma
        ),
    )
    s = config.slam
    initial_pose = s.initial_pose
    if car.simulated and car.truth is not None and s.initial_pose == (0.0, 0.0, 0.0):
        x, y, theta = (float(v) for v in car.truth.true_pose())
        initial_pose = (x, y, theta)  # the map frame = the world frame
    settings = LoopSettings(
        camera_stale_s=config.loop.camera_stale_s,
        watch_camera=config.car.sensor == "camera",
        perception_deadline_s=config.loop.perception_deadline_s,
        stage_deadline_s=config.loop.stage_deadline_s,
        core=CoreSettings(
            period_s=config.loop.period_s,
            overrun_streak=config.loop.overrun_streak,
            speed_sigma_frac=s.speed_sigma_frac,
            speed_sigma_min=s.speed_sigma_min,
            steering_sigma=s.steering_sigma,
            initial_sigma_xy=s.initial_sigma_xy,
            initial_sigma_theta=s.initial_sigma_theta,
            gate_chi2=s.gate_chi2,
            calibrate_odometry=s.calibrate_odometry,
            start_observe_s=config.loop.start_observe_s,
        ),
    )
    recorder = None
    if config.record.enabled:
        rec = config.record
        prune_runs(rec.directory, rec.keep_runs, rec.keep_mb)
        directory = Path(rec.directory).expanduser() / time.strftime(RUN_DIR_FORMAT)
        meta = {
            "initial_pose": list(initial_pose),
            "initial_sigma_xy": s.initial_sigma_xy,
            "initial_sigma_theta": s.initial_sigma_theta,
            "gate_chi2": s.gate_chi2,
            "calibrate_odometry": s.calibrate_odometry,
            "wheelbase": geometry.wheelbase,
            "simulated": car.simulated,
            "config": {
                k: asdict(v) if hasattr(v, "__dataclass_fields__") else v
                for k, v in asdict_sections(config).items()
            },
        }
        try:
            recorder = Recorder(directory, meta, frames=config.record.frames, opener=opener)
        except OSError as exc:
            log.warning("recording disabled: cannot write %s (%s)", directory, exc)
    loop = ControlLoop(
        car,
        perception,
        navigator,
        settings,
        initial_pose=initial_pose,
        surveyed=surveyed,
        recorder=recorder,
    )
    return Service(
        config=config,
        car=car,
        loop=loop,
        navigator=navigator,
        bounds=bounds,
        token=token,
        camera_model=camera_model,
        manual=ManualLimits(min(nav.manual_max_speed, limits.max_speed), limits.max_steering),
        recorder=recorder,
    )


def asdict_sections(config: ServiceConfig) -> dict[str, Any]:
    """The config's sections (the token left out: it must never land in a log)."""
    out = {}
    for name in ("service", "car", "loop", "slam", "navigation", "record", "sim", "sensor"):
        section = getattr(config, name)
        if name == "service":
            from dataclasses import replace

            section = replace(section, token=None)
        out[name] = section
    return out
