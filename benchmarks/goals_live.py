"""Goals in the live service on a Pi-class core: are they reached, and does anything touch a stand?

Starts ``picar-slam serve --sim --circle --no-record`` (the simulated car with its lag and noise,
the rendered camera and the real vision pipeline, collisions on) under ``../shared/tools/pi-core``
(one core made about as slow as a Raspberry Pi 4 core; ``--share K`` gives pi-core's K), lets
the circle form the map (every true landmark mapped, then 30 s more; at most ``--map-timeout``
s), stops, then sends ``--goals`` seeded random goals one after another through ``POST
/api/goal`` (every second one with a heading), each waited for until the route ends (a goal cut
short by a fault that is no contact - the loop's overruns, a perception worker replaced - is
cleared and sent again, up to ``FAULT_RESENDS`` times). A goal is drawn uniformly in the arena,
away from the walls and the true stands, at least ``MIN_TRIP_M`` from the car, and kept only
when ``POST /api/plan`` accepts it from where the car is (a reachable goal); the refusals of
``/api/plan`` are kept too, to check their wording. ``--circle-runs`` times, evenly among the
goals, the circle is started from where the last goal left the car (a random pose) and driven
for ``--circle-s`` seconds.

Figures (keys of ``--json``):

- ``goals``: goals sent; ``reached``: of them, those whose route ended ``reached`` with the
  simulator's true pose within 0.05 m of the goal and, for a goal with a heading, 10 deg of it;
- ``contacts``: collisions of the simulated body with a stand or the wall (the service's
  ``collision ...`` fault) while driving goals; ``circle_contacts`` the same in the circle runs;
  each is cleared so the run goes on;
- ``refused``: goals ``/api/goal`` refused (409), each reason kept;
- ``median_s_to_goal``: median wall time from the goal request to ``reached`` (reached goals);
- ``circle_runs``: circle runs started (a refused circle is no run; its reason is kept).

The table gives each goal's true errors and the estimate's own error there (``est m``), both
read once the car stands (:data:`SETTLE_STEPS` steps after the route ended: in the ending step
the car still moves until the stop reaches the motors): a goal the car reached by its estimate
but missed in truth is the estimator's miss, not the driver's. It also gives the time of all
goals by what the follower did (``track``, ``align``, ``final``, ``maneuver``; ``start``: the
request to the first step), from the phase lines of the service's log (``--log`` keeps it).

Every refusal and every goal that ended otherwise must carry a reason for the person at the
dashboard (:func:`server.goal_reasons.wording_problems` finds none of the developer's words in
it); the table lists them.

    .venv/bin/python benchmarks/goals_live.py [--goals 20] [--circle-runs 5] [--circle-s 60]
        [--seed 1] [--share K] [--cpu N] [--log FILE] [--json]

Goals (issue 12): >= 19/20 goals reached, 0 contacts in goals and circle runs, every refusal
with a user-facing reason; the whole run under 15 minutes.
"""

from __future__ import annotations

import argparse
import itertools
import math
import os
import re
import shutil
import signal
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from pi_class import PI_CORE, START_TIMEOUT_S, pi_core_share
from report import emit
from service_load import TOKEN, start_service, stop_service

from server.goal_reasons import wording_problems

POSITION_TOL_M = 0.05
HEADING_TOL_RAD = math.radians(10.0)
MIN_TRIP_M = 0.4  # a goal at least this far from the car
WALL_KEEP_M = 0.35  # goals drawn this far inside the walls
STAND_KEEP_M = 0.5  # and this far from every true stand centre
POLL_S = 0.5
MAP_SETTLE_S = 30.0  # the map has formed: every true landmark mapped, then this much more circle
DRAWS = 200  # candidate goals tried before giving up on one
FAULT_RESENDS = 3  # a goal cut short by a fault that is no contact (overruns) is sent again
FAULT_WAIT_S = 90.0  # how long a fault may last before the next request is sent all the same
SETTLE_STEPS = 2  # the true pose is read this many steps after the route ended (car standing)
SETTLE_S = 3.0  # waiting for those steps at most this long
NOT_READY = "not ready yet"
# the navigator's log line for each change of what the follower does (server.navigator)
PHASE_LINE = re.compile(
    r"^(?P<when>\d{4}-\d\d-\d\d \d\d:\d\d:\d\d),(?P<ms>\d{3}) INFO server\.navigator: "
    r"goal \d+: (?P<phase>(track|align|final|maneuver|idle)\S*)$",
    re.M,
)  # a perception fault that cannot be cleared yet


