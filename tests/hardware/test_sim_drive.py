"""The simulated drive: bicycle circles, actuator lag and limits, noise, faults, collisions."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from common.config import ConfigError
from hardware.interfaces import Drive, DriveFault
from hardware.sim.clock import SimClock
from hardware.sim.config import SimConfig
from hardware.sim.drive import SimDrive
from hardware.sim.physics import SimPhysics
from hardware.sim.world import World, WorldLandmark

OPEN = World(bounds=(-10.0, -10.0, 10.0, 10.0), landmarks=[], start=(0.0, 0.0, 0.3))


def _drive(config: SimConfig, world: World = OPEN, seed: int = 0) -> tuple[SimDrive, SimClock]:
    clock = SimClock(realtime=False)
    physics = SimPhysics(world, config, clock, np.random.default_rng(seed))
    return SimDrive(physics), clock


def _fit_circle(xy: np.ndarray) -> tuple[np.ndarray, float]:
    """Algebraic (Kasa) least-squares circle: centre, radius."""
    A = np.column_stack([2 * xy[:, 0], 2 * xy[:, 1], np.ones(len(xy))])
    b = (xy**2).sum(axis=1)
    (cx, cy, c), *_ = np.linalg.lstsq(A, b, rcond=None)
    return np.array([cx, cy]), math.sqrt(c + cx * cx + cy * cy)


def _drive_circle(config: SimConfig, v: float, gamma: float, t_end: float, seed: int = 0):
    drive, clock = _drive(config, seed=seed)
    drive.apply(v, gamma)
    clock.advance(t_end)
    drive.physics.advance()
    return drive.physics.history()


def test_sim_drive_is_a_drive() -> None:
    drive, _ = _drive(SimConfig())
    assert isinstance(drive, Drive)


@pytest.mark.parametrize("gamma", [0.15, -0.3, 0.55])
def test_ideal_circle_radius_exact_and_closes(gamma: float) -> None:
    cfg = SimConfig().ideal()
    v = 0.2
    R = cfg.wheelbase / math.tan(abs(gamma))
    lap = 2 * math.pi * R / v
    times, poses = _drive_circle(cfg, v, gamma, lap)
    centre, r_fit = _fit_circle(poses[:, :2])
    assert r_fit == pytest.approx(R, abs=1e-9)
    assert np.allclose(np.linalg.norm(poses[:, :2] - centre, axis=1), R, atol=1e-9)
    # the centre lies to the left (gamma > 0) or right of the start, one radius away
    start = np.array(OPEN.start)
    left = np.array([-math.sin(start[2]), math.cos(start[2])])
    assert np.allclose(centre, start[:2] + math.copysign(R, gamma) * left, atol=1e-9)
    # the lap ends where it began (the physics tick quantises the time to 10 ms)
    end = drive_pose_at(times, poses, lap)
    assert np.linalg.norm(end[:2] - start[:2]) < v * cfg.physics_dt
    assert abs(math.remainder(end[2] - start[2], 2 * math.pi)) < v * cfg.physics_dt / R


def drive_pose_at(times: np.ndarray, poses: np.ndarray, t: float) -> np.ndarray:
    i = int(np.argmin(np.abs(times - t)))
    return poses[i]


def test_lagged_noiseless_circle_settles_to_the_bicycle_radius() -> None:
    cfg = SimConfig().noiseless()  # lag and steering slew on, no noise
    v, gamma = 0.25, 0.4
    R = cfg.wheelbase / math.tan(gamma)
    times, poses = _drive_circle(cfg, v, gamma, 12.0)
    steady = poses[times > 2.0]
    _, r_fit = _fit_circle(steady[:, :2])
    assert r_fit == pytest.approx(R, abs=1e-9)


def test_noisy_circle_has_the_radius_of_the_biased_steering() -> None:
    cfg = dataclasses.replace(
        SimConfig(),
        speed_scale_error=0.05,
        steering_offset=0.02,
        speed_noise=0.02,
        steering_noise=0.005,
    )
    v, gamma = 0.2, 0.3
    R_nominal = cfg.wheelbase / math.tan(gamma)
    g = gamma + cfg.steering_offset
    R_pred = cfg.wheelbase / math.tan(g)
    v_true = v * (1 + cfg.speed_scale_error)
    lap = 2 * math.pi * R_pred / v_true
    # Per-tick steering noise averaged over a lap of N ticks moves the curvature by about
    # sigma / sqrt(N) * (1 + tan^2 g) / L; allow 6 of those (plus the heading random walk).
    n = lap / cfg.physics_dt
    sigma_r = R_pred * cfg.steering_noise / math.sqrt(n) * (1 + math.tan(g) ** 2) / math.tan(g)
    for seed in range(3):
        times, poses = _drive_circle(cfg, v, gamma, 2.0 + lap, seed=seed)
        lap_poses = poses[times > 2.0]
        _, r_fit = _fit_circle(lap_poses[:, :2])
        assert abs(r_fit - R_pred) < 6 * sigma_r + 2e-3
        # the steering offset is really there: the fit is far nearer R_pred than R_nominal
        assert abs(r_fit - R_pred) < 0.2 * abs(R_pred - R_nominal)
        # the path length over the lap matches the biased speed (noise averages out)
        steps = np.linalg.norm(np.diff(lap_poses[:, :2], axis=0), axis=1).sum()
        duration = times[times > 2.0][-1] - times[times > 2.0][0]
        assert steps / duration == pytest.approx(v_true, rel=0.005)


def test_speed_lag_and_steering_slew() -> None:
    cfg = SimConfig().noiseless()
    drive, clock = _drive(cfg)
    state = drive.apply(0.2, 0.3)
    assert (state.speed, state.steering) == (0.2, 0.3)
    ph = drive.physics
    clock.advance(cfg.speed_time_constant)
    ph.advance()
    assert ph.speed == pytest.approx(0.2 * (1 - math.exp(-1)), rel=1e-9)
    # 4 rad/s: 0.3 rad takes 75 ms; after 50 ms (+ the tick) the servo is part way
    drive2, clock2 = _drive(cfg)
    drive2.apply(0.2, 0.3)
    clock2.advance(0.05)
    drive2.physics.advance()
    assert drive2.physics.steering == pytest.approx(cfg.steering_rate * 0.05, abs=1e-12)
    clock2.advance(0.05)
    drive2.physics.advance()
    assert drive2.physics.steering == pytest.approx(0.3, abs=1e-12)


def test_commands_are_clamped_and_non_finite_stops() -> None:
    cfg = SimConfig()
    drive, clock = _drive(cfg)
    s = drive.apply(5.0, -2.0)
    assert (s.speed, s.steering) == (cfg.max_speed, -cfg.max_steering)
    assert drive.state == s
    with pytest.raises(ValueError, match="finite"):
        drive.apply(float("nan"), 0.0)
    assert drive.physics.command == (0.0, 0.0)


def test_stop_brings_the_car_to_rest_and_parked_car_does_not_creep() -> None:
    drive, clock = _drive(SimConfig())  # with noise
    drive.apply(0.3, 0.2)
    clock.advance(2.0)
    drive.stop()
    clock.advance(3.0)
    drive.physics.advance()
    p1 = drive.physics.pose.copy()
    assert abs(drive.physics.speed) < 1e-6
    clock.advance(5.0)
    drive.physics.advance()
    assert np.linalg.norm(drive.physics.pose[:2] - p1[:2]) < 1e-6


def test_injected_fault_stops_the_car_and_raises_until_cleared() -> None:
    drive, clock = _drive(SimConfig().noiseless())
    drive.apply(0.2, 0.0)
    drive.inject_fault("I2C Errno 121 (simulated)", at=1.0)
    clock.advance(0.9)
    assert drive.apply(0.2, 0.0).fault is None
    clock.advance(0.2)
    assert drive.state.fault == "I2C Errno 121 (simulated)"
    with pytest.raises(DriveFault, match="Errno 121"):
        drive.apply(0.2, 0.0)
    clock.advance(2.0)
    drive.physics.advance()
    assert abs(drive.physics.speed) < 1e-4  # the motors were stopped at the fault
    with pytest.raises(DriveFault):
        drive.apply(0.2, 0.0)
    drive.clear_fault()
    assert drive.apply(0.2, 0.0).fault is None


def test_transient_fault_raises_once() -> None:
    drive, clock = _drive(SimConfig())
    drive.inject_fault("glitch", persistent=False)
    with pytest.raises(DriveFault, match="glitch"):
        drive.apply(0.1, 0.0)
    assert drive.apply(0.1, 0.0).fault is None


def test_collision_with_a_stand_stops_the_car_short_of_it() -> None:
    world = World(
        bounds=(-1.0, -1.0, 3.0, 1.0),
        landmarks=[WorldLandmark(5, 1.5, 0.0, math.pi)],
        stand_radius=0.12,
        start=(0.0, 0.0, 0.0),
    )
    cfg = SimConfig().noiseless()
    drive, clock = _drive(cfg, world)
    drive.apply(0.3, 0.0)
    clock.advance(10.0)
    assert "landmark 5" in (drive.state.fault or "")
    with pytest.raises(DriveFault, match="collision"):
        drive.apply(0.3, 0.0)
    ph = drive.physics
    body = ph.pose[0] + cfg.wheelbase / 2
    gap = 1.5 - body - cfg.car_radius - world.stand_radius
    assert 0.0 <= gap < 0.3 * cfg.physics_dt + 1e-9
    assert ph.speed == 0.0 and ph.contact is not None


def test_start_on_a_stand_is_refused() -> None:
    world = World(
        bounds=(-1.0, -1.0, 1.0, 1.0),
        landmarks=[WorldLandmark(5, 0.2, 0.0, math.pi)],
        stand_radius=0.12,
    )
    with pytest.raises(ValueError, match="start"):
        _drive(SimConfig(), world)


def test_bad_config_names_the_field() -> None:
    with pytest.raises(ConfigError, match=r"^SimConfig: wheelbase: must be > 0 \(got 0.0\)$"):
        SimConfig(wheelbase=0.0)
    with pytest.raises(ConfigError, match=r"^SimConfig: max_steering: must be > 0 and < 1.5708"):
        SimConfig(max_steering=2.0)
    with pytest.raises(ConfigError, match=r"^SimConfig: camera_buffer: must be >= 1 \(got 0\)"):
        SimConfig(camera_buffer=0)


def test_config_from_a_table_names_bad_keys() -> None:
    cfg = SimConfig.from_mapping(
        {"steering_noise": 0.0, "mounting": {"x": 0.08, "z": 0.1}, "camera_fps": 30}
    )
    assert cfg.steering_noise == 0.0 and cfg.camera_fps == 30
    assert cfg.mounting.x == 0.08 and cfg.mounting.z == 0.1 and cfg.mounting.lens_offset == 0.02
    with pytest.raises(ValueError, match=r"^sim\.colour: unknown key"):
        SimConfig.from_mapping({"colour": 1})
    with pytest.raises(ValueError, match=r"^sim\.mounting\.roll: unknown key"):
        SimConfig.from_mapping({"mounting": {"roll": 1.0}})
    with pytest.raises(ValueError, match=r"^sim\.max_speed: "):
        SimConfig.from_mapping({"max_speed": -1.0})


@pytest.mark.parametrize(
    ("table", "key"),
    [
        ({"mounting": {"x": "front"}}, "mounting.x"),
        ({"steering_rate": "fast"}, "steering_rate"),
        ({"max_steering": "wide"}, "max_steering"),
        ({"camera_fps": True}, "camera_fps"),
    ],
)
def test_config_values_of_the_wrong_type_name_their_key(table: dict, key: str) -> None:
    with pytest.raises(ValueError, match=rf"^sim\.{key}: "):
        SimConfig.from_mapping(table)
