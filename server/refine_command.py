"""``picar-slam refine RUN_DIR``: the batch smoother over a recorded run (:mod:`server.refine_run`),
writing a refined map file and a TUM trajectory. Progress goes to stderr, the result to stdout;
errors as the other commands give them (:func:`server.commands.fail`: 2 for a bad log, 1 for a
failure while working)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from server.commands import FAILED, fail, os_error_text


def add_commands(sub: argparse._SubParsersAction) -> None:
    r = sub.add_parser(
        "refine",
        help="the batch smoother over a recorded run: a refined map file and TUM trajectory",
    )
    r.add_argument("run", type=Path, help="a run directory (or its run.mcap)")
    r.add_argument("--out", type=Path, help="write the files here (default: the run's directory)")
    r.set_defaults(func=refine_command)


def _progress(message: str) -> None:
    print(f"refine: {message}", file=sys.stderr, flush=True)


def refine_command(args: argparse.Namespace) -> int:
    from server.refine_run import refine_recording, write_refined

    run_dir = args.run if args.run.is_dir() else args.run.parent
    try:
        refined = refine_recording(args.run, _progress)
    except OSError as exc:
        return fail(f"refine: cannot read the log {os_error_text(exc)}")
    except ValueError as exc:
        return fail(f"refine: {exc}")
    try:
        map_path, tum_path = write_refined(refined, args.out or run_dir, str(args.run))
    except OSError as exc:
        return fail(f"refine: cannot write the results: {os_error_text(exc)}", FAILED)
    pb, r = refined.run.problem, refined.result
    shift = np.linalg.norm(r.landmarks - np.asarray(pb.landmarks), axis=1)
    print(f"refined map:        {map_path}")
    print(f"refined trajectory: {tum_path}")
    print(
        f"{pb.n_nodes} poses, {pb.n_landmarks} landmarks, {pb.obs_node.size} readings; "
        f"landmarks moved from the filter's by {np.mean(shift):.4f} m mean, "
        f"{np.max(shift):.4f} m at most"
    )
    if not r.success:
        return fail(
            f"refine: the smoother did not converge in {r.iterations} iterations; "
            "the files hold its last iterate",
            FAILED,
        )
    return 0
