"""release_free_heap gives freed C-heap pages back (what keeps the recorder's RSS flat)."""

import ctypes
import os
from pathlib import Path

import pytest

from appliance.recording import heap


def _rss_mb() -> float:
    return int(Path("/proc/self/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


@pytest.mark.skipif(heap._TRIM is None, reason="libc without malloc_trim")
def test_freed_heap_pages_are_returned() -> None:
    libc = ctypes.CDLL("libc.so.6")
    libc.malloc.restype = ctypes.c_void_p
    libc.malloc.argtypes = [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    block = 64 * 1024  # below the mmap threshold: these come from the heap, as x264's do
    ptrs = [libc.malloc(block) for _ in range(1024)]  # 64 MB
    for p in ptrs:
        ctypes.memset(p, 1, block)  # touch them: resident
    keep = libc.malloc(block)  # above the freed ones: free() alone cannot shrink the heap top
    for p in ptrs:
        libc.free(p)
    before = _rss_mb()
    ms = heap.release_free_heap()
    after = _rss_mb()
    libc.free(keep)
    assert ms >= 0.0
    assert before - after > 32, f"RSS {before:.1f} -> {after:.1f} MB"


def test_recorder_trims_on_every_rotation(tmp_path, monkeypatch) -> None:
    from appliance.recording import recorder as recorder_mod
    from appliance.recording.segments import list_segments
    from appliance.recording.synthetic import SyntheticSource, make_config, record_frames

    calls = []
    monkeypatch.setattr(recorder_mod, "release_free_heap", lambda: calls.append(1) or 0.0)
    monkeypatch.setattr(recorder_mod, "PRUNE_EVERY_S", 3600.0)  # only the rotations' trims, not the periodic one
    rec = recorder_mod.Recorder("c", make_config(tmp_path), 64, 48, 50.0)  # 2 s segments
    rec.start()
    record_frames(rec, SyntheticSource(64, 48, 50.0), range(250))  # 3 segments
    rec.close()
    assert len(list_segments(tmp_path / "c")) == 3
    assert len(calls) == 3  # two rotations and the final close
