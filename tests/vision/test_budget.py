"""The sensor's per-step budget on a fake clock: frames spread over the step, shed when they do
not fit, never below the minimum, and the step's report (degraded, at_minimum) saying so."""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np
import pytest

from vision.budget import StepBudget, spread
from vision.camera import CameraModel
from vision.decoders import RawDetection, Room, ZxingDecoder
from vision.mounting import R_BASE_OPTICAL0, CameraMounting
from vision.render import TagPlacement, render_frame
from vision.scenes import CAMERA_HEIGHT, tag_scene
from vision.sensor import LandmarkSensor, SensorConfig, SensorConfigError

CAM = CameraModel.default()
MOUNT = CameraMounting(x=0.0, y=0.0, z=CAMERA_HEIGHT, lens_offset=0.0)
TAG = TagPlacement(3, 0.9, 0.05, CAMERA_HEIGHT, math.pi + 0.2, 0.10)


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class F:
    def __init__(self, stamp: float, image: np.ndarray) -> None:
        self.stamp, self.image = stamp, image


class CostlyFrame:
    """A frame whose image costs ``cost_s`` on the fake clock when it is read."""

    def __init__(self, stamp: float, image: np.ndarray, clock: FakeClock, cost_s: float) -> None:
        self.stamp = stamp
        self._image = image
        self._clock = clock
        self._cost = cost_s
        self.read = False

    @property
    def image(self) -> np.ndarray:
        self.read = True
        self._clock.t += self._cost
        return self._image


IMAGES = [
    render_frame(
        CAM, R_BASE_OPTICAL0, np.array([0, 0, CAMERA_HEIGHT]), (TAG,), np.random.default_rng(i)
    ).image
    for i in range(20)
]


def _step(sensor: LandmarkSensor, clock: FakeClock, cost_s: float, t0: float = 0.0):
    frames = [CostlyFrame(t0 + 0.025 * i, IMAGES[i], clock, cost_s) for i in range(20)]
    return sensor.process(frames), [i for i, f in enumerate(frames) if f.read]


def _sensor(budget_ms: float | None, clock: FakeClock, **kw) -> LandmarkSensor:
    cfg = SensorConfig(budget_ms=budget_ms, **kw)
    return LandmarkSensor(CAM, MOUNT, config=cfg, clock=clock, cpu_clock=clock)


def test_spread_is_even_and_keeps_the_newest() -> None:
    assert spread(20, 20) == list(range(20))
    assert spread(20, 30) == list(range(20))
    assert spread(20, 1) == [19]
    assert spread(20, 0) == []
    idx = spread(20, 5)
    assert idx[0] == 0 and idx[-1] == 19 and len(set(idx)) == 5
    assert max(np.diff(idx)) - min(np.diff(idx)) <= 1


def test_no_budget_uses_every_frame() -> None:
    clock = FakeClock()
    step, read = _step(_sensor(None, clock), clock, 0.050)
    assert read == list(range(20)) and step.frames_used == 20
    assert step.degraded is None and not step.at_minimum and step.budget_ms is None
    assert step.frames_decoded + step.frames_tracked == 20


def test_a_budget_that_holds_everything_sheds_nothing() -> None:
    clock = FakeClock()
    step, read = _step(_sensor(200.0, clock), clock, 0.002)
    assert step.frames_used == 20 and step.degraded is None and not step.at_minimum
    assert step.elapsed_ms == pytest.approx(40.0) and step.budget_ms == 200.0


def test_frames_are_shed_to_fit_and_spread_over_the_step() -> None:
    clock = FakeClock()
    sensor = _sensor(100.0, clock)
    step, read = _step(sensor, clock, 0.010)
    # after the first frame (10 ms), 9 more fit in the 100 ms
    assert step.frames_used == 10 and len(read) == 10
    assert read[0] == 0 and read[-1] == 19  # the whole span, the newest included
    assert max(np.diff(read)) <= 3
    assert step.elapsed_ms <= 100.0 + 1e-9
    assert step.degraded is not None and "10 of 20 frames" in step.degraded
    assert not step.at_minimum
    (obs,) = step.observations
    assert obs.n_frames == 10
    # the next step plans with the cost measured: 10 frames at once, none read in vain
    step2, read2 = _step(sensor, clock, 0.010, t0=1.0)
    assert step2.frames_used == 10 and read2 == spread(20, 10)


def test_shedding_stops_at_the_minimum_and_says_so() -> None:
    clock = FakeClock()
    sensor = _sensor(100.0, clock)  # min_frames_per_step 5 by default
    step, read = _step(sensor, clock, 0.060)
    assert step.frames_used == 5 and read[-1] == 19
    assert step.at_minimum and step.degraded is not None
    assert step.elapsed_ms == pytest.approx(300.0)  # over budget: even the minimum does not fit
    (obs,) = step.observations  # still a robust fusion of 5 frames
    assert obs.n_frames == 5


def test_the_minimum_is_never_below_the_fusions() -> None:
    from vision.fusion import FusionConfig

    cfg = SensorConfig(min_frames_per_step=2, fusion=FusionConfig(min_frames=4))
    assert cfg.fewest_frames == 4
    clock = FakeClock()
    sensor = LandmarkSensor(
        CAM,
        MOUNT,
        config=SensorConfig(
            budget_ms=10.0, min_frames_per_step=2, fusion=FusionConfig(min_frames=4)
        ),
        clock=clock,
        cpu_clock=clock,
    )
    step, _ = _step(sensor, clock, 0.050)
    assert step.frames_used == 4 and step.at_minimum


