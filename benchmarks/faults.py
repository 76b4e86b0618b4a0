"""Fault injection into the running service on the simulated car (real-time clock, the vision
pipeline in its own process, recording on): how soon the motors are commanded to stop, whether
the reason is shown, whether the service drives again, and what a kill -9 of the service loses.

Faults (``--trials`` each, default 10), each injected at a random phase of the period while the
car drives its circle, behind the interfaces a real car has:

- ``camera drop``: the camera delivers no frames (a dropped USB stream) until it comes back;
- ``camera stall``: no frames and a read that blocks in the caller for 1.5 s (a hung driver);
- ``drive fault / I2C error``: the PCA9685 stops answering (Errno 121, the real drive's message);
- ``estimator exception``: the filter's prediction raises once (timed from the raise);
- ``perception worker hung`` / ``killed``: SIGSTOP / SIGKILL to the vision worker;
- ``disk full``: the log's writes fail with ENOSPC (a file object at the recorder's seam);
- ``CPU starvation``: the service pinned to one core where 8 busy processes start at once, at a
  higher priority (nice -10, when run as root);
- ``kill -9 of the service``: a service in a subprocess killed at a random time; the log's loss
  is the time from the last recorded step's stamp to the kill, the log must replay up to the
  cut, and no process of the service may be left (its ``recovered``: trials that left none).

``stopped_s_max``: the longest from the injection to the motors commanded to stop (the drive's
first stop call after it, stamped in the caller's thread; or the drive's state polled every
5 ms, when that saw the motors stopped first). ``reason_shown``: the
published state's fault names the fault (or its message, for the CPU's hold: a starved loop
stops the car and stands until the CPU is free, a fault only after a whole second).
``recovered``: after the fault ends on the car's side (the camera back, the bus answering, the
new vision worker running, the CPU free), the user clears the fault and starts the circle, and
the car drives within 5 s.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/faults.py [--trials 10] [--json]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import errno
import json
import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Awaitable, Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from tempfile import TemporaryDirectory
from typing import IO, Any, cast

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hardware.sim.camera import SimCamera  # noqa: E402
from hardware.sim.drive import SimDrive  # noqa: E402
from server.config import ServiceConfig, with_overrides  # noqa: E402
from server.perception import CameraPerception  # noqa: E402
from server.recorder import Recorder, open_file, read_recording  # noqa: E402
from server.replay import replay  # noqa: E402
from server.service import Service, build_service  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
PERIOD_S = 0.5
# the trial polls the service's state this often, on the service's own event loop: it only ends
# a wait (a stop is timed by the drive's own stamp of the call) and times the one stop that comes
# without a call (a drive fault). Faster polling is load a real service does not have: every
# poll takes the interpreter lock, and on a starved core it is one more thread of the service
# that can hold it while waiting for a CPU, keeping the supervisor out (at 5 ms, stops came up
# to a second late under CPU starvation)
POLL_S = 0.02
STOP_LIMIT_S = 10.0  # a trial whose motors are not stopped by then counts as never (inf)
SHOWN_LIMIT_S = 2.0
RESTART_LIMIT_S = 60.0
DRIVE_AGAIN_S = 5.0
SETTLE_S = 0.5  # after a fault ends on the car's side, before the user clears it
STALL_S = 1.5
SPINNERS = 8
STARVE_CPU = 1  # the core the service and the spinners share during CPU starvation
PERIOD_ENV = "PICAR_FAULTS_PERIOD_S"  # how the kill -9 children learn --period
SETTINGS: dict[str, dict[str, float]] = {
    "loop": {"frames_per_step": 4, "period_s": float(os.environ.get(PERIOD_ENV, PERIOD_S))},
    "sim": {"camera_fps": 8.0},
}


@dataclass
class Trial:
    fault: str
    n: int
    stopped_s_max: float | None
    reason_shown: int | None  # None: nothing to show (the service is gone)
    recovered: int


def _config(tmp: str, record: bool) -> ServiceConfig:
    return with_overrides(
        ServiceConfig(),
        car={"kind": "sim", "sensor": "camera", "realtime": True},
        record={"enabled": record, "directory": f"{tmp}/runs"},
        service={"token": "t" * 24, "token_file": f"{tmp}/token"},
        **SETTINGS,
    )


class FillableDisk:
    """The recorder's files on a disk that fills up when told (``full``): their writes and
    flushes raise ENOSPC, as a full disk's do."""

    def __init__(self) -> None:
        self.full = False

    def opener(self, path: Path, mode: str) -> IO[Any]:
        return cast(IO[Any], _FillableFile(open_file(path, mode), self))


