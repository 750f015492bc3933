"""Recorder behaviour: never blocks capture, startup errors, disk full (injected and real), service."""

from __future__ import annotations

import errno
import os
import subprocess
import threading
import time

import pytest

import appliance.recording.recorder as recorder_mod
import appliance.recording.writer as writer_mod
from appliance.recording.errors import CameraBusy, RecordingDirError
from appliance.recording.index import read_index
from appliance.recording.reader import extract, latest_record
from appliance.recording.recorder import Recorder
from appliance.recording.segments import hold, list_segments
from appliance.recording.service import CameraRecording
from appliance.recording.synthetic import SyntheticSource, make_config, record_frames
from drivers.base import Camera, CameraInfo, CameraLost, ControlRange, Frame, FrameTimeout

T0 = 4 * 10**12


def _drain(rec: Recorder, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while rec.stats().queue_depth and time.monotonic() < deadline:
        time.sleep(0.01)


def test_submit_never_blocks_and_counts_overflow(tmp_path, monkeypatch):
    gate = threading.Event()
    real_write = writer_mod.SegmentWriter.write

    def slow_write(self, gray, meta):
        gate.wait(10)
        return real_write(self, gray, meta)

    monkeypatch.setattr(writer_mod.SegmentWriter, "write", slow_write)
    src = SyntheticSource(seed=6, t0_ns=T0)
    rec = Recorder("cam0", make_config(tmp_path, queue_frames=8), 320, 180, 50.0)
    rec.start()
    try:
        results = [rec.submit(src.frame(i)) for i in range(30)]  # the encoder is stuck on frame 0
        st = rec.stats()
        assert results.count(False) == st.dropped_by_queue >= 30 - 8 - 1
        assert st.queue_depth == 8 and st.frames_submitted == 30
        gate.set()
        _drain(rec)
    finally:
        gate.set()
        rec.close()
    st = rec.stats()
    assert st.frames_written == 30 - st.dropped_by_queue and st.errors == 0


def test_unwritable_directory_is_a_startup_error_naming_the_path(tmp_path):
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("")
    rec = Recorder("cam0", make_config(blocker / "recordings"), 320, 180, 50.0)
    with pytest.raises(RecordingDirError) as exc:
        rec.start()
    assert str(blocker / "recordings" / "cam0") in str(exc.value) and exc.value.hint
    assert exc.value.exit_code == 78


def test_second_recorder_for_the_same_camera_is_refused(tmp_path):
    a = Recorder("cam0", make_config(tmp_path), 320, 180, 50.0)
    a.start()
    try:
        with pytest.raises(CameraBusy):
            Recorder("cam0", make_config(tmp_path), 320, 180, 50.0).start()
        b = Recorder("cam1", make_config(tmp_path), 320, 180, 50.0)
        b.start()
        b.close()
    finally:
        a.close()


def test_injected_enospc_pauses_then_resumes_by_itself(tmp_path, monkeypatch):
    full = threading.Event()
    real_write = os.write

    def write(fd, data):
        if full.is_set():
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(fd, data)

    real_free = recorder_mod.free_bytes
    monkeypatch.setattr(writer_mod.os, "write", write)
    monkeypatch.setattr(recorder_mod, "free_bytes", lambda p: 0 if full.is_set() else real_free(p))
    monkeypatch.setattr(recorder_mod, "DISK_RETRY_S", 0.05)
    src = SyntheticSource(seed=7, t0_ns=T0)
    rec = Recorder("cam0", make_config(tmp_path, segment_s=60.0), 320, 180, 50.0)
    rec.start()
    try:
        record_frames(rec, src, range(0, 60))
        _drain(rec)
        full.set()
        record_frames(rec, src, range(60, 100))
        _drain(rec)
        st = rec.stats()
        assert st.disk_full and st.disk_full_events == 1 and st.dropped_disk_full >= 40 - 12
        full.clear()
        time.sleep(0.1)
        record_frames(rec, src, range(100, 160))
    finally:
        full.clear()
        rec.close()
    st = rec.stats()
    assert not st.disk_full and st.errors == 0
    segs = list_segments(tmp_path / "cam0")
    assert len(segs) == 2  # the cut-back segment from before, a new one after
    first = read_index(segs[0].idx)
    assert first.end_offset() == segs[0].ts.stat().st_size  # cut back to its last indexed frame
    assert list(read_index(segs[1].idx).records["seq"]) == list(range(101, 160)) or \
        read_index(segs[1].idx).records["seq"][-1] == 159
    frames = extract(tmp_path, "cam0", src.t_ns(150), src.t_ns(159))
    assert [f.record.seq for f in frames] == list(range(150, 160))


def _mount_tmpfs(path, size: str) -> bool:
    path.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True)
    return r.returncode == 0


