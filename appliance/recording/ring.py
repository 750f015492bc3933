"""The disk ring: retention by total bytes, by age and by a free-space floor.

Oldest closed segments go first, across every camera under the recordings directory. A segment
is deleted only while we hold an exclusive flock on it, so one that a writer is appending to or a
reader is extracting from (both hold a shared lock, possibly in another process) is skipped.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from appliance.log import log_event
from appliance.recording.segments import SegmentFiles, list_segments, try_exclusive

log = logging.getLogger("appliance.recording.ring")


@dataclass(frozen=True)
class RingPolicy:
    max_bytes: int = 200 * 1024**3
    max_age_h: float = 72.0
    min_free_mb: int = 1024

    @classmethod
    def from_config(cls, rec_cfg: object) -> "RingPolicy":
        return cls(
            max_bytes=int(getattr(rec_cfg, "max_bytes", cls.max_bytes)),
            max_age_h=float(getattr(rec_cfg, "max_age_h", cls.max_age_h)),
            min_free_mb=int(getattr(rec_cfg, "min_free_mb", cls.min_free_mb)),
        )


@dataclass
class PruneResult:
    removed: list[Path] = field(default_factory=list)
    freed_bytes: int = 0
    skipped_held: int = 0  # candidates a reader or writer held open
    free_bytes: int = 0  # after pruning
    total_bytes: int = 0  # of all segments, after pruning


def free_bytes(path: str | os.PathLike[str]) -> int:
    st = os.statvfs(path)
    return st.f_bavail * st.f_frsize


@dataclass(order=True)
class _Entry:
    mtime: float
    size: int
    seg: SegmentFiles = field(compare=False)


def _scan(recordings_dir: Path) -> list[_Entry]:
    entries = []
    try:
        cams = [d for d in recordings_dir.iterdir() if d.is_dir()]
    except FileNotFoundError:
        return []
    for cam in cams:
        for seg in list_segments(cam):
            try:
                st = seg.ts.stat()
            except FileNotFoundError:
                continue
            size = st.st_size
            try:
                size += seg.idx.stat().st_size
            except FileNotFoundError:
                pass
            entries.append(_Entry(st.st_mtime, size, seg))
    entries.sort()
    return entries


def _delete(seg: SegmentFiles) -> bool:
    """Delete a segment if nobody holds it. True when it is gone."""
    try:
        fd = os.open(seg.ts, os.O_RDONLY)
    except FileNotFoundError:
        return True
    try:
        if not try_exclusive(fd):
            return False
        for p in (seg.idx, seg.ts):  # index first: a reader lists segments by their .ts
            try:
                p.unlink()
            except FileNotFoundError:
                pass
        return True
    finally:
        os.close(fd)


def prune(
    recordings_dir: str | os.PathLike[str], policy: RingPolicy, need_free_bytes: int = 0, now: float | None = None
) -> PruneResult:
    """Delete oldest closed segments until every limit holds (or nothing deletable is left).

    `need_free_bytes` raises the free-space floor for this call (the recorder asks for room
    after ENOSPC)."""
    root = Path(recordings_dir)
    now = time.time() if now is None else now
    entries = _scan(root)
    result = PruneResult(total_bytes=sum(e.size for e in entries))
    floor = max(policy.min_free_mb * 1024 * 1024, need_free_bytes)
    free = free_bytes(root) if root.exists() else 0
    max_age_s = policy.max_age_h * 3600.0
    for e in entries:
        too_old = now - e.mtime > max_age_s
        too_big = result.total_bytes > policy.max_bytes
        too_full = free < floor
        if not (too_old or too_big or too_full):
            break  # entries are oldest first: the rest are newer and within the limits
        if not _delete(e.seg):
            result.skipped_held += 1
            continue
        result.removed.append(e.seg.ts)
        result.freed_bytes += e.size
        result.total_bytes -= e.size
        free = free_bytes(root)
        reason = "age" if too_old else "bytes" if too_big else "free_space"
        log_event(log, "segment_pruned", path=str(e.seg.ts), bytes=e.size, reason=reason)
    result.free_bytes = free
    return result
