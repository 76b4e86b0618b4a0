"""Consistency along the unobservable rotation (issue 10, item 1), on a run built to excite it.

The robot drives a 40 s loop with no landmark in sight while its odometry under-reports the
yaw rate (the heading is 2 sigma off when landmarks come), then circles a tight cluster of
four landmarks for another 20 s, observing it every step. The map frame is anchored only by
the start pose, so nothing after the blind stretch can fix the map's rotation: a consistent
filter's heading variance must never fall below the batch solution's marginal heading
variance of the same data (`slam.refine`, every step a node); the batch uses all the data, the
filter at most as much. The textbook EKF (``Linearization.STANDARD``) gains information it
does not have (its variance falls to about 1/20 of the batch's), and must fail. Monte-Carlo
NEES (no bias, noise as modelled) is checked per step against the two-sided 95 % bounds as in
tests/slam/test_consistency.py (pose, 3 dof) and, averaged over the re-observation, for the
heading alone (1 dof). Without the bias the errors are small and the textbook filter's excess
confidence is too (heading NEES about 1.5 here), so the biased run is the one that exposes it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from slam.ekf import EkfSlam, Linearization
from slam.geometry import compose, wrap_angle
from slam.motion import IncrementModel
from slam.observe import observe_many
from slam.refine import SmootherProblem, refine

DT = 0.25
V, OMEGA = 0.3, 2.0 * math.pi / 40.0  # one loop in 40 s
STEPS_SEE, STEPS_BLIND, STEPS_BACK = 0, 160, 80
CLUSTER = np.array([[2.0, -0.15], [2.2, 0.1], [1.95, 0.15], [2.15, -0.05]]) + [0.0, -1.5]
U = np.diag([0.02**2, 0.01**2, 0.01**2])  # per step: along, across, heading
R = np.diag([0.05**2, 0.01**2])
P0 = np.diag([1e-6, 1e-6, 1e-6])
START = np.array([0.0, 0.0, 0.0])


def _simulate(rng: np.random.Generator, yaw_bias: float) -> tuple[list, list]:
    """Commanded increments and readings (ids, zs) per step; the true yaw is (1 + bias)."""
    pose = START.copy()
    controls, readings = [], []
    u = np.array([V * DT, 0.0, OMEGA * DT])
    for k in range(STEPS_SEE + STEPS_BLIND + STEPS_BACK):
        if k:
            noise = rng.normal(0.0, np.sqrt(np.diag(U)))  # U and R are diagonal
            true_u = u * [1.0, 1.0, 1.0 + yaw_bias] + noise
            pose = compose(pose, true_u)
            controls.append(u.copy())
        blind = STEPS_SEE <= k < STEPS_SEE + STEPS_BLIND
        if blind:
            readings.append((np.zeros(0, int), np.zeros((0, 2)), pose.copy()))
            continue
        z, _, _ = observe_many(pose, CLUSTER, (0.0, 0.0))
        z = z + rng.normal(0.0, np.sqrt(np.diag(R)), size=(len(CLUSTER), 2))
        z[:, 1] = wrap_angle(z[:, 1])
        readings.append((np.arange(len(CLUSTER)), z, pose.copy()))
    return controls, readings


def _filter(controls, readings, mode: Linearization):
    """Run the filter; per step its pose, pose covariance, and the true pose."""
    ekf = EkfSlam(START, P0, gate_chi2=None, linearization=mode)
    model = IncrementModel()
    out = []
    for k, (ids, zs, truth) in enumerate(readings):
        if k:
            ekf.predict(model, controls[k - 1], U, DT)
        for i, z in zip(ids, zs, strict=True):
            ekf.update(int(i), z, R)
        out.append((ekf.pose, ekf.pose_cov, truth))
    return out, ekf


def _batch(controls, readings, ekf: EkfSlam, poses) -> np.ndarray:
    """Marginal pose covariances of the batch solution of the same data."""
    nodes = np.array([k for k, (ids, _, _) in enumerate(readings) for _ in ids])
    lms = np.concatenate([ids for ids, _, _ in readings])
    zs = np.concatenate([z for _, z, _ in readings])
    order = np.array(ekf.landmark_ids)
    problem = SmootherProblem(
        poses=np.array(poses),
        increments=np.array(controls),
        increment_covs=np.repeat(U[None], len(controls), axis=0),
        prior_cov=P0,
        prior_pose=START,
        obs_node=nodes,
        obs_landmark=np.searchsorted(order, lms),
        obs_z=zs,
        obs_cov=np.repeat(R[None], len(zs), axis=0),
        landmarks=ekf.landmark_means()[np.argsort(order)],
    )
    result = refine(problem, robust_scale=math.inf)
    assert result.success
    return result.pose_covs


@pytest.mark.parametrize("mode", list(Linearization), ids=[m.value for m in Linearization])
def test_heading_variance_never_below_the_batch_solution(mode: Linearization) -> None:
    controls, readings = _simulate(np.random.default_rng(9), yaw_bias=0.04)
    out, ekf = _filter(controls, readings, mode)
    batch_covs = _batch(controls, readings, ekf, [p for p, _, _ in out])
    back = slice(STEPS_SEE + STEPS_BLIND, None)
    ratio = np.array([c[2, 2] for _, c, _ in out])[back] / batch_covs[back, 2, 2]
    # the heading is 2 sigma off when the cluster comes into view (the situation)
    k = STEPS_SEE + STEPS_BLIND
    e = wrap_angle(out[k - 1][0][2] - out[k - 1][2][2])
    assert 1.8 <= abs(e) / math.sqrt(out[k - 1][1][2, 2]) <= 3.0
    if mode is Linearization.STANDARD:
        assert ratio.min() < 0.2, ratio.min()  # the textbook filter's spurious information
    else:
        assert ratio.min() >= 0.98, ratio.min()


def _monte_carlo(mode: Linearization, runs: int) -> tuple[np.ndarray, np.ndarray]:
    """Pose NEES (3 dof) and heading NEES (1 dof) per run and step (noise as modelled)."""
    steps = STEPS_SEE + STEPS_BLIND + STEPS_BACK
    nees, heading = np.zeros((runs, steps)), np.zeros((runs, steps))
    for run in range(runs):
        controls, readings = _simulate(np.random.default_rng(1000 + run), yaw_bias=0.0)
        out, _ = _filter(controls, readings, mode)
        for k, (pose, cov, truth) in enumerate(out):
            e = pose - truth
            e[2] = wrap_angle(e[2])
            nees[run, k] = e @ np.linalg.solve(cov, e)
            heading[run, k] = e[2] ** 2 / cov[2, 2]
    return nees, heading


def test_monte_carlo_nees_inside_two_sided_bounds() -> None:
    runs = 40
    lo, hi = np.asarray(chi2.ppf([0.025, 0.975], 3 * runs)) / runs
    nees, heading = _monte_carlo(Linearization.FIRST_ESTIMATES, runs)
    anees = nees.mean(axis=0)
    inside = np.mean((anees >= lo) & (anees <= hi))
    assert inside >= 0.90, f"only {inside:.0%} of steps inside [{lo:.2f}, {hi:.2f}]"
    back = slice(STEPS_SEE + STEPS_BLIND, None)
    assert lo <= anees[back].mean() <= hi, anees[back].mean()
    lo1, hi1 = np.asarray(chi2.ppf([0.025, 0.975], runs)) / runs
    assert lo1 <= heading[:, back].mean() <= hi1, heading[:, back].mean()
