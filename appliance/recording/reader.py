"""Read frames back out of the recording, also from the segment still being written.

`extract()` finds the segments whose index overlaps the window, holds them (shared flock, so the
ring cannot delete them), and for each one reads the TS from the byte offset of the keyframe at or
before the window up to the end of the last frame it needs (which, in the live segment, is always
inside the part already written: records are appended after their bytes).

Where the time goes, and what keeps it short (bench/bench_recorder.py measures it):
- indexes: summaries (three small reads) pick the segments, newest first, stopping at the first
  one older than the window; whole indexes come from a cache that reads only what was appended;
- no probing: the bytes are split into H.264 access units by `tsdemux` (the index already says
  where every frame is) and fed to a bare h264 CodecContext, instead of `av.open`, whose
  stream-info probe decodes the keyframe a second time;
- decoding: from the keyframe only up to the last frame wanted, slice threads;
- gray: the Y plane copied out (no colour conversion); cheaper than keeping decoded frames
  alive as views, see _luma.
"""

from __future__ import annotations

import itertools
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
from appliance.recording.index import IndexRecord, SegmentIndex, current_boot_id, read_last_record
from appliance.recording.indexcache import DEFAULT_CACHE, IndexCache
from appliance.recording.segments import SegmentFiles, camera_dir, hold, list_segments
from appliance.recording.tsdemux import AccessUnit, access_units, find_pids, packets

log = logging.getLogger("appliance.recording.reader")

TS_PACKET = 188
_OPEN_OPTIONS = {"probesize": "32768", "analyzeduration": "0"}  # for av.open (clips remux with it)
# Slice threads: a zerolatency stream has a slice per x264 thread, so one frame decodes on both
# cores with no added delay; frame threads hold frames back and, on a busy 2-core box (the
# encoders run beside the reader), measured no faster over a 3 s window.
DECODE_THREADS = "SLICE"
CHUNK_FRAMES = 8  # frames read and split at a time (a 720p frame is ~15 KB, a keyframe ~100 KB)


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


def plan_window(
    recordings_dir: str | os.PathLike[str],
    camera: str,
    t_from_ns: int,
    t_to_ns: int,
    *,
    by_wall: bool = False,
    cache: IndexCache = DEFAULT_CACHE,
) -> list[WindowPart]:
    """Which segments and records cover the window, oldest first.

    By default the window is on the sensor clock (CLOCK_MONOTONIC), which only this boot's
    segments share. With `by_wall` it is CLOCK_REALTIME (the records' wall_ns), over every boot's
    segments: how `courtside clip` reaches recordings made before a restart of the box."""
    parts = []
    boot = current_boot_id()
    key = "wall_ns" if by_wall else "t_ns"
    for seg in reversed(list_segments(camera_dir(recordings_dir, camera))):
        try:
            summary = cache.summary(seg.idx)
        except FileNotFoundError:
            continue
        except (OSError, IndexCorrupt) as exc:
            log_event(log, "segment_skipped", logging.WARNING, path=str(seg.ts), reason=str(exc))
            continue
        if summary is None or (not by_wall and summary.header.boot_id != boot):
            continue
        first, last = int(summary.first[key]), int(summary.last[key])
        if last < t_from_ns:
            if not by_wall:
                break  # one boot's sensor clock only grows with the segment number: the rest is older
            continue  # the wall clock may have been stepped between boots: look at every segment
        if first > t_to_ns:
            continue
        try:
            idx = cache.get(seg.idx)
        except (OSError, IndexCorrupt) as exc:
            log_event(log, "segment_skipped", logging.WARNING, path=str(seg.ts), reason=str(exc))
            continue
        part = _part(seg, idx, idx.records[key], t_from_ns, t_to_ns)
        if part is not None:
            parts.append(part)
    parts.reverse()
    return parts


def _part(seg: SegmentFiles, idx: SegmentIndex, t: np.ndarray, t_from_ns: int, t_to_ns: int) -> WindowPart | None:
    inside = np.flatnonzero((t >= t_from_ns) & (t <= t_to_ns))  # a mask: wall_ns may step back
    if not len(inside):
        return None
    wanted, stop = int(inside[0]), int(inside[-1]) + 1
    keys = idx.keyframes
    before = keys[keys <= wanted]
    first = int(before[-1]) if len(before) else 0
    return WindowPart(seg, idx, first, wanted, stop)