@dataclass(frozen=True)
class GoalResult:
    goal: tuple[float, float, float | None]
    state: str
    reason: str | None
    seconds: float
    true_error_m: float | None
    true_heading_error_deg: float | None
    reached: bool
    estimate_error_m: float | None = None  # the estimate's distance from the truth at the end
    span: tuple[float, float] = (0.0, 0.0)  # wall clock (time.time()) of the request and the end


@dataclass
class Run:
    results: list[GoalResult] = field(default_factory=list)
    refusals: list[str] = field(default_factory=list)  # /api/goal 409s
    plan_refusals: list[str] = field(default_factory=list)  # /api/plan 409s while drawing
    contacts: list[str] = field(default_factory=list)
    circle_contacts: list[str] = field(default_factory=list)
    circle_runs: int = 0
    circle_refusals: list[str] = field(default_factory=list)
    circle_ends: list[str] = field(default_factory=list)  # circles the guard ended early
    faults: list[str] = field(default_factory=list)  # faults that were no contact
    resends: int = 0  # goals sent again after such a fault
    map_formed_s: float | None = None
    landmarks_mapped: int = 0
    phase_s: dict[str, float] = field(default_factory=dict)  # seconds per follower phase


class Client:
    """The API as a user's script drives it (token in the header), with the fault check: every
    ``/api/state`` answer that shows a fault is looked at - a collision is counted in the
    contacts given, any other fault in ``faults`` (once each time one comes), and cleared as
    the fault says (not while it says its vision worker is "not ready yet")."""

    def __init__(self, base: str, faults: list[str]) -> None:
        self.faults = faults
        self.http = httpx.Client(
            base_url=base, timeout=30.0, headers={"Authorization": f"Bearer {TOKEN}"}
        )
        self.in_fault = False

    def state(self, contacts: list[str]) -> dict[str, Any]:
        s = dict(self.http.get("/api/state").json())
        fault = s.get("fault")
        if fault and not self.in_fault:
            seen = contacts if "collision" in fault else self.faults
            seen.append(f"step {s['step']}: {fault}")
            print(f"fault at step {s['step']}: {fault}", file=sys.stderr)
        self.in_fault = bool(fault)
        if fault and NOT_READY not in fault:
            self.http.post("/api/fault/clear")
        return s

    def wait_no_fault(self, contacts: list[str], timeout_s: float = FAULT_WAIT_S) -> None:
        """Until the service shows no fault (cleared as soon as it may be)."""
        end = time.monotonic() + timeout_s
        while self.state(contacts).get("fault") and time.monotonic() < end:
            time.sleep(POLL_S)


def true_errors(
    state: dict[str, Any], goal: tuple[float, float, float | None]
) -> tuple[float, float]:
    """Distance (m) and heading error (deg; 0 without a goal heading) of the true pose."""
    x, y, th = state["truth"]["pose"]
    d = math.hypot(x - goal[0], y - goal[1])
    if goal[2] is None:
        return d, 0.0
    return d, abs(math.degrees(math.atan2(math.sin(th - goal[2]), math.cos(th - goal[2]))))