def test_step_budget_sheds_only_what_does_not_fit() -> None:
    clock = FakeClock()
    b = StepBudget(0.1, 5, clock)
    b.start(20, 20)
    assert b.planned == 20
    used = []
    while (i := b.next_frame()) is not None:
        used.append(i)
        clock.t += 0.004 if len(used) < 10 else 0.02  # the second half of the step is slow
        b.frame_done()
    assert used[:10] == list(range(10))  # cheap frames: all of them, in order
    assert used[-1] == 19 and len(used) < 20
    assert b.spent_s() <= 0.1 + 0.02 + 1e-9  # at most one frame past the budget


def test_budget_settings_are_checked() -> None:
    with pytest.raises(SensorConfigError, match="budget_ms"):
        SensorConfig(budget_ms=0.0)
    with pytest.raises(SensorConfigError, match="min_frames_per_step"):
        SensorConfig(min_frames_per_step=0)
    with pytest.raises(SensorConfigError, match="track.max_gap_s"):
        SensorConfig.from_mapping({"track": {"max_gap_s": -1.0}})
    with pytest.raises(SensorConfigError, match="track"):
        SensorConfig.from_mapping({"track": {"no_such_key": 1}})
    assert SensorConfig.from_mapping({"track": {"enabled": False}}).track.enabled is False


class CostlyZxing(ZxingDecoder):
    """The zxing cascade, each of whose passes costs ``cost_s`` on the fake clock."""

    def __init__(self, clock: FakeClock, cost_s: float) -> None:
        super().__init__()
        self.clock, self.cost_s = clock, cost_s
        self.reads = self.retries = 0

    def _read(self, img: np.ndarray, p: Any, errors: bool) -> list[Any]:
        self.reads += 1
        self.clock.t += self.cost_s
        return super()._read(img, p, errors)

    def _retry_roi(self, gray: np.ndarray, corners: np.ndarray, room: Room) -> list[RawDetection]:
        self.retries += 1
        return super()._retry_roi(gray, corners, room)


def _far_code() -> np.ndarray:
    """A frame with a code at 1.62 m that zxing locates but cannot read in its first pass (the
    cascade then runs 10 passes: its second binarizer and region retries, all in vain)."""
    rng = np.random.default_rng(11)
    for _ in range(5):  # the fifth render of this random stream
        r, yaw = float(rng.uniform(1.3, 2.2)), float(rng.uniform(-1.0, 1.0))
        sc = tag_scene(r, yaw, rng, blur_sigma=0.8, noise_sigma=4.0)
        image = sc.render(rng).image
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


def test_the_decoder_cascade_starts_no_pass_past_the_budget() -> None:
    gray = _far_code()
    clock = FakeClock()
    unbounded = CostlyZxing(clock, 0.010)
    assert unbounded.decode(gray) == [] and unbounded.reads >= 6 and unbounded.retries >= 1
    # 25 ms of budget: passes start at 0, 10 and 20 ms; the one started at 20 ms finishes
    for budget in (0.025, 0.005):
        clock.t = 0.0
        bounded = CostlyZxing(clock, 0.010)

        def room(b: float = budget) -> bool:
            return clock.t < b

        bounded.decode(gray, room=room)
        assert bounded.reads == math.ceil(budget / 0.010)  # the first pass always runs
        assert clock.t < budget + 0.010  # at most the pass that had started runs past it
    assert bounded.retries == 0  # no room left for a region retry after the first pass


def test_a_spent_budget_starts_no_periodic_decode() -> None:
    """The first frame's decode spends the budget: the step's other frames are only tracked
    (no periodic decode at 0.25 s, no further pass), down to the minimum of frames."""
    clock = FakeClock()
    cfg = SensorConfig(budget_ms=50.0, families=("qr",))
    slow = CostlyZxing(clock, 0.060)
    sensor = LandmarkSensor(CAM, MOUNT, config=cfg, decoder=slow, clock=clock, cpu_clock=clock)
    step, read = _step(sensor, clock, 0.001)
    assert step.frames_decoded == 1 and slow.reads == 1
    assert step.frames_tracked == step.frames_used - 1 == 4 and step.at_minimum
    assert len(step.observations) == 1
    free = LandmarkSensor(CAM, MOUNT, config=SensorConfig(families=("qr",)))
    assert free.process([F(0.025 * i, IMAGES[i]) for i in range(20)]).frames_decoded == 2


def test_a_periodic_decode_waits_when_the_frames_planned_fill_the_budget() -> None:
    """30 ms a frame, 100 ms of budget: 5 frames (the minimum) at 0, 0.025, 0.175, 0.325 and
    0.475 s. At 0.325 s a periodic decode is due and 90 ms are spent (under the budget), but the
    frames still planned fill it: the frame is tracked, not decoded."""
    clock = FakeClock()
    step, read = _step(_sensor(100.0, clock), clock, 0.030)
    assert read == [0, 1, 7, 13, 19] and step.at_minimum
    assert (step.frames_decoded, step.frames_tracked) == (1, 4)
    b = StepBudget(None, 5, clock)
    assert b.has_room() and b.has_room_for_more()  # no budget: always room


def test_extra_work_fits_beside_the_frames_planned() -> None:
    clock = FakeClock()
    b = StepBudget(0.1, 2, clock)
    b.cost_per_frame_s = 0.01  # measured on earlier steps
    b.start(20, 20)
    assert b.planned == 10  # what 100 ms hold at 10 ms a frame
    assert not b.has_room_for_more()  # 10 frames planned fill the budget
    b.start(4, 4)
    assert b.planned == 4 and b.has_room_for_more()  # 40 + 10 ms of 100
    b.next_frame()
    clock.t += 0.045  # a slow first frame: 45 ms, and 3 of 10 ms still to come
    assert b.has_room() and b.has_room_for_more()  # 45 + 10 * (4 + 1) = 95 ms
    clock.t += 0.01
    assert b.has_room() and not b.has_room_for_more()  # 55 + 50 ms