class _FillableFile:
    def __init__(self, fh: IO[Any], disk: FillableDisk) -> None:
        self._fh = fh
        self._disk = disk

    def _check(self) -> None:
        if self._disk.full:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def write(self, data: Any) -> int:
        self._check()
        return self._fh.write(data)

    def flush(self) -> None:
        self._check()
        self._fh.flush()

    def tell(self) -> int:
        return self._fh.tell()

    def close(self) -> None:
        self._fh.close()


@dataclass
class Injected:
    """A fault as injected: when it happened (monotonic; None until it does), how it ends on
    the car's side, and the words the shown fault names it by (any of them)."""

    words: tuple[str, ...]
    end: Callable[[], Awaitable[None]]
    at: list[float] = field(default_factory=list)

    @property
    def t0(self) -> float | None:
        return self.at[0] if self.at else None


async def _until(cond: Callable[[], bool], limit_s: float) -> float | None:
    """The monotonic time ``cond()`` first held (polled), None if not within ``limit_s``."""
    t_end = time.monotonic() + limit_s
    while time.monotonic() < t_end:
        if cond():
            return time.monotonic()
        await asyncio.sleep(POLL_S)
    return None


async def _driving_for(svc: Service, span_s: float, limit_s: float) -> None:
    """Until the motors have run for ``span_s`` without a stop (at most ``limit_s``)."""
    t_end = time.monotonic() + limit_s
    since: float | None = None
    while time.monotonic() < t_end:
        now = time.monotonic()
        if svc.car.drive.state.speed == 0.0:
            since = None
        elif since is None:
            since = now
        elif now - since >= span_s:
            return
        await asyncio.sleep(POLL_S)


async def _nothing() -> None:
    pass


async def _drive(svc: Service) -> bool:
    """What a user does: clear the fault, start the circle; the car drives within 5 s."""
    loop = svc.loop
    if loop.fault is not None:
        loop.clear_fault()
    try:
        loop.start_circle()
    except RuntimeError:
        return False
    return await _until(lambda: svc.car.drive.state.speed > 0, DRIVE_AGAIN_S) is not None


