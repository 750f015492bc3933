"""The append-only frame index beside each TS segment: one fixed-size record per frame.

File layout (little-endian):
  header, 64 bytes: magic b"CSIDX01\\n", version u16, record_size u16, width u32, height u32,
      fps f64, boot_id 16 bytes (kernel boot id: t_ns is CLOCK_MONOTONIC, only comparable within
      one boot), base_t_ns i64 (the sensor time of PTS 0), 12 bytes reserved.
  records, 64 bytes each: seq i64, pts i64 (90 kHz, as muxed), t_ns i64 (sensor, mid-exposure,
      CLOCK_MONOTONIC), wall_ns i64 (CLOCK_REALTIME at the same instant), offset i64 (byte offset of
      the frame's first TS packet, PAT/PMT included), nbytes u32 (bytes of TS the frame took),
      flags u32 (bit 0 keyframe, bit 1 rebuilt by repair), exposure_us f64, gain_db f32,
      crc32 u32 of the 60 bytes before it.
Records are written with one write(2) each, after the frame's TS bytes, so a record never points
past data in the file. A torn last record (short or failing its CRC) is ignored, never fatal.
"""

from __future__ import annotations

import os
import struct
import uuid
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from appliance.recording.errors import IndexCorrupt

MAGIC = b"CSIDX01\n"
VERSION = 1
HEADER = struct.Struct("<8sHHIId16sq12x")
RECORD = struct.Struct("<qqqqqIIdfI")
HEADER_SIZE = HEADER.size  # 64
RECORD_SIZE = RECORD.size  # 64
FLAG_KEY = 1
FLAG_REPAIRED = 2
PTS_HZ = 90_000

RECORD_DTYPE = np.dtype(
    [
        ("seq", "<i8"),
        ("pts", "<i8"),
        ("t_ns", "<i8"),
        ("wall_ns", "<i8"),
        ("offset", "<i8"),
        ("nbytes", "<u4"),
        ("flags", "<u4"),
        ("exposure_us", "<f8"),
        ("gain_db", "<f4"),
        ("crc", "<u4"),
    ]
)
assert RECORD_DTYPE.itemsize == RECORD_SIZE == HEADER_SIZE == 64


def current_boot_id() -> bytes:
    try:
        return uuid.UUID(Path("/proc/sys/kernel/random/boot_id").read_text().strip()).bytes
    except (OSError, ValueError):
        return bytes(16)


def pts_from_t_ns(t_ns: int, base_t_ns: int) -> int:
    """Sensor time → 90 kHz PTS relative to the segment's base (rounded, so gaps stay gaps)."""
    return ((t_ns - base_t_ns) * 9 + 50_000) // 100_000


@dataclass(frozen=True, slots=True)
class IndexHeader:
    width: int
    height: int
    fps: float
    boot_id: bytes
    base_t_ns: int

    def pack(self) -> bytes:
        return HEADER.pack(MAGIC, VERSION, RECORD_SIZE, self.width, self.height, self.fps, self.boot_id, self.base_t_ns)

    @classmethod
    def unpack(cls, raw: bytes) -> "IndexHeader":
        if len(raw) < HEADER_SIZE:
            raise IndexCorrupt("index header is truncated", hint="the segment was cut before its first frame")
        magic, version, rsize, w, h, fps, boot, base = HEADER.unpack(raw[:HEADER_SIZE])
        if magic != MAGIC or version != VERSION or rsize != RECORD_SIZE:
            raise IndexCorrupt("not a courtside index (bad magic or version)", hint="remove the stray file")
        return cls(w, h, fps, boot, base)


