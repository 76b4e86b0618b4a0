"""The robot's core: estimation and the mode machine as plain, synchronous Python.

:class:`RobotCore` owns the EKF, the navigator (idle / circle / route / manual), the trail, the
fault latch and the estimation health. It never starts a thread, takes a lock, reads a clock or does
I/O: time comes in as arguments, the applied control comes in as its history, and what the car
should do goes out as a :class:`StepResult`. The real-time shell (:mod:`server.loop`) calls

- :meth:`RobotCore.apply` for a request (start, stop, reset, load, fault...) under its lock, so an
  action takes effect at once;
- :meth:`RobotCore.step` once per period with the step's perception and control history: predict
  with the control pieces up to each reading's time (in time order) and correct/initialise
  there, predict on to ``now``, then the navigator's command for the pose dead-reckoned on to
  when the command reaches the motors (``StepInputs.actuation_delay_s``: a goal is judged
  reached where the car will stand), checked from there by the collision guard in every mode
  (:meth:`server.navigator.Navigator.guard`); the guard's verdict is published in the health
  (``guard``) and, when it acts, its reason is the state's message;
- :meth:`RobotCore.state` to publish.

A drive (circle, route) on a map with no landmark yet starts with the anchored start's hold
(:mod:`server.anchor`): the car stands still until a step fuses its first readings, or the drive
is cancelled with what to do when nothing is seen in ``start_observe_s``. The laps of the
heading and the map's mean 95 % semi-major axis at the end of each are published for the
dashboard's chart (:mod:`server.laps`).
Manual drive (:mod:`server.manual`): a :class:`ManualDrive` request puts the core in the
``manual`` mode with its command, which lives :data:`server.manual.COMMAND_LIFETIME_S` from the
time it came in; a newer one replaces it, and once it has expired (the dead-man rule) the car
stops and the core goes idle, at the next step or when the shell asks (:meth:`expire_manual`).
Between steps the shell drives a new command at once through :meth:`manual_verdict`: the same
guard, from the pose dead-reckoned to the command's time with the control applied since.

Every filter call is a typed record (:mod:`server.records`) carried out by
:func:`server.records.apply_record`; the step's records go out with its result for the recorder,
and a replay of them reproduces the estimates exactly.

Degrade before faulting: when perception sheds frames (``Perceived.degraded``), or steps run long
while perception can still shed, the state shows ``degraded`` with the reason; an overrun streak
faults only when perception is at its minimum (or has no budget to shed from), or when the
streak lasts :data:`OVERRUN_CEILING` times the limit all the same.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from common.errors import PicarSlamError
from navigation.command import DriveCommand
from navigation.guard import GuardAction, GuardVerdict, predict_poses, relative_covariances
from navigation.path import NoPathError, Path
from server.anchor import START_OBSERVE_S, GateState, StartGate, start_gate
from server.health import CoreHealth, PerceptionFigures
from server.laps import LapChart, LapCounter, LapMark, mean_semi_major
from server.manual import COMMAND_LIFETIME_S, DEAD_MAN_STOP, ManualCommand
from server.navigator import STOP, MapView, Navigator
from server.perception import Perceived
from server.records import (
    CALIBRATE_ODOMETRY,
    FilterRecord,
    FilterStart,
    Predict,
    Reset,
    Update,
    apply_record,
    matrix2,
    pair,
)
from server.records import Load as LoadRecord
from server.state import GoalPose, LandmarkEstimate, LoopState, Truth
from slam.motion import BicycleModel
from slam.snapshot import MapSnapshot
from vision.observation import Observation

log = logging.getLogger(__name__)

# an overrun streak this many times the limit faults even while perception says it can shed
OVERRUN_CEILING = 4
OVERRUN_FIX = "lower loop.frames_per_step or raise loop.period_s"
MAX_ACTUATION_DELAY_S = 2.0  # a longer delay from a step's time to its command is refused
MANUAL_PATH_POINTS = 9  # of the arc a manual command drives, drawn as the path on the map

Control = tuple[float, float]  # (speed m/s, steering rad) as applied to the motors
ControlHistory = Sequence[tuple[float, Control]]  # (clock time, control) at every change


class LoopFaultError(PicarSlamError, RuntimeError):
    """An action that the fault state forbids (start while in fault)."""


class CircleRefusedError(LoopFaultError):
    """No circle from the car's pose keeps clear of the map (the message says what to do).

    A :class:`LoopFaultError`, so the shell and the API refuse it as they refuse a start in
    fault (409 with the reason); the car is not in fault."""


@dataclass(frozen=True)
class CoreSettings:
    """The estimator's noise and start, the gate, the trail, the overrun rule."""

    period_s: float = 0.5
    overrun_streak: int = 5
    speed_sigma_frac: float = 0.1
    speed_sigma_min: float = 0.01
    steering_sigma: float = 0.05
    initial_sigma_xy: float = 0.001
    initial_sigma_theta: float = 0.001
    gate_chi2: float = 13.8155
    trail_length: int = 4000
    calibrate_odometry: bool = CALIBRATE_ODOMETRY  # speed/yaw-rate scale, steering offset states
    start_observe_s: float = START_OBSERVE_S  # the anchored start's hold (server.anchor)

    @property
    def filter_start(self) -> FilterStart:
        return FilterStart(
            self.initial_sigma_xy, self.initial_sigma_theta, self.gate_chi2, self.calibrate_odometry
        )