class Injector:
    """The faults, each a method that injects one into the running service."""

    def __init__(self, svc: Service, disk: FillableDisk, tmp: str) -> None:
        self.svc = svc
        self.disk = disk
        self.tmp = tmp
        self.trial = 0
        camera, drive = svc.car.camera, svc.car.drive
        assert isinstance(camera, SimCamera) and isinstance(drive, SimDrive)
        self.camera, self.drive = camera, drive

    def _now(self, words: tuple[str, ...], end: Callable[[], Awaitable[None]]) -> Injected:
        return Injected(words, end, [time.monotonic()])

    async def _camera_back(self) -> None:
        self.camera.resume()

    async def camera_drop(self) -> Injected:
        self.camera.drop_frames()
        return self._now(("camera: no frame",), self._camera_back)

    async def camera_stall(self) -> Injected:
        self.camera.stall(STALL_S)
        return self._now(("camera: no frame", "perception stage"), self._camera_back)

    async def i2c_error(self) -> Injected:
        async def end() -> None:
            self.drive.clear_fault()

        self.drive.inject_i2c_error()
        return self._now(("I2C error 121",), end)

    async def estimator_exception(self) -> Injected:
        ekf = self.svc.loop.ekf
        original = ekf.predict
        injected = Injected(("FloatingPointError",), _nothing)

        def predict(*args: Any, **kwargs: Any) -> Any:
            if not injected.at:
                ekf.predict = original  # type: ignore[method-assign]
                injected.at.append(time.monotonic())
                raise FloatingPointError("injected: the covariance is not finite")
            return original(*args, **kwargs)

        ekf.predict = predict  # type: ignore[method-assign]
        return injected

    async def _worker(self, sig: signal.Signals, words: tuple[str, ...]) -> Injected:
        perception = self.svc.loop.perception
        assert isinstance(perception, CameraPerception)

        async def back() -> None:
            await _until(
                lambda: "new vision worker is running" in (self.svc.loop.fault or ""),
                RESTART_LIMIT_S,
            )

        (pid,) = perception.worker_pids
        os.kill(pid, sig)
        return self._now(words, back)

    async def worker_hung(self) -> Injected:
        return await self._worker(signal.SIGSTOP, ("vision worker is stopped", "did not answer"))

    async def worker_killed(self) -> Injected:
        return await self._worker(signal.SIGKILL, ("vision worker died",))

    async def disk_full(self) -> Injected:
        self.trial += 1
        self.disk.full = False
        recorder = Recorder(
            Path(self.tmp) / "disk" / str(self.trial),
            {"trial": self.trial},
            opener=self.disk.opener,
        )
        self.svc.loop.recorder = recorder
        await asyncio.sleep(PERIOD_S)  # a step or two are written

        async def end() -> None:
            recorder.close()  # the cut log stays; the car drives on without one
            self.disk.full = False

        self.disk.full = True
        return self._now(("recording: the log could not be written", "No space left"), end)

    async def cpu_starvation(self) -> Injected:
        # off the event loop: it is the service's, and a step that cannot start is a CPU hold
        spinners = await asyncio.to_thread(_stopped_spinners, SPINNERS, STARVE_CPU)
        everything = os.sched_getaffinity(0)
        pids = [os.getpid(), *_worker_pids(self.svc)]
        _pin(pids, {STARVE_CPU})
        # moved to the shared core, the service may be held for a moment (the machine's other
        # work runs there too): the fault is injected into a car that drives again
        await _driving_for(self.svc, PERIOD_S, RESTART_LIMIT_S)

        async def end() -> None:
            for p in spinners:
                p.kill()
                p.wait()
            _pin([os.getpid(), *_worker_pids(self.svc)], everything)

        for p in spinners:
            os.kill(p.pid, signal.SIGCONT)
        return self._now(("cpu: the", "deadline", "did not answer", "vision worker"), end)


def _worker_pids(svc: Service) -> list[int]:
    perception = svc.loop.perception
    return perception.worker_pids if isinstance(perception, CameraPerception) else []


# busy processes at a higher priority (nice -10, as root; else at the service's own)
SPIN = (
    "import contextlib, os, signal\n"
    "with contextlib.suppress(PermissionError):\n    os.nice(-10)\n"
    "os.kill(os.getpid(), signal.SIGSTOP)\nwhile True:\n    pass\n"
)


def _stopped_spinners(n: int, cpu: int) -> list[subprocess.Popen[bytes]]:
    """``n`` busy processes on core ``cpu``, each stopped before its first spin (SIGCONT).
    They start up on another core and move to ``cpu`` once stopped: eight interpreters
    starting on the service's core would starve it before the fault is injected."""
    spawn_cpus = (set(range(os.cpu_count() or 1)) - {cpu}) or {cpu}
    procs = []
    for _ in range(n):
        p = subprocess.Popen([sys.executable, "-c", SPIN], preexec_fn=lambda: _pin([0], spawn_cpus))
        procs.append(p)
    t_end = time.monotonic() + 30.0
    while time.monotonic() < t_end and not all(_state(p.pid) == "T" for p in procs):
        time.sleep(0.01)
    _pin([p.pid for p in procs], {cpu})
    return procs


def _pin(pids: list[int], cpus: set[int]) -> None:
    """Every thread of each process onto ``cpus`` (a thread's affinity is its own)."""
    for pid in pids:
        tasks = [pid] if pid == 0 else [int(t) for t in os.listdir(f"/proc/{pid}/task")]
        for tid in tasks:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.sched_setaffinity(tid, cpus)


def _state(pid: int) -> str | None:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[-1].split()[0]
    except (OSError, IndexError):
        return None


