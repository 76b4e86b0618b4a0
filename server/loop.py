"""The control loop: every period, perception -> EKF-SLAM -> navigation -> actuation -> publish.

The CPU work of a step runs in one worker thread, so the API and the view stay responsive; the
asyncio task only keeps time. Deadlines are absolute (``start + k * period``), so the loop never
drifts; a step that ends after the next deadline is an overrun, counted, and the missed deadlines
are skipped rather than run late in a burst.

Safety: :meth:`ControlLoop.stop` stops the motors at once from any thread, and a command computed
before a stop is never applied after it (a stop epoch is checked under the drive lock). Any
failure in a step (drive fault, estimator error, stale camera, an overrun streak) stops the motors
and puts the loop in a fault state with the reason; only :meth:`clear_fault` leaves it.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from hardware.interfaces import Car, DriveFault
from navigation.path import Path
from server.health import LoopHealth, StepTiming
from server.mapfile import map_json
from server.navigator import MapView, Navigator
from server.perception import Perceived, Perception
from server.state import GoalPose, LandmarkEstimate, LoopState, Truth
from slam.ekf import EkfSlam
from slam.motion import BicycleModel

log = logging.getLogger(__name__)


class Publisher(Protocol):
    def publish(self, state: LoopState) -> None: ...


class StepRecorder(Protocol):
    def write_step(self, record: dict[str, Any]) -> None: ...


class LoopFaultError(RuntimeError):
    """An action that the fault state forbids (start while in fault)."""


@dataclass(frozen=True)
class LoopSettings:
    period_s: float = 0.5
    camera_stale_s: float = 2.0
    overrun_streak: int = 5
    speed_sigma_frac: float = 0.1
    speed_sigma_min: float = 0.01
    steering_sigma: float = 0.05
    initial_sigma_xy: float = 0.001
    initial_sigma_theta: float = 0.001
    gate_chi2: float = 13.8155
    watch_camera: bool = True
    trail_length: int = 4000


def start_filter(
    pose: Sequence[float], sigma_xy: float, sigma_theta: float, gate_chi2: float
) -> EkfSlam:
    """A new filter at ``pose`` with independent position and heading uncertainty (the loop's
    start and map reset; the replay of a log starts the same way)."""
    cov = np.diag([sigma_xy**2, sigma_xy**2, sigma_theta**2])
    return EkfSlam(np.asarray(pose, dtype=float), cov, gate_chi2=gate_chi2)


class ControlLoop:
    """Owns the estimator and the navigator; the API talks to it through its methods."""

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
        self.navigator = navigator
        self.settings = settings
        self.surveyed = dict(surveyed or {})
        self.publishers = list(publishers)
        self.recorder = recorder
        self.model = BicycleModel(car.geometry.wheelbase)
        self.health = LoopHealth(period_s=settings.period_s)
        self._lock = threading.RLock()
        self._drive_lock = threading.Lock()
        self._stop_epoch = 0
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="picar-step")
        self._running = False
        self.fault: str | None = None
        self.message: str | None = None
        self.ekf = self._new_filter(np.asarray(initial_pose, dtype=float))
        self._t_last = car.clock.now()
        self._started_at = self._t_last
        self._frames_since = self._t_last
        self._applied = (0.0, 0.0)
        # (clock time, (speed, steering)) whenever the applied control changes: the prediction
        # integrates exactly what the motors got, also when a stop came between two steps
        self._controls: list[tuple[float, tuple[float, float]]] = [(self._t_last, (0.0, 0.0))]
        self._trail: deque[tuple[float, float, float]] = deque(maxlen=settings.trail_length)
        self._step_index = 0
        self._pending_ops: list[dict[str, Any]] = []
        self.last_perceived: Perceived = Perceived([])
        self.latest: LoopState = self._build_state((0.0, 0.0))

    # -- construction helpers -------------------------------------------------------------------
    def _new_filter(self, pose: np.ndarray) -> EkfSlam:
        s = self.settings
        return start_filter(pose, s.initial_sigma_xy, s.initial_sigma_theta, s.gate_chi2)

    # -- actions (any thread) -------------------------------------------------------------------
    def stop(self, reason: str | None = None) -> None:
        """Stop the motors now and go idle. Always accepted, also in fault."""
        with self._drive_lock:
            self._stop_epoch += 1
            self.car.drive.stop()
            self._set_applied((0.0, 0.0))
        with self._lock:
            self.navigator.set_idle(reason or "stopped")
            self.message = reason or "stopped"
        self._republish()

    def start_circle(self) -> None:
        with self._lock:
            self._refuse_in_fault()
            self.navigator.start_circle()
            self.message = "driving a circle"
        self._republish()

    def plan_route(self, goals: Sequence[GoalPose], planner: str | None) -> list[Path]:
        """Plan a route from the current estimate without starting it (NoPathError if none).

        Only the snapshot is taken under the lock: planning itself never holds up a step.
        """
        with self._lock:
            snap = self.ekf.snapshot()
        chosen = planner or self.navigator.default_planner
        return self.navigator.plan_route(snap.pose, goals, chosen, _map_view(snap))

    def start_route(self, goals: Sequence[GoalPose], planner: str | None) -> list[Path]:
        """Plan a route and start driving it; answers the legs' paths."""
        self._refuse_in_fault()
        chosen = planner or self.navigator.default_planner
        legs = self.plan_route(goals, chosen)
        with self._lock:
            self._refuse_in_fault()  # a fault may have come while planning
            self.navigator.start_route(goals, chosen, legs[0])
            self.message = f"driving to goal 1 of {len(goals)}"
        self._republish()
        return legs

    def map_json(self) -> str:
        """The current map as the text of a map file (full covariance)."""
        with self._lock:
            return map_json(self.ekf)

    def cancel_route(self) -> None:
        self.stop("route cancelled")

    def clear_fault(self) -> None:
        with self._lock:
            self.fault = None
            self.health.overrun_streak = 0
            self.message = "fault cleared"
        self._republish()

    def reset_map(self) -> None:
        """Forget the landmarks; the map frame stays where it is (the car keeps its pose)."""
        self.stop("map reset")
        with self._lock:
            self.ekf = self._new_filter(self.ekf.pose)
            self._pending_ops.append({"op": "reset", "pose": self.ekf.pose.tolist()})
            self.message = "map reset"
        self._republish()

    def replace_filter(self, ekf: EkfSlam, message: str) -> None:
        """Install a filter (e.g. from a saved map); the car goes idle first."""
        self.stop(message)
        with self._lock:
            self.ekf = ekf
            self._pending_ops.append({"op": "load", "map": map_json(ekf)})
        self._republish()

    def _refuse_in_fault(self) -> None:
        if self.fault is not None:
            raise LoopFaultError(f"the car is in fault ({self.fault}); clear the fault first")

    def _enter_fault(self, reason: str) -> None:
        log.error("fault: %s (motors stopped)", reason)
        with self._drive_lock:
            self._stop_epoch += 1
            self.car.drive.stop()
            self._set_applied((0.0, 0.0))
        with self._lock:
            self.fault = reason
            self.navigator.set_idle(f"fault: {reason}")

    # -- the step ------------------------------------------------------------------------------
    def step_once(self, lateness_s: float = 0.0, deadline: float | None = None) -> LoopState:
        """Run one whole step synchronously (the worker thread calls this; so do tests)."""
        t_start = time.perf_counter()
        stages: dict[str, float] = {}
        now = self.car.clock.now()
        epoch = self._stop_epoch
        command = (0.0, 0.0)
        record: dict[str, Any] = {"step": self._step_index, "stamp": now, "ops": []}
        try:
            t = time.perf_counter()
            perceived = self.perception.perceive(
                self._frames_since, self.car.mount.pan, self.car.mount.tilt
            )
            if perceived.newest_stamp is not None:
                self._frames_since = perceived.newest_stamp
            self.last_perceived = perceived
            stages["perception"] = time.perf_counter() - t

            with self._lock:
                t = time.perf_counter()
                record["ops"].extend(self._pending_ops)
                self._pending_ops.clear()
                self._estimate(now, perceived, record)
                snap = self.ekf.snapshot(now)
                stages["slam"] = time.perf_counter() - t

                t = time.perf_counter()
                cmd = self.navigator.step(snap.pose, now, _map_view(snap))
                stages["navigation"] = time.perf_counter() - t

            t = time.perf_counter()
            command = self._actuate(cmd.speed, cmd.steering, epoch)
            stages["actuation"] = time.perf_counter() - t
        except DriveFault as exc:
            self.health.drive_faults += 1
            self._enter_fault(f"drive: {exc}")
        except Exception as exc:  # any failure of a step stops the car, with the reason
            log.exception("step %d failed", self._step_index)
            self._enter_fault(f"{type(exc).__name__} in the control step: {exc}")

        self._watchdog()
        t = time.perf_counter()
        self._step_index += 1
        # recorded before the state is built, so the published health counts this step (its
        # publish time and total are filled in below: stage_s is the same dict)
        self.health.record(
            StepTiming(
                index=self._step_index,
                deadline=now if deadline is None else deadline,
                lateness_s=max(0.0, lateness_s),
                stage_s=stages,
                total_s=t - t_start,
                overrun=False,
            )
        )
        state = self._build_state(command)
        self.latest = state
        for p in self.publishers:
            try:
                p.publish(state)
            except Exception:  # a viewer problem must never stop the car's loop
                log.exception("publisher %r failed", p)
        if self.recorder is not None:
            record.update(_estimate_record(state))
            if self.last_perceived.image is not None and self.last_perceived.newest_stamp:
                self.recorder.write_frame(
                    self.last_perceived.newest_stamp, self.last_perceived.image
                )
            try:
                self.recorder.write_step(record)
            except Exception:
                log.exception("recorder failed; recording stops")
                self.recorder = None
        stages["publish"] = time.perf_counter() - t
        if self.health.recent and self.health.recent[-1].index == self._step_index:
            self.health.recent[-1] = dataclasses.replace(
                self.health.recent[-1], total_s=time.perf_counter() - t_start
            )
        return state

    def _estimate(self, now: float, perceived: Perceived, record: dict[str, Any]) -> None:
        """Predict with the control applied since the last step, correct at the readings' time."""
        obs = sorted(perceived.observations, key=lambda o: o.stamp)
        t_prev = self._t_last
        t_obs = float(np.median([o.stamp for o in obs])) if obs else now
        t_obs = min(max(t_obs, t_prev), now)
        for dt, u in self._control_pieces(t_prev, t_obs):
            self._predict(dt, u, record)
        for o in obs:
            new = not self.ekf.has_landmark(o.landmark_id)
            R = np.asarray(o.covariance, dtype=float)
            try:
                result = self.ekf.update(o.landmark_id, o.z, R, o.sensor_offset)
            except ValueError as exc:  # refused (non-finite, degenerate); the state is unchanged
                self.health.observations_refused += 1
                log.warning("observation of landmark %s refused: %s", o.landmark_id, exc)
                continue
            record["ops"].append(
                {
                    "op": "update",
                    "id": int(o.landmark_id),
                    "z": [float(o.range_m), float(o.bearing_rad)],
                    "R": R.tolist(),
                    "offset": [float(v) for v in o.sensor_offset],
                }
            )
            if new:
                self.health.observations_new += 1
            elif result.accepted:
                self.health.observations_accepted += 1
            else:
                self.health.observations_gated += 1
        for dt, u in self._control_pieces(t_obs, now):
            self._predict(dt, u, record)
        self._forget_controls_before(now)
        self._t_last = now
        self.health.frames_used += perceived.frames_used
        self.health.foreign_codes += perceived.foreign_codes
        pose = self.ekf.pose
        self._trail.append((float(pose[0]), float(pose[1]), float(pose[2])))

    def _predict(self, dt: float, u: tuple[float, float], record: dict[str, Any]) -> None:
        if dt <= 0.0:
            return
        v, gamma = u
        s = self.settings
        sv = s.speed_sigma_frac * abs(v) + s.speed_sigma_min
        U = np.diag([sv**2, s.steering_sigma**2])
        self.ekf.predict(self.model, np.array([v, gamma]), U, dt)
        record["ops"].append(
            {
                "op": "predict",
                "u": [v, gamma],
                "U": U.tolist(),
                "dt": dt,
                "wheelbase": self.model.wheelbase,
            }
        )

    def _actuate(self, speed: float, steering: float, epoch: int) -> tuple[float, float]:
        with self._drive_lock:
            if epoch != self._stop_epoch or self.fault is not None:
                return (0.0, 0.0)  # a stop came in while this step computed: obey the stop
            if self.navigator.mode == "idle":
                if self._applied != (0.0, 0.0):
                    self.car.drive.stop()
                    self._set_applied((0.0, 0.0))
                return (0.0, 0.0)
            state = self.car.drive.apply(speed, steering)
            self._set_applied((state.speed, state.steering))
            return self._applied

    def _set_applied(self, u: tuple[float, float]) -> None:
        """Note a change of the applied control (callers hold the drive lock)."""
        self._applied = u
        self._controls.append((self.car.clock.now(), u))

    def _control_pieces(self, t0: float, t1: float) -> list[tuple[float, tuple[float, float]]]:
        """``(duration, control)`` pieces covering [t0, t1] from the control history."""
        with self._drive_lock:
            history = list(self._controls)
        pieces = []
        for k, (t, u) in enumerate(history):
            end = history[k + 1][0] if k + 1 < len(history) else math.inf
            lo, hi = max(t, t0), min(end, t1)
            if hi > lo:
                pieces.append((hi - lo, u))
        return pieces

    def _forget_controls_before(self, t: float) -> None:
        """Keep the control in force at ``t`` and what came after it."""
        with self._drive_lock:
            k = 0
            while k + 1 < len(self._controls) and self._controls[k + 1][0] <= t:
                k += 1
            del self._controls[:k]

    def _watchdog(self) -> None:
        if self.fault is not None:
            return
        stale = self.car.camera.staleness()
        self.health.camera_staleness_s = stale
        s = self.settings
        running_for = self.car.clock.now() - self._started_at
        if s.watch_camera and stale > s.camera_stale_s and running_for > s.camera_stale_s:
            self._enter_fault(
                f"camera: no frame for {stale:.1f} s (limit {s.camera_stale_s:.1f} s); "
                "check the USB cable and that no other program holds the camera"
            )
        elif self.health.overrun_streak >= s.overrun_streak:
            self._enter_fault(
                f"loop: {self.health.overrun_streak} overruns in a row (period "
                f"{s.period_s:.2f} s); lower loop.frames_per_step or raise loop.period_s"
            )
        state = self.car.drive.state
        if state.fault is not None:
            self.health.drive_faults += 1
            self._enter_fault(f"drive: {state.fault}")

    # -- publishing ----------------------------------------------------------------------------
    def _build_state(self, command: tuple[float, float]) -> LoopState:
        with self._lock:
            snap = self.ekf.snapshot(self.car.clock.now())
            landmarks = tuple(
                LandmarkEstimate(int(i), m.copy(), c.copy())
                for i, m, c in zip(snap.landmark_ids, snap.landmark_means, snap.landmark_covs)
            )
            path = self.navigator.path.waypoints.copy() if self.navigator.path else None
            truth = None
            if self.car.truth is not None:
                truth = Truth(
                    self.car.truth.true_pose().copy(),
                    {
                        int(k): np.asarray(v, float)
                        for k, v in self.car.truth.true_landmarks().items()
                    },
                )
            return LoopState(
                step=self._step_index,
                stamp=snap.stamp,
                mode=self.navigator.mode,
                fault=self.fault,
                simulated=self.car.simulated,
                pose=snap.pose.copy(),
                pose_cov=snap.pose_cov.copy(),
                landmarks=landmarks,
                trail=np.array(self._trail, dtype=float).reshape(-1, 3),
                path=path,
                route=self.navigator.route,
                command=command,
                health=self.health.summary(),
                truth=truth,
                surveyed=self.surveyed,
                message=self.message,
            )

    def _republish(self) -> None:
        state = self._build_state(self.latest.command if self.navigator.mode != "idle" else (0, 0))
        self.latest = state
        for p in self.publishers:
            try:
                p.publish(state)
            except Exception:
                log.exception("publisher %r failed", p)

    # -- running -------------------------------------------------------------------------------
    async def run(self, should_stop: Callable[[], bool] | None = None) -> None:
        """Run steps on absolute deadlines until :meth:`shutdown` (or ``should_stop()``)."""
        self._running = True
        loop = asyncio.get_running_loop()
        clock = self.car.clock
        period = self.settings.period_s
        start = clock.now()
        k = 0
        try:
            while self._running and not (should_stop and should_stop()):
                deadline = start + k * period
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
            self.car.drive.stop()

    def shutdown(self) -> None:
        """End :meth:`run` after the current step; the motors are stopped."""
        self._running = False
        self.stop("service stopping")
        self._executor.shutdown(wait=True, cancel_futures=True)
        self.perception.close()


def _map_view(snap: Any) -> MapView:
    return MapView(
        np.asarray(snap.landmark_means, dtype=float).reshape(-1, 2),
        np.asarray(snap.landmark_covs, dtype=float).reshape(-1, 2, 2),
    )


def _estimate_record(state: LoopState) -> dict[str, Any]:
    return {
        "pose": state.pose.tolist(),
        "pose_cov": state.pose_cov.tolist(),
        "landmarks": {str(lm.landmark_id): lm.mean.tolist() for lm in state.landmarks},
        "command": list(state.command),
        "mode": state.mode,
        "fault": state.fault,
    }