def test_real_full_disk_keeps_the_newest_data_and_resumes(tmp_path, monkeypatch):
    mnt = tmp_path / "small"
    if not _mount_tmpfs(mnt, "2m"):
        pytest.skip("cannot mount a tmpfs here (needs root); the injected ENOSPC test covers the logic")
    monkeypatch.setattr(recorder_mod, "DISK_RETRY_S", 0.05)
    try:
        src = SyntheticSource(seed=8, t0_ns=T0, noise=3)
        # Noise and near-lossless encoding make big frames: 2 MB fills within a few hundred frames.
        rec = Recorder("cam0", make_config(mnt, segment_s=1.0, crf=1), 320, 180, 50.0)
        rec.start()
        try:
            record_frames(rec, src, range(400))
            _drain(rec)
            time.sleep(0.3)
            st = rec.stats()
            assert st.disk_full_events >= 1 and st.bytes_written > 4 * 1024 * 1024
            # Every frame is accounted for: in the file, counted as dropped, or in x264's lookahead.
            assert st.frames_written + st.dropped_disk_full + st.encoder_lag_frames == 400
            assert st.encoder_lag_frames == rec._seg.pending <= 12
            assert not st.disk_full
            segs = list_segments(mnt / "cam0")
            assert segs[0].number > 1  # the oldest went
            # The newest data is there and decodes.
            last = latest_record(mnt, "cam0").seq
            assert last >= 380
            got = extract(mnt, "cam0", src.t_ns(last - 5), src.t_ns(last))
            # Every indexed frame of the window comes back (a disk-full event may have cost one).
            indexed = [int(q) for seg in list_segments(mnt / "cam0") for q in read_index(seg.idx).records["seq"]
                       if last - 5 <= q <= last]
            assert [f.record.seq for f in got] == indexed and len(indexed) >= 4 and indexed[-1] == last

            # Readers hold every closed segment and ballast fills the disk: recording must pause…
            fds = []
            for s in list_segments(mnt / "cam0"):
                fd = os.open(s.ts, os.O_RDONLY)
                hold(fd)
                fds.append(fd)
            ballast = mnt / "ballast"
            with open(ballast, "wb") as f:
                try:
                    while True:
                        f.write(b"\0" * 65536)
                        f.flush()
                except OSError:
                    pass
            record_frames(rec, src, range(400, 520))
            _drain(rec)
            time.sleep(0.2)
            paused = rec.stats()
            assert paused.disk_full and paused.dropped_disk_full > 0
            # …and resume by itself when space returns.
            ballast.unlink()
            for fd in fds:
                os.close(fd)
            time.sleep(0.2)
            record_frames(rec, src, range(520, 600))
            _drain(rec)
        finally:
            rec.close()
        st = rec.stats()
        assert not st.disk_full and st.errors == 0
        # Every frame is still accounted for; the 2 MB disk fills again as recording resumes, so a
        # later disk-full event may cost a frame here too — but only one the stats count as dropped.
        assert st.frames_written + st.dropped_disk_full + st.encoder_lag_frames == 600
        got = extract(mnt, "cam0", src.t_ns(590), src.t_ns(599))
        indexed = [int(q) for seg in list_segments(mnt / "cam0") for q in read_index(seg.idx).records["seq"]
                   if 590 <= q <= 599]
        assert [f.record.seq for f in got] == indexed and len(indexed) >= 8 and indexed[-1] == 599
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


class FakeCamera(Camera):
    driver = "fake"

    def __init__(self, src: SyntheticSource, seqs: range, lose_after: bool = True) -> None:
        super().__init__("fake")
        self.src, self.seqs, self.lose_after = src, iter(seqs), lose_after

    def open(self) -> None: ...
    def close(self) -> None: ...
    def start(self) -> None: ...
    def stop(self) -> None: ...

    def read(self, timeout_s: float = 1.0) -> Frame:
        try:
            s = next(self.seqs)
        except StopIteration:
            if self.lose_after:
                raise CameraLost("unplugged", hint="plug it back in") from None
            time.sleep(timeout_s)
            raise FrameTimeout("no frame") from None
        time.sleep(0.003)
        f = self.src.frame(s)
        return Frame(f.gray, s, f.t_ns, f.exposure_us, f.gain_db)

    def info(self) -> CameraInfo:
        return CameraInfo("fake", "fake", width=320, height=180)

    def _control_bounds(self, name: str) -> ControlRange:
        return ControlRange(0, 1)

    def _control_get(self, name: str) -> float:
        return 0.0

    def _control_set(self, name: str, value: float) -> None: ...


