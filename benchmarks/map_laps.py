"""How the map converges lap after lap on the simulated car, free of the machine's load.

Builds the service as ``picar-slam serve --sim`` does (the default world, the rendered camera
and the real vision pipeline in its worker process), but on the simulated clock (``car.realtime
= false``): each step runs to its end however long the machine takes, so a busy machine changes
nothing but the wall time. Drives the circle (the anchored start first) for ``--minutes`` of
simulated time and reports the dashboard's own lap chart (``/api/state``'s ``laps``,
``server/laps.py``) and the landmark error against the simulator's truth at the end.
``benchmarks/pi_class.py`` measures the same figures live under a Pi-class core.

Figures (keys of ``--json``): ``steps``, ``laps``, ``semi_major_lap1_m`` and
``semi_major_last_m`` (the mean 95 % semi-major axis at the end of lap 1 and of the last full
lap; null without one), ``landmarks_mapped``, ``landmark_error_mean_m``, ``faults``, ``seconds``.

    .venv/bin/python benchmarks/map_laps.py [--minutes 3] [--seed 0] [--json]

Goals (issue 10): semi_major_last_m <= 1/3 of semi_major_lap1_m and <= 0.03 m,
landmark_error_mean_m <= 0.02 m.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

# the repository first: benchmarks/vision.py must not stand in for the vision package (here and
# in the perception worker the service spawns, which inherits sys.path)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from filter_probe import FilterProbe
from report import emit

from hardware.sim.car import SimTruth  # noqa: E402
from server.config import ServiceConfig, with_overrides  # noqa: E402
from server.core import StepInputs, StepResult  # noqa: E402
from server.service import Service, build_service  # noqa: E402
from server.state import LoopState  # noqa: E402
from tests.simparts import sim_clock


def follow(svc: Service) -> FilterProbe:
    """A probe that follows the service's filter: each step's records go to it as well."""
    core = svc.loop.core
    truth = svc.car.truth
    assert isinstance(truth, SimTruth)
    probe = FilterProbe(core.ekf, core.start, truth, core.t_last)
    step = core.step

    def probed(inputs: StepInputs, now: float) -> StepResult:
        marks = len(core._lap_marks)
        result = step(inputs, now)
        probe.step(result.records, now, len(core._lap_marks) > marks)
        return result

    core.step = probed  # type: ignore[method-assign]
    return probe


def drive(
    minutes: float, seed: int, sensor: str, settings: dict[str, dict[str, Any]] | None = None
) -> tuple[LoopState, int, float, FilterProbe]:
    """The state after ``minutes`` of the circle, the faults seen, the wall time and the
    probe that followed the filter. ``settings``: config keys by section (``--set``)."""
    with tempfile.TemporaryDirectory(prefix="picar-map-laps-") as d:
        sections: dict[str, dict[str, Any]] = {k: dict(v) for k, v in (settings or {}).items()}
        sections.setdefault("car", {}).update(kind="sim", sensor=sensor, realtime=False, seed=seed)
        sections["record"] = {"enabled": False}
        sections["service"] = {"token": "m" * 24, "token_file": str(Path(d) / "token")}
        cfg = with_overrides(ServiceConfig(), **sections)
        svc = build_service(cfg)
        probe = follow(svc)
        started = time.perf_counter()
        faults = 0
        try:
            svc.loop.start_circle()
            period = cfg.loop.period_s
            state = svc.loop.latest
            for _ in range(int(round(minutes * 60.0 / period))):
                sim_clock(svc.car).advance(period)
                state = svc.loop.step_once()
                if state.fault is not None:  # as pi_class: count it, clear it, drive on
                    faults += 1
                    svc.loop.clear_fault()
                    svc.loop.start_circle()
        finally:
            svc.loop.shutdown()
            svc.car.close()
    return state, faults, time.perf_counter() - started, probe


def figures(state: LoopState, faults: int, seconds: float, probe: FilterProbe) -> dict[str, Any]:
    marks = [m for m in state.laps.marks if m.semi_major_mean_m is not None]
    truth = state.reference_landmarks
    errors = [
        float(np.hypot(*(lm.mean - truth[lm.landmark_id][:2])))
        for lm in state.landmarks
        if lm.landmark_id in truth
    ]
    return {
        "steps": state.step,
        "laps": state.laps.laps,
        "semi_major_lap1_m": marks[0].semi_major_mean_m if marks else None,
        "semi_major_last_m": marks[-1].semi_major_mean_m if marks else None,
        "landmarks_mapped": len(state.landmarks),
        "landmark_error_mean_m": float(np.mean(errors)) if errors else None,
        "faults": faults,
        "seconds": seconds,
        "probe": probe.summary(),
        "_marks": [(m.lap, m.step, m.semi_major_mean_m) for m in marks],
    }


def table(r: dict[str, Any]) -> str:
    f = lambda v: "-" if v is None else f"{v:.4f}"  # noqa: E731
    lap1, last = r["semi_major_lap1_m"], r["semi_major_last_m"]
    ratio = "-" if not (lap1 and last) else f"{last / lap1:.2f}"
    lines = [
        f"map convergence on the simulated clock: {r['steps']} steps, {r['laps']:.2f} laps, "
        f"{r['faults']} faults, {r['seconds']:.0f} s wall",
        "",
        f"{'lap':>4} {'step':>6} {'mean 95 % semi-major [m]':>26}",
        *(f"{lap:>4} {step:>6} {v:>26.4f}" for lap, step, v in r["_marks"]),
        "",
        f"semi-major last / lap 1: {ratio} (goal <= 0.33); last {f(last)} m (goal <= 0.03)",
        f"landmarks mapped {r['landmarks_mapped']}, landmark error mean "
        f"{f(r['landmark_error_mean_m'])} m (goal <= 0.02)",
        "",
        *probe_table(r["probe"]),
    ]
    return "\n".join(lines)


PROBE_COLUMNS = (
    ("fused", "readings_fused", "d"),
    ("gated", "readings_gated", "d"),
    ("refus", "readings_refused", "d"),
    ("rz rms", "range_z_rms", ".2f"),
    ("rz mean", "range_z_mean", ".2f"),
    ("bz rms", "bearing_z_rms", ".2f"),
    ("bz mean", "bearing_z_mean", ".2f"),
    ("NIS", "nis_mean", ".2f"),
    ("odo NEES/d", "odometry_nees_per_dof_mean", ".3f"),
    ("pose NEES", "pose_nees_mean", ".2f"),
    ("lm NEES", "landmark_nees_mean", ".2f"),
    ("lm err", "landmark_err_mean", ".4f"),
    ("aligned", "landmark_err_aligned_mean", ".4f"),
    ("scale", "map_scale", ".4f"),
)


def probe_table(p: dict[str, Any]) -> list[str]:
    """The probe's figures per lap (benchmarks/filter_probe.py)."""
    head = f"{'lap':>4} " + " ".join(f"{name:>9}" for name, _, _ in PROBE_COLUMNS)
    rows = []
    for i, lap in enumerate(p["per_lap"], 1):
        cells = []
        for _, key, fmt in PROBE_COLUMNS:
            v = lap[key]
            cells.append(f"{'-':>9}" if v is None else f"{v:>9{fmt}}")
        rows.append(f"{i:>4} " + " ".join(cells))
    corr = p["range_z_lag1_corr"], p["bearing_z_lag1_corr"]
    tail = [
        "readings: z = (reading - truth) / its sigma (1 when R is right); NIS: 2 when consistent;"
        " NEES: 3 (pose), 2 (landmark), per dof 1 (odometry)",
        "lag-1 correlation of a landmark's z between consecutive steps: range "
        + ", bearing ".join("-" if c is None else f"{c:.2f}" for c in corr),
        *(
            f"range {b['range_m'][0]:.2f}-{b['range_m'][1]:.2f} m: n {b['n']}, bias "
            f"{1e3 * b['bias_m']:+.1f} mm, std {1e3 * b['std_m']:.1f} mm"
            for b in p["range_buckets"]
        ),
    ]
    return ["filter honesty per lap (against the simulator's truth):", head, *rows, *tail]


