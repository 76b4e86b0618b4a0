"""The threaded camera against a fake capture device that can stall and drop.

Nothing here is timed: frames arrive only when the test pushes them, stamps come from a virtual
clock, and the waits are condition waits with a generous timeout that only guards a hang."""

from __future__ import annotations

import pytest

from hardware.capture import ThreadedCamera
from hardware.fakes import FakeCaptureSource, FakeClock
from hardware.interfaces import Camera

HANG = 10.0  # seconds before a wait counts as a hang


@pytest.fixture
def source():
    src = FakeCaptureSource()
    yield src
    src.shutdown()


def make_camera(source: FakeCaptureSource, clock: FakeClock, **kw) -> ThreadedCamera:
    kw.setdefault("reconnect_delay_s", 0.0)
    kw.setdefault("stale_after_s", 1.0)
    return ThreadedCamera(source.factory, clock=clock, **kw)


def seq(frame) -> int:
    return int(frame.image[0, 0, 0])


def test_frames_are_stamped_and_kept_in_a_ring(source, clock: FakeClock) -> None:
    cam = make_camera(source, clock, buffer_frames=4)
    try:
        assert isinstance(cam, Camera)
        assert cam.latest() is None and cam.staleness() == float("inf")
        for i in range(6):
            source.push()
            assert cam.wait_for_frames(i + 1, timeout=HANG)
            clock.advance(0.1)
        frames = cam.frames_since(0.0)
        assert [seq(f) for f in frames] == [3, 4, 5, 6]  # only the newest 4 are kept
        stamps = [f.stamp for f in frames]
        assert stamps == pytest.approx([1000.2, 1000.3, 1000.4, 1000.5])
        assert [seq(f) for f in cam.frames_since(1000.35)] == [5, 6]  # strictly after t
        assert seq(cam.latest()) == 6
    finally:
        source.shutdown()
        cam.close()


def test_stall_makes_the_camera_stale(source, clock: FakeClock) -> None:
    cam = make_camera(source, clock, stale_after_s=1.0)
    try:
        source.push()
        assert cam.wait_for_frames(1, timeout=HANG)
        clock.advance(0.5)
        assert cam.staleness() == pytest.approx(0.5) and not cam.is_stale()
        clock.advance(2.0)  # the device blocks in read(): no frame for 2.5 s
        assert cam.staleness() == pytest.approx(2.5)
        assert cam.is_stale() and cam.status().stale
        assert cam.status().connected  # stalled, not dropped
        source.push()  # the stream resumes
        assert cam.wait_for_frames(2, timeout=HANG)
        assert cam.staleness() == 0.0 and not cam.is_stale()
    finally:
        source.shutdown()
        cam.close()


def test_reconnects_after_the_device_drops(source, clock: FakeClock) -> None:
    cam = make_camera(source, clock)
    try:
        source.push(2)
        assert cam.wait_for_frames(2, timeout=HANG)
        source.drop()  # read() fails and isOpened() goes False
        assert cam.wait_for_opens(2, timeout=HANG)
        source.push()
        assert cam.wait_for_frames(3, timeout=HANG)
        status = cam.status()
        assert status.reconnects == 1 and status.connected and status.frames == 3
        assert source.opened == 2
    finally:
        source.shutdown()
        cam.close()


def test_unplugged_camera_is_retried_until_it_comes_back(source, clock: FakeClock) -> None:
    cam = make_camera(source, clock, reconnect_delay_s=0.001)
    try:
        source.push()
        assert cam.wait_for_frames(1, timeout=HANG)
        source.unplug()
        assert cam.wait_for(lambda s: s.open_attempts >= 4 and not s.connected, timeout=HANG)
        assert "does not open" in (cam.status().last_error or "")
        clock.advance(5.0)
        assert cam.is_stale()
        source.plug()
        assert cam.wait_for_opens(2, timeout=HANG)
        source.push()
        assert cam.wait_for_frames(2, timeout=HANG)
        assert not cam.is_stale()
    finally:
        source.shutdown()
        cam.close()


def test_a_factory_that_raises_is_reported_not_fatal(clock: FakeClock) -> None:
    calls = []

    def broken():
        calls.append(1)
        raise RuntimeError("no V4L2 device")

    cam = ThreadedCamera(broken, clock=clock, reconnect_delay_s=0.001)
    try:
        assert cam.wait_for(lambda s: s.open_attempts >= 2, timeout=HANG)
        assert "no V4L2 device" in (cam.status().last_error or "")
        assert cam.latest() is None
    finally:
        cam.close()


def test_close_releases_the_device(source, clock: FakeClock) -> None:
    cam = make_camera(source, clock)
    source.push()
    assert cam.wait_for_frames(1, timeout=HANG)
    device = source._current
    source.shutdown()
    cam.close()
    assert device is not None and device.released


def test_opencv_factory_on_a_missing_device_is_reported(clock: FakeClock) -> None:
    from pathlib import Path

    from hardware.capture import opencv_capture_factory

    assert not Path("/dev/video99").exists()
    cam = ThreadedCamera(
        opencv_capture_factory("/dev/video99", 640, 480, 15.0), clock=clock, reconnect_delay_s=0.01
    )
    try:
        assert cam.wait_for(lambda s: s.open_attempts >= 2, timeout=HANG)
        status = cam.status()
        assert not status.connected and "does not open" in (status.last_error or "")
        assert cam.latest() is None and cam.staleness() == float("inf")
    finally:
        cam.close()
