import math

import numpy as np
import pytest

from slam.geometry import compose, inverse, to_local, to_world, wrap_angle, yaw_to_wxyz


@pytest.mark.parametrize(
    ("a", "expected"),
    [
        (math.pi, math.pi),
        (-math.pi, math.pi),
        (3 * math.pi, math.pi),
        (0.0, 0.0),
        (-math.pi + 1e-9, -math.pi + 1e-9),
        (2 * math.pi + 0.1, 0.1),
        (-2 * math.pi - 0.1, -0.1),
    ],
)
def test_wrap_angle_half_open_interval(a: float, expected: float) -> None:
    assert wrap_angle(a) == pytest.approx(expected, abs=1e-12)


def test_wrap_angle_array_stays_in_range() -> None:
    a = np.linspace(-20, 20, 4001)
    w = wrap_angle(a)
    assert np.all(w > -math.pi) and np.all(w <= math.pi)
    assert np.allclose(np.sin(w), np.sin(a)) and np.allclose(np.cos(w), np.cos(a))


def test_compose_inverse_is_identity_and_transforms_agree() -> None:
    rng = np.random.default_rng(1)
    for _ in range(50):
        a = np.array([*rng.normal(size=2), rng.uniform(-math.pi, math.pi)])
        assert np.allclose(compose(a, inverse(a)), 0.0, atol=1e-12)
        p = rng.normal(size=(5, 2))
        assert np.allclose(to_local(a, to_world(a, p)), p)
        b = np.array([*rng.normal(size=2), 0.3])
        assert np.allclose(compose(a, b)[:2], to_world(a, b[:2]))


def test_yaw_quaternion_is_unit_and_half_angle() -> None:
    q = yaw_to_wxyz(math.pi / 2)
    assert np.linalg.norm(q) == pytest.approx(1.0)
    assert q[0] == pytest.approx(math.cos(math.pi / 4)) and q[3] == pytest.approx(
        math.sin(math.pi / 4)
    )
