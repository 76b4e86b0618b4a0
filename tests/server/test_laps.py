"""server/laps.py: the one definition of a lap (the net turn of the heading, unwrapped as numpy
does) and the mean 95 % semi-major axis the chart shows (the API's ellipses)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from server.laps import LapCounter, mean_semi_major
from slam.ellipse import covariance_ellipse
from slam.geometry import wrap_angle


def test_laps_end_where_the_unwrapped_turn_first_reaches_each_full_turn() -> None:
    rng = np.random.default_rng(4)
    # a wobbly circle, clockwise: steps of -0.05..-0.35 rad and some back, wrapped
    steps = -rng.uniform(0.05, 0.35, 200) + np.where(rng.random(200) < 0.1, 0.5, 0.0)
    truth = np.concatenate([[1.0], 1.0 + np.cumsum(steps)])
    wrapped = np.array([wrap_angle(float(h)) for h in truth])
    counter = LapCounter()
    ends = {}
    for k, h in enumerate(wrapped):
        lap = counter.add(float(h))
        if lap is not None:
            ends[lap] = k
    turn = np.abs(np.unwrap(wrapped) - wrapped[0])
    full = int(turn[-1] // (2 * math.pi))
    assert full >= 5 and counter.completed == full
    assert counter.laps == pytest.approx(turn[-1] / (2 * math.pi))
    for lap in range(1, full + 1):
        assert ends[lap] == int(np.argmax(turn >= 2 * math.pi * lap)), lap


def test_the_mean_semi_major_axis_is_the_mean_of_the_95_percent_ellipses() -> None:
    covs = np.array([[[4e-4, 1e-4], [1e-4, 1e-4]], [[1e-4, 0.0], [0.0, 9e-4]]])
    want = np.mean([covariance_ellipse((0, 0), c, 0.95).semi_major for c in covs])
    assert mean_semi_major(covs) == pytest.approx(want)
    assert mean_semi_major(covs[1:]) == pytest.approx(math.sqrt(5.991464547 * 9e-4))
    assert mean_semi_major(np.zeros((0, 2, 2))) is None
