"""Give the C heap's free pages back to the system after a segment's encoder is torn down.

Each segment gets a fresh libx264 encoder, whose threads allocate tens of MB from glibc's
per-thread arenas. glibc keeps freed arena pages mapped, and a new encoder's threads land on other
arenas, so RSS climbed ~15 MB over the first rotations before it levelled off. `malloc_trim`
returns those free pages. The recorder calls it right after each rotation (before the next
encoder allocates) and every 5 s; a 10-minute recording then drifts by ~2 MB.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import time

from appliance.log import log_event

log = logging.getLogger("appliance.recording.heap")


def _load_trim() -> "ctypes._CFuncPtr | None":
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        trim = libc.malloc_trim  # glibc only; musl and others have no such call
    except (OSError, AttributeError):
        return None
    trim.argtypes = [ctypes.c_size_t]
    trim.restype = ctypes.c_int
    return trim


_TRIM = _load_trim()


def release_free_heap() -> float:
    """Return free C-heap pages to the system; the milliseconds it took (0 where libc cannot)."""
    if _TRIM is None:
        return 0.0
    t0 = time.perf_counter()
    _TRIM(0)
    ms = (time.perf_counter() - t0) * 1e3
    log_event(log, "heap_trimmed", logging.DEBUG, ms=round(ms, 2))
    return ms