def wait_for_map(c: Client, run: Run, timeout_s: float) -> None:
    """Drive the circle until every true landmark is mapped, and ``MAP_SETTLE_S`` more."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        s = c.state(run.contacts)
        if s["mode"] == "idle" and not s.get("fault"):  # a fault stopped the circle: again
            c.http.post("/api/start", json={"mode": "circle"})
        lms, truth = s["landmarks"], s["truth"]["landmarks"]
        run.landmarks_mapped = len(lms)
        if run.map_formed_s is None and len(lms) >= len(truth):
            run.map_formed_s = time.monotonic() - t0
        if run.map_formed_s is not None and time.monotonic() - t0 > run.map_formed_s + MAP_SETTLE_S:
            return
        time.sleep(2.0)


def draw_goal(
    c: Client, run: Run, rng: np.random.Generator, arena: list[float], with_heading: bool
) -> tuple[float, float, float | None] | None:
    """A random goal the planner accepts from where the car is (None after DRAWS tries)."""
    s = c.state(run.contacts)
    stands = np.array(list(s["truth"]["landmarks"].values()), dtype=float).reshape(-1, 2)
    here = np.array([s["pose"]["x"], s["pose"]["y"]])
    xmin, ymin, xmax, ymax = arena
    for _ in range(DRAWS):
        p = rng.uniform(
            [xmin + WALL_KEEP_M, ymin + WALL_KEEP_M], [xmax - WALL_KEEP_M, ymax - WALL_KEEP_M]
        )
        heading = float(rng.uniform(-math.pi, math.pi)) if with_heading else None
        if np.hypot(*(p - here)) < MIN_TRIP_M:
            continue
        if stands.size and np.min(np.hypot(*(stands - p).T)) < STAND_KEEP_M:
            continue
        x, y = round(float(p[0]), 3), round(float(p[1]), 3)
        goal = {"x": x, "y": y, "heading": heading}
        r = c.http.post("/api/plan", json={"goals": [goal]})
        if r.status_code == 200:
            return x, y, heading
        run.plan_refusals.append(str(r.json().get("detail")))
    return None


def drive_goal(
    c: Client, run: Run, goal: tuple[float, float, float | None], timeout_s: float
) -> None:
    """Send the goal and wait for its route to end (sent again after a fault not a contact)."""
    body = {"x": goal[0], "y": goal[1], "heading": goal[2]}
    t0, wall0 = time.monotonic(), time.time()
    for attempt in range(FAULT_RESENDS + 1):
        c.wait_no_fault(run.contacts)
        r = c.http.post("/api/goal", json=body)
        if r.status_code == 409 and "in fault" in str(r.json().get("detail")):
            c.wait_no_fault(run.contacts)  # a fault came between the poll and the goal: again
            r = c.http.post("/api/goal", json=body)
        if r.status_code != 200:
            run.refusals.append(f"{r.status_code}: {r.json().get('detail')}")
            run.results.append(
                GoalResult(goal, "refused", run.refusals[-1], 0.0, None, None, False)
            )
            return
        faults, contacts = len(run.faults), len(run.contacts)
        s = wait_route(c, run, t0 + timeout_s)
        if len(run.faults) == faults or len(run.contacts) > contacts or attempt == FAULT_RESENDS:
            break
        run.resends += 1
    seconds, span = time.monotonic() - t0, (wall0, time.time())
    route = s.get("route") or {}
    state = str(route.get("state", "none")) if s["mode"] != "goal" else "benchmark timeout"
    reason = route.get("reason") or (s.get("fault") and f"fault: {s['fault']}")
    s = standing(c, run, s)
    d, dh = true_errors(s, goal)
    ok = state == "reached" and d <= POSITION_TOL_M and dh <= math.degrees(HEADING_TOL_RAD)
    est = math.hypot(s["pose"]["x"] - s["truth"]["pose"][0], s["pose"]["y"] - s["truth"]["pose"][1])
    run.results.append(GoalResult(goal, state, reason, seconds, d, dh, ok, est, span))


def standing(c: Client, run: Run, ended: dict[str, Any]) -> dict[str, Any]:
    """The first state of a step after ``ended`` (the step whose route ended) begun with the
    car standing: in the ending step the car still moves until the stop reaches the motors and
    the published truth is taken later than the estimate, so the true pose and the estimate's
    error are read once the car stands (at most ``SETTLE_S`` later)."""
    end = time.monotonic() + SETTLE_S
    s = ended
    while time.monotonic() < end:
        if s["step"] >= ended["step"] + SETTLE_STEPS and s["command"] == [0.0, 0.0]:
            return s
        time.sleep(0.1)
        s = c.state(run.contacts)
    return s


def wait_route(c: Client, run: Run, until: float) -> dict[str, Any]:
    """Poll the state until the route ends (stopped at ``until``); the last state."""
    s = c.state(run.contacts)
    while time.monotonic() < until:
        route = s.get("route") or {}
        if s["mode"] != "goal" and route.get("state") != "driving":
            return s
        time.sleep(POLL_S)
        s = c.state(run.contacts)
    c.http.post("/api/stop")
    return s


def drive_circle(c: Client, run: Run, seconds: float) -> None:
    c.wait_no_fault(run.circle_contacts)
    r = c.http.post("/api/start", json={"mode": "circle"})
    if r.status_code != 200:
        run.circle_refusals.append(f"{r.status_code}: {r.json().get('detail')}")
        return
    run.circle_runs += 1
    t0 = time.monotonic()
    faulted = False
    while time.monotonic() - t0 < seconds:
        time.sleep(POLL_S)
        faults = len(run.faults)
        s = c.state(run.circle_contacts)
        faulted = faulted or len(run.faults) > faults
        if faulted and not s.get("fault"):  # a fault (not a contact) was cleared: drive on
            faulted = False
            c.http.post("/api/start", json={"mode": "circle"})
        elif s["mode"] != "circle" and not s.get("fault"):
            status = c.http.get("/api/status").json()
            run.circle_ends.append(f"after {time.monotonic() - t0:.0f} s: {status.get('message')}")
            break
    c.http.post("/api/stop")


def circle_after(goals: int, runs: int) -> set[int]:
    """After which goals (0-based) a circle run starts: evenly spread, the last after the last."""
    return {round((k + 1) * goals / runs) - 1 for k in range(runs)} if runs else set()


def drive(args: argparse.Namespace, base: str, arena: list[float]) -> Run:
    run = Run()
    c = Client(base, run.faults)
    wait_for_map(c, run, args.map_timeout)
    c.http.post("/api/stop")
    rng = np.random.default_rng(args.seed)
    circles = circle_after(args.goals, args.circle_runs)
    for i in range(args.goals):
        goal = draw_goal(c, run, rng, arena, with_heading=i % 2 == 1)
        if goal is None:
            run.results.append(
                GoalResult(
                    (math.nan, math.nan, None), "no goal drawn", None, 0.0, None, None, False
                )
            )
        else:
            drive_goal(c, run, goal, args.goal_timeout)
        r = run.results[-1]
        print(
            f"goal {i + 1}: {r.state} in {r.seconds:.0f} s, true error {r.true_error_m} m "
            f"{r.true_heading_error_deg} deg; {r.reason}",
            file=sys.stderr,
        )
        if i in circles:
            drive_circle(c, run, args.circle_s)
    return run


def measure(args: argparse.Namespace) -> dict[str, Any]:
    wrapper = [str(args.pi_core)] + (["--share", str(args.share)] if args.share else [])
    wrapper += (["--cpu", str(args.cpu)] if args.cpu is not None else []) + ["--"]
    t_start = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="picar-goals-live-") as d:
        proc, port, log = start_service(Path(d), "camera", wrapper)
        base = f"http://127.0.0.1:{port}"
        try:
            cfg = wait_config(base, proc, log)
            share = pi_core_share(log.read_text())
            run = drive(args, base, list(cfg["arena"]))
            status = httpx.get(f"{base}/api/status", timeout=30.0).json()
        finally:
            stop_service(proc)
            if args.log is not None:
                shutil.copyfile(log, args.log)
        run.phase_s = phase_seconds(log.read_text(), run.results)
    return summarise(args, run, share, status, time.monotonic() - t_start)


def phase_lines(text: str) -> list[tuple[float, str]]:
    """(wall clock, phase) of each line where the navigator logs what the follower does."""
    out = []
    for m in PHASE_LINE.finditer(text):
        t = time.mktime(time.strptime(m["when"], "%Y-%m-%d %H:%M:%S")) + int(m["ms"]) / 1e3
        out.append((t, m["phase"].split(":")[0]))
    return out


def phase_seconds(text: str, results: Sequence[GoalResult]) -> dict[str, float]:
    """Seconds of all goals spent in each phase of the follower (``track``, ``align``,
    ``final``, ``maneuver``; ``start``: from the request to the first step's phase, planning
    and the waits before it), from the service's log and each goal's wall-clock span."""
    lines = phase_lines(text)
    total: dict[str, float] = {}
    for r in results:
        t0, t1 = r.span
        inside = [(t, p) for t, p in lines if t0 <= t <= t1]
        marks = [(t0, "start"), *inside, (t1, "")]
        for (ta, pa), (tb, _) in itertools.pairwise(marks):
            total[pa] = total.get(pa, 0.0) + max(0.0, tb - ta)
    return total


def wait_config(base: str, proc: Any, log: Path) -> dict[str, Any]:
    end = time.monotonic() + START_TIMEOUT_S
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"the service exited:\n{log.read_text()[-3000:]}")
        try:
            return dict(httpx.get(f"{base}/api/config", timeout=2.0).json())
        except httpx.HTTPError:
            pass
        if time.monotonic() > end:
            raise RuntimeError(f"the service did not start within {START_TIMEOUT_S:.0f} s")
        time.sleep(0.5)


def summarise(
    args: argparse.Namespace, run: Run, share: int | None, status: dict[str, Any], wall_s: float
) -> dict[str, Any]:
    times = [r.seconds for r in run.results if r.reached]
    ended = [r.reason or "(no reason)" for r in run.results if r.state not in ("reached",)]
    worded = run.refusals + run.plan_refusals + run.circle_refusals + ended + run.circle_ends
    return {
        "goals": len(run.results),
        "reached": sum(r.reached for r in run.results),
        "contacts": len(run.contacts),
        "refused": len(run.refusals),
        "median_s_to_goal": float(np.median(times)) if times else None,
        "circle_runs": run.circle_runs,
        "circle_contacts": len(run.circle_contacts),
        # for the table only
        "_share": share,
        "_wall_s": wall_s,
        "_map_formed_s": run.map_formed_s,
        "_landmarks_mapped": run.landmarks_mapped,
        "_results": run.results,
        "_contact_list": run.contacts + run.circle_contacts,
        "_worded": worded,
        "_developer_worded": [w for w in worded if wording_problems(w)],
        "_circle_refusals": run.circle_refusals,
        "_circle_ends": run.circle_ends,
        "_plan_refusals": len(run.plan_refusals),
        "_faults": run.faults,
        "_resends": run.resends,
        "_overruns": status["health"].get("overruns"),
        "_steps": status.get("step"),
        "_loadavg": os.getloadavg(),
        "_phase_s": run.phase_s,
    }


def _f(v: float | None, fmt: str = ".3f") -> str:
    return "-" if v is None else format(v, fmt)


def table(r: dict[str, Any]) -> str:
    ok = lambda good: "ok" if good else "MISSED"  # noqa: E731
    g = r["goals"]
    lines = [
        f"Goals in the live service: the service got ~1/{r['_share']} of one core (pi-core); "
        f"whole run {r['_wall_s'] / 60:.1f} min; map formed after "
        f"{_f(r['_map_formed_s'], '.0f')} s of circling ({r['_landmarks_mapped']} landmarks)",
        f"machine load average {r['_loadavg'][0]:.1f} / {r['_loadavg'][1]:.1f} (1 / 5 min), "
        f"{os.cpu_count()} cores (shared: other work runs beside it); loop overruns "
        f"{r['_overruns']} in {r['_steps']} steps",
        "",
        f"{'figure':<26}{'value':>10}  goal",
        f"{'goals':<26}{g:>10d}",
        f"{'reached (true pose)':<26}{r['reached']:>10d}  >= {g - g // 20}  "
        f"{ok(r['reached'] >= g - g // 20)}",
        f"{'contacts':<26}{r['contacts']:>10d}  0  {ok(r['contacts'] == 0)}",
        f"{'refused':<26}{r['refused']:>10d}",
        f"{'median s to goal':<26}{_f(r['median_s_to_goal'], '.1f'):>10}",
        f"{'circle runs':<26}{r['circle_runs']:>10d}",
        f"{'circle contacts':<26}{r['circle_contacts']:>10d}  0  {ok(r['circle_contacts'] == 0)}",
        f"{'reasons for developers':<26}{len(r['_developer_worded']):>10d}  0  "
        f"{ok(not r['_developer_worded'])}",
        f"{'whole run [min]':<26}{r['_wall_s'] / 60:>10.1f}  < 15  {ok(r['_wall_s'] < 900)}",
        "",
        f"{'#':>3} {'goal x, y, heading':<26}{'end':<18}{'s':>6}{'true m':>8}{'deg':>6}"
        f"{'est m':>8}",
    ]
    for i, x in enumerate(r["_results"], 1):
        h = "-" if x.goal[2] is None else f"{math.degrees(x.goal[2]):.0f}"
        where = f"{x.goal[0]:.2f}, {x.goal[1]:.2f}, {h}"
        lines.append(
            f"{i:>3} {where:<26}{x.state:<18}{x.seconds:>6.0f}{_f(x.true_error_m):>8}"
            f"{_f(x.true_heading_error_deg, '.1f'):>6}{_f(x.estimate_error_m):>8}"
            + ("" if x.reached else "  NOT REACHED")
        )
    spent = sum(r["_phase_s"].values()) or 1.0
    lines.append(
        "time of all goals by phase (service log): "
        + ", ".join(
            f"{k} {v:.0f} s ({100 * v / spent:.0f} %)"
            for k, v in sorted(r["_phase_s"].items(), key=lambda kv: -kv[1])
        )
    )
    lines += [f"contact: {c}" for c in r["_contact_list"]]
    lines += [f"said: {w}" for w in r["_worded"]]
    lines += [f"developer words in: {w} ({wording_problems(w)})" for w in r["_developer_worded"]]
    lines.append(f"{r['_plan_refusals']} drawn goals refused by /api/plan (redrawn)")
    cut = sum(1 for x in r["_results"] if (x.reason or "").startswith("Stopped by a fault"))
    lines.append(
        f"{len(r['_faults'])} faults that were no contact (cleared), {r['_resends']} goals sent "
        f"again after one, {cut} goals still cut short by one after {FAULT_RESENDS} sends"
    )
    lines += [f"fault: {f}" for f in r["_faults"][:8]]
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--goals", type=int, default=20, help="goals sent (default 20)")
    ap.add_argument("--circle-runs", type=int, default=5, help="circle runs (default 5)")
    ap.add_argument("--circle-s", type=float, default=60.0, help="seconds each circle runs")
    ap.add_argument("--seed", type=int, default=1, help="seed of the random goals")
    ap.add_argument("--map-timeout", type=float, default=150.0, help="s of circling at most")
    ap.add_argument("--goal-timeout", type=float, default=120.0, help="s one goal may take")
    ap.add_argument("--share", type=int, default=0, help="pi-core's K (default: its calibration)")
    ap.add_argument("--cpu", type=int, default=None, help="the core pi-core pins to")
    ap.add_argument("--pi-core", type=Path, default=PI_CORE, help="the pi-core tool")
    ap.add_argument("--json", action="store_true", help="print one JSON object (table on stderr)")
    ap.add_argument("--log", type=Path, default=None, help="keep the service's log there")
    args = ap.parse_args()
    if not (0 <= args.goals <= 200 and 0 <= args.circle_runs <= args.goals):
        ap.error("keep it bounded: goals 0..200, circle runs 0..goals (each starts after a goal)")
    if not (0 < args.circle_s <= 600 and args.share >= 0):
        ap.error("--circle-s must be in (0, 600] s and --share a whole number >= 0")
    if not args.pi_core.is_file():
        ap.error(f"pi-core not found at {args.pi_core}: give its path with --pi-core")
    # a TERM ends the run as Ctrl-C does: the service is stopped on the way out
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    result = measure(args)
    emit(result, table(result), args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
