"""The daemon's recorders: one Recorder per camera, started before its camera streams.

Starting them up front matters: a Recorder (and PyAV, which it imports) made on the capture
thread at the first frame stalls that thread for a few hundred ms on a loaded machine, and a
sensor with a few buffers drops frames meanwhile. The frame size comes from the configuration;
a camera that delivers another size gets a new segment of that size (the recorder handles it).
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from typing import Any

from appliance.config import CameraConfig, RecordingConfig
from appliance.log import log_event
from appliance.recording.recorder import Recorder

log = logging.getLogger("courtside.daemon.sinks")


class RecorderBank:
    def __init__(self, rec_cfg: RecordingConfig) -> None:
        self.rec_cfg = rec_cfg
        self._recorders: dict[str, Recorder] = {}
        self._lock = threading.Lock()

    def add_camera(self, cfg: CameraConfig) -> Recorder:
        """Start (or return) the recorder of `cfg`; raises RecordingDirError / CameraBusy."""
        with self._lock:
            rec = self._recorders.get(cfg.name)
            if rec is None:
                rec = Recorder(cfg.name, self.rec_cfg, cfg.width, cfg.height, cfg.fps)
                rec.start()
                self._recorders[cfg.name] = rec
                log_event(log, "recorder_ready", camera=cfg.name, width=cfg.width, height=cfg.height)
            return rec

    def close_camera(self, camera: str) -> None:
        with self._lock:
            rec = self._recorders.pop(camera, None)
        if rec is not None:
            rec.close()

    def stats(self, camera: str) -> dict[str, Any] | None:
        rec = self._recorders.get(camera)
        if rec is None:
            return None
        return dataclasses.asdict(rec.stats())

    def queue_capacity(self, camera: str) -> int:
        """Frames the camera's recorder queues (its own, if one is running: a reload may have
        changed recording.queue_frames since it started)."""
        rec = self._recorders.get(camera)
        return rec.queue_capacity if rec is not None else int(self.rec_cfg.queue_frames)

    def healthy(self, camera: str) -> bool:
        rec = self._recorders.get(camera)
        if rec is None:
            return True
        thread = rec._thread
        return thread is None or thread.is_alive()

    def close(self) -> None:
        """Encode what is queued and close every segment and index."""
        with self._lock:
            recs, self._recorders = list(self._recorders.values()), {}
        for rec in recs:
            try:
                rec.close()
            except Exception:
                log.error("recorder_close_failed", exc_info=True)
