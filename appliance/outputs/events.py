"""events.jsonl: one JSON line per measurement, durable (fsync) before anyone is told about it.

The file is append-only; a line torn by a power cut is skipped by `read_events`, never fatal.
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

    def read(self) -> list[dict[str, Any]]:
        return list(read_events(self.path))


def _ends_without_newline(fd: int) -> bool:
    size = os.fstat(fd).st_size
    if size == 0:
        return False
    return os.pread(fd, 1, size - 1) != b"\n"


def read_events(path: str | Path) -> Iterator[dict[str, Any]]:
    """Every complete, valid line of an events.jsonl; torn or corrupt lines are skipped."""
    p = Path(path)
    if p.is_dir():
        p = p / EVENTS_FILE
    try:
        text = p.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        return
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except ValueError:
            log_event(log, "event_line_skipped", logging.WARNING, path=str(p), line=n)
            continue
        if isinstance(obj, dict):
            yield obj
