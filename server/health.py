"""Loop health: how late each step started, how long its stages took, overruns (the real-time
shell's :class:`LoopHealth`), and what estimation made of perception (the core's
:class:`CoreHealth`: observation counts, frames decoded and tracked, perception's CPU and budget,
the degraded state)."""

from __future__ import annotations

import dataclasses
from collections import deque
from dataclasses import dataclass, field

STAGES = ("perception", "core", "actuation", "publish")
PERCEPTION_WINDOW = 120  # steps over which perception's CPU time is summarised


def percentile(ordered: list[float], q: float) -> float:
    """The ``q``-th percentile of an ascending list, interpolated linearly as numpy's default
    (0.0 for no values). Plain Python: ``np.percentile`` costs far more on a few hundred."""
    if not ordered:
        return 0.0
    pos = (len(ordered) - 1) * q / 100.0
    lo = int(pos)
    hi = min(lo + 1, len(ordered) - 1)
    return ordered[lo] + (ordered[hi] - ordered[lo]) * (pos - lo)


@dataclass(frozen=True)
class StepTiming:
    """One step: its index, the deadline it was scheduled for, how late it started and stages."""

    index: int
    deadline: float
    lateness_s: float
    stage_s: dict[str, float]
    total_s: float
    overrun: bool
    cpu_s: float = 0.0  # CPU the step cost: the loop's thread and the vision pipeline's


@dataclass
class LoopHealth:
    """Running statistics over the last ``window`` steps (for the dashboard's chart)."""

    period_s: float
    window: int = 240
    steps: int = 0
    overruns: int = 0
    overrun_streak: int = 0
    drive_faults: int = 0
    cpu_holds: int = 0  # times the car stood for a loop thread starved of CPU (server.starvation)
    camera_staleness_s: float = float("inf")
    recent: deque[StepTiming] = field(default_factory=deque)

    def record(self, timing: StepTiming) -> None:
        self.steps += 1
        self.recent.append(timing)
        while len(self.recent) > self.window:
            self.recent.popleft()

    def end_of_step(self, overrun: bool) -> None:
        """The scheduler's verdict on the last recorded step: it ended after the next deadline."""
        if not overrun:
            self.overrun_streak = 0
            return
        self.overruns += 1
        self.overrun_streak += 1
        if self.recent:
            self.recent[-1] = dataclasses.replace(self.recent[-1], overrun=True)

    def summary(self) -> dict[str, object]:
        """A JSON-ready dict: jitter percentiles in ms, mean stage times, counters, the chart."""
        recent = list(self.recent)  # one atomic copy: the loop's thread appends meanwhile
        late = sorted(t.lateness_s * 1e3 for t in recent)
        totals = [t.total_s * 1e3 for t in recent]
        sums = dict.fromkeys(STAGES, 0.0)
        for t in recent:  # one pass in plain Python: a few stages of a few hundred steps
            for name, seconds in list(t.stage_s.items()):
                if name in sums:
                    sums[name] += seconds
        stages = {s: 1e3 * v / len(recent) if recent else 0.0 for s, v in sums.items()}
        chart = [
            {
                "i": t.index,
                "late_ms": t.lateness_s * 1e3,
                "step_ms": t.total_s * 1e3,
                "perception_ms": t.stage_s.get("perception", 0.0) * 1e3,
                "cpu_ms": t.cpu_s * 1e3,
            }
            for t in recent[-60:]
        ]
        stale = self.camera_staleness_s
        return {
            "period_s": self.period_s,
            "steps": self.steps,
            "jitter_p50_ms": percentile(late, 50.0),
            "jitter_p99_ms": percentile(late, 99.0),
            "step_ms_mean": sum(totals) / len(totals) if totals else 0.0,
            "step_ms_max": max(totals, default=0.0),
            "stage_ms": stages,
            "overruns": self.overruns,
            "overrun_streak": self.overrun_streak,
            "drive_faults": self.drive_faults,
            "cpu_holds": self.cpu_holds,
            "camera_staleness_s": None if stale == float("inf") else stale,
            "chart": chart,
        }


@dataclass(frozen=True)
class PerceptionFigures:
    """How one step's perception spent its frames and CPU (from ``Perceived``)."""

    frames_decoded: int = 0
    frames_tracked: int = 0
    cpu_ms: float = 0.0
    budget_ms: float | None = None
    degraded: str | None = None
    at_minimum: bool = False


@dataclass
class CoreHealth:
    """What the estimator made of the steps: observation counts, perception's figures per step
    (the last one; its CPU mean and maximum over the last ``window`` steps) and the degraded
    state."""

    window: int = PERCEPTION_WINDOW
    frames_used: int = 0
    observations_accepted: int = 0
    observations_gated: int = 0
    observations_new: int = 0
    observations_refused: int = 0
    foreign_codes: int = 0
    frames_decoded: int = 0
    frames_tracked: int = 0
    degraded: str | None = None
    last: PerceptionFigures = field(default_factory=PerceptionFigures)
    cpu_ms_recent: deque[float] = field(default_factory=deque)

    @property
    def fused(self) -> int:
        """Readings fused so far: landmarks initialised and corrections accepted."""
        return self.observations_new + self.observations_accepted

    def perceived(self, figures: PerceptionFigures, frames_used: int, foreign: int) -> None:
        self.frames_used += frames_used
        self.foreign_codes += foreign
        self.frames_decoded += figures.frames_decoded
        self.frames_tracked += figures.frames_tracked
        self.last = figures
        self.cpu_ms_recent.append(figures.cpu_ms)
        while len(self.cpu_ms_recent) > self.window:
            self.cpu_ms_recent.popleft()

    def summary(self) -> dict[str, object]:
        """A JSON-ready dict (merged into the loop's health summary)."""
        cpu = list(self.cpu_ms_recent)  # a plain list: cheaper than numpy for a window this small
        last = self.last
        return {
            "frames_used": self.frames_used,
            "observations_accepted": self.observations_accepted,
            "observations_gated": self.observations_gated,
            "observations_new": self.observations_new,
            "observations_refused": self.observations_refused,
            "foreign_codes": self.foreign_codes,
            "degraded": self.degraded,
            "perception": {
                "frames_decoded": last.frames_decoded,
                "frames_tracked": last.frames_tracked,
                "cpu_ms": last.cpu_ms,
                "budget_ms": last.budget_ms,
                "at_minimum": last.at_minimum,
                "cpu_ms_mean": sum(cpu) / len(cpu) if cpu else 0.0,
                "cpu_ms_max": max(cpu) if cpu else 0.0,
                "frames_decoded_total": self.frames_decoded,
                "frames_tracked_total": self.frames_tracked,
            },
        }