def test_capture_service_reports_a_lost_camera_and_takes_a_replacement(tmp_path):
    src = SyntheticSource(seed=9, t0_ns=T0)
    rec = Recorder("cam0", make_config(tmp_path, segment_s=60.0), 320, 180, 50.0)
    svc = CameraRecording(FakeCamera(src, range(0, 40)), rec, read_timeout_s=0.2)
    svc.start()
    deadline = time.monotonic() + 10
    while svc.alive and time.monotonic() < deadline:
        time.sleep(0.01)
    st = svc.stats()
    assert not svc.alive and st.camera_lost and st.frames_read == 40
    assert st.last_frame_t_ns == src.t_ns(39) and svc.seconds_since_last_frame() < 5
    # The reopened camera restarts its sequence numbers: the recording goes on in a new segment.
    later = SyntheticSource(seed=9, t0_ns=T0 + 10**9)
    svc.swap_camera(FakeCamera(later, range(0, 30), lose_after=False))
    while svc.stats().frames_read < 70 and time.monotonic() < deadline:
        time.sleep(0.01)
    svc.stop()
    st = svc.stats()
    assert not st.camera_lost and st.frames_read == 70
    assert st.recorder.frames_written == 70 and st.recorder.segments_started == 2
    segs = list_segments(tmp_path / "cam0")
    assert [list(read_index(s.idx).records["seq"]) for s in segs] == [list(range(40)), list(range(30))]


def test_capture_reports_its_longest_wait_between_frames_then_starts_again(tmp_path):
    class StallingCamera(FakeCamera):
        def read(self, timeout_s: float = 1.0) -> Frame:
            frame = super().read(timeout_s)
            if frame.seq == 10:
                time.sleep(0.3)  # this thread held up: the frame after it comes 300 ms late
            return frame

    src = SyntheticSource(seed=9, t0_ns=T0)
    rec = Recorder("cam0", make_config(tmp_path, segment_s=60.0), 320, 180, 50.0)
    svc = CameraRecording(StallingCamera(src, range(0, 30)), rec, read_timeout_s=0.2)
    svc.start()
    deadline = time.monotonic() + 10
    while svc.alive and time.monotonic() < deadline:
        time.sleep(0.01)
    svc.stop()
    assert svc.stats().frames_read == 30
    assert 290 <= svc.take_longest_gap_ms() < 2000
    assert svc.take_longest_gap_ms() == 0.0  # asked again: nothing read since


def test_courtside_record_gives_the_camera_room_for_the_queue(tmp_path, monkeypatch, capsys):
    import drivers.factory
    from appliance.cli import main as cli_main

    opened: list[dict] = []

    def fake_open(cam_cfg, apply_controls=True, zero_copy=False, frames_held=0):
        opened.append({"name": cam_cfg.name, "frames_held": frames_held})
        return FakeCamera(SyntheticSource(seed=10, t0_ns=T0), range(0, 30), lose_after=False)

    monkeypatch.setattr(drivers.factory, "open_camera", fake_open)
    cfg = tmp_path / "courtside.toml"
    cfg.write_text(f'[recording]\ndir = "{tmp_path / "rec"}"\nqueue_frames = 37\nmin_free_mb = 0\n\n'
                   '[[cameras]]\nname = "cam0"\ndriver = "mock"\nwidth = 320\nheight = 180\n')
    import signal

    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        rc = cli_main(["--config", str(cfg), "record", "--duration", "0.6s", "--stats-every", "0"])
    finally:  # the command installs its own stop handlers: give pytest back its own
        for sig, handler in saved.items():
            signal.signal(sig, handler)
    assert rc == 0, capsys.readouterr().err
    assert opened == [{"name": "cam0", "frames_held": 37}]
    segs = list_segments(tmp_path / "rec" / "cam0")
    assert segs and len(read_index(segs[0].idx)) == 30
