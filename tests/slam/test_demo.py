import math

import numpy as np
import pytest

from server.cli import main
from slam.align import aligned_rmse, rigid_align_2d
from slam.demo import run_demo
from slam.mapio import load_map
from slam.sim import CircleScenario, CircleSimulation


def test_demo_errors_and_ellipses_shrink_lap_after_lap() -> None:
    reports, ekf = run_demo(laps=4, seed=0)
    assert [r.lap for r in reports] == [1, 2, 3, 4]
    assert all(r.landmarks == 12 for r in reports)
    sizes = [r.mean_semi_major_m for r in reports]
    assert all(b < a for a, b in zip(sizes, sizes[1:], strict=False)), sizes
    assert sizes[-1] < 0.8 * sizes[0]
    assert reports[-1].landmark_rmse_aligned_m < 0.7 * reports[0].landmark_rmse_aligned_m
    assert reports[-1].landmark_rmse_m < reports[0].landmark_rmse_m
    for r in reports:  # errors are of the size the ellipses claim
        assert r.landmark_rmse_m < r.mean_semi_major_m
        assert r.gated <= 0.02 * r.readings
    assert ekf.is_psd()


def test_circle_control_keeps_the_car_on_the_circle() -> None:
    sc = CircleScenario(sigma_gamma=math.radians(3.0))
    sim = CircleSimulation(sc, np.random.default_rng(3))
    radii = []
    for _ in range(4 * sc.steps_per_lap):
        sim.step(sim.circle_control(sim.pose))
        radii.append(math.hypot(sim.pose[0], sim.pose[1]))
    assert np.max(np.abs(np.array(radii) - sc.radius)) < 0.25


def test_rigid_alignment_recovers_a_transform() -> None:
    rng = np.random.default_rng(1)
    a = rng.uniform(-3, 3, (10, 2))
    ang = 0.7
    R = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
    b = a @ R.T + [1.0, -2.0]
    R_est, t, ang_est = rigid_align_2d(a, b)
    assert ang_est == pytest.approx(ang)
    np.testing.assert_allclose(R_est, R, atol=1e-12)
    np.testing.assert_allclose(t, [1.0, -2.0], atol=1e-12)
    assert aligned_rmse(a, b) == pytest.approx(0.0, abs=1e-12)
    noisy = b + rng.normal(0, 0.01, b.shape)
    assert aligned_rmse(a, noisy) < np.sqrt(np.mean(np.sum((a - noisy) ** 2, axis=1)))


def test_demo_command_prints_laps_and_saves_the_map(tmp_path, capsys) -> None:
    path = tmp_path / "demo_map.json"
    assert main(["demo", "--laps", "2", "--seed", "1", "--save-map", str(path)]) == 0
    out = capsys.readouterr().out
    assert "lap" in out and "semi-major" in out
    lines = [ln for ln in out.splitlines() if ln.strip().startswith(("1 ", "2 "))]
    assert len(lines) == 2
    saved = load_map(path)
    assert len(saved.landmark_ids) == 12 and saved.metadata["seed"] == 1
    assert main(["demo", "--laps", "0"]) == 2
