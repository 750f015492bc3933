"""Check a segment's index against its TS after a crash, and rebuild it from the TS if they disagree.

The TS is scanned directly (188-byte packets, numpy): a frame starts at a payload-unit-start
packet on the video PID; its first TS packet is the run of PAT/PMT/SDT packets just before it;
the keyframe flag is the adaptation field's random-access indicator; the PTS is in the PES
header. The last frame in the file is trusted if the old index has it (its bytes are then known
to be complete) or if its last TS packet ends its PES (the muxer pads only a PES's last packet,
see tsdemux.ends_pes), so a frame whose index record the crash cut off is kept when it is whole;
anything after the last trusted frame is cut off.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from appliance.log import log_event
from appliance.recording.errors import IndexCorrupt
from appliance.recording.index import (
    FLAG_KEY, PTS_HZ, IndexRecord, SegmentIndex, parse_index, write_index_file,
)
from appliance.recording.segments import SegmentFiles, try_exclusive
from appliance.recording.tsdemux import ends_pes, find_pids, pes_pts

log = logging.getLogger("appliance.recording.repair")

TS_PACKET = 188
_SI_PIDS = (0x0000, 0x0011)  # PAT, SDT (the PMT PID is read from the PAT)


@dataclass
class ScannedFrame:
    offset: int
    pts: int
    keyframe: bool
    end: int = 0  # byte after its last video packet
    whole: bool = False  # that packet ends the PES (the frame's bytes are all there)


@dataclass
class RepairReport:
    path: Path
    ok_before: bool
    records_before: int = 0
    records_after: int = 0
    rebuilt: int = 0  # records made from the TS (no metadata in the old index)
    dropped: int = 0  # old records pointing past the TS data
    ts_bytes_cut: int = 0
    problems: list[str] = field(default_factory=list)


def scan_ts(data: bytes) -> tuple[list[ScannedFrame], int]:
    """Frames in a TS byte string, and the length of its leading run of well-formed packets."""
    n = len(data) // TS_PACKET
    pk = np.frombuffer(data, np.uint8, count=n * TS_PACKET).reshape(n, TS_PACKET)
    bad = np.flatnonzero(pk[:, 0] != 0x47)
    if len(bad):
        n = int(bad[0])
        pk = pk[:n]
    pid = ((pk[:, 1].astype(np.int32) & 0x1F) << 8) | pk[:, 2]
    pusi = (pk[:, 1] & 0x40) != 0
    pmt_pid, video_pid = find_pids(pk, pid)
    if video_pid is None:
        return [], n * TS_PACKET
    si = np.isin(pid, (*_SI_PIDS, pmt_pid))
    starts = np.flatnonzero((pid == video_pid) & pusi)
    frames = []
    prev_end = 0
    for i in starts:
        j = int(i)
        while j > prev_end and si[j - 1]:
            j -= 1
        prev_end = int(i) + 1
        p = pk[i]
        afc = (p[3] >> 4) & 3
        pos = 4
        key = False
        if afc & 2:
            af_len = int(p[4])
            key = af_len > 0 and bool(p[5] & 0x40)
            pos = 5 + af_len
        pts = pes_pts(p[pos:])
        if pts is None:
            continue
        frames.append(ScannedFrame(j * TS_PACKET, pts, key))
    video = np.flatnonzero(pid == video_pid)
    for k, f in enumerate(frames):
        limit = frames[k + 1].offset // TS_PACKET if k + 1 < len(frames) else n
        last = int(video[np.searchsorted(video, limit) - 1])
        f.end, f.whole = (last + 1) * TS_PACKET, ends_pes(pk[last])
    return frames, n * TS_PACKET


def index_consistent(idx: SegmentIndex, ts_size: int) -> bool:
    """The cheap check: whole packets, and the index ends exactly where the TS ends."""
    return idx.torn_bytes == 0 and ts_size % TS_PACKET == 0 and idx.end_offset() == ts_size


def check_and_repair(seg: SegmentFiles) -> RepairReport:
    """Verify one closed segment (nobody may be writing it) and repair it if needed."""
    raw_idx = seg.idx.read_bytes() if seg.idx.exists() else b""
    try:
        old = parse_index(raw_idx, verify_all=True)
    except IndexCorrupt as exc:
        # Without a header the frames cannot be placed in time: leave the TS, the reader skips it.
        log_event(log, "segment_unindexed", logging.WARNING, path=str(seg.ts), reason=exc.message)
        return RepairReport(seg.ts, ok_before=False, problems=[exc.message])
    ts_size = seg.ts.stat().st_size
    report = RepairReport(seg.ts, ok_before=index_consistent(old, ts_size), records_before=len(old))
    if report.ok_before:
        report.records_after = len(old)
        return report
    fd = os.open(seg.ts, os.O_RDWR)
    try:
        if not try_exclusive(fd):
            report.problems.append("held by another process; not repaired")
            return report
        data = os.pread(fd, ts_size, 0)
        frames, good_bytes = scan_ts(data)
        records, cut_at = _merge(old, frames, good_bytes, report)
        if cut_at < ts_size:
            os.ftruncate(fd, cut_at)
            report.ts_bytes_cut = ts_size - cut_at
        write_index_file(seg.idx, old.header, records)
        report.records_after = len(records)
    finally:
        os.close(fd)
    log_event(
        log, "segment_repaired", logging.WARNING, path=str(seg.ts), records_before=report.records_before,
        records_after=report.records_after, rebuilt=report.rebuilt, dropped=report.dropped,
        ts_bytes_cut=report.ts_bytes_cut,
    )
    return report


def _merge(
    old: SegmentIndex, frames: list[ScannedFrame], good_bytes: int, report: RepairReport
) -> tuple[list[IndexRecord], int]:
    by_pts = {int(r["pts"]): r for r in old.records}
    # The last scanned frame has no next frame after it: trust it if the old index vouches for it
    # or if its last packet ends its PES.
    complete = frames[:-1]
    if frames:
        last = frames[-1]
        r = by_pts.get(last.pts)
        if r is not None and int(r["offset"]) == last.offset and last.offset + int(r["nbytes"]) <= good_bytes:
            complete = frames
        elif last.whole:
            complete = frames
    records: list[IndexRecord] = []
    hdr = old.header
    prev: IndexRecord | None = None
    for k, f in enumerate(complete):
        end = frames[k + 1].offset if k + 1 < len(frames) else None
        r = by_pts.get(f.pts)
        if r is not None and int(r["offset"]) == f.offset:
            rec = IndexRecord.from_row(r)
            if end is None:
                end = rec.offset + rec.nbytes
        else:
            t_ns = hdr.base_t_ns + f.pts * 1_000_000_000 // PTS_HZ
            rec = IndexRecord(
                seq=(prev.seq + 1) if prev else 0, pts=f.pts, t_ns=t_ns,
                wall_ns=(prev.wall_ns + t_ns - prev.t_ns) if prev else 0, offset=f.offset,
                nbytes=0, keyframe=f.keyframe, exposure_us=prev.exposure_us if prev else 0.0,
                gain_db=prev.gain_db if prev else 0.0, repaired=True,
            )
            report.rebuilt += 1
            if end is None:
                end = f.end  # SI packets after it belong to a next frame that never came
        rec = IndexRecord(**{**_asdict(rec), "nbytes": end - rec.offset, "keyframe": f.keyframe})
        records.append(rec)
        prev = rec
    kept = {r.pts for r in records}
    report.dropped = sum(1 for p in by_pts if p not in kept)
    cut_at = records[-1].offset + records[-1].nbytes if records else 0
    return records, cut_at


def _asdict(rec: IndexRecord) -> dict:
    return {name: getattr(rec, name) for name in IndexRecord.__slots__}


def repair_camera_dir(segments: list[SegmentFiles]) -> list[RepairReport]:
    """Check every segment of a camera at recorder start (cheap unless one disagrees)."""
    return [check_and_repair(s) for s in segments if s.ts.exists()]