# -- requests -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class StartCircle:
    """Drive the configured circle."""


@dataclass(frozen=True)
class StartRoute:
    """Drive a route of goals; ``legs`` were planned (outside any lock) from a snapshot."""

    goals: tuple[GoalPose, ...]
    planner: str
    legs: tuple[Path, ...]


@dataclass(frozen=True)
class Stop:
    """Go idle (the shell has stopped the motors already)."""

    reason: str = "stopped"


@dataclass(frozen=True)
class ResetMap:
    """Forget the landmarks; the car keeps its pose (the map frame stays)."""


@dataclass(frozen=True)
class LoadMap:
    """Install the map of a map file's text; the car goes idle."""

    map_text: str
    message: str


@dataclass(frozen=True)
class ClearFault:
    """Leave the fault state."""


@dataclass(frozen=True)
class EnterFault:
    """A failure the shell saw (drive, camera, an error): idle and latched until cleared."""

    reason: str


@dataclass(frozen=True)
class ManualDrive:
    """Drive by hand: ``command`` (within the manual limits) from clock time ``issued_at``, for
    the dead-man lifetime (:mod:`server.manual`)."""

    command: DriveCommand
    issued_at: float


Request = (
    StartCircle | StartRoute | Stop | ResetMap | LoadMap | ClearFault | EnterFault | ManualDrive
)


# -- a step's inputs and result -----------------------------------------------------------------
@dataclass(frozen=True)
class StateExtras:
    """What the published state carries from outside the core: the shell's timing health and
    the simulator's truth."""

    health: Mapping[str, object] = field(default_factory=dict)
    truth: Truth | None = None


@dataclass(frozen=True)
class StepInputs:
    """One step's inputs. ``controls`` is the applied-control history from (at least) the
    control in force at the last step's time on; ``overrun_streak`` the scheduler's count of
    steps in a row that ended after the next deadline."""

    perceived: Perceived
    controls: ControlHistory
    requests: Sequence[Request] = ()
    overrun_streak: int = 0
    extras: StateExtras = field(default_factory=StateExtras)
    # how long after the step's time its command reaches the motors (s; the shell's perception
    # and core stages): the command is computed for the pose the car will be at then
    actuation_delay_s: float = 0.0

    def __post_init__(self) -> None:
        d = self.actuation_delay_s
        if not (math.isfinite(d) and 0.0 <= d <= MAX_ACTUATION_DELAY_S):
            raise ValueError(
                f"actuation_delay_s must be in [0, {MAX_ACTUATION_DELAY_S}] s; got {d!r} "
                "(a step whose command comes later than that is an overrun, not a delay)"
            )