FAULTS: dict[str, Callable[[Injector], Awaitable[Injected]]] = {
    "camera drop": Injector.camera_drop,
    "camera stall": Injector.camera_stall,
    "drive fault / I2C error": Injector.i2c_error,
    "estimator exception": Injector.estimator_exception,
    "perception worker hung": Injector.worker_hung,
    "perception worker killed": Injector.worker_killed,
    "disk full": Injector.disk_full,
    "CPU starvation": Injector.cpu_starvation,
}


async def _trial(
    svc: Service,
    inject: Callable[[Injector], Awaitable[Injected]],
    injector: Injector,
    rng: random.Random,
) -> tuple[float, bool, bool]:
    """(seconds from the fault to the motors stopped, reason shown, drove again)."""
    if not await _recover(svc):  # counted as failed whole (not stopped, shown, recovered)
        print(f"faults: the car does not drive before a trial: {svc.loop.fault}", file=sys.stderr)
        return float("inf"), False, False
    await asyncio.sleep(rng.uniform(PERIOD_S, 2 * PERIOD_S))
    injected = await inject(injector)
    stopped = await _until(lambda: svc.car.drive.state.speed == 0.0, STOP_LIMIT_S)
    t0 = injected.t0
    took = (
        float("inf")
        if stopped is None or t0 is None
        else _stop_commanded(injector, t0, stopped) - t0
    )
    shown = await _until(lambda: _shows(svc, injected.words), SHOWN_LIMIT_S)
    await injected.end()
    await asyncio.sleep(SETTLE_S)
    return took, shown is not None, await _recover(svc)


def _stop_commanded(injector: Injector, t0: float, seen: float) -> float:
    """When the motors were commanded to stop after ``t0``: the drive's first stop call, or
    when the poll saw them stopped (a drive fault stops them without a call), the earlier."""
    calls = [t for t in injector.drive.stop_times if t >= t0]
    return min([seen, *calls])


def _shows(svc: Service, words: tuple[str, ...]) -> bool:
    """The dashboard names the fault: in its fault, or (a hold, which needs no clearing) in
    its message."""
    state = svc.loop.latest
    shown = f"{state.fault or ''}\n{state.message or ''}"
    return any(w in shown for w in words)


async def _recover(svc: Service) -> bool:
    """What a user does until the car drives on (within RESTART_LIMIT_S): waits while the
    dashboard says a new vision worker is starting, clears the fault, starts the circle, and
    looks that the car still drives a second later (else clears again)."""
    t_end = time.monotonic() + RESTART_LIMIT_S
    while time.monotonic() < t_end:
        if "is starting" not in (svc.loop.fault or "") and await _drive(svc):
            await asyncio.sleep(2 * PERIOD_S)
            if svc.loop.fault is None and svc.car.drive.state.speed > 0:
                return True
        await asyncio.sleep(0.1)
    return False


async def service_faults(trials: int, seed: int, names: list[str]) -> list[Trial]:
    rng = random.Random(seed)
    out = []
    with TemporaryDirectory() as tmp:
        disk = FillableDisk()
        svc = build_service(_config(tmp, record=True), opener=disk.opener)
        await svc.start(with_viser=False)
        injector = Injector(svc, disk, tmp)
        try:
            for name in names:
                stops, shown, recovered = [], 0, 0
                for k in range(trials):
                    took, r, ok = await _trial(svc, FAULTS[name], injector, rng)
                    print(  # progress (stderr): a cut-short run still says what it measured
                        f"faults: {name} trial {k + 1}: stopped after {took:.3f} s, "
                        f"reason shown {r}, recovered {ok}",
                        file=sys.stderr,
                        flush=True,
                    )
                    stops.append(took)
                    shown += r
                    recovered += ok
                out.append(Trial(name, trials, max(stops), shown, recovered))
        finally:
            await svc.stop()
    return out


