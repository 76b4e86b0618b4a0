"""Shared helpers for the slam tests: central finite differences with angle-aware outputs."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from slam.geometry import wrap_angle


def central_jacobian(
    f: Callable[[np.ndarray], np.ndarray],
    x0: np.ndarray,
    eps: float = 1e-6,
    angle_outputs: tuple[int, ...] = (),
) -> np.ndarray:
    """Jacobian of ``f`` at ``x0`` by central differences; listed outputs are angles (wrapped)."""
    x0 = np.asarray(x0, dtype=float)
    y0 = np.asarray(f(x0), dtype=float)
    J = np.empty((y0.size, x0.size))
    for j in range(x0.size):
        dx = np.zeros_like(x0)
        dx[j] = eps
        d = np.asarray(f(x0 + dx), dtype=float) - np.asarray(f(x0 - dx), dtype=float)
        for i in angle_outputs:
            d[i] = wrap_angle(d[i])
        J[:, j] = d / (2 * eps)
    return J


@pytest.fixture
def num_jac() -> Callable[..., np.ndarray]:
    """The central finite-difference Jacobian helper."""
    return central_jacobian
