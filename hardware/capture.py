"""The webcam: ``cv2.VideoCapture`` read by a thread into a small ring buffer of timestamped
frames, implementing :class:`hardware.interfaces.Camera`.

The capture device is made by an injected factory, so tests use a fake device that can stall
(``read`` blocks) or drop (``read`` fails, ``isOpened`` goes False). After ``max_read_failures``
failed reads in a row the device is released and the factory is called again every
``reconnect_delay_s`` until a device opens. :meth:`ThreadedCamera.staleness` grows while no frame
arrives (a stalled or unplugged camera); :meth:`ThreadedCamera.is_stale` compares it with
``stale_after_s``.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from hardware.interfaces import Frame

log = logging.getLogger(__name__)


class CaptureDevice(Protocol):
    """The part of ``cv2.VideoCapture`` the camera uses."""

    def isOpened(self) -> bool: ...  # noqa: N802 - OpenCV's name

    def read(self) -> tuple[bool, Any]: ...

    def release(self) -> None: ...


CaptureFactory = Callable[[], CaptureDevice]


def opencv_capture_factory(
    device: int | str = 0, width: int = 640, height: int = 480, fps: float = 15.0
) -> CaptureFactory:
    """Opens ``device`` with OpenCV (V4L2 on Linux), asking for the resolution and rate."""

    if isinstance(device, str) and device.strip().isdigit():
        device = int(device)  # "0" means the first camera, not a file called 0

    def open_device() -> CaptureDevice:
        import cv2

        backend = cv2.CAP_V4L2 if hasattr(cv2, "CAP_V4L2") else cv2.CAP_ANY
        cap = cv2.VideoCapture(device, backend)
        if cap.isOpened():
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
            cap.set(cv2.CAP_PROP_FPS, fps)
            cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # keep latency low where supported
        return cap

    return open_device


@dataclass(frozen=True)
class CameraStatus:
    connected: bool
    frames: int
    reconnects: int
    open_attempts: int
    staleness_s: float
    stale: bool
    last_error: str | None


class ThreadedCamera:
    """A reader thread filling a ring buffer of :class:`Frame` (stamps from ``clock``)."""

    def __init__(
        self,
        factory: CaptureFactory,
        *,
        clock: Callable[[], float] = time.monotonic,
        buffer_frames: int = 8,
        stale_after_s: float = 1.0,
        reconnect_delay_s: float = 1.0,
        max_read_failures: int = 5,
        name: str = "camera",
        start: bool = True,
    ) -> None:
        self._factory = factory
        self._clock = clock
        self.stale_after_s = stale_after_s
        self.reconnect_delay_s = reconnect_delay_s
        self.max_read_failures = max(1, max_read_failures)
        self._frames: collections.deque[Frame] = collections.deque(maxlen=buffer_frames)
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._device: CaptureDevice | None = None
        self._connected = False
        self._count = 0
        self._opens = 0
        self._attempts = 0
        self._last_error: str | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        if start:
            self._thread.start()

    # -- the Camera interface -----------------------------------------------------------------
    def frames_since(self, t: float) -> list[Frame]:
        with self._cond:
            return [f for f in self._frames if f.stamp > t]

    def latest(self) -> Frame | None:
        with self._cond:
            return self._frames[-1] if self._frames else None

    def staleness(self) -> float:
        latest = self.latest()
        return float("inf") if latest is None else max(0.0, self._clock() - latest.stamp)

    def close(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
            if self._thread.is_alive():
                # never release a device another thread is reading: the reader releases it
                # itself when read() returns
                log.warning("camera thread still blocked in read(); it releases the device")
                return
        self._release()

    # -- extras ----------------------------------------------------------------------------------
    def is_stale(self) -> bool:
        return self.staleness() > self.stale_after_s

    def status(self) -> CameraStatus:
        with self._cond:
            connected, frames, opens, attempts, err = (
                self._connected,
                self._count,
                self._opens,
                self._attempts,
                self._last_error,
            )
        staleness = self.staleness()
        return CameraStatus(
            connected=connected,
            frames=frames,
            reconnects=max(0, opens - 1),
            open_attempts=attempts,
            staleness_s=staleness,
            stale=staleness > self.stale_after_s,
            last_error=err,
        )

    def wait_for(
        self, predicate: Callable[[CameraStatus], bool], timeout: float | None = None
    ) -> bool:
        """Block until ``predicate(status())`` holds (re-checked whenever the reader thread
        changes something) or the timeout ends."""
        with self._cond:
            return self._cond.wait_for(lambda: predicate(self.status()), timeout=timeout)

    def wait_for_frames(self, count: int, timeout: float | None = None) -> bool:
        """Block until ``count`` frames in total have arrived (or the timeout ends)."""
        with self._cond:
            return (
                self._cond.wait_for(
                    lambda: self._count >= count or self._stop.is_set(), timeout=timeout
                )
                and self._count >= count
            )

    def wait_for_opens(self, count: int, timeout: float | None = None) -> bool:
        """Block until the device has been opened ``count`` times in total."""
        with self._cond:
            return (
                self._cond.wait_for(
                    lambda: self._opens >= count or self._stop.is_set(), timeout=timeout
                )
                and self._opens >= count
            )

    # -- the reader thread ---------------------------------------------------------------------
    def _set_error(self, message: str) -> None:
        with self._cond:
            if self._last_error != message:
                log.warning("camera: %s", message)
            self._last_error = message
            self._connected = False
            self._cond.notify_all()

    def _release(self) -> None:
        device, self._device = self._device, None
        if device is not None:
            try:
                device.release()
            except Exception as exc:  # a dying device may throw anything
                log.debug("camera release failed: %s", exc)

    def _open(self) -> bool:
        with self._cond:
            self._attempts += 1
        try:
            device = self._factory()
            ok = bool(device.isOpened())
        except Exception as exc:
            self._set_error(f"cannot open the camera: {exc}")
            return False
        if not ok:
            try:
                device.release()
            except Exception as exc:
                log.debug("release of an unopened camera failed: %s", exc)
            self._set_error(
                "the camera device does not open: check the USB cable, `ls /dev/video*`, and "
                "that no other program (the vendor's mjpg-streamer) holds it"
            )
            return False
        self._device = device
        with self._cond:
            self._opens += 1
            self._connected = True
            self._cond.notify_all()
        if self._opens > 1:
            log.info("camera reconnected (%d reconnects)", self._opens - 1)
        return True

    def _run(self) -> None:
        failures = 0
        while not self._stop.is_set():
            if self._device is None:
                if not self._open():
                    self._stop.wait(self.reconnect_delay_s)
                    continue
                failures = 0
            device = self._device
            if device is None:  # released by close() meanwhile
                continue
            try:
                ok, image = device.read()
            except Exception as exc:
                ok, image = False, None
                self._last_error = f"read failed: {exc}"
            if self._stop.is_set():
                break
            if ok and isinstance(image, np.ndarray) and image.size:
                failures = 0
                frame = Frame(stamp=self._clock(), image=image)
                with self._cond:
                    self._frames.append(frame)
                    self._count += 1
                    self._connected = True
                    self._cond.notify_all()
                continue
            failures += 1
            still_open = False
            try:
                still_open = bool(device.isOpened())
            except Exception as exc:
                log.debug("isOpened failed: %s", exc)
            if failures >= self.max_read_failures or not still_open:
                self._set_error("the camera stopped delivering frames: reconnecting")
                self._release()
                self._stop.wait(self.reconnect_delay_s)
        self._release()
