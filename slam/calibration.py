"""Odometry calibration states of the filter: their names, priors and estimate.

The filter can carry, beside the pose, a few constant parameters of the odometry and estimate
them from the landmark readings (:class:`slam.ekf.EkfSlam` with ``calibration=``):

- ``speed_scale`` k_s: the distance really driven is k_s times the odometry's;
- ``yaw_rate_scale`` k_w: the turn really made is k_w times the model's (for the bicycle: the
  turn ``s tan(gamma) / L`` of the steering it was given, a wrong wheelbase or steering gain);
- ``steering_offset`` delta [rad] (bicycle only): the wheels stand at ``gamma + delta``.

Which parameters a motion model has is its ``calibration`` attribute (`slam.motion`). Each prior
is a Gaussian whose mean is the value that needs no calibration and whose std says how wrong a
carefully set up robot still is (see the constants). The parameters are constant in time (no
random walk): on one run the wheels, the tyres and the servo trim do not change; a slowly
changing one (battery sag) would be a small process noise, left out until a recording shows it.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from common.errors import PicarSlamError

FloatArray = NDArray[np.float64]


class OdometryParameter(enum.Enum):
    """A calibration state (the value is its name in files and JSON)."""

    SPEED_SCALE = "speed_scale"
    YAW_RATE_SCALE = "yaw_rate_scale"
    STEERING_OFFSET = "steering_offset"


#: Parameters of a model that reports speed and yaw (unicycle, increments, Sola's odometry).
SCALES = (OdometryParameter.SPEED_SCALE, OdometryParameter.YAW_RATE_SCALE)
#: Parameters of the car's bicycle model.
BICYCLE = (*SCALES, OdometryParameter.STEERING_OFFSET)

#: Prior std of the speed scale: a speed per motor unit measured over a few metres with a tape
#: (``picar-slam calibrate-car``) or a wheel radius from a datasheet is off by a few percent
#: (tyre compression, wear, floor); 0.05 puts a 10 % error at 2 sigma.
SPEED_SCALE_STD = 0.05
#: Prior std of the yaw-rate scale: a wheelbase or wheel track measured with a ruler is off by
#: a few millimetres in 0.1..0.3 m, and the effective track of skid-steered or rubber wheels
#: differs from the measured one by several percent (Borenstein & Feng 1996, UMBmark): 0.05.
YAW_RATE_SCALE_STD = 0.05
#: Prior std of the steering offset [rad]: a servo centred by eye stands within a degree or two
#: of straight (one degree = 0.017 rad), and one servo step of the PiCar is about 0.5 deg.
STEERING_OFFSET_STD = 0.03

_PRIOR: dict[OdometryParameter, tuple[float, float]] = {
    OdometryParameter.SPEED_SCALE: (1.0, SPEED_SCALE_STD),
    OdometryParameter.YAW_RATE_SCALE: (1.0, YAW_RATE_SCALE_STD),
    OdometryParameter.STEERING_OFFSET: (0.0, STEERING_OFFSET_STD),
}


class CalibrationError(PicarSlamError, ValueError):
    """A calibration value or document is malformed (the message says what is wrong)."""


@dataclass(frozen=True)
class OdometryCalibration:
    """A Gaussian over calibration parameters: ``parameters`` (k,), ``mean`` (k,), ``cov`` (k, k).

    Used as the prior of a filter and as its estimate (``EkfSlam.calibration``); read-only.
    """

    parameters: tuple[OdometryParameter, ...]
    mean: FloatArray
    cov: FloatArray

    def __post_init__(self) -> None:
        params = tuple(OdometryParameter(p) for p in self.parameters)
        k = len(params)
        if len(set(params)) != k:
            raise CalibrationError(f"calibration parameters repeat: {[p.value for p in params]}")
        mean = np.array(self.mean, dtype=float).reshape(-1)
        cov = np.array(self.cov, dtype=float)
        if mean.shape != (k,) or cov.shape != (k, k):
            raise CalibrationError(
                f"a calibration of {k} parameters needs a mean of {k} and a {k}x{k} covariance,"
                f" got shapes {mean.shape} and {cov.shape}"
            )
        if not (np.isfinite(mean).all() and np.isfinite(cov).all()):
            raise CalibrationError("calibration mean and covariance must be finite")
        if not np.allclose(cov, cov.T, rtol=1e-9, atol=1e-15):
            raise CalibrationError("calibration covariance must be symmetric")
        cov = 0.5 * (cov + cov.T)
        if k and np.linalg.eigvalsh(cov)[0] <= 0.0:
            raise CalibrationError("calibration covariance must be positive definite")
        mean.setflags(write=False)
        cov.setflags(write=False)
        object.__setattr__(self, "parameters", params)
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "cov", cov)

    @property
    def std(self) -> FloatArray:
        """Standard deviation of each parameter (k,)."""
        return np.sqrt(np.diag(self.cov))

    def value(self, parameter: OdometryParameter) -> tuple[float, float]:
        """``(value, sigma)`` of one parameter; KeyError if this calibration lacks it."""
        try:
            i = self.parameters.index(OdometryParameter(parameter))
        except ValueError:
            raise KeyError(f"no calibration parameter {parameter}") from None
        return float(self.mean[i]), float(np.sqrt(self.cov[i, i]))

    def as_dict(self) -> dict[str, dict[str, float]]:
        """``{name: {"value": v, "sigma": s}}``: the JSON of the estimate (API, eval)."""
        return {
            p.value: {"value": float(m), "sigma": float(s)}
            for p, m, s in zip(self.parameters, self.mean, self.std, strict=True)
        }

    def document(self) -> dict[str, list[str] | list[float] | list[list[float]]]:
        """The full estimate as JSON (map files): names, mean and covariance."""
        return {
            "parameters": [p.value for p in self.parameters],
            "mean": self.mean.tolist(),
            "cov": self.cov.tolist(),
        }

    @classmethod
    def from_document(cls, doc: Mapping[str, object]) -> OdometryCalibration:
        """Inverse of :meth:`document`; CalibrationError says what is wrong."""
        try:
            names = doc["parameters"]
            if not isinstance(names, list):
                raise TypeError("'parameters' must be a list of names")
            params = tuple(OdometryParameter(str(n)) for n in names)
            return cls(params, np.asarray(doc["mean"], dtype=float), np.asarray(doc["cov"]))
        except CalibrationError:
            raise
        except (KeyError, TypeError, ValueError) as exc:
            known = ", ".join(p.value for p in OdometryParameter)
            raise CalibrationError(
                f"odometry calibration must be {{'parameters': [names: {known}], 'mean': [...],"
                f" 'cov': [[...]]}}: {exc}"
            ) from None


def prior(parameters: Sequence[OdometryParameter]) -> OdometryCalibration:
    """The default prior of ``parameters`` (independent, means and stds of the constants)."""
    params = tuple(OdometryParameter(p) for p in parameters)
    mean = np.array([_PRIOR[p][0] for p in params])
    std = np.array([_PRIOR[p][1] for p in params])
    return OdometryCalibration(params, mean, np.diag(std**2))


def prior_for(
    parameters: Sequence[OdometryParameter], given: OdometryCalibration | None
) -> OdometryCalibration:
    """``given`` when it calibrates exactly ``parameters`` (a saved map's estimate, so the car's
    calibration carries over), else the default :func:`prior`."""
    params = tuple(OdometryParameter(p) for p in parameters)
    if given is not None and given.parameters == params:
        return given
    return prior(params)
