"""The outputs directory's size limit (`outputs.max_mb`): the oldest calls make room for new ones.

Each call leaves files named after its id (NNNNNN_…): its footage (every camera's window as a TS
clip with its index and calibration, by far the most bytes: ~20 MB a camera at 720p), its replay
clip and its report picture. Beyond the limit the oldest calls lose their footage first; only
when that is not enough do the oldest calls' replay clips and report pictures go too. events.jsonl
(every call's verdict, distance and interval) and any file not named after a call are never
deleted. The newest call and a call whose replay clip is still to be rendered (its job file waits
beside it) are left whole.

Without a limit the calls of a season would eat into the disk the recording ring lives on: the
ring keeps its free-space floor by pruning recordings, so a full events directory shortens the
recording, and at last stops it.
"""

from __future__ import annotations

import logging
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

from appliance.config import Config
from appliance.log import log_event

log = logging.getLogger("courtside.outputs.retention")

CALL_FILE = re.compile(r"^(\d{6,})_.+")
FOOTAGE_SUFFIXES = (".ts", ".idx", ".calibration.json")  # pipeline.keep_window's files
PENDING_SUFFIX = ".job.json"  # replay_worker: a clip still to render; its call is left whole


@dataclass
class OutputsUsage:
    """The outputs directory after a pass: what the status views show."""

    dir: str
    bytes: int
    max_bytes: int  # 0: no limit
    calls: int  # calls with files in the directory
    removed: list[str] = field(default_factory=list)  # files this pass deleted, oldest call first
    pruned_calls: list[int] = field(default_factory=list)  # the calls they belonged to
    freed_bytes: int = 0

    @property
    def over_limit(self) -> bool:
        return bool(self.max_bytes) and self.bytes > self.max_bytes


@dataclass
class _File:
    path: Path
    size: int
    footage: bool


def _scan(directory: Path) -> tuple[int, dict[int, list[_File]], set[int]]:
    """Total bytes of the directory's files, the call files by id, and the ids with a pending clip."""
    total, calls, pending = 0, {}, set()
    try:
        entries = list(os.scandir(directory))
    except FileNotFoundError:
        return 0, {}, set()
    for e in entries:
        try:
            if not e.is_file(follow_symlinks=False):
                continue
            size = e.stat(follow_symlinks=False).st_size
        except FileNotFoundError:  # gone meanwhile (a .part renamed into place)
            continue
        total += size
        m = CALL_FILE.match(e.name)
        if not m:
            continue
        call = int(m.group(1))
        if e.name.endswith(PENDING_SUFFIX):
            pending.add(call)
            continue
        calls.setdefault(call, []).append(_File(Path(e.path), size, e.name.endswith(FOOTAGE_SUFFIXES)))
    return total, calls, pending


def prune_outputs(directory: str | os.PathLike[str], max_bytes: int) -> OutputsUsage:
    """Bring the directory under `max_bytes` (0: measure only), oldest calls first: footage, then
    the rest of each call. Files that cannot be deleted are logged and left."""
    d = Path(directory)
    total, calls, pending = _scan(d)
    usage = OutputsUsage(str(d), total, int(max_bytes), len(calls))
    if not usage.over_limit:
        return usage
    newest = max(calls, default=None)
    candidates = sorted(c for c in calls if c != newest and c not in pending)
    pruned: set[int] = set()
    for footage_only in (True, False):
        for call in candidates:
            if usage.bytes <= usage.max_bytes:
                break
            kept = []
            for f in calls[call]:
                if footage_only and not f.footage:
                    kept.append(f)
                    continue
                try:
                    f.path.unlink()
                except FileNotFoundError:
                    pass
                except OSError as exc:
                    log_event(log, "output_not_pruned", logging.WARNING, path=str(f.path), error=exc.strerror)
                    kept.append(f)
                    continue
                usage.bytes -= f.size
                usage.freed_bytes += f.size
                usage.removed.append(str(f.path))
                pruned.add(call)
            calls[call] = kept
    usage.pruned_calls = sorted(pruned)
    usage.calls = sum(1 for files in calls.values() if files)
    if usage.removed:
        log_event(log, "outputs_pruned", dir=str(d), calls=",".join(map(str, usage.pruned_calls)),
                  files=len(usage.removed), freed_bytes=usage.freed_bytes, bytes=usage.bytes, max_bytes=usage.max_bytes)
    if usage.over_limit:
        log_event(log, "outputs_over_limit", logging.WARNING, dir=str(d), bytes=usage.bytes, max_bytes=usage.max_bytes,
                  hint="raise outputs.max_mb, or move events.jsonl and other files you keep there elsewhere")
    return usage


def _existing(path: Path) -> Path:
    """The path, or its nearest existing parent (a directory not made yet lives on that disk)."""
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def disk_plan(recording_dir: str, max_recording_bytes: int, min_free_mb: int, outputs_dir: str, max_outputs_mb: int,
              ) -> list[str]:
    """What the configured limits ask of the disks they live on, as warnings for the technician
    (empty when everything fits): the recording ring (recording.max_bytes and its free-space
    floor) and the outputs directory (outputs.max_mb) on one filesystem, or each on its own."""
    rec, out = _existing(Path(recording_dir)), _existing(Path(outputs_dir))
    mb = 1024 * 1024
    wants: dict[int, list[tuple[str, int]]] = {}
    sizes: dict[int, tuple[Path, int]] = {}
    for path, items in ((rec, [("recording.max_bytes", max_recording_bytes), ("recording.min_free_mb", min_free_mb * mb)]),
                        (out, [("outputs.max_mb", max_outputs_mb * mb)])):
        st = os.statvfs(path)
        dev = os.stat(path).st_dev
        sizes.setdefault(dev, (path, st.f_blocks * st.f_frsize))
        wants.setdefault(dev, []).extend((k, v) for k, v in items if v)
    warnings = []
    for dev, items in wants.items():
        path, size = sizes[dev]
        need = sum(v for _, v in items)
        if need <= size:
            continue
        parts = " + ".join(f"{k} {v / 1e9:.1f} GB" for k, v in items)
        if any(k.startswith("recording.") for k, _ in items):
            warnings.append(
                f"the disk of {path} holds {size / 1e9:.1f} GB, less than {parts} = {need / 1e9:.1f} GB: the recording "
                "ring will keep fewer hours than recording.max_bytes says, as it gives way to the calls' files; lower "
                "recording.max_bytes or outputs.max_mb, or give the box a larger disk")
        else:
            warnings.append(
                f"the disk of {path} holds {size / 1e9:.1f} GB, less than {parts}: the calls' files would fill it before "
                "the oldest are deleted, and then no call could be saved; lower outputs.max_mb")
    return warnings


def disks_of(cfg: Config) -> list[str]:
    """disk_plan on a config's directories and limits (`courtside config check`, the daemon's start)."""
    try:
        return disk_plan(cfg.recording.dir, cfg.recording.max_bytes, cfg.recording.min_free_mb, cfg.outputs.dir,
                         cfg.outputs.max_mb)
    except OSError as exc:  # a disk that cannot be asked: the daemon's start says what is wrong with it
        return [f"cannot check the disks of recording.dir and outputs.dir: {exc.strerror}"]
