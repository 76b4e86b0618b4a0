import math

import numpy as np
import pytest

from slam.geometry import wrap_angle
from slam.observe import DegenerateObservationError, inverse_observe, observe

OFFSETS = [(0.0, 0.0), (0.12, 0.0), (0.1, -0.03)]
POSES = [
    np.array([0.3, -0.2, 0.4]),
    np.array([1.0, 2.0, math.pi]),
    np.array([1.0, 2.0, -math.pi + 1e-9]),
    np.array([-1.0, 0.5, 2.5]),
]


@pytest.mark.parametrize("offset", OFFSETS)
@pytest.mark.parametrize("pose", POSES)
@pytest.mark.parametrize("lm", [(2.0, 1.0), (-1.5, 2.5), (0.0, -3.0)])
def test_observe_jacobians_match_central_differences(num_jac, offset, pose, lm) -> None:
    lm = np.array(lm)
    _, H_pose, H_lm = observe(pose, lm, offset)
    Jp = num_jac(lambda p: observe(p, lm, offset)[0], pose, angle_outputs=(1,))
    Jl = num_jac(lambda m: observe(pose, m, offset)[0], lm, angle_outputs=(1,))
    np.testing.assert_allclose(H_pose, Jp, atol=1e-7)
    np.testing.assert_allclose(H_lm, Jl, atol=1e-7)


@pytest.mark.parametrize("offset", OFFSETS)
@pytest.mark.parametrize("pose", POSES)
@pytest.mark.parametrize("z", [(1.5, 0.3), (0.4, -2.0), (3.0, math.pi - 1e-6)])
def test_inverse_jacobians_match_central_differences(num_jac, offset, pose, z) -> None:
    z = np.array(z)
    _, G_pose, G_z = inverse_observe(pose, z, offset)
    Jp = num_jac(lambda p: inverse_observe(p, z, offset)[0], pose)
    Jz = num_jac(lambda zz: inverse_observe(pose, zz, offset)[0], z)
    np.testing.assert_allclose(G_pose, Jp, atol=1e-7)
    np.testing.assert_allclose(G_z, Jz, atol=1e-7)


@pytest.mark.parametrize("offset", OFFSETS)
@pytest.mark.parametrize("pose", POSES)
def test_inverse_then_forward_is_identity(offset, pose) -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        z = np.array([rng.uniform(0.2, 5.0), rng.uniform(-math.pi, math.pi)])
        lm, G_pose, G_z = inverse_observe(pose, z, offset)
        z2, H_pose, H_lm = observe(pose, lm, offset)
        assert z2[0] == pytest.approx(z[0], abs=1e-12)
        assert wrap_angle(z2[1] - z[1]) == pytest.approx(0.0, abs=1e-12)
        # Jacobians are consistent: H_lm G_z = I and H_pose + H_lm G_pose = 0
        np.testing.assert_allclose(H_lm @ G_z, np.eye(2), atol=1e-10)
        np.testing.assert_allclose(H_pose + H_lm @ G_pose, 0.0, atol=1e-10)


def test_bearing_is_wrapped_across_pi() -> None:
    # robot looks along +x from the origin with heading just under pi; landmark behind-left
    z, _, _ = observe([0.0, 0.0, math.pi - 0.01], [-1.0, -0.05])
    assert -math.pi < z[1] <= math.pi
    assert z[1] == pytest.approx(wrap_angle(math.atan2(-0.05, -1.0) - (math.pi - 0.01)))


def test_offset_geometry() -> None:
    # sensor 0.1 m ahead of a robot facing +y: a landmark 1 m further ahead is at range 1
    z, _, _ = observe([0.0, 0.0, math.pi / 2], [0.0, 1.1], (0.1, 0.0))
    np.testing.assert_allclose(z, [1.0, 0.0], atol=1e-12)
    # sensor 0.2 m to the left: a landmark at the robot origin's right side
    z, _, _ = observe([0.0, 0.0, 0.0], [0.0, -0.3], (0.0, 0.2))
    np.testing.assert_allclose(z, [0.5, -math.pi / 2], atol=1e-12)


def test_landmark_at_sensor_is_refused() -> None:
    with pytest.raises(DegenerateObservationError):
        observe([0.0, 0.0, 0.0], [0.1, 0.0], (0.1, 0.0))
