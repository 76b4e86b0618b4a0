"""Recording a run: an MCAP log of what the loop saw and decided, and the trajectory in TUM format.

Topics (JSON messages with JSON schemas, so Foxglove and the `mcap` CLI read them):
- ``/meta``   once: the filter's start (pose, covariance, gate, wheelbase) and the config;
- ``/step``   every step: a :class:`server.records.StepRecord`, the filter calls in order (predict
  with u, U, dt, wheelbase; update with id, z, R, sensor offset; reset with the pose; load with the
  map's text), the estimate after the step (pose, covariance, landmarks), the command, the mode;
- ``/pose``   every step: the estimated pose as ``foxglove.PoseInFrame`` (frame ``map``);
- ``/frame``  optionally: the newest camera frame as ``foxglove.CompressedImage`` (JPEG).

``picar-slam replay LOG`` re-runs the filter calls and reproduces the same estimates.

Nothing is lost but the step in progress on a kill -9 or a crash: every step is a chunk of its
own (zstd-compressed), written out to the operating system when the step is (the OS writes it
to disk even if the process dies; a power cut can lose what it has not yet written). A log cut
short (no summary at its end) is read up to the last complete step by the stream reader, which
needs no index; logs of the older shape (uncompressed 64 KiB chunks) read the same.

A write that fails (a full disk: ENOSPC) raises to the loop, which stops recording and the car;
the recorder is then broken (:attr:`Recorder.failed`) and its close only releases the files
(what was flushed before the failure reads as a cut log).
"""

from __future__ import annotations

import base64
import json
import logging
import time
from collections.abc import Callable
from contextlib import suppress
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import cv2
import numpy as np

from server.records import StepRecord
from slam.geometry import yaw_to_xyzw

log = logging.getLogger(__name__)

# a step is far smaller than this: each step's flush ends its chunk (the size is only a ceiling
# for a burst of frames)
CHUNK_SIZE = 256 * 1024
LOG_TOPICS = ("/meta", "/step")

STEP_SCHEMA = {
    "title": "picar_slam.Step",
    "type": "object",
    "properties": {
        "step": {"type": "integer"},
        "stamp": {"type": "number"},
        "ops": {"type": "array"},
        "pose": {"type": "array"},
        "pose_cov": {"type": "array"},
        "landmarks": {"type": "object"},
        "command": {"type": "array"},
        "mode": {"type": "string"},
    },
}
META_SCHEMA = {"title": "picar_slam.Meta", "type": "object"}
_VEC3 = {
    "type": "object",
    "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}},
}
_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
POSE_SCHEMA = {
    "title": "foxglove.PoseInFrame",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "pose": {
            "type": "object",
            "properties": {
                "position": _VEC3,
                "orientation": {
                    "type": "object",
                    "properties": {k: {"type": "number"} for k in "xyzw"},
                },
            },
        },
    },
}
IMAGE_SCHEMA = {
    "title": "foxglove.CompressedImage",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"},
    },
}


Opener = Callable[[Path, str], IO[Any]]  # (path, mode) -> an open file: the recorder's seam


def open_file(path: Path, mode: str) -> IO[Any]:
    """The recorder's files as the OS gives them (text in UTF-8)."""
    return open(path, mode, encoding=None if "b" in mode else "utf-8")  # noqa: SIM115


