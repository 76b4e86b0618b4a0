"""The MRCLAM drive and camera timing models: command-change noise, yaw-rate dead zone, camera
delay (`slam.evaluate.MrclamSetting`; derivation in benchmarks/mrclam_odometry.py)."""

from __future__ import annotations

import numpy as np
import pytest

from slam.evaluate import Controls, MrclamSetting, Preintegration, condition_controls, run_robot
from slam.geometry import wrap_angle
from slam.motion import arc_move
from slam.mrclam import MrclamDataset, Odometry

#: only the command-change noise: every continuous noise term off
CHANGE_ONLY = MrclamSetting(
    speed_noise_per_speed=0.0,
    speed_noise_floor=0.0,
    yaw_noise_per_yaw_rate=0.0,
    yaw_noise_per_speed=0.0,
    yaw_noise_floor=0.0,
    yaw_noise_per_command_change_s=0.07,
)


def _stepped_controls() -> Controls:
    """Five held commands (0.4 s each, sampled at 20 ms) with large yaw-rate changes."""
    rates = [0.0, -0.398, 0.19, -0.398, 0.0]
    n = 20
    t = np.arange(len(rates) * n + 1, dtype=float) * 0.02
    w = np.repeat(rates, n)
    change = np.zeros(w.size)
    change[::n] = np.abs(np.diff(np.asarray(rates), prepend=0.0))
    return Controls(t=t, v=np.full(w.size, 0.08), omega=w, omega_change=change)


def test_condition_controls_reports_command_changes_and_dead_zone() -> None:
    t = np.arange(6, dtype=float) * 0.1
    w = np.array([0.0, 0.005, -0.2, -0.2, 0.4, 0.4])
    odo = Odometry(t=t, v=np.full(6, 0.07), omega=w)
    s = MrclamSetting(odometry_delay_s=0.0, control_time_constant_s=0.0, yaw_rate_dead_zone=0.01)
    c = condition_controls(odo, s)
    # the robot starts from rest: the first sample's change is its own rate
    assert c.omega_change == pytest.approx([0.0, 0.005, 0.205, 0.0, 0.6, 0.0])
    # rates under the dead zone are not turned; larger ones lose it, keeping their sign
    assert c.omega == pytest.approx([0.0, 0.0, -0.19, -0.19, 0.39, 0.39])
    plain = condition_controls(odo, MrclamSetting.plain())
    assert plain.omega == pytest.approx(w)


def test_command_change_heading_variance_is_the_sum_over_changes() -> None:
    controls = _stepped_controls()
    pre = Preintegration(controls, [0.3, 1.1], CHANGE_ONLY)
    end = pre.times.size - 1
    _, U = pre.increment(0, end)
    changes = controls.omega_change
    assert changes is not None
    expected = float(np.sum((0.07 * changes) ** 2))
    assert U[2, 2] == pytest.approx(expected, rel=1e-12)
    # without the setting's change noise (or without changes) the increment is noise-free
    quiet = Preintegration(controls, [], CHANGE_ONLY.replace(yaw_noise_per_command_change_s=0.0))
    assert np.all(quiet.increment(0, quiet.times.size - 1)[1] == 0.0)


def test_command_change_covariance_matches_monte_carlo() -> None:
    """The first-order increment covariance against sampled timing errors, driven exactly."""
    controls = _stepped_controls()
    pre = Preintegration(controls, [], CHANGE_ONLY)
    u, U = pre.increment(0, pre.times.size - 1)
    rng = np.random.default_rng(11)
    changes = controls.omega_change
    assert changes is not None
    n = 4000
    samples = np.empty((n, 3))
    for k in range(n):
        kick = rng.normal(0.0, 0.07, changes.size) * changes  # heading error per change
        pose = np.zeros(3)
        for j in range(controls.v.size):
            dt = float(controls.t[j + 1] - controls.t[j])
            pose = arc_move(pose, controls.v[j] * dt, controls.omega[j] * dt + kick[j])
        samples[k] = pose
    err = samples - u
    err[:, 2] = wrap_angle(err[:, 2])
    # A heading error moves the end across the track to first order (y, theta in the frame of
    # the start: the robot drove along x); along the track it is second order (x: left out).
    lateral = err[:, 1:]
    block = U[1:, 1:]
    cov = lateral.T @ lateral / n
    for i in range(2):  # within 4 sampling stds (relative sqrt(2 / n))
        assert cov[i, i] == pytest.approx(block[i, i], rel=4 * np.sqrt(2 / n))
    nees = np.einsum("ij,ij->i", lateral, np.linalg.solve(block, lateral.T).T)
    assert float(np.mean(nees)) == pytest.approx(2.0, abs=4 * np.sqrt(4 / n))  # chi2(2)


def test_camera_delay_moves_each_reading_to_when_its_image_was_taken(
    mrclam_slice: MrclamDataset,
) -> None:
    rec = mrclam_slice.robots[3]
    window = (0.0, 60.0)
    on_stamp = run_robot(rec, mrclam_slice.landmarks, window=window)
    delayed = run_robot(
        rec, mrclam_slice.landmarks, MrclamSetting(camera_delay_s=0.05), window=window
    )
    assert delayed.readings_used + delayed.readings_gated == (
        on_stamp.readings_used + on_stamp.readings_gated
    )
    t0 = float(rec.odometry.t[0])
    stamps = np.unique(rec.readings.t[(rec.readings.t > t0 + 0.05) & (rec.readings.t <= t0 + 60)])
    assert np.all(np.isin(stamps - 0.05, delayed.trajectory_t))
    assert np.all(np.isin(stamps, on_stamp.trajectory_t))
    assert delayed.ate_m != on_stamp.ate_m