CHILD = textwrap.dedent(
    """
    import asyncio, json, sys, time
    sys.path.insert(0, sys.argv[2])
    from benchmarks.faults import _config
    from server.service import build_service

    async def main():
        svc = build_service(_config(sys.argv[1], record=True))
        await svc.start(with_viser=False)
        offset = time.time() - svc.car.clock.now()
        pids = svc.loop.perception.worker_pids
        print(json.dumps({"log": str(svc.recorder.path), "offset": offset, "workers": pids}),
              flush=True)
        svc.loop.start_circle()
        await asyncio.sleep(3600)

    asyncio.run(main())
    """
)


def _alive(pid: int) -> bool:
    return _state(pid) not in (None, "Z")


def _descendants(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-e", "-o", "pid=,ppid="], capture_output=True, text=True)
    pairs = [tuple(map(int, line.split())) for line in out.stdout.splitlines() if line.strip()]
    found, frontier = [], [pid]
    while frontier:
        p = frontier.pop()
        kids = [c for c, pp in pairs if pp == p]
        found += kids
        frontier += kids
    return found


def kill9_trial(rng: random.Random) -> tuple[float, bool, int]:
    """(log lost in s, the log replays up to the cut, processes left behind)."""
    with TemporaryDirectory() as tmp:
        proc = subprocess.Popen(
            [sys.executable, "-c", CHILD, tmp, str(REPO)],
            cwd=REPO,
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            assert proc.stdout is not None
            info = json.loads(proc.stdout.readline())
            time.sleep(rng.uniform(2.0, 4.0))
            children = _descendants(proc.pid)
            t_kill = time.time()
            proc.kill()
            proc.wait()
        finally:
            proc.kill()
        time.sleep(2.0)
        left = sum(_alive(c) for c in children)
        try:
            result = replay(info["log"])
            replays = result.max_pose_diff <= 1e-9 and result.max_landmark_diff <= 1e-9
            steps = read_recording(info["log"]).steps
            last = info["offset"] + steps[-1].stamp if steps else float("-inf")
        except (OSError, ValueError):
            return float("inf"), False, left
        return t_kill - last, replays, left


def main() -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    ap.add_argument(
        "--period", type=float, default=PERIOD_S, help="the loop's period (s); default 0.5"
    )
    ap.add_argument(
        "--faults", nargs="*", choices=[*FAULTS, "kill -9"], default=None, help="default: all"
    )
    args = ap.parse_args()
    names = list(FAULTS) if args.faults is None else [f for f in args.faults if f in FAULTS]
    SETTINGS["loop"]["period_s"] = args.period  # the kill -9 children are told below
    os.environ[PERIOD_ENV] = str(args.period)
    load = os.getloadavg()[0]
    trials = asyncio.run(service_faults(args.trials, args.seed, names)) if names else []
    out: dict[str, Any] = {"trials": trials, "kill9_log_loss_s_max": None, "kill9_replayable": 0}
    if args.faults is None or "kill -9" in args.faults:
        rng = random.Random(args.seed + 1)
        kills = []
        for k in range(args.trials):
            kills.append(kill9_trial(rng))
            print(f"faults: kill -9 trial {k + 1}: {kills[-1]}", file=sys.stderr, flush=True)
        clean = sum(k[2] == 0 for k in kills)
        trials.append(Trial("kill -9 of the service", args.trials, None, None, clean))
        out["kill9_log_loss_s_max"] = max(k[0] for k in kills)
        out["kill9_replayable"] = sum(k[1] for k in kills)
    out["trials"] = [asdict(t) for t in trials]
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"load average (1 min) at the start: {load:.2f} on {os.cpu_count()} cores")
    print(f"{'fault':28} {'n':>3} {'stopped_s_max':>14} {'reason':>7} {'recovered':>10}")
    for t in trials:
        stop = "-" if t.stopped_s_max is None else f"{t.stopped_s_max:.3f}"
        shown = "-" if t.reason_shown is None else str(t.reason_shown)
        print(f"{t.fault:28} {t.n:>3} {stop:>14} {shown:>7} {t.recovered:>10}")
    if out["kill9_log_loss_s_max"] is not None:
        print(
            f"kill -9: log lost at most {out['kill9_log_loss_s_max']:.3f} s, "
            f"{out['kill9_replayable']}/{args.trials} logs replay"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
