"""Reader and clip: windows across segment boundaries, corrupt segments, waiting, `courtside clip`."""

from __future__ import annotations

import logging
import shutil
import subprocess
import threading
import time

import numpy as np
import pytest

from appliance.cli import main as cli_main
from appliance.recording.clip import write_clip
from appliance.recording.errors import NoRecording
from appliance.recording.index import read_index
from appliance.recording.reader import FollowState, extract, follow_extract, latest_record, wait_until_recorded
from appliance.recording.recorder import Recorder
from appliance.recording.segments import list_segments
from appliance.recording.synthetic import SyntheticSource, make_config, record_frames, record_synthetic

T0 = 2 * 10**12
FPS = 50.0
MS = 1_000_000


def t(seq: float) -> int:
    return T0 + round(seq * 1e9 / FPS)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    return d, record_synthetic(d, seed=3, n_frames=300, fps=FPS, t0_ns=T0)  # segments of 100 frames


def _assert_content(frames, src):
    for f in frames:
        err = np.abs(f.gray.astype(int) - src.image(f.record.seq)).mean()
        assert err < 6.0, (f.record.seq, err)


def test_extract_spans_a_segment_boundary_and_starts_at_the_window(recorded):
    d, src = recorded
    frames = extract(d, "cam0", t(80), t(130))
    assert [f.record.seq for f in frames] == list(range(80, 131))
    assert [f.record.t_ns for f in frames] == [t(s) for s in range(80, 131)]
    assert frames[0].gray.shape == (180, 320) and frames[0].gray.dtype == np.uint8
    _assert_content(frames, src)
    # A window between frame times returns only the frames inside it.
    mid = extract(d, "cam0", t(10) + 3 * MS, t(12) + 3 * MS)
    assert [f.record.seq for f in mid] == [11, 12]


def test_extract_decodes_only_from_the_keyframe_before_the_window(recorded, monkeypatch):
    d, _ = recorded
    import appliance.recording.reader as reader

    spans = []
    real = reader.read_span

    def spy(fd, start, end):
        spans.append((start, end))
        return real(fd, start, end)

    monkeypatch.setattr(reader, "read_span", spy)
    extract(d, "cam0", t(160), t(170))
    idx = read_index(list_segments(d / "cam0")[1].idx)
    recs = idx.records
    # Read a few frames at a time, contiguously, from the keyframe at 50 to the end of frame 70.
    assert spans[0][0] == int(recs["offset"][50]) and spans[-1][1] == int(recs["offset"][70] + recs["nbytes"][70])
    assert all(a[1] == b[0] for a, b in zip(spans, spans[1:]))


def test_no_frames_in_window_is_a_typed_error(recorded):
    d, _ = recorded
    with pytest.raises(NoRecording) as exc:
        extract(d, "cam0", t(1000), t(1010))
    assert exc.value.hint
    with pytest.raises(NoRecording):
        extract(d, "nocam", t(0), t(10))


def test_corrupt_and_truncated_segments_are_skipped_with_a_warning(recorded, tmp_path, caplog):
    d, src = recorded
    work = tmp_path / "copy"
    shutil.copytree(d, work)
    segs = list_segments(work / "cam0")
    segs[1].idx.write_bytes(b"garbage")  # index destroyed
    with open(segs[2].ts, "r+b") as f:  # TS cut short under its index
        f.truncate(4000)
    with caplog.at_level(logging.WARNING, logger="appliance.recording.reader"):
        frames = extract(work, "cam0", t(90), t(250))
    seqs = [f.record.seq for f in frames]
    assert seqs[:10] == list(range(90, 100))
    assert not any(100 <= s < 200 for s in seqs)
    assert all(s < 205 for s in seqs[10:])  # only what the first 4000 bytes of segment 3 hold
    _assert_content(frames, src)
    assert sum("segment_skipped" in r.getMessage() for r in caplog.records) >= 1