def _time(stamp: float) -> dict[str, int]:
    sec = int(stamp // 1)
    return {"sec": sec, "nsec": int(round((stamp - sec) * 1e9)) % 1_000_000_000}


class Recorder:
    """Writes ``run.mcap`` and ``trajectory.tum`` into ``directory`` (created); ``opener``
    opens them (a test's or benchmark's full disk)."""

    def __init__(
        self,
        directory: str | Path,
        meta: dict[str, Any],
        frames: bool = False,
        opener: Opener = open_file,
    ) -> None:
        from mcap.writer import CompressionType, Writer

        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.path = self.directory / "run.mcap"
        self.failed: OSError | None = None  # the write that broke the log, if one did
        self._fh = opener(self.path, "wb")  # closed in close()
        self._writer = Writer(self._fh, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="picar-slam")
        self._channels: dict[str, int] = {}
        for topic, schema in (
            ("/meta", META_SCHEMA),
            ("/step", STEP_SCHEMA),
            ("/pose", POSE_SCHEMA),
            ("/frame", IMAGE_SCHEMA),
        ):
            sid = self._writer.register_schema(
                str(schema["title"]), "jsonschema", json.dumps(schema).encode()
            )
            self._channels[topic] = self._writer.register_channel(topic, "json", sid)
        self._tum = opener(self.directory / "trajectory.tum", "w")
        self.frames = frames
        self._closed = False
        self._add("/meta", meta, time.time())
        self._flush()

    def _flush(self) -> None:
        """The chunk so far out to the OS: a kill -9 after this loses none of it."""
        self._writer.flush()
        self._tum.flush()

    def _add(self, topic: str, msg: dict[str, Any], stamp: float) -> None:
        ns = int(stamp * 1e9)
        self._writer.add_message(self._channels[topic], ns, json.dumps(msg).encode(), ns)

    def write_step(self, record: StepRecord) -> None:
        """The step and its pose, flushed to the OS (OSError, e.g. a full disk: the log is
        broken from here on)."""
        if self._closed or self.failed is not None:
            return
        try:
            self._write_step(record)
        except OSError as exc:
            self.failed = exc
            raise

    def _write_step(self, record: StepRecord) -> None:
        stamp = record.stamp
        self._add("/step", record.to_json(), stamp)
        x, y, th = record.pose
        q = yaw_to_xyzw(th)
        self._add(
            "/pose",
            {
                "timestamp": _time(stamp),
                "frame_id": "map",
                "pose": {
                    "position": {"x": x, "y": y, "z": 0.0},
                    "orientation": dict(zip("xyzw", map(float, q))),
                },
            },
            stamp,
        )
        self._tum.write(
            f"{stamp:.6f} {x:.6f} {y:.6f} 0 {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n"
        )
        self._flush()  # the step's frame (written before it) goes out with it

    def write_frame(self, stamp: float, image: np.ndarray) -> None:
        if self._closed or self.failed is not None or not self.frames:
            return
        ok, jpg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 80])
        if ok:
            data = base64.b64encode(jpg.tobytes()).decode()
            msg = {"timestamp": _time(stamp), "frame_id": "camera", "data": data, "format": "jpeg"}
            try:  # a burst of frames may fill a chunk: written out here
                self._add("/frame", msg, stamp)
            except OSError as exc:
                self.failed = exc
                raise

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self.failed is not None:  # the log ends at its last flushed step (a cut log)
            for fh in (self._fh, self._tum):
                with suppress(OSError):  # what is still buffered has nowhere to go
                    fh.close()
            log.warning("recording in %s ended early: %s", self.directory, self.failed)
            return
        try:
            self._writer.finish()
        finally:
            self._fh.close()
            self._tum.close()
        log.info("recording written to %s", self.directory)


@dataclass(frozen=True)
class RecordedLog:
    """What a log holds: the ``/meta`` message, the complete steps in order, and, when the log
    was cut short (a kill, a crash, a full disk), where and why its reading stopped."""

    meta: dict[str, Any]
    steps: list[StepRecord]
    cut: str | None = None


def read_log(path: str | Path) -> tuple[dict[str, Any], list[StepRecord]]:
    """The ``/meta`` message and the ``/step`` records of a log, in order (ValueError names a
    bad record; a log cut short gives its steps up to the cut)."""
    log_ = read_recording(path)
    return log_.meta, log_.steps


def read_recording(path: str | Path) -> RecordedLog:
    """The log at ``path`` (a run directory or its ``run.mcap``), also when cut short."""
    p = Path(path)
    if p.is_dir():
        p = p / "run.mcap"
    with open(p, "rb") as fh:
        raw, cut = _messages(fh, p)
    meta: dict[str, Any] | None = None
    steps: list[StepRecord] = []
    try:
        for topic, data in raw:
            msg = json.loads(data)
            if topic == "/meta":
                meta = msg
            else:
                steps.append(StepRecord.from_json(msg))
    except ValueError as exc:
        raise ValueError(f"{p}: {exc}") from exc
    if meta is None:
        why = f" (the log was cut: {cut})" if cut else ""
        raise ValueError(f"{p}: no /meta message; not a picar-slam log{why}")
    return RecordedLog(meta, steps, cut)


def _messages(fh: Any, p: Path) -> tuple[list[tuple[str, bytes]], str | None]:
    """The ``/meta`` and ``/step`` messages of complete chunks, in order, and why the reading
    stopped early (None: the log ends with its footer)."""
    from mcap.exceptions import InvalidMagic
    from mcap.records import Channel, Footer, Message
    from mcap.stream_reader import StreamReader

    topics: dict[int, str] = {}
    out: list[tuple[str, bytes]] = []
    reader = StreamReader(fh, validate_crcs=True)  # a torn chunk fails its CRC: the cut
    try:
        for record in reader.records:
            if isinstance(record, Channel):
                topics[record.id] = record.topic
            elif isinstance(record, Message) and topics.get(record.channel_id) in LOG_TOPICS:
                out.append((topics[record.channel_id], record.data))
            elif isinstance(record, Footer):
                return out, None
    except InvalidMagic as exc:
        if fh.tell() <= len(b"\x89MCAP0\r\n"):
            raise ValueError(f"{p}: not a picar-slam MCAP log ({exc})") from exc
        return out, f"at byte {fh.tell()}: {exc}"
    except Exception as exc:  # noqa: BLE001 - whatever a torn record raises (EOF, struct,
        # CRC, zstd): the log ends there, and everything before it stands
        return out, f"at byte {fh.tell()} ({type(exc).__name__}: {exc})"
    return out, f"at byte {fh.tell()} (the file ends without its footer)"
