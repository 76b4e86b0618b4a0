"""A mixed world (4 QR codes and 4 AprilTag 36h11 tags with the same IDs 1-4) mapped end to end:
the simulated car drives the circle seen through the rendered camera, the landmark sensor reads
both families (render -> QR decode and marker detection -> edge refinement -> PnP -> fusion) and
the service's EKF maps all eight as eight landmarks, each near its true place."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from hardware.sim.world import load_world
from server.api import state_out
from server.config import ServiceConfig, with_overrides
from server.service import build_service
from slam.landmark_ids import TagFamily, split_key
from tests.simparts import sim_clock

STEPS = 200  # 100 simulated seconds at 0.5 s: a little over one lap of the circle


@pytest.fixture(scope="module")
def world_path() -> Path:
    return Path(str(resources.files("hardware.sim").joinpath("mixed_world.json")))


def test_the_mixed_world_file_has_four_of_each_family(world_path: Path) -> None:
    world = load_world(world_path)
    families = [lm.family for lm in world.landmarks]
    assert families.count(TagFamily.QR) == 4 and families.count(TagFamily.APRILTAG_36H11) == 4
    assert sorted(lm.tag_id for lm in world.landmarks) == [1, 1, 2, 2, 3, 3, 4, 4]
    assert len(world.landmark_positions()) == 8  # eight distinct landmark keys


def test_the_circle_maps_all_eight_landmarks_of_both_families(tmp_path, world_path) -> None:
    cfg = with_overrides(
        ServiceConfig(),
        car={
            "kind": "sim",
            "sensor": "camera",
            "realtime": False,
            "seed": 5,
            "world": str(world_path),
        },
        record={"enabled": False, "directory": str(tmp_path)},
        service={"token": "t" * 24, "token_file": str(tmp_path / "token")},
        sim={"camera_fps": 12.0},  # 6 rendered frames a step keeps the test quick
    )
    svc = build_service(cfg)
    try:
        svc.loop.start_circle()
        st = svc.loop.latest
        for _ in range(STEPS):
            sim_clock(svc.car).advance(cfg.loop.period_s)
            st = svc.loop.step_once()
    finally:
        svc.car.close()
    assert st.fault is None and st.truth is not None
    keys = sorted(lm.landmark_id for lm in st.landmarks)
    assert keys == sorted(st.truth.landmarks)
    names = sorted((split_key(k).family.value, split_key(k).tag_id) for k in keys)
    assert names == sorted((f, i) for f in ("qr", "apriltag36h11") for i in (1, 2, 3, 4))
    err = np.array(
        [np.linalg.norm(lm.mean - st.truth.landmarks[lm.landmark_id]) for lm in st.landmarks]
    )
    assert err.max() < 0.15, dict(zip(keys, err.round(3), strict=True))
    # the API's landmark rows name each one's family and printed ID
    rows = state_out(st).model_dump()["landmarks"]
    assert sorted((r["family"], r["tag_id"]) for r in rows) == names
