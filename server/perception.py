"""Perception stage of the loop: from the car's camera (or the simulator's direct sensor) to
this step's observations, plus what the dashboard shows of it (the newest frame, tags drawn)."""

from __future__ import annotations

import ctypes
import dataclasses
import logging
import math
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import suppress
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol, TypeVar, runtime_checkable

import cv2
import numpy as np
from numpy.typing import NDArray

from common.errors import PicarSlamError
from hardware.interfaces import Camera
from vision.budget import spread
from vision.camera import CameraModel
from vision.detection import Detection
from vision.mounting import CameraMounting
from vision.observation import Observation
from vision.registry import LandmarkRegistry
from vision.sensor import LandmarkSensor, SensorConfig, SensorStep

if TYPE_CHECKING:  # the simulator's types (imported where a simulated camera is used)
    from hardware.sim.camera import FrameRecipe, SimRenderer

log = logging.getLogger(__name__)
_T = TypeVar("_T")

WORKER_START_S = 120.0  # the most the first vision worker may take to start (imports, renderer)
CLOSE_GRACE_S = 2.0  # on close, how long the worker may take to finish before it is killed
PARENT_POLL_S = 0.25  # how often a vision worker checks that the service is still its parent
HEARTBEAT_S = 0.05  # how often a vision worker's heartbeat thread says it is alive
HEARTBEAT_THREAD = "picar-heartbeat"  # its name in /proc (at most 15 bytes)
HEARTBEAT_TIMEOUT_S = 0.3  # a worker silent this long is hung (stopped, starved) or dead
_PR_SET_PDEATHSIG = 1  # prctl(2): the signal a child gets when its parent (thread) exits
_PR_SET_NAME = 15  # prctl(2): the calling thread's name


FAULT_PREFIX = "perception: "  # how the faults and notices of the vision worker begin


class PerceptionFault(PicarSlamError, RuntimeError):
    """The vision worker missed its deadline or died; the message is for the dashboard."""


def worker_fault(why: str) -> str:
    """The dashboard's message for a vision worker that was found hung or dead."""
    return f"{FAULT_PREFIX}{why}; it was stopped and a new one is starting"


class _Beat(Protocol):
    """A shared double (``multiprocessing.RawValue('d')``): the worker's last heartbeat."""

    value: float


@dataclass(frozen=True)
class Perceived:
    """One step's perception result."""

    observations: list[Observation]
    frames_used: int = 0
    foreign_codes: int = 0
    newest_stamp: float | None = None
    image: NDArray[np.uint8] | None = None
    detections: Sequence[Detection] = field(default_factory=tuple)  # the newest frame's tags
    # bounded perception (the loop issue): how the step's frames were spent and what it cost
    frames_decoded: int = 0  # frames given a full-frame decode
    frames_tracked: int = 0  # frames where only the known tags were followed in small regions
    cpu_ms: float = 0.0  # CPU time the vision pipeline spent on this step
    budget_ms: float | None = None  # its per-step CPU budget (None: unbounded)
    degraded: str | None = None  # why fewer frames than configured were used, if so
    at_minimum: bool = False  # already down to the fewest frames a robust fusion needs
    elapsed_ms: float = 0.0  # the time the step's frames took where they were processed
    # (what the budget is measured on: on a busy or slow core more than cpu_ms)
    notice: str | None = None  # e.g. the first result of a restarted vision worker says so


class Perception(Protocol):
    def perceive(
        self, since: float, pan: float, tilt: float, deadline_s: float | None = None
    ) -> Perceived:
        """This step's observations; ``deadline_s``: the most a worker may take to answer
        (PerceptionFault when it does not, or is dead: the worker is replaced)."""
        ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class SensorSetup:
    """What it takes to build a LandmarkSensor (picklable, for the perception process)."""

    camera: CameraModel
    mounting: CameraMounting
    registry: LandmarkRegistry
    config: SensorConfig

    def build(self) -> LandmarkSensor:
        return LandmarkSensor(self.camera, self.mounting, self.registry, self.config)


@dataclass(frozen=True)
class _GrayFrame:
    stamp: float
    image: NDArray[np.uint8]