def extract(
    recordings_dir: str | os.PathLike[str], camera_name: str, t_from_ns: int, t_to_ns: int, *, by_wall: bool = False
) -> list[DecodedFrame]:
    """Decoded gray frames with sensor time in [t_from_ns, t_to_ns], oldest first (with `by_wall`
    the window is wall-clock ns, over every boot's segments; see plan_window).

    Raises NoRecording when no recorded frame falls in the window. A corrupt or truncated
    segment is skipped with a warning (its frames are missing from the result)."""
    return list(iter_extract(recordings_dir, camera_name, t_from_ns, t_to_ns, by_wall=by_wall))


def iter_extract(
    recordings_dir: str | os.PathLike[str], camera_name: str, t_from_ns: int, t_to_ns: int, *, by_wall: bool = False,
    keyframes_only: bool = False,
) -> Iterator[DecodedFrame]:
    """`extract` as a generator: each frame as soon as it is decoded, so a consumer can start on
    the first frames of a window while the rest decode. The segments stay held (the ring cannot
    delete them) until the generator is exhausted or closed. `keyframes_only`: the window's
    keyframes alone (one per `gop_s`), each decoded on its own, for a look at the scene that needs
    a few frames spread over time and not the motion between them (the line check)."""
    parts = plan_window(recordings_dir, camera_name, t_from_ns, t_to_ns, by_wall=by_wall)
    n = 0
    with ExitStack() as stack:
        held = [(p, _open_held(p.seg, stack)) for p in parts]
        for part, fd in held:
            if fd is None:
                continue
            try:
                for frame in _decode_part(part, fd, keyframes_only):
                    n += 1
                    yield frame
            except (av.error.FFmpegError, OSError, ValueError) as exc:
                log_event(log, "segment_skipped", logging.WARNING, path=str(part.seg.ts), reason=str(exc))
    if not n:
        raise NoRecording(
            f"no recorded frames of camera {camera_name} between t_ns={t_from_ns} and {t_to_ns}",
            hint="check that the camera is recording and the window is not older than the ring keeps",
        )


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


def read_span(fd: int, start: int, end: int) -> bytes:
    """The TS bytes [start, end) of a held segment (one pread; the index says where frames are)."""
    data = os.pread(fd, end - start, start)
    if len(data) != end - start:
        raise ValueError(f"segment shorter than its index ({start + len(data)} < {end} bytes)")
    return data


def _chunks(part: WindowPart, n: int = CHUNK_FRAMES, keyframes_only: bool = False) -> Iterator[tuple[int, int]]:
    """Byte ranges of runs of up to n records from the keyframe: records end where the next begins.
    `keyframes_only`: each keyframe's own record, the bytes between them unread."""
    recs = part.index.records
    if keyframes_only:
        keys = part.index.keyframes  # computed from the flags at each access
        for k in keys[(keys >= part.first) & (keys < part.stop)]:
            yield int(recs["offset"][k]), int(recs["offset"][k]) + int(recs["nbytes"][k])
        return
    for a in range(part.first, part.stop, n):
        b = min(a + n, part.stop) - 1
        yield int(recs["offset"][a]), int(recs["offset"][b]) + int(recs["nbytes"][b])


def _access_units(part: WindowPart, fd: int, keyframes_only: bool = False) -> Iterator[AccessUnit]:
    """The window's frames read and split a few at a time: the first frame is decoded before the
    rest of a long window is even read."""
    video_pid = None
    for start, end in _chunks(part, keyframes_only=keyframes_only):
        data = read_span(fd, start, end)
        if video_pid is None:  # PAT/PMT lead the keyframe the part starts at
            video_pid = find_pids(packets(data))[1]
            if video_pid is None:
                raise ValueError("no H.264 stream in the segment at its indexed keyframe")
        yield from access_units(data, video_pid)


def _decode_part(part: WindowPart, fd: int, keyframes_only: bool = False) -> Iterator[DecodedFrame]:
    clipped = clip_to_file(part, fd)
    if clipped is None:
        return
    part = clipped
    recs = part.index.records
    by_pts = {int(p): i for i, p in enumerate(recs["pts"][part.first : part.stop], start=part.first)}
    ctx = av.CodecContext.create("h264", "r")
    ctx.thread_type = DECODE_THREADS
    # keyframes_only: a keyframe (IDR, its headers repeated) decodes without the frames between
    for unit in itertools.chain(_access_units(part, fd, keyframes_only), [None]):  # None flushes what threads hold
        if unit is None:
            packet = None
        else:
            packet = av.Packet(unit.data)
            packet.pts = unit.pts
        for frame in ctx.decode(packet):
            i = by_pts.get(frame.pts)
            if i is None or i < part.wanted:
                continue
            yield DecodedFrame(luma(frame), part.index.record(i))
            if i >= part.stop - 1:
                return


