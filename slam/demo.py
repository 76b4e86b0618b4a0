"""The simulated SLAM demo: a car drives laps of a circle among landmarks (the report's
experiment); after each lap the landmark errors and covariance ellipses are summarised."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from slam.align import aligned_rmse
from slam.ekf import EkfSlam
from slam.ellipse import covariance_ellipse
from slam.sim import CircleScenario, CircleSimulation


def demo_scenario() -> CircleScenario:
    """The demo's setting: 1.5 m circle at 0.3 m/s, 12 landmarks, a camera-like sensor
    (3 cm, 1.5 deg) and loose odometry (4 cm/s, 2 deg of steering)."""
    return CircleScenario(
        sigma_range=0.03,
        sigma_bearing=math.radians(1.5),
        sigma_v=0.04,
        sigma_gamma=math.radians(2.0),
        initial_pose_std=(1e-3, 1e-3, math.radians(0.01)),
    )


@dataclass(frozen=True)
class LapReport:
    """Figures at the end of one lap.

    ``landmark_rmse_m``: RMS distance of the estimated landmarks from the true ones (no
    alignment); ``landmark_rmse_aligned_m``: the same after the best rigid 2D alignment (the
    error of the map's shape); ``mean_semi_major_m`` / ``mean_ellipse_area_m2``: mean over the
    landmarks of the 95 % ellipse's semi-major axis and area; ``pose_error_m``: distance of the
    estimated car from the true one; ``readings`` / ``gated``: readings this lap, readings gated.
    """

    lap: int
    landmarks: int
    landmark_rmse_m: float
    landmark_rmse_aligned_m: float
    mean_semi_major_m: float
    mean_ellipse_area_m2: float
    pose_error_m: float
    readings: int
    gated: int


def run_demo(
    laps: int = 5,
    seed: int = 0,
    scenario: CircleScenario | None = None,
    standstill_steps: int = 20,
) -> tuple[list[LapReport], EkfSlam]:
    """Run ``laps`` laps of the circle scenario; return one report per lap and the filter.

    ``standstill_steps``: readings taken while parked at the start before driving off (they
    anchor the map better: the start is the only time the pose is known without the map).
    """
    if laps < 1:
        raise ValueError("laps must be at least 1")
    sc = scenario or demo_scenario()
    sim = CircleSimulation(sc, np.random.default_rng(seed))
    ekf = EkfSlam(sc.start_pose, sc.initial_cov)
    R = sc.reading_cov
    for _ in range(1 + max(0, standstill_steps)):
        ids, zs = sim.sense()
        ekf.update_many(ids.tolist(), zs, np.broadcast_to(R, (len(ids), 2, 2)), sc.sensor_offset)
    reports = []
    for lap in range(1, laps + 1):
        readings = 0
        gated_before = ekf.stats.gated
        for _ in range(sc.steps_per_lap):
            s = sim.step(sim.circle_control(ekf.pose))
            ekf.predict(sim.model, s.u, sc.control_cov, sc.dt)
            Rs = np.broadcast_to(R, (len(s.ids), 2, 2))
            ekf.update_many(s.ids.tolist(), s.zs, Rs, sc.sensor_offset)
            readings += len(s.ids)
        order = np.array(ekf.landmark_ids)
        err = np.linalg.norm(ekf.landmark_means() - sc.landmarks[order], axis=1)
        ellipses = [
            covariance_ellipse(m, c, 0.95, n_points=8)
            for m, c in zip(ekf.landmark_means(), ekf.landmark_covs(), strict=True)
        ]
        reports.append(
            LapReport(
                lap=lap,
                landmarks=ekf.n_landmarks,
                landmark_rmse_m=float(np.sqrt(np.mean(err**2))),
                landmark_rmse_aligned_m=aligned_rmse(ekf.landmark_means(), sc.landmarks[order]),
                mean_semi_major_m=float(np.mean([e.semi_major for e in ellipses])),
                mean_ellipse_area_m2=float(np.mean([e.area for e in ellipses])),
                pose_error_m=float(np.linalg.norm(ekf.pose[:2] - sim.pose[:2])),
                readings=readings,
                gated=ekf.stats.gated - gated_before,
            )
        )
    return reports, ekf
