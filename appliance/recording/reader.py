"""Read frames back out of the recording, also from the segment still being written.

`extract()` finds the segments whose index overlaps the window, holds them (shared flock, so the
ring cannot delete them), and for each one opens the TS at the byte offset of the keyframe at or
before the window, reading only up to the end of the last frame it needs (which, in the live
segment, is always inside the part already written: records are appended after their bytes).
"""

from __future__ import annotations

import logging
import os
import time
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import av
import numpy as np

from appliance.log import log_event
from appliance.recording.errors import IndexCorrupt, NoRecording
from appliance.recording.index import IndexRecord, SegmentIndex, current_boot_id, read_index, read_last_record
from appliance.recording.segments import SegmentFiles, camera_dir, hold, list_segments

log = logging.getLogger("appliance.recording.reader")

TS_PACKET = 188
_OPEN_OPTIONS = {"probesize": "32768", "analyzeduration": "0"}


@dataclass(slots=True)
class DecodedFrame:
    gray: np.ndarray  # (h, w) uint8
    record: IndexRecord


@dataclass
class WindowPart:
    """The slice of one segment a window needs: records [first, stop) of which [wanted, stop) are in it."""

    seg: SegmentFiles
    index: SegmentIndex
    first: int  # the keyframe at or before the window (or the segment's first frame)
    wanted: int
    stop: int

    @property
    def start_offset(self) -> int:
        return int(self.index.records["offset"][self.first])

    @property
    def end_offset(self) -> int:
        last = self.index.records[self.stop - 1]
        return int(last["offset"]) + int(last["nbytes"])


class BoundedReader:
    """A read-only file object over [start, end) of an fd: PyAV sees EOF where our data ends."""

    def __init__(self, fd: int, start: int, end: int) -> None:
        self._fd, self._pos, self._end = fd, start, end

    def read(self, n: int = -1) -> bytes:
        if n < 0 or n > self._end - self._pos:
            n = self._end - self._pos
        data = os.pread(self._fd, n, self._pos) if n > 0 else b""
        self._pos += len(data)
        return data


def plan_window(recordings_dir: str | os.PathLike[str], camera: str, t_from_ns: int, t_to_ns: int) -> list[WindowPart]:
    """Which segments and records cover [t_from_ns, t_to_ns] (this boot's recordings only)."""
    parts = []
    boot = current_boot_id()
    for seg in list_segments(camera_dir(recordings_dir, camera)):
        try:
            idx = read_index(seg.idx)
        except (OSError, IndexCorrupt) as exc:
            log_event(log, "segment_skipped", logging.WARNING, path=str(seg.ts), reason=str(exc))
            continue
        if idx.header.boot_id != boot or not len(idx):
            continue
        t = idx.records["t_ns"]
        if t[-1] < t_from_ns or t[0] > t_to_ns:
            continue
        wanted = int(np.searchsorted(t, t_from_ns, "left"))
        stop = int(np.searchsorted(t, t_to_ns, "right"))
        if wanted >= stop:
            continue
        keys = idx.keyframes
        before = keys[keys <= wanted]
        first = int(before[-1]) if len(before) else 0
        parts.append(WindowPart(seg, idx, first, wanted, stop))
    return parts


def extract(
    recordings_dir: str | os.PathLike[str], camera_name: str, t_from_ns: int, t_to_ns: int
) -> list[DecodedFrame]:
    """Decoded gray frames with sensor time in [t_from_ns, t_to_ns], oldest first.

    Raises NoRecording when no recorded frame falls in the window. A corrupt or truncated
    segment is skipped with a warning (its frames are missing from the result)."""
    parts = plan_window(recordings_dir, camera_name, t_from_ns, t_to_ns)
    out: list[DecodedFrame] = []
    with ExitStack() as stack:
        held = [(p, _open_held(p.seg, stack)) for p in parts]
        for part, fd in held:
            if fd is None:
                continue
            try:
                out.extend(_decode_part(part, fd))
            except (av.error.FFmpegError, OSError, ValueError) as exc:
                log_event(log, "segment_skipped", logging.WARNING, path=str(part.seg.ts), reason=str(exc))
    if not out:
        raise NoRecording(
            f"no recorded frames of camera {camera_name} between t_ns={t_from_ns} and {t_to_ns}",
            hint="check that the camera is recording and the window is not older than the ring keeps",
        )
    return out


