"""Odometry calibration states: the calibrated motion Jacobians against central differences,
the sparse filter against the dense textbook one with the same states, the public layout, and
convergence to a known true calibration on a simulated drive."""

from __future__ import annotations

import math

import numpy as np
import pytest

from slam.calibration import (
    BICYCLE,
    SCALES,
    CalibrationError,
    OdometryCalibration,
    OdometryParameter,
    prior,
    prior_for,
)
from slam.dense import DenseEkfSlam
from slam.ekf import EkfSlam, Linearization
from slam.motion import (
    BicycleModel,
    CalibratedModel,
    IncrementModel,
    OdometryModel,
    UnicycleModel,
)
from slam.observe import observe

R = np.diag([0.03**2, math.radians(1.0) ** 2])
OFFSET = (0.1, 0.0)

CASES = [
    (BicycleModel(0.14), (0.3, 0.25), (1.03, 0.97, 0.01)),
    (BicycleModel(0.14), (0.3, 1e-9), (0.95, 1.02, -1e-9)),
    (BicycleModel(0.14), (-0.2, -0.4), (1.0, 1.0, 0.02)),
    (UnicycleModel(), (0.4, 0.7), (1.04, 0.9)),
    (UnicycleModel(), (0.4, 0.0), (0.98, 1.1)),
    (OdometryModel(), (0.2, 0.1), (1.05, 0.95)),
    (IncrementModel(), (0.2, 0.03, 0.4), (1.05, 0.92)),
    (IncrementModel(), (0.2, 0.0, 0.0), (0.97, 1.03)),
    (IncrementModel((0.02, -0.05)), (0.2, 0.03, 0.4), (1.05, 0.92)),
]


@pytest.mark.parametrize("theta", [0.3, math.pi - 1e-7, -2.0])
@pytest.mark.parametrize(("model", "u", "c"), CASES)
def test_calibrated_jacobians_match_central_differences(num_jac, model, u, c, theta) -> None:
    pose = np.array([0.5, -1.0, theta])
    dt = 0.5
    _, F_x, F_u, F_c = model.step_calibrated(pose, u, dt, c)
    step = model.step_calibrated
    Jx = num_jac(lambda p: step(p, u, dt, c)[0], pose, angle_outputs=(2,))
    Ju = num_jac(lambda v: step(pose, v, dt, c)[0], np.array(u), angle_outputs=(2,))
    Jc = num_jac(lambda v: step(pose, u, dt, v)[0], np.array(c), angle_outputs=(2,))
    np.testing.assert_allclose(F_x, Jx, atol=1e-8)
    np.testing.assert_allclose(F_u, Ju, atol=1e-7)
    np.testing.assert_allclose(F_c, Jc, atol=1e-7)


@pytest.mark.parametrize(("model", "u", "c"), CASES)
def test_neutral_calibration_is_the_plain_step(model, u, c) -> None:
    assert isinstance(model, CalibratedModel)
    neutral = prior(model.calibration).mean
    pose = np.array([0.2, 0.1, 0.4])
    new, F_x, F_u, _ = model.step_calibrated(pose, u, 0.5, neutral)
    plain = model.step(pose, u, 0.5)
    np.testing.assert_allclose(new, plain[0], atol=1e-15)
    np.testing.assert_allclose(F_x, plain[1], atol=1e-15)
    np.testing.assert_allclose(F_u, plain[2], atol=1e-15)


def test_the_scales_do_what_their_names_say() -> None:
    pose = np.zeros(3)
    car = BicycleModel(0.14)
    plain = car.step(pose, (0.2, 0.3), 1.0)[0]
    faster = car.step_calibrated(pose, (0.2, 0.3), 1.0, (1.1, 1.0, 0.0))[0]
    assert faster[2] == pytest.approx(1.1 * plain[2])  # same curvature, 10 % further
    turns_more = car.step_calibrated(pose, (0.2, 0.3), 1.0, (1.0, 1.2, 0.0))[0]
    assert turns_more[2] == pytest.approx(1.2 * plain[2])
    offset = car.step_calibrated(pose, (0.2, 0.0), 1.0, (1.0, 1.0, 0.01))[0]
    assert offset[2] == pytest.approx(0.2 * math.tan(0.01) / 0.14)
    with pytest.raises(ValueError, match="plus offset"):
        car.step_calibrated(pose, (0.2, 1.5), 1.0, (1.0, 1.0, 0.1))
    with pytest.raises(ValueError, match="calibration must have 3"):
        car.step_calibrated(pose, (0.2, 0.1), 1.0, (1.0, 1.0))


