"""Where segments live: `<recordings_dir>/<camera>/<number>-<UTC start>.ts` with `.idx` beside it.

The number orders segments (it keeps counting across restarts); the time is for people.
A segment is "held" while some process has a shared flock(2) on its .ts (the writer while it
appends, a reader while it extracts); the ring deletes only what it can lock exclusively.

Listing a camera's directory is cached by the directory's inode and mtime: a full 72 h ring is
~4300 segments, ~80 ms to list and parse, and readers list on every trigger (and every 5 ms while
waiting for a frame). The cache is kept only for a directory unchanged for SETTLED_S, so a
later change moves the mtime even on a filesystem with coarse timestamps.
"""

from __future__ import annotations

import fcntl
import os
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from appliance.errors import UsageError

_NAME = re.compile(r"^(\d{8})-[0-9TZ]+\.ts$")
_CAMERA = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


@dataclass(frozen=True, slots=True)
class SegmentFiles:
    number: int
    ts: Path
    idx: Path


def camera_dir(recordings_dir: str | os.PathLike[str], camera: str) -> Path:
    if not _CAMERA.match(camera):
        raise UsageError(f"camera name {camera!r} cannot be used in a path", hint="use letters, digits, _ . -")
    return Path(recordings_dir) / camera


SETTLED_S = 2.0
_listings: dict[str, tuple[int, int, tuple[SegmentFiles, ...]]] = {}
_listings_lock = threading.Lock()


def list_segments(cam_dir: str | os.PathLike[str]) -> list[SegmentFiles]:
    """Segments of one camera, oldest first."""
    key = os.fspath(cam_dir)
    try:
        st = os.stat(key)
    except FileNotFoundError:
        return []
    with _listings_lock:
        hit = _listings.get(key)
    if hit is not None and hit[0] == st.st_ino and hit[1] == st.st_mtime_ns:
        return list(hit[2])
    try:
        names = os.listdir(key)
    except FileNotFoundError:
        return []
    base = Path(key)
    out = []
    for name in names:
        m = _NAME.match(name)
        if m:
            out.append(SegmentFiles(int(m.group(1)), base / name, base / (name[:-3] + ".idx")))
    out.sort(key=lambda s: s.number)
    if time.time() - st.st_mtime > SETTLED_S:
        with _listings_lock:
            _listings[key] = (st.st_ino, st.st_mtime_ns, tuple(out))
    return out


def new_segment(cam_dir: Path, number: int, wall_ns: int | None = None) -> SegmentFiles:
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime((wall_ns or time.time_ns()) / 1e9))
    ts = cam_dir / f"{number:08d}-{stamp}.ts"
    return SegmentFiles(number, ts, ts.with_suffix(".idx"))


def hold(fd: int, block: bool = True) -> bool:
    """Take a shared hold on an open segment; False if it is being deleted (non-blocking)."""
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | (0 if block else fcntl.LOCK_NB))
        return True
    except BlockingIOError:
        return False


def try_exclusive(fd: int) -> bool:
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False
