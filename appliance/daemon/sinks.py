"""The bridge from capture to the recorders: one Recorder per camera, created when its first frame
shows the real frame size, a new segment when a camera was reopened."""

from __future__ import annotations

import dataclasses
import logging
import threading
from typing import Any

from appliance.config import CameraConfig, RecordingConfig
from appliance.log import log_event
from drivers.base import Frame

log = logging.getLogger("courtside.daemon.sinks")


class RecorderBank:
    def __init__(self, rec_cfg: RecordingConfig, cameras: list[CameraConfig]) -> None:
        self.rec_cfg = rec_cfg
        self._cams = {c.name: c for c in cameras}
        self._recorders: dict[str, Any] = {}
        self._lock = threading.Lock()
        self.submitted: dict[str, int] = {}
        self.rejected: dict[str, int] = {}

    def _recorder(self, camera: str, frame: Frame) -> Any:
        rec = self._recorders.get(camera)
        if rec is not None:
            return rec
        with self._lock:
            rec = self._recorders.get(camera)
            if rec is None:
                from appliance.recording.recorder import Recorder

                cfg = self._cams[camera]
                rec = Recorder(camera, self.rec_cfg, frame.width, frame.height, cfg.fps)
                rec.start()
                self._recorders[camera] = rec
                log_event(log, "recorder_started", camera=camera, width=frame.width, height=frame.height)
        return rec

    def submit(self, camera: str, frame: Frame) -> None:
        rec = self._recorder(camera, frame)
        ok = rec.submit(frame)
        self.submitted[camera] = self.submitted.get(camera, 0) + 1
        if ok is False:
            self.rejected[camera] = self.rejected.get(camera, 0) + 1

    def camera_restarted(self, camera: str, reason: str) -> None:
        rec = self._recorders.get(camera)
        if rec is not None:
            rec.new_segment()
            log_event(log, "new_segment_after_reopen", camera=camera, reason=reason)

    def add_camera(self, cfg: CameraConfig) -> None:
        self._cams[cfg.name] = cfg

    def close_camera(self, camera: str) -> None:
        with self._lock:
            rec = self._recorders.pop(camera, None)
        if rec is not None:
            rec.close()

    def stats(self, camera: str) -> dict[str, Any] | None:
        rec = self._recorders.get(camera)
        if rec is None:
            return None
        s = rec.stats()
        return dataclasses.asdict(s) if dataclasses.is_dataclass(s) else dict(s)

    def healthy(self, camera: str) -> bool:
        rec = self._recorders.get(camera)
        if rec is None:
            return True
        thread = getattr(rec, "_thread", None)
        return thread is None or thread.is_alive()

    def close(self) -> None:
        with self._lock:
            recs, self._recorders = list(self._recorders.values()), {}
        for rec in recs:
            try:
                rec.close()
            except Exception:
                log.error("recorder_close_failed", exc_info=True)
