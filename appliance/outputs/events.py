"""events.jsonl: one JSON line per measurement, durable (fsync) before anyone is told about it.

The file is append-only; a line torn by a power cut is skipped by `read_events`, never fatal.
After a season it holds tens of thousands of lines (~25 MB: ~1 s to parse on the box), so what
asks only for the latest calls reads it from its end (`read_events_backwards`).
"""

from __future__ import annotations

import json
import logging
import os
import threading
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any, Iterator

from appliance.errors import CourtsideError
from appliance.log import log_event

log = logging.getLogger("courtside.outputs.events")

EVENTS_FILE = "events.jsonl"


class EventLogError(CourtsideError):
    """events.jsonl cannot be written."""


def _jsonable(value: Any) -> Any:
    if is_dataclass(value) and not isinstance(value, type):
        return asdict(value)
    if hasattr(value, "tolist"):  # numpy scalars and arrays
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


class EventLog:
    def __init__(self, directory: str | Path) -> None:
        self.dir = Path(directory)
        self.path = self.dir / EVENTS_FILE
        self._lock = threading.Lock()

    def append(self, event: dict[str, Any]) -> None:
        """Write one line and fsync it (and the directory when the file is new)."""
        line = json.dumps(event, default=_jsonable, separators=(",", ":"), sort_keys=True)
        if "\n" in line:  # json.dumps never emits one; keep the one-line-per-event contract explicit
            raise EventLogError("event would span lines")
        with self._lock:
            try:
                self.dir.mkdir(parents=True, exist_ok=True)
                new = not self.path.exists()
                fd = os.open(self.path, os.O_RDWR | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC, 0o640)
                try:
                    # A torn previous line (power cut) must not swallow this one: start on a fresh line.
                    if not new and _ends_without_newline(fd):
                        os.write(fd, b"\n")
                    data = (line + "\n").encode()
                    written = 0
                    while written < len(data):
                        written += os.write(fd, data[written:])
                    os.fsync(fd)
                finally:
                    os.close(fd)
                if new:
                    dfd = os.open(self.dir, os.O_RDONLY | os.O_DIRECTORY)
                    try:
                        os.fsync(dfd)
                    finally:
                        os.close(dfd)
            except OSError as exc:
                raise EventLogError(
                    f"cannot write {self.path}: {exc.strerror}",
                    hint="check free space and that the daemon's user may write outputs.dir",
                ) from None
        log_event(log, "event_recorded", path=str(self.path), id=event.get("id"))


def _ends_without_newline(fd: int) -> bool:
    size = os.fstat(fd).st_size
    if size == 0:
        return False
    return os.pread(fd, 1, size - 1) != b"\n"


def _events_path(path: str | Path) -> Path:
    p = Path(path)
    return p / EVENTS_FILE if p.is_dir() else p


def _parsed(text: str, p: Path, **where: int) -> dict[str, Any] | None:
    if not text.strip():
        return None
    try:
        obj = json.loads(text)
    except ValueError:
        log_event(log, "event_line_skipped", logging.WARNING, path=str(p), **where)
        return None
    return obj if isinstance(obj, dict) else None


def read_events(path: str | Path) -> Iterator[dict[str, Any]]:
    """Every complete, valid line of an events.jsonl; torn or corrupt lines are skipped. Read a
    line at a time (a season's file is never all in memory), split at b"\n" as
    `read_events_backwards` splits it, so that the two readings give the same lines."""
    p = _events_path(path)
    try:
        f = p.open("rb")
    except FileNotFoundError:
        return
    with f:
        for n, raw in enumerate(f, 1):
            obj = _parsed(raw.decode("utf-8", errors="replace"), p, line=n)
            if obj is not None:
                yield obj


def read_events_backwards(path: str | Path, block_bytes: int = 1 << 18) -> Iterator[dict[str, Any]]:
    """The lines of `read_events`, last first, read from the file's end a block at a time: a
    caller that stops early (the latest calls) reads only the tail. A line is split off as bytes
    before it is decoded, so a character cut by a block's edge is whole again."""
    p = _events_path(path)
    try:
        f = p.open("rb")
    except FileNotFoundError:
        return
    with f:
        pos = f.seek(0, os.SEEK_END)
        rest = b""  # the start of a line whose beginning lies in a block not read yet
        while pos > 0:
            step = min(block_bytes, pos)
            pos -= step
            f.seek(pos)
            data = f.read(step) + rest
            parts = data.split(b"\n")
            rest = parts[0]
            end = pos + len(data)  # of the line below, in the file
            for raw in reversed(parts[1:]):
                obj = _parsed(raw.decode("utf-8", errors="replace"), p, byte=end - len(raw))
                if obj is not None:
                    yield obj
                end -= len(raw) + 1
        obj = _parsed(rest.decode("utf-8", errors="replace"), p, byte=0)
        if obj is not None:
            yield obj