def test_clip_is_a_playable_remux_from_the_keyframe_before_the_window(recorded, tmp_path):
    d, _ = recorded
    out = tmp_path / "clip.ts"
    info = write_clip(d, "cam0", t(90), t(140), out)
    assert info.first.seq == 75 and info.first.keyframe and info.last.seq == 140
    assert info.frames == 140 - 75 + 1
    r = subprocess.run(["ffmpeg", "-v", "error", "-i", str(out), "-f", "null", "-"], capture_output=True, text=True)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    pts = subprocess.run(["ffprobe", "-v", "error", "-select_streams", "v:0", "-show_entries", "packet=pts",
                          "-of", "csv=p=0", str(out)], capture_output=True, text=True, check=True).stdout.split()
    assert [int(p.strip(",")) for p in pts] == [i * 1800 for i in range(info.frames)]  # one timeline across segments
    idx = read_index(info.index_path)
    assert list(idx.records["seq"]) == list(range(75, 141))
    assert idx.end_offset() == out.stat().st_size


def test_courtside_clip_command(recorded, tmp_path, capsys):
    d, _ = recorded
    out = tmp_path / "last.ts"
    rc = cli_main(["clip", "cam0", "--last", "1s", "--until", "latest-1s", "--out", str(out), "--dir", str(d)])
    assert rc == 0, capsys.readouterr().err
    assert "frames" in capsys.readouterr().out
    r = subprocess.run(["ffmpeg", "-v", "error", "-i", str(out), "-f", "null", "-"], capture_output=True, text=True)
    assert r.returncode == 0 and r.stderr == ""
    idx = read_index(out.with_suffix(".idx"))
    # last frame 299 → window [248, 249]..: until = 249, from = 199; starts at keyframe 175.
    assert idx.records["seq"][-1] == 249 and idx.records["seq"][0] == 175
    assert cli_main(["clip", "cam0", "--until", "yesterday", "--out", str(out), "--dir", str(d)]) == 2
    assert cli_main(["clip", "nocam", "--out", str(out), "--dir", str(d)]) != 0


def test_wait_until_recorded_sees_the_live_index(tmp_path):
    src = SyntheticSource(320, 180, FPS, seed=4, t0_ns=T0)
    rec = Recorder("cam1", make_config(tmp_path), 320, 180, FPS)
    rec.start()
    try:
        assert not wait_until_recorded(tmp_path, "cam1", t(0), 0.05)
        feeder = threading.Thread(target=record_frames, args=(rec, src, range(60)))
        feeder.start()
        assert wait_until_recorded(tmp_path, "cam1", t(30), 10.0)
        assert latest_record(tmp_path, "cam1").t_ns >= t(30)
        feeder.join()
        assert not wait_until_recorded(tmp_path, "cam1", t(1000), 0.1)
    finally:
        rec.close()


def test_follow_extract_gives_what_is_recorded_at_once_and_the_rest_as_it_is_recorded(tmp_path):
    """A trigger's window whose "after" part is still being recorded: the frames already there
    come before the end is recorded, then the rest; every frame once, in order."""
    src = SyntheticSource(320, 180, FPS, seed=5, t0_ns=T0)
    rec = Recorder("cam1", make_config(tmp_path), 320, 180, FPS)
    rec.start()
    try:
        record_frames(rec, src, range(0, 120))
        assert wait_until_recorded(tmp_path, "cam1", t(119), 10.0)
        state = FollowState()
        gen = follow_extract(tmp_path, "cam1", t(70), t(160), 10.0, state)
        early = [next(gen).record.seq for _ in range(40)]  # frames 70..109, while 120.. are not recorded yet
        assert early == list(range(70, 110)) and not state.complete
        feeder = threading.Thread(target=record_frames, args=(rec, src, range(120, 200)))
        feeder.start()
        rest = [f.record.seq for f in gen]
        feeder.join()
        assert early + rest == list(range(70, 161))  # across a segment's end (100 frames each), none twice
        assert state.complete and state.waited_ms > 0
        # a window already recorded: no wait, one pass (the recorder's queue written out first)
        assert wait_until_recorded(tmp_path, "cam1", t(199), 10.0)
        again = FollowState()
        assert [f.record.seq for f in follow_extract(tmp_path, "cam1", t(150), t(180), 10.0, again)] == list(range(150, 181))
        assert again.complete and again.waited_ms == 0.0
        # the camera stopped before the window's end: what was recorded, and not complete
        late = FollowState()
        assert [f.record.seq for f in follow_extract(tmp_path, "cam1", t(190), t(260), 0.2, late)] == list(range(190, 200))
        assert not late.complete
        with pytest.raises(NoRecording):  # nothing of the window at all
            list(follow_extract(tmp_path, "cam1", t(1000), t(1010), 0.05))
    finally:
        rec.close()