@runtime_checkable
class RenderedCamera(Protocol):
    """A camera whose frames can be rendered anywhere from recipes (the simulated camera)."""

    renderer: SimRenderer

    def recipes_since(self, t: float) -> list[FrameRecipe]: ...


@dataclass(frozen=True)
class _Result:
    """What the pipeline gives back for one step (from the perception process, pickled)."""

    step: SensorStep
    image: NDArray[np.uint8] | None = None  # the newest frame used, in colour (rendered frames)


class CameraPerception:
    """Frames since the last step -> the vision pipeline -> fused observations.

    ``in_process=False`` (the service's default) runs the pipeline in a child process: the
    decoders hold the interpreter lock for tens of milliseconds at a time, which in a thread
    delays the API and the loop's next deadline. A real camera's frames go over as grey
    images (a third of the bytes; the newest colour frame stays here for the dashboard). The
    simulated camera's frames are not rendered here at all: their recipes (stamp, true pose,
    pan/tilt) go over, the process renders the frames the sensor uses (its renderer built once)
    and sends back the newest one in colour, once per step. In a thread (``in_process``) the
    same lazy rendering applies.

    At most ``frames_per_step`` frames, spread over the step, are handed to the sensor, which
    may use fewer within its budget (``SensorConfig.budget_ms``).
    """

    def __init__(
        self,
        camera: Camera,
        setup: SensorSetup,
        frames_per_step: int,
        in_process: bool = True,
        heartbeat_timeout_s: float = HEARTBEAT_TIMEOUT_S,
    ) -> None:
        self.camera = camera
        self.frames_per_step = frames_per_step
        self._sim = camera if isinstance(camera, RenderedCamera) else None
        self._renderer = self._sim.renderer if self._sim is not None else None
        self._setup = setup
        self._sensor: LandmarkSensor | None = None
        self._pool: ProcessPoolExecutor | None = None
        self._beat: _Beat | None = None  # the current worker's heartbeat (time.monotonic)
        self._beat_tids: dict[int, int | None] = {}  # worker pid -> its heartbeat thread's id
        self._killed: ProcessPoolExecutor | None = None  # a pool the supervisor's watch killed
        self._killed_why = ""
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self._starting: Future[bool] | None = None  # a new worker's start, until it is ready
        self._why: str | None = None  # why the last worker was replaced
        self._notice: str | None = None  # said once by the first result of a new worker
        self.restarts = 0
        if in_process:
            self._sensor = setup.build()
        else:
            self._pool = self._new_pool()
            # start it now, not mid-step (the worker's parent is this thread: see _worker_init)
            self._pool.submit(_worker_ready).result(timeout=WORKER_START_S)

    @property
    def worker_pids(self) -> list[int]:
        """The vision worker's process id (none in a thread)."""
        pool = self._pool
        return list(pool._processes or ()) if pool is not None else []  # noqa: SLF001

    def heartbeat_thread(self, pid: int) -> int | None:
        """The thread id of worker ``pid``'s heartbeat thread (:func:`heartbeat_tid`), looked
        up once it is found (the CPU watch asks every tick)."""
        if self._beat_tids.get(pid) is None:
            self._beat_tids = {pid: heartbeat_tid(pid)}  # one worker at a time: drop the old
        return self._beat_tids[pid]

    def perceive(
        self, since: float, pan: float, tilt: float, deadline_s: float | None = None
    ) -> Perceived:
        if self._sim is not None and self._renderer is not None:
            recipes = self._sim.recipes_since(since)
            if not recipes:
                return Perceived([])
            newest_stamp = recipes[-1].stamp
            recipes = [recipes[i] for i in spread(len(recipes), self.frames_per_step)]
            if self._pool is not None:
                result = self._call(deadline_s, _worker_render, recipes, pan, tilt)
            else:
                assert self._sensor is not None
                result = _render_and_process(self._sensor, self._renderer, recipes, pan, tilt)
            return self._told(_perceived(result.step, newest_stamp, result.image))
        frames = self.camera.frames_since(since)
        if not frames:
            return Perceived([])
        newest = frames[-1]
        frames = [frames[i] for i in spread(len(frames), self.frames_per_step)]
        if self._pool is not None:
            gray = [_GrayFrame(f.stamp, _to_gray(f.image)) for f in frames]
            step = self._call(deadline_s, _worker_process, gray, pan, tilt)
        else:
            assert self._sensor is not None
            step = self._sensor.process(frames, pan, tilt)
        return self._told(_perceived(step, newest.stamp, newest.image))

    def _call(self, deadline_s: float | None, fn: Callable[..., _T], *args: object) -> _T:
        """``fn(*args)`` in the worker, answered within ``deadline_s``; else the worker is
        killed, a new one started (not waited for) and PerceptionFault says so."""
        self._check_started()
        pool = self._pool
        assert pool is not None
        try:
            return pool.submit(fn, *args).result(timeout=deadline_s)
        except TimeoutError:
            why = f"the vision worker did not answer within {deadline_s:.2f} s"
        except BrokenProcessPool:
            why = self._killed_why if self._killed is pool else "the vision worker died"
        self._restart(why)
        raise PerceptionFault(worker_fault(why))

    def watch(self) -> str | None:
        """The supervisor's look at the worker (any thread, every tick): a worker whose
        heartbeat is older than ``heartbeat_timeout_s`` (stopped, starved or dead) is killed at
        once (the next step replaces it) and the fault returned, once per worker."""
        pool, beat = self._pool, self._beat
        if pool is None or beat is None or self._starting is not None or self._killed is pool:
            return None
        silent = time.monotonic() - beat.value
        if silent <= self.heartbeat_timeout_s:
            return None
        pids = self.worker_pids
        state = _process_state(pids[0]) if pids else None
        if state == "R":  # running: a decode that holds the GIL silences the beat; the call's
            return None  # deadline judges a busy worker, this watch a stopped or dead one
        beat_tid = self.heartbeat_thread(pids[0]) if pids and state is not None else None
        if beat_tid is not None and _process_state(pids[0], beat_tid) == "R":
            return None  # the beat waits for a CPU: starved, not hung (the CPU watch holds)
        what = {"T": "is stopped", "t": "is stopped", "Z": "died", None: "died"}.get(state, "hangs")
        why = f"the vision worker {what} (no heartbeat for {silent:.2f} s)"
        self._killed, self._killed_why = pool, why
        for pid in pids:
            with suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)  # its future fails now: the step restarts it
        log.error("perception: %s; killed", why)
        return worker_fault(why)

    def _check_started(self) -> None:
        """PerceptionFault while a new worker is still starting (the step does not wait)."""
        starting = self._starting
        if starting is None:
            return
        if not starting.done():
            raise PerceptionFault(
                f"{FAULT_PREFIX}{self._why}; a new vision worker is starting, not ready yet"
            )
        self._starting = None
        try:
            starting.result()
        except Exception as exc:  # the new worker failed to start: try once more next step
            self._restart(f"a new vision worker failed to start ({type(exc).__name__})")
            raise PerceptionFault(f"{FAULT_PREFIX}{self._why}; trying again") from exc
        self._notice = (
            f"{FAULT_PREFIX}a new vision worker is running (pid {self.worker_pids[0]}; "
            f"the last one was replaced: {self._why})"
        )
        log.warning("%s", self._notice)

    def _told(self, perceived: Perceived) -> Perceived:
        if self._notice is None:
            return perceived
        notice, self._notice = self._notice, None
        return dataclasses.replace(perceived, notice=notice)

    def _new_pool(self) -> ProcessPoolExecutor:
        context = multiprocessing.get_context("spawn")
        # +inf until the worker's first beat (its start is watched by _check_started)
        beat: _Beat = context.RawValue("d", math.inf)
        pool = ProcessPoolExecutor(
            max_workers=1,
            mp_context=context,
            initializer=_worker_init,
            initargs=(self._setup, self._renderer, os.getpid(), beat),
        )
        self._beat = beat
        return pool

    def _restart(self, why: str) -> None:
        """Kill the worker (hung or dead) and start a new one without waiting for it."""
        log.error("perception: %s; replacing the vision worker", why)
        self._kill_pool()
        self._why = why
        self.restarts += 1
        self._pool = self._new_pool()
        self._starting = self._pool.submit(_worker_ready)

    def _kill_pool(self, grace_s: float = 0.0) -> None:
        """End the worker: asked to finish, killed (SIGKILL: also a stopped or spinning one)
        if it has not within ``grace_s``."""
        pool, self._pool = self._pool, None
        if pool is None:
            return
        processes = list(pool._processes.values())  # noqa: SLF001 - no public way to kill them
        results = getattr(pool, "_result_queue", None)  # shutdown() forgets it
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in processes:
            proc.join(timeout=grace_s)
            if proc.is_alive():
                proc.kill()
                proc.join(timeout=1.0)
        _unblock_results(results)

    def close(self) -> None:
        self._starting = None
        self._kill_pool(grace_s=CLOSE_GRACE_S)