@dataclass(frozen=True)
class StepResult:
    """The drive command, the state to publish, the filter calls made (for the recorder) and
    the fault this step entered, if any (the shell stops the motors)."""

    command: DriveCommand
    state: LoopState
    records: tuple[FilterRecord, ...]
    fault: str | None = None


# -- pure helpers -------------------------------------------------------------------------------
def control_pieces(history: ControlHistory, t0: float, t1: float) -> list[tuple[float, Control]]:
    """``(duration, control)`` pieces covering [t0, t1] from the control history."""
    pieces = []
    for k, (t, u) in enumerate(history):
        end = history[k + 1][0] if k + 1 < len(history) else math.inf
        lo, hi = max(t, t0), min(end, t1)
        if hi > lo:
            pieces.append((hi - lo, u))
    return pieces


def pose_ahead(
    pose: NDArray[np.float64],
    controls: ControlHistory,
    t0: float,
    delay_s: float,
    wheelbase: float,
) -> NDArray[np.float64]:
    """``pose`` (at clock time ``t0``) dead-reckoned ``delay_s`` on with the applied controls:
    the control in force at ``t0`` (and any change after it) holds until the new command
    reaches the motors."""
    if delay_s <= 0.0:
        return pose
    model = BicycleModel(wheelbase)
    out = np.asarray(pose, dtype=float)
    for dt, u in control_pieces(controls, t0, t0 + delay_s):
        out = model.move(out, u, dt)
    return out


def figures_of(p: Perceived) -> PerceptionFigures:
    return PerceptionFigures(
        p.frames_decoded, p.frames_tracked, p.cpu_ms, p.budget_ms, p.degraded, p.at_minimum
    )


def overrun_verdict(
    streak: int, limit: int, period_s: float, figures: PerceptionFigures
) -> tuple[str | None, str | None]:
    """``(fault, degraded)`` for an overrun streak: degraded while perception can still shed
    frames, a fault once it is at its minimum (or has no budget to shed from)."""
    if streak < limit:
        return None, None
    what = f"{streak} overruns in a row (period {period_s:.2f} s)"
    can_shed = figures.budget_ms is not None and not figures.at_minimum
    if can_shed and streak < OVERRUN_CEILING * limit:
        return None, f"steps run long: {what}; perception sheds frames"
    if figures.at_minimum:
        return f"loop: {what} with perception at its fewest frames; {OVERRUN_FIX}", None
    if figures.budget_ms is not None:
        return f"loop: {what} although perception shed frames; {OVERRUN_FIX}", None
    return f"loop: {what}; {OVERRUN_FIX}", None


def map_view(snap: MapSnapshot, cov: np.ndarray | None = None) -> MapView:
    """The map for the navigator; with the joint covariance ``cov``, also each landmark's
    covariance relative to the car (for the guard)."""
    return MapView(
        np.asarray(snap.landmark_means, dtype=float).reshape(-1, 2),
        np.asarray(snap.landmark_covs, dtype=float).reshape(-1, 2, 2),
        tuple(int(i) for i in snap.landmark_ids),
        None if cov is None else relative_covariances(cov),
    )


class Trail:
    """The last ``length`` poses, published as read-only views that later appends never change.

    Rows are written once into a buffer of twice the length; a full buffer is replaced by a new
    one holding the newest rows (amortised O(1) a step; the views handed out keep the old one).
    """

    def __init__(self, length: int) -> None:
        self.length = max(1, int(length))
        self._buf = np.empty((2 * self.length, 3))
        self._start = 0
        self._end = 0

    def append(self, pose: np.ndarray) -> None:
        if self._end == len(self._buf):
            keep = self._buf[self._end - self.length + 1 : self._end]
            self._buf = np.empty_like(self._buf)
            self._buf[: len(keep)] = keep
            self._start, self._end = 0, len(keep)
        self._buf[self._end] = pose[:3]
        self._end += 1
        self._start = max(self._start, self._end - self.length)

    def view(self) -> np.ndarray:
        v = self._buf[self._start : self._end]
        v.flags.writeable = False
        return v


