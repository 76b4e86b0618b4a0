"""The real-time shell of the robot core: deadlines, the worker thread, perception, actuation,
the watchdog and publishing. Every period: perception -> :meth:`RobotCore.step` (estimation and
navigation, plain Python in :mod:`server.core`) -> actuation -> publish and record.

The CPU work of a step runs in one worker thread, so the API and the view stay responsive; the
asyncio task only keeps time. Deadlines are absolute (``start + k * period``), so the loop never
drifts; a step that ends after the next deadline is an overrun, counted, and the missed deadlines
are skipped rather than run late in a burst.

Safety: :meth:`ControlLoop.stop` stops the motors at once from any thread, and a command computed
before a stop is never applied after it (a stop epoch is checked under the drive lock). Any
failure in a step (drive fault, estimator error, stale camera, a log that cannot be written, an
overrun streak with perception at its minimum) stops the motors and puts the loop in a fault
state with the reason; only :meth:`clear_fault` leaves it. The vision worker answers each step
within a deadline (one period): a hung or dead worker stops the motors in that step, is killed
and replaced (the step never waits for the new one), and the fault says when the new worker runs.

In real time a supervisor (:mod:`server.supervisor`) watches from a thread of its own, every
20 ms: each stage of a step (perception, core, actuation, publish) runs under a deadline, and the
vision worker's heartbeat, the camera's staleness, the drive's fault and the CPU (a starved
thread) are looked at between steps too; what it finds stops the motors at once, from outside
the stage, with the reason shown (a stage that holds the loop's lock takes the fault up when it
gets back, and cannot apply its command).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from hardware.interfaces import Car, DriveFault
from navigation.command import DriveCommand
from navigation.guard import GuardVerdict
from navigation.path import Path
from server.core import (
    MAX_ACTUATION_DELAY_S,
    ClearFault,
    Control,
    CoreSettings,
    EnterFault,
    LoadMap,
    LoopFaultError,
    ManualDrive,
    Request,
    ResetMap,
    RobotCore,
    StartCircle,
    StartRoute,
    StateExtras,
    StepInputs,
    Stop,
)
from server.health import LoopHealth, StepTiming
from server.manual import DeadManTimer
from server.mapfile import map_json
from server.navigator import Navigator
from server.perception import (
    FAULT_PREFIX,
    Perceived,
    Perception,
    PerceptionFault,
)
from server.records import FilterRecord, StepRecord
from server.starvation import LATE_TICK_S, StarvationWatch, Watched, run_state
from server.state import GoalPose, LoopState, Truth
from server.supervisor import STAGE_GRACE_S, Supervisor, Watch
from slam.ekf import EkfSlam

__all__ = ["ControlLoop", "LoopFaultError", "LoopSettings", "Publisher", "StepRecorder"]

DRIVE_PREFIX = "drive: "  # how the drive's faults begin

log = logging.getLogger(__name__)


class Publisher(Protocol):
    def publish(self, state: LoopState) -> None: ...


class StepRecorder(Protocol):
    def write_step(self, record: StepRecord) -> None: ...

    def write_frame(self, stamp: float, image: np.ndarray) -> None: ...


@runtime_checkable
class WatchedPerception(Protocol):
    """A perception whose worker the supervisor can look at every tick (see
    :meth:`server.perception.CameraPerception.watch`)."""

    def watch(self) -> str | None: ...

    @property
    def worker_pids(self) -> list[int]: ...

    def heartbeat_thread(self, pid: int) -> int | None: ...


# On a simulated clock that is not real time (tests, offline runs) a step has no wall-clock
# deadline; a vision worker that takes this long to answer is hung all the same.
OFFLINE_PERCEPTION_DEADLINE_S = 30.0
# how long the supervisor waits for the loop's lock to show a fault it found; a step holding it
# longer (a hung core stage) takes the fault up when it gets back, and the fault is published
# at once from the last state
SUPERVISOR_LOCK_WAIT_S = 0.05


@dataclass(frozen=True)
class LoopSettings:
    """The shell's watchdog and deadlines and the core's settings (period, noise, gate, overrun
    rule). ``perception_deadline_s``: the most the vision worker may take to answer a step
    (default: one period) before the motors are stopped and the worker is replaced;
    ``stage_deadline_s``: the most each of the core, actuation and publish stages may take
    (default: one period) before the supervisor stops the motors."""

    camera_stale_s: float = 0.3
    watch_camera: bool = True
    perception_deadline_s: float | None = None
    stage_deadline_s: float | None = None
    core: CoreSettings = field(default_factory=CoreSettings)

    @property
    def period_s(self) -> float:
        return self.core.period_s

    def perception_deadline(self, real_time: bool) -> float:
        if not real_time:
            return OFFLINE_PERCEPTION_DEADLINE_S
        return self.perception_deadline_s or self.period_s

    def stage_deadlines(self, real_time: bool) -> dict[str, float]:
        """Each stage's deadline for the supervisor (perception's with a grace over the worker's
        own, so that the worker's timeout acts first)."""
        stage = self.stage_deadline_s or self.period_s
        perception = self.perception_deadline(real_time) + STAGE_GRACE_S
        return {"perception": perception, "core": stage, "actuation": stage, "publish": stage}

    @property
    def gate_chi2(self) -> float:
        return self.core.gate_chi2