def _unblock_results(queue: object) -> None:
    """Close this process's write end of a dead pool's result pipe (``queue``: the pool's
    result queue, taken before its shutdown). A worker killed while it
    sent a result leaves half a message there, and the pool's manager thread would wait for the
    rest for ever (the parent holds a write end too, so no end of file comes): a leaked thread
    that also keeps the service from exiting. With the end closed, its read ends (EOF) and the
    thread with it."""
    writer = getattr(queue, "_writer", None)
    if writer is not None:
        with suppress(OSError):
            writer.close()


def _perceived(step: SensorStep, newest_stamp: float, image: NDArray[np.uint8] | None) -> Perceived:
    return Perceived(
        observations=list(step.observations),
        frames_used=int(step.frames_used),
        foreign_codes=int(step.foreign_codes),
        newest_stamp=newest_stamp,
        image=image,
        detections=tuple(step.detections),
        frames_decoded=step.frames_decoded,
        frames_tracked=step.frames_tracked,
        cpu_ms=step.cpu_ms,
        budget_ms=step.budget_ms,
        degraded=step.degraded,
        at_minimum=step.at_minimum,
        elapsed_ms=step.elapsed_ms,
    )


def _to_gray(image: NDArray[np.uint8]) -> NDArray[np.uint8]:
    if image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.uint8:
        return np.asarray(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), np.uint8)
    return image  # odd frames go over as they are: the sensor says what is wrong with them


