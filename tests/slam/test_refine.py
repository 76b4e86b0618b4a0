"""The batch smoother (slam.refine): Jacobian, marginals, agreement with the filter, robustness."""

from __future__ import annotations

import math

import numpy as np
import pytest

from slam.ekf import EkfSlam, Linearization
from slam.geometry import compose, wrap_angle
from slam.motion import BicycleModel, IncrementModel
from slam.observe import observe_many
from slam.refine import (
    INCREMENT_FLOOR,
    SmootherProblem,
    _jacobian,
    _layout,
    _residuals,
    increments_from_controls,
    joint_covariance,
    marginals,
    refine,
)

U = np.diag([0.02**2, 0.01**2, 0.02**2])
R = np.diag([0.05**2, 0.01**2])
P0 = np.diag([1e-4, 1e-4, 1e-4])
LANDMARKS = np.array([[2.5, 1.5], [0.0, 3.0], [-3.0, 1.5], [-2.0, -2.5], [2.0, -2.0]])
OFFSET = (0.1, 0.02)


def _run(seed: int, steps: int = 60, scale: float = 1.0, every: int = 1):
    """A circle among landmarks (all read at every ``every``-th step): controls, readings,
    true poses, and the filter over it."""
    rng = np.random.default_rng(seed)
    u = np.array([0.15, 0.0, 0.1])
    pose = np.array([1.0, 0.0, math.pi / 2])
    ekf = EkfSlam(pose, P0 * scale, gate_chi2=None, linearization=Linearization.STANDARD)
    truth, est, nodes, lms, zs = [pose.copy()], [pose.copy()], [], [], []
    for k in range(steps):
        if k:
            pose = compose(pose, u + rng.normal(0.0, np.sqrt(np.diag(U) * scale)))
            ekf.predict(IncrementModel(), u, U * scale, 1.0)
            truth.append(pose.copy())
        if k % every:
            if k:
                est.append(ekf.pose)
            continue
        z, _, _ = observe_many(pose, LANDMARKS, OFFSET)
        z = z + rng.normal(0.0, np.sqrt(np.diag(R) * scale), z.shape)
        for i in range(len(LANDMARKS)):
            ekf.update(i, z[i], R * scale, OFFSET)
        nodes += [k] * len(LANDMARKS)
        lms += list(range(len(LANDMARKS)))
        zs.append(z)
        if k:
            est.append(ekf.pose)
    order = np.argsort(ekf.landmark_ids)
    problem = SmootherProblem(
        poses=np.array(est),
        increments=np.repeat(u[None], steps - 1, axis=0),
        increment_covs=np.repeat(U[None] * scale, steps - 1, axis=0),
        prior_cov=P0 * scale,
        prior_pose=truth[0],
        obs_node=np.array(nodes),
        obs_landmark=np.array(lms),
        obs_z=np.concatenate(zs),
        obs_cov=np.repeat(R[None] * scale, len(nodes), axis=0),
        landmarks=ekf.landmark_means()[order],
        sensor_offset=OFFSET,
    )
    return problem, np.array(truth), ekf


def test_jacobian_matches_finite_differences() -> None:
    problem, _, _ = _run(0, steps=8)
    ly = _layout(problem)
    rng = np.random.default_rng(1)
    x = np.concatenate([problem.poses.reshape(-1), problem.landmarks.reshape(-1)])
    x = x + rng.normal(0.0, 0.05, x.shape)
    J = _jacobian(x, ly).toarray()
    num = np.empty_like(J)
    for c in range(x.size):
        d = np.zeros_like(x)
        d[c] = 1e-6
        num[:, c] = (_residuals(x + d, ly) - _residuals(x - d, ly)) / 2e-6
    np.testing.assert_allclose(J, num, atol=1e-6)


def test_structured_marginals_equal_the_dense_inverse() -> None:
    problem, _, _ = _run(2, steps=12)
    ly = _layout(problem)
    x = np.concatenate([problem.poses.reshape(-1), problem.landmarks.reshape(-1)])
    J = _jacobian(x, ly)
    info = (J.T @ J).tocsc()
    pose, lm = marginals(info, ly.m)
    full = np.linalg.inv(info.toarray())
    for i in range(ly.m):
        np.testing.assert_allclose(pose[i], full[3 * i : 3 * i + 3, 3 * i : 3 * i + 3], atol=1e-12)
    n3 = 3 * ly.m
    for j in range(ly.n_lm):
        s = n3 + 2 * j
        np.testing.assert_allclose(lm[j], full[s : s + 2, s : s + 2], atol=1e-12)