def _pair(calib: OdometryCalibration, seed: int = 0, n_lm: int = 12):
    rng = np.random.default_rng(seed)
    pose = np.array([0.1, -0.2, 0.3])
    P0 = np.diag([0.01, 0.02, 0.005])
    sparse = EkfSlam(
        pose,
        P0,
        gate_chi2=None,
        initial_capacity=4,
        linearization=Linearization.STANDARD,
        calibration=calib,
    )
    dense = DenseEkfSlam(pose, P0, calibration=calib)
    lms = rng.uniform(-3, 3, (n_lm, 2))
    for i, lm in enumerate(lms):
        z = observe(pose, lm, OFFSET)[0] + rng.multivariate_normal(np.zeros(2), R)
        sparse.add_landmark(100 + i, z, R, OFFSET)
        dense.add_landmark(100 + i, z, R, OFFSET)
    return sparse, dense, lms, rng


def _assert_same(sparse: EkfSlam, dense: DenseEkfSlam, tol: float = 1e-9) -> None:
    np.testing.assert_allclose(sparse.full_mean, dense.x, rtol=0, atol=tol)
    np.testing.assert_allclose(sparse.full_cov, dense.P, rtol=0, atol=tol)


@pytest.mark.parametrize(
    ("model", "u"), [(BicycleModel(0.14), (0.3, 0.25)), (UnicycleModel(), (0.3, 0.4))]
)
def test_calibrating_filter_matches_dense_textbook_filter(model, u) -> None:
    U = np.diag([0.02**2, 0.03**2])
    sparse, dense, lms, rng = _pair(prior(model.calibration))
    true = sparse.pose
    truth_c = np.array([1.05, 0.95, 0.02][: len(model.calibration)])
    _assert_same(sparse, dense)
    for step in range(10):
        sparse.predict(model, u, U, 0.5)
        dense.predict(model, u, U, 0.5)
        true = model.step_calibrated(true, u, 0.5, truth_c)[0]
        _assert_same(sparse, dense)
        ids = rng.choice(len(lms), 4, replace=False)
        zs = [observe(true, lms[i], OFFSET)[0] + rng.normal(0, 0.01, 2) for i in ids]
        if step % 2:  # sequential (pending low-rank terms) and stacked corrections
            for i, z in zip(ids, zs, strict=True):
                sparse.correct(100 + int(i), z, R, OFFSET)
                dense.correct(100 + int(i), z, R, OFFSET)
        else:
            sparse.correct_many([100 + int(i) for i in ids], zs, [R] * 4, OFFSET)
            dense.correct_many([100 + int(i) for i in ids], zs, [R] * 4, OFFSET)
        _assert_same(sparse, dense)
    sparse.add_landmark(999, (1.0, 0.2), R, OFFSET)
    dense.add_landmark(999, (1.0, 0.2), R, OFFSET)
    _assert_same(sparse, dense)
    assert sparse.is_psd()


def test_public_layout_is_pose_then_landmarks_without_the_calibration() -> None:
    sparse, _, lms, _ = _pair(prior(BICYCLE))
    k = len(BICYCLE)
    full_m, full_P = sparse.full_mean, sparse.full_cov
    keep = np.r_[0:3, 3 + k : full_m.size]
    np.testing.assert_array_equal(sparse.mean, full_m[keep])
    np.testing.assert_array_equal(sparse.cov, full_P[np.ix_(keep, keep)])
    assert sparse.dim == 3 + 2 * len(lms)
    assert [sparse.landmark_slot(100 + i) for i in range(len(lms))] == [
        3 + 2 * i for i in range(len(lms))
    ]
    xy, cov = sparse.landmark(105)
    np.testing.assert_array_equal(xy, sparse.mean[13:15])
    np.testing.assert_array_equal(cov, sparse.cov[13:15, 13:15])
    cal = sparse.calibration
    assert cal is not None and cal.parameters == BICYCLE
    np.testing.assert_array_equal(cal.mean, full_m[3:6])
    snap = sparse.snapshot()
    assert snap.odometry is not None
    np.testing.assert_array_equal(snap.odometry.cov, full_P[3:6, 3:6])
    np.testing.assert_array_equal(snap.landmark_means, sparse.landmark_means())
    copy = sparse.copy()
    np.testing.assert_array_equal(copy.full_cov, full_P)
    assert copy.calibration_parameters == BICYCLE
    again = EkfSlam.from_landmarks(
        sparse.pose,
        sparse.pose_cov,
        sparse.landmark_ids,
        sparse.landmark_means(),
        sparse.landmark_covs(),
        covariance=sparse.cov,
        calibration=cal,
    )
    np.testing.assert_array_equal(again.cov[3:, 3:], sparse.cov[3:, 3:])
    np.testing.assert_array_equal(again.calibration.mean, cal.mean)  # type: ignore[union-attr]