def luma(frame: av.VideoFrame) -> np.ndarray:
    """The Y plane copied into a (h, w) C-contiguous uint8 array.

    A copy, not a view: a view keeps the whole decoded frame (chroma and padding) alive, so the
    decoder allocates fresh buffers for every frame; measured over a 3 s window that cost more
    CPU (page faults) than copying the luma out of the decoder's reused, warm buffers."""
    plane = frame.planes[0]
    h, w = frame.height, frame.width
    return np.frombuffer(plane, np.uint8).reshape(h, plane.line_size)[:, :w].copy()


def latest_record(
    recordings_dir: str | os.PathLike[str], camera: str, *, any_boot: bool = False
) -> IndexRecord | None:
    """The newest indexed frame of a camera (this boot's unless `any_boot`), or None."""
    boot = current_boot_id()
    for seg in reversed(list_segments(camera_dir(recordings_dir, camera))):
        try:
            summary = DEFAULT_CACHE.summary(seg.idx)
        except (OSError, IndexCorrupt):
            continue
        if summary is not None and (any_boot or summary.header.boot_id == boot):
            return IndexRecord.from_row(summary.last)
    return None


@dataclass
class FollowState:
    """What follow_extract found, for the caller once it is done."""

    complete: bool = False  # a frame at or past the window's end was recorded in time
    waited_ms: float = 0.0  # spent waiting for the recording to reach the window's end


def follow_extract(
    recordings_dir: str | os.PathLike[str], camera_name: str, t_from_ns: int, t_to_ns: int, timeout_s: float,
    state: FollowState | None = None,
) -> Iterator[DecodedFrame]:
    """`iter_extract` of a window whose end may not be recorded yet (a trigger's "after" part): the
    frames recorded so far come at once, so their decoding (and what consumes them) runs while the
    rest is recorded; then, once a frame at t_to_ns is indexed (or timeout_s has passed), the rest
    of the window. The second pass decodes from the keyframe before its first new frame, so up to
    one GOP is decoded twice and not yielded again: each frame comes once, in order. `state` says
    whether the window was recorded to its end and how long the wait took."""
    state = state if state is not None else FollowState()
    deadline = time.monotonic() + timeout_s
    cam = camera_dir(recordings_dir, camera_name)
    last: int | None = None
    missing: NoRecording | None = None
    for second in (False, True):
        if not second:
            state.complete = _recorded_to(cam, t_to_ns)
        elif not state.complete:
            t0 = time.perf_counter()
            left_s = max(0.0, deadline - time.monotonic())
            state.complete = wait_until_recorded(recordings_dir, camera_name, t_to_ns, left_s)
            state.waited_ms = (time.perf_counter() - t0) * 1e3
        start = t_from_ns if last is None else last + 1
        if start > t_to_ns:
            break
        try:
            for frame in iter_extract(recordings_dir, camera_name, start, t_to_ns):
                last = int(frame.record.t_ns)
                yield frame
        except NoRecording as exc:  # nothing (new) recorded in the window: the camera may be down
            missing = exc
        if second or state.complete:
            break
    if last is None and missing is not None:
        raise missing


def _recorded_to(cam: Path, t_ns: int) -> bool:
    """Whether a frame with sensor time ≥ t_ns is indexed now."""
    segs = list_segments(cam)
    if not segs:
        return False
    try:
        rec = read_last_record(segs[-1].idx)
    except OSError:
        return False
    return rec is not None and rec.t_ns >= t_ns


def wait_until_recorded(recordings_dir: str | os.PathLike[str], camera: str, t_ns: int, timeout_s: float) -> bool:
    """Block until a frame with sensor time ≥ t_ns is indexed (True), or the timeout passes (False)."""
    deadline = time.monotonic() + timeout_s
    cam = camera_dir(recordings_dir, camera)
    while True:
        if _recorded_to(cam, t_ns):
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.005)


def wall_to_t_ns(record: IndexRecord, wall_ns: int) -> int:
    """Map a wall-clock time onto the sensor clock using a record's pair of times."""
    return wall_ns - (record.wall_ns - record.t_ns)
