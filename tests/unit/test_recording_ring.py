"""Disk ring: by bytes, by age, by free space; oldest first; never a segment someone holds."""

from __future__ import annotations

import os
from appliance.recording.ring import RingPolicy, prune
from appliance.recording.segments import hold, list_segments

MB = 1024 * 1024
NOW = 1_700_000_000.0


def _make(root, cam: str, number: int, size: int, age_s: float):
    d = root / cam
    d.mkdir(exist_ok=True)
    ts = d / f"{number:08d}-20240101T000000Z.ts"
    ts.write_bytes(b"\x47" * size)
    ts.with_suffix(".idx").write_bytes(b"i" * 64)
    os.utime(ts, (NOW - age_s, NOW - age_s))
    return ts


def test_prunes_oldest_first_across_cameras_until_under_max_bytes(tmp_path):
    a1 = _make(tmp_path, "a", 1, 100_000, 500)
    b1 = _make(tmp_path, "b", 1, 100_000, 400)
    a2 = _make(tmp_path, "a", 2, 100_000, 300)
    b2 = _make(tmp_path, "b", 2, 100_000, 200)
    res = prune(tmp_path, RingPolicy(max_bytes=250_000, max_age_h=1000, min_free_mb=0), now=NOW)
    assert res.removed == [a1, b1]
    assert not a1.with_suffix(".idx").exists()
    assert a2.exists() and b2.exists() and res.total_bytes <= 250_000


def test_a_held_segment_is_never_deleted(tmp_path):
    a1 = _make(tmp_path, "a", 1, 100_000, 500)
    a2 = _make(tmp_path, "a", 2, 100_000, 400)
    a3 = _make(tmp_path, "a", 3, 100_000, 300)
    fd = os.open(a1, os.O_RDONLY)  # a reader extracting from the oldest segment
    try:
        hold(fd)
        res = prune(tmp_path, RingPolicy(max_bytes=150_000, max_age_h=1000, min_free_mb=0), now=NOW)
        assert a1.exists() and res.skipped_held == 1
        assert res.removed == [a2, a3]
    finally:
        os.close(fd)
    res = prune(tmp_path, RingPolicy(max_bytes=50_000, max_age_h=1000, min_free_mb=0), now=NOW)
    assert res.removed == [a1]  # released: now it can go


def test_prunes_by_age(tmp_path):
    old = _make(tmp_path, "a", 1, 1000, 3 * 3600)
    new = _make(tmp_path, "a", 2, 1000, 600)
    res = prune(tmp_path, RingPolicy(max_bytes=10**12, max_age_h=2.0, min_free_mb=0), now=NOW)
    assert res.removed == [old] and new.exists()


def test_free_space_floor_prunes_everything_not_held(tmp_path):
    segs = [_make(tmp_path, "a", n, 1000, 100 * (5 - n)) for n in range(1, 5)]
    fd = os.open(segs[-1], os.O_RDONLY)  # the writer's current segment
    try:
        hold(fd)
        res = prune(tmp_path, RingPolicy(max_bytes=10**12, max_age_h=1000, min_free_mb=0),
                    need_free_bytes=2**62, now=NOW)
    finally:
        os.close(fd)
    assert res.removed == segs[:3]
    assert [s.ts for s in list_segments(tmp_path / "a")] == [segs[3]]


def test_within_limits_nothing_happens(tmp_path):
    segs = [_make(tmp_path, "a", n, 1000, 100) for n in range(1, 4)]
    res = prune(tmp_path, RingPolicy(max_bytes=10**9, max_age_h=1, min_free_mb=1), now=NOW)
    assert res.removed == [] and all(s.exists() for s in segs)
    assert res.free_bytes > 1 * MB