class ControlLoop:
    """Runs the robot core in real time; the API talks to it through its methods."""

    def __init__(
        self,
        car: Car,
        perception: Perception,
        navigator: Navigator,
        settings: LoopSettings,
        initial_pose: Sequence[float] = (0.0, 0.0, 0.0),
        surveyed: dict[int, np.ndarray] | None = None,
        publishers: Sequence[Publisher] = (),
        recorder: StepRecorder | None = None,
    ) -> None:
        self.car = car
        self.perception = perception
        self.settings = settings
        self.publishers = list(publishers)
        self.recorder = recorder
        self.health = LoopHealth(period_s=settings.period_s)
        self._lock = threading.RLock()
        self._drive_lock = threading.Lock()
        self._stop_epoch = 0
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="picar-step")
        self._dead_man = DeadManTimer(self._manual_expired)
        self._running = False
        t0 = car.clock.now()
        self.core = RobotCore(
            navigator,
            settings.core,
            car.geometry.wheelbase,
            initial_pose=initial_pose,
            t0=t0,
            surveyed=surveyed,
            simulated=car.simulated,
        )
        self._started_at = t0
        self._real_time = bool(getattr(car.clock, "realtime", True))
        self._deadline_s = settings.perception_deadline(self._real_time)
        self._pending_fault: str | None = None  # found by the supervisor while a step held the lock
        self._step_tid: int | None = None  # the step thread's id (for the CPU starvation watch)
        watches: list[Watch] = [self._watch_camera, self._watch_drive]
        # the supervisor asks for these every tick: the protocol check and the pid once here
        self._watched = perception if isinstance(perception, WatchedPerception) else None
        self._pid = os.getpid()
        if self._watched is not None:
            watches.insert(0, self._watched.watch)
        # a starved loop thread holds the car (motors stopped) until the CPU is free again
        self._cpu_hold: str | None = None
        self._due: float | None = None  # the next step's deadline while the loop sleeps to it
        self._starvation = StarvationWatch(
            self._threads_to_watch,
            hold=self._hold_for_cpu,
            late_s=self._late_s,
            tick_limit_s=LATE_TICK_S,
            runnable=run_state,
        )
        watches.append(self._starvation)
        self.supervisor = Supervisor(
            settings.stage_deadlines(self._real_time), self._supervised_fault, watches
        )
        self._frames_since = t0
        self._applied: Control = (0.0, 0.0)
        # (clock time, (speed, steering)) whenever the applied control changes: the prediction
        # integrates exactly what the motors got, also when a stop came between two steps
        self._controls: list[tuple[float, Control]] = [(t0, (0.0, 0.0))]
        self.last_perceived: Perceived = Perceived([])
        self.latest: LoopState = self._build_state((0.0, 0.0))

    # -- what the core owns, for readers ---------------------------------------------------------
    @property
    def navigator(self) -> Navigator:
        return self.core.navigator

    @property
    def ekf(self) -> EkfSlam:
        return self.core.ekf

    @property
    def fault(self) -> str | None:
        return self.core.fault or self._pending_fault

    @property
    def message(self) -> str | None:
        return self.core.message

    # -- actions (any thread) -------------------------------------------------------------------
    def stop(self, reason: str | None = None) -> None:
        """Stop the motors now and go idle. Always accepted, also in fault."""
        self._stop_motors()
        self._request(Stop(reason or "stopped"))
        self._stop_motors()  # a manual command driven between the two is stopped too

    def start_circle(self) -> None:
        self._request(StartCircle())

    def drive(self, command: DriveCommand) -> GuardVerdict:
        """Manual drive: ``command`` (within the manual limits) drives the car at once, through
        the collision guard, for the dead-man lifetime; a newer one replaces it, and the car
        stops when none comes (:mod:`server.manual`). LoopFaultError in fault. Answers the
        guard's verdict (the command the motors got)."""
        now = self.car.clock.now()
        held = self._cpu_hold
        if held is not None:
            raise LoopFaultError(f"the car is held: {held}")
        with self._lock:
            entering = self.navigator.mode != "manual"
            self.core.apply(ManualDrive(command, now))
            with self._drive_lock:
                controls = tuple(self._controls)
            verdict = self.core.manual_verdict(now, controls)
            try:
                with self._drive_lock:
                    self._stop_epoch += 1  # a step computed before this command keeps off it
                    u = verdict.command
                    state = self.car.drive.apply(u.speed, u.steering)
                    self._set_applied((state.speed, state.steering))
            except DriveFault as exc:
                self._enter_fault(f"{DRIVE_PREFIX}{exc}")  # counted there, once
                raise LoopFaultError(f"{DRIVE_PREFIX}{exc} (the motors are stopped)") from exc
        self._dead_man.arm()
        if entering:
            self._republish()
        return verdict

    def _manual_expired(self) -> None:
        """The dead-man timer: the car stops when its manual command expired (car's clock)."""
        with self._lock:
            if not self.core.expire_manual(self.car.clock.now()):
                return
            self._stop_motors()
        self._republish()

    def plan_route(self, goals: Sequence[GoalPose], planner: str | None) -> list[Path]:
        """Plan a route from the current estimate without starting it (NoPathError if none).

        Only the snapshot is taken under the lock: planning itself never holds up a step.
        """
        with self._lock:
            pose, view = self.core.plan_view()
        chosen = planner or self.navigator.default_planner
        return self.navigator.plan_route(pose, goals, chosen, view)

    def start_route(self, goals: Sequence[GoalPose], planner: str | None) -> list[Path]:
        """Plan a route and start driving it; answers the legs' paths."""
        with self._lock:
            self.core.refuse_in_fault()
        chosen = planner or self.navigator.default_planner
        legs = self.plan_route(goals, chosen)
        # the core refuses again if a fault came while planning
        self._request(StartRoute(tuple(goals), chosen, tuple(legs)))
        return legs

    def map_json(self) -> str:
        """The current map as the text of a map file (full covariance)."""
        with self._lock:
            return map_json(self.core.ekf)

    def cancel_route(self) -> None:
        self.stop("route cancelled")

    def clear_fault(self) -> None:
        with self._lock:
            self.health.overrun_streak = 0
            self._pending_fault = None
        self._request(ClearFault())

    def reset_map(self) -> None:
        """Forget the landmarks; the map frame stays where it is (the car keeps its pose)."""
        self._stop_motors()
        self._request(ResetMap())

    def replace_filter(self, ekf: EkfSlam, message: str) -> None:
        """Install a filter (e.g. from a saved map); the car goes idle first. The filter is
        installed through its map file's text, as the log records it (so a replay is exact)."""
        self._stop_motors()
        self._request(LoadMap(map_json(ekf), message))

    def _request(self, request: Request) -> None:
        """Carry a request out in the core now (LoopFaultError if refused), then republish."""
        with self._lock:
            self.core.apply(request)
        self._republish()

    def _stop_motors(self, wait_s: float = -1.0) -> None:
        """Motors off; a command computed before this is never applied. ``wait_s``: the most to
        wait for the drive lock (negative: as long as it takes); without it (a drive call that
        hangs) the stop is sent all the same and the step's command refused by the epoch."""
        got = self._drive_lock.acquire(timeout=wait_s)
        try:
            self._stop_epoch += 1
            self.car.drive.stop()
            if got:
                self._set_applied((0.0, 0.0))
        finally:
            if got:
                self._drive_lock.release()

    def _enter_fault(self, reason: str) -> None:
        log.error("fault: %s (motors stopped)", reason)
        self._count(reason)
        self._stop_motors()
        with self._lock:
            self.core.apply(EnterFault(reason))

    def _count(self, reason: str) -> None:
        if reason.startswith(DRIVE_PREFIX):
            self.health.drive_faults += 1

    def _supervised_fault(self, reason: str) -> None:
        """A fault the supervisor found (its thread, within a tick): the motors stop at once and
        the fault is shown. A step holding the lock (a hung core stage) takes the fault up when
        it gets back; meanwhile the last state is published with the fault. Nothing is done
        while the car is already in a fault (its motors are stopped)."""
        if self.core.fault is not None or self._pending_fault is not None:
            return
        log.error("fault: %s (motors stopped)", reason)
        self._count(reason)
        self._stop_motors(wait_s=SUPERVISOR_LOCK_WAIT_S)
        if not self._lock.acquire(timeout=SUPERVISOR_LOCK_WAIT_S):
            self._pending_fault = reason
            state = dataclasses.replace(self.latest, fault=reason, command=(0.0, 0.0))
        else:
            try:
                if self.core.fault is None:
                    self.core.apply(EnterFault(reason))
                state = self._build_state((0.0, 0.0))
            finally:
                self._lock.release()
        self.latest = state
        self._publish(state)

    def _hold_for_cpu(self, reason: str | None) -> None:
        """The starvation watch (the supervisor's thread): a loop thread starved of CPU stops
        the motors at once and the car stands, with the reason shown, until the CPU is free
        again (``reason`` None); then the next step drives on. A starvation that lasts is the
        watch's fault."""
        self._cpu_hold = reason
        if reason is None:
            log.warning("cpu: free again; the car drives on")
            return
        log.warning("%s", reason)
        self.health.cpu_holds += 1
        self._stop_motors(wait_s=SUPERVISOR_LOCK_WAIT_S)
        state = dataclasses.replace(self.latest, message=reason, command=(0.0, 0.0))
        self.latest = state
        self._publish(state)

    def _take_pending_fault(self) -> None:
        """Enter the fault the supervisor found while this step held the lock (the step's
        thread, before it could actuate)."""
        reason, self._pending_fault = self._pending_fault, None
        if reason is not None:
            with self._lock:
                if self.core.fault is None:
                    self.core.apply(EnterFault(reason))

    # -- the step ------------------------------------------------------------------------------
    def step_once(self, lateness_s: float = 0.0, deadline: float | None = None) -> LoopState:
        """Run one whole step synchronously (the worker thread calls this; so do tests). Each
        stage runs under the supervisor's deadline."""
        self._due = None
        t_start = time.perf_counter()
        cpu_start = time.thread_time()
        self._step_tid = threading.get_native_id()
        stages: dict[str, float] = {}
        now = self.car.clock.now()
        epoch = self._stop_epoch
        index = self.core.steps
        with self._stage("perception", index, stages):
            perceived = self._perceive_or_fault(index)
        cpu_perceive = time.thread_time() - cpu_start
        records, applied = self._estimate_and_act(perceived, now, epoch, index, stages)
        self._watchdog()
        with self._stage("publish", index, stages):
            self._take_pending_fault()
            # recorded before the state is built, so the published health counts this step (its
            # publish time and total are filled in below: stage_s is the same dict)
            self.health.record(
                StepTiming(
                    index=self.core.steps,
                    deadline=now if deadline is None else deadline,
                    lateness_s=max(0.0, lateness_s),
                    stage_s=stages,
                    total_s=time.perf_counter() - t_start,
                    overrun=False,
                    cpu_s=_step_cpu(time.thread_time() - cpu_start, cpu_perceive, perceived),
                )
            )
            state = self._build_state(applied)
            held = self._cpu_hold
            if held is not None and state.fault is None:
                state = dataclasses.replace(state, message=held)
            self.latest = state
            self._record(index, now, records, state)  # first: a kill -9 loses the least
            state = self.latest  # with the fault, if the log could not be written
            self._publish(state)
        if self.health.recent and self.health.recent[-1].index == self.core.steps:
            self.health.recent[-1] = dataclasses.replace(
                self.health.recent[-1], total_s=time.perf_counter() - t_start
            )
        return state

    @contextlib.contextmanager
    def _stage(self, name: str, index: int, stages: dict[str, float]) -> Iterator[None]:
        """Run a stage of step ``index`` under the supervisor's deadline; its time into
        ``stages``."""
        t = time.perf_counter()
        self.supervisor.begin(name, index)
        try:
            yield
        finally:
            self.supervisor.end()
            stages[name] = time.perf_counter() - t

    def _perceive_or_fault(self, index: int) -> Perceived:
        try:
            return self._perceive()
        except PerceptionFault as exc:  # a hung or dead worker: it is being replaced
            self._perception_fault(str(exc))
        except Exception as exc:  # the step still estimates (dead reckoning), in fault
            log.exception("perception failed in step %d", index)
            self._enter_fault(f"{type(exc).__name__} in the control step: {exc}")
        return Perceived([])

    def _estimate_and_act(
        self, perceived: Perceived, now: float, epoch: int, index: int, stages: dict[str, float]
    ) -> tuple[tuple[FilterRecord, ...], Control]:
        """The core stage, then the actuation stage: the filter's records and what was applied."""
        applied: Control = (0.0, 0.0)
        records: tuple[FilterRecord, ...] = ()
        try:
            with self._stage("core", index, stages), self._lock:
                result = self.core.step(self._inputs(perceived, now), now)
            records = result.records
            self._forget_controls_before(self.core.t_last)
            with self._stage("actuation", index, stages):
                self._take_pending_fault()
                if result.fault is not None:
                    log.error("fault: %s (motors stopped)", result.fault)
                    self._stop_motors()
                else:
                    applied = self._actuate(result.command.speed, result.command.steering, epoch)
        except DriveFault as exc:
            self._enter_fault(f"{DRIVE_PREFIX}{exc}")
        except Exception as exc:  # any failure of a step stops the car, with the reason
            log.exception("step %d failed", index)
            self._enter_fault(f"{type(exc).__name__} in the control step: {exc}")
        return records, applied

    def _perceive(self) -> Perceived:
        perceived = self.perception.perceive(
            self._frames_since, self.car.mount.pan, self.car.mount.tilt, self._deadline_s
        )
        if perceived.newest_stamp is not None:
            self._frames_since = perceived.newest_stamp
        self.last_perceived = perceived
        if perceived.notice is not None:
            self._perception_back(perceived.notice)
        return perceived

    def _perception_fault(self, reason: str) -> None:
        """The motors stop at once; the reason is shown (logged once, not every step)."""
        if reason == self.core.fault:
            self._stop_motors()
            return
        self._enter_fault(reason)

    def _perception_back(self, notice: str) -> None:
        """A replaced vision worker answers again: the fault says so and how to drive on. The
        car does not drive again on its own: a person clears the fault (someone may be near it,
        and a worker that hung once may hang again)."""
        with self._lock:
            fault = self.core.fault
            if fault is not None and fault.startswith(FAULT_PREFIX):
                self.core.apply(EnterFault(f"{notice}; clear the fault to drive again"))
            else:
                self.core.message = notice

    def _inputs(self, perceived: Perceived, now: float) -> StepInputs:
        """The core's inputs; the actuation delay is the time this step has taken so far (its
        perception) and what the last step's core stage took."""
        with self._drive_lock:
            controls = tuple(self._controls)
        recent = self.health.recent
        core_s = recent[-1].stage_s.get("core", 0.0) if recent else 0.0
        delay = min(max(self.car.clock.now() - now + core_s, 0.0), MAX_ACTUATION_DELAY_S)
        return StepInputs(
            perceived,
            controls,
            overrun_streak=self.health.overrun_streak,
            actuation_delay_s=delay,
        )

    def _actuate(self, speed: float, steering: float, epoch: int) -> Control:
        with self._drive_lock:
            if self.core.fault is not None:
                return (0.0, 0.0)
            if epoch != self._stop_epoch:  # a stop or a manual command came in while this
                return self._applied  # step computed: it stands (what the motors have)
            if self.navigator.mode == "idle" or self._cpu_hold is not None:
                if self._applied != (0.0, 0.0):
                    self.car.drive.stop()
                    self._set_applied((0.0, 0.0))
                return (0.0, 0.0)
            state = self.car.drive.apply(speed, steering)
            self._set_applied((state.speed, state.steering))
            return self._applied

    def _set_applied(self, u: Control) -> None:
        """Note a change of the applied control (callers hold the drive lock)."""
        self._applied = u
        self._controls.append((self.car.clock.now(), u))

    def _forget_controls_before(self, t: float) -> None:
        """Keep the control in force at ``t`` and what came after it."""
        with self._drive_lock:
            k = 0
            while k + 1 < len(self._controls) and self._controls[k + 1][0] <= t:
                k += 1
            del self._controls[:k]

    def _watchdog(self) -> None:
        """The camera and drive watches at the end of a step (the supervisor's thread asks them
        every tick in real time; offline this is where they run)."""
        if self.core.fault is not None:
            return
        for watch in (self._watch_camera, self._watch_drive):
            reason = watch()
            if reason is not None:
                self._enter_fault(reason)
                return

    def _watch_camera(self) -> str | None:
        stale = self.car.camera.staleness()
        self.health.camera_staleness_s = stale
        s = self.settings
        running_for = self.car.clock.now() - self._started_at
        if s.watch_camera and stale > s.camera_stale_s and running_for > s.camera_stale_s:
            return (
                f"camera: no frame for {stale:.2f} s (limit {s.camera_stale_s:.2f} s); "
                "check the USB cable and that no other program holds the camera"
            )
        return None

    def _late_s(self) -> float:
        """How late the next step is to start (0 while none is due)."""
        due = self._due
        return 0.0 if due is None else max(0.0, self.car.clock.now() - due)

    def _threads_to_watch(self) -> list[Watched]:
        """The threads whose wait for a CPU the supervisor watches: the step's, the worker's
        (also between stages: a step that cannot start for want of a CPU is starved too, and
        a thread asleep between steps waits on no run queue)."""
        out: list[Watched] = []
        if self._step_tid is not None:
            out.append(Watched("control step", self._pid, self._step_tid))
        out += self._service_probes()
        if self._watched is not None:
            for pid in self._watched.worker_pids:
                out.append(Watched("vision worker", pid, pid))
                beat = self._watched.heartbeat_thread(pid)
                if beat is not None:  # wakes every 50 ms: shows a starvation between steps
                    out.append(Watched("vision worker", pid, beat, probe=True))
        return out

    def _service_probes(self) -> list[Watched]:
        """The service's other threads (event loop, API, viewers, executors) as probes: one
        of them may hold the interpreter lock while it waits for a CPU, which keeps the step's
        thread asleep (on the lock), where its own state shows nothing."""
        try:
            tids = [int(t) for t in os.listdir(f"/proc/{self._pid}/task")]
        except (OSError, ValueError):
            return []
        mine = {self._step_tid, self.supervisor.native_id}
        return [Watched("service thread", self._pid, t, probe=True) for t in tids if t not in mine]

    def _watch_drive(self) -> str | None:
        fault = self.car.drive.state.fault
        return None if fault is None else f"{DRIVE_PREFIX}{fault}"

    # -- publishing ----------------------------------------------------------------------------
    def _build_state(self, command: Control) -> LoopState:
        truth = None
        if self.car.truth is not None:
            truth = Truth(
                self.car.truth.true_pose().copy(),
                {int(k): np.asarray(v, float) for k, v in self.car.truth.true_landmarks().items()},
            )
        extras = StateExtras(self.health.summary(), truth)
        with self._lock:
            return self.core.state(self.car.clock.now(), command, extras)

    def _publish(self, state: LoopState) -> None:
        for p in self.publishers:
            try:
                p.publish(state)
            except Exception:  # a viewer problem must never stop the car's loop
                log.exception("publisher %r failed", p)

    def _record(
        self, index: int, now: float, records: tuple[FilterRecord, ...], state: LoopState
    ) -> None:
        if self.recorder is None:
            return
        p = self.last_perceived
        try:
            if p.image is not None and p.newest_stamp:
                self.recorder.write_frame(p.newest_stamp, p.image)
            self.recorder.write_step(StepRecord.of(index, now, records, state))
        except Exception as exc:  # a full disk, a failed card: stop recording, stop the car
            log.exception("recorder failed at step %d; recording stops", index)
            self.recorder = None
            self._recording_failed(recording_fault(exc, index))

    def _recording_failed(self, reason: str) -> None:
        """The car stops and the fault says so (or, already in a fault, the message does); once
        cleared, it drives on without a log."""
        if self.core.fault is None:
            self._enter_fault(reason)
            self.latest = self._build_state((0.0, 0.0))
        else:
            with self._lock:
                self.core.message = reason

    def _republish(self) -> None:
        state = self._build_state(self.latest.command if self.navigator.mode != "idle" else (0, 0))
        self.latest = state
        self._publish(state)

    # -- running -------------------------------------------------------------------------------
    async def run(self, should_stop: Callable[[], bool] | None = None) -> None:
        """Run steps on absolute deadlines until :meth:`shutdown` (or ``should_stop()``)."""
        self._running = True
        if self._real_time:  # deadlines in wall-clock time mean nothing on a simulated clock
            self._starvation.restart()  # the time the supervisor was not running is no gap
            self.supervisor.start()
        loop = asyncio.get_running_loop()
        clock = self.car.clock
        period = self.settings.period_s
        start = clock.now()
        k = 0
        try:
            while self._running and not (should_stop and should_stop()):
                deadline = start + k * period
                self._due = deadline
                await clock.sleep_until(deadline)
                lateness = clock.now() - deadline
                await loop.run_in_executor(self._executor, self.step_once, lateness, deadline)
                k += 1
                next_deadline = start + k * period
                now = clock.now()
                overrun = now > next_deadline
                if overrun:
                    k += math.floor((now - next_deadline) / period) + 1
                self.health.end_of_step(overrun)
        finally:
            self._running = False
            self._due = None
            self.car.drive.stop()
            self.supervisor.close()

    def shutdown(self) -> None:
        """End :meth:`run` after the current step; the motors are stopped."""
        self._running = False
        self._dead_man.close()
        self.stop("service stopping")
        self.supervisor.close()
        self._executor.shutdown(wait=True, cancel_futures=True)
        self.perception.close()


def recording_fault(exc: BaseException, index: int) -> str:
    """The dashboard's message for a log that could not be written (e.g. a full disk)."""
    return (
        f"recording: the log could not be written at step {index} ({exc}); recording stopped "
        "and the motors too. Free disk space (the runs directory) and restart the service to "
        "record again; clear the fault to drive on without a log"
    )


def _step_cpu(thread_s: float, perceive_s: float, perceived: Perceived) -> float:
    """A step's CPU: this thread's, with the perception part taken as the larger of what this
    thread spent in it and what the vision pipeline reports (the same work when it runs in this
    thread; the child's when it runs in the perception process)."""
    return thread_s - perceive_s + max(perceive_s, perceived.cpu_ms / 1e3)
