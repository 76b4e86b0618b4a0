"""The filter's calls as typed records: what the core does to its EKF, what the recorder writes
and what a replay reads back.

A record is a small frozen value (predict, update, reset, load). :func:`apply_record` is the one
function that carries a record out on a filter: the core calls it for every call it makes, and
:mod:`server.replay` calls it for every record of a log, so a replay reproduces the run's
estimates exactly. The JSON shape is the log's (``{"op": "predict", "u": ..., ...}``), so the
logs written before these types read the same.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from server.mapfile import filter_from_json
from server.state import LoopState
from slam.calibration import BICYCLE, OdometryCalibration, prior
from slam.ekf import Correction, EkfSlam
from slam.motion import BicycleModel

Matrix2 = tuple[tuple[float, float], tuple[float, float]]
JsonDict = dict[str, Any]


def pair(v: Sequence[float] | np.ndarray) -> tuple[float, float]:
    """Two floats (ValueError if ``v`` is not two numbers)."""
    try:
        a, b = v
        return (float(a), float(b))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"two numbers were expected, got {v!r}") from exc


def matrix2(m: Sequence[Sequence[float]] | np.ndarray) -> Matrix2:
    """A 2x2 matrix as nested float tuples (ValueError if it is not one)."""
    a = np.asarray(m, dtype=float)
    if a.shape != (2, 2):
        raise ValueError(f"a 2x2 matrix was expected, got shape {a.shape}")
    rows = a.tolist()
    return (pair(rows[0]), pair(rows[1]))


# The service's filter does not estimate the odometry calibration by default
# (`slam.calibrate_odometry` turns it on): the states converge on the simulated car, but the
# navigation stack (the follower's and the guard's predictions) still uses the nominal model, and
# with the filter calibrating the two disagree - goals were missed in
# tests/integration/test_goal_run.py. Off until the controller uses the estimate.
CALIBRATE_ODOMETRY = False


@dataclass(frozen=True)
class FilterStart:
    """How a new filter starts: independent position and heading uncertainty, the gate, and
    whether it calibrates the car's odometry (`slam.calibration`: speed scale, yaw-rate scale,
    steering offset of the bicycle model)."""

    sigma_xy: float
    sigma_theta: float
    gate_chi2: float
    calibrate: bool = False

    @property
    def calibration(self) -> OdometryCalibration | None:
        """The prior of the calibration states (None: the filter does not calibrate)."""
        return prior(BICYCLE) if self.calibrate else None

    def new(self, pose: Sequence[float] | np.ndarray) -> EkfSlam:
        """A new filter at ``pose`` (the loop's start and map reset; a replay's start)."""
        s = self
        cov = np.diag([s.sigma_xy**2, s.sigma_xy**2, s.sigma_theta**2])
        return EkfSlam(
            np.asarray(pose, dtype=float), cov, gate_chi2=s.gate_chi2, calibration=s.calibration
        )

    @classmethod
    def from_meta(cls, meta: Mapping[str, Any]) -> FilterStart:
        """From a log's ``/meta`` message (a log from before calibration: none)."""
        try:
            return cls(
                float(meta["initial_sigma_xy"]),
                float(meta["initial_sigma_theta"]),
                float(meta["gate_chi2"]),
                bool(meta.get("calibrate_odometry", False)),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"the log's /meta lacks the filter's start ({exc})") from exc


@dataclass(frozen=True)
class Predict:
    """Motion over ``dt`` under control ``u = (speed, steering)`` with covariance ``U``."""

    u: tuple[float, float]
    U: Matrix2
    dt: float
    wheelbase: float
    op: Literal["predict"] = "predict"

    def to_json(self) -> JsonDict:
        return {
            "op": self.op,
            "u": list(self.u),
            "U": [list(r) for r in self.U],
            "dt": self.dt,
            "wheelbase": self.wheelbase,
        }

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Predict:
        return cls(pair(d["u"]), matrix2(d["U"]), float(d["dt"]), float(d["wheelbase"]))


@dataclass(frozen=True)
class Update:
    """A range-bearing reading ``z`` (covariance ``R``) of a landmark, from ``offset`` in
    base_link; adds the landmark when it is new."""

    landmark_id: int
    z: tuple[float, float]
    R: Matrix2
    offset: tuple[float, float]
    op: Literal["update"] = "update"

    def to_json(self) -> JsonDict:
        return {
            "op": self.op,
            "id": self.landmark_id,
            "z": list(self.z),
            "R": [list(r) for r in self.R],
            "offset": list(self.offset),
        }

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Update:
        return cls(int(d["id"]), pair(d["z"]), matrix2(d["R"]), pair(d["offset"]))


