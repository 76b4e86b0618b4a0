"""Planning time of both planners at 10, 50 and 100 obstacles, beside pyvisgraph.

Each world holds N inflated discs (radius 0.20..0.35 m) placed at random (seeded) with their
circumscribing polygons (``disc_sides``, 12 by default) at least 5 cm apart, so pyvisgraph,
which treats polygons as obstacles without an arena, sees the same free space: the arena is
the obstacle field plus 0.5 m on every side, and start and goal lie inside it, so the arena
never binds the shortest path (it lies in the convex hull of the polygons, start and goal).
Start and goal are opposite corners of the field, outside every polygon.

Timed (one thread, median of ``--repeats`` runs after a warm-up):
  - ours: building the PlanningWorld from the disc list plus ``plan(...)`` (what the loop pays
    each step when the map changed);
  - pyvisgraph 0.2.1: making its Points from the same polygons (coordinates rounded to 1 nm,
    as its maintainer advises against its floating-point trouble), ``VisGraph.build`` and
    ``shortest_path`` (what a user pays when the map changes: its graph must be rebuilt).
``length_diff_m`` is the row's length minus pyvisgraph's (the visibility rows must agree
within 1e-6 m; on the Voronoi rows it is the price of the clearance).

pyvisgraph is not always right: on some seeded worlds its path passes through a polygon
(checked here by Cyrus-Beck clipping against the same polygons; with coordinates rounded to
1 nm it happened in 2 of 20 worlds of 10..50 obstacles, unrounded in 11 of 20; in every world
where its path was valid the lengths agreed within 1.1e-10 m). The benchmark therefore uses,
per size, the first seeded world where pyvisgraph's path is valid and prints which seeds it
skipped. Our visibility path is checked the same way on every row.

    .venv/bin/python benchmarks/planning.py [--json] [--repeats 15] [--pv-repeats 3]
                                            [--clock wall|cpu] [--seed 2026]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path as FsPath  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(FsPath(__file__).resolve().parents[1]))

from navigation.planner import plan  # noqa: E402
from navigation.world import Disc, PlanningWorld  # noqa: E402

SIDES = 12
GAP = 0.05


def make_discs(n: int, seed: int) -> tuple[list[tuple[np.ndarray, float]], float]:
    """N non-overlapping discs (polygons >= GAP apart) in a square field of side ``size``."""
    rng = np.random.default_rng(seed)
    size = 1.0 + 0.55 * math.sqrt(n) * 1.6
    sec = 1.0 / math.cos(math.pi / SIDES)
    discs: list[tuple[np.ndarray, float]] = []
    corners = np.array([[0.0, 0.0], [size, size]])
    tries = 0
    while len(discs) < n:
        tries += 1
        if tries > 200000:
            raise RuntimeError("could not place the obstacles; enlarge the field")
        c = rng.uniform(0.0, size, 2)
        r = float(rng.uniform(0.20, 0.35))
        if np.min(np.linalg.norm(corners - c, axis=1)) < r * sec + 0.1:
            continue
        if all(np.linalg.norm(c - c2) >= (r + r2) * sec + GAP for c2, r2 in discs):
            discs.append((c, r))
    return discs, size


def build_world(discs: list[tuple[np.ndarray, float]], size: float) -> PlanningWorld:
    return PlanningWorld(
        (-0.5, -0.5, size + 0.5, size + 0.5),
        [Disc(c, r) for c, r in discs],
        disc_sides=SIDES,
    )


CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}


def time_ours(discs, size, start, goal, planner: str, repeats: int, clock=time.perf_counter):
    plan(build_world(discs, size), start, goal, planner)  # warm-up
    ts = []
    path = None
    for _ in range(repeats):
        t0 = clock()
        world = build_world(discs, size)
        path = plan(world, start, goal, planner)
        ts.append(clock() - t0)
    return statistics.median(ts) * 1e3, path


def crosses_polygon(a, b, poly: np.ndarray, eps: float = 1e-9) -> bool:
    """Cyrus-Beck: does segment a-b pass through the interior of convex CCW ``poly`` (shrunk
    by ``eps``, so touching does not count)?"""
    t0, t1 = 0.0, 1.0
    d = np.asarray(b, float) - np.asarray(a, float)
    for p, q in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        e = q - p
        nrm = np.array([e[1], -e[0]]) / math.hypot(*e)
        num = -eps - float((np.asarray(a) - p) @ nrm)
        den = float(d @ nrm)
        if den == 0.0:
            if num < 0.0:
                return False
            continue
        t = num / den
        if den < 0.0:
            t0 = max(t0, t)
        else:
            t1 = min(t1, t)
        if t0 >= t1:
            return False
    return t1 - t0 > 1e-12


def path_enters_polygons(xy: np.ndarray, polys: list[np.ndarray]) -> bool:
    return any(crosses_polygon(a, b, q) for a, b in zip(xy[:-1], xy[1:]) for q in polys)


def time_pyvisgraph(world: PlanningWorld, start, goal, repeats: int, clock=time.perf_counter):
    import pyvisgraph as vg

    # Rounded to 1 nm: pyvisgraph's maintainer's advice against its floating-point trouble
    # (issue #42); it moves lengths by < 1e-8 m. Unrounded, pyvisgraph returned a path through a
    # polygon in 11 of 20 seeded worlds we tried (10..50 obstacles).
    polys = [np.round(p, 9).tolist() for p in world.disc_polygons()]
    ts = []
    length = math.nan
    for _ in range(repeats):
        t0 = clock()
        g = vg.VisGraph()
        g.build([[vg.Point(x, y) for x, y in poly] for poly in polys], workers=1, status=False)
        route = g.shortest_path(vg.Point(*start), vg.Point(*goal))
        ts.append(clock() - t0)
        length = sum(math.hypot(b.x - a.x, b.y - a.y) for a, b in zip(route, route[1:]))
    xy = np.array([[p.x, p.y] for p in route])
    valid = not path_enters_polygons(xy, [np.asarray(p) for p in polys])
    return statistics.median(ts) * 1e3, length, valid


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--repeats", type=int, default=15, help="runs per planner (median)")
    ap.add_argument("--pv-repeats", type=int, default=3, help="pyvisgraph runs (median)")
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument(
        "--max-worlds", type=int, default=5, help="seeded worlds tried per size (see NOTE)"
    )
    ap.add_argument(
        "--clock",
        choices=sorted(CLOCKS),
        default="wall",
        help="wall: perf_counter (default); cpu: process_time, steadier on a loaded machine",
    )
    args = ap.parse_args()
    clock = CLOCKS[args.clock]

    rows = []
    notes: list[str] = []
    for n in (10, 50, 100):
        start = np.array([0.0, 0.0])
        # pyvisgraph sometimes returns a path through a polygon (see the module doc); a length
        # comparison is only meaningful where its path is valid, so take the first seeded world
        # (of up to --max-worlds) where it is, and say how many were skipped.
        bad_seeds = []
        for k in range(args.max_worlds):
            seed = args.seed + n + 1000 * k
            discs, size = make_discs(n, seed)
            world = build_world(discs, size)
            goal = np.array([size, size])
            pv_ms, pv_len, pv_valid = time_pyvisgraph(world, start, goal, 1, clock)
            if pv_valid:
                break
            bad_seeds.append(seed)
        if args.pv_repeats > 1:
            pv_ms, pv_len, pv_valid = time_pyvisgraph(world, start, goal, args.pv_repeats, clock)
        if bad_seeds:
            notes.append(
                f"NOTE: {n} obstacles: pyvisgraph's path passed THROUGH a polygon on seed(s) "
                f"{bad_seeds} (Cyrus-Beck check), so seed {seed} is used"
                + ("" if pv_valid else f" - and its path is invalid there too (of {k + 1})")
            )
        for planner in ("voronoi", "visibility"):
            ms, path = time_ours(discs, size, start, goal, planner, args.repeats, clock)
            if path_enters_polygons(path.xy, world.disc_polygons()) and planner == "visibility":
                raise AssertionError(f"our visibility path enters a polygon at {n} obstacles")
            rows.append(
                {
                    "obstacles": n,
                    "planner": planner,
                    "ms": round(ms, 3),
                    "length_m": path.length_m,
                    "clearance_m": path.clearance_m,
                    "pyvisgraph_ms": round(pv_ms, 1) if planner == "visibility" else None,
                    "length_diff_m": path.length_m - pv_len,
                }
            )
    if args.json:
        print(json.dumps({"rows": rows}))
        return 0
    print(
        f"{'obstacles':>9} {'planner':>10} {'ms':>8} {'length_m':>10} {'clearance_m':>11} "
        f"{'pyvisgraph_ms':>13} {'speedup':>8} {'length_diff_m':>14}"
    )
    for r in rows:
        pv = r["pyvisgraph_ms"]
        pv_s = f"{pv:13.1f}" if pv is not None else f"{'':>13}"
        sp = f"{pv / r['ms']:7.0f}x" if pv is not None else f"{'':>8}"
        print(
            f"{r['obstacles']:9d} {r['planner']:>10} {r['ms']:8.2f} {r['length_m']:10.4f} "
            f"{r['clearance_m']:11.4f} {pv_s} {sp} {r['length_diff_m']:14.2e}"
        )
    print(
        f"({args.clock} clock, one thread; medians of {args.repeats} runs, "
        f"pyvisgraph {args.pv_repeats}; "
        f"{SIDES}-sided polygons around each disc; arena does not bind)"
    )
    for note in notes:
        print(note)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
