"""kill -9 of a recording process: the segment stays decodable, restart repairs and goes on."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

from appliance.recording.index import read_index
from appliance.recording.reader import extract
from appliance.recording.segments import list_segments

ROOT = Path(__file__).resolve().parents[2]

CHILD = textwrap.dedent("""
    import sys, time
    from appliance.recording.recorder import Recorder
    from appliance.recording.synthetic import SyntheticSource, make_config
    rec_dir, first, t0 = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    src = SyntheticSource(320, 180, 50.0, seed=11, t0_ns=t0)
    rec = Recorder("cam0", make_config(rec_dir, segment_s=60.0), 320, 180, 50.0)
    rec.start()
    print("started", flush=True)
    seq = first
    while True:  # real time-ish, until killed (or 2000 frames)
        rec.submit(src.frame(seq))
        seq += 1
        time.sleep(0.01)
        if seq - first > 2000:
            break
    rec.close()
""")


def _spawn(rec_dir: Path, first: int, t0: int) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen([sys.executable, "-c", CHILD, str(rec_dir), str(first), str(t0)], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    assert p.stdout.readline().strip() == "started"
    return p


def _wait_records(idx_path: Path, n: int, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if idx_path.exists() and len(read_index(idx_path)) >= n:
            return
        time.sleep(0.02)
    raise AssertionError(f"recorder child did not index {n} frames")


def _ffprobe(path: Path) -> tuple[int, str]:
    r = subprocess.run(["ffprobe", "-v", "error", "-select_streams", "v:0", "-show_entries", "packet=pts",
                        "-of", "csv=p=0", str(path)], capture_output=True, text=True)
    return len(r.stdout.split()), r.stderr


def test_sigkill_then_restart(tmp_path):
    t0 = time.clock_gettime_ns(time.CLOCK_MONOTONIC)  # this boot: the reader ignores other boots
    child = _spawn(tmp_path, 0, t0)
    try:
        seg_dir = tmp_path / "cam0"
        deadline = time.monotonic() + 30
        while not list_segments(seg_dir) and time.monotonic() < deadline:
            time.sleep(0.02)
        crashed = list_segments(seg_dir)[0]
        _wait_records(crashed.idx, 120)
        os.kill(child.pid, signal.SIGKILL)
    finally:
        child.wait(10)
    assert child.returncode == -signal.SIGKILL
    indexed = len(read_index(crashed.idx))
    size = crashed.ts.stat().st_size
    # Decodable by an independent reader up to its last complete packet, with every indexed frame.
    whole = tmp_path / "whole-packets.ts"
    whole.write_bytes(crashed.ts.read_bytes()[: size - size % 188])
    n, _ = _ffprobe(whole)
    assert n >= indexed >= 120
    r = subprocess.run(["ffmpeg", "-v", "error", "-i", str(whole), "-f", "null", "-"], capture_output=True, text=True)
    assert r.returncode == 0

    # Restart: the crashed segment is checked and repaired, recording goes on in a new segment.
    child = _spawn(tmp_path, 1000, t0)
    try:
        segs = list_segments(seg_dir)
        deadline = time.monotonic() + 30
        while len(segs) < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
            segs = list_segments(seg_dir)
        _wait_records(segs[1].idx, 30)
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(10)
    fixed = read_index(crashed.idx, verify_all=True)
    assert fixed.end_offset() == crashed.ts.stat().st_size
    n, err = _ffprobe(crashed.ts)
    assert n == len(fixed) >= indexed and err == ""
    assert list(fixed.records["seq"][:indexed]) == list(range(indexed))
    # The reader spans the crashed segment and the new one.
    last_old = fixed.record(len(fixed) - 1)
    frames = extract(tmp_path, "cam0", last_old.t_ns - 200_000_000, last_old.t_ns)
    assert frames[-1].record.seq == last_old.seq and len(frames) == 11
    new_first = read_index(segs[1].idx).record(0)
    assert new_first.seq == 1000 and new_first.keyframe
