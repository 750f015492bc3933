"""The reader's fast path: our TS splitter against libavformat, the incremental index cache,
planning that stops at the first older segment, and wall-clock windows over earlier boots."""

from __future__ import annotations

import os
import time

import av
import numpy as np
import pytest

import appliance.recording.indexcache as indexcache_mod
from appliance.recording.errors import NoRecording
from appliance.recording.index import HEADER_SIZE, RECORD_SIZE, IndexHeader, read_index, write_index_file
from appliance.recording.indexcache import IndexCache
from appliance.recording.reader import extract, latest_record, plan_window
from appliance.recording.recorder import Recorder
from appliance.recording.segments import list_segments
from appliance.recording.synthetic import SyntheticSource, make_config, record_frames, record_synthetic
from appliance.recording.tsdemux import access_units

T0 = 5 * 10**12
FPS = 50.0


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    return d, record_synthetic(d, seed=21, n_frames=300, fps=FPS, t0_ns=T0)  # three segments of 100 frames


def _wait_written(rec: Recorder, n: int, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while rec.stats().frames_written < n:
        assert time.monotonic() < deadline, "recorder did not write the frames"
        time.sleep(0.005)


def test_access_units_are_the_packets_libavformat_demuxes(recorded):
    d, _ = recorded
    seg = list_segments(d / "cam0")[1]
    data = seg.ts.read_bytes()
    ours = access_units(data)
    with av.open(str(seg.ts)) as c:
        theirs = [(p.pts, bytes(p)) for p in c.demux(c.streams.video[0]) if p.size]
    assert len(ours) == len(theirs) == 100
    assert [(u.pts, u.data) for u in ours] == theirs
    # From a keyframe's offset (mid-file, as the reader cuts) the same units come out.
    idx = read_index(seg.idx)
    k = int(idx.keyframes[2])
    cut = access_units(data[int(idx.records["offset"][k]) :])
    assert [u.pts for u in cut] == [int(p) for p in idx.records["pts"][k:]]
    # A cut in the middle of the first frame's packets drops that frame, not the rest.
    n_packets = int(idx.records["nbytes"][k]) // 188
    assert n_packets >= 8
    late = access_units(data[int(idx.records["offset"][k]) + 188 * (n_packets // 2) :])
    assert [u.pts for u in late] == [int(p) for p in idx.records["pts"][k + 1 :]]


def test_index_cache_reads_only_what_was_appended(tmp_path, monkeypatch):
    d = tmp_path
    src = SyntheticSource(320, 180, FPS, seed=22, t0_ns=T0)
    rec = Recorder("cam0", make_config(d, segment_s=60.0), 320, 180, FPS)
    rec.start()
    cache = IndexCache()
    reads: list[int] = []
    real = os.pread

    def spy(fd, n, off):
        reads.append(n)
        return real(fd, n, off)

    try:
        record_frames(rec, src, range(40))
        _wait_written(rec, 40)
        idx_path = list_segments(d / "cam0")[0].idx
        monkeypatch.setattr(indexcache_mod.os, "pread", spy)
        first = cache.get(idx_path)
        assert len(first) == 40 and reads == [HEADER_SIZE + 40 * RECORD_SIZE]
        record_frames(rec, src, range(40, 50))
        _wait_written(rec, 50)
        reads.clear()
        grown = cache.get(idx_path)
        assert reads == [10 * RECORD_SIZE]  # only the new records
        assert list(grown.records["seq"]) == list(range(50))
        reads.clear()
        assert cache.get(idx_path) is grown and reads == []  # unchanged: no read at all
    finally:
        rec.close()
    # A torn tail record is not taken; once rewritten whole (repair: a new inode) it is.
    raw = idx_path.read_bytes()
    torn = tmp_path / "torn.idx"
    torn.write_bytes(raw[: HEADER_SIZE + 49 * RECORD_SIZE] + raw[-RECORD_SIZE:-20])
    c2 = IndexCache()
    assert len(c2.get(torn)) == 49
    hdr = read_index(idx_path).header
    write_index_file(torn, IndexHeader(hdr.width, hdr.height, hdr.fps, hdr.boot_id, hdr.base_t_ns),
                     [read_index(idx_path).record(i) for i in range(50)])
    assert len(c2.get(torn)) == 50


def test_planning_stops_at_the_first_segment_older_than_the_window(recorded, monkeypatch):
    d, _ = recorded
    cache = IndexCache()
    summaries: list[str] = []
    wholes: list[str] = []
    real_summary, real_get = cache.summary, cache.get
    monkeypatch.setattr(cache, "summary", lambda p: summaries.append(p.name) or real_summary(p))
    monkeypatch.setattr(cache, "get", lambda p: wholes.append(p.name) or real_get(p))
    segs = list_segments(d / "cam0")
    parts = plan_window(d, "cam0", T0 + 250 * 20_000_000, T0 + 260 * 20_000_000, cache=cache)
    assert [p.seg.number for p in parts] == [segs[2].number]
    assert summaries == [segs[2].idx.name, segs[1].idx.name]  # segment 1 is never looked at
    assert wholes == [segs[2].idx.name]


def test_wall_clock_window_reaches_segments_of_an_earlier_boot(recorded, tmp_path):
    d, src = recorded
    # Make the middle segment look recorded before a reboot: another boot id in its header.
    cam = tmp_path / "cam0"
    cam.mkdir()
    for seg in list_segments(d / "cam0"):
        os.link(seg.ts, cam / seg.ts.name)
        idx = read_index(seg.idx)
        boot = bytes(16) if seg.number == list_segments(d / "cam0")[1].number else idx.header.boot_id
        h = idx.header
        write_index_file(cam / seg.idx.name, IndexHeader(h.width, h.height, h.fps, boot, h.base_t_ns),
                         [idx.record(i) for i in range(len(idx))])
    old = read_index(list_segments(cam)[1].idx)
    lo, hi = int(old.records["wall_ns"][40]), int(old.records["wall_ns"][49])
    # On the sensor clock that boot's frames are not comparable, so they are left out …
    t_lo, t_hi = int(old.records["t_ns"][40]), int(old.records["t_ns"][49])
    with pytest.raises(NoRecording):
        extract(tmp_path, "cam0", t_lo, t_hi)
    # … by wall-clock time they are found and decoded.
    got = extract(tmp_path, "cam0", lo, hi, by_wall=True)
    assert [f.record.seq for f in got] == list(range(140, 150))
    for f in got:
        assert np.abs(f.gray.astype(int) - src.image(f.record.seq)).mean() < 6.0
    assert latest_record(tmp_path, "cam0").seq == 299


def test_courtside_clip_by_wall_clock_cuts_an_earlier_boots_recording(recorded, tmp_path, capsys):
    import datetime as dt
    import subprocess

    from appliance.cli import main as cli_main

    d, _ = recorded
    cam = tmp_path / "cam0"
    cam.mkdir()
    for seg in list_segments(d / "cam0"):  # the whole recording from "before the reboot"
        os.link(seg.ts, cam / seg.ts.name)
        idx = read_index(seg.idx)
        h = idx.header
        write_index_file(cam / seg.idx.name, IndexHeader(h.width, h.height, h.fps, bytes(16), h.base_t_ns),
                         [idx.record(i) for i in range(len(idx))])
    out = tmp_path / "old.ts"
    # Nothing of this boot: the sensor-clock forms say so and point at the wall-clock form.
    assert cli_main(["clip", "cam0", "--out", str(out), "--dir", str(tmp_path)]) != 0
    assert "wall-clock" in capsys.readouterr().err
    rec = read_index(list_segments(cam)[2].idx).record(30)  # seq 230
    until = dt.datetime.fromtimestamp(rec.wall_ns / 1e9 + 2e-6).astimezone().isoformat()  # µs: round up
    assert cli_main(["clip", "cam0", "--last", "1s", "--until", until, "--out", str(out), "--dir", str(tmp_path)]) == 0
    seqs = list(read_index(out.with_suffix(".idx")).records["seq"])
    # window (seq 180.x, 230]: from the keyframe at or before seq 181 (175) to 230
    assert seqs == list(range(175, 231)), (seqs[0], seqs[-1])
    r = subprocess.run(["ffmpeg", "-v", "error", "-i", str(out), "-f", "null", "-"], capture_output=True, text=True)
    assert r.returncode == 0 and r.stderr == ""


def test_segment_listing_cache_follows_every_change(tmp_path, monkeypatch):
    import appliance.recording.segments as segments_mod

    cam = tmp_path / "cam0"
    cam.mkdir()
    for n in (1, 2):
        (cam / f"{n:08d}-20240101T000000Z.ts").write_bytes(b"")
    os.utime(cam, (time.time() - 60, time.time() - 60))  # settled: its listing is cached
    listed = []
    real = os.listdir
    monkeypatch.setattr(segments_mod.os, "listdir", lambda p: listed.append(p) or real(p))
    assert [s.number for s in list_segments(cam)] == [1, 2]
    assert [s.number for s in list_segments(cam)] == [1, 2] and len(listed) == 1  # from the cache
    (cam / "00000003-20240101T000000Z.ts").write_bytes(b"")  # a change moves the mtime
    assert [s.number for s in list_segments(cam)] == [1, 2, 3]
    (cam / "00000001-20240101T000000Z.ts").unlink()
    assert [s.number for s in list_segments(cam)] == [2, 3]
    assert list_segments(cam)[0].idx == cam / "00000002-20240101T000000Z.idx"


@pytest.mark.parametrize("width", [320, 200])  # 200: decoder rows padded to 208 or more
def test_decoded_gray_is_contiguous_and_right_for_padded_widths(tmp_path, width):
    src = SyntheticSource(width, 120, FPS, seed=23, t0_ns=T0)
    rec = Recorder("cam0", make_config(tmp_path), width, 120, FPS)
    rec.start()
    record_frames(rec, src, range(30))
    rec.close()
    got = extract(tmp_path, "cam0", src.t_ns(20), src.t_ns(29))
    assert [f.record.seq for f in got] == list(range(20, 30))
    for f in got:
        assert f.gray.shape == (120, width) and f.gray.flags.c_contiguous and f.gray.flags.writeable
        assert np.abs(f.gray.astype(int) - src.image(f.record.seq)).mean() < 6.0


def test_iter_extract_yields_early_and_holds_the_segment_until_closed(recorded):
    from appliance.recording.reader import iter_extract
    from appliance.recording.segments import try_exclusive

    d, src = recorded
    seg = list_segments(d / "cam0")[2]
    gen = iter_extract(d, "cam0", src.t_ns(210), src.t_ns(290))
    first = next(gen)
    assert first.record.seq == 210
    fd = os.open(seg.ts, os.O_RDONLY)
    try:
        assert not try_exclusive(fd)  # the ring could not delete it now
        rest = [f.record.seq for f in gen]
        assert rest == list(range(211, 291))
        assert try_exclusive(fd)  # released once the generator is done
    finally:
        os.close(fd)
    with pytest.raises(NoRecording):
        next(iter_extract(d, "cam0", src.t_ns(1000), src.t_ns(1001)))


def test_keyframes_only_decodes_each_keyframe_alone_and_like_the_full_decode(recorded):
    from appliance.recording.reader import iter_extract

    d, src = recorded
    full = {f.record.seq: f for f in iter_extract(d, "cam0", src.t_ns(130), src.t_ns(260))}
    keys = list(iter_extract(d, "cam0", src.t_ns(130), src.t_ns(260), keyframes_only=True))
    # one a gop (0.5 s at 50 fps: every 25th frame), across the segments the window spans, none before it
    assert [f.record.seq for f in keys] == [150, 175, 200, 225, 250]
    assert all(f.record.keyframe for f in keys)
    for f in keys:  # the same picture as in the full decode: a keyframe needs nothing before it
        assert np.array_equal(f.gray, full[f.record.seq].gray)
