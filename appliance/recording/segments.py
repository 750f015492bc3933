"""Where segments live: `<recordings_dir>/<camera>/<number>-<UTC start>.ts` with `.idx` beside it.

The number orders segments (it keeps counting across restarts); the time is for people.
A segment is "held" while some process has a shared flock(2) on its .ts (the writer while it
appends, a reader while it extracts); the ring deletes only what it can lock exclusively.
"""

from __future__ import annotations

import fcntl
import os
import re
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


def list_segments(cam_dir: str | os.PathLike[str]) -> list[SegmentFiles]:
    """Segments of one camera, oldest first."""
    out = []
    try:
        names = os.listdir(cam_dir)
    except FileNotFoundError:
        return []
    for name in names:
        m = _NAME.match(name)
        if m:
            ts = Path(cam_dir) / name
            out.append(SegmentFiles(int(m.group(1)), ts, ts.with_suffix(".idx")))
    out.sort(key=lambda s: s.number)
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
