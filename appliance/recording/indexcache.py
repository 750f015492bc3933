"""Index files read once and then only where they grew, for a reader that is asked again and again.

A segment's index is append-only while the segment is written and never changes after (repair
writes a new file, so a new inode). So a parsed index stays valid as long as its inode is the
same and the file is not shorter; when it grew, only the new whole records are read and checked.
A segment's summary (header, first and last record) needs three small reads, so planning a window
over a ring of thousands of segments reads whole indexes only of the segments the window touches.
"""

from __future__ import annotations

import os
import struct
import threading
import zlib
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from appliance.recording.errors import IndexCorrupt
from appliance.recording.index import HEADER_SIZE, RECORD_DTYPE, RECORD_SIZE, IndexHeader, SegmentIndex

MAX_ENTRIES = 256  # whole indexes kept (a 60 s 50 fps segment's is 192 KB)
MAX_SUMMARIES = 20_000  # more than a 72 h ring of 60 s segments; a few hundred bytes each


@dataclass(frozen=True, slots=True)
class SegmentSummary:
    header: IndexHeader
    count: int
    first: np.void  # RECORD_DTYPE rows
    last: np.void


@dataclass
class _Entry:
    ino: int
    size: int  # bytes parsed (header + whole valid records)
    index: SegmentIndex


def _valid_records(raw: bytes) -> np.ndarray:
    """Whole records up to the first that fails its CRC (a torn write can only be the last)."""
    n = len(raw) // RECORD_SIZE
    for i in range(n):
        rec = raw[i * RECORD_SIZE : (i + 1) * RECORD_SIZE]
        if zlib.crc32(rec[:-4]) != struct.unpack_from("<I", rec, RECORD_SIZE - 4)[0]:
            n = i
            break
    return np.frombuffer(raw, dtype=RECORD_DTYPE, count=n)


class IndexCache:
    """Thread-safe cache of parsed indexes keyed by path (inode and size checked on every use)."""

    def __init__(self, max_entries: int = MAX_ENTRIES) -> None:
        self._entries: dict[Path, _Entry] = {}
        self._summaries: dict[Path, tuple[int, int, SegmentSummary]] = {}
        self._lock = threading.Lock()
        self._max = max_entries

    def get(self, path: str | os.PathLike[str]) -> SegmentIndex:
        """The index as it is on disk now; raises OSError, IndexCorrupt."""
        path = Path(path)
        with self._opened(path, self._entries) as (fd, st, e):
            if e is None or e.ino != st.st_ino or st.st_size < e.size:
                e = self._load(fd, st.st_ino, st.st_size)
            elif st.st_size >= e.size + RECORD_SIZE:
                e = self._extend(fd, e, st.st_size)
            with self._lock:
                self._entries.pop(path, None)
                self._entries[path] = e  # newest last: evict from the front
                while len(self._entries) > self._max:
                    self._entries.pop(next(iter(self._entries)))
            return e.index

    def summary(self, path: str | os.PathLike[str]) -> SegmentSummary | None:
        """Header, count, first and last valid record; None for an index without records."""
        path = Path(path)
        with self._opened(path, self._summaries) as (fd, st, hit):
            if hit is not None and hit[0] == st.st_ino and hit[1] == st.st_size:
                return hit[2]
            header = IndexHeader.unpack(os.pread(fd, HEADER_SIZE, 0))
            n = (st.st_size - HEADER_SIZE) // RECORD_SIZE
            last = None
            for i in range(n - 1, max(-1, n - 3), -1):  # a torn write can only hit the tail
                rows = _valid_records(os.pread(fd, RECORD_SIZE, HEADER_SIZE + i * RECORD_SIZE))
                if len(rows):
                    last, n = rows[0].copy(), i + 1
                    break
            if last is None:
                return None
            first = _valid_records(os.pread(fd, RECORD_SIZE, HEADER_SIZE))
            if not len(first):
                raise IndexCorrupt(f"index {path}: first record fails its CRC", hint="the segment is skipped")
            summary = SegmentSummary(header, n, first[0].copy(), last)
            with self._lock:
                self._summaries[path] = (st.st_ino, st.st_size, summary)
                if len(self._summaries) > MAX_SUMMARIES:
                    self._summaries.clear()  # simple bound; rebuilding costs three reads a segment
            return summary

    @contextmanager
    def _opened(self, path: Path, cache: dict[Path, Any]) -> Iterator[tuple[int, os.stat_result, Any]]:
        """The index file open for reading, its stat, and what `cache` holds for it (or None);
        the file is checked against the cached entry by the caller (inode and size)."""
        fd = os.open(path, os.O_RDONLY)
        try:
            st = os.fstat(fd)
            with self._lock:
                cached = cache.get(path)
            yield fd, st, cached
        finally:
            os.close(fd)

    def forget(self, path: str | os.PathLike[str]) -> None:
        with self._lock:
            self._entries.pop(Path(path), None)
            self._summaries.pop(Path(path), None)

    @staticmethod
    def _load(fd: int, ino: int, size: int) -> _Entry:
        raw = os.pread(fd, size, 0)
        header = IndexHeader.unpack(raw)
        body = raw[HEADER_SIZE:]
        records = _valid_records(body).copy()
        index = SegmentIndex(header, records, torn_bytes=len(body) - len(records) * RECORD_SIZE)
        return _Entry(ino, HEADER_SIZE + len(records) * RECORD_SIZE, index)

    @staticmethod
    def _extend(fd: int, e: _Entry, size: int) -> _Entry:
        raw = os.pread(fd, size - e.size, e.size)
        new = _valid_records(raw)
        if not len(new):
            return e
        records = np.concatenate([e.index.records, new])
        torn = len(raw) - len(new) * RECORD_SIZE
        return _Entry(e.ino, e.size + len(new) * RECORD_SIZE, SegmentIndex(e.index.header, records, torn))


DEFAULT_CACHE = IndexCache()
