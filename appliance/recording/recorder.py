"""Recorder: the bounded queue between capture and encoder, segment rotation, ring, disk-full.

`submit()` runs on the capture thread and never blocks: it only enqueues (or counts a drop when
the queue is full). One worker thread encodes, muxes, indexes, rotates segments and prunes.
"""

from __future__ import annotations

import errno
import fcntl
import logging
import os
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from appliance.log import log_event
from appliance.recording.errors import CameraBusy, DiskFull, RecordingDirError
from appliance.recording.heap import release_free_heap
from appliance.recording.index import IndexRecord
from appliance.recording.repair import repair_camera_dir
from appliance.recording.ring import RingPolicy, free_bytes, prune
from appliance.recording.segments import camera_dir, list_segments, new_segment
from appliance.recording.writer import EncoderSettings, FrameMeta, SegmentWriter, wall_ns_for

log = logging.getLogger("appliance.recording.recorder")

_ROTATE = object()
_STOP = object()
PRUNE_EVERY_S = 5.0
DISK_RETRY_S = 1.0
DROP_LOG_EVERY_S = 5.0


@dataclass
class RecorderStats:
    camera: str
    segment_path: str | None
    queue_depth: int
    queue_capacity: int
    frames_submitted: int
    frames_written: int
    dropped_by_queue: int
    dropped_disk_full: int
    dropped_non_monotonic: int
    encoder_lag_frames: int  # frames submitted but not yet in the file and index
    encoder_lag_ms: float  # submit → indexed, for the newest indexed frame
    bytes_written: int  # all segments since start
    segment_bytes: int
    segments_started: int
    disk_free_bytes: int
    disk_full: bool
    disk_full_events: int
    errors: int
    last_error: str | None
    last_t_ns: int | None  # sensor time of the newest indexed frame