def test_a_model_without_the_filters_calibration_is_refused_unchanged() -> None:
    ekf = EkfSlam(np.zeros(3), np.eye(3) * 1e-4, calibration=prior(BICYCLE))
    before = ekf.full_mean, ekf.full_cov
    with pytest.raises(ValueError, match="calibrates"):
        ekf.predict(UnicycleModel(), (0.1, 0.1), np.eye(2) * 1e-4, 0.5)
    np.testing.assert_array_equal(ekf.full_mean, before[0])
    np.testing.assert_array_equal(ekf.full_cov, before[1])
    assert ekf.stats.refused == 1
    plain = EkfSlam(np.zeros(3), np.eye(3) * 1e-4)
    assert plain.calibration is None and plain.snapshot().odometry is None


@pytest.mark.parametrize(
    ("model", "truth"),
    [(BicycleModel(0.14), (1.03, 1.0, 0.01)), (UnicycleModel(), (1.04, 0.93))],
)
def test_calibration_converges_to_the_truth_with_shrinking_sigma(model, truth) -> None:
    """A drive with changing steering through a field of landmarks, odometry that is wrong by
    ``truth``: the estimate ends within 3 sigma of it, sigma far below the prior's."""
    rng = np.random.default_rng(3)
    lms = rng.uniform(-2.0, 2.0, (10, 2))
    pose = np.array([0.0, -1.0, 0.0])
    ekf = EkfSlam(pose, np.eye(3) * 1e-6, calibration=prior(model.calibration))
    sigma_v, sigma_turn = 0.01, 0.02
    U = np.diag([sigma_v**2, sigma_turn**2])
    true = pose.copy()
    sigmas = []
    for step in range(600):
        turn = (
            0.35 * math.sin(step / 40.0) if model.name == "bicycle" else 0.6 * math.sin(step / 40)
        )
        u = np.array([0.15, turn])
        noisy = u + rng.normal(0.0, [sigma_v, sigma_turn]) * math.sqrt(1 / 0.5)
        true = model.step_calibrated(true, noisy, 0.5, truth)[0]
        ekf.predict(model, u, U / 0.5, 0.5)
        for i, lm in enumerate(lms):
            z, _, _ = observe(true, lm, OFFSET)
            if z[0] < 1.5 and abs(z[1]) < 0.6:
                ekf.update(i, z + rng.multivariate_normal(np.zeros(2), R), R, OFFSET)
        cal = ekf.calibration
        assert cal is not None
        sigmas.append(cal.std)
    assert cal is not None  # the loop's last estimate
    err = cal.mean - np.asarray(truth)
    assert np.all(np.abs(err) <= 3.0 * cal.std), (err, cal.std)
    start = prior(model.calibration).std
    assert np.all(sigmas[-1] < 0.5 * start), sigmas[-1]
    assert np.all(sigmas[-1] <= sigmas[100])


def test_calibration_values_are_checked_and_round_trip() -> None:
    p = prior(SCALES)
    assert p.value(OdometryParameter.SPEED_SCALE) == (1.0, 0.05)
    assert p.as_dict()["yaw_rate_scale"] == {"value": 1.0, "sigma": 0.05}
    again = OdometryCalibration.from_document(p.document())
    np.testing.assert_array_equal(again.cov, p.cov)
    assert again.parameters == SCALES
    with pytest.raises(CalibrationError, match="positive definite"):
        OdometryCalibration(SCALES, np.array([1.0, 1.0]), np.zeros((2, 2)))
    with pytest.raises(CalibrationError, match="needs a mean of 2"):
        OdometryCalibration(SCALES, np.array([1.0]), np.eye(2))
    with pytest.raises(CalibrationError, match="repeat"):
        OdometryCalibration(SCALES * 2, np.ones(4), np.eye(4))
    with pytest.raises(CalibrationError, match="parameters"):
        OdometryCalibration.from_document(
            {"parameters": ["wheel_radius"], "mean": [1], "cov": [[1]]}
        )
    with pytest.raises(KeyError):
        p.value(OdometryParameter.STEERING_OFFSET)
    saved = OdometryCalibration(BICYCLE, np.array([1.03, 1.0, 0.01]), np.eye(3) * 1e-4)
    assert prior_for(BICYCLE, saved) is saved
    assert prior_for(SCALES, saved).parameters == SCALES  # another model's: the default prior