def _render_and_process(
    sensor: LandmarkSensor,
    renderer: SimRenderer,
    recipes: list[FrameRecipe],
    pan: float,
    tilt: float,
) -> _Result:
    """The sensor on lazily rendered frames (all but the newest grey: the sensor reads grey);
    the newest frame it used comes back in colour."""
    from hardware.sim.camera import RecipeFrame, grey_but_newest  # noqa: PLC0415 - simulated car

    greys = grey_but_newest(len(recipes))
    frames = [RecipeFrame(r, renderer, grey) for r, grey in zip(recipes, greys, strict=True)]
    step = sensor.process(frames, pan, tilt)
    used = [f for f in frames if f.rendered and f.stamp == step.newest_stamp]
    image = used[0].colour_image() if used else None
    return _Result(step, image)


# The perception process's own sensor (and the simulated camera's renderer): one per child
# process, set by its initializer.
_WORKER_SENSOR: list[LandmarkSensor] = []
_WORKER_RENDERER: list[SimRenderer] = []


def _worker_init(
    setup: SensorSetup, renderer: SimRenderer | None, parent: int, beat: _Beat
) -> None:
    _die_with_parent(parent)
    _start_heartbeat(beat)
    _warm_up(setup, renderer)
    _WORKER_SENSOR.append(setup.build())
    if renderer is not None:
        _WORKER_RENDERER.append(renderer)


