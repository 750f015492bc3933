"""Segments checked by an independent reader (Debian's ffprobe/ffmpeg), closed and still growing."""

from __future__ import annotations

import shutil
import subprocess
import time

import numpy as np
import pytest

from appliance.recording.index import read_index
from appliance.recording.reader import extract
from appliance.recording.recorder import Recorder
from appliance.recording.segments import list_segments
from appliance.recording.synthetic import SyntheticSource, make_config, record_frames

pytestmark = pytest.mark.skipif(shutil.which("ffprobe") is None, reason="needs Debian's ffprobe")

T0 = 10**12  # sensor clock of frame 0 (any CLOCK_MONOTONIC-like value)
DROPPED = 130


def ffprobe_packets(path) -> list[tuple[int, bool, int]]:
    out = subprocess.run(
        ["ffprobe", "-v", "error", "-select_streams", "v:0", "-show_entries", "packet=pts,flags,pos",
         "-of", "csv=p=0", str(path)],
        capture_output=True, text=True, check=True,
    ).stdout.split()
    rows = []
    for line in out:
        pts, pos, flags = line.split(",")[:3]
        rows.append((int(pts), "K" in flags, int(pos)))
    return rows


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    src = SyntheticSource(320, 180, 50.0, seed=1, t0_ns=T0)
    rec = Recorder("cam0", make_config(d), 320, 180, 50.0)
    rec.start()
    record_frames(rec, src, [s for s in range(250) if s != DROPPED])
    rec.close()
    return d, src, rec.stats()


def test_ffprobe_counts_exactly_the_indexed_frames_and_keyframes(recorded):
    d, _, stats = recorded
    segs = list_segments(d / "cam0")
    assert len(segs) == 3 and stats.frames_written == 249 and stats.errors == 0
    total = 0
    for seg in segs:
        idx = read_index(seg.idx, verify_all=True)
        packets = ffprobe_packets(seg.ts)
        assert len(packets) == len(idx)
        assert [p[0] for p in packets] == list(idx.records["pts"])
        assert [i for i, p in enumerate(packets) if p[1]] == list(idx.keyframes)
        # Keyframes every gop_s = 0.5 s = 25 frames from the start of each segment.
        assert list(idx.keyframes) == list(range(0, len(idx), 25))
        off = idx.records["offset"]
        assert np.all(off % 188 == 0) and np.all(np.diff(off) > 0)
        # ffprobe's position is the PES start: inside the bytes our record says the frame took.
        pos = np.array([p[2] for p in packets])
        assert np.all(pos >= off) and np.all(pos < off + idx.records["nbytes"])
        assert idx.end_offset() == seg.ts.stat().st_size
        total += len(idx)
    assert total == 249


def test_pts_come_from_sensor_time_and_a_dropped_frame_leaves_a_gap(recorded):
    d, _, _ = recorded
    seg = list_segments(d / "cam0")[1]  # frames 100..199 without 130
    idx = read_index(seg.idx)
    seqs = list(idx.records["seq"])
    assert seqs == [s for s in range(100, 200) if s != DROPPED]
    dp = np.diff(idx.records["pts"])
    k = seqs.index(DROPPED + 1)
    assert dp[k - 1] == 3600 and np.all(np.delete(dp, k - 1) == 1800)
    assert np.all(idx.records["t_ns"] == [T0 + s * 20_000_000 for s in seqs])
    assert np.allclose(idx.records["exposure_us"], [1000.0 + s for s in seqs])


def test_every_keyframe_is_a_standalone_cut_point(recorded, tmp_path):
    """SPS/PPS and PAT/PMT before every IDR: bytes from any keyframe's offset decode cleanly."""
    d, _, _ = recorded
    seg = list_segments(d / "cam0")[0]
    idx = read_index(seg.idx)
    data = seg.ts.read_bytes()
    for k in idx.keyframes[1:]:
        cut = tmp_path / f"cut{k}.ts"
        cut.write_bytes(data[int(idx.records["offset"][k]):])
        r = subprocess.run(["ffmpeg", "-v", "error", "-i", str(cut), "-f", "null", "-"], capture_output=True, text=True)
        assert r.returncode == 0 and r.stderr == "", r.stderr
        assert len(ffprobe_packets(cut)) == len(idx) - k
    profile = subprocess.run(
        ["ffprobe", "-v", "error", "-show_entries", "stream=profile,pix_fmt,width,height", "-of", "csv=p=0",
         str(seg.ts)], capture_output=True, text=True, check=True).stdout.strip()
    # High profile as the issue asks: the writer turns the 8x8 transform back on for ultrafast.
    fields = profile.splitlines()[0].split(",")  # ffprobe prints the stream section twice
    assert fields[0] == "High", profile
    assert fields[1:] == ["320", "180", "yuv420p"], profile