@dataclass(frozen=True, slots=True)
class IndexRecord:
    seq: int
    pts: int
    t_ns: int
    wall_ns: int
    offset: int
    nbytes: int
    keyframe: bool
    exposure_us: float
    gain_db: float
    repaired: bool = False

    def pack(self) -> bytes:
        flags = (FLAG_KEY if self.keyframe else 0) | (FLAG_REPAIRED if self.repaired else 0)
        body = RECORD.pack(
            self.seq, self.pts, self.t_ns, self.wall_ns, self.offset, self.nbytes, flags,
            self.exposure_us, self.gain_db, 0,
        )[:-4]
        return body + struct.pack("<I", zlib.crc32(body))

    @classmethod
    def from_row(cls, row: np.void) -> "IndexRecord":
        flags = int(row["flags"])
        return cls(
            int(row["seq"]), int(row["pts"]), int(row["t_ns"]), int(row["wall_ns"]), int(row["offset"]),
            int(row["nbytes"]), bool(flags & FLAG_KEY), float(row["exposure_us"]), float(row["gain_db"]),
            bool(flags & FLAG_REPAIRED),
        )


@dataclass
class SegmentIndex:
    """A parsed index: header plus the valid records as a numpy structured array."""

    header: IndexHeader
    records: np.ndarray  # RECORD_DTYPE
    torn_bytes: int = 0  # bytes after the last valid record (ignored)

    def __len__(self) -> int:
        return len(self.records)

    def record(self, i: int) -> IndexRecord:
        return IndexRecord.from_row(self.records[i])

    @property
    def keyframes(self) -> np.ndarray:
        return np.flatnonzero(self.records["flags"] & FLAG_KEY)

    def end_offset(self) -> int:
        """Byte offset just after the last indexed frame (0 when empty)."""
        if not len(self.records):
            return 0
        last = self.records[-1]
        return int(last["offset"]) + int(last["nbytes"])


def _crc_ok(raw: bytes) -> bool:
    return zlib.crc32(raw[:-4]) == struct.unpack_from("<I", raw, RECORD_SIZE - 4)[0]


def parse_index(raw: bytes, verify_all: bool = False) -> SegmentIndex:
    """Parse index bytes. Whole records only; the last one (or every one with `verify_all`) must
    pass its CRC, and the first failing record ends the valid part."""
    header = IndexHeader.unpack(raw)
    body = raw[HEADER_SIZE:]
    n = len(body) // RECORD_SIZE
    if verify_all:
        check = range(n)
    else:
        check = range(max(0, n - 2), n)  # a torn write can only hit the tail
    for i in check:
        if not _crc_ok(body[i * RECORD_SIZE : (i + 1) * RECORD_SIZE]):
            n = i
            break
    records = np.frombuffer(body, dtype=RECORD_DTYPE, count=n).copy()
    return SegmentIndex(header, records, torn_bytes=len(body) - n * RECORD_SIZE)


def read_index(path: str | os.PathLike[str], verify_all: bool = False) -> SegmentIndex:
    with open(path, "rb") as f:
        return parse_index(f.read(), verify_all)


def read_last_record(path: str | os.PathLike[str]) -> IndexRecord | None:
    """The newest valid record, reading only the tail (for polling a live index)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        size = os.fstat(fd).st_size
        n = (size - HEADER_SIZE) // RECORD_SIZE
        for i in range(n - 1, max(-1, n - 3), -1):
            raw = os.pread(fd, RECORD_SIZE, HEADER_SIZE + i * RECORD_SIZE)
            if len(raw) == RECORD_SIZE and _crc_ok(raw):
                row = np.frombuffer(raw, dtype=RECORD_DTYPE)[0]
                return IndexRecord.from_row(row)
        return None
    finally:
        os.close(fd)


class IndexWriter:
    """Appends records with one write(2) each; never rewrites (repair writes a new file)."""

    def __init__(self, path: str | os.PathLike[str], header: IndexHeader) -> None:
        self.path = Path(path)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o644)
        self.count = 0
        _write_all(self._fd, header.pack())

    def append(self, record: IndexRecord) -> None:
        _write_all(self._fd, record.pack())
        self.count += 1

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


def write_index_file(path: str | os.PathLike[str], header: IndexHeader, records: list[IndexRecord]) -> None:
    """Write a whole index atomically (temp file + fsync + rename); used by repair and clips."""
    tmp = Path(str(path) + ".tmp")
    with open(tmp, "wb") as f:
        f.write(header.pack())
        f.write(b"".join(r.pack() for r in records))
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]
