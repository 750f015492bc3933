"""After a crash the index is checked against the TS and rebuilt from it when they disagree."""

from __future__ import annotations

import shutil
import subprocess

import numpy as np
import pytest

from appliance.recording.index import HEADER_SIZE, RECORD_SIZE, read_index
from appliance.recording.recorder import Recorder
from appliance.recording.repair import check_and_repair, scan_ts
from appliance.recording.segments import list_segments
from appliance.recording.synthetic import SyntheticSource, make_config, record_frames

T0 = 3 * 10**12


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    rec = Recorder("cam0", make_config(d, segment_s=60.0), 320, 180, 50.0)
    rec.start()
    record_frames(rec, SyntheticSource(320, 180, 50.0, seed=5, t0_ns=T0), range(80))
    rec.close()
    seg = list_segments(d / "cam0")[0]
    return seg.ts.read_bytes(), seg.idx.read_bytes(), read_index(seg.idx)


@pytest.fixture
def seg(pristine, tmp_path):
    ts_bytes, idx_bytes, _ = pristine
    cam = tmp_path / "cam0"
    cam.mkdir()
    (cam / "00000001-20240101T000000Z.ts").write_bytes(ts_bytes)
    (cam / "00000001-20240101T000000Z.idx").write_bytes(idx_bytes)
    return list_segments(cam)[0]


def ffprobe_count(path) -> int:
    out = subprocess.run(["ffprobe", "-v", "error", "-select_streams", "v:0", "-show_entries", "packet=pts",
                          "-of", "csv=p=0", str(path)], capture_output=True, text=True, check=True).stdout
    return len(out.split())


def test_scan_finds_the_same_frames_as_the_writer(pristine):
    ts_bytes, _, idx = pristine
    frames, good = scan_ts(ts_bytes)
    assert good == len(ts_bytes)
    assert [f.offset for f in frames] == list(idx.records["offset"])
    assert [f.pts for f in frames] == list(idx.records["pts"])
    assert [i for i, f in enumerate(frames) if f.keyframe] == list(idx.keyframes)


def test_consistent_segment_is_left_alone(seg, pristine):
    rep = check_and_repair(seg)
    assert rep.ok_before and rep.records_after == 80
    assert seg.idx.read_bytes() == pristine[1]


def test_missing_records_are_rebuilt_from_the_ts(seg, pristine):
    _, idx_bytes, idx = pristine
    seg.idx.write_bytes(idx_bytes[: HEADER_SIZE + 70 * RECORD_SIZE] + b"\x00" * 17)  # lost tail + torn record
    rep = check_and_repair(seg)
    # The last frame has no record, but its last TS packet ends its PES: it is whole and kept.
    assert not rep.ok_before and rep.rebuilt == 10 and rep.records_after == 80 and rep.ts_bytes_cut == 0
    new = read_index(seg.idx, verify_all=True)
    assert list(new.records["pts"]) == list(idx.records["pts"])
    assert list(new.records["offset"]) == list(idx.records["offset"])
    assert list(new.records["nbytes"]) == list(idx.records["nbytes"])
    # Sensor times come back from the PTS and the header's base time (within a 90 kHz tick).
    assert np.all(np.abs(new.records["t_ns"] - idx.records["t_ns"]) <= 11_112)
    assert list(new.records["seq"][70:]) == list(range(70, 80))
    assert np.all(new.records["flags"][70:] & 2) and not np.any(new.records["flags"][:70] & 2)
    assert ffprobe_count(seg.ts) == 80


def test_a_last_frame_cut_at_a_packet_boundary_is_not_trusted(seg, pristine):
    ts_bytes, idx_bytes, idx = pristine
    frames, _ = scan_ts(ts_bytes)
    assert sum(f.whole for f in frames) >= 76  # only a PES that exactly fills its last packet is not
    assert all(f.end <= f.offset + int(n) for f, n in zip(frames, idx.records["nbytes"]))
    k = 75  # a keyframe: many packets, PAT/PMT first
    start, n_packets = int(idx.records["offset"][k]), int(idx.records["nbytes"][k]) // 188
    for keep in (1, 3, n_packets // 2, n_packets - 1):
        seg.ts.write_bytes(ts_bytes[: start + keep * 188])
        seg.idx.write_bytes(idx_bytes[: HEADER_SIZE + k * RECORD_SIZE])
        rep = check_and_repair(seg)
        assert rep.records_after == k and seg.ts.stat().st_size == start, keep
    seg.ts.write_bytes(ts_bytes[: start + n_packets * 188])  # all of it, still no record
    seg.idx.write_bytes(idx_bytes[: HEADER_SIZE + k * RECORD_SIZE])
    assert check_and_repair(seg).records_after == k + 1
    assert ffprobe_count(seg.ts) == k + 1


def test_ts_cut_inside_a_frame_loses_only_that_frame(seg, pristine):
    ts_bytes, _, idx = pristine
    # kill -9 inside the muxer's writes of frame 75 (a keyframe): its index record was never written.
    start, nbytes = int(idx.records["offset"][75]), int(idx.records["nbytes"][75])
    assert nbytes > 2 * 188
    cut = start + nbytes // 2 + 57  # not even on a packet boundary
    seg.ts.write_bytes(ts_bytes[:cut])
    seg.idx.write_bytes(pristine[1][: HEADER_SIZE + 75 * RECORD_SIZE])
    rep = check_and_repair(seg)
    assert rep.records_after == 75 and rep.ts_bytes_cut == cut - start
    assert seg.ts.stat().st_size == start
    assert ffprobe_count(seg.ts) == 75
    r = subprocess.run(["ffmpeg", "-v", "error", "-i", str(seg.ts), "-f", "null", "-"], capture_output=True, text=True)
    assert r.returncode == 0 and r.stderr == ""


def test_index_pointing_past_the_ts_is_cut_back(seg, pristine):
    ts_bytes, _, idx = pristine
    seg.ts.write_bytes(ts_bytes[: int(idx.records["offset"][60])])  # power loss: TS lost its tail
    rep = check_and_repair(seg)
    assert rep.records_after == 60 and rep.dropped == 20
    assert read_index(seg.idx).end_offset() == seg.ts.stat().st_size
    assert ffprobe_count(seg.ts) == 60


def test_unindexed_segment_is_reported_not_destroyed(seg, pristine):
    seg.idx.write_bytes(b"")
    rep = check_and_repair(seg)
    assert not rep.ok_before and rep.problems
    assert seg.ts.read_bytes() == pristine[0]
