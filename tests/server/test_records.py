"""The filter's typed records: JSON round trips, the old log shape, and one function that carries a
record out exactly as a direct filter call does."""

from __future__ import annotations

import json

import numpy as np
import pytest

from server.mapfile import map_json
from server.records import (
    FilterRecord,
    FilterStart,
    Load,
    Predict,
    Reset,
    StepRecord,
    Update,
    apply_record,
    record_from_json,
)
from slam.motion import BicycleModel

START = FilterStart(0.001, 0.002, 13.8155)
RECORDS: list[FilterRecord] = [
    Predict((0.15, 0.175), ((0.0001, 0.0), (0.0, 0.0025)), 0.125, 0.14),
    Update(7, (1.234, -0.3), ((1e-4, 1e-6), (1e-6, 4e-5)), (0.1, 0.01)),
    Reset((0.5, -0.25, 1.0)),
    Load('{"landmarks": []}'),
]


@pytest.mark.parametrize("record", RECORDS, ids=lambda r: r.op)
def test_every_record_survives_its_json_text(record: FilterRecord) -> None:
    text = json.dumps(record.to_json())
    assert record_from_json(json.loads(text)) == record


def test_the_log_shape_written_before_the_types_still_reads() -> None:
    old: list[dict[str, object]] = [
        {"op": "predict", "u": [0.15, 0.1], "U": [[1e-4, 0], [0, 2.5e-3]], "dt": 0.5}
        | {"wheelbase": 0.14},
        {"op": "update", "id": 3, "z": [1.0, 0.1], "R": [[1e-4, 0], [0, 1e-4]], "offset": [0.1, 0]},
        {"op": "reset", "pose": [0.0, 0.0, 0.0]},
        {"op": "load", "map": "{}"},
    ]
    kinds = [type(record_from_json(d)) for d in old]
    assert kinds == [Predict, Update, Reset, Load]
    update = record_from_json(old[1])
    assert isinstance(update, Update) and update.landmark_id == 3


@pytest.mark.parametrize(
    ("bad", "match"),
    [
        ({"op": "jump"}, "unknown filter call 'jump'.*predict"),
        ({"u": [0, 0]}, "unknown filter call None"),
        ({"op": "predict", "u": [0, 0], "U": [[1, 0, 0]], "dt": 0.5, "wheelbase": 0.1}, "2x2"),
        ({"op": "update", "id": 1, "z": [1.0], "R": [[1, 0], [0, 1]], "offset": [0, 0]}, "two"),
        ({"op": "reset"}, "bad 'reset' record"),
    ],
)
def test_a_bad_record_says_what_is_wrong(bad: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        record_from_json(bad)


def test_apply_record_is_bitwise_the_direct_filter_call() -> None:
    direct = START.new((0.1, 0.2, 0.3))
    via = START.new((0.1, 0.2, 0.3))
    p, u = RECORDS[0], RECORDS[1]
    direct.predict(BicycleModel(0.14), np.array([0.15, 0.175]), np.diag([1e-4, 2.5e-3]), 0.125)
    direct.update(7, np.array([1.234, -0.3]), np.array([[1e-4, 1e-6], [1e-6, 4e-5]]), (0.1, 0.01))
    via, none = apply_record(via, p, START)
    via, corr = apply_record(via, u, START)
    assert none is None and corr is not None and corr.accepted
    assert np.array_equal(via.mean, direct.mean) and np.array_equal(via.cov, direct.cov)


def test_reset_and_load_give_new_filters() -> None:
    ekf = START.new((0.0, 0.0, 0.0))
    ekf.update(4, np.array([1.0, 0.2]), np.diag([1e-4, 1e-4]))
    fresh, _ = apply_record(ekf, Reset((0.5, -0.25, 1.0)), START)
    assert fresh is not ekf and fresh.landmark_ids == []
    assert np.allclose(fresh.pose, [0.5, -0.25, 1.0])
    assert np.allclose(np.diag(fresh.pose_cov), [1e-6, 1e-6, 4e-6])
    loaded, _ = apply_record(fresh, Load(map_json(ekf)), START)
    assert loaded.landmark_ids == [4]
    assert np.allclose(loaded.landmark(4)[0], ekf.landmark(4)[0], atol=1e-12)


def test_a_refused_reading_leaves_the_filter_unchanged() -> None:
    ekf = START.new((0.0, 0.0, 0.0))
    before = ekf.mean.copy()
    with pytest.raises(ValueError):
        apply_record(ekf, Update(1, (float("nan"), 0.0), ((1e-4, 0), (0, 1e-4)), (0, 0)), START)
    assert np.array_equal(ekf.mean, before) and ekf.landmark_ids == []


def test_a_step_record_round_trips_and_tolerates_missing_optional_keys() -> None:
    rec = StepRecord(
        step=3,
        stamp=1.5,
        records=tuple(RECORDS[:2]),
        pose=(0.1, 0.2, 0.3),
        pose_cov=((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
        landmarks={7: (1.0, 2.0)},
        command=(0.15, 0.175),
        mode="circle",
        fault=None,
    )
    again = StepRecord.from_json(json.loads(json.dumps(rec.to_json())))
    assert again == rec
    minimal = {"step": 0, "stamp": 0.5, "ops": [], "pose": [0, 0, 0]}
    assert StepRecord.from_json(minimal).mode == "idle"
    with pytest.raises(ValueError, match="step 2 of the log"):
        StepRecord.from_json({"step": 2, "stamp": 1.0, "ops": [{"op": "x"}], "pose": [0, 0, 0]})