def _warm_up(setup: SensorSetup, renderer: SimRenderer | None) -> None:
    """One frame through a throwaway sensor (and the renderer: a grey frame and a colour one,
    each with caches of its own), so that the first step's one-off costs (decoder set-up, the
    renderer's caches: a few times a step's time) are paid before the worker counts as ready,
    not against the step's deadline. The worker's own sensor starts fresh (no tracks from
    these frames)."""
    if renderer is not None:
        from hardware.sim.camera import FrameRecipe  # noqa: PLC0415 - only for the simulated car

        recipes = [FrameRecipe(k, 0.025 * k, np.zeros(3), 0.0, 0.0) for k in (0, 1)]
        _render_and_process(setup.build(), renderer, recipes, 0.0, 0.0)
        return
    blank = np.zeros((setup.camera.height, setup.camera.width), np.uint8)
    setup.build().process([_GrayFrame(0.0, blank)], 0.0, 0.0)


def _die_with_parent(parent: int) -> None:
    """End this worker when the service (pid ``parent``) ends, also by kill -9: on Linux the
    kernel sends SIGKILL when the parent exits (PR_SET_PDEATHSIG; it fires on the exit of the
    parent's *thread* that started this process, so the pool is started from a thread that
    lives as long as the perception); everywhere, a thread checks the parent pid (a parent
    that died before the prctl call, or no prctl)."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):  # pragma: no cover - a libc without prctl
            log.warning("perception worker: prctl unavailable; watching the parent pid only")

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL_S)
        os._exit(1)  # the service is gone: nothing here is worth finishing

    if os.getppid() != parent:
        os._exit(1)
    threading.Thread(target=watch, name="picar-parent-watch", daemon=True).start()


def _start_heartbeat(beat: _Beat) -> None:
    """A thread that writes the time into ``beat`` every HEARTBEAT_S: a worker stopped (SIGSTOP),
    starved of CPU or dead falls silent, also in the middle of a step."""

    def run() -> None:
        _name_thread(HEARTBEAT_THREAD)
        while True:
            beat.value = time.monotonic()  # CLOCK_MONOTONIC: the same clock in every process
            time.sleep(HEARTBEAT_S)

    threading.Thread(target=run, name="picar-heartbeat", daemon=True).start()


def _name_thread(name: str) -> None:
    """This thread's name as the kernel shows it (``/proc/PID/task/TID/comm``; Linux), so the
    service can find it (:func:`heartbeat_tid`)."""
    if sys.platform.startswith("linux"):
        with suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_NAME, name.encode()[:15], 0, 0, 0)


def heartbeat_tid(pid: int) -> int | None:
    """The thread id of vision worker ``pid``'s heartbeat thread (None: not found)."""
    with suppress(OSError):
        for tid in os.listdir(f"/proc/{pid}/task"):
            with suppress(OSError), open(f"/proc/{pid}/task/{tid}/comm", encoding="ascii") as fh:
                if fh.read().strip() == HEARTBEAT_THREAD:
                    return int(tid)
    return None


def _process_state(pid: int, tid: int | None = None) -> str | None:
    """The state letter of process ``pid`` (or its thread ``tid``) from /proc (R, S, T stopped,
    Z zombie...); None when it is gone or there is no /proc."""
    path = f"/proc/{pid}/stat" if tid is None else f"/proc/{pid}/task/{tid}/stat"
    try:
        with open(path, encoding="ascii") as fh:
            return fh.read().rsplit(")", 1)[-1].split()[0]
    except (OSError, IndexError):
        return None


def _worker_ready() -> bool:
    return bool(_WORKER_SENSOR)


def _worker_process(frames: list[_GrayFrame], pan: float, tilt: float) -> SensorStep:
    return _WORKER_SENSOR[0].process(frames, pan, tilt)


def _worker_render(recipes: list[FrameRecipe], pan: float, tilt: float) -> _Result:
    return _render_and_process(_WORKER_SENSOR[0], _WORKER_RENDERER[0], recipes, pan, tilt)


class DirectPerception:
    """The simulator's cheap range-bearing sensor (no images): ``observe(t)`` per step."""

    def __init__(self, observe: Callable[[float], list[Observation]], now: Callable[[], float]):
        self._observe = observe
        self._now = now

    def perceive(
        self, since: float, pan: float, tilt: float, deadline_s: float | None = None
    ) -> Perceived:
        t = self._now()
        return Perceived(self._observe(t), newest_stamp=t)

    def close(self) -> None:
        pass
