"""A log cut short (kill -9, a crash, a full disk) reads up to the cut: every step written out
before the cut is recovered, nothing after it is invented, and the recovered steps replay to the
recorded estimates. Old logs (uncompressed 64 KiB chunks) read the same."""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from server.commands import replay_command
from server.config import ServiceConfig, with_overrides
from server.recorder import read_recording
from server.records import FilterStart
from server.replay import replay, replay_records
from server.service import Service, build_service
from tests.simparts import sim_clock

REPO = Path(__file__).resolve().parents[2]


def _service(tmp_path: Path) -> Service:
    cfg = with_overrides(
        ServiceConfig(),
        car={"kind": "sim", "sensor": "direct", "realtime": False},
        record={"enabled": True, "directory": str(tmp_path / "runs")},
        service={"token": "t" * 24, "token_file": str(tmp_path / "token")},
    )
    return build_service(cfg)


def _recorded_run(tmp_path: Path, n: int) -> tuple[Path, list[int]]:
    """A run of ``n`` steps, its log left open (as a kill leaves it): the log's path and its
    size after each step."""
    svc = _service(tmp_path)
    assert svc.recorder is not None
    svc.loop.start_circle()
    sizes = []
    for _ in range(n):
        sim_clock(svc.car).advance(0.5)
        svc.loop.step_once()
        sizes.append(svc.recorder.path.stat().st_size)
    return svc.recorder.path, sizes


def _replays(meta: dict, steps: list) -> bool:
    pose = np.asarray(meta["initial_pose"], float)
    _, dpose, dlm = replay_records(FilterStart.from_meta(meta), pose, steps)
    return dpose == 0.0 and dlm == 0.0


def test_every_step_written_out_before_a_cut_is_read_back_and_replays(tmp_path: Path) -> None:
    path, sizes = _recorded_run(tmp_path, 30)
    data = path.read_bytes()
    assert len(data) == sizes[-1], "each step is out of the process when it is written"
    whole = read_recording(path)
    assert len(whole.steps) == 30 and whole.cut is not None  # not closed: no footer
    assert _replays(whole.meta, whole.steps)
    for cut_at in sorted({sizes[0] + 1, *range(sizes[0], len(data), 97), *sizes}):
        cut = tmp_path / "cut.mcap"
        cut.write_bytes(data[:cut_at])
        got = read_recording(cut)
        written = sum(1 for s in sizes if s <= cut_at)  # flushed entirely before the cut
        assert len(got.steps) >= written, f"cut at {cut_at}: a flushed step was lost"
        assert len(got.steps) <= written + 1, f"cut at {cut_at}: a step that was not written"
        assert [s.to_json() for s in got.steps] == [
            s.to_json() for s in whole.steps[: len(got.steps)]
        ]
        assert got.cut is not None and "at byte " in got.cut
        assert _replays(got.meta, got.steps)


def test_the_replay_command_replays_a_cut_log_and_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, sizes = _recorded_run(tmp_path, 10)
    path.write_bytes(path.read_bytes()[: sizes[6] + 5])
    assert replay_command(argparse.Namespace(log=path)) == 0
    out = capsys.readouterr().out
    assert "cut short" in out and "7 complete steps recovered" in out
    assert "reproduces the recorded estimates" in out
    assert replay(path).steps == 7


def test_a_closed_log_is_not_cut_and_an_empty_or_foreign_file_is_refused(tmp_path: Path) -> None:
    svc = _service(tmp_path)
    assert svc.recorder is not None
    svc.loop.start_circle()
    for _ in range(5):
        sim_clock(svc.car).advance(0.5)
        svc.loop.step_once()
    svc.recorder.close()
    closed = read_recording(svc.recorder.path)
    assert closed.cut is None and len(closed.steps) == 5
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match="no /meta message"):
        read_recording(empty)
    foreign = tmp_path / "foreign.mcap"
    foreign.write_text("not a log at all")
    with pytest.raises(ValueError, match="not a picar-slam MCAP log"):
        read_recording(foreign)


def test_a_log_of_the_old_chunking_reads_whole_and_cut(tmp_path: Path) -> None:
    from mcap.writer import CompressionType, Writer

    meta = {"initial_pose": [0.0, 0.0, 0.0], "initial_sigma_xy": 0.001}
    meta |= {"initial_sigma_theta": 0.001, "gate_chi2": 13.8155, "wheelbase": 0.14}
    path, _ = _recorded_run(tmp_path, 40)
    new = read_recording(path)
    old = tmp_path / "old.mcap"
    with open(old, "wb") as fh:  # as the recorder wrote before: 64 KiB chunks, uncompressed
        w = Writer(fh, chunk_size=64 * 1024, compression=CompressionType.NONE)
        w.start(profile="", library="picar-slam")
        sid = w.register_schema("s", "jsonschema", b"{}")
        ch = {t: w.register_channel(t, "json", sid) for t in ("/meta", "/step")}
        w.add_message(ch["/meta"], 0, json.dumps(new.meta).encode(), 0)
        for k, s in enumerate(new.steps):
            w.add_message(ch["/step"], k + 1, json.dumps(s.to_json()).encode(), k + 1)
            if k == 19:
                w.flush()  # a chunk boundary in the middle
        w.finish()
    whole = read_recording(old)
    assert whole.cut is None and len(whole.steps) == 40 and _replays(whole.meta, whole.steps)
    data = old.read_bytes()
    half = tmp_path / "half.mcap"
    half.write_bytes(data[: len(data) // 2 + 300])  # inside the second chunk
    got = read_recording(half)
    assert len(got.steps) == 20 and got.cut is not None and _replays(got.meta, got.steps)


WRITER = textwrap.dedent(
    """
    import sys
    from server.config import ServiceConfig, with_overrides
    from server.service import build_service

    cfg = with_overrides(
        ServiceConfig(),
        car={"kind": "sim", "sensor": "direct", "realtime": False},
        record={"enabled": True, "directory": sys.argv[1]},
        service={"token": "t" * 24, "token_file": sys.argv[1] + "/token"},
    )
    svc = build_service(cfg)
    print(svc.recorder.path, flush=True)
    svc.loop.start_circle()
    while True:
        svc.car.clock.advance(0.5)
        st = svc.loop.step_once()
        print(st.step, flush=True)
    """
)


def test_a_kill_9_of_the_writer_loses_no_step_it_had_written(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(tmp_path)], cwd=REPO, stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None
        path = Path(proc.stdout.readline().strip())
        done = 0
        while done < 40:
            done = int(proc.stdout.readline())
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        done = max([done, *(int(x) for x in proc.stdout.read().split())])
    finally:
        proc.kill()
    got = read_recording(path)
    # every step that had been announced was written before it; at most the one in progress
    assert done <= len(got.steps) <= done + 1
    assert [s.step for s in got.steps] == list(range(len(got.steps)))
    assert _replays(got.meta, got.steps)
