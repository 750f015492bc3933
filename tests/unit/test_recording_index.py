"""Index file: round trip, torn and corrupt tails, bad files."""

from __future__ import annotations

import os

import numpy as np
import pytest

from appliance.recording.errors import IndexCorrupt
from appliance.recording.index import (
    HEADER_SIZE, RECORD_SIZE, IndexHeader, IndexRecord, IndexWriter, pts_from_t_ns, read_index, read_last_record,
)

HDR = IndexHeader(320, 180, 50.0, b"\x01" * 16, 1_000_000)


def _rec(i: int) -> IndexRecord:
    return IndexRecord(seq=i, pts=i * 1800, t_ns=1_000_000 + i * 20_000_000, wall_ns=10**18 + i, offset=i * 1880,
                       nbytes=1880, keyframe=i % 25 == 0, exposure_us=1000.5 + i, gain_db=0.25 * i)


def _write(path, n: int) -> None:
    w = IndexWriter(path, HDR)
    for i in range(n):
        w.append(_rec(i))
    w.close()


def test_round_trip(tmp_path):
    p = tmp_path / "a.idx"
    _write(p, 60)
    assert p.stat().st_size == HEADER_SIZE + 60 * RECORD_SIZE
    idx = read_index(p, verify_all=True)
    assert idx.header == HDR
    assert len(idx) == 60 and idx.torn_bytes == 0
    assert [idx.record(i) for i in range(60)] == [_rec(i) for i in range(60)]
    assert list(idx.keyframes) == [0, 25, 50]
    assert idx.end_offset() == 59 * 1880 + 1880
    assert read_last_record(p) == _rec(59)


def test_torn_last_record_is_ignored(tmp_path):
    p = tmp_path / "a.idx"
    _write(p, 10)
    with open(p, "ab") as f:
        f.write(_rec(10).pack()[:37])  # a write cut short
    idx = read_index(p)
    assert len(idx) == 10 and idx.torn_bytes == 37
    assert read_last_record(p) == _rec(9)


def test_corrupt_last_record_fails_crc_and_is_ignored(tmp_path):
    p = tmp_path / "a.idx"
    _write(p, 10)
    size = p.stat().st_size
    with open(p, "r+b") as f:  # a zero-filled block after power loss
        f.seek(size - RECORD_SIZE)
        f.write(bytes(RECORD_SIZE))
    idx = read_index(p)
    assert len(idx) == 9 and idx.torn_bytes == RECORD_SIZE
    assert read_last_record(p) == _rec(8)


def test_verify_all_stops_at_first_bad_record(tmp_path):
    p = tmp_path / "a.idx"
    _write(p, 10)
    with open(p, "r+b") as f:
        f.seek(HEADER_SIZE + 4 * RECORD_SIZE + 3)
        f.write(b"\xff")
    assert len(read_index(p)) == 10  # the quick read only checks the tail
    assert len(read_index(p, verify_all=True)) == 4


@pytest.mark.parametrize("content", [b"", b"CSIDX01\n", b"not an index at all" * 10])
def test_bad_header_raises_typed_error(tmp_path, content):
    p = tmp_path / "a.idx"
    p.write_bytes(content)
    with pytest.raises(IndexCorrupt) as exc:
        read_index(p)
    assert exc.value.hint


def test_pts_follows_sensor_time_and_keeps_gaps():
    base = 5_000_000_000
    t = [base + i * 20_000_000 for i in (0, 1, 2, 4, 5)]  # frame 3 dropped
    pts = [pts_from_t_ns(x, base) for x in t]
    assert pts == [0, 1800, 3600, 7200, 9000]
    assert pts_from_t_ns(base + 11_112, base) == 1  # rounds to the nearest 90 kHz tick


def test_writer_refuses_to_overwrite(tmp_path):
    p = tmp_path / "a.idx"
    _write(p, 1)
    with pytest.raises(FileExistsError):
        IndexWriter(p, HDR)
    assert os.path.getsize(p) == HEADER_SIZE + RECORD_SIZE
    assert np.all(read_index(p).records["seq"] == [0])