def test_joint_covariance_of_the_last_pose_and_the_map_is_the_dense_inverse_block() -> None:
    problem, _, _ = _run(3, steps=12)
    result = refine(problem)
    assert result.information is not None
    m, n = problem.n_nodes, problem.n_landmarks
    idx = np.concatenate([3 * (m - 1) + np.arange(3), 3 * m + np.arange(2 * n)])
    full = np.linalg.inv(result.information.toarray())
    joint = joint_covariance(result.information, idx)
    np.testing.assert_allclose(joint, full[np.ix_(idx, idx)], atol=1e-12)
    np.testing.assert_allclose(joint[:3, :3], result.pose_covs[-1], atol=1e-12)
    np.testing.assert_allclose(joint[3:5, 3:5], result.landmark_covs[0], atol=1e-12)


def test_last_pose_marginal_equals_the_filter_when_nearly_linear() -> None:
    """With tiny noise both are the same Gaussian: the filter's last posterior is the
    smoother's marginal of the last node (both condition on all the data)."""
    problem, _, ekf = _run(3, steps=30, scale=1e-6)
    result = refine(problem, robust_scale=math.inf)
    assert result.success
    np.testing.assert_allclose(result.pose_covs[-1], ekf.pose_cov, rtol=1e-3)
    np.testing.assert_allclose(result.poses[-1], ekf.pose, atol=1e-6)


def test_smoother_beats_the_filter_and_its_covariance_is_honest() -> None:
    """Over seeded runs the refined poses are closer to the truth than the filter's and
    their NEES is chi-square(3)-like (Monte-Carlo mean inside the two-sided 95 % bounds)."""
    from scipy.stats import chi2

    runs, nees, err_f, err_s = 12, [], [], []
    for seed in range(runs):
        problem, truth, _ = _run(100 + seed, every=6)
        result = refine(problem)
        e = result.poses - truth
        e[:, 2] = wrap_angle(e[:, 2])
        nees.append(np.einsum("ki,kij,kj->k", e, np.linalg.inv(result.pose_covs), e).mean())
        err_s.append(np.sqrt(np.mean(np.sum(e[:, :2] ** 2, axis=1))))
        f = problem.poses - truth
        err_f.append(np.sqrt(np.mean(np.sum(f[:, :2] ** 2, axis=1))))
    assert np.mean(err_s) < 0.85 * np.mean(err_f), (np.mean(err_s), np.mean(err_f))
    lo, hi = np.asarray(chi2.ppf([0.025, 0.975], 3 * runs)) / runs
    assert lo <= np.mean(nees) <= hi, np.mean(nees)


def test_robust_loss_resists_a_planted_outlier() -> None:
    problem, truth, _ = _run(4, steps=30)
    z = problem.obs_z.copy()
    z[40, 0] += 1.5  # one range 1.5 m off (30 sigma)
    bad = SmootherProblem(**{**problem.__dict__, "obs_z": z})
    good = refine(problem)
    robust = refine(bad)
    plain = refine(bad, robust_scale=math.inf)
    shift_robust = np.abs(robust.landmarks - good.landmarks).max()
    shift_plain = np.abs(plain.landmarks - good.landmarks).max()
    assert shift_robust < 0.3 * shift_plain


def test_malformed_problems_are_refused_with_a_reason() -> None:
    problem, _, _ = _run(5, steps=5)
    with pytest.raises(ValueError, match="increments"):
        refine(SmootherProblem(**{**problem.__dict__, "increments": problem.increments[:-1]}))
    covs = problem.obs_cov.copy()
    covs[0] = -covs[0]
    with pytest.raises(ValueError, match="positive definite"):
        refine(SmootherProblem(**{**problem.__dict__, "obs_cov": covs}))
    nodes = problem.obs_node.copy()
    nodes[0] = 99
    with pytest.raises(ValueError, match="out of range"):
        refine(SmootherProblem(**{**problem.__dict__, "obs_node": nodes}))


def test_increments_from_controls_chain_to_the_predicted_poses() -> None:
    model = BicycleModel(0.14)
    rng = np.random.default_rng(6)
    controls = np.column_stack([rng.uniform(0.1, 0.4, 10), rng.uniform(-0.4, 0.4, 10)])
    covs = np.repeat(np.diag([0.02**2, 0.03**2])[None], 10, axis=0)
    dts = rng.uniform(0.2, 0.6, 10)
    inc, cov = increments_from_controls(model, controls, covs, dts)
    pose = np.array([0.3, -0.1, 2.0])
    chained = pose.copy()
    for i in range(10):
        pose, _, F_u = model.step(pose, controls[i], dts[i])
        chained = compose(chained, inc[i])
        # the covariance in the robot frame: the world-frame one turned back by the heading
        np.testing.assert_allclose(
            np.linalg.eigvalsh(cov[i] - INCREMENT_FLOOR),
            np.linalg.eigvalsh(F_u @ covs[i] @ F_u.T),
            atol=1e-12,
        )
    np.testing.assert_allclose(chained, pose, atol=1e-12)