def _open_held(seg: SegmentFiles, stack: ExitStack) -> int | None:
    try:
        fd = os.open(seg.ts, os.O_RDONLY)
    except FileNotFoundError:
        return None
    stack.callback(os.close, fd)
    hold(fd)
    if os.fstat(fd).st_nlink == 0:  # pruned between listing and holding
        return None
    return fd


def clip_to_file(part: WindowPart, fd: int) -> WindowPart | None:
    """Drop records whose bytes are not (all) in the file: a TS cut shorter than its index."""
    size = os.fstat(fd).st_size
    usable = size - size % TS_PACKET
    recs = part.index.records
    ends = recs["offset"][: part.stop] + recs["nbytes"][: part.stop]
    stop = int(np.searchsorted(ends, usable, "right"))
    if stop < part.stop:
        log_event(log, "segment_truncated", logging.WARNING, path=str(part.seg.ts), ts_bytes=size,
                  index_frames=len(recs), readable_frames=stop)
    if stop <= part.wanted:
        return None
    return WindowPart(part.seg, part.index, part.first, part.wanted, stop)


def _decode_part(part: WindowPart, fd: int) -> Iterator[DecodedFrame]:
    clipped = clip_to_file(part, fd)
    if clipped is None:
        return
    part = clipped
    end = part.end_offset
    recs = part.index.records
    by_pts = {int(p): i for i, p in enumerate(recs["pts"][part.first : part.stop], start=part.first)}
    with av.open(BoundedReader(fd, part.start_offset, end), format="mpegts", options=_OPEN_OPTIONS) as container:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        for frame in container.decode(stream):
            i = by_pts.get(frame.pts)
            if i is None or i < part.wanted:
                continue
            yield DecodedFrame(_luma(frame), part.index.record(i))
            if i >= part.stop - 1:
                return


def _luma(frame: av.VideoFrame) -> np.ndarray:
    plane = frame.planes[0]
    h, w = frame.height, frame.width
    return np.frombuffer(plane, np.uint8).reshape(h, plane.line_size)[:, :w].copy()


def latest_record(recordings_dir: str | os.PathLike[str], camera: str) -> IndexRecord | None:
    """The newest indexed frame of a camera (this boot), or None."""
    boot = current_boot_id()
    for seg in reversed(list_segments(camera_dir(recordings_dir, camera))):
        try:
            rec = read_last_record(seg.idx)
            hdr = read_index(seg.idx).header if rec is not None else None
        except (OSError, IndexCorrupt):
            continue
        if rec is not None and hdr is not None and hdr.boot_id == boot:
            return rec
    return None


def wait_until_recorded(recordings_dir: str | os.PathLike[str], camera: str, t_ns: int, timeout_s: float) -> bool:
    """Block until a frame with sensor time ≥ t_ns is indexed (True), or the timeout passes (False)."""
    deadline = time.monotonic() + timeout_s
    cam = camera_dir(recordings_dir, camera)
    while True:
        segs = list_segments(cam)
        if segs:
            try:
                rec = read_last_record(segs[-1].idx)
            except OSError:
                rec = None
            if rec is not None and rec.t_ns >= t_ns:
                return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.005)


def wall_to_t_ns(record: IndexRecord, wall_ns: int) -> int:
    """Map a wall-clock time onto the sensor clock using a record's pair of times."""
    return wall_ns - (record.wall_ns - record.t_ns)
