"""The world file: validation errors name the key; the default world is valid and sensible."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from common.config import ConfigError
from hardware.sim.world import (
    World,
    WorldFileError,
    WorldLandmark,
    default_world,
    load_world,
    save_world,
    world_from_dict,
)

BASE = {
    "bounds": [-2.0, -1.5, 2.0, 1.5],
    "stand_radius": 0.1,
    "landmarks": [
        {"id": 1, "x": 1.5, "y": 0.0, "facing_deg": 180},
        {"id": 2, "x": -1.5, "y": 0.0, "facing": 0.0, "size_m": 0.15, "height": 0.2},
    ],
}


def _with(**changes: object) -> dict:
    d = json.loads(json.dumps(BASE))
    d.update(changes)
    return d


def _lm(i: int, **changes: object) -> dict:
    d = json.loads(json.dumps(BASE))
    d["landmarks"][i].update(changes)
    return d


def test_base_parses_with_defaults_and_degrees() -> None:
    w = world_from_dict(BASE)
    assert [lm.tag_id for lm in w.landmarks] == [1, 2]
    assert w.landmarks[0].facing == pytest.approx(math.pi)
    assert w.landmarks[0].size_m == 0.20 and w.landmarks[0].height == 0.22
    assert w.landmarks[1].size_m == 0.15 and w.landmarks[1].height == 0.2
    assert w.start == (0.0, 0.0, 0.0)


@pytest.mark.parametrize(
    ("data", "key"),
    [
        (_with(colour="red"), "colour"),
        ({"landmarks": []}, "bounds"),
        (_with(bounds=[1, 2, 3]), "bounds"),
        (_with(bounds=[2.0, -1.5, -2.0, 1.5]), "bounds"),
        (_with(bounds=[-2.0, "a", 2.0, 1.5]), "bounds[1]"),
        (_with(stand_radius=-0.1), "stand_radius"),
        (_with(format="something-else"), "format"),
        (_with(version=7), "version"),
        (_lm(0, x="far"), "landmarks[0].x"),
        (_lm(0, x=1.95), "landmarks[0].x"),
        (_lm(1, y=-1.45), "landmarks[1].y"),
        (_lm(1, id=1), "landmarks[1].id"),
        (_lm(1, id=2.5), "landmarks[1].id"),
        (_lm(0, size_m=0.0), "landmarks[0].size_m"),
        (_lm(0, height=0.05), "landmarks[0].height"),
        (_lm(0, facing=1.0), "landmarks[0].facing"),
        (_lm(0, wobble=1), "landmarks[0].wobble"),
        (_lm(1, x=1.6, y=0.05), "landmarks[1]"),
        (_with(landmarks=[{"id": 3, "y": 0.0, "facing": 0.0}]), "landmarks[0].x"),
        (_with(landmarks=[{"id": 3, "x": 0.0, "y": 0.0}]), "landmarks[0].facing"),
        (_with(obstacles=[[[0, 0], [1, 0]]]), "obstacles[0]"),
        (_with(obstacles=[[[0, 0], [3, 0], [0, 1]]]), "obstacles[0]"),
        (_with(obstacles=[[[1.3, -0.3], [1.8, -0.3], [1.8, 0.3]]]), "landmarks[0]"),
        (_with(start={"x": 5.0}), "start"),
        (_with(start={"x": 0.0, "heading": 1.0}), "start.heading"),
        (_with(name=3), "name"),
    ],
)
def test_invalid_world_names_the_key(data: dict, key: str) -> None:
    with pytest.raises(WorldFileError) as err:
        world_from_dict(data, "w.json")
    assert err.value.key == key
    assert f"w.json: {key}:" in str(err.value)


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (_lm(1, size_m=-0.1), "landmarks[1].size_m: must be > 0 (got -0.1)"),
        (_lm(1, size=0.1), "landmarks[1].size: unknown key; did you mean 'size_m'?"),
        (_with(landmark=[]), "landmark: unknown key; did you mean 'landmarks'?"),
        (_with(start={"theta_dg": 90}), "start.theta_dg: unknown key; did you mean 'theta_deg'?"),
        ({"landmarks": []}, "bounds: is required: give it a value"),
        (_with(bounds=[1, 2, 3]), "bounds: must be a list of 4 values (got [1, 2, 3])"),
        (_lm(0, id=True), "landmarks[0].id: True is not an integer (a whole number)"),
        (_lm(0, x=float("nan")), "landmarks[0].x: nan is not a number: use a finite value"),
        (_with(obstacles=[[[0, 0, 1], [1, 0], [1, 1]]]), "obstacles[0][0]: must be a list of 2"),
    ],
)
def test_a_bad_entry_is_one_config_error_naming_file_and_key(
    tmp_path: Path, data: dict[str, object], message: str
) -> None:
    """The world file is read by the one config validator: the same error as a config file's,
    the whole key path, a "did you mean" for a near miss (then the keys the table knows)."""
    path = tmp_path / "w.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ConfigError) as err:
        load_world(path)
    assert str(err.value).startswith(f"{path}: {message}")
    assert "\n" not in str(err.value)


def test_load_json_and_toml_and_bad_files(tmp_path: Path) -> None:
    p = tmp_path / "w.json"
    p.write_text(json.dumps(BASE))
    assert load_world(p).landmarks[1].size_m == 0.15
    t = tmp_path / "w.toml"
    t.write_text(
        "bounds = [-2.0, -1.5, 2.0, 1.5]\nstand_radius = 0.1\n"
        "[[landmarks]]\nid = 4\nx = 1.0\ny = 0.5\nfacing_deg = 90\n"
    )
    w = load_world(t)
    assert w.landmarks[0].tag_id == 4 and w.landmarks[0].facing == pytest.approx(math.pi / 2)
    bad = tmp_path / "bad.json"
    bad.write_text("{ not json")
    with pytest.raises(WorldFileError, match=r"bad\.json: \(file\): not valid json"):
        load_world(bad)
    with pytest.raises(WorldFileError, match="cannot read"):
        load_world(tmp_path / "missing.json")


def test_save_load_round_trip(tmp_path: Path) -> None:
    w = default_world()
    save_world(w, tmp_path / "w.json")
    w2 = load_world(tmp_path / "w.json")
    assert w2.bounds == w.bounds and w2.start == w.start and w2.stand_radius == w.stand_radius
    assert w2.landmarks == w.landmarks


def test_world_value_is_validated_too() -> None:
    with pytest.raises(WorldFileError, match="landmarks\\[1\\].id"):
        World(
            bounds=(0, 0, 1, 1),
            landmarks=[WorldLandmark(1, 0.5, 0.5, 0.0), WorldLandmark(1, 0.2, 0.2, 0.0)],
            stand_radius=0.05,
        )


def test_default_world_valid_inside_and_separated() -> None:
    w = default_world()
    n = len(w.landmarks)
    assert 6 <= n <= 8
    xmin, ymin, xmax, ymax = w.bounds
    assert (xmax - xmin, ymax - ymin) == (4.0, 3.0)
    xy = np.array([lm.xy for lm in w.landmarks])
    r = w.stand_radius
    assert np.all(xy[:, 0] - r >= xmin) and np.all(xy[:, 0] + r <= xmax)
    assert np.all(xy[:, 1] - r >= ymin) and np.all(xy[:, 1] + r <= ymax)
    d = np.linalg.norm(xy[:, None, :] - xy[None, :, :], axis=2) + np.eye(n) * 1e9
    assert d.min() > 2 * r
    # every landmark faces the arena's centre (inward), within a few degrees
    for lm in w.landmarks:
        inward = math.atan2(-lm.y, -lm.x)
        assert abs(math.remainder(lm.facing - inward, 2 * math.pi)) < math.radians(2)
    # the shipped file is the one the package reads
    shipped = Path(__file__).resolve().parents[2] / "hardware" / "sim" / "default_world.json"
    assert load_world(shipped).landmarks == w.landmarks


def test_landmarks_of_another_family_have_their_own_ids(tmp_path: Path) -> None:
    from slam.landmark_ids import TagFamily, landmark_key

    at = TagFamily.APRILTAG_36H11
    d = _lm(1, id=1, family="apriltag36h11")  # QR 1 and AprilTag 1: two landmarks
    w = world_from_dict(d)
    assert [lm.family for lm in w.landmarks] == [TagFamily.QR, at]
    assert sorted(w.landmark_positions()) == [1, landmark_key(at, 1)]
    assert w.landmark(landmark_key(at, 1)).x == -1.5 and w.landmark(1).x == 1.5
    path = tmp_path / "mixed.json"
    save_world(w, path)
    rows = json.loads(path.read_text())["landmarks"]
    assert "family" not in rows[0] and rows[1]["family"] == "apriltag36h11"
    assert load_world(path).landmarks == w.landmarks
    assert all("family" not in lm for lm in default_world().to_dict()["landmarks"])


def test_bad_families_and_ids_name_the_key() -> None:
    with pytest.raises(WorldFileError, match=r"landmarks\[1\]\.family: unknown tag family 'tag'"):
        world_from_dict(_lm(1, family="tag"))
    with pytest.raises(
        WorldFileError, match=r"landmarks\[1\]\.id: apriltag36h11 tag IDs are 0..586"
    ):
        world_from_dict(_lm(1, id=600, family="apriltag36h11"))
    both = _lm(0, family="apriltag36h11")
    both["landmarks"][1].update(id=1, family="apriltag36h11")
    with pytest.raises(WorldFileError, match=r"landmarks\[1\]\.id: apriltag36h11 1 is used twice"):
        world_from_dict(both)
