"""Typed errors of the recorder and the reader."""

from __future__ import annotations

from appliance.errors import EXIT_CONFIG, CourtsideError


class RecordingError(CourtsideError):
    """Base of the recorder's errors."""


class RecordingDirError(RecordingError):
    """The recordings directory cannot be created or written (a startup error naming the path)."""

    exit_code = EXIT_CONFIG


class CameraBusy(RecordingError):
    """Another process already records this camera into the same directory."""


class NoRecording(RecordingError):
    """Nothing is recorded for the asked camera and time window."""


class IndexCorrupt(RecordingError):
    """An index file has no valid header (not ours, or destroyed)."""


class DiskFull(RecordingError):
    """A write failed with ENOSPC; the recorder prunes the ring and resumes by itself."""
