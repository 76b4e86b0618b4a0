"""Tracking codes between full-frame decodes, against the renderer's exact corners: a moving tag
followed as accurately as full decodes find it, a new tag picked up within the decode period,
a jumping or covered tag dropped and decoded again."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import pytest

from common.config import ConfigError
from slam.landmark_ids import landmark_key
from vision.camera import CameraModel
from vision.decoders import make_decoder
from vision.mounting import R_BASE_OPTICAL0, CameraMounting
from vision.refine import refine_corners
from vision.render import TagPlacement, render_frame
from vision.scenes import CAMERA_HEIGHT
from vision.sensor import LandmarkSensor, SensorConfig
from vision.track import TrackConfig, follow, renew_track

CAM = CameraModel.default()
MOUNT = CameraMounting(x=0.0, y=0.0, z=CAMERA_HEIGHT, lens_offset=0.0)
DT = 0.025  # 40 fps


@dataclass
class F:
    stamp: float
    image: np.ndarray


def _render(tags, i: int, x: float = 0.0, yaw: float = 0.0):
    """The scenes' camera at (x, 0) turned by ``yaw``, frame ``i``'s noise."""
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R_BASE_OPTICAL0
    t = np.array([x, 0.0, CAMERA_HEIGHT])
    return render_frame(CAM, R, t, tuple(tags), np.random.default_rng(i), 0.6, 3.0)


def _moving(n: int, tags) -> list:
    """Renders of a camera driving forward and turning: the codes move ~3 px a frame."""
    return [_render(tags, i, x=0.004 * i, yaw=0.006 * i) for i in range(n)]


TAG = TagPlacement(3, 1.0, 0.05, CAMERA_HEIGHT, math.pi + 0.3, 0.10)


def _err(corners: np.ndarray, truth: np.ndarray) -> float:
    return float(np.linalg.norm(corners - truth, axis=1).mean())


def test_a_moving_tag_is_followed_as_accurately_as_full_decodes_find_it() -> None:
    renders = _moving(20, [TAG])
    grays = [cv2.cvtColor(r.image, cv2.COLOR_BGR2GRAY) for r in renders]
    dec = make_decoder("zxing")
    (first,) = dec.decode(grays[0])
    ref = refine_corners(grays[0], first.corners, CAM)
    track = renew_track(None, 3, first, ref, 21, 0.10, 0.0, 0.2)
    tracked, decoded, moved = [], [], []
    for i in range(1, 20):
        fol = follow(grays[i], track, DT * i, CAM, TrackConfig())
        assert fol.doubt is None, (i, fol.doubt)
        track.moved_to(fol.ref, DT * i)
        truth = renders[i].corners[3]
        tracked.append(_err(fol.ref.corners, truth))
        (det,) = dec.decode(grays[i])
        decoded.append(_err(refine_corners(grays[i], det.corners, CAM).corners, truth))
        moved.append(float(np.abs(truth - renders[i - 1].corners[3]).max()))
    assert np.median(moved) > 2.0  # it really moves, by more than the corner accuracy
    assert np.median(tracked) < 1.5 * np.median(decoded) + 0.02
    assert max(tracked) < 0.25


def test_the_sensor_tracks_between_decodes_and_reads_as_well() -> None:
    frames = [F(DT * i, r.image) for i, r in enumerate(_moving(20, [TAG]))]
    tracking = LandmarkSensor(CAM, MOUNT).process(frames)
    full = LandmarkSensor(CAM, MOUNT, config=SensorConfig(track=TrackConfig(enabled=False)))
    decoding = full.process(frames)
    assert (tracking.frames_decoded, tracking.frames_tracked) == (2, 18)  # at 0 s and 0.25 s
    assert (decoding.frames_decoded, decoding.frames_tracked) == (20, 0)
    (a,), (b,) = tracking.observations, decoding.observations
    assert a.n_frames == b.n_frames == 20
    assert a.range_m == pytest.approx(b.range_m, abs=0.002)
    assert a.bearing_rad == pytest.approx(b.bearing_rad, abs=math.radians(0.05))


def test_a_new_tag_is_picked_up_within_the_decode_period() -> None:
    late = TagPlacement(8, 1.1, -0.25, CAMERA_HEIGHT, math.pi - 0.2, 0.10)
    frames = [
        F(DT * i, _render([TAG, late] if i >= 3 else [TAG], i).image) for i in range(20)
    ]  # tag 8 appears at 0.075 s; decodes are at 0 s and 0.25 s
    step = LandmarkSensor(CAM, MOUNT).process(frames)
    obs = {o.landmark_id: o for o in step.observations}
    assert set(obs) == {3, 8}
    assert obs[3].n_frames == 20
    assert obs[8].n_frames + obs[8].extras["n_rejected"] == 10  # frames 10..19
    assert step.frames_decoded == 2
    assert {d.tag_id for d in step.detections} == {3, 8}


def test_a_track_that_jumps_is_dropped_and_the_frame_decoded() -> None:
    moved = TagPlacement(3, 1.2, -0.2, CAMERA_HEIGHT, math.pi + 0.3, 0.10)
    frames = [F(DT * i, _render([moved] if i == 6 else [TAG], i).image) for i in range(12)]
    step = LandmarkSensor(CAM, MOUNT).process(frames)
    # decoded: frame 0, frame 6 (the jump: not where the track was), frame 7 (back again)
    assert step.frames_decoded == 3 and step.frames_tracked == 9
    (obs,) = step.observations
    assert obs.n_frames == 11 and obs.extras["n_rejected"] == 1.0  # the moved frame
    assert obs.range_m == pytest.approx(math.hypot(1.0, 0.05), rel=0.005)


def test_a_covered_tag_is_dropped_not_followed() -> None:
    # a blank card (its back turned to the camera) slides in front of the code: over its right
    # half (the top-right finder pattern) at frame 4, all of it by frame 8
    def cover(i: int) -> TagPlacement:
        return TagPlacement(99, 0.6, 0.03 - 0.012 * max(0, 8 - i), CAMERA_HEIGHT, 0.0, 0.05)

    renders = [_render([TAG, cover(i)] if i >= 4 else [TAG], i) for i in range(12)]
    assert [3 in r.visible for r in renders] == [True] * 4 + [False] * 8
    step = LandmarkSensor(CAM, MOUNT).process([F(DT * i, r.image) for i, r in enumerate(renders)])
    (obs,) = step.observations
    assert obs.n_frames + obs.extras["n_rejected"] == 4  # nothing from the covered frames
    assert step.detections == []  # the newest frame: the track is gone, no decode finds it
    assert step.frames_decoded >= 2  # frame 0, and the frame where the track was lost


def test_track_config_errors_name_the_key() -> None:
    with pytest.raises(ConfigError, match=r"TrackConfig: decode_period_s: must be > 0 \(got 0\)"):
        TrackConfig(decode_period_s=0)
    with pytest.raises(ConfigError, match=r"min_points_frac: must be in 0\.\.1 \(got 1\.5\)"):
        TrackConfig(min_points_frac=1.5)
    with pytest.raises(ConfigError, match="enabled: 'yes' is not true or false"):
        TrackConfig(enabled="yes")  # type: ignore[arg-type]  # the wrong type on purpose


def test_frames_with_nothing_to_follow_are_decoded_in_full() -> None:
    blank = _render([], 0).image
    frames = [F(DT * i, _render([TAG], i).image if i >= 5 else blank) for i in range(20)]
    step = LandmarkSensor(CAM, MOUNT).process(frames)
    # frames 0..4 hold no code: each decoded; frame 5 finds tag 3, followed from then on
    # (decoded again at 5 + 0.25 s = frame 15)
    assert (step.frames_decoded, step.frames_tracked) == (7, 13)
    (obs,) = step.observations
    assert obs.n_frames == 15


def test_a_moving_apriltag_is_followed_on_its_border_and_reads_as_well() -> None:
    """A marker's track refines on its black border (not a QR code's finder stretches) and,
    in doubt, is looked for again with the marker detector."""
    marker = TagPlacement(3, 1.0, 0.05, CAMERA_HEIGHT, math.pi + 0.3, 0.10, family="apriltag36h11")
    renders = _moving(20, [marker])
    frames = [F(DT * i, r.image) for i, r in enumerate(renders)]
    key = landmark_key("apriltag36h11", 3)
    tracking = LandmarkSensor(CAM, MOUNT).process(frames)
    full = LandmarkSensor(CAM, MOUNT, config=SensorConfig(track=TrackConfig(enabled=False)))
    decoding = full.process(frames)
    assert (tracking.frames_decoded, tracking.frames_tracked) == (2, 18)
    (a,), (b,) = tracking.observations, decoding.observations
    assert a.landmark_id == b.landmark_id == key
    assert a.n_frames == b.n_frames == 20
    assert a.range_m == pytest.approx(b.range_m, abs=0.002)
    assert a.bearing_rad == pytest.approx(b.bearing_rad, abs=math.radians(0.05))
    last = [d for d in tracking.detections if d.stamp == frames[-1].stamp]
    assert len(last) == 1
    assert _err(last[0].corners, renders[-1].corners[key]) < 0.25


def test_tracks_carry_over_to_the_next_step_and_predict_its_frames() -> None:
    """Five frames a step, 0.125 s apart (a budget's minimum): the last step's tracks know the
    code's image velocity, so the new step's first tracked frame is predicted well enough to
    follow (a fresh sensor has no velocity yet there: the edge fit misses, the region is
    decoded again); the corners stay on the renderer's."""
    renders = _moving(50, [TAG])
    steps = [[F(DT * i, renders[i].image) for i in range(j, j + 25, 5)] for j in (0, 25)]
    sensor = LandmarkSensor(CAM, MOUNT)
    sensor.process(steps[0])
    carried = sensor.process(steps[1])
    fresh = LandmarkSensor(CAM, MOUNT).process(steps[1])
    assert carried.regions_decoded == 0 < fresh.regions_decoded
    assert carried.frames_tracked == 2 and carried.observations[0].n_frames == 5
    (last,) = carried.detections
    assert _err(last.corners, renders[45].corners[TAG.tag_id]) < 0.25
    # turned camera (another pan): nothing is carried over
    turned = LandmarkSensor(CAM, MOUNT)
    turned.process(steps[0], pan=0.1)
    assert turned.process(steps[1]).regions_decoded == fresh.regions_decoded