def parse_settings(items: list[str]) -> dict[str, dict[str, Any]]:
    """``["slam.gate_chi2=9.2", "sensor.fusion={...}"]`` as config sections; the value is JSON
    (a bare word is a string). ValueError says which item is malformed."""
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        key, eq, text = item.partition("=")
        section, dot, name = key.partition(".")
        if not (eq and dot and section and name):
            raise ValueError(f"--set {item!r}: write SECTION.KEY=VALUE")
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        out.setdefault(section, {})[name] = value
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=3.0, help="simulated minutes (default 3)")
    ap.add_argument("--seed", type=int, default=0, help="the simulated car's seed")
    ap.add_argument(
        "--sensor", choices=("camera", "direct"), default="camera", help="default: camera"
    )
    ap.add_argument("--json", action="store_true", help="one JSON object (the table on stderr)")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=JSON",
        help="a config key for the run, e.g. slam.speed_sigma_frac=0.05 (repeatable)",
    )
    args = ap.parse_args()
    if not 0 < args.minutes <= 60:
        ap.error("--minutes: 0..60")
    try:
        settings = parse_settings(args.set)
    except ValueError as exc:
        ap.error(str(exc))
    result = figures(*drive(args.minutes, args.seed, args.sensor, settings))
    emit(result, table(result), args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