class Recorder:
    """One camera's recorder. `rec_cfg` is a RecordingConfig (or anything with its fields)."""

    def __init__(self, camera_name: str, rec_cfg: object, width: int, height: int, fps: float) -> None:
        self.camera_name = camera_name
        self.recordings_dir = Path(getattr(rec_cfg, "dir"))
        self.cam_dir = camera_dir(self.recordings_dir, camera_name)
        self.width, self.height, self.fps = width, height, fps
        self.segment_ns = int(float(getattr(rec_cfg, "segment_s", 60.0)) * 1e9)
        self.encoder = EncoderSettings.from_config(rec_cfg)
        self.policy = RingPolicy.from_config(rec_cfg)
        self._queue: queue.Queue = queue.Queue(maxsize=int(getattr(rec_cfg, "queue_frames", 50)))
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._lock_fd = -1
        self._seg: SegmentWriter | None = None
        self._next_number = 1
        self._last_prune = 0.0
        self._disk_full_since: float | None = None
        self._last_disk_try = 0.0
        self._last_drop_log = 0.0
        self._closed_bytes = 0
        self._closed_frames = 0
        self._last_t_ns: int | None = None
        self._lag_ms = 0.0
        self._free = 0
        self._rate_bps = 0.0
        self._n = dict(submitted=0, dropped_queue=0, dropped_disk=0, dropped_nonmono=0,
                       segments=0, disk_full_events=0, errors=0)
        self._last_error: str | None = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Check the directory, take the camera lock, repair what a crash left, start the worker."""
        try:
            self.cam_dir.mkdir(parents=True, exist_ok=True)
            probe = self.cam_dir / ".write-test"
            probe.write_bytes(b"")
            probe.unlink()
            self._lock_fd = os.open(self.cam_dir / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise RecordingDirError(
                f"cannot write recordings directory {self.cam_dir}: {exc.strerror or exc}",
                hint="create it, mount the disk or give the courtside user write access (recording.dir)",
            ) from exc
        try:
            fcntl.flock(self._lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self._lock_fd)
            self._lock_fd = -1
            raise CameraBusy(
                f"camera {self.camera_name} is already being recorded into {self.cam_dir}",
                hint="stop the other `courtside run`/`courtside record`, or use another recording.dir",
            ) from None
        existing = list_segments(self.cam_dir)
        for rep in repair_camera_dir(existing):
            if not rep.ok_before:
                log_event(log, "recovered_segment", logging.WARNING, camera=self.camera_name, path=str(rep.path),
                          frames=rep.records_after, rebuilt=rep.rebuilt, problems=";".join(rep.problems))
        self._next_number = (existing[-1].number + 1) if existing else 1
        self._free = free_bytes(self.cam_dir)
        self._thread = threading.Thread(target=self._run, name=f"rec-{self.camera_name}", daemon=True)
        self._thread.start()
        log_event(log, "recorder_started", camera=self.camera_name, dir=str(self.cam_dir),
                  next_segment=self._next_number, preset=self.encoder.preset, gop_s=self.encoder.gop_s)

    @property
    def queue_capacity(self) -> int:
        return self._queue.maxsize

    def submit(self, frame: object) -> bool:
        """Hand a driver Frame to the encoder; never blocks. False when the queue was full (counted).

        The recorder keeps a reference to `frame.data`: the driver must not reuse that buffer."""
        now = time.clock_gettime_ns(time.CLOCK_MONOTONIC)
        item = (frame, wall_ns_for(frame.t_ns), now)
        with self._lock:
            self._n["submitted"] += 1
        try:
            self._queue.put_nowait(item)
            return True
        except queue.Full:
            with self._lock:
                self._n["dropped_queue"] += 1
                dropped = self._n["dropped_queue"]
            if now / 1e9 - self._last_drop_log > DROP_LOG_EVERY_S:
                self._last_drop_log = now / 1e9
                log_event(log, "encoder_behind", logging.WARNING, camera=self.camera_name,
                          dropped_by_queue=dropped, queue_frames=self._queue.maxsize)
            return False

    def new_segment(self) -> None:
        """Close the current segment at the next frame (after a camera reopen or swap)."""
        self._queue.put(_ROTATE)

    def close(self, timeout_s: float = 10.0) -> None:
        """Encode what is queued, close the segment, release the camera lock."""
        if self._thread is not None:
            self._queue.put(_STOP)
            self._thread.join(timeout_s)
            self._thread = None
        if self._lock_fd >= 0:
            os.close(self._lock_fd)
            self._lock_fd = -1

    def stats(self) -> RecorderStats:
        seg = self._seg
        with self._lock:
            n = dict(self._n)
            n["written"] = self._closed_frames + (seg.frames_written if seg else 0)
            seg_bytes = seg.bytes_written if seg else 0
            return RecorderStats(
                camera=self.camera_name, segment_path=str(seg.files.ts) if seg else None,
                queue_depth=self._queue.qsize(), queue_capacity=self.queue_capacity,
                frames_submitted=n["submitted"], frames_written=n["written"],
                dropped_by_queue=n["dropped_queue"], dropped_disk_full=n["dropped_disk"],
                dropped_non_monotonic=n["dropped_nonmono"],
                encoder_lag_frames=max(0, n["submitted"] - n["written"] - n["dropped_queue"] - n["dropped_disk"]
                                       - n["dropped_nonmono"]),
                encoder_lag_ms=self._lag_ms, bytes_written=self._closed_bytes + seg_bytes, segment_bytes=seg_bytes,
                segments_started=n["segments"], disk_free_bytes=self._free,
                disk_full=self._disk_full_since is not None, disk_full_events=n["disk_full_events"],
                errors=n["errors"], last_error=self._last_error, last_t_ns=self._last_t_ns,
            )

    # ------------------------------------------------------------------ worker
    def _run(self) -> None:
        while True:
            try:
                item = self._queue.get(timeout=0.5)
            except queue.Empty:
                self._housekeeping()
                continue
            if item is _STOP:
                self._close_segment()
                return
            if item is _ROTATE:
                self._close_segment()
                continue
            try:
                self._record(*item)
            except Exception as exc:  # keep recording whatever one frame did; the log has it
                self._count("errors")
                self._last_error = repr(exc)
                log.error("recorder_error", exc_info=True, extra={"camera": self.camera_name})
                self._abandon_segment()
            self._housekeeping()

    def _record(self, frame: object, wall_ns: int, submit_ns: int) -> None:
        if self._disk_full_since is not None and not self._disk_recovered():
            self._count("dropped_disk")
            return
        gray = frame.gray
        h, w = gray.shape[:2]
        seg = self._seg
        if seg is not None and (
            frame.t_ns - seg.first_t_ns >= self.segment_ns or (w, h) != (seg.width, seg.height)
        ):
            self._close_segment()
            seg = self._seg  # None, also when closing found the disk full
            if self._disk_full_since is not None:
                self._count("dropped_disk")
                return
        if seg is not None and seg.last_t_ns is not None and frame.t_ns <= seg.last_t_ns:
            self._count("dropped_nonmono")
            log_event(log, "frame_time_backwards", logging.WARNING, camera=self.camera_name, t_ns=frame.t_ns,
                      last_t_ns=seg.last_t_ns)
            return
        meta = FrameMeta(int(frame.seq), int(frame.t_ns), wall_ns, float(frame.exposure_us), float(frame.gain_db),
                         submit_ns)
        try:
            if seg is None:
                seg = self._open_segment(w, h, frame.t_ns, wall_ns)
            records = seg.write(gray, meta)
        except (DiskFull, OSError) as exc:
            if not _is_disk_full(exc):
                raise
            # A failed write leaves this frame among the encoder's pending ones; a failed open does not.
            self._on_disk_full(extra_lost=0 if self._seg is not None else 1)
            return
        self._account(records)

    def _open_segment(self, w: int, h: int, t_ns: int, wall_ns: int) -> SegmentWriter:
        files = new_segment(self.cam_dir, self._next_number, wall_ns)
        self._next_number += 1
        try:
            seg = SegmentWriter(files, w, h, self.fps, self.encoder, base_t_ns=t_ns)
        except BaseException:
            for p in (files.ts, files.idx):  # a half-created segment would only confuse readers
                p.unlink(missing_ok=True)
            raise
        with self._lock:
            self._seg = seg
            self._n["segments"] += 1
        log_event(log, "segment_opened", camera=self.camera_name, path=str(files.ts), width=w, height=h)
        self._prune()
        return seg

    def _close_segment(self) -> None:
        seg = self._seg
        if seg is None:
            return
        try:
            self._account(seg.close())
        except (DiskFull, OSError) as exc:
            if not _is_disk_full(exc):
                raise
            self._on_disk_full(extra_lost=0)
            return
        with self._lock:
            self._closed_bytes += seg.bytes_written
            self._closed_frames += seg.frames_written
            self._seg = None
        trim_ms = release_free_heap()  # the torn-down encoder's arenas, or RSS creeps up over the first rotations
        log_event(log, "segment_closed", camera=self.camera_name, path=str(seg.files.ts), frames=seg.frames_written,
                  bytes=seg.bytes_written, heap_trim_ms=round(trim_ms, 1))

    def _abandon_segment(self) -> None:
        seg = self._seg
        if seg is None:
            return
        seg.abandon()
        with self._lock:
            self._closed_bytes += seg.last_record.offset + seg.last_record.nbytes if seg.last_record else 0
            self._closed_frames += seg.frames_written
            self._seg = None

    def _account(self, records: list[IndexRecord]) -> None:
        if not records:
            return
        now = time.clock_gettime_ns(time.CLOCK_MONOTONIC)
        last = records[-1]
        with self._lock:
            self._last_t_ns = last.t_ns
        seg = self._seg
        if seg is not None and seg.last_submit_ns:
            self._lag_ms = (now - seg.last_submit_ns) / 1e6

    # ------------------------------------------------------------------ ring and disk
    def _housekeeping(self) -> None:
        now = time.monotonic()
        if now - self._last_prune >= PRUNE_EVERY_S:
            self._prune()
            release_free_heap()

    def _prune(self, need_free_bytes: int = 0) -> int:
        self._last_prune = time.monotonic()
        try:
            res = prune(self.recordings_dir, self.policy, need_free_bytes=need_free_bytes)
            self._free = res.free_bytes
            return res.freed_bytes
        except OSError as exc:
            self._count("errors")
            self._last_error = f"prune: {exc}"
            log_event(log, "prune_failed", logging.ERROR, dir=str(self.recordings_dir), error=str(exc))
            return 0

    def _room_wanted(self) -> int:
        """Free bytes to ask for after ENOSPC: a few seconds of the current bitrate (≥ 256 KiB),
        but never more than a tenth of the filesystem (a tiny disk must still record)."""
        seg = self._seg
        if seg is not None and seg.first_t_ns is not None and seg.last_t_ns and seg.last_t_ns > seg.first_t_ns:
            self._rate_bps = seg.bytes_written / ((seg.last_t_ns - seg.first_t_ns) / 1e9)
        try:
            st = os.statvfs(self.cam_dir)
            cap = st.f_blocks * st.f_frsize // 10
        except OSError:
            cap = 1 << 20
        return min(max(256 << 10, int(self._rate_bps * 3)), cap)

    def _on_disk_full(self, extra_lost: int) -> None:
        want = self._room_wanted()
        lost = extra_lost + (self._seg.pending if self._seg is not None else 0)  # x264's lookahead is lost
        self._abandon_segment()
        self._count("dropped_disk", lost)
        with self._lock:
            self._n["disk_full_events"] += 1
        freed = self._prune(need_free_bytes=want)
        self._free = free_bytes(self.cam_dir)
        if self._free >= want:
            log_event(log, "disk_full_pruned", logging.WARNING, camera=self.camera_name, freed_bytes=freed,
                      free_bytes=self._free)
            return  # the next frame opens a new segment
        self._disk_full_since = time.monotonic()
        self._last_disk_try = self._disk_full_since
        log_event(log, "disk_full", logging.ERROR, camera=self.camera_name, dir=str(self.cam_dir),
                  free_bytes=self._free, hint="recording pauses until space returns")

    def _disk_recovered(self) -> bool:
        now = time.monotonic()
        if now - self._last_disk_try < DISK_RETRY_S:
            return False
        self._last_disk_try = now
        want = self._room_wanted()
        self._prune(need_free_bytes=want)
        self._free = free_bytes(self.cam_dir)
        if self._free < want:
            return False
        log_event(log, "disk_space_back", camera=self.camera_name, free_bytes=self._free,
                  paused_s=round(now - (self._disk_full_since or now), 1))
        self._disk_full_since = None
        return True

    def _count(self, key: str, n: int = 1) -> None:
        with self._lock:
            self._n[key] += n


def _is_disk_full(exc: BaseException) -> bool:
    return isinstance(exc, DiskFull) or getattr(exc, "errno", None) in (errno.ENOSPC, errno.EDQUOT)