@dataclass(frozen=True)
class Reset:
    """The map forgotten: a new filter at ``pose``."""

    pose: tuple[float, float, float]
    op: Literal["reset"] = "reset"

    def to_json(self) -> JsonDict:
        return {"op": self.op, "pose": list(self.pose)}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Reset:
        x, y, th = d["pose"]
        return cls((float(x), float(y), float(th)))


@dataclass(frozen=True)
class Load:
    """A filter from the text of a map file (a saved map loaded)."""

    map_text: str
    op: Literal["load"] = "load"

    def to_json(self) -> JsonDict:
        return {"op": self.op, "map": self.map_text}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Load:
        return cls(str(d["map"]))


FilterRecord = Predict | Update | Reset | Load
_KINDS: dict[str, type[Predict] | type[Update] | type[Reset] | type[Load]] = {
    "predict": Predict,
    "update": Update,
    "reset": Reset,
    "load": Load,
}


def record_from_json(d: Mapping[str, Any]) -> FilterRecord:
    """A record from its JSON; ValueError names what is wrong."""
    kind = d.get("op") if isinstance(d, Mapping) else None
    cls = _KINDS.get(str(kind))
    if cls is None:
        raise ValueError(f"unknown filter call {kind!r} (known: {', '.join(_KINDS)})")
    try:
        return cls.from_json(d)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"a bad {kind!r} record: {exc!r}") from exc


def apply_record(
    ekf: EkfSlam, record: FilterRecord, start: FilterStart
) -> tuple[EkfSlam, Correction | None]:
    """Carry ``record`` out on ``ekf``: the filter afterwards (a new one for reset and load) and
    the update's correction (None for the other calls). ValueError from the filter leaves the
    filter unchanged."""
    if isinstance(record, Predict):
        ekf.predict(
            BicycleModel(record.wheelbase), np.asarray(record.u), np.asarray(record.U), record.dt
        )
        return ekf, None
    if isinstance(record, Update):
        result = ekf.update(
            record.landmark_id, np.asarray(record.z), np.asarray(record.R), record.offset
        )
        return ekf, result
    if isinstance(record, Reset):
        return start.new(record.pose), None
    return filter_from_json(record.map_text, start.gate_chi2, start.calibration), None


@dataclass(frozen=True)
class StepRecord:
    """One step of a log: its filter calls in order, then the estimate and decision after it."""

    step: int
    stamp: float
    records: tuple[FilterRecord, ...]
    pose: tuple[float, float, float]
    pose_cov: tuple[tuple[float, ...], ...]
    landmarks: Mapping[int, tuple[float, float]]
    command: tuple[float, float]
    mode: str
    fault: str | None = None

    def to_json(self) -> JsonDict:
        return {
            "step": self.step,
            "stamp": self.stamp,
            "ops": [r.to_json() for r in self.records],
            "pose": list(self.pose),
            "pose_cov": [list(r) for r in self.pose_cov],
            "landmarks": {str(k): list(v) for k, v in self.landmarks.items()},
            "command": list(self.command),
            "mode": self.mode,
            "fault": self.fault,
        }

    @classmethod
    def of(
        cls, step: int, stamp: float, records: Sequence[FilterRecord], state: LoopState
    ) -> StepRecord:
        """Step ``step`` (started at ``stamp``): its filter calls and the state it published."""
        x, y, th = (float(v) for v in state.pose)
        return cls(
            step=step,
            stamp=float(stamp),
            records=tuple(records),
            pose=(x, y, th),
            pose_cov=tuple(tuple(r) for r in state.pose_cov.tolist()),
            landmarks={lm.landmark_id: pair(lm.mean) for lm in state.landmarks},
            command=pair(state.command),
            mode=state.mode,
            fault=state.fault,
        )

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> StepRecord:
        """From a ``/step`` message; ValueError says which step and what is wrong."""
        where = f"step {d.get('step', '?')}"
        try:
            records = tuple(record_from_json(op) for op in d["ops"])
            x, y, th = d["pose"]
            return cls(
                step=int(d["step"]),
                stamp=float(d["stamp"]),
                records=records,
                pose=(float(x), float(y), float(th)),
                pose_cov=tuple(tuple(float(v) for v in r) for r in d.get("pose_cov", ())),
                landmarks={int(k): pair(v) for k, v in d.get("landmarks", {}).items()},
                command=pair(d.get("command", (0.0, 0.0))),
                mode=str(d.get("mode", "idle")),
                fault=d.get("fault"),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{where} of the log: {exc}") from exc
