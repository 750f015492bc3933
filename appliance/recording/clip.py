"""`write_clip`: a standalone, playable TS of a time window, remuxed (no re-encode).

The clip starts at the keyframe at or before the window (so it decodes from its first packet)
and may join several segments; PTS are rewritten onto one timeline from the sensor times, and a
clip index (same format as a segment's) is written beside it. With `by_wall` the window is
wall-clock time and may lie in an earlier boot's recording; its sensor times are only
comparable within one boot, so a clip keeps the segments of one boot (the newest in the window).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import av

from appliance.log import log_event
from appliance.recording.errors import NoRecording, RecordingError
from appliance.recording.index import IndexHeader, IndexRecord, pts_from_t_ns, write_index_file
from appliance.recording.reader import _OPEN_OPTIONS, BoundedReader, clip_to_file, plan_window
from appliance.recording.segments import hold
from appliance.recording.writer import TIME_BASE, _CountingFile

log = logging.getLogger("appliance.recording.clip")


@dataclass
class ClipInfo:
    path: Path
    index_path: Path
    frames: int
    first: IndexRecord  # the keyframe the clip starts at (may be before t_from)
    last: IndexRecord
    bytes: int


def write_clip(
    recordings_dir: str | os.PathLike[str],
    camera: str,
    t_from_ns: int,
    t_to_ns: int,
    out_path: str | os.PathLike[str],
    *,
    by_wall: bool = False,
) -> ClipInfo:
    out_path = Path(out_path)
    parts = plan_window(recordings_dir, camera, t_from_ns, t_to_ns, by_wall=by_wall)
    if parts:
        boot = parts[-1].index.header.boot_id
        parts = [p for p in parts if p.index.header.boot_id == boot]
    if not parts:
        raise NoRecording(
            f"no recorded frames of camera {camera} in the asked window",
            hint="check the camera name, that it is recording, and --last/--until",
        )
    size = (parts[0].index.header.width, parts[0].index.header.height)
    parts = [p for p in parts if (p.index.header.width, p.index.header.height) == size]
    tmp = out_path.with_name(out_path.name + ".part")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    except OSError as exc:
        raise RecordingError(f"cannot write clip {out_path}: {exc.strerror}", hint="choose a writable --out") from exc
    records: list[IndexRecord] = []
    sink = _CountingFile(fd)
    try:
        out = av.open(sink, mode="w", format="mpegts", options={"flush_packets": "1"})
        out_stream = None
        base_t_ns = int(parts[0].index.records["t_ns"][parts[0].first])
        for part in parts:
            src_fd = os.open(part.seg.ts, os.O_RDONLY)
            try:
                hold(src_fd)
                clipped = clip_to_file(part, src_fd)
                if clipped is None:
                    continue
                part = clipped
                end = part.end_offset
                recs = part.index.records
                # Whole GOPs from the keyframe: frames before `wanted` are needed to decode.
                by_pts = {int(p): i for i, p in enumerate(recs["pts"][part.first : part.stop], start=part.first)}
                with av.open(BoundedReader(src_fd, part.start_offset, end), format="mpegts", options=_OPEN_OPTIONS) as src:
                    in_stream = src.streams.video[0]
                    if out_stream is None:
                        out_stream = out.add_stream_from_template(in_stream)
                        out_stream.time_base = TIME_BASE
                    for packet in src.demux(in_stream):
                        i = by_pts.get(packet.pts) if packet.pts is not None else None
                        if i is None:
                            continue
                        rec = part.index.record(i)
                        pts = pts_from_t_ns(rec.t_ns, base_t_ns)
                        packet.stream = out_stream
                        packet.time_base = TIME_BASE
                        packet.pts = packet.dts = pts
                        offset = sink.bytes_written
                        out.mux(packet)
                        records.append(IndexRecord(
                            rec.seq, pts, rec.t_ns, rec.wall_ns, offset, sink.bytes_written - offset, rec.keyframe,
                            rec.exposure_us, rec.gain_db, rec.repaired,
                        ))
                        if i >= part.stop - 1:
                            break
            finally:
                os.close(src_fd)
        out.close()
    except BaseException:
        os.close(fd)
        tmp.unlink(missing_ok=True)
        raise
    os.close(fd)
    if not records:
        tmp.unlink(missing_ok=True)
        raise NoRecording(f"the recording of camera {camera} could not be read for this window",
                          hint="the segments may be corrupt: see the warnings in the log")
    os.replace(tmp, out_path)
    idx_path = out_path.with_suffix(".idx")
    h = parts[0].index.header
    write_index_file(idx_path, IndexHeader(h.width, h.height, h.fps, h.boot_id, base_t_ns), records)
    log_event(log, "clip_written", camera=camera, path=str(out_path), frames=len(records), bytes=sink.bytes_written)
    return ClipInfo(out_path, idx_path, len(records), records[0], records[-1], sink.bytes_written)
