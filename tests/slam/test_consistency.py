"""Monte-Carlo consistency of the filter (Bar-Shalom's NEES test).

M = 40 seeded runs of 1.5 laps of the circle scenario (bicycle car, range-bearing sensor at an
offset, known noise). For each step k the average pose NEES over the runs, times M, is
chi-square with 3M degrees of freedom if the filter is consistent, so it must lie inside
``chi2.ppf([0.025, 0.975], 3M) / M``. We check the FRACTION OF STEPS inside these per-step
bounds (>= 90 %, nominally 95 %) rather than a time-average against bounds for 3MK degrees of
freedom, because the K steps of one run are strongly correlated: their sum is not chi-square
with 3MK dof, and those much tighter bounds would be wrong. The time-averaged ANEES is checked
against the per-step bounds as a plain sanity figure. The map is checked with the joint NEES of
all landmarks at the end of each run (2L dof; runs are independent, so the average over M runs
times M is chi-square with 2LM dof), and each landmark's 2-dof NEES averaged over the runs.
A filter that is right but overconfident (noise covariances four times too small) must fail.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from slam.ekf import EkfSlam
from slam.geometry import wrap_angle
from slam.sim import CircleScenario, CircleSimulation

M = 40
LAPS = 1.5


def _monte_carlo(batched: bool, noise_scale: float = 1.0, runs: int = M, laps: float = LAPS):
    sc = CircleScenario()
    K = int(sc.steps_per_lap * laps)
    L = len(sc.landmarks)
    R, U = sc.reading_cov * noise_scale, sc.control_cov * noise_scale
    pose_nees = np.zeros((runs, K))
    map_nees = np.zeros(runs)
    lm_nees = np.zeros((runs, L))
    for run in range(runs):
        sim = CircleSimulation(sc, np.random.default_rng(1000 + run))
        ekf = EkfSlam(sc.start_pose, sc.initial_cov)
        ids, zs = sim.sense()
        for i, z in zip(ids, zs, strict=True):
            ekf.update(int(i), z, R, sc.sensor_offset)
        for k in range(K):
            s = sim.step()
            ekf.predict(sim.model, s.u, U, sc.dt)
            if batched:
                Rs = np.repeat(R[None], len(s.ids), axis=0)
                ekf.update_many(s.ids.tolist(), s.zs, Rs, sc.sensor_offset, batched=True)
            else:
                for i, z in zip(s.ids, s.zs, strict=True):
                    ekf.update(int(i), z, R, sc.sensor_offset)
            e = s.true_pose - ekf.pose
            e[2] = wrap_angle(e[2])
            pose_nees[run, k] = e @ np.linalg.solve(ekf.pose_cov, e)
        assert ekf.n_landmarks == L, "every landmark is seen in every run"
        order = np.array(ekf.landmark_ids)
        err = sc.landmarks[order] - ekf.landmark_means()
        map_nees[run] = err.reshape(-1) @ np.linalg.solve(ekf.cov[3:, 3:], err.reshape(-1))
        covs = ekf.landmark_covs()
        lm_nees[run, order] = np.einsum("li,lij,lj->l", err, np.linalg.inv(covs), err)
    return pose_nees, map_nees, lm_nees, L


@pytest.mark.parametrize("batched", [False, True], ids=["sequential", "batched"])
def test_pose_and_map_nees_inside_95_percent_bounds(batched: bool) -> None:
    pose_nees, map_nees, lm_nees, L = _monte_carlo(batched)
    lo, hi = np.asarray(chi2.ppf([0.025, 0.975], 3 * M)) / M
    anees = pose_nees.mean(axis=0)
    inside = np.mean((anees >= lo) & (anees <= hi))
    assert inside >= 0.90, f"only {inside:.0%} of steps inside [{lo:.2f}, {hi:.2f}]"
    assert lo <= anees.mean() <= hi
    lo_m, hi_m = np.asarray(chi2.ppf([0.025, 0.975], 2 * L * M)) / M
    assert lo_m <= map_nees.mean() <= hi_m, (map_nees.mean(), lo_m, hi_m)
    lo_l, hi_l = np.asarray(chi2.ppf([0.025, 0.975], 2 * M)) / M
    per_lm = lm_nees.mean(axis=0)
    assert np.sum((per_lm >= lo_l) & (per_lm <= hi_l)) >= L - 2, per_lm


def test_an_overconfident_filter_fails_the_same_test() -> None:
    runs = 30
    pose_nees, map_nees, _, L = _monte_carlo(False, noise_scale=0.25, runs=runs, laps=1.0)
    lo, hi = np.asarray(chi2.ppf([0.025, 0.975], 3 * runs)) / runs
    anees = pose_nees.mean(axis=0)
    assert np.mean((anees >= lo) & (anees <= hi)) < 0.2
    assert map_nees.mean() > chi2.ppf(0.975, 2 * L * runs) / runs