def _pps_entropy_flags(ts) -> list[int]:
    """entropy_coding_mode_flag of every PPS in the file (0: CAVLC, 1: CABAC), read by ffmpeg."""
    r = subprocess.run(["ffmpeg", "-hide_banner", "-v", "info", "-i", str(ts), "-c:v", "copy", "-bsf:v", "trace_headers",
                        "-f", "null", "-"], capture_output=True, text=True, check=True)
    return [int(line.rsplit("=", 1)[1]) for line in r.stderr.splitlines() if "entropy_coding_mode_flag" in line]


def _record(d, entropy: str, n: int = 60):
    src = SyntheticSource(320, 180, 50.0, seed=4, t0_ns=T0)
    rec = Recorder("cam0", make_config(d, entropy=entropy), 320, 180, 50.0)
    rec.start()
    try:
        record_frames(rec, src, range(n))
    finally:
        rec.close()
    return list_segments(d / "cam0")[0]


def test_the_configured_entropy_coder_is_in_the_stream_and_the_pictures_do_not_depend_on_it(tmp_path):
    segs = {e: _record(tmp_path / e, e) for e in ("cavlc", "cabac")}
    for entropy, seg in segs.items():
        flags = _pps_entropy_flags(seg.ts)
        assert len(flags) >= 2 and set(flags) == {1 if entropy == "cabac" else 0}, (entropy, flags)  # a PPS per IDR
    # ultrafast decides its modes without the entropy coder's costs: the same decoded pictures,
    # so the coder trades only bytes against CPU, never accuracy
    pics = {e: extract(tmp_path / e, "cam0", 0, 2**62) for e in segs}
    assert len(pics["cavlc"]) == len(pics["cabac"]) == 60
    assert all(np.array_equal(a.gray, b.gray) for a, b in zip(pics["cavlc"], pics["cabac"]))
    assert segs["cabac"].ts.stat().st_size < segs["cavlc"].ts.stat().st_size


def test_the_default_entropy_coder_is_cavlc():
    from appliance.config import RecordingConfig
    from appliance.recording.writer import EncoderSettings

    assert RecordingConfig().entropy == "cavlc"
    assert ":cabac=0:" in EncoderSettings.from_config(RecordingConfig()).x264_params(50.0)


def test_segment_being_written_decodes_up_to_its_last_index_record(tmp_path):
    src = SyntheticSource(320, 180, 50.0, seed=2, t0_ns=T0)
    rec = Recorder("cam0", make_config(tmp_path, segment_s=60.0), 320, 180, 50.0)
    rec.start()
    try:
        record_frames(rec, src, range(120))
        deadline = time.monotonic() + 10
        while rec.stats().queue_depth and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.1)
        seg = list_segments(tmp_path / "cam0")[0]
        idx = read_index(seg.idx)  # the index first, then the TS: the TS is never behind it
        snap = tmp_path / "snapshot.ts"
        snap.write_bytes(seg.ts.read_bytes())
        assert rec.stats().segment_path == str(seg.ts)  # still open
        # tune zerolatency: no lookahead, every frame is in the file and the index while recording.
        assert len(idx) == 120 and rec.stats().encoder_lag_frames == 0
        out = subprocess.run(["ffprobe", "-v", "error", "-count_frames", "-select_streams", "v:0", "-show_entries",
                              "stream=nb_read_frames", "-of", "csv=p=0", str(snap)],
                             capture_output=True, text=True, check=True).stdout.strip()
        assert int(out.split()[0]) >= len(idx)
        last = idx.record(len(idx) - 1)
        frames = extract(tmp_path, "cam0", last.t_ns - 100_000_000, last.t_ns)
        assert [f.record.seq for f in frames] == list(range(last.seq - 5, last.seq + 1))
        err = np.abs(frames[-1].gray.astype(int) - src.image(last.seq)).mean()
        assert err < 6.0
    finally:
        rec.close()