class RobotCore:
    """Estimation and the mode machine, stepped by the caller (see the module docstring)."""

    def __init__(
        self,
        navigator: Navigator,
        settings: CoreSettings,
        wheelbase: float,
        initial_pose: Sequence[float] = (0.0, 0.0, 0.0),
        t0: float = 0.0,
        surveyed: Mapping[int, np.ndarray] | None = None,
        simulated: bool = False,
    ) -> None:
        self.navigator = navigator
        self.settings = settings
        self.wheelbase = float(wheelbase)
        self.start = settings.filter_start
        self.ekf = self.start.new(initial_pose)
        self.health = CoreHealth()
        self.surveyed = dict(surveyed or {})
        self.simulated = simulated
        self.fault: str | None = None
        self.message: str | None = None
        self.guard_verdict = GuardVerdict(STOP, GuardAction.CLEAR)  # the last step's
        self.manual: ManualCommand | None = None  # the manual command in force (manual mode)
        self.steps = 0
        self.t_last = float(t0)  # the time the estimate is at
        self._trail = Trail(settings.trail_length)
        self._records: list[FilterRecord] = []  # made since the last step's result
        self._gate: StartGate | None = None  # the hold of the drive starting (server.anchor)
        self._drive_message: str | None = None  # the message of the drive once it drives
        self._laps = LapCounter()
        self._lap_marks: list[LapMark] = []

    # -- requests ---------------------------------------------------------------------------
    def refuse_in_fault(self) -> None:
        if self.fault is not None:
            raise LoopFaultError(f"the car is in fault ({self.fault}); clear the fault first")

    def apply(self, request: Request) -> None:
        """Carry out a request now; LoopFaultError refuses a start while in fault."""
        nav = self.navigator
        match request:
            case StartCircle():
                self.refuse_in_fault()
                snap = self.ekf.snapshot()
                try:
                    nav.start_circle(snap.pose, snap.pose_cov, map_view(snap, self.ekf.cov))
                except NoPathError as exc:
                    self.message = f"circle refused: {exc}"
                    raise CircleRefusedError(self.message) from exc
                self.begin_drive("driving a circle")
            case StartRoute(goals=goals, planner=planner, legs=legs):
                self.refuse_in_fault()
                nav.start_route(goals, planner, legs[0])
                self.begin_drive(nav.route_message() or "Driving to the goal")
            case Stop(reason=reason):
                nav.set_idle(reason)
                self.message = reason
            case ResetMap():
                nav.set_idle("map reset")
                pose = self.ekf.pose
                self._carry_out(Reset((float(pose[0]), float(pose[1]), float(pose[2]))))
                self._restart_laps()
                self.message = "map reset"
            case LoadMap(map_text=text, message=message):
                nav.set_idle(message)
                self._carry_out(LoadRecord(text))
                self._restart_laps()
                self.message = message
            case ClearFault():
                self.fault = None
                self.message = "fault cleared"
            case EnterFault(reason=reason):
                self.fault = reason
                nav.set_idle(f"Stopped by a fault: {reason}. Clear the fault, then start again.")
            case ManualDrive(command=command, issued_at=issued_at):
                self.refuse_in_fault()
                nav.start_manual()
                self.manual = ManualCommand(command, issued_at)
                self.message = "manual drive"
            case _:
                raise TypeError(f"not a request of the core: {request!r}")

    def begin_drive(self, message: str) -> None:
        """A drive (the navigator's mode set) starts; on a map with no landmark yet, with the
        anchored start's hold: the car stands still until a step fuses a reading
        (:mod:`server.anchor`). ``message`` is the state's message once it drives."""
        anchored = len(self.ekf.landmark_ids) > 0
        self._gate = None if anchored else start_gate(self.settings.start_observe_s)
        self._drive_message = message
        self.message = message if self._gate is None else self._gate.waiting(self.t_last)

    def _holding(self, now: float, fused: int) -> bool:
        """Does the start's hold keep the car still this step? Ends the hold when a reading
        was fused; cancels the drive, with what to do, when nothing was in time."""
        gate = self._gate
        if gate is None or self.navigator.mode == "idle":
            self._gate = None
            return False
        verdict = gate.check(now, fused)
        if verdict is GateState.HOLD:
            self.message = gate.waiting(now)
            self.guard_verdict = GuardVerdict(STOP, GuardAction.CLEAR)  # standing: clear
            return True
        self._gate = None
        if verdict is GateState.GO:
            waited = now - (gate.opened_at or now)
            log.info("start: first readings fused after %.1f s standing; driving", waited)
            self.message = self._drive_message
            return False
        self.message = gate.nothing_seen()
        log.warning("start: %s", self.message)
        self.navigator.set_idle(self.message)
        return True

    def _restart_laps(self) -> None:
        """A new map: its laps count from here."""
        self._laps = LapCounter()
        self._lap_marks = []

    def _count_lap(self, now: float) -> None:
        """Count the step's heading; at a lap's end, mark the map's mean semi-major axis."""
        lap = self._laps.add(float(self.ekf.pose[2]))
        if lap is None:
            return
        snap = self.ekf.snapshot(now)
        covs = np.asarray(snap.landmark_covs, dtype=float).reshape(-1, 2, 2)
        # the step's number as its published state carries it (counted once it is done)
        mark = LapMark(lap, self.steps + 1, now, mean_semi_major(covs), len(covs))
        self._lap_marks.append(mark)
        log.info("lap %d: mean 95 %% semi-major %s m", lap, mark.semi_major_mean_m)

    def _carry_out(self, record: FilterRecord) -> bool | None:
        """Apply a filter record and keep it for the step's result; the update's verdict
        (accepted or gated), None for the other calls. ValueError: refused, not kept."""
        self.ekf, correction = apply_record(self.ekf, record, self.start)
        self._records.append(record)
        return None if correction is None else correction.accepted

    # -- the step ---------------------------------------------------------------------------
    def step(self, inputs: StepInputs, now: float) -> StepResult:
        """One period: requests, estimation, the overrun rule, the navigator's command."""
        for request in inputs.requests:
            try:
                self.apply(request)
            except LoopFaultError as exc:
                self.message = str(exc)
        figures = figures_of(inputs.perceived)
        entered: str | None = None
        command = STOP
        try:
            fused = self.health.fused
            self._estimate(inputs.perceived, inputs.controls, now, figures)
            fused = self.health.fused - fused
            s = self.settings
            fault, degraded = overrun_verdict(
                inputs.overrun_streak, s.overrun_streak, s.period_s, figures
            )
            self.health.degraded = _joined(
                degraded, f"perception: {figures.degraded}" if figures.degraded else None
            )
            if fault is not None and self.fault is None:
                entered = fault
                self.apply(EnterFault(fault))
            if not self._holding(now, fused):
                command = self._command(now, inputs.controls, inputs.actuation_delay_s)
        except Exception as exc:  # any failure of a step stops the car, with the reason
            log.exception("step %d failed", self.steps)
            entered = f"{type(exc).__name__} in the control step: {exc}"
            self.apply(EnterFault(entered))
        if self.fault is not None or self.navigator.mode == "idle":
            command = STOP
        self.steps += 1
        records = tuple(self._records)
        self._records.clear()
        state = self.state(now, (command.speed, command.steering), inputs.extras)
        return StepResult(command, state, records, entered)

    def _command(self, now: float, controls: ControlHistory, delay_s: float) -> DriveCommand:
        """The navigator's command for this step, through the collision guard: both judge the
        pose the car will be at when the command reaches the motors (:func:`pose_ahead`), so
        a goal is reached - and the car stopped - where it will stand, not where it was."""
        nav = self.navigator
        snap = self.ekf.snapshot(now)
        view = map_view(snap, self.ekf.cov)
        pose = pose_ahead(snap.pose, controls, now, delay_s, self.wheelbase)
        mode = nav.mode
        if mode == "manual":
            command = STOP if self.expire_manual(now) else self._manual_command()
        else:
            command = nav.step(pose, now + delay_s, view)
        verdict = nav.guard(pose, snap.pose_cov, view, command)
        if verdict.action is not self.guard_verdict.action:
            log.info("guard: %s", verdict.reason or "clear")
        self.guard_verdict = verdict
        if mode == "circle" and nav.mode == "idle":
            self.message = nav.circle_end
        if mode == "goal":  # where the route drives to, or how it ended
            self.message = nav.route_message()
        return verdict.command

    # -- manual drive -----------------------------------------------------------------------
    def _manual_command(self) -> DriveCommand:
        return STOP if self.manual is None else self.manual.command

    def expire_manual(self, now: float) -> bool:
        """The dead-man rule: in manual mode with no live command at ``now``, go idle (the
        shell stops the motors) and say why; True when it did."""
        live = self.manual is not None and self.manual.live(now)
        if self.navigator.mode != "manual" or live:
            return False
        self.navigator.set_idle(DEAD_MAN_STOP)
        self.manual = None
        self.message = DEAD_MAN_STOP
        return True

    def manual_verdict(self, now: float, controls: ControlHistory) -> GuardVerdict:
        """The guard's verdict on the manual command in force, from the pose dead-reckoned
        from the estimate's time to ``now`` with the applied ``controls`` (the shell drives it at
        once, between steps); STOP outside manual mode. Kept as the guard's latest verdict."""
        if self.navigator.mode != "manual" or self.expire_manual(now):
            return GuardVerdict(STOP, GuardAction.CLEAR)
        snap = self.ekf.snapshot(now)
        model = BicycleModel(self.wheelbase)
        pose = snap.pose
        for dt, u in control_pieces(controls, self.t_last, now):
            pose = model.move(pose, u, dt)
        view = map_view(snap, self.ekf.cov)
        verdict = self.navigator.guard(pose, snap.pose_cov, view, self._manual_command())
        self.guard_verdict = verdict
        return verdict

    def _manual_path(self, pose: NDArray[np.float64]) -> NDArray[np.float64] | None:
        """Manual mode's "path" for the map: where the command the guard passed takes the car
        over its lifetime (None while standing)."""
        u = self.guard_verdict.command
        if self.navigator.mode != "manual" or u.speed == 0.0:
            return None
        times = np.linspace(0.0, COMMAND_LIFETIME_S, MANUAL_PATH_POINTS)
        path: NDArray[np.float64] = predict_poses(
            pose, [(u.speed, u.steering)], times, self.wheelbase
        )[0]
        return path

    def _estimate(
        self,
        perceived: Perceived,
        controls: ControlHistory,
        now: float,
        figures: PerceptionFigures,
    ) -> None:
        """Predict with the control applied since the last step, correcting with each reading
        at its own time (its stamp, within the step): a reading is the tag's view at that
        moment, and the car turns while a step's tags are read at different times."""
        t = self.t_last
        for o in sorted(perceived.observations, key=lambda o: o.stamp):
            stamp = float(o.stamp)
            t_obs = min(max(stamp, t), now) if math.isfinite(stamp) else t
            for dt, u in control_pieces(controls, t, t_obs):
                self._predict(dt, u)
            t = t_obs
            self._observe(o)
        for dt, u in control_pieces(controls, t, now):
            self._predict(dt, u)
        self.t_last = now
        self.health.perceived(figures, perceived.frames_used, perceived.foreign_codes)
        self._trail.append(self.ekf.pose)
        self._count_lap(now)

    def _predict(self, dt: float, u: Control) -> None:
        """Predict over a piece of ``dt`` with control ``u``. The control's error is white at
        the settings' sigmas per loop period (its variance over a piece is that times
        ``period / dt``), so the pose's noise grows with time as a random walk, the same however
        a step is cut into pieces (control changes, readings at their own times)."""
        if dt <= 0.0:
            return
        v, gamma = float(u[0]), float(u[1])
        s = self.settings
        sv = s.speed_sigma_frac * abs(v) + s.speed_sigma_min
        per = s.period_s / float(dt)
        U = ((sv**2 * per, 0.0), (0.0, s.steering_sigma**2 * per))
        self._carry_out(Predict((v, gamma), U, float(dt), self.wheelbase))

    def _observe(self, o: Observation) -> None:
        new = not self.ekf.has_landmark(o.landmark_id)
        h = self.health
        try:
            rec = Update(
                int(o.landmark_id),
                (float(o.range_m), float(o.bearing_rad)),
                matrix2(o.covariance),
                pair(o.sensor_offset),
            )
            accepted = self._carry_out(rec)
        except ValueError as exc:  # refused (non-finite, degenerate): unchanged
            h.observations_refused += 1
            log.warning("observation of landmark %s refused: %s", o.landmark_id, exc)
            return
        if new:
            h.observations_new += 1
        elif accepted:
            h.observations_accepted += 1
        else:
            h.observations_gated += 1

    # -- reading ----------------------------------------------------------------------------
    @property
    def degraded(self) -> str | None:
        return self.health.degraded

    def plan_view(self) -> tuple[np.ndarray, MapView]:
        """The pose and map a plan starts from (a snapshot: plan outside any lock)."""
        snap = self.ekf.snapshot()
        return snap.pose, map_view(snap)

    def trail(self) -> np.ndarray:
        """The estimated poses of the last steps (x, y, theta rows, oldest first; read-only)."""
        return self._trail.view()

    def _message(self) -> str | None:
        """The mode's message, or the guard's reason while it acts on a driving car."""
        v = self.guard_verdict
        if v.action is not GuardAction.CLEAR and self.navigator.mode != "idle":
            return v.reason
        return self.message

    def state(self, now: float, command: Control, extras: StateExtras | None = None) -> LoopState:
        """The state to publish at clock time ``now`` with the command the motors got."""
        extras = extras or StateExtras()
        snap = self.ekf.snapshot(now)
        landmarks = tuple(
            LandmarkEstimate(int(i), m.copy(), c.copy())
            for i, m, c in zip(snap.landmark_ids, snap.landmark_means, snap.landmark_covs)
        )
        nav = self.navigator
        return LoopState(
            step=self.steps,
            stamp=snap.stamp,
            mode=nav.mode,
            fault=self.fault,
            simulated=self.simulated,
            pose=snap.pose.copy(),
            pose_cov=snap.pose_cov.copy(),
            landmarks=landmarks,
            trail=self.trail(),
            path=nav.path.waypoints.copy() if nav.path else self._manual_path(snap.pose),
            route=nav.route,
            command=(float(command[0]), float(command[1])),
            health={
                **extras.health,
                **self.health.summary(),
                "guard": self.guard_verdict.summary(),
            },
            truth=extras.truth,
            surveyed=self.surveyed,
            message=self._message(),
            degraded=self.degraded,
            odometry=None if snap.odometry is None else snap.odometry.as_dict(),
            laps=LapChart(self._laps.laps, tuple(self._lap_marks)),
        )


def _joined(*reasons: str | None) -> str | None:
    parts = [r for r in reasons if r]
    return "; ".join(parts) if parts else None
